//! Vision pre-training on scene labels (`debug` preset): the labels, exact resume, and BC
//! starting from the pre-trained tower.

#[allow(dead_code)] // this test uses only the data set
mod common;

use burn::prelude::*;
use pidrive_core::geometry::{Polyline, Pose2, Vec2};
use pidrive_core::scene::{AgentKind, AgentTrack};
use pidrive_sim::{Camera, SynthConfig, synthesize};
use pidrive_train::TrainConfig;
use pidrive_train::checkpoint::latest;
use pidrive_train::scene::{LEAD_RANGE_M, scene_labels};
use pidrive_train::vision::{VisionPretrainConfig, model_path, train};
use std::path::Path;

fn agent(x: f64, y: f64) -> AgentTrack {
    AgentTrack { id: 7, kind: AgentKind::Vehicle, length_m: 4.5, width_m: 1.8, poses: vec![Pose2::new(x, y, 0.0); 65] }
}

#[test]
fn scene_labels_read_the_lane_ahead_and_the_lead() {
    let cfg = SynthConfig { camera: Camera::new(32, 32, 70.0), ..Default::default() };
    let mut sample = synthesize(5, "s", "train", &cfg).unwrap().0;
    // A straight lane from 20 m behind, a car 25 m ahead in it and one beside it.
    sample.scene.lane_reference = Some(Polyline::new((0..40).map(|i| Vec2::new(i as f64 * 4.0 - 20.0, 0.0)).collect()));
    sample.scene.agents = vec![agent(25.0, 0.4), agent(12.0, 3.5), agent(-10.0, 0.0)];
    let l = scene_labels(&sample).unwrap();
    assert!(l[..5].iter().all(|y| y.abs() < 1e-9), "{l:?}");
    assert_eq!(l[5], 1.0);
    assert!((l[6] - 25.0).abs() < 1e-4, "{l:?}");
    assert_eq!(l[7], 0.0, "a standing lead is not braking: {l:?}");
    // The lead braking from 10 m/s at 3 m/s² (x = 25 + 10t − 1.5t², poses every 0.1 s).
    let braking: Vec<Pose2> = (0..65)
        .map(|i| {
            let t = (i as f64 * 0.1).min(10.0 / 3.0);
            Pose2::new(25.0 + 10.0 * t - 1.5 * t * t, 0.4, 0.0)
        })
        .collect();
    sample.scene.agents[0].poses = braking;
    let l = scene_labels(&sample).unwrap();
    assert!((l[7] - 3.0).abs() < 1e-3, "{l:?}");
    // A lane bending left (y = x²/200): offsets grow with the distance ahead; no lead.
    sample.scene.lane_reference = Some(Polyline::new(
        (0..100).map(|i| Vec2::new(i as f64 - 20.0, (i as f64 - 20.0).max(0.0).powi(2) / 200.0)).collect(),
    ));
    sample.scene.agents = vec![agent(30.0, -4.0)];
    let l = scene_labels(&sample).unwrap();
    assert!(l[0] > 0.0 && l.windows(2).take(4).all(|w| w[1] > w[0]), "{l:?}");
    assert!((l[1] - 2.0).abs() < 0.1, "y at 20 m of arc ≈ 20²/200: {l:?}");
    assert_eq!((l[5], l[6]), (0.0, LEAD_RANGE_M as f32));
}

