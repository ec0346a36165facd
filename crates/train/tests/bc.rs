//! Behavior cloning on the `debug` preset: exact resume, kill-safe checkpoints.

use pidrive_data::{Manifest, SplitWriter};
use pidrive_sim::{Camera, SynthConfig, synthesize};
use pidrive_train::TrainConfig;
use pidrive_train::bc::train;
use pidrive_train::checkpoint::{latest, load_policy};
use std::path::Path;

/// Clips with the earlier frame (a one-frame model ignores it; `num_images = 2` reads it).
fn dataset(dir: &Path) {
    dataset_with(dir, true)
}

fn dataset_with(dir: &Path, prev_frame: bool) {
    let cfg = SynthConfig { camera: Camera::new(32, 32, 70.0), prev_frame, ..Default::default() };
    let mut splits = std::collections::BTreeMap::new();
    for (split, n) in [("train", 8), ("val", 4)] {
        let mut w = SplitWriter::new(dir, split).unwrap();
        for i in 0..n {
            w.push(
                synthesize(100 + i as u64 + if split == "val" { 50 } else { 0 }, &format!("{split}-{i}"), split, &cfg)
                    .unwrap()
                    .0,
            )
            .unwrap();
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

fn config(data: &Path) -> TrainConfig {
    config_with(data, &[])
}

fn config_with(data: &Path, extra: &[&str]) -> TrainConfig {
    let data = data.to_str().unwrap();
    let mut sets = vec![
        format!("data=\"{data}\""),
        "steps=4".into(),
        "save_every=1".into(),
        "eval_every=2".into(),
        "finetune=\"lora\"".into(),
        "lora_rank=2".into(),
    ];
    sets.extend(extra.iter().map(|s| s.to_string()));
    TrainConfig::resolve("debug", None, &sets).unwrap()
}

#[test]
fn two_steps_then_resume_to_four_equals_four_straight() {
    resume_is_exact(&[]);
}

// The same with each of the from-scratch options, one test each: the meta-action loss and a
// frozen vision tower (full fine-tune, so freezing is what keeps SigLIP fixed), two flow draws per
// sample, the tower's own learning rate, the scene-label loss (its head resumes too), two
// data-parallel replicas with colour-jittered images, and the weight average (exported, and
// resumed from its own record).

#[test]
fn resume_is_exact_with_the_meta_loss_and_frozen_vision() {
    resume_is_exact(&["finetune=\"full\"", "meta_loss_weight=0.5", "freeze_vision=true"]);
}

#[test]
fn resume_is_exact_with_flow_draws_and_random_state_tokens() {
    resume_is_exact(&["flow_draws=2", "state_token_init=\"random\""]);
}

#[test]
fn resume_is_exact_with_the_towers_own_learning_rate() {
    resume_is_exact(&["finetune=\"full\"", "vision_lr_scale=0.1"]);
}

#[test]
fn resume_is_exact_with_the_scene_loss() {
    resume_is_exact(&["finetune=\"full\"", "freeze_vision=true", "scene_loss_weight=0.5"]);
}

#[test]
fn resume_is_exact_with_two_replicas_and_colour_jitter() {
    resume_is_exact(&["data_parallel=2", "color_jitter=true"]);
}

#[test]
fn resume_is_exact_with_two_frames_on_two_replicas_with_colour_jitter() {
    resume_is_exact(&["num_images=2", "data_parallel=2", "color_jitter=true"]);
}

#[test]
fn resume_is_exact_with_two_frames_the_closing_speed_label_and_lead_oversampling() {
    resume_is_exact(&[
        "num_images=2",
        "finetune=\"full\"",
        "freeze_vision=true",
        "scene_loss_weight=0.5",
        "closing_speed_label=true",
        "lead_oversample=3",
    ]);
}

#[test]
fn two_frames_on_data_of_one_frame_is_an_error_that_says_how_to_make_them() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    dataset_with(&data, false);
    let err = train(&config_with(&data, &["num_images=2"]), &tmp.path().join("run"), false, None, false).unwrap_err();
    assert!(format!("{err:#}").contains("--prev-frame"), "{err:#}");
    // The trained two-frame model says so in its config, which every consumer reads.
    let two = tmp.path().join("two");
    dataset_with(&two, true);
    let run = tmp.path().join("run2");
    train(&config_with(&two, &["num_images=2", "steps=2"]), &run, false, None, false).unwrap();
    let policy = load_policy(&latest(&run).unwrap().unwrap(), &burn::prelude::Device::flex()).unwrap();
    assert_eq!(policy.model.cfg.num_images, 2);
}

/// A camera resolution and patch size over the preset's are the saved model's, so every
/// consumer renders and resizes to them; the run resumes exactly with keyframe weights on.
#[test]
fn image_size_and_patch_size_are_the_saved_models_and_resume_with_keyframe_weights() {
    resume_is_exact(&["image_size=48", "patch_size=16", "keyframe_weight=1.5"]);
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    dataset(&data);
    let run = tmp.path().join("run");
    train(&config_with(&data, &["image_size=48", "patch_size=16", "steps=2"]), &run, false, None, false).unwrap();
    let policy = load_policy(&latest(&run).unwrap().unwrap(), &burn::prelude::Device::flex()).unwrap();
    let v = &policy.model.cfg.vision;
    assert_eq!((v.image_size, v.patch_size, v.num_patches()), (48, 16, 9));
}

#[test]
fn resume_is_exact_with_the_weight_average() {
    resume_is_exact(&["ema_decay=0.9"]);
}

fn resume_is_exact(extra: &[&str]) {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    dataset(&data);
    let cfg = config_with(&data, extra);
    let (straight, split) = (tmp.path().join("straight"), tmp.path().join("split"));
    let a = train(&cfg, &straight, false, None, false).unwrap();
    let first = train(&cfg, &split, false, Some(2), false).unwrap();
    assert_eq!(first.steps, 2);
    let b = train(&cfg, &split, true, None, false).unwrap();
    assert_eq!((a.steps, b.steps), (4, 4));
    let weights = |run: &Path| std::fs::read(latest(run).unwrap().unwrap().join("model.safetensors")).unwrap();
    assert!(weights(&straight) == weights(&split), "resumed weights differ from the straight run's");
    assert_eq!(a.final_train_loss, b.final_train_loss);
    // The metrics of the resumed run are continuous: steps 1..=4 once each.
    let steps: Vec<u64> = std::fs::read_to_string(split.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v.get("train/loss").is_some())
        .map(|v| v["step"].as_u64().unwrap())
        .collect();
    assert_eq!(steps, vec![1, 2, 3, 4]);
}

#[test]
fn a_half_written_checkpoint_never_becomes_latest() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    dataset(&data);
    let cfg = config(&data);
    let run = tmp.path().join("run");
    train(&cfg, &run, false, Some(2), false).unwrap();
    // Simulate a kill while step 3 was being written: a temporary directory with a truncated
    // model file, as `checkpoint::save` leaves it before its rename.
    let half = run.join("checkpoints/.tmp-step-000003");
    std::fs::create_dir_all(&half).unwrap();
    std::fs::write(half.join("model.safetensors"), b"trunc").unwrap();
    let newest = latest(&run).unwrap().unwrap();
    assert!(newest.ends_with("step-000002"), "{newest:?}");
    let device = burn::prelude::Device::flex();
    load_policy(&newest, &device).expect("latest checkpoint loads");
    // Resuming ignores and replaces the temporary directory.
    train(&cfg, &run, true, None, false).unwrap();
    assert!(latest(&run).unwrap().unwrap().ends_with("step-000004"));
    assert!(!half.exists(), "the half-written checkpoint is cleaned up");
}

#[test]
fn a_pretrained_checkpoint_initialises_everything_but_the_action_projections() {
    use burn::prelude::*;
    use pidrive_model::{Pi05, Pi05Config, Weights};
    let tmp = tempfile::tempdir().unwrap();
    let device = Device::flex();
    // A π0.5 checkpoint in the LeRobot layout with manipulation-sized (32-dim) actions.
    let mut manip = Pi05Config::debug();
    manip.action_dim = 32;
    let base = Pi05::new(&manip, &Weights::random_all(11, &device)).unwrap();
    let path = tmp.path().join("pi05_base.safetensors");
    base.export().save(&path).unwrap();
    let data = tmp.path().join("data");
    let mut cfg = config(&data);
    cfg.init_checkpoint = Some(path);
    cfg.finetune = "full".into();
    let model = pidrive_train::init::initial_model(&cfg, &device).unwrap();
    assert_eq!(model.action_in_proj.weight.dims(), [2, cfg.model_config().action_expert.width]);
    assert_eq!(model.action_out_proj.weight.dims(), [cfg.model_config().action_expert.width, 2]);
    let same = |a: Tensor<2>, b: Tensor<2>| (a - b).abs().max().into_scalar::<f32>() == 0.0;
    assert!(same(model.embed_tokens.val(), base.embed_tokens.val()));
    assert!(same(model.expert.layers[1].q_proj.weight.val(), base.expert.layers[1].q_proj.weight.val()));
    assert!(same(model.time_mlp_in.weight.val(), base.time_mlp_in.weight.val()));
}

#[test]
fn a_frozen_vision_tower_stays_at_its_init_while_the_projector_trains() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    dataset(&data);
    let cfg = config_with(&data, &["finetune=\"full\"", "freeze_vision=true"]);
    let device = burn::prelude::Device::flex();
    let init = pidrive_train::init::initial_model(&cfg, &device).unwrap();
    let run = tmp.path().join("run");
    train(&cfg, &run, false, None, false).unwrap();
    let trained = load_policy(&run, &device).unwrap().model;
    let values = |t: burn::prelude::Tensor<2>| -> Vec<f32> { t.into_data().try_to_vec::<f32>().unwrap() };
    assert_eq!(
        values(init.vision.position_embedding.val()),
        values(trained.vision.position_embedding.val()),
        "the frozen tower moved"
    );
    assert_ne!(
        values(init.projector.weight.val()),
        values(trained.projector.weight.val()),
        "the projector did not train"
    );
}

