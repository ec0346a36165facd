//! The VLM labeller against a local OpenAI-compatible fake server that checks every request:
//! retries on a 500 and on a malformed answer, labels flagged `vlm`, the disk cache (a re-run
//! asks nothing), and the geometric fallback, flagged as such, when the endpoint never answers
//! well.

#[cfg(feature = "ffmpeg")]
mod common;
use pidrive_core::geometry::Pose2;
use pidrive_core::scene::Command;
#[cfg(feature = "ffmpeg")]
use pidrive_data::SplitReader;
use pidrive_import::label::{LabelInput, LabelPipeline, VlmLabeller};
use pidrive_import::{GeometricLabeller, ImportOptions, LabelCache, import};
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpListener;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Serves `answers` in turn (then the last one forever); records problems with the requests.
fn fake_server(answers: Vec<(u16, String)>) -> (String, Arc<AtomicUsize>, Arc<Mutex<Vec<String>>>) {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}/v1", listener.local_addr().unwrap());
    let count = Arc::new(AtomicUsize::new(0));
    let problems = Arc::new(Mutex::new(Vec::new()));
    let (c, p) = (count.clone(), problems.clone());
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
            let n = c.fetch_add(1, Ordering::SeqCst);
            let mut bad = Vec::new();
            if !request_line.starts_with("POST /v1/chat/completions") {
                bad.push(format!("request line {request_line:?}"));
            }
            if auth != "Bearer sekrit" {
                bad.push(format!("authorization {auth:?}"));
            }
            match serde_json::from_slice::<serde_json::Value>(&body) {
                Ok(v) => {
                    if v["model"] != "gemini-2.5-flash" {
                        bad.push(format!("model {}", v["model"]));
                    }
                    let content = &v["messages"][0]["content"];
                    let text = content[0]["text"].as_str().unwrap_or("");
                    if !text.contains("t+6.4s") || !text.contains("follow lane") {
                        bad.push(format!("prompt lacks the path or the commands: {text}"));
                    }
                    let image = content[1]["image_url"]["url"].as_str().unwrap_or("");
                    if !image.starts_with("data:image/png;base64,iVBOR") {
                        bad.push("no PNG data URL".into());
                    }
                }
                Err(e) => bad.push(format!("body is not JSON: {e}")),
            }
            p.lock().unwrap().extend(bad);
            let (status, content) = answers[n.min(answers.len() - 1)].clone();
            let reply = if status == 200 {
                serde_json::json!({"choices": [{"message": {"role": "assistant", "content": content}}]}).to_string()
            } else {
                content
            };
            let _ = write!(
                stream,
                "HTTP/1.1 {status} X\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{reply}",
                reply.len()
            );
        }
    });
    (url, count, problems)
}

fn vlm(url: &str, retries: usize) -> VlmLabeller {
    let mut l = VlmLabeller::new(url, "gemini-2.5-flash", Some("sekrit".into()), Duration::from_secs(10), retries);
    l.backoff = Duration::from_millis(1);
    l
}

fn straight() -> Vec<Pose2> {
    (1..=64).map(|i| Pose2::new(i as f64, 0.0, 0.0)).collect()
}