#[test]
fn the_closing_speed_label_tells_a_standing_lead_from_a_followed_one_and_oversampling_draws_near_leads_more() {
    use pidrive_train::data::{LEAD_NEAR_M, LoadedSample, oversampled_order};
    use pidrive_train::scene::{bc_label_names, bc_scene_labels, lead_distance};
    let cfg = SynthConfig { camera: Camera::new(32, 32, 70.0), ..Default::default() };
    let mut sample = synthesize(5, "s", "train", &cfg).unwrap().0;
    sample.scene.lane_reference = Some(Polyline::new((0..40).map(|i| Vec2::new(i as f64 * 4.0 - 20.0, 0.0)).collect()));
    sample.v0_mps = 10.0;
    // Without the extra label BC's labels are the tower's.
    sample.scene.agents = vec![agent(25.0, 0.4)];
    let plain = bc_scene_labels(&sample, false).unwrap();
    assert_eq!(plain, scene_labels(&sample).unwrap().to_vec());
    assert_eq!(bc_label_names(false).len(), plain.len());
    // A standing car 25 m ahead closes at the ego's own speed …
    let standing = bc_scene_labels(&sample, true).unwrap();
    assert_eq!((standing.len(), bc_label_names(true).len()), (plain.len() + 1, plain.len() + 1));
    assert_eq!(&standing[..plain.len()], &plain[..]);
    assert!((standing[plain.len()] - 10.0).abs() < 1e-6, "{standing:?}");
    // … a car driving at 10 m/s at the same place (the same frame at t0) does not close …
    sample.scene.agents[0].poses = (0..65).map(|i| Pose2::new(25.0 + i as f64, 0.4, 0.0)).collect();
    let followed = bc_scene_labels(&sample, true).unwrap();
    assert!(followed[plain.len()].abs() < 1e-6, "{followed:?}");
    assert_eq!(followed[6], standing[6], "the same distance");
    // … and without a lead in the lane there is no label.
    sample.scene.agents = vec![agent(12.0, 3.5)];
    assert!(bc_scene_labels(&sample, true).unwrap()[plain.len()].is_nan());
    assert_eq!(lead_distance(&sample), None);

    // Oversampling repeats the clips with a lead within LEAD_NEAR_M, each k times, in order.
    let at = |x: f64| {
        let mut s = sample.clone();
        s.scene.agents = vec![agent(x, 0.0)];
        LoadedSample { sample: s, rgb: vec![], prev_rgb: None }
    };
    let data = vec![at(LEAD_NEAR_M - 5.0), at(LEAD_NEAR_M + 5.0), at(10.0)];
    assert_eq!(oversampled_order(&data, 1), vec![0, 1, 2]);
    assert_eq!(oversampled_order(&data, 3), vec![0, 0, 0, 1, 2, 2, 2]);
}

#[test]
fn lane_labels_exist_only_while_the_ego_drives_along_the_lane_and_losses_skip_the_missing() {
    use pidrive_train::scene::{N_LABELS, SceneStats, masked_mse};
    let cfg = SynthConfig { camera: Camera::new(32, 32, 70.0), ..Default::default() };
    let mut sample = synthesize(5, "s", "train", &cfg).unwrap().0;
    let line = |heading: f64, offset: f64| {
        let (c, s) = (heading.cos(), heading.sin());
        Polyline::new((0..60).map(|i| Vec2::new((i as f64 - 20.0) * c, (i as f64 - 20.0) * s + offset)).collect())
    };
    sample.scene.agents = vec![agent(25.0, 0.4)];
    // Along the lane, 1 m off its centre (a recovery clip): labelled.
    sample.scene.lane_reference = Some(line(0.0, 1.0));
    let along = scene_labels(&sample).unwrap();
    assert!(along[..5].iter().all(|y| (y - 1.0).abs() < 1e-6), "{along:?}");
    // Half-way through a turn (the lane the turn left, 40° off the heading), and 3 m beside the
    // lane: no lane labels, the lead's still there.
    for lane in [line(40f64.to_radians(), 0.0), line(0.0, 3.0)] {
        sample.scene.lane_reference = Some(lane);
        let l = scene_labels(&sample).unwrap();
        assert!(l[..5].iter().all(|y| y.is_nan()) && l[5..].iter().all(|v| v.is_finite()), "{l:?}");
    }
    // Statistics and the loss leave the missing labels out.
    let mut labels = vec![[1.0f32; N_LABELS], [3.0; N_LABELS], [f32::NAN; N_LABELS]];
    labels[2][5] = 5.0;
    let stats = SceneStats::fit(&labels).unwrap();
    assert_eq!((stats.mean[0], stats.std[0]), (2.0, 1.0));
    assert_eq!(stats.mean[5], 3.0);
    let device = Device::flex();
    let pred = Tensor::<2>::from_data(TensorData::new(vec![0.0f32; 4], [2, 2]), &device);
    let loss = masked_mse(pred, &[1.0, f32::NAN, 3.0, f32::NAN], &device).into_scalar::<f32>();
    assert_eq!(loss, 5.0, "(1² + 3²) / 2 labels");
}