#[test]
fn vision_lr_scale_scales_the_towers_first_step_and_nothing_else() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    dataset(&data);
    let device = burn::prelude::Device::flex();
    let values = |t: burn::prelude::Tensor<2>| -> Vec<f32> { t.into_data().try_to_vec::<f32>().unwrap() };
    // One step from the same init, with the tower at 1× and 0.1× the learning rate. The
    // meta-action loss gives the tower a real gradient at step 1 (the flow loss does not reach the
    // prefix while the expert's adaRMS gates are still at their zero init).
    let step = |scale: &str| {
        let sets = ["finetune=\"full\"", "steps=1", "meta_loss_weight=1.0", &format!("vision_lr_scale={scale}")];
        let cfg = config_with(&data, &sets);
        let init = pidrive_train::init::initial_model(&cfg, &device).unwrap();
        let run = tmp.path().join(format!("run-{scale}"));
        train(&cfg, &run, false, None, false).unwrap();
        let after = load_policy(&run, &device).unwrap().model;
        let delta = |a: Vec<f32>, b: Vec<f32>| -> Vec<f64> { a.iter().zip(&b).map(|(x, y)| (y - x) as f64).collect() };
        (
            delta(values(init.vision.position_embedding.val()), values(after.vision.position_embedding.val())),
            delta(values(init.projector.weight.val()), values(after.projector.weight.val())),
        )
    };
    let (vision_full, projector_full) = step("1.0");
    let (vision_tenth, projector_tenth) = step("0.1");
    let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    assert!(norm(&vision_full) > 0.0, "the tower did not move at all");
    // AdamW's first step is lr·g/(|g| + ε) plus the decoupled decay: linear in the learning rate.
    let ratio = norm(&vision_tenth) / norm(&vision_full);
    assert!((ratio - 0.1).abs() < 1e-2, "tower step ratio {ratio}, want 0.1");
    assert_eq!(projector_full, projector_tenth, "the projector's step must not depend on the tower's rate");
}

