//! The composite driving reward of the paper (§3.2.1, DESIGN.md §5.1), as a pure function of
//! (candidate trajectory, scene context, command, ground truth):
//!
//!   R       = 0.5·R_drive + 0.3·R_cmd + 0.2·R_ref
//!   R_drive = DAC·(5·TTC + 2·comfort + 5·progress)/12
//!   R_ref   = max(−ADE(candidate, ground truth), −3)
//!
//! Term definitions (each in [0, 1] except R_ref):
//! - DAC: fraction of waypoints (or, with `DacMode::BoxCorners`, of poses whose four ego-box
//!   corners all are) inside the drivable area.
//! - TTC: at every waypoint the ego box is projected forward at its finite-difference velocity
//!   for `ttc_horizon_s` (NAVSIM: 1 s) in 0.1 s steps against the agents' boxes at the matching
//!   times. A projected overlap counts only with agents whose centre is ahead of the ego's; an
//!   actual overlap (τ = 0) counts unless it is a rear collision — the agent's centre behind the
//!   ego's rear edge — as NAVSIM does not blame the ego for being rear-ended, while a side-swipe
//!   of a car alongside, its centre a little behind the ego's, is the ego's collision.
//!   TTC = min over waypoints of (first overlap time / horizon), 1 with no overlap, 0 for an
//!   actual collision. `ttc_binary` gives NAVSIM's 0/1 form.
//! - comfort: fraction of (step, bound) checks within the NAVSIM comfort bounds (graded, so the
//!   policy gradient sees partial improvements; NAVSIM's binary is `ComfortReport::all_ok`).
//! - progress: arc length gained along the route centreline by the candidate's final pose,
//!   over the ground truth's, clipped to [0, 1]; 1 when the ground truth gains < 5 m (NAVSIM's
//!   minimum-progress rule).
//! - R_cmd: 1 when the candidate's inferred meta-action equals the command, when the command is
//!   `drive`, or when it equals the ground truth's own meta-action (the intent was not executed
//!   within the horizon by the human either, e.g. waiting behind a stopped car before the turn);
//!   0 otherwise, also when the candidate executes the command's manoeuvre and the ground truth
//!   another one (tests/reward.rs).

use crate::geometry::{Polyline, Pose2, Vec2, wrap_angle};
use crate::kinematics::DT_S;
use crate::metrics::{ComfortBounds, ade, comfort};
use crate::scene::{Command, SceneContext};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum RewardError {
    #[error("{what} trajectory has a non-finite value at pose {index}; refusing to score it")]
    NonFinite { what: &'static str, index: usize },
    #[error("candidate has {candidate} poses but the ground truth has {ground_truth}")]
    LengthMismatch { candidate: usize, ground_truth: usize },
    #[error("{what} trajectory is empty")]
    Empty { what: &'static str },
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DacMode {
    /// The rear-axle waypoint itself must be inside (the paper's definition).
    #[default]
    Waypoints,
    /// All four corners of the ego box must be inside (NAVSIM's stricter form).
    BoxCorners,
}

/// Reward weights and term parameters; defaults are the paper's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RewardConfig {
    pub w_drive: f64,
    pub w_cmd: f64,
    pub w_ref: f64,
    /// R_ref = max(−ADE, −ref_clip_m).
    pub ref_clip_m: f64,
    pub ttc_horizon_s: f64,
    pub min_progress_m: f64,
    pub dac_mode: DacMode,
    pub comfort_bounds: ComfortBounds,
    pub meta: MetaActionThresholds,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            w_drive: 0.5,
            w_cmd: 0.3,
            w_ref: 0.2,
            ref_clip_m: 3.0,
            ttc_horizon_s: 1.0,
            min_progress_m: 5.0,
            dac_mode: DacMode::Waypoints,
            comfort_bounds: ComfortBounds::default(),
            meta: MetaActionThresholds::default(),
        }
    }
}

/// Every term, for logging (`reward/dac`, `reward/ttc`, …).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RewardTerms {
    pub dac: f64,
    pub ttc: f64,
    pub comfort: f64,
    pub progress: f64,
    pub r_drive: f64,
    pub r_cmd: f64,
    pub r_ref: f64,
    pub total: f64,
    /// An actual overlap with an agent ahead at some waypoint.
    pub collision: bool,
    /// NAVSIM's binary TTC.
    pub ttc_binary: f64,
    pub meta_action: Command,
}

