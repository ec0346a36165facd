//! Closed-loop Flow-GRPO (`mode = "closed_loop"`, DESIGN.md §5.5): the rewards come from the
//! policy's own driving in the synthetic world instead of a scored chunk against a recorded
//! clip.
//!
//! One step:
//! 1. `routes_per_step` routes from a pool of *training* route seeds (`RouteSplit::Train`; the
//!    validation and test seeds are never drawn), each driven `group_size` times from the same
//!    start state, all in one lockstep drive. At every replanning the policy samples its chunk
//!    at temperature `drive_noise_scale + exploration_sigma` (the deployed policy's noise plus
//!    exploration); each copy of a route draws its own noise.
//! 2. Each rollout's return is the strict score's terms made dense ([`rollout_return`]):
//!    route completion, minus the time on an oncoming lane, plus comfort, minus a penalty for
//!    each infraction that ends a route (collision, leaving the road, route deviation).
//! 3. Advantages are standardised within each route's group and shared by every decision of the
//!    rollout (Flow-GRPO's one advantage per trajectory: the score is a route-level quantity —
//!    completion and the infractions are known at the end — so returns-to-go would need a
//!    per-step reward the benchmark does not define, and would credit the last decisions
//!    before a crash with all of it).
//!
//!    Or, `cl_advantage = "branch"`, per-decision advantages from branched rollouts: the
//!    deployed policy drives each route once (the trunk), `cl_branches_per_route` of its
//!    decisions are drawn, and at each `group_size` copies repeat the trunk (same noise) up to
//!    it, each then samples its own chunk at the exploration temperature and executes it for
//!    `cl_branch_hold_s` (a coherent manoeuvre: at 10 Hz one replanning executes only 0.1 s of
//!    its chunk), and drives on at the deployed temperature to the route's end (or for
//!    `cl_branch_horizon_s`).
//!    The copies differ only from that decision, so the group's return differences are that
//!    decision's doing; it alone takes the advantage (DESIGN.md §5.5).
//! 4. `decisions_per_update` decisions with a non-zero advantage are drawn; the update is the
//!    open-loop trainer's: the flow-loss surrogate on each decision's chunk with K shared (t, ε)
//!    draws, θ_old's and the reference's surrogates once, then `epochs` of the PPO-clipped
//!    objective + β·KL.
//!
//! Validation drives `val_routes` validation routes at `drive_noise_scale`; the strict driving
//! score picks `best/`.

use crate::data::step_rng;
use crate::grpo::{GrpoConfig, GrpoTrainer, StepMetrics};
use crate::rollout::group_advantages;
use anyhow::{Result, bail};
use burn::module::Module;
use pidrive_core::kinematics::DT_S;
use pidrive_core::scene::{Command, EgoState};
use pidrive_eval::closed_loop::{
    Branch, ClosedLoopSummary, Decision, DriveConfig, Driver, Route, RouteResult, RouteSplit, benchmark_routes, drive,
    drive_recorded,
};
use pidrive_model::policy::{Policy, PolicyInput, observation};
use rand::seq::SliceRandom;
use std::path::PathBuf;
use std::time::Instant;

/// Streams of `data::step_rng`.
const ROUTE_STREAM: u64 = 13;
const DECISION_STREAM: u64 = 14;
const BRANCH_STREAM: u64 = 15;

/// The seed of step `step`'s rollouts' noise.
fn rollout_seed(cfg: &GrpoConfig, step: usize) -> u64 {
    cfg.seed ^ (step as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15)
}

/// `n` decision ticks (multiples of `exec`) in ticks `[from, len)` of a drive of `len` ticks,
/// one drawn in each of `n` equal shares of its decisions there (fewer where it made fewer
/// than `n`), in order. `from = 0`: the whole drive.
pub fn branch_ticks(from: usize, len: usize, exec: usize, n: usize, rng: &mut impl rand::Rng) -> Vec<usize> {
    let (first, end) = (from.div_ceil(exec), len.div_ceil(exec));
    let decisions = end.saturating_sub(first);
    let n = n.min(decisions);
    (0..n)
        .map(|k| {
            let (lo, hi) = (k * decisions / n, (k + 1) * decisions / n);
            (first + rng.random_range(lo..hi)) * exec
        })
        .collect()
}