/// Data-parallel replicas compute the whole batch's update: 4 steps of batch 4 on two replicas
/// (two shards of 2, each forward and backward in its own thread, gradients summed onto the main
/// model) end at the weights of 4 single-device steps, to float tolerance — with the scene-label
/// loss and its head, whose gradients are summed too.
#[test]
fn two_data_parallel_replicas_take_the_single_device_steps() {
    replicas_take_the_single_device_steps(&[]);
}

/// The same with keyframe weights, which average 1 over the whole batch, so the two shards'
/// weighted losses still sum to the batch's.
#[test]
fn two_data_parallel_replicas_take_the_single_device_steps_with_keyframe_weights() {
    replicas_take_the_single_device_steps(&["keyframe_weight=2.0"]);
}

fn replicas_take_the_single_device_steps(more: &[&str]) {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    dataset(&data);
    let base = ["batch_size=4", "finetune=\"full\"", "scene_loss_weight=0.5"];
    let run = |name: &str, extra: &[&str]| {
        let mut sets: Vec<&str> = base.to_vec();
        sets.extend(more);
        sets.extend(extra);
        let out = tmp.path().join(name);
        let summary = train(&config_with(&data, &sets), &out, false, None, false).unwrap();
        (out, summary)
    };
    let (one, a) = run("one", &["data_parallel=1"]);
    // One device per replica, as `cuda:0,cuda:1` places them (here both the one CPU device).
    let (two, b) = run("two", &["data_parallel=2", "device=\"cpu,cpu\""]);
    assert_eq!((a.steps, b.steps), (4, 4));
    let tensors = |run: &Path| {
        let path = latest(run).unwrap().unwrap().join("model.safetensors");
        pidrive_model::weights::read_safetensors(&path).unwrap().into_iter().map(|(k, v)| (k, v.1)).collect::<Vec<_>>()
    };
    let (ta, tb) = (tensors(&one), tensors(&two));
    assert_eq!(ta.len(), tb.len());
    let (mut worst, mut moved) = (0.0f32, 0usize);
    for ((ka, va), (kb, vb)) in ta.iter().zip(&tb) {
        assert_eq!(ka, kb);
        for (x, y) in va.iter().zip(vb) {
            worst = worst.max((x - y).abs() / x.abs().max(1e-2));
        }
        moved += usize::from(va != vb);
    }
    assert!(worst < 1e-3, "data-parallel weights differ from single-device by {worst} (relative)");
    let rel = ((a.final_train_loss - b.final_train_loss) / a.final_train_loss).abs();
    assert!(rel < 1e-4, "losses {} vs {}", a.final_train_loss, b.final_train_loss);
    eprintln!("largest relative weight difference {worst:e}; {moved} tensors not bit-identical");
    // CPU replicas meet by copies summed on the first device: burn's CPU backend has no all-reduce.
    let cpu_pair = TrainConfig::resolve("debug", None, &["data_parallel=2".into(), "device=\"cpu,cpu\"".into()]);
    assert!(!pidrive_train::bc::Replicas::new(&cpu_pair.unwrap()).unwrap().all_reduce());
    let sets = ["batch_size=2".to_string(), "data_parallel=3".to_string()];
    let err = TrainConfig::resolve("debug", None, &sets).unwrap_err();
    assert!(err.contains("data_parallel must be between 1 and batch_size"), "{err}");
    // A device list names one device per replica; a GPU in a CPU-only build says how to build one.
    let sets = ["data_parallel=2".to_string(), "device=\"cpu,cpu,cpu\"".to_string()];
    let err = TrainConfig::resolve("debug", None, &sets).unwrap_err();
    assert!(err.contains("device lists 3 devices, one per replica: data_parallel must be 3"), "{err}");
    let err = TrainConfig::resolve("debug", None, &["device=\"tpu\"".to_string()]).unwrap_err();
    assert!(err.contains("expected cpu, cuda or cuda:N"), "{err}");
    if pidrive_model::DeviceSpec::Cuda(1).device().is_err() {
        // A build without the `cuda` feature.
        let err = TrainConfig::resolve("debug", None, &["device=\"cuda:1\"".to_string()]).unwrap_err();
        assert!(err.contains("--features cuda"), "{err}");
    }
}

