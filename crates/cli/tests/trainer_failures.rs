//! A trainer that meets an error exits within seconds, non-zero, with the message, the step and
//! where its last good checkpoint is — never a silent freeze.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn pidrive() -> Command {
    Command::new(env!("CARGO_BIN_EXE_pidrive"))
}

fn synth(out: &Path) {
    let ok = pidrive()
        .args(["synth", "--out", out.to_str().unwrap(), "--train", "16", "--val", "8", "--test", "8"])
        .args(["--width", "32", "--height", "32"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(ok.success());
}

/// Runs `pidrive ARGS` under a 120 s timeout (killed past it: a freeze fails the test); its exit
/// status, stderr and wall time.
fn run_pidrive(args: &[String]) -> (bool, String, f64) {
    let t = Instant::now();
    let mut child = pidrive().args(args).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            let mut err = String::new();
            std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut err).unwrap();
            return (status.success(), err, t.elapsed().as_secs_f64());
        }
        if t.elapsed() > Duration::from_secs(120) {
            child.kill().unwrap();
            panic!("pidrive {args:?} froze (killed after 120 s)");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn bc_args(data: &Path, out: &Path, sets: &[&str]) -> Vec<String> {
    let mut a: Vec<String> = ["train", "bc", "--preset", "debug", "--out"].iter().map(|s| s.to_string()).collect();
    a.push(out.display().to_string());
    a.extend(["--set".into(), format!("data=\"{}\"", data.display())]);
    for s in ["steps=6", "eval_every=2", "save_every=2", "batch_size=2"].iter().chain(sets) {
        a.extend(["--set".into(), s.to_string()]);
    }
    a
}

#[test]
fn trainer_errors_exit_with_the_message_instead_of_freezing() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth(&data);

    // An unwritable checkpoint folder: a file where `checkpoints/` must go.
    let run = tmp.path().join("unwritable");
    std::fs::create_dir_all(&run).unwrap();
    std::fs::write(run.join("checkpoints"), "not a folder").unwrap();
    let (ok, err, secs) = run_pidrive(&bc_args(&data, &run, &[]));
    assert!(!ok && err.contains("checkpoints"), "{err}");
    eprintln!("unwritable folder: exit after {secs:.1} s");

    // A diverging run: the loss or the gradient goes non-finite, the run stops at that step.
    let run = tmp.path().join("diverging");
    let (ok, err, _) = run_pidrive(&bc_args(&data, &run, &["lr=1e30", "warmup_steps=1", "grad_clip_norm=1e30"]));
    assert!(!ok && err.contains("stopping (the last good checkpoint is kept under"), "{err}");

    // A bad sample in the train split: named by file and row, before training starts.
    let bad = tmp.path().join("bad");
    synth(&bad);
    let reader = pidrive_data::SplitReader::open(&bad, "train").unwrap();
    let mut samples: Vec<_> = reader.iter().map(|s| s.unwrap()).collect();
    samples[5].v0_mps = f64::NAN;
    let shard = bad.join("train/shard-00000.parquet");
    pidrive_data::shard::write_shard(&shard, &samples).unwrap();
    let mut m = pidrive_data::Manifest::load(&bad).unwrap();
    m.splits.get_mut("train").unwrap().shards[0].sha256 = Some(pidrive_data::shard::file_sha256(&shard).unwrap());
    m.save(&bad).unwrap();
    let (ok, err, _) = run_pidrive(&bc_args(&bad, &tmp.path().join("badrun"), &[]));
    assert!(!ok && err.contains("train/shard-00000.parquet") && err.contains("row 5"), "{err}");
}
