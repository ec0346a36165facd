//! The CI smoke test of the main job: `pidrive demo --quick` end to end, and its output contract.

use std::process::Command;

#[test]
fn quick_demo_writes_the_report_contract() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demo");
    // Its log (stage lines, progress every 5%) is shown only if it fails.
    let first = Command::new(env!("CARGO_BIN_EXE_pidrive"))
        .args(["demo", "--quick", "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(first.status.success(), "the quick demo failed:\n{}", String::from_utf8_lossy(&first.stderr));
    for f in [
        "REPORT.md",
        "report.json",
        "loss_linear.png",
        "loss_log.png",
        "eval/per_clip.csv",
        "grpo/reward_terms.png",
        "grpo/kl_clip.png",
        "grpo_closed_loop/returns.png",
        "grpo_closed_loop/eval.png",
        "dpo/lfm.png",
        "dpo_anchored/lfm.png",
        "drive/REPORT.md",
        "drive/per_route.csv",
    ] {
        assert!(out.join(f).exists(), "missing {f}");
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["n_clips"], 200);
    assert!(report["seed"].is_u64());
    for name in ["bc", "grpo", "dpo", "dpo_anchored", "constant_velocity", "constant_curvature", "ground_truth"] {
        let m = &report["models"][name];
        for key in [
            "ade_mean",
            "ade_median",
            "fde_mean",
            "fde_median",
            "jerk_rms_ratio_mean",
            "jerk_rms_ratio_median",
            "jerk_peak_ratio_mean",
            "jerk_peak_ratio_median",
            "turn_command_accuracy",
            "infer_ms",
        ] {
            // serde_json writes NaN as null: a number here is a finite one.
            assert!(m[key].as_f64().is_some_and(f64::is_finite), "{name}.{key} is not a finite number: {}", m[key]);
        }
    }
    // The closed-loop section is keyed like `models`, plus the expert and constant velocity.
    for name in ["bc", "grpo", "grpo_closed_loop", "dpo", "dpo_anchored", "expert", "constant_velocity"] {
        let c = &report["closed_loop"][name];
        for key in [
            "driving_score",
            "driving_score_b2d",
            "route_completion",
            "collision_vehicle",
            "at_fault_collision",
            "off_road",
            "route_deviation",
            "wrong_lane",
            "timeout",
            "control_hz",
        ] {
            assert!(c[key].as_f64().is_some_and(f64::is_finite), "closed_loop.{name}.{key} not a finite number in {c}");
        }
    }
    assert_eq!(report["closed_loop"]["expert"]["driving_score"], 1.0);
    // The strict score's interval, and the paired differences to BC on the test routes.
    let ci = &report["closed_loop"]["bc"]["driving_score_ci95"];
    assert!(ci[0].as_f64().unwrap() <= ci[1].as_f64().unwrap(), "{ci}");
    assert_eq!(report["closed_loop_config"]["split"], "test");
    assert!(report["closed_loop_paired_vs_bc"]["grpo"]["mean"].is_number());
    assert!(report["closed_loop_paired_vs_bc"]["grpo_closed_loop"]["mean"].is_number());
    assert!(report["machine"].as_str().is_some_and(|m| m.contains("kernels")));
    // The deterministic evaluation (noise scale 0) has the same models and keys.
    assert_eq!(report["noise_scale"], 1.0);
    assert_eq!(report["deterministic"]["noise_scale"], 0.0);
    assert_eq!(report["closed_loop_noise_scale"], 0.0);
    for name in ["bc", "grpo", "dpo", "dpo_anchored", "bc (blank camera)", "bc (no command)"] {
        let ade = report["deterministic"]["models"][name]["ade_mean"].as_f64();
        assert!(ade.is_some_and(|a| a.is_finite() && a > 0.0), "deterministic {name}: {ade:?}");
    }
    assert!(out.join("eval_deterministic/per_clip.csv").exists());
    assert!(out.join("vision/latest").exists(), "the vision pre-training run");
    // The sanity row: the ground truth against itself.
    assert_eq!(report["models"]["ground_truth"]["ade_mean"], 0.0);
    // The BC checkpoint directory is loadable by --checkpoint.
    pidrive_model::policy::load_policy(&out.join("bc"), &burn::prelude::Device::flex()).unwrap();
    // A re-run reuses every finished stage.
    let again = Command::new(env!("CARGO_BIN_EXE_pidrive"))
        .args(["demo", "--quick", "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(again.status.success());
    let log = String::from_utf8_lossy(&again.stderr);
    for stage in [
        "reusing the data set",
        "reusing the finished vision pre-training",
        "reusing the finished BC run",
        "reusing the finished GRPO run",
        "reusing the finished closed-loop GRPO run",
    ] {
        assert!(log.contains(stage), "{stage:?} not in {log}");
    }
    assert!(
        log.contains("reusing the finished dpo run") && log.contains("reusing the finished dpo_anchored run"),
        "{log}"
    );
}
