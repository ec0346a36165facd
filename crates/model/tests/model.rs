//! The model's guarantees, checked on the `debug` preset with every weight random (zero adaRMS gates
//! would make the expert an identity and hide prefix bugs).

use burn::module::{Module, ModuleVisitor, Param};
use burn::prelude::*;
use burn::tensor::{Distribution, Gradients};
use pidrive_model::finetune::{Finetune, param_table};
use pidrive_model::prompt::{BuiltinVocab, Tokenizer, prompt_text};
use pidrive_model::weights::{Weights, WeightsError, read_safetensors};
use pidrive_model::{Observation, Pi05, Pi05Config};

fn model(device: &Device) -> Pi05 {
    Pi05::new(&Pi05Config::debug(), &Weights::random_all(7, device)).unwrap()
}

/// Two rows: the second has a masked image; both prompts are padded.
fn observation(cfg: &Pi05Config, device: &Device, seed: u64) -> Observation {
    device.seed(seed);
    let s = cfg.vision.image_size;
    let vocab = BuiltinVocab::new();
    let rows = [prompt_text("turn left", &[0.1, -0.4, 0.0, 0.7]), prompt_text("follow lane", &[0.9, 0.0, 0.2, -0.3])];
    let toks: Vec<_> = rows.iter().map(|r| vocab.encode_padded(r, cfg.max_tokens).unwrap()).collect();
    Observation {
        images: vec![Tensor::<4>::random([2, 3, s, s], Distribution::Uniform(-1.0, 1.0), device)],
        image_masks: vec![vec![true, false]],
        tokens: toks.iter().map(|t| t.ids.clone()).collect(),
        token_mask: toks.iter().map(|t| t.mask.clone()).collect(),
    }
}

fn actions_like(cfg: &Pi05Config, device: &Device) -> Tensor<3> {
    Tensor::<3>::random([2, cfg.action_horizon, cfg.action_dim], Distribution::Normal(0.0, 1.0), device)
}

fn max_abs_diff(a: Tensor<3>, b: Tensor<3>) -> f32 {
    (a - b).abs().max().into_scalar::<f32>()
}

#[test]
fn sampling_with_the_prefix_cache_equals_recomputing_the_prefix() {
    let device = Device::flex();
    let m = model(&device);
    let obs = observation(&m.cfg, &device, 1);
    let noise = actions_like(&m.cfg, &device);
    let cached = m.sample_actions(&obs, noise.clone(), 4);
    let recomputed = m.sample_actions_uncached(&obs, noise, 4);
    let scale = recomputed.clone().abs().max().into_scalar::<f32>();
    let diff = max_abs_diff(cached, recomputed);
    assert!(diff <= 1e-5 * scale.max(1.0), "cached vs uncached differ by {diff} (scale {scale})");
}

#[test]
fn the_prefix_never_sees_the_actions() {
    let device = Device::flex();
    let m = model(&device);
    let obs = observation(&m.cfg, &device, 2);
    let x = actions_like(&m.cfg, &device);
    let bumped = x.clone().slice_assign([0..2, 5..6, 0..2], Tensor::<3>::full([2, 1, 2], 3.0, &device));
    let (v1, p1) = m.forward_velocity(&obs, x, &[0.3, 0.8]);
    let (v2, p2) = m.forward_velocity(&obs, bumped, &[0.3, 0.8]);
    // Valid prefix rows only: a padding row attends to nothing valid and, as in the reference
    // (additive −2.4e38 mask), averages every key; nothing downstream reads it.
    let pad = m.embed_prefix(&obs).pad;
    let valid: Vec<f32> = pad.iter().flatten().map(|v| *v as u32 as f32).collect();
    let [b, l, _] = p1.dims();
    let mask = Tensor::<1>::from_data(TensorData::new(valid, [b * l]), &device).reshape([b, l, 1]);
    assert_eq!(max_abs_diff(p1 * mask.clone(), p2 * mask), 0.0, "valid prefix outputs changed with an action token");
    assert!(max_abs_diff(v1, v2) > 1e-4, "the actions do not influence the velocity at all");
}

