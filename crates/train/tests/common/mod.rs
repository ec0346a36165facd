//! Shared fixtures of the post-training tests: a tiny synthetic data set and a two-step BC run.

use pidrive_data::{Manifest, SplitWriter};
use pidrive_sim::{Camera, SynthConfig, synthesize};
use pidrive_train::TrainConfig;
use std::path::{Path, PathBuf};

#[allow(dead_code)] // each test binary compiles this module; not all of them use it
pub fn dataset(dir: &Path) {
    dataset_with(dir, false)
}

/// `dataset`, its clips with the earlier frame (`prev_frame`) or without.
pub fn dataset_with(dir: &Path, prev_frame: bool) {
    let cfg = SynthConfig { camera: Camera::new(32, 32, 70.0), prev_frame, ..Default::default() };
    let mut splits = std::collections::BTreeMap::new();
    for (split, n) in [("train", 6), ("val", 3)] {
        let mut w = SplitWriter::new(dir, split).unwrap();
        for i in 0..n {
            let seed = 300 + i as u64 + if split == "val" { 50 } else { 0 };
            w.push(synthesize(seed, &format!("{split}-{i}"), split, &cfg).unwrap().0).unwrap();
        }
        splits.insert(split.to_string(), w.finish().unwrap());
    }
    Manifest {
        schema_version: pidrive_data::SCHEMA_VERSION,
        source: "synthetic".into(),
        generator: serde_json::json!({}),
        splits,
    }
    .save(dir)
    .unwrap();
}

/// A data set and a two-step BC run on it (the GRPO init).
pub fn fixture(root: &Path) -> (PathBuf, PathBuf) {
    fixture_with(root, 1)
}

/// `fixture` with a BC of `num_images` camera frames (2: on clips with the earlier frame).
pub fn fixture_with(root: &Path, num_images: usize) -> (PathBuf, PathBuf) {
    let data = root.join("data");
    dataset_with(&data, num_images == 2);
    let bc = root.join("bc");
    let sets = [format!("data=\"{}\"", data.display()), "steps=2".into(), format!("num_images={num_images}")];
    let cfg = TrainConfig::resolve("debug", None, &sets).unwrap();
    pidrive_train::bc::train(&cfg, &bc, false, None, false).unwrap();
    (data, bc)
}

/// The `--set`s both post-training tests start from: 4 short steps of 2 scenes from `init`,
/// evaluated every 2 steps, checkpointed every step.
#[allow(dead_code)] // each test binary compiles this module; the closed-loop one needs no data
pub fn post_sets(data: &Path, init: &Path) -> Vec<String> {
    vec![
        format!("data=\"{}\"", data.display()),
        format!("init=\"{}\"", init.display()),
        "steps=4".into(),
        "scenes_per_step=2".into(),
        "flow_draws=2".into(),
        "eval_every=2".into(),
        "eval_scenes=2".into(),
        "save_every=1".into(),
        "lr=1e-3".into(),
    ]
}

/// Every line of a run's `metrics.jsonl`, parsed.
#[allow(dead_code)] // each test binary compiles this module; not all of them read metrics
pub fn metric_rows(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}