impl RewardTerms {
    /// `(metric key, value)` pairs under the names the training logs use.
    pub fn log_entries(&self) -> [(&'static str, f64); 7] {
        [
            ("reward/dac", self.dac),
            ("reward/ttc", self.ttc),
            ("reward/comfort", self.comfort),
            ("reward/progress", self.progress),
            ("reward/cmd", self.r_cmd),
            ("reward/ref", self.r_ref),
            ("reward/total", self.total),
        ]
    }
}

/// Thresholds of the meta-action classifier, measured against the lane reference.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MetaActionThresholds {
    /// |heading relative to the reference| above this at the final pose is a turn (≈ 29°).
    pub turn_heading_rad: f64,
    /// |lateral offset from the reference| above this (half a 3.5 m lane) is a lane change.
    pub lane_change_offset_m: f64,
    /// Travel below this is "follow lane" whatever the shape (standing still).
    pub min_travel_m: f64,
}

impl Default for MetaActionThresholds {
    fn default() -> Self {
        Self { turn_heading_rad: 0.5, lane_change_offset_m: 1.75, min_travel_m: 2.0 }
    }
}

fn straight_reference() -> Polyline {
    Polyline::new(vec![Vec2::new(-20.0, 0.0), Vec2::new(200.0, 0.0)])
}

/// The manoeuvre a trajectory performs relative to the lane reference (the ego lane continued
/// without a manoeuvre): a bend that the lane itself makes is `follow lane`, not a turn.
pub fn infer_meta_action(traj: &[Pose2], lane_reference: Option<&Polyline>, th: &MetaActionThresholds) -> Command {
    let Some(last) = traj.last() else { return Command::FollowLane };
    let travel: f64 = std::iter::once(Vec2::default())
        .chain(traj.iter().map(|p| p.position()))
        .collect::<Vec<_>>()
        .windows(2)
        .map(|w| w[0].dist(w[1]))
        .sum();
    if travel < th.min_travel_m {
        return Command::FollowLane;
    }
    let fallback = straight_reference();
    let reference = lane_reference.filter(|r| r.points.len() >= 2).unwrap_or(&fallback);
    let proj = reference.project(last.position());
    let rel_heading = wrap_angle(last.heading - proj.heading);
    if rel_heading.abs() > th.turn_heading_rad {
        if rel_heading > 0.0 { Command::TurnLeft } else { Command::TurnRight }
    } else if proj.d_m.abs() > th.lane_change_offset_m {
        if proj.d_m > 0.0 { Command::ChangeLaneLeft } else { Command::ChangeLaneRight }
    } else {
        Command::FollowLane
    }
}

fn check(what: &'static str, traj: &[Pose2]) -> Result<(), RewardError> {
    if traj.is_empty() {
        return Err(RewardError::Empty { what });
    }
    match traj.iter().position(|p| !p.is_finite()) {
        Some(index) => Err(RewardError::NonFinite { what, index }),
        None => Ok(()),
    }
}

/// Drivable-area compliance in [0, 1].
pub fn dac(traj: &[Pose2], scene: &SceneContext, mode: DacMode) -> f64 {
    let inside = traj
        .iter()
        .filter(|p| match mode {
            DacMode::Waypoints => scene.drivable_area.contains(p.position()),
            DacMode::BoxCorners => scene.ego.footprint(**p).corners().iter().all(|c| scene.drivable_area.contains(*c)),
        })
        .count();
    inside as f64 / traj.len() as f64
}

/// Finite-difference velocity vectors at each pose (origin prepended).
fn velocities(traj: &[Pose2]) -> Vec<Vec2> {
    let mut pts = vec![Vec2::default()];
    pts.extend(traj.iter().map(|p| p.position()));
    let xs: Vec<f64> = pts.iter().map(|p| p.x).collect();
    let ys: Vec<f64> = pts.iter().map(|p| p.y).collect();
    let (vx, vy) = (crate::metrics::finite_difference(&xs, DT_S), crate::metrics::finite_difference(&ys, DT_S));
    (1..pts.len()).map(|i| Vec2::new(vx[i], vy[i])).collect()
}