#[test]
fn padding_tokens_and_masked_images_change_nothing() {
    let device = Device::flex();
    let m = model(&device);
    let obs = observation(&m.cfg, &device, 3);
    let x = actions_like(&m.cfg, &device);
    let (v, _) = m.forward_velocity(&obs, x.clone(), &[0.5, 0.5]);
    // Different ids under the padding mask.
    let mut other = obs.clone();
    for (ids, mask) in other.tokens.iter_mut().zip(&other.token_mask) {
        for (id, valid) in ids.iter_mut().zip(mask) {
            if !valid {
                *id = 7;
            }
        }
    }
    let (v_pad, _) = m.forward_velocity(&other, x.clone(), &[0.5, 0.5]);
    assert!(max_abs_diff(v.clone(), v_pad) < 1e-6);
    // Different pixels in the masked image (row 1).
    let s = m.cfg.vision.image_size;
    let mut masked = obs.clone();
    masked.images[0] =
        masked.images[0].clone().slice_assign([1..2, 0..3, 0..s, 0..s], Tensor::<4>::ones([1, 3, s, s], &device));
    let (v_img, _) = m.forward_velocity(&masked, x.clone(), &[0.5, 0.5]);
    assert!(max_abs_diff(v.clone(), v_img) < 1e-6);
    // The same change in a visible image does change the output.
    let mut seen = obs.clone();
    seen.images[0] =
        seen.images[0].clone().slice_assign([0..1, 0..3, 0..s, 0..s], Tensor::<4>::ones([1, 3, s, s], &device));
    let (v_seen, _) = m.forward_velocity(&seen, x, &[0.5, 0.5]);
    assert!(max_abs_diff(v, v_seen) > 1e-4);
}

struct GradCheck<'a> {
    grads: &'a Gradients,
    path: Vec<String>,
    with_grad: Vec<String>,
    zero_grad: Vec<String>,
    frozen_with_grad: Vec<String>,
    frozen: usize,
}

impl ModuleVisitor for GradCheck<'_> {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.push(name.into());
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val();
        let name = self.path.join(".");
        let grad = t.grad(self.grads);
        if t.is_require_grad() {
            match grad {
                Some(g) if g.clone().abs().max().into_scalar::<f32>() > 0.0 => self.with_grad.push(name),
                Some(_) => self.zero_grad.push(name),
                None => self.zero_grad.push(format!("{name} (none)")),
            }
        } else {
            self.frozen += 1;
            if grad.is_some() {
                self.frozen_with_grad.push(name);
            }
        }
    }
}

