//! Closed-loop Flow-GRPO on the `debug` preset: the ratio at θ_old, advantages centred per
//! route group, exact resume, and training routes apart from the validation and test routes.

use pidrive_eval::closed_loop::{DriveConfig, RouteSplit, benchmark_routes};
use pidrive_train::checkpoint::latest;
use pidrive_train::grpo::{GrpoConfig, train};
use std::collections::HashSet;
use std::path::Path;

mod common;
use common::{fixture, metric_rows};

fn config(init: &Path, extra: &[&str]) -> GrpoConfig {
    let mut sets: Vec<String> = [
        format!("init=\"{}\"", init.display()),
        "mode=\"closed_loop\"".into(),
        "steps=4".into(),
        "group_size=3".into(),
        "routes_per_step=2".into(),
        "cl_route_pool=4".into(),
        "cl_rate_hz=2.0".into(),
        "cl_duration_s=4.0".into(),
        "cl_exploration_sigma=1.0".into(),
        "decisions_per_update=6".into(),
        "flow_draws=1".into(),
        "cl_val_routes=2".into(),
        "eval_every=2".into(),
        "save_every=1".into(),
        "lr=1e-3".into(),
    ]
    .into();
    sets.extend(extra.iter().map(|s| s.to_string()));
    GrpoConfig::resolve(None, &sets).unwrap()
}

#[test]
fn at_the_old_policy_the_ratio_is_one_and_advantages_are_centred_per_route() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, bc) = fixture(tmp.path());
    let cfg = config(&bc, &["epochs=1", "steps=1"]);
    let run = tmp.path().join("grpo");
    train(&cfg, &run, false, None, false).unwrap();
    let rows = metric_rows(&run);
    let step = rows.iter().find(|r| r.get("reward/total").is_some()).expect("a step line");
    assert!(step["cl/decisions_trained"].as_f64().unwrap() > 0.0, "no decision had an advantage: {step}");
    // One epoch: the only ratio is θ_old's own, exactly 1 (log ratio 0).
    assert_eq!(step["grpo/max_abs_log_ratio"].as_f64(), Some(0.0), "{step}");
    assert!(step["cl/adv_group_mean_max"].as_f64().unwrap() < 1e-9, "{step}");
    for k in ["cl/driving_score", "cl/route_completion", "cl/collision", "reward/group_std", "grpo/kl", "train/lr"] {
        assert!(step[k].as_f64().is_some_and(f64::is_finite), "{k} missing in {step}");
    }
    // The validation routes are driven before the first step.
    assert!(rows[0]["eval/driving_score"].as_f64().is_some(), "{}", rows[0]);
}

/// Branched rollouts: one advantage per exploring decision, centred within each branch's
/// copies, and only those decisions recorded.
#[test]
fn branched_rollouts_give_each_exploring_decision_its_group_advantage() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, bc) = fixture(tmp.path());
    let sets = ["epochs=1", "steps=1", "cl_advantage=\"branch\"", "cl_branches_per_route=2", "cl_branch_horizon_s=2.0"];
    let cfg = config(&bc, &sets);
    let run = tmp.path().join("grpo");
    train(&cfg, &run, false, None, false).unwrap();
    let rows = metric_rows(&run);
    let step = rows.iter().find(|r| r.get("reward/total").is_some()).expect("a step line");
    let branches = step["cl/branches"].as_f64().unwrap();
    assert!(branches >= 2.0, "{step}");
    assert_eq!(step["cl/decisions"].as_f64(), Some(branches * 3.0), "one decision per copy: {step}");
    assert!(step["cl/decisions_trained"].as_f64().unwrap() > 0.0, "no decision had an advantage: {step}");
    assert_eq!(step["grpo/max_abs_log_ratio"].as_f64(), Some(0.0), "{step}");
    assert!(step["cl/adv_group_mean_max"].as_f64().unwrap() < 1e-9, "{step}");
    assert!(step["cl/trunk_driving_score"].as_f64().is_some_and(f64::is_finite), "{step}");
    assert!(step["cl/adv_trained_min"].as_f64().unwrap() < 0.0, "both signs are trained by default: {step}");
    assert_eq!(step["cl/trunks_branched_before_failure"].as_f64(), Some(0.0), "the window is off by default: {step}");
    // Only the better-than-the-group decisions, with the key on (and the failure window, which
    // counts the trunks it moved: at most one per route).
    let on = ["cl_positive_advantages_only=true", "cl_branch_before_failure_s=1.0"];
    let cfg = config(&bc, &[&sets[..], &on].concat());
    let run = tmp.path().join("grpo-positive");
    train(&cfg, &run, false, None, false).unwrap();
    let rows = metric_rows(&run);
    let step = rows.iter().find(|r| r.get("reward/total").is_some()).expect("a step line");
    assert!(step["cl/adv_trained_min"].as_f64().unwrap() > 0.0, "{step}");
    assert!(step["cl/trunks_branched_before_failure"].as_f64().is_some_and(|n| (0.0..=2.0).contains(&n)), "{step}");
}