/// Time-to-collision score in [0, 1], NAVSIM's binary form, and whether the ego actually collides.
pub fn ttc(traj: &[Pose2], scene: &SceneContext, horizon_s: f64) -> (f64, f64, bool) {
    let vel = velocities(traj);
    let steps = (horizon_s / DT_S).round() as usize;
    let mut min_ttc = horizon_s;
    let mut collision = false;
    for (i, pose) in traj.iter().enumerate() {
        let t_i = (i + 1) as f64 * DT_S;
        let ego_box = scene.ego.footprint(*pose);
        for k in 0..=steps {
            let tau = k as f64 * DT_S;
            // τ = 0 is always checked (an actual collision); later steps only while they could
            // still lower the minimum.
            if k > 0 && tau >= min_ttc {
                break;
            }
            let mut projected = ego_box;
            projected.centre = ego_box.centre + vel[i].scale(tau);
            let hit = scene.agents.iter().any(|agent| {
                let agent_box = agent.box_at(t_i + tau);
                let along = (agent_box.centre - projected.centre).dot(Vec2::from_angle(pose.heading));
                // A projected overlap counts with agents ahead; an actual one unless it is a rear
                // collision (the agent's centre behind the ego's rear edge: being rear-ended).
                let counts = if k == 0 { along > -ego_box.length_m / 2.0 } else { along > 0.0 };
                counts && projected.intersects(&agent_box)
            });
            if hit {
                if k == 0 {
                    collision = true;
                }
                min_ttc = min_ttc.min(tau);
                break;
            }
        }
    }
    let score = (min_ttc / horizon_s).clamp(0.0, 1.0);
    (score, if min_ttc < horizon_s { 0.0 } else { 1.0 }, collision)
}

/// Route progress ratio in [0, 1].
pub fn progress(traj: &[Pose2], ground_truth: &[Pose2], route: &Polyline, min_progress_m: f64) -> f64 {
    if route.points.len() < 2 {
        return 1.0;
    }
    let s0 = route.project(Vec2::default()).s_m;
    let gain = |t: &[Pose2]| route.project(t.last().unwrap().position()).s_m - s0;
    let gt_gain = gain(ground_truth);
    if gt_gain < min_progress_m {
        return 1.0;
    }
    (gain(traj) / gt_gain).clamp(0.0, 1.0)
}

/// Scores one candidate. Errors on NaN/inf or mismatched lengths rather than returning a score.
pub fn score(
    candidate: &[Pose2],
    scene: &SceneContext,
    command: Command,
    ground_truth: &[Pose2],
    cfg: &RewardConfig,
) -> Result<RewardTerms, RewardError> {
    check("candidate", candidate)?;
    check("ground-truth", ground_truth)?;
    if candidate.len() != ground_truth.len() {
        return Err(RewardError::LengthMismatch { candidate: candidate.len(), ground_truth: ground_truth.len() });
    }
    let dac = dac(candidate, scene, cfg.dac_mode);
    let (ttc, ttc_binary, collision) = ttc(candidate, scene, cfg.ttc_horizon_s);
    let comfort = comfort(candidate, &cfg.comfort_bounds).fraction_within;
    let progress = progress(candidate, ground_truth, &scene.route, cfg.min_progress_m);
    let r_drive = dac * (5.0 * ttc + 2.0 * comfort + 5.0 * progress) / 12.0;

    let reference = scene.lane_reference.as_ref();
    let meta_action = infer_meta_action(candidate, reference, &cfg.meta);
    let gt_meta = infer_meta_action(ground_truth, reference, &cfg.meta);
    let r_cmd = if command == Command::Drive || meta_action == command || meta_action == gt_meta { 1.0 } else { 0.0 };
    let r_ref = (-ade(candidate, ground_truth)).max(-cfg.ref_clip_m);
    let total = cfg.w_drive * r_drive + cfg.w_cmd * r_cmd + cfg.w_ref * r_ref;
    Ok(RewardTerms { dac, ttc, comfort, progress, r_drive, r_cmd, r_ref, total, collision, ttc_binary, meta_action })
}

/// Scores a group of candidates for one scene (the GRPO group).
pub fn score_group(
    candidates: &[Vec<Pose2>],
    scene: &SceneContext,
    command: Command,
    ground_truth: &[Pose2],
    cfg: &RewardConfig,
) -> Result<Vec<RewardTerms>, RewardError> {
    candidates.iter().map(|c| score(c, scene, command, ground_truth, cfg)).collect()
}
