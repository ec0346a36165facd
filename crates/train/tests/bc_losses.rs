//! The BC losses on the `debug` preset: several flow draws on one prefix are the plain loss of
//! the repeated batch; the meta-action head's loss has its closed form at uniform logits and
//! trains the vision tower, not the expert; the scene-label loss reads the backbone, never the expert.

#[allow(dead_code)] // the fixtures the other post-training tests use
mod common;

use burn::optim::GradientsParams;
use burn::prelude::*;
use pidrive_model::prompt::BuiltinVocab;
use pidrive_model::{Pi05, Weights};
use pidrive_train::bc::{all_draws, batch_loss};
use pidrive_train::data::{
    BatchOptions, HostBatch, LoadedSample, ModelNorm, assemble, load_split, meta_words, step_rng,
};
use rand::SeedableRng;

/// A split of `data` loaded at the model's image size, and its normalisation stats.
fn prepared(model: &Pi05, data: &std::path::Path) -> (Vec<LoadedSample>, ModelNorm) {
    let prepared = load_split(data, "train", model.cfg.vision.image_size, None).unwrap();
    let samples: Vec<_> = prepared.iter().map(|p| p.sample.clone()).collect();
    let norm = ModelNorm::fit(&samples).unwrap();
    (prepared, norm)
}

fn batch(model: &Pi05, data: &std::path::Path) -> HostBatch {
    let (prepared, norm) = prepared(model, data);
    let opts = BatchOptions::plain((1.5, 1.0));
    assemble(&prepared, &[0, 1, 2], &model.cfg, &norm, &BuiltinVocab::new(), &opts, &mut step_rng(0, 9, 0)).unwrap()
}

fn model(device: &Device) -> Pi05 {
    Pi05::new(&pidrive_model::Pi05Config::debug(), &Weights::random(3, device)).unwrap()
}

/// A debug model and a batch of three clips from a fresh data set (the directory lives as long
/// as the returned guard).
fn model_and_batch() -> (tempfile::TempDir, Device, Pi05, HostBatch) {
    let tmp = tempfile::tempdir().unwrap();
    common::dataset(tmp.path());
    let device = Device::flex();
    let model = model(&device);
    let b = batch(&model, tmp.path());
    (tmp, device, model, b)
}

#[test]
fn several_flow_draws_equal_the_plain_loss_of_the_repeated_batch() {
    let (_tmp, device, model, b) = model_and_batch();
    let rng = || rand_chacha::ChaCha8Rng::seed_from_u64(11);

    // One draw is exactly the model's own flow-matching loss.
    let one = batch_loss(&model, &b, 1, false, (1.5, 1.0), &mut rng(), &device).unwrap();
    let plain = model.compute_loss(&b.observation(&device), b.actions(&device), b.noise(&device), &b.time).mean();
    assert_eq!(one.flow.into_scalar::<f32>(), plain.into_scalar::<f32>());
    assert!(one.meta.is_none());

    // Three draws on one cached prefix = the full forward on the batch repeated three times.
    let three = batch_loss(&model, &b, 3, false, (1.5, 1.0), &mut rng(), &device).unwrap().flow.into_scalar::<f32>();
    let (noise, time) = all_draws(&b, 3, (1.5, 1.0), &mut rng()).unwrap();
    assert_eq!(time[..3], b.time[..], "draw 0 is the batch's own");
    let repeat = |v: &Vec<f32>| -> Vec<f32> { (0..3).flat_map(|_| v.iter().copied()).collect() };
    let big = HostBatch {
        images: repeat(&b.images),
        tokens: (0..3).flat_map(|_| b.tokens.clone()).collect(),
        token_mask: (0..3).flat_map(|_| b.token_mask.clone()).collect(),
        actions: repeat(&b.actions),
        noise,
        time,
        commands: (0..3).flat_map(|_| b.commands.clone()).collect(),
        meta_words: (0..3).flat_map(|_| b.meta_words.clone()).collect(),
        ..b.clone()
    };
    let want = model
        .compute_loss(&big.observation(&device), big.actions(&device), big.noise(&device), &big.time)
        .mean()
        .into_scalar::<f32>();
    assert!((three - want).abs() <= 1e-5 * want.abs(), "3 cached draws {three} vs repeated batch {want}");
    assert_ne!(three, one_value(&model, &b, &device), "extra draws must change the estimate");
}

