//! Flow-DPO on the `debug` preset: both judges, the diagnostics, the judge cache across a killed
//! run, and malformed judge answers (retried, then skipped with a logged reason).

use base64::Engine;
use pidrive_train::checkpoint::{checkpoint_name, latest};
use pidrive_train::dpo::{DpoConfig, train};
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpListener;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

mod common;
use common::{fixture, metric_rows, post_sets};

fn config(data: &Path, init: &Path, extra: &[String]) -> DpoConfig {
    let mut sets = post_sets(data, init);
    sets.extend(["candidates=3".into(), "judge_backoff_ms=1".into()]);
    sets.extend(extra.iter().cloned());
    DpoConfig::resolve(None, &sets).unwrap()
}

#[test]
fn safety_judged_dpo_logs_every_diagnostic_and_the_anchor_switches_on() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, bc) = fixture(tmp.path());
    for (name, lambda) in [("naive", "0.0"), ("anchored", "1.0")] {
        let run = tmp.path().join(name);
        let s = train(&config(&data, &bc, &[format!("anchor_lambda={lambda}")]), &run, false, None, false).unwrap();
        assert_eq!(s.steps, 4);
        assert_eq!(s.pairs + s.skipped, 8, "every scene is judged or skipped");
        let updates: Vec<_> = metric_rows(&run).into_iter().filter(|r| r.get("dpo/margin").is_some()).collect();
        assert!(!updates.is_empty());
        for r in &updates {
            for k in [
                "lfm/pos_policy",
                "lfm/neg_policy",
                "lfm/pos_ref",
                "lfm/neg_ref",
                "dpo/margin",
                "dpo/loss",
                "anchor/loss",
            ] {
                assert!(r[k].as_f64().is_some_and(f64::is_finite), "{k} in {r}");
            }
        }
        // At the first update the policy is the reference: the margin is exactly zero and the
        // loss is log 2.
        let first = &updates[0];
        assert_eq!(first["dpo/margin"].as_f64().unwrap(), 0.0);
        assert!((first["dpo/loss"].as_f64().unwrap() - std::f64::consts::LN_2).abs() < 1e-6);
        assert!(first["lfm/pos_policy"] == first["lfm/pos_ref"]);
        // The anchor enters the loss only when λ > 0.
        let loss_minus_dpo = first["train/loss"].as_f64().unwrap() - first["dpo/loss"].as_f64().unwrap();
        let anchor = first["anchor/loss"].as_f64().unwrap();
        let want = lambda.parse::<f64>().unwrap() * anchor;
        assert!(
            (loss_minus_dpo - want).abs() < 1e-4 * anchor.max(1.0),
            "{name}: loss − dpo = {loss_minus_dpo}, λ·anchor = {want}"
        );
        pidrive_train::checkpoint::load_policy(&run, &burn::prelude::Device::flex()).unwrap();
    }
}

/// A local OpenAI-compatible endpoint: checks every request, counts them, and answers with
/// `answer(n)` for the n-th request.
struct FakeJudge {
    url: String,
    requests: Arc<AtomicUsize>,
    problems: Arc<Mutex<Vec<String>>>,
}

fn fake_judge(answer: fn(usize) -> String) -> FakeJudge {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}/v1", listener.local_addr().unwrap());
    let requests = Arc::new(AtomicUsize::new(0));
    let problems = Arc::new(Mutex::new(Vec::new()));
    let (count, probs) = (requests.clone(), problems.clone());
    std::thread::spawn(move || {
        for stream in listener.incoming() {
            let Ok(mut stream) = stream else { continue };
            let mut reader = BufReader::new(stream.try_clone().unwrap());
            let mut request_line = String::new();
            reader.read_line(&mut request_line).unwrap();
            let (mut len, mut auth) = (0usize, String::new());
            loop {
                let mut line = String::new();
                reader.read_line(&mut line).unwrap();
                let line = line.trim_end();
                if line.is_empty() {
                    break;
                }
                let (k, v) = line.split_once(':').unwrap();
                match k.to_ascii_lowercase().as_str() {
                    "content-length" => len = v.trim().parse().unwrap(),
                    "authorization" => auth = v.trim().to_string(),
                    _ => {}
                }
            }
            let mut body = vec![0; len];
            reader.read_exact(&mut body).unwrap();
            let n = count.fetch_add(1, Ordering::SeqCst);
            let check = |ok: bool, what: &str| {
                if !ok {
                    probs.lock().unwrap().push(format!("request {n}: {what}"));
                }
            };
            check(request_line.starts_with("POST /v1/chat/completions "), &format!("request line {request_line:?}"));
            check(auth == "Bearer test-key", &format!("authorization {auth:?}"));
            let v: serde_json::Value = serde_json::from_slice(&body).unwrap();
            check(v["model"] == "judge-test", "model");
            let content = &v["messages"][0]["content"];
            check(content[0]["text"].as_str().is_some_and(|t| t.contains("candidate") && t.contains("JSON")), "prompt");
            let url = content[1]["image_url"]["url"].as_str().unwrap_or("");
            let png = url
                .strip_prefix("data:image/png;base64,")
                .and_then(|b| base64::engine::general_purpose::STANDARD.decode(b).ok())
                .unwrap_or_default();
            check(
                png.starts_with(b"\x89PNG\r\n\x1a\n") && png.len() > 1000,
                "the rendered candidates as a PNG data URL",
            );
            let reply =
                serde_json::json!({"choices": [{"message": {"role": "assistant", "content": answer(n)}}]}).to_string();
            let _ = write!(
                stream,
                "HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{reply}",
                reply.len()
            );
        }
    });
    FakeJudge { url, requests, problems }
}

