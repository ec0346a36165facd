//! A training process killed at arbitrary moments (checkpoints every step) never leaves a corrupt
//! `latest`, and the run resumes to completion.

use std::process::{Command, Stdio};
use std::time::Duration;

#[test]
fn killed_training_always_leaves_a_loadable_latest_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let ok = Command::new(env!("CARGO_BIN_EXE_pidrive"))
        .args([
            "synth",
            "--out",
            data.to_str().unwrap(),
            "--train",
            "8",
            "--val",
            "4",
            "--test",
            "2",
            "--width",
            "32",
            "--height",
            "32",
        ])
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(ok.success());
    let run = tmp.path().join("run");
    let args = |resume: bool| {
        let mut a = vec![
            "train".to_string(),
            "bc".into(),
            "--preset".into(),
            "debug".into(),
            "--out".into(),
            run.display().to_string(),
            "--set".into(),
            format!("data={:?}", data.display().to_string()),
            "--set".into(),
            "steps=400".into(),
            "--set".into(),
            "save_every=1".into(),
            "--set".into(),
            "eval_every=50".into(),
        ];
        if resume {
            a.push("--resume".into());
        }
        a
    };
    let device = burn::prelude::Device::flex();
    let mut seen_steps = Vec::new();
    for (attempt, delay_ms) in [1500u64, 2000, 1200, 1800, 2500].into_iter().enumerate() {
        let mut child = Command::new(env!("CARGO_BIN_EXE_pidrive"))
            .args(args(attempt > 0))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(delay_ms));
        child.kill().unwrap();
        child.wait().unwrap();
        if let Some(latest) = pidrive_train::checkpoint::latest(&run).unwrap() {
            // Whatever moment the kill hit, `latest` is complete and loads.
            pidrive_model::policy::load_policy(&latest, &device)
                .unwrap_or_else(|e| panic!("attempt {attempt}: {latest:?} does not load: {e}"));
            let state: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(latest.join("state.json")).unwrap()).unwrap();
            seen_steps.push(state["step"].as_u64().unwrap());
        }
    }
    assert!(seen_steps.len() >= 3 && seen_steps.windows(2).all(|w| w[1] >= w[0]), "checkpoints seen: {seen_steps:?}");
    let done = Command::new(env!("CARGO_BIN_EXE_pidrive"))
        .args(args(true))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(done.success());
    let latest = pidrive_train::checkpoint::latest(&run).unwrap().unwrap();
    assert!(latest.ends_with("step-000400"), "{latest:?}");
}