#[test]
fn vlm_labels_are_retried_cached_and_fall_back_to_flagged_geometry() {
    let (url, count, problems) = fake_server(vec![
        (500, "overloaded".into()),
        (200, "I think it's a turn.".into()),
        (200, "Answer: {\"command\": \"turn left\", \"reason\": \"junction ahead\"}".into()),
    ]);
    let tmp = tempfile::tempdir().unwrap();
    let cache_path = tmp.path().join("labels.jsonl");
    let pipeline = LabelPipeline {
        primary: Box::new(vlm(&url, 3)),
        fallback: GeometricLabeller::default(),
        cache: Some(LabelCache::open(&cache_path)),
    };
    let (history, future) = (vec![Pose2::new(0.0, 0.0, 0.0); 16], straight());
    let input = LabelInput {
        sample_id: "clip@1600000",
        image_png: &pidrive_import::video::RgbImage { width: 2, height: 2, data: vec![9; 12] }.encode_png(),
        history: &history,
        future: &future,
        speed_mps: 10.0,
        curvature_per_m: 0.0,
    };
    let (label, problem) = pipeline.label(&input);
    assert_eq!((label.command, label.source.as_str(), problem), (Command::TurnLeft, "vlm", None));
    assert_eq!(count.load(Ordering::SeqCst), 3, "a 500 and a malformed answer are retried");
    assert!(problems.lock().unwrap().is_empty(), "{:?}", problems.lock().unwrap());

    // Cached: a new pipeline over the same file asks nothing. A torn line is tolerated.
    std::fs::OpenOptions::new().append(true).open(&cache_path).unwrap().write_all(b"{\"key\": \"tor").unwrap();
    let again = LabelPipeline {
        primary: Box::new(vlm(&url, 3)),
        fallback: GeometricLabeller::default(),
        cache: Some(LabelCache::open(&cache_path)),
    };
    assert_eq!(again.label(&input).0, label);
    assert_eq!(count.load(Ordering::SeqCst), 3);
    let other = LabelInput { sample_id: "clip@2600000", ..input };
    // The endpoint now always answers the same valid label; the new line goes after the torn one.
    assert_eq!(again.label(&other).0.command, Command::TurnLeft);
    assert_eq!(LabelCache::open(&cache_path).len(), 2);

    // An endpoint that never answers well: the geometric rule, flagged, with the reason.
    let (bad_url, bad_count, _) = fake_server(vec![(200, "{\"command\": \"fly\"}".into())]);
    let failing = LabelPipeline {
        primary: Box::new(vlm(&bad_url, 2)),
        fallback: GeometricLabeller::default(),
        cache: Some(LabelCache::open(&tmp.path().join("other.jsonl"))),
    };
    let (label, problem) = failing.label(&input);
    assert_eq!((label.command, label.source.as_str()), (Command::FollowLane, "geometric"));
    assert!(problem.unwrap().contains("unknown command \"fly\""));
    assert_eq!(bad_count.load(Ordering::SeqCst), 2);
    assert!(LabelCache::open(&tmp.path().join("other.jsonl")).is_empty(), "fallbacks are not cached");
}

#[cfg(feature = "ffmpeg")]
#[test]
fn an_import_with_the_vlm_labeller_stores_vlm_commands() {
    let (url, count, problems) =
        fake_server(vec![(200, "{\"command\": \"change lane right\", \"reason\": \"merging\"}".into())]);
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("pai");
    common::build(&root);
    let out = tmp.path().join("shards");
    let mut opts = ImportOptions::new(&root, &out);
    opts.threads = 2;
    opts.sample.image_width = 64;
    let pipeline = LabelPipeline {
        primary: Box::new(vlm(&url, 2)),
        fallback: GeometricLabeller::default(),
        cache: Some(LabelCache::open(&out.join("label_cache.jsonl"))),
    };
    let s = import(&opts, &pipeline, &indicatif::ProgressBar::hidden()).unwrap();
    // t0 1.6 s (stride 2 s): one sample per good clip.
    assert_eq!((s.samples, s.command_sources.get("vlm")), (2, Some(&2)), "{s:?}");
    assert_eq!(count.load(Ordering::SeqCst), 2);
    assert!(problems.lock().unwrap().is_empty(), "{:?}", problems.lock().unwrap());
    let sample = SplitReader::open(&out, "train").unwrap().get(0).unwrap();
    assert_eq!((sample.command, sample.command_source.as_str()), (Command::ChangeLaneRight, "vlm"));
}

/// Without the `ffmpeg` feature the importer refuses at once, naming the feature, the build
/// command and the packages; the decoding tests (`import`, `devkit` and the VLM import above)
/// are not built, which this test says on stderr.
#[cfg(not(feature = "ffmpeg"))]
#[test]
fn without_ffmpeg_the_import_names_the_feature() {
    let tmp = tempfile::tempdir().unwrap();
    let opts = ImportOptions::new(tmp.path(), &tmp.path().join("out"));
    let err = import(&opts, &LabelPipeline::geometric(), &indicatif::ProgressBar::hidden()).unwrap_err().to_string();
    for needle in ["`ffmpeg` feature", "--features pidrive/ffmpeg", "libavcodec-dev", "clang"] {
        assert!(err.contains(needle), "{needle:?} not in {err}");
    }
    assert!(!tmp.path().join("out").exists(), "nothing is written before the refusal");
    // Written to the stream itself, not through `eprintln!`, which the test harness captures.
    let _ = writeln!(
        std::io::stderr(),
        "skipped: the importer's decoding tests (import, devkit, VLM import): built without the `ffmpeg` feature \
         (install FFmpeg's -dev packages and run cargo test -p pidrive-import --release --features ffmpeg; or run \
         .ci/run)"
    );
}
