//! `pidrive bench model`: the JSON line the benchmark scripts read, with data-parallel replicas.

use std::process::Command;

fn bench(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_pidrive"))
        .args(["bench", "model", "--preset", "debug", "--iters", "1"])
        .args(args)
        .output()
        .expect("pidrive runs")
}

#[test]
fn bench_model_times_inference_and_a_replicated_training_step() {
    let out = bench(&["--batch", "4", "--replicas", "2"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let line = String::from_utf8(out.stdout).unwrap();
    let v: serde_json::Value = serde_json::from_str(line.trim()).expect("one JSON line");
    assert_eq!((v["replicas"].as_u64(), v["batch"].as_u64(), v["preset"].as_str()), (Some(2), Some(4), Some("debug")));
    assert_eq!((v["device"].as_str(), v["impl"].as_str()), (Some("cpu"), Some("pidrive-burn-flex")));
    for key in ["infer_ms", "train_step_ms", "train_samples_per_s", "init_s"] {
        assert!(v[key].as_f64().is_some_and(|x| x > 0.0 && x.is_finite()), "{key}: {}", v[key]);
    }
    let bad = bench(&["--batch", "2", "--replicas", "3"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--replicas must be between 1 and --batch"));
    let unknown = bench(&["--device", "tpu"]);
    assert!(!unknown.status.success());
    assert!(String::from_utf8_lossy(&unknown.stderr).contains("expected cpu, cuda or cuda:N"));
    if pidrive_model::DeviceSpec::Cuda(0).device().is_err() {
        // A build without the `cuda` feature refuses a GPU and says how to build one.
        let gpu = bench(&["--device", "cuda:0"]);
        assert!(!gpu.status.success());
        assert!(String::from_utf8_lossy(&gpu.stderr).contains("--features cuda"));
    }
}