#[test]
fn gradients_reach_every_trainable_parameter_and_no_frozen_one() {
    let device = Device::flex().autodiff();
    let cfg = Pi05Config::debug();
    let m = Pi05::new(&cfg, &Weights::random_all(3, &device))
        .unwrap()
        .prepare_finetune(&Finetune::Lora { rank: 4, alpha: 8.0 }, 0);
    println!("{}", param_table(&m.param_groups(), &Finetune::Lora { rank: 4, alpha: 8.0 }));
    let obs = observation(&cfg, &device, 4);
    let loss = m.compute_loss(&obs, actions_like(&cfg, &device), actions_like(&cfg, &device), &[0.4, 0.9]).mean();
    let grads = loss.backward();
    let mut check = GradCheck {
        grads: &grads,
        path: vec![],
        with_grad: vec![],
        zero_grad: vec![],
        frozen_with_grad: vec![],
        frozen: 0,
    };
    m.visit(&mut check);
    println!("trainable with gradient: {}, frozen: {}", check.with_grad.len(), check.frozen);
    // LoRA's A gets an exactly zero gradient at init (B = 0 multiplies it). The last backbone
    // layer's query, output and MLP projections only produce prefix outputs, which the action
    // loss never reads (only its keys and values reach the expert): their adapters get no
    // gradient, exactly as in the reference.
    let last = cfg.paligemma.depth - 1;
    let dead = |n: &str| {
        ["q_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]
            .iter()
            .any(|p| n.starts_with(&format!("backbone.layers.{last}.{p}.lora")))
    };
    let unexpected_zero: Vec<_> = check.zero_grad.iter().filter(|n| !n.contains("lora.a") && !dead(n)).collect();
    assert!(unexpected_zero.is_empty(), "trainable parameters without gradient: {unexpected_zero:?}");
    assert!(check.frozen_with_grad.is_empty(), "frozen parameters with gradient: {:?}", check.frozen_with_grad);
    // debug: 2 layers × 7 adapted projections, less the 5 dead ones of the last layer.
    assert_eq!(check.with_grad.iter().filter(|n| n.contains("lora.b")).count(), 14 - 5);
    // The frozen backbone: per layer 7 weights + 2 norms, the final norm, and the embedding.
    assert_eq!(check.frozen, 2 * 9 + 1 + 1);
}

#[test]
fn saved_weights_load_back_to_the_same_model_and_mismatches_are_listed() {
    let device = Device::flex();
    let cfg = Pi05Config::debug();
    let m = model(&device).prepare_finetune(&Finetune::Lora { rank: 2, alpha: 4.0 }, 5);
    let obs = observation(&cfg, &device, 6);
    let noise = actions_like(&cfg, &device);
    let before = m.sample_actions(&obs, noise.clone(), 3);
    let dir = std::env::temp_dir().join(format!("pidrive-model-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("model.safetensors");
    m.export().save(&path).unwrap();
    let reloaded = Pi05::new(&cfg, &Pi05::checkpoint_file(&path, &device).unwrap()).unwrap();
    assert!(max_abs_diff(before, reloaded.sample_actions(&obs, noise, 3)) < 1e-5);

    // The tied embedding under its untied name loads too (LeRobot #2307).
    let mut map = read_safetensors(&path).unwrap();
    let emb = map.remove(pidrive_model::pi05::EMBED_KEY).unwrap();
    map.insert(pidrive_model::pi05::EMBED_ALIAS_KEY.into(), emb);
    assert!(Pi05::new(&cfg, &Pi05::checkpoint_weights(map.clone(), &device)).is_ok());

    // A missing and an unexpected key are both named.
    map.remove("action_out_proj.bias");
    map.insert("action_out_proj.extra".into(), (vec![1], vec![0.0]));
    let err = Pi05::new(&cfg, &Pi05::checkpoint_weights(map, &device)).unwrap_err();
    assert!(matches!(err, WeightsError::Mismatch { .. }));
    let text = err.to_string();
    assert!(
        text.contains("missing (1): action_out_proj.bias") && text.contains("unexpected (1): action_out_proj.extra"),
        "{text}"
    );
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn parameter_groups_add_up_to_the_config_count() {
    let device = Device::flex();
    let cfg = Pi05Config::debug();
    let groups = model(&device).param_groups();
    let counted: usize = groups.values().sum();
    assert_eq!(counted, cfg.param_counts().total(), "{groups:?}");
}

/// Rows `rows` of an observation (repeats allowed).
fn select_rows(obs: &Observation, rows: &[usize]) -> Observation {
    let device = obs.images[0].device();
    let idx = Tensor::<1, Int>::from_data(
        TensorData::new(rows.iter().map(|&r| r as i64).collect::<Vec<_>>(), [rows.len()]),
        &device,
    );
    Observation {
        images: obs.images.iter().map(|i| i.clone().select(0, idx.clone())).collect(),
        image_masks: obs.image_masks.iter().map(|m| rows.iter().map(|&r| m[r]).collect()).collect(),
        tokens: rows.iter().map(|&r| obs.tokens[r].clone()).collect(),
        token_mask: rows.iter().map(|&r| obs.token_mask[r].clone()).collect(),
    }
}

#[test]
fn the_flow_loss_builds_no_prefix_tail_and_freezing_it_changes_no_gradient() {
    let device = Device::flex().autodiff();
    let cfg = Pi05Config::debug();
    let m = Pi05::new(&cfg, &Weights::random_all(5, &device)).unwrap();
    let obs = observation(&cfg, &device, 6);
    let (a, e, t) = (actions_like(&cfg, &device), actions_like(&cfg, &device), [0.3f32, 0.7]);
    let (with_prefix, _) = m.compute_loss_with_prefix(&obs, a.clone(), e.clone(), &t);
    let plain = m.compute_loss(&obs, a.clone(), e.clone(), &t);
    assert_eq!(max_abs_diff(with_prefix, plain.clone()), 0.0, "the prefix outputs changed the flow loss");
    let check = |model: &Pi05, loss: Tensor<3>| {
        let grads = loss.mean().backward();
        let mut check = GradCheck {
            grads: &grads,
            path: vec![],
            with_grad: vec![],
            zero_grad: vec![],
            frozen_with_grad: vec![],
            frozen: 0,
        };
        model.visit(&mut check);
        (check.with_grad, check.zero_grad, check.frozen_with_grad, check.frozen)
    };
    let full = check(&m, plain);
    // What only the prefix outputs read: the last layer after its attention, the final norm.
    let last = cfg.paligemma.depth - 1;
    let tail: Vec<String> =
        ["o_proj.weight", "post_attention_layernorm.weight", "gate_proj.weight", "up_proj.weight", "down_proj.weight"]
            .iter()
            .map(|p| format!("backbone.layers.{last}.{p} (none)"))
            .chain(["backbone.norm.weight (none)".to_string()])
            .collect();
    for name in &tail {
        assert!(full.1.contains(name), "{name} is read by the flow loss: {:?}", full.1);
    }
    let frozen = m.clone().freeze_prefix_tail();
    let after = check(&frozen, frozen.compute_loss(&obs, a, e, &t));
    assert_eq!(after.3, full.3 + tail.len());
    assert_eq!(after.0, full.0, "freezing the tail changed which parameters train");
    assert!(after.2.is_empty());
    assert!(!after.1.iter().any(|n| n.ends_with("(none)")), "untrained leaves left: {:?}", after.1);
}

#[test]
fn the_flow_loss_on_a_shared_prefix_equals_the_full_forward_values_and_gradients() {
    let device = Device::flex().autodiff();
    let m = model(&device);
    let obs = observation(&m.cfg, &device, 4);
    let rows = [0usize, 0, 1, 0, 1, 1];
    let (h, d) = (m.cfg.action_horizon, m.cfg.action_dim);
    let actions = Tensor::<3>::random([rows.len(), h, d], Distribution::Normal(0.0, 1.0), &device);
    let noise = Tensor::<3>::random([rows.len(), h, d], Distribution::Normal(0.0, 1.0), &device);
    let t = [0.9f32, 0.2, 0.5, 0.05, 0.7, 1.0];
    let full = m.compute_loss(&select_rows(&obs, &rows), actions.clone(), noise.clone(), &t);
    let cache = m.prefix_cache(&obs).select(&rows);
    let (v, u) = m.flow_on_cache(&cache, actions, noise, &t);
    let shared = (u - v).square();
    let scale = full.clone().abs().max().into_scalar::<f32>();
    let diff = max_abs_diff(full.clone(), shared.clone());
    assert!(diff <= 1e-5 * scale.max(1.0), "shared-prefix loss differs by {diff} (scale {scale})");

    // The gradient reaches the backbone (through the cached keys/values) and matches.
    let grad_of = |loss: Tensor<3>| {
        let grads: Gradients = loss.sum().backward();
        let q = &m.backbone.layers[0].q_proj.weight;
        q.val().grad(&grads).expect("the backbone gets a gradient")
    };
    let (g_full, g_shared) = (grad_of(full), grad_of(shared));
    let gscale = g_full.clone().abs().max().into_scalar::<f32>();
    let gdiff = (g_full - g_shared).abs().max().into_scalar::<f32>();
    assert!(gscale > 0.0 && gdiff <= 1e-4 * gscale, "backbone gradients differ by {gdiff} (scale {gscale})");
}

#[test]
fn the_noise_scale_multiplies_the_draw_and_zero_makes_sampling_deterministic() {
    use pidrive_model::policy::{ModelNorm, Policy};
    let device = Device::flex();
    let mut policy = Policy::new(model(&device), ModelNorm::nominal(), Default::default());
    let cfg = policy.model.cfg.clone();
    let obs = observation(&cfg, &device, 1);
    let (h, d) = (cfg.action_horizon, cfg.action_dim);
    let a: Vec<f32> = (0..2 * h * d).map(|i| ((i * 7919) % 13) as f32 / 6.0 - 1.0).collect();
    let b: Vec<f32> = a.iter().map(|x| 0.3 - 0.5 * x).collect();
    // The model's own sampler from the given noise (the same seeded weights), un-normalised.
    let reference = model(&device);
    let direct = |noise: Vec<f32>| -> Vec<Vec<[f64; 2]>> {
        let t = Tensor::<3>::from_data(TensorData::new(noise, [2, h, d]), &device);
        let out: Vec<f32> = reference.sample_actions(&obs, t, cfg.num_steps).try_into_vec_as().unwrap();
        out.chunks(h * d).map(|row| ModelNorm::nominal().unnormalise_actions(row)).collect()
    };
    let max_diff = |x: &[Vec<[f64; 2]>], y: &[Vec<[f64; 2]>]| {
        x.iter()
            .flatten()
            .zip(y.iter().flatten())
            .map(|(p, q)| (p[0] - q[0]).abs().max((p[1] - q[1]).abs()))
            .fold(0.0, f64::max)
    };

    assert!(
        max_diff(&policy.sample(&obs, a.clone(), &device).unwrap(), &direct(a.clone())) < 1e-9,
        "scale 1 is the sampler"
    );
    assert!(
        max_diff(&policy.sample(&obs, a.clone(), &device).unwrap(), &policy.sample(&obs, b.clone(), &device).unwrap())
            > 1e-3,
        "different draws, different chunks"
    );
    policy.noise_scale = 0.5;
    let half: Vec<f32> = a.iter().map(|x| 0.5 * x).collect();
    assert!(max_diff(&policy.sample(&obs, a.clone(), &device).unwrap(), &direct(half)) < 1e-9);
    policy.noise_scale = 0.0;
    let za = policy.sample(&obs, a.clone(), &device).unwrap();
    assert_eq!(za, policy.sample(&obs, b, &device).unwrap(), "at noise scale 0 the draw does not matter");
    assert!(max_diff(&za, &direct(vec![0.0; 2 * h * d])) < 1e-9, "…it is the ODE from zero noise");
    let err = policy.sample(&obs, a[..h * d + 1].to_vec(), &device).unwrap_err().to_string();
    assert!(err.contains("is not B ×"), "{err}");
}

#[test]
fn the_prompt_holds_the_state_channels_its_stats_name_and_old_stats_read_as_all_four() {
    use pidrive_core::scene::{Command, EgoState};
    use pidrive_model::policy::{ModelNorm, prompt_for_state, prompt_with_channels};
    let state = EgoState { speed_mps: 9.0, accel_mps2: -0.7, curvature_per_m: 0.01, yaw_rate_radps: 0.09 };
    let norm = ModelNorm::nominal();
    let full = prompt_for_state(&state, Command::FollowLane, &norm);
    let bins = |text: &str| text.split("State: ").nth(1).unwrap().split(';').next().unwrap().to_string();
    assert_eq!(bins(&full).split(' ').count(), 4, "{full}");
    let speed_only = ModelNorm { prompt_state_channels: 1, ..norm.clone() };
    let short = prompt_for_state(&state, Command::FollowLane, &speed_only);
    assert_eq!(bins(&short), bins(&full).split(' ').next().unwrap(), "{short} vs {full}");
    assert_eq!(short, prompt_with_channels(&state, Command::FollowLane, &norm, 1));
    // All four channels is not written, so stats saved before the key existed read and hash alike.
    let text = serde_json::to_string(&norm).unwrap();
    assert!(!text.contains("prompt_state_channels"));
    assert_eq!(serde_json::from_str::<ModelNorm>(&text).unwrap(), norm);
    let round = serde_json::to_string(&speed_only).unwrap();
    assert_eq!(serde_json::from_str::<ModelNorm>(&round).unwrap().prompt_state_channels, 1);
}

#[test]
fn a_two_frame_policy_reads_the_earlier_frame_and_masks_a_missing_one() {
    use pidrive_core::scene::{Command, EgoState};
    use pidrive_model::policy::{ModelNorm, Policy, PolicyInput, observation};
    let device = Device::flex();
    let policy_of = |num_images| {
        let cfg = Pi05Config { num_images, ..Pi05Config::debug() };
        Policy::new(
            Pi05::new(&cfg, &Weights::random_all(3, &device)).unwrap(),
            ModelNorm::nominal(),
            Default::default(),
        )
    };
    let s = Pi05Config::debug().vision.image_size;
    let (now, bright, dark) = (vec![40u8; s * s * 3], vec![220u8; s * s * 3], vec![90u8; s * s * 3]);
    let state = EgoState::from_array([6.0, 0.1, 0.0, 0.0]);
    let input = |prev| PolicyInput { rgb: &now, prev_rgb: prev, state, command: Command::FollowLane };
    let rows = [input(Some(&bright)), input(Some(&dark)), input(None)];
    let (h, d) = (Pi05Config::debug().action_horizon, Pi05Config::debug().action_dim);
    let noise: Vec<f32> = (0..3 * h * d).map(|i| ((i % (h * d)) as f32 * 0.37).sin()).collect();
    let two = policy_of(2);
    let obs = observation(&rows, &two.model, &two.norm, &device).unwrap();
    assert_eq!(obs.images.len(), 2);
    assert_eq!(obs.image_masks, vec![vec![true; 3], vec![true, true, false]]);
    let chunks = two.sample(&obs, noise.clone(), &device).unwrap();
    let differ = |a: &[[f64; 2]], b: &[[f64; 2]]| {
        a.iter().zip(b).any(|(x, y)| (x[0] - y[0]).abs() > 1e-6 || (x[1] - y[1]).abs() > 1e-7)
    };
    assert!(differ(&chunks[0], &chunks[1]), "the earlier frame changes nothing");
    // A masked earlier frame's pixels are not read.
    let mut other = obs.clone();
    other.images[1] =
        other.images[1].clone().slice_assign([2..3, 0..3, 0..s, 0..s], Tensor::<4>::ones([1, 3, s, s], &device));
    assert!(!differ(&two.sample(&other, noise.clone(), &device).unwrap()[2], &chunks[2]));
    // A one-frame policy ignores it.
    let one = policy_of(1);
    let obs = observation(&rows, &one.model, &one.norm, &device).unwrap();
    assert_eq!(obs.images.len(), 1);
    let chunks = one.sample(&obs, noise, &device).unwrap();
    assert!(!differ(&chunks[0], &chunks[1]) && !differ(&chunks[0], &chunks[2]));
}