/// The imitation anchor: with λ > 0 every update adds the flow loss on the data set's clips
/// (logged), and a different λ trains different weights; with λ = 0 the data set is not read.
#[test]
fn the_imitation_anchor_adds_the_flow_loss_on_the_data_sets_clips() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, bc) = fixture(tmp.path());
    let data_set = format!("data=\"{}\"", data.display());
    let weights = |run: &Path| std::fs::read(latest(run).unwrap().unwrap().join("model.safetensors")).unwrap();
    let mut trained = Vec::new();
    for (name, lambda) in [("plain", "0.0"), ("anchored", "1.0")] {
        let bc_weight = format!("cl_bc_weight={lambda}");
        let missing = "data=\"/nonexistent\"".to_string();
        let data_key = if lambda == "0.0" { &missing } else { &data_set };
        let cfg = config(&bc, &["steps=1", &bc_weight, data_key]);
        let run = tmp.path().join(name);
        train(&cfg, &run, false, None, false).unwrap();
        let rows = metric_rows(&run);
        let step = rows.iter().find(|r| r.get("reward/total").is_some()).expect("a step line");
        let anchor = step.get("grpo/anchor_loss").and_then(|v| v.as_f64());
        if lambda == "0.0" {
            assert!(anchor.is_none(), "{step}");
        } else {
            assert!(anchor.is_some_and(|a| a.is_finite() && a > 0.0), "{step}");
        }
        trained.push(weights(&run));
    }
    assert!(trained[0] != trained[1], "the anchor changed nothing");
}

/// From tick 0 (the whole drive) or from a later tick (a failed trunk's last seconds).
#[test]
fn branch_ticks_fall_one_in_each_share_of_the_drive_on_decision_ticks() {
    use pidrive_train::grpo_closed::branch_ticks;
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
    let cases = [(0, 100, 1, 4), (0, 37, 5, 3), (0, 3, 1, 8), (0, 12, 5, 4)];
    let later = [(70, 100, 1, 4), (70, 100, 5, 4), (71, 100, 5, 3), (98, 100, 1, 4)];
    for (from, len, exec, n) in cases.into_iter().chain(later) {
        for _ in 0..50 {
            let ticks = branch_ticks(from, len, exec, n, &mut rng);
            let first = from.div_ceil(exec);
            let decisions = len.div_ceil(exec) - first;
            assert_eq!(ticks.len(), n.min(decisions));
            for (k, t) in ticks.iter().enumerate() {
                assert_eq!(t % exec, 0, "{t} is not a decision tick");
                assert!((from..len).contains(t), "{t} outside [{from}, {len})");
                let share =
                    ((first + k * decisions / ticks.len()) * exec, (first + (k + 1) * decisions / ticks.len()) * exec);
                assert!((share.0..share.1).contains(t), "{t} outside share {share:?}");
            }
        }
    }
}

#[test]
fn two_closed_loop_steps_then_resume_to_four_equals_four_straight() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, bc) = fixture(tmp.path());
    let cfg = config(&bc, &[]);
    let (straight, split) = (tmp.path().join("straight"), tmp.path().join("split"));
    let a = train(&cfg, &straight, false, None, false).unwrap();
    assert_eq!(train(&cfg, &split, false, Some(2), false).unwrap().steps, 2);
    let b = train(&cfg, &split, true, None, false).unwrap();
    assert_eq!((a.steps, b.steps), (4, 4));
    let weights = |run: &Path| std::fs::read(latest(run).unwrap().unwrap().join("model.safetensors")).unwrap();
    assert!(weights(&straight) == weights(&split), "resumed weights differ from the straight run's");
    assert_eq!(a.final_reward, b.final_reward);
    let evals: Vec<u64> = metric_rows(&split)
        .iter()
        .filter(|r| r.get("eval/driving_score").is_some())
        .map(|r| r["step"].as_u64().unwrap())
        .collect();
    assert_eq!(evals, vec![0, 2, 4]);
    assert!(a.best_step.is_some());
}

#[test]
fn training_route_seeds_never_coincide_with_validation_or_test_seeds() {
    let seeds = |split: RouteSplit, seed: u64| -> HashSet<u64> {
        benchmark_routes(&DriveConfig { routes: 120, split, seed, ..DriveConfig::default() })
            .iter()
            .map(|r| r.seed)
            .collect()
    };
    for seed in [0, 1, 7] {
        let cfg = GrpoConfig { seed, cl_route_pool: 120, ..GrpoConfig::default() };
        let train: HashSet<u64> = cfg.training_routes().iter().map(|r| r.seed).collect();
        assert_eq!(train.len(), 120);
        for other in [0, 1, 7] {
            for split in [RouteSplit::Val, RouteSplit::Test] {
                assert!(
                    train.is_disjoint(&seeds(split, other)),
                    "GRPO seed {seed}: a {split:?} route (seed {other}) is a training route"
                );
            }
        }
    }
}
