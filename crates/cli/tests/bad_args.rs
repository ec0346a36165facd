//! Every subcommand with zero, negative, NaN, huge and missing values: a non-zero exit with a
//! message naming the key and its range, before anything runs, and never a panic.

use std::process::Command;

/// Runs `pidrive ARGS`; asserts it failed, did not panic, and said `expect`.
fn rejected(args: &[&str], expect: &str) {
    let out = Command::new(env!("CARGO_BIN_EXE_pidrive")).args(args).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "pidrive {args:?} succeeded");
    assert!(!stderr.contains("panicked"), "pidrive {args:?} panicked: {stderr}");
    assert!(stderr.contains(expect), "pidrive {args:?}: expected {expect:?} in {stderr}");
}

#[test]
fn out_of_range_arguments_and_config_keys_are_rejected_by_name() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let o = out.to_str().unwrap();
    for (flag, value, msg) in [
        ("--width", "0", "--width = 0: must be an integer in [8, 2048]"),
        ("--width", "100000", "--width = 100000"),
        ("--fov", "0", "--fov = 0: must be a finite number in [10, 150]"),
        ("--fov", "180", "--fov = 180"),
        ("--fov", "-30", "--fov = -30"),
        ("--fov", "NaN", "--fov = NaN"),
        ("--recovery-fraction", "2", "--recovery-fraction = 2"),
        ("--clips-per-episode", "0", "--clips-per-episode = 0"),
    ] {
        // `--flag=value`: clap reads `-30` after a space as another flag.
        rejected(&["synth", "--out", o, &format!("{flag}={value}")], msg);
    }
    rejected(&["synth", "--out", o, "--width"], "a value is required");
    rejected(&["eval", "--data", o, "--model", "m=x", "--out", o, "--batch", "0"], "--batch = 0");
    for (flag, value) in [("--routes", "0"), ("--rate", "0"), ("--duration", "-1"), ("--duration", "NaN")] {
        rejected(&["drive", "--out", o, &format!("{flag}={value}")], &format!("{flag} = {value}"));
    }
    for (flag, value) in [("--batch-wait-ms", "1e300"), ("--max-batch", "0"), ("--max-message-mb", "-1")] {
        rejected(&["serve", "--random-init", "debug", &format!("{flag}={value}")], flag);
    }
    let data = format!("data=\"{o}\"");
    for (set, msg) in [
        ("beta1=nan", "beta1 = NaN: must be a finite number in [0, 1)"),
        ("beta2=2.0", "beta2 = 2: must be a finite number in [0, 1)"),
        ("weight_decay=-1.0", "weight_decay = -1"),
        ("weight_decay=nan", "weight_decay = NaN"),
        ("grad_clip_norm=0.0", "grad_clip_norm = 0"),
        ("lr=inf", "lr = inf"),
    ] {
        rejected(&["train", "bc", "--preset", "debug", "--set", &data, "--set", set, "--out", o], msg);
        rejected(&["train", "grpo", "--init", o, "--set", set, "--out", o], msg);
        rejected(&["train", "dpo", "--init", o, "--set", set, "--out", o], msg);
        rejected(&["train", "dagger", "--init", o, "--set", set, "--out", o], msg);
    }
    rejected(&["train", "grpo", "--init", o, "--set", "clip_eps=1.5", "--out", o], "clip_eps = 1.5");
    rejected(&["train", "dagger", "--init", o, "--set", "beta=2.0", "--out", o], "beta");
    rejected(&["train", "dagger", "--init", o, "--set", "state_dropout=-0.1", "--out", o], "state_dropout = -0.1");
    for (set, msg) in [
        ("state_dropout=1.5", "state_dropout = 1.5"),
        ("prompt_state_channels=0", "prompt_state_channels = 0"),
        ("prompt_state_channels=5", "prompt_state_channels = 5"),
    ] {
        rejected(&["train", "bc", "--preset", "debug", "--set", &data, "--set", set, "--out", o], msg);
    }
    // Nothing ran: no output folder was made.
    assert!(!out.exists());
}