/// The first tick a trunk of `len` ticks branches from: `len − window` where the trunk ended
/// in an infraction (a collision, leaving the road or the route) and `window > 0` (ticks), so
/// that every branch explores the decisions that led to it; else 0, the whole drive.
pub fn branch_from(r: &RouteResult, len: usize, window: usize) -> usize {
    let failed = r.collision_vehicle || r.collision_static || r.off_road || r.route_deviation;
    if failed && window > 0 { len.saturating_sub(window) } else { 0 }
}

/// The return's weights (`GrpoConfig`'s `cl_*` keys).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReturnWeights {
    pub progress: f64,
    pub wrong_lane: f64,
    pub comfort: f64,
    pub collision: f64,
    pub off_road: f64,
    pub deviation: f64,
}

/// A rollout's return: `progress·RC − wrong_lane·(fraction of time on an oncoming lane) +
/// comfort·(fraction of comfortable steps; 0 when undefined) − collision·[any collision] −
/// off_road·[left the road] − deviation·[left the route corridor]`.
pub fn rollout_return(r: &RouteResult, w: &ReturnWeights) -> f64 {
    let flag = |b: bool| b as u8 as f64;
    let comfort = if r.comfort.is_finite() { r.comfort } else { 0.0 };
    w.progress * r.route_completion - w.wrong_lane * r.wrong_lane_fraction + w.comfort * comfort
        - w.collision * flag(r.collision_vehicle || r.collision_static)
        - w.off_road * flag(r.off_road)
        - w.deviation * flag(r.route_deviation)
}

/// A decision kept for the update: what the policy saw, its normalised chunk, its rollout.
struct Recorded {
    rollout: usize,
    rgb: Vec<u8>,
    prev_rgb: Option<Vec<u8>>,
    state: EgoState,
    command: Command,
    actions: Vec<f32>,
}

/// The closed-loop drives' settings: a lockstep drive of `routes` at `rate_hz`, `seed` seeding
/// the policy's noise.
pub fn drive_config(cfg: &GrpoConfig, routes: usize, split: RouteSplit, seed: u64) -> DriveConfig {
    DriveConfig {
        routes,
        seed,
        split,
        rate_hz: cfg.cl_rate_hz,
        duration_s: cfg.cl_duration_s,
        ..DriveConfig::default()
    }
}

impl GrpoConfig {
    /// The pool of training routes closed-loop GRPO draws from (training route seeds only).
    pub fn training_routes(&self) -> Vec<Route> {
        benchmark_routes(&drive_config(self, self.cl_route_pool, RouteSplit::Train, self.seed))
    }

    /// The validation routes of every closed-loop evaluation.
    pub fn validation_routes(&self) -> Vec<Route> {
        benchmark_routes(&drive_config(self, self.cl_val_routes, RouteSplit::Val, self.cl_val_route_seed))
    }

    pub fn return_weights(&self) -> ReturnWeights {
        ReturnWeights {
            progress: self.cl_w_progress,
            wrong_lane: self.cl_w_wrong_lane,
            comfort: self.cl_w_comfort,
            collision: self.cl_penalty_collision,
            off_road: self.cl_penalty_off_road,
            deviation: self.cl_penalty_deviation,
        }
    }
}

impl GrpoTrainer {
    /// The current policy (no autodiff) sampling at `noise_scale`.
    fn driving_policy(&self, noise_scale: f64) -> Policy {
        Policy {
            model: self.model.valid(),
            norm: self.norm.clone(),
            dir: PathBuf::new(),
            noise_scale: noise_scale as f32,
        }
    }

