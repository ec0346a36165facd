//! DAgger on the `debug` preset: the round's data set holds the states the policy visited,
//! labelled by the expert; a stopped run resumes to the same result as a straight one.

#[allow(dead_code)]
mod common;
use common::metric_rows;

use pidrive_core::geometry::Pose2;
use pidrive_core::kinematics::HISTORY;
use pidrive_eval::closed_loop::{Driver, Visit, benchmark_routes, drive_observed};
use pidrive_train::dagger::{DaggerConfig, round_dir, train};
use std::collections::BTreeMap;
use std::path::Path;

fn config(data: &Path, init: &Path, extra: &[&str]) -> DaggerConfig {
    let mut sets = vec![
        format!("data=\"{}\"", data.display()),
        format!("init=\"{}\"", init.display()),
        "rounds=2".into(),
        "routes_per_round=2".into(),
        "steps_per_round=2".into(),
        "batch_size=2".into(),
        "val_routes=2".into(),
        "drive_duration_s=2.0".into(),
        "label_every=5".into(),
        "lr=1e-3".into(),
        "warmup_steps=1".into(),
    ];
    sets.extend(extra.iter().map(|s| s.to_string()));
    DaggerConfig::resolve(None, &sets).unwrap()
}

#[test]
fn a_round_labels_the_states_the_policy_visited() {
    round_labels_visited_states(1);
}

#[test]
fn a_two_frame_policys_labels_hold_the_frame_it_saw_a_second_before() {
    round_labels_visited_states(2);
}

fn round_labels_visited_states(num_images: usize) {
    let root = tempfile::tempdir().unwrap();
    let (data, bc) = common::fixture_with(root.path(), num_images);
    // β = 0: round 1 is the policy alone, so the same drive can be replayed here.
    let cfg = config(&data, &bc, &["beta=0.0", "rounds=1"]);
    let run = root.path().join("dagger");
    let summary = train(&cfg, &run, false, None, false).unwrap();
    assert_eq!(summary.rounds, 1);
    let stored: Vec<pidrive_core::sample::Sample> = pidrive_data::SplitReader::open(&round_dir(&run, 1), "train")
        .unwrap()
        .iter()
        .collect::<Result<_, _>>()
        .unwrap();
    assert!(!stored.is_empty() && stored.len() == summary.states);

    // Replay: the init policy on the round's routes, the relative history at each labelled tick.
    let device = burn::prelude::Device::default();
    let mut policy = pidrive_model::policy::load_policy(&bc, &device).unwrap();
    policy.noise_scale = cfg.noise_scale;
    let drive = cfg.round_drive(1);
    let routes = benchmark_routes(&drive);
    let mut visited: BTreeMap<String, (Vec<Pose2>, Vec<u8>)> = BTreeMap::new();
    let mut observe = |v: Visit| {
        if v.tick.is_multiple_of(cfg.label_every) {
            let origin = *v.poses.last().unwrap();
            let hist = v.poses[v.poses.len() - HISTORY..].iter().map(|p| origin.relative(*p)).collect();
            let prev = v.prev_view.map(|f| f.encode_png()).unwrap_or_default();
            visited.insert(format!("dagger-r01-route{:03}-t{:03}", v.route.index, v.tick), (hist, prev));
        }
        Ok(())
    };
    drive_observed(&Driver::Policy(&policy), &routes, &drive, &device, &mut observe).unwrap();
    for s in &stored {
        let (hist, prev) = visited.get(&s.clip_id).unwrap_or_else(|| panic!("{} was not visited", s.clip_id));
        // A two-frame policy's label holds the earlier frame it saw; a one-frame policy's none.
        assert_eq!(prev.is_empty(), num_images == 1);
        assert!(s.prev_image_png == *prev, "{}: not the earlier frame the policy saw", s.clip_id);
        for (a, b) in s.history.iter().zip(hist) {
            assert!((a.x - b.x).abs() < 2e-3 && (a.y - b.y).abs() < 2e-3, "{}: {a:?} vs {b:?}", s.clip_id);
        }
        assert_eq!(s.future.len(), 64);
        assert_eq!(s.split, "train");
    }
    // Every visited state was labelled or counted as unlabellable.
    let rows = metric_rows(&run);
    let collect = rows.iter().find(|r| r.get("dagger/visited").is_some()).unwrap();
    assert_eq!(collect["dagger/visited"].as_u64().unwrap() as usize, visited.len());
    assert_eq!(
        collect["dagger/labelled"].as_u64().unwrap() + collect["dagger/unlabelled"].as_u64().unwrap(),
        visited.len() as u64
    );
    // Without `label_collisions` no label runs through a collision.
    assert_eq!(collect["dagger/labelled_through_collision"].as_u64(), Some(0));
    assert!(run.join("best/model.safetensors").exists());
}

#[test]
fn a_config_written_before_label_collisions_reads_as_dropping_them() {
    let cfg = DaggerConfig::resolve(None, &["label_collisions=true".into()]).unwrap();
    assert!(cfg.label_collisions);
    let old: String =
        cfg.to_toml().lines().filter(|l| !l.starts_with("label_collisions")).map(|l| l.to_owned() + "\n").collect();
    assert_ne!(old, cfg.to_toml());
    let read: DaggerConfig = toml::from_str(&old).unwrap();
    assert!(!read.label_collisions);
    assert_eq!(DaggerConfig { label_collisions: true, ..read }, cfg);
}

/// The keys that do not measure wall time.
fn stable(rows: &[serde_json::Value]) -> Vec<serde_json::Value> {
    rows.iter()
        .map(|r| {
            let mut r = r.clone();
            let m = r.as_object_mut().unwrap();
            m.retain(|k, _| !k.ends_with("_s") && !k.ends_with("per_s"));
            r
        })
        .collect()
}

#[test]
fn a_stopped_run_resumes_to_the_straight_run() {
    let root = tempfile::tempdir().unwrap();
    let (data, bc) = common::fixture(root.path());
    let cfg = config(&data, &bc, &[]);
    let straight = root.path().join("straight");
    train(&cfg, &straight, false, None, false).unwrap();
    let resumed = root.path().join("resumed");
    train(&cfg, &resumed, false, Some(1), false).unwrap();
    // A half-written round left behind by the kill is redrawn.
    std::fs::create_dir_all(resumed.join("rounds/.tmp-round-02")).unwrap();
    let s = train(&cfg, &resumed, true, None, false).unwrap();
    assert_eq!((s.rounds, s.steps), (2, 4));
    assert_eq!(stable(&metric_rows(&straight)), stable(&metric_rows(&resumed)));
    let weights = |run: &Path| std::fs::read(run.join("checkpoints/step-000004/model.safetensors")).unwrap();
    assert!(weights(&straight) == weights(&resumed), "the resumed run's weights differ");
    // The validation after every round, round 0 (the init) included.
    let rounds: Vec<u64> = metric_rows(&straight)
        .iter()
        .filter(|r| r.get("eval/driving_score").is_some())
        .map(|r| r["dagger/round"].as_u64().unwrap())
        .collect();
    assert_eq!(rounds, vec![0, 1, 2]);
}