fn one_value(model: &Pi05, b: &HostBatch, device: &Device) -> f32 {
    model.compute_loss(&b.observation(device), b.actions(device), b.noise(device), &b.time).mean().into_scalar::<f32>()
}

#[test]
fn the_meta_loss_is_two_ln3_at_uniform_logits_and_trains_vision_not_the_expert() {
    let tmp = tempfile::tempdir().unwrap();
    common::dataset(tmp.path());
    let device = Device::flex().autodiff();
    let vocab = BuiltinVocab::new();
    // The six meta-action words share one embedding row: every logit is equal.
    let w = pidrive_model::Pi05Config::debug().paligemma.width;
    let mut m = model(&device);
    for word in ["left", "straight", "right", "go", "keep", "stop"] {
        m = m.with_token_rows(vocab.id(word) as usize, &vec![0.25; w]);
    }
    let b = batch(&m, tmp.path());
    let prepared = load_split(tmp.path(), "train", m.cfg.vision.image_size, None).unwrap();
    for (i, ids) in b.meta_words.iter().enumerate() {
        assert_eq!(*ids, meta_words(&prepared[i].sample).map(|w| vocab.id(w)), "targets of sample {i}");
    }
    let losses = batch_loss(&m, &b, 1, true, (1.5, 1.0), &mut step_rng(0, 4, 0), &device).unwrap();
    let meta = losses.meta.expect("asked for");
    let value = meta.clone().into_scalar::<f32>() as f64;
    assert!((value - 2.0 * 3f64.ln()).abs() < 1e-5, "uniform logits give 2·ln 3, got {value}");

    // Its gradient reaches the vision tower and the backbone, and never the action expert.
    let grads = GradientsParams::from_grads(meta.backward(), &m);
    let mass2 = |p: &burn::module::Param<Tensor<2>>| {
        grads.get::<2>(p.id).map_or(0.0, |g| g.abs().sum().into_scalar::<f32>() as f64)
    };
    let patch = grads.get::<4>(m.vision.patch_weight.id).map_or(0.0, |g| g.abs().sum().into_scalar::<f32>() as f64);
    assert!(patch > 0.0, "no meta-loss gradient at the vision patch embedding");
    assert!(mass2(&m.projector.weight) > 0.0 && mass2(&m.backbone.layers[0].gate_proj.weight) > 0.0);
    assert_eq!(mass2(&m.action_out_proj.weight), 0.0);
    assert_eq!(mass2(&m.expert.layers[0].gate_proj.weight), 0.0);
}

#[test]
fn meta_words_name_where_the_car_goes_and_how_its_speed_changes() {
    let tmp = tempfile::tempdir().unwrap();
    common::dataset(tmp.path());
    let prepared = load_split(tmp.path(), "train", 32, None).unwrap();
    let mut s = prepared[0].sample.clone();
    let set = |s: &mut pidrive_core::sample::Sample, y_end: f64, accel: f64| {
        s.future.last_mut().unwrap().y = y_end;
        for a in &mut s.actions {
            a[0] = accel;
        }
    };
    set(&mut s, 3.0, -1.0);
    assert_eq!(meta_words(&s), ["left", "stop"]);
    set(&mut s, -1.6, 0.5);
    assert_eq!(meta_words(&s), ["right", "go"]);
    set(&mut s, 1.4, 0.1);
    assert_eq!(meta_words(&s), ["straight", "keep"]);
    // Just past each threshold.
    set(&mut s, -1.4, -0.41);
    assert_eq!(meta_words(&s), ["straight", "stop"]);
}