    /// One closed-loop GRPO step (the module docs give the parts).
    pub(crate) fn closed_loop_step(
        &mut self,
        step: usize,
        optim: &mut burn::optim::ModuleOptimizer,
    ) -> Result<StepMetrics> {
        let cfg = self.cfg.clone();
        let g = cfg.group_size;
        let mut m = StepMetrics::default();
        let t0 = Instant::now();
        let mut pool: Vec<usize> = (0..self.routes.len()).collect();
        pool.shuffle(&mut step_rng(cfg.seed, ROUTE_STREAM, step as u64));
        let routes: Vec<Route> = pool[..cfg.routes_per_step].iter().map(|&i| self.routes[i].clone()).collect();
        let (results, decisions) = if cfg.cl_advantage == "branch" {
            self.branched_rollouts(step, &routes, &mut m)?
        } else {
            let copies: Vec<Route> = routes.iter().flat_map(|r| std::iter::repeat_n(r.clone(), g)).collect();
            self.drive_rollouts(step, &copies, &[])?
        };
        let rollout_s = t0.elapsed().as_secs_f64();
        let returns: Vec<f64> = results.iter().map(|r| rollout_return(r, &cfg.return_weights())).collect();
        if let Some(bad) = returns.iter().find(|r| !r.is_finite()) {
            bail!("step {step}: a return is {bad}");
        }
        let adv = group_advantages(&returns, g, cfg.adv_eps);
        log_rollouts(&mut m, &results, &returns, &adv, g, decisions.len());
        let floor = if cfg.cl_positive_advantages_only { 0.0 } else { f64::NEG_INFINITY };
        let kept = |a: f64| a.abs() > 1e-9 && a > floor;
        let mut useful: Vec<usize> = (0..decisions.len()).filter(|&i| kept(adv[decisions[i].rollout])).collect();
        useful.shuffle(&mut step_rng(cfg.seed, DECISION_STREAM, step as u64));
        useful.truncate(cfg.decisions_per_update);
        useful.sort_unstable();
        m.push("cl/decisions_trained", useful.len() as f64);
        let adv_min = useful.iter().map(|&i| adv[decisions[i].rollout]).fold(f64::INFINITY, f64::min);
        if adv_min.is_finite() {
            m.push("cl/adv_trained_min", adv_min);
        }
        let t1 = Instant::now();
        let u = if useful.is_empty() {
            crate::grpo::UpdateStats { lr: cfg.lr_at(step), ..Default::default() }
        } else {
            let inputs: Vec<PolicyInput> = useful
                .iter()
                .map(|&i| {
                    let d = &decisions[i];
                    PolicyInput { rgb: &d.rgb, prev_rgb: d.prev_rgb.as_deref(), state: d.state, command: d.command }
                })
                .collect();
            let obs = observation(&inputs, &self.model, &self.norm, &self.device)?;
            let actions: Vec<f32> = useful.iter().flat_map(|&i| decisions[i].actions.iter().copied()).collect();
            let dec_adv: Vec<f64> = useful.iter().map(|&i| adv[decisions[i].rollout]).collect();
            let scene_of: Vec<usize> = (0..useful.len()).collect();
            self.update_on(step, &obs, &scene_of, &actions, &dec_adv, optim)?
        };
        u.log(&mut m, cfg.epochs);
        m.push("train/rollout_routes_per_s", results.len() as f64 / rollout_s);
        m.push("train/update_decisions_per_s", useful.len() as f64 / t1.elapsed().as_secs_f64().max(1e-9));
        Ok(m)
    }

    /// The step's lockstep drive of `routes` (a branched one where `branches` is not empty):
    /// every route copy's result and the decisions that get an advantage — every policy
    /// decision, or a branch copy's exploring one.
    fn drive_rollouts(
        &self,
        step: usize,
        routes: &[Route],
        branches: &[Branch],
    ) -> Result<(Vec<RouteResult>, Vec<Recorded>)> {
        let cfg = &self.cfg;
        let noise_scale = if branches.is_empty() { cfg.cl_drive_noise_scale + cfg.cl_exploration_sigma } else { 1.0 };
        let policy = self.driving_policy(noise_scale);
        let drive_cfg = DriveConfig {
            branches: branches.to_vec(),
            ..drive_config(cfg, routes.len(), RouteSplit::Train, rollout_seed(cfg, step))
        };
        let mut decisions = Vec::new();
        let mut record = |d: Decision| -> Result<()> {
            if branches.get(d.route_pos).is_some_and(|b| b.tick != d.tick) {
                return Ok(());
            }
            let actions = self.norm.normalise_actions(d.chunk);
            decisions.push(Recorded {
                rollout: d.route_pos,
                rgb: d.rgb.to_vec(),
                prev_rgb: d.prev_rgb.map(<[u8]>::to_vec),
                state: d.state,
                command: d.command,
                actions,
            });
            Ok(())
        };
        let (results, _) =
            drive_recorded(&Driver::Policy(&policy), routes, &drive_cfg, &self.inner, &mut |_| Ok(()), &mut record)?;
        Ok((results, decisions))
    }