fn http_sets(j: &FakeJudge) -> Vec<String> {
    vec![
        "judge=\"http\"".into(),
        format!("judge_url=\"{}\"", j.url),
        "judge_model=\"judge-test\"".into(),
        "judge_api_key_env=\"PIDRIVE_TEST_JUDGE_KEY\"".into(),
        "judge_retries=3".into(),
    ]
}

#[test]
fn the_http_judge_retries_malformed_answers_and_its_cache_survives_a_killed_run() {
    // SAFETY: set once, before any thread of this test reads it; no other test reads this var.
    unsafe { std::env::set_var("PIDRIVE_TEST_JUDGE_KEY", "test-key") };
    let tmp = tempfile::tempdir().unwrap();
    let (data, bc) = fixture(tmp.path());
    // Every other answer is malformed: each scene costs exactly two requests.
    let judge = fake_judge(|n| {
        if n % 2 == 0 {
            "I prefer the second one.".into()
        } else {
            "{\"preferred\": 1, \"rejected\": 3, \"reason\": \"ok\"}".into()
        }
    });
    let cfg = config(&data, &bc, &http_sets(&judge));
    let run = tmp.path().join("http");
    let first = train(&cfg, &run, false, Some(3), false).unwrap();
    assert_eq!((first.pairs, first.skipped), (6, 0));
    assert_eq!(judge.requests.load(Ordering::SeqCst), 12);
    assert!(judge.problems.lock().unwrap().is_empty(), "{:?}", judge.problems.lock().unwrap());
    // Kill after step 3's judgements but before its checkpoint: step 3's checkpoint never landed.
    let ckpts = run.join("checkpoints");
    std::fs::remove_dir_all(ckpts.join(checkpoint_name(3))).unwrap();
    std::fs::write(run.join("latest"), format!("checkpoints/{}\n", checkpoint_name(2))).unwrap();
    let resumed = train(&cfg, &run, true, None, false).unwrap();
    assert_eq!(resumed.steps, 4);
    assert_eq!(latest(&run).unwrap().unwrap(), ckpts.join(checkpoint_name(4)));
    // Step 3 is re-run from the cache; only step 4's two scenes were asked (two requests each).
    assert_eq!(judge.requests.load(Ordering::SeqCst), 16);
    let cache = std::fs::read_to_string(run.join("judge_cache.jsonl")).unwrap();
    assert_eq!(cache.lines().count(), 8);
}

#[test]
fn a_judge_that_never_answers_well_is_skipped_with_a_logged_reason() {
    unsafe { std::env::set_var("PIDRIVE_TEST_JUDGE_KEY", "test-key") };
    let tmp = tempfile::tempdir().unwrap();
    let (data, bc) = fixture(tmp.path());
    let judge = fake_judge(|_| "{\"preferred\": 9, \"rejected\": 1}".into());
    let cfg = config(&data, &bc, &[http_sets(&judge), vec!["steps=1".into()]].concat());
    let run = tmp.path().join("bad");
    let s = train(&cfg, &run, false, None, false).unwrap();
    assert_eq!((s.pairs, s.skipped), (0, 2));
    assert_eq!(judge.requests.load(Ordering::SeqCst), 6, "three attempts per scene");
    let skips = std::fs::read_to_string(run.join("judge_skips.jsonl")).unwrap();
    assert_eq!(skips.lines().count(), 2);
    assert!(skips.contains("judge failed 3 times") && skips.contains("not a candidate number"), "{skips}");
    let m = metric_rows(&run);
    assert!(m.iter().any(|r| r["judge/skipped"].as_f64() == Some(2.0)));
}