#[test]
fn a_bad_config_is_an_error_not_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("v.toml");
    std::fs::write(&file, "preset = \"nope\"\n").unwrap();
    assert!(VisionPretrainConfig::resolve("tiny", Some(&file), &[]).is_err());
    assert!(VisionPretrainConfig::resolve("tiny", None, &["nope=1".into()]).unwrap_err().contains("unknown key"));
    assert!(VisionPretrainConfig::resolve("tiny", None, &["center_weight=-1".into()]).is_err());
}

fn config(data: &Path) -> VisionPretrainConfig {
    let sets = [format!("data=\"{}\"", data.display()), "save_every=1".into()];
    VisionPretrainConfig::resolve("debug", None, &sets).unwrap()
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

#[test]
fn resume_is_exact_and_bc_starts_from_the_pretrained_tower() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    common::dataset(&data);
    let cfg = config(&data);
    let (straight, split) = (tmp.path().join("straight"), tmp.path().join("split"));
    let a = train(&cfg, &straight, false, None, false).unwrap();
    assert_eq!(train(&cfg, &split, false, Some(2), false).unwrap().steps, 2);
    let b = train(&cfg, &split, true, None, false).unwrap();
    assert_eq!((a.steps, b.steps, a.final_train_loss), (4, 4, b.final_train_loss));
    let file = |run: &Path, name: &str| std::fs::read(latest(run).unwrap().unwrap().join(name)).unwrap();
    for name in ["model.safetensors", "scene_head.bpk"] {
        assert!(file(&straight, name) == file(&split, name), "resumed {name} differs from the straight run's");
    }
    let evals = std::fs::read_to_string(straight.join("metrics.jsonl")).unwrap();
    assert!(evals.contains("eval/r2/lane_y_40m"), "{evals}");

    // BC from the written model: the tower and projector are the pre-trained ones, the backbone is
    // the structural init the pre-training started from (it gets no gradient there).
    let device = Device::flex();
    let mut bc = TrainConfig::resolve("debug", None, &[format!("data=\"{}\"", data.display())]).unwrap();
    bc.finetune = "full".into();
    let scratch = pidrive_train::init::initial_model(&bc, &device).unwrap();
    bc.init_checkpoint = Some(model_path(&straight).unwrap());
    bc.freeze_vision = true;
    let started = pidrive_train::init::initial_model(&bc, &device).unwrap();
    // The checkpoint BC starts from (the latest; `best/` may be an earlier one).
    let written = model_path(&straight).unwrap();
    let trained = pidrive_train::checkpoint::load_policy(written.parent().unwrap(), &device).unwrap().model;
    assert_eq!(values(started.vision.position_embedding.val()), values(trained.vision.position_embedding.val()));
    assert_eq!(values(started.projector.weight.val()), values(trained.projector.weight.val()));
    assert_ne!(
        values(started.vision.position_embedding.val()),
        values(scratch.vision.position_embedding.val()),
        "pre-training did not move the tower"
    );
    assert_eq!(
        values(started.backbone.layers[0].q_proj.weight.val()),
        values(scratch.backbone.layers[0].q_proj.weight.val()),
        "the backbone moved during vision pre-training"
    );
    assert_eq!(values(started.embed_tokens.val()), values(scratch.embed_tokens.val()), "state-bin rows differ");
}