    /// `cl_advantage = "branch"`: the deployed policy drives each route once (the trunk);
    /// `cl_branches_per_route` of its decisions are drawn, one in each equal share of the
    /// trunk's drive (of its last `cl_branch_before_failure_s` where that is set and the trunk
    /// ended in an infraction); at each, `group_size` copies of the route repeat the trunk up
    /// to that decision, explore there, and drive on to the route's end (or
    /// `cl_branch_horizon_s`).
    /// Every copy of one branch is a group, and its exploring decision the one that gets the
    /// advantage.
    fn branched_rollouts(
        &self,
        step: usize,
        routes: &[Route],
        m: &mut StepMetrics,
    ) -> Result<(Vec<RouteResult>, Vec<Recorded>)> {
        let cfg = &self.cfg;
        let trunk_cfg = drive_config(cfg, routes.len(), RouteSplit::Train, rollout_seed(cfg, step));
        let (trunk, _) =
            drive(&Driver::Policy(&self.driving_policy(cfg.cl_drive_noise_scale)), routes, &trunk_cfg, &self.inner)?;
        m.push("cl/trunk_driving_score", trunk.iter().map(|r| r.driving_score).sum::<f64>() / trunk.len() as f64);
        let ticks = |s: f64| (s / DT_S).round() as usize;
        let exec = trunk_cfg.steps_per_replan();
        let mut rng = step_rng(cfg.seed, BRANCH_STREAM, step as u64);
        let (mut copies, mut branches) = (Vec::new(), Vec::new());
        let window = ticks(cfg.cl_branch_before_failure_s);
        let mut before_failure = 0;
        for (j, (route, r)) in routes.iter().zip(&trunk).enumerate() {
            let len = ticks(r.driven_s);
            let from = branch_from(r, len, window);
            before_failure += (from > 0) as usize;
            for tick in branch_ticks(from, len, exec, cfg.cl_branches_per_route, &mut rng) {
                let b = Branch {
                    group: j,
                    tick,
                    base_scale: cfg.cl_drive_noise_scale as f32,
                    explore_scale: (cfg.cl_drive_noise_scale + cfg.cl_exploration_sigma) as f32,
                    hold_ticks: ticks(cfg.cl_branch_hold_s).max(1),
                    end_tick: match ticks(cfg.cl_branch_horizon_s) {
                        0 => usize::MAX,
                        h => tick + h,
                    },
                };
                copies.extend(std::iter::repeat_n(route.clone(), cfg.group_size));
                branches.extend(std::iter::repeat_n(b, cfg.group_size));
            }
        }
        m.push("cl/branches", (copies.len() / cfg.group_size) as f64);
        m.push("cl/trunks_branched_before_failure", before_failure as f64);
        self.drive_rollouts(step, &copies, &branches)
    }

    /// The `eval/*` line of step `step` and its selection score (−strict driving score).
    pub(crate) fn closed_loop_eval_line(&self, step: usize) -> Result<(serde_json::Value, f64)> {
        let s = self.evaluate_closed_loop()?;
        Ok((eval_json(step, &s), -s.driving_score))
    }

    /// The current policy on the validation routes at the deployed temperature.
    pub fn evaluate_closed_loop(&self) -> Result<ClosedLoopSummary> {
        let cfg = &self.cfg;
        let policy = self.driving_policy(cfg.cl_drive_noise_scale);
        let drive_cfg = drive_config(cfg, self.val_routes.len(), RouteSplit::Val, cfg.cl_val_route_seed);
        Ok(drive(&Driver::Policy(&policy), &self.val_routes, &drive_cfg, &self.inner)?.1)
    }
}