#[test]
fn the_scene_loss_regresses_the_labels_from_the_backbone_and_never_trains_the_expert() {
    let tmp = tempfile::tempdir().unwrap();
    common::dataset(tmp.path());
    let device = Device::flex().autodiff();
    let m = model(&device);
    let b = batch(&m, tmp.path());
    let losses = batch_loss(&m, &b, 1, false, (1.5, 1.0), &mut step_rng(0, 4, 0), &device).unwrap();
    let prefix_out = losses.prefix_out.expect("one draw keeps the prefix outputs");
    let head = pidrive_train::scene::scene_head(0, m.cfg.paligemma.width, &device).unwrap();
    // With a zero head the loss is the mean square of the targets.
    let zero = pidrive_model::nn::Linear {
        weight: burn::module::Param::from_tensor(head.weight.val().zeros_like()),
        bias: None,
        lora: None,
    };
    let labels: Vec<f32> = (0..b.batch_size() * pidrive_train::scene::N_LABELS).map(|i| (i % 5) as f32 - 2.0).collect();
    let want = labels.iter().map(|v| v * v).sum::<f32>() / labels.len() as f32;
    let at_zero = pidrive_train::bc::scene_loss(&zero, prefix_out.clone(), &b, &labels, &device).into_scalar::<f32>();
    assert!((at_zero - want).abs() < 1e-5, "{at_zero} vs {want}");

    let loss = pidrive_train::bc::scene_loss(&head, prefix_out, &b, &labels, &device);
    let grads = GradientsParams::from_grads(loss.backward(), &m);
    let mass2 = |p: &burn::module::Param<Tensor<2>>| {
        grads.get::<2>(p.id).map_or(0.0, |g| g.abs().sum().into_scalar::<f32>() as f64)
    };
    assert!(mass2(&m.projector.weight) > 0.0 && mass2(&m.backbone.layers[0].q_proj.weight) > 0.0);
    assert_eq!(mass2(&m.action_in_proj.weight), 0.0);
    assert_eq!(mass2(&m.expert.layers[0].gate_proj.weight), 0.0);
}

#[test]
fn color_jitter_changes_only_the_colours_and_is_identity_at_unit_factors() {
    use pidrive_train::data::{color_jitter, jitter_with};
    // A 2 × 2 image, CHW in [−1, 1]: red, green, blue, grey.
    let image: Vec<f32> = vec![1.0, -1.0, -1.0, 0.0, -1.0, 1.0, -1.0, 0.0, -1.0, -1.0, 1.0, 0.0];
    let mut same = image.clone();
    jitter_with(&mut same, 1.0, 1.0, 1.0);
    for (a, b) in same.iter().zip(&image) {
        assert!((a - b).abs() < 1e-6, "unit factors changed {b} to {a}");
    }
    // Saturation 0 makes every pixel its grey; brightness 0.5 halves every value in [0, 1].
    let mut grey = image.clone();
    jitter_with(&mut grey, 1.0, 1.0, 0.0);
    for px in 0..4 {
        assert!((grey[px] - grey[4 + px]).abs() < 1e-6 && (grey[px] - grey[8 + px]).abs() < 1e-6);
    }
    let mut dark = image.clone();
    jitter_with(&mut dark, 0.5, 1.0, 1.0);
    for (d, x) in dark.iter().zip(&image) {
        assert!(((d + 1.0) / 2.0 - 0.5 * (x + 1.0) / 2.0).abs() < 1e-6);
    }
    // Random factors stay in range, and a BC batch with jitter keeps everything but the image.
    let mut rng = step_rng(0, 1, 0);
    let mut jittered = image.clone();
    color_jitter(&mut jittered, &mut rng);
    assert!(jittered.iter().all(|v| (-1.0..=1.0).contains(v)) && jittered != image);

    let tmp = tempfile::tempdir().unwrap();
    common::dataset(tmp.path());
    let model = model(&Device::flex());
    let (prepared, norm) = prepared(&model, tmp.path());
    let opts = |color_jitter| BatchOptions { color_jitter, ..BatchOptions::plain((1.5, 1.0)) };
    let make = |o: &BatchOptions| {
        assemble(&prepared, &[0, 1], &model.cfg, &norm, &BuiltinVocab::new(), o, &mut step_rng(0, 9, 0)).unwrap()
    };
    let (plain, aug) = (make(&opts(false)), make(&opts(true)));
    assert_ne!(plain.images, aug.images);
    assert_eq!((plain.tokens, plain.actions), (aug.tokens, aug.actions));
}

