//! Flow-GRPO on the `debug` preset: the ratio and KL identities, exact resume, the safety rail.

use burn::prelude::*;
use pidrive_model::prompt::BuiltinVocab;
use pidrive_train::checkpoint::latest;
use pidrive_train::data::{BatchOptions, assemble, step_rng};
use pidrive_train::grpo::{GrpoConfig, GrpoTrainer, resolve_curvature_weight, train};
use pidrive_train::rollout::{FlowDraws, surrogate};
use std::path::Path;

mod common;
use common::{fixture, metric_rows, post_sets};

fn config(data: &Path, init: &Path, extra: &[&str]) -> GrpoConfig {
    let mut sets = post_sets(data, init);
    sets.push("group_size=3".into());
    sets.extend(extra.iter().map(|s| s.to_string()));
    GrpoConfig::resolve(None, &sets).unwrap()
}

#[test]
fn at_the_old_policy_the_ratio_is_exactly_one_and_at_the_reference_the_kl_is_zero() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, bc) = fixture(tmp.path());
    // The surrogate weights the curvature channel 4× (as the demo's BC): the identities hold
    // for the weighted loss too.
    let trainer = GrpoTrainer::new(&config(&data, &bc, &["curvature_loss_weight=4"])).unwrap();
    assert_eq!(trainer.channel_weights, Some([0.4, 1.6]));
    let w = trainer.channel_weights.as_ref().map(|w| w.as_slice());
    let opts = BatchOptions::plain((1.5, 1.0));
    let host = assemble(
        &trainer.train,
        &[0, 1],
        &trainer.model.cfg,
        &trainer.norm,
        &BuiltinVocab::new(),
        &opts,
        &mut step_rng(1, 2, 3),
    )
    .unwrap();
    let (h, d) = (trainer.model.cfg.action_horizon, trainer.model.cfg.action_dim);
    // Three candidates per scene: arbitrary chunks (the GT, perturbed).
    let scene_of = [0usize, 0, 0, 1, 1, 1];
    let actions: Vec<f32> = scene_of
        .iter()
        .enumerate()
        .flat_map(|(c, &s)| {
            host.actions[s * h * d..(s + 1) * h * d].iter().map(move |a| a + 0.1 * c as f32).collect::<Vec<_>>()
        })
        .collect();
    let draws = FlowDraws::sample(scene_of.len(), 2, h * d, (1.5, 1.0), &mut step_rng(4, 5, 6)).unwrap();
    // θ = θ_old: the old surrogate (a frozen copy) against the trained model's.
    let obs = host.observation(&trainer.device);
    let old = surrogate(&trainer.model.clone().no_grad(), &obs, &scene_of, &actions, &draws, w);
    let new = surrogate(&trainer.model, &obs, &scene_of, &actions, &draws, w);
    let old_l: Vec<f32> = old.loss.try_into_vec_as().unwrap();
    let new_l: Vec<f32> = new.loss.clone().try_into_vec_as().unwrap();
    let ratios: Vec<f32> = old_l.iter().zip(&new_l).map(|(o, n)| (o - n).exp()).collect();
    assert!(ratios.iter().all(|r| *r == 1.0), "ratios at θ = θ_old: {ratios:?}");
    assert!(old_l.iter().all(|l| l.is_finite() && *l > 0.0));
    // KL to the reference, which the model still equals: both estimators are exactly zero.
    let reference = surrogate(&trainer.reference, &obs, &scene_of, &actions, &draws, w);
    let v_ref = reference.velocity;
    let kl_velocity = (new.velocity - v_ref).square().mean().into_scalar::<f32>();
    let l_ref = reference.loss;
    let rho = new.loss - l_ref;
    let kl_k3 = (rho.clone().exp() - rho - 1.0).mean().into_scalar::<f32>();
    assert_eq!((kl_velocity, kl_k3), (0.0, 0.0));
    // The weighted loss is the channels' losses mixed by the weights: L(0.4, 1.6) = 0.2·L(2, 0)
    // + 0.8·L(0, 2) per candidate.
    let per = |w: [f32; 2]| -> Vec<f32> {
        surrogate(&trainer.reference, &obs, &scene_of, &actions, &draws, Some(&w)).loss.try_into_vec_as().unwrap()
    };
    let (accel, curv, mixed) = (per([2.0, 0.0]), per([0.0, 2.0]), per([0.4, 1.6]));
    for ((a, c), m) in accel.iter().zip(&curv).zip(&mixed) {
        assert!((0.2 * a + 0.8 * c - m).abs() <= 1e-5 * m.abs().max(1e-3), "{a} {c} {m}");
    }
}

#[test]
fn the_surrogates_curvature_weight_is_the_inits_unless_set() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, bc) = fixture(tmp.path());
    let dir = pidrive_train::checkpoint::resolve(&bc).unwrap();
    let text = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    let trained = text.parse::<toml::Table>().unwrap()["curvature_loss_weight"].as_float().unwrap();
    assert_eq!(resolve_curvature_weight(0.0, &bc).unwrap(), trained);
    assert_eq!(resolve_curvature_weight(4.0, &bc).unwrap(), 4.0);
    // A checkpoint whose config has no such key (an imported or untrained policy) weighs 1.
    std::fs::write(dir.join("config.toml"), "preset = \"debug\"\n").unwrap();
    assert_eq!(resolve_curvature_weight(0.0, &bc).unwrap(), 1.0);
}