/// The weight average changes what a run exports, not how it trains: with `ema_decay` the raw
/// training record (`model.bpk`) and the losses are those of the run without it, while the
/// exported policy (`model.safetensors`, what eval and GRPO load) is the average.
#[test]
fn the_weight_average_is_exported_and_leaves_training_alone() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    dataset(&data);
    let run = |name: &str, ema: &str| {
        let out = tmp.path().join(name);
        let summary = train(&config_with(&data, &["finetune=\"full\"", ema]), &out, false, None, false).unwrap();
        let dir = latest(&out).unwrap().unwrap();
        (dir, summary)
    };
    let (plain, a) = run("plain", "ema_decay=0");
    let (avg, b) = run("avg", "ema_decay=0.5");
    assert_eq!(a.final_train_loss, b.final_train_loss, "the average must not change training");
    let read = |dir: &Path, f: &str| std::fs::read(dir.join(f)).unwrap();
    assert_eq!(read(&plain, "model.bpk"), read(&avg, "model.bpk"), "the training weights differ");
    assert!(avg.join("ema.bpk").exists() && !plain.join("ema.bpk").exists());
    let tensors = |dir: &Path| pidrive_model::weights::read_safetensors(&dir.join("model.safetensors")).unwrap();
    let (trained, averaged) = (tensors(&plain), tensors(&avg));
    let key = "action_out_proj.weight";
    assert_ne!(trained[key].1, averaged[key].1, "the export is not the average");
    // The policy loads and is the average.
    let policy = load_policy(&avg, &burn::prelude::Device::flex()).unwrap();
    assert_eq!(policy.model.export().tensors[key].1, averaged[key].1);
}