#[test]
fn the_curvature_weight_reweights_the_flow_loss_channels_and_keeps_its_scale() {
    use pidrive_train::bc::{batch_loss_weighted, channel_weighted_mean};
    use pidrive_train::config::TrainConfig;
    let (_tmp, device, model, b) = model_and_batch();
    let rng = || rand_chacha::ChaCha8Rng::seed_from_u64(11);

    let cfg = |w: &str| TrainConfig::resolve("debug", None, &[format!("curvature_loss_weight={w}")]);
    assert_eq!(cfg("1").unwrap().action_loss_weights(), None, "1 is the plain mean");
    assert_eq!(cfg("4").unwrap().action_loss_weights(), Some([0.4, 1.6]));
    assert!(cfg("0").is_err() && cfg("-1").is_err() && cfg("nan").is_err());

    // Per channel, by hand: mean over (B, H) of each channel, weighted, averaged over channels.
    let per = model.compute_loss(&b.observation(&device), b.actions(&device), b.noise(&device), &b.time);
    let values = per.clone().into_data().try_to_vec::<f32>().unwrap();
    let channel =
        |c: usize| values.iter().skip(c).step_by(2).map(|&x| x as f64).sum::<f64>() / (values.len() / 2) as f64;
    let (accel, curvature) = (channel(0), channel(1));
    let weighted = channel_weighted_mean(per.clone(), Some(&[0.4, 1.6])).into_scalar::<f32>() as f64;
    assert!((weighted - (0.4 * accel + 1.6 * curvature) / 2.0).abs() < 1e-5 * weighted.abs().max(1.0));
    assert_eq!(channel_weighted_mean(per.clone(), None).into_scalar::<f32>(), per.mean().into_scalar::<f32>());
    // Through the batch loss, on one draw and on several (the cached-prefix path).
    for draws in [1, 2] {
        let plain = batch_loss_weighted(&model, &b, draws, false, (1.5, 1.0), None, &mut rng(), &device).unwrap();
        let even =
            batch_loss_weighted(&model, &b, draws, false, (1.5, 1.0), Some(&[1.0, 1.0]), &mut rng(), &device).unwrap();
        let tilted =
            batch_loss_weighted(&model, &b, draws, false, (1.5, 1.0), Some(&[0.4, 1.6]), &mut rng(), &device).unwrap();
        let (p, e, t) =
            (plain.flow.into_scalar::<f32>(), even.flow.into_scalar::<f32>(), tilted.flow.into_scalar::<f32>());
        assert!((p - e).abs() <= 1e-6 * p.abs(), "{p} vs {e}");
        assert_ne!(p, t, "{draws} draws: the weights change the loss");
    }
}

#[test]
fn state_dropout_writes_the_speed_alone_and_leaves_other_batches_as_they_were() {
    let tmp = tempfile::tempdir().unwrap();
    common::dataset(tmp.path());
    let model = model(&Device::flex());
    let (prepared, norm) = prepared(&model, tmp.path());
    let vocab = BuiltinVocab::new();
    let make = |norm: &ModelNorm, state_dropout| {
        let o = BatchOptions { state_dropout, ..BatchOptions::plain((1.5, 1.0)) };
        assemble(&prepared, &[0, 1, 2, 3], &model.cfg, norm, &vocab, &o, &mut step_rng(0, 9, 0)).unwrap()
    };
    // State-bin tokens per prompt (the bins are the ids from `FIRST_BIN` on).
    let is_bin = |id: u32| (BuiltinVocab::FIRST_BIN..BuiltinVocab::SIZE as u32).contains(&id);
    let bins =
        |b: &HostBatch| -> Vec<usize> { b.tokens.iter().map(|t| t.iter().filter(|&&id| is_bin(id)).count()).collect() };
    let (plain, off, all) = (make(&norm, 0.0), make(&norm, 0.0), make(&norm, 1.0));
    assert_eq!(bins(&plain), vec![4; 4], "π0.5's prompt holds the four state channels");
    assert_eq!(bins(&all), vec![1; 4], "dropout 1 leaves the speed alone in every prompt");
    // Dropout 0 draws nothing: the noise, times and tokens are those of a run without the key.
    assert_eq!((&plain.tokens, &plain.noise, &plain.time), (&off.tokens, &off.noise, &off.time));
    // The speed bin is the first bin of the full prompt.
    let first_bin = |b: &HostBatch, i: usize| b.tokens[i].iter().copied().find(|&id| is_bin(id));
    assert!((0..4).all(|i| first_bin(&plain, i) == first_bin(&all, i)));
    // A model trained on the speed alone stores it with its stats, and every prompt follows.
    let speed_only = ModelNorm { prompt_state_channels: 1, ..norm.clone() };
    assert_eq!(bins(&make(&speed_only, 0.0)), vec![1; 4]);
    assert_eq!(make(&speed_only, 0.0).actions, plain.actions);
}