/// The rollouts' metrics: the return and its within-route spread, the strict score's terms, and
/// the largest |mean advantage| of a group (0 up to rounding).
fn log_rollouts(
    m: &mut StepMetrics,
    results: &[RouteResult],
    returns: &[f64],
    adv: &[f64],
    g: usize,
    decisions: usize,
) {
    let n = results.len() as f64;
    let mean = |f: &dyn Fn(&RouteResult) -> f64| results.iter().map(f).sum::<f64>() / n;
    m.push("reward/total", returns.iter().sum::<f64>() / n);
    m.push("reward/group_std", crate::rollout::mean_group_std(returns, g));
    m.push("cl/driving_score", mean(&|r| r.driving_score));
    m.push("cl/route_completion", mean(&|r| r.route_completion));
    m.push("cl/collision", mean(&|r| (r.collision_vehicle || r.collision_static) as u8 as f64));
    m.push("cl/off_road", mean(&|r| r.off_road as u8 as f64));
    m.push("cl/route_deviation", mean(&|r| r.route_deviation as u8 as f64));
    m.push("cl/wrong_lane_time", mean(&|r| r.wrong_lane_fraction));
    m.push("cl/decisions", decisions as f64);
    let worst = adv.chunks(g).map(|grp| (grp.iter().sum::<f64>() / grp.len() as f64).abs()).fold(0.0, f64::max);
    m.push("cl/adv_group_mean_max", worst);
}

/// The `eval/*` line of a closed-loop evaluation.
pub fn eval_json(step: usize, s: &ClosedLoopSummary) -> serde_json::Value {
    serde_json::json!({
        "step": step,
        "eval/driving_score": s.driving_score,
        "eval/driving_score_lo": s.driving_score_ci95[0],
        "eval/driving_score_hi": s.driving_score_ci95[1],
        "eval/route_completion": s.route_completion,
        "eval/collision": s.collision_vehicle + s.collision_static,
        "eval/off_road": s.off_road,
        "eval/route_deviation": s.route_deviation,
        "eval/timeout": s.timeout,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn result(rc: f64, wrong_lane: f64, comfort: f64, collision: bool, off_road: bool, deviation: bool) -> RouteResult {
        RouteResult {
            route: 0,
            kind: "bend".into(),
            night: false,
            route_completion: rc,
            collision_vehicle: collision,
            collision_static: false,
            off_road,
            timeout: false,
            completed: false,
            penalty: 1.0,
            driving_score: 0.0,
            driving_score_b2d: 0.0,
            route_deviation: deviation,
            at_fault_collision: collision,
            wrong_lane_count: 0,
            wrong_lane_fraction: wrong_lane,
            driven_s: 5.0,
            comfort,
            jerk_rms_mps3: 0.0,
            mean_speed_mps: 5.0,
            frames: Vec::new(),
        }
    }

    /// Only a trunk that ended in an infraction branches in its last `window` ticks.
    #[test]
    fn a_failed_trunk_branches_from_its_last_seconds_and_a_clean_one_from_its_start() {
        let clean = result(1.0, 0.0, 1.0, false, false, false);
        let crashed = result(0.6, 0.0, 1.0, true, false, false);
        assert_eq!(branch_from(&clean, 100, 30), 0);
        assert_eq!(branch_from(&crashed, 100, 0), 0, "a zero window is off");
        assert_eq!(branch_from(&crashed, 100, 30), 70);
        assert_eq!(branch_from(&result(0.6, 0.0, 1.0, false, true, false), 100, 30), 70);
        assert_eq!(branch_from(&result(0.6, 0.0, 1.0, false, false, true), 100, 30), 70);
        assert_eq!(branch_from(&crashed, 20, 30), 0, "a window longer than the drive is the drive");
    }

    /// A hand-built rollout's return is the formula with the config's weights.
    #[test]
    fn the_return_of_a_hand_built_rollout_is_the_formula() {
        let w = GrpoConfig::default().return_weights();
        let r = result(0.8, 0.1, 0.9, true, false, false);
        let expected = w.progress * 0.8 - w.wrong_lane * 0.1 + w.comfort * 0.9 - w.collision;
        assert!((rollout_return(&r, &w) - expected).abs() < 1e-12);
        // Every infraction costs its own penalty; an undefined comfort counts 0.
        let r = result(0.5, 0.0, f64::NAN, false, true, true);
        let expected = w.progress * 0.5 - w.off_road - w.deviation;
        assert!((rollout_return(&r, &w) - expected).abs() < 1e-12);
        // A clean full drive beats a crash at the same completion.
        assert!(
            rollout_return(&result(1.0, 0.0, 1.0, false, false, false), &w)
                > rollout_return(&result(1.0, 0.0, 1.0, true, false, false), &w)
        );
    }
}