/// `log_ratio_scale`: the first epoch's ratio is 1 whatever the scale; the second epoch's
/// log-ratios grow with it (Adam's first step is nearly invariant to the gradient's scale, so
/// by about the scale itself), and the clip binds.
#[test]
fn the_log_ratio_scale_multiplies_the_log_ratio_and_makes_the_clip_bind() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, bc) = fixture(tmp.path());
    let step = |name: &str, extra: &[&str]| {
        let run = tmp.path().join(name);
        let sets = [&["steps=1", "eval_every=100"][..], extra].concat();
        train(&config(&data, &bc, &sets), &run, false, None, false).unwrap();
        metric_rows(&run).into_iter().find(|r| r.get("reward/total").is_some()).expect("a step line")
    };
    let first = step("one-epoch", &["epochs=1", "log_ratio_scale=1000"]);
    assert_eq!(first["grpo/max_abs_log_ratio"].as_f64(), Some(0.0), "{first}");
    let (plain, scaled) = (step("plain", &["epochs=2"]), step("scaled", &["epochs=2", "log_ratio_scale=1000"]));
    let dev = |r: &serde_json::Value| r["grpo/max_abs_log_ratio"].as_f64().unwrap();
    assert!(dev(&plain) > 0.0 && dev(&scaled) > 100.0 * dev(&plain), "{plain} {scaled}");
    assert!(scaled["grpo/clip_frac"].as_f64().unwrap() > plain["grpo/clip_frac"].as_f64().unwrap(), "{plain} {scaled}");
}

#[test]
fn two_steps_then_resume_to_four_equals_four_straight_and_every_term_is_logged() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, bc) = fixture(tmp.path());
    let cfg = config(&data, &bc, &["exploration=\"sde\""]);
    let (straight, split) = (tmp.path().join("straight"), tmp.path().join("split"));
    let a = train(&cfg, &straight, false, None, false).unwrap();
    assert_eq!(train(&cfg, &split, false, Some(2), false).unwrap().steps, 2);
    let b = train(&cfg, &split, true, None, false).unwrap();
    assert_eq!((a.steps, b.steps), (4, 4));
    let weights = |run: &Path| std::fs::read(latest(run).unwrap().unwrap().join("model.safetensors")).unwrap();
    assert!(weights(&straight) == weights(&split), "resumed weights differ from the straight run's");
    assert_eq!(a.final_reward, b.final_reward);
    let rows = metric_rows(&split);
    let steps: Vec<u64> =
        rows.iter().filter(|r| r.get("reward/total").is_some()).map(|r| r["step"].as_u64().unwrap()).collect();
    assert_eq!(steps, vec![1, 2, 3, 4]);
    let keys = [
        "reward/dac",
        "reward/ttc",
        "reward/comfort",
        "reward/progress",
        "reward/cmd",
        "reward/ref",
        "reward/total",
        "grpo/kl",
        "grpo/clip_frac",
        "train/grad_norm",
        "train/lr",
        "train/rollout_scenes_per_s",
        "train/update_scenes_per_s",
    ];
    for row in rows.iter().filter(|r| r.get("reward/total").is_some()) {
        for k in keys {
            assert!(row[k].as_f64().is_some_and(f64::is_finite), "{k} missing or non-finite in {row}");
        }
    }
    // The BC start is evaluated at step 0, then every eval_every steps.
    let evals: Vec<u64> =
        rows.iter().filter(|r| r.get("eval/ade").is_some()).map(|r| r["step"].as_u64().unwrap()).collect();
    assert_eq!(evals, vec![0, 2, 4]);
    // `best/` is the best of these evaluations by validation reward, the initial policy (step 0)
    // among the candidates, and it is there from the start.
    let reward = |r: &serde_json::Value| r["eval/reward"].as_f64().unwrap();
    let best = rows.iter().filter(|r| r.get("eval/ade").is_some()).fold(None::<&serde_json::Value>, |best, r| {
        if best.is_none_or(|b| reward(r) > reward(b)) { Some(r) } else { best }
    });
    let best_step = best.unwrap()["step"].as_u64().unwrap() as usize;
    assert_eq!((a.best_step, b.best_step), (Some(best_step), Some(best_step)));
    let stopped = tmp.path().join("stopped");
    train(&cfg, &stopped, false, Some(0), false).unwrap();
    assert!(stopped.join("best/model.safetensors").exists(), "no best/ before the first update");
    // The run moved the policy: the KL is positive after the first update.
    assert!(rows.iter().filter(|r| r["step"].as_u64() > Some(1)).any(|r| r["grpo/kl"].as_f64().unwrap_or(0.0) > 0.0));
    // A GRPO checkpoint loads as a policy.
    pidrive_train::checkpoint::load_policy(&split, &Device::flex()).unwrap();
}

#[test]
fn a_non_finite_loss_stops_the_run_and_keeps_the_last_good_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, bc) = fixture(tmp.path());
    let cfg = config(&data, &bc, &[]);
    let run = tmp.path().join("grpo");
    train(&cfg, &run, false, Some(2), false).unwrap();
    let good = latest(&run).unwrap().unwrap();
    let before = std::fs::read(good.join("model.safetensors")).unwrap();
    // Poison the frozen reference: its velocity, hence the KL and the loss, become NaN.
    let init = pidrive_train::checkpoint::resolve(&bc).unwrap().join("model.safetensors");
    let mut map = pidrive_model::weights::read_safetensors(&init).unwrap();
    let key = map.keys().find(|k| k.starts_with("action_out_proj.weight")).unwrap().clone();
    map.get_mut(&key).unwrap().1[0] = f32::NAN;
    pidrive_model::weights::Export { tensors: map }.save(&init).unwrap();
    let err = format!("{:#}", train(&cfg, &run, true, None, false).unwrap_err());
    assert!(err.contains("NaN") && err.contains("last good checkpoint"), "{err}");
    assert_eq!(latest(&run).unwrap().unwrap(), good);
    assert!(std::fs::read(good.join("model.safetensors")).unwrap() == before);
}