#[test]
fn keyframe_weights_favour_labels_that_depart_from_the_state_and_average_one() {
    use pidrive_train::bc::weighted_flow_mean;
    use pidrive_train::data::{KEYFRAME_STEPS, keyframe_change, keyframe_weights};
    let tmp = tempfile::tempdir().unwrap();
    common::dataset(tmp.path());
    let device = Device::flex();
    let model = model(&device);
    let (prepared, norm) = prepared(&model, tmp.path());

    // A label that continues the state's acceleration and curvature departs by 0; one that
    // brakes 3 m/s² harder over the first second departs by 3/σ_a (the curvature continues).
    let mut steady = prepared[0].sample.clone();
    let st = steady.ego_state;
    steady.actions.iter_mut().for_each(|a| *a = [st.accel_mps2, st.curvature_per_m]);
    let mut brakes = steady.clone();
    brakes.actions[..KEYFRAME_STEPS].iter_mut().for_each(|a| a[0] -= 3.0);
    assert!(keyframe_change(&steady, &norm) < 1e-6);
    let sigma_a = norm.normalise_actions(&[[1.0, 0.0]])[0] - norm.normalise_actions(&[[0.0, 0.0]])[0];
    let change = keyframe_change(&brakes, &norm);
    assert!((change - 3.0 * sigma_a as f64).abs() < 1e-4 * change, "{change} vs {}", 3.0 * sigma_a);

    // 1 + α·change, rescaled to average 1.
    let w = keyframe_weights(&[&steady, &brakes], &norm, 2.0);
    let raw = [1.0, 1.0 + 2.0 * change.min(10.0)];
    let mean = (raw[0] + raw[1]) / 2.0;
    assert!((w[0] as f64 - raw[0] / mean).abs() < 1e-6 && (w[1] as f64 - raw[1] / mean).abs() < 1e-6, "{w:?}");
    assert!(((w[0] + w[1]) / 2.0 - 1.0).abs() < 1e-6);

    // α = 0 weighs nothing (the batch is as before); α > 0 weighs every row, and the flow loss
    // is the mean of each row's loss times its weight.
    let make = |keyframe_weight| {
        let o = BatchOptions { keyframe_weight, ..BatchOptions::plain((1.5, 1.0)) };
        assemble(&prepared, &[0, 1, 2, 3], &model.cfg, &norm, &BuiltinVocab::new(), &o, &mut step_rng(0, 9, 0)).unwrap()
    };
    let (off, on) = (make(0.0), make(2.0));
    assert!(off.sample_weights.is_empty());
    assert_eq!((&off.actions, &off.noise, &off.time), (&on.actions, &on.noise, &on.time));
    assert_eq!(on.sample_weights.len(), 4);
    assert!((on.sample_weights.iter().sum::<f32>() / 4.0 - 1.0).abs() < 1e-6);
    let per = model.compute_loss(&on.observation(&device), on.actions(&device), on.noise(&device), &on.time);
    let values = per.clone().into_data().try_to_vec::<f32>().unwrap();
    let row = values.len() / 4;
    let by_hand =
        values.chunks(row).zip(&on.sample_weights).map(|(r, &w)| w as f64 * r.iter().sum::<f32>() as f64).sum::<f64>()
            / values.len() as f64;
    let got = weighted_flow_mean(per.clone(), None, &on.sample_weights).into_scalar::<f32>() as f64;
    assert!((got - by_hand).abs() < 1e-5 * by_hand.abs().max(1.0), "{got} vs {by_hand}");
    let ones = weighted_flow_mean(per.clone(), None, &[1.0; 4]).into_scalar::<f32>();
    assert!((ones - per.mean().into_scalar::<f32>()).abs() < 1e-6);
}
