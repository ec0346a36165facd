//! Open-loop metrics (DESIGN.md §6): displacement errors, longitudinal dynamics, comfort.
//!
//! Conventions, as invariants every report shares:
//! - Trajectories are poses 1..=N at `DT_S` in the t0 frame; errors use XY only.
//! - `L2@k s` is the distance **at** the pose k seconds ahead (index 10k−1), the nuScenes
//!   "point at N s" convention; `l2_mean_up_to` gives the UniAD/ST-P3 "mean up to N s" one.
//! - Derivatives are central finite differences at 10 Hz on the sequence with the t0 state
//!   prepended (one-sided at the ends), no filtering: speed along the heading from positions,
//!   acceleration from speed, jerk from acceleration. Model and human go through the same code,
//!   so the jerk ratio compares like with like.

use crate::geometry::{Pose2, Vec2, unwrap_angles};
use crate::kinematics::DT_S;
use serde::{Deserialize, Serialize};

/// Average displacement error (metres) over all poses.
pub fn ade(pred: &[Pose2], gt: &[Pose2]) -> f64 {
    assert_eq!(pred.len(), gt.len(), "ADE needs equal lengths");
    pred.iter().zip(gt).map(|(p, g)| p.position().dist(g.position())).sum::<f64>() / pred.len() as f64
}

/// Final displacement error (metres).
pub fn fde(pred: &[Pose2], gt: &[Pose2]) -> f64 {
    assert_eq!(pred.len(), gt.len(), "FDE needs equal lengths");
    pred.last().unwrap().position().dist(gt.last().unwrap().position())
}

/// Distance at the pose `seconds` ahead (index `round(seconds/dt) − 1`).
pub fn l2_at(pred: &[Pose2], gt: &[Pose2], seconds: f64) -> f64 {
    let i = ((seconds / DT_S).round() as usize).clamp(1, pred.len()) - 1;
    pred[i].position().dist(gt[i].position())
}

/// Mean distance over the poses up to `seconds` ahead.
pub fn l2_mean_up_to(pred: &[Pose2], gt: &[Pose2], seconds: f64) -> f64 {
    let k = ((seconds / DT_S).round() as usize).clamp(1, pred.len());
    ade(&pred[..k], &gt[..k])
}

/// Minimum ADE over several samples.
pub fn min_ade(samples: &[Vec<Pose2>], gt: &[Pose2]) -> f64 {
    samples.iter().map(|s| ade(s, gt)).fold(f64::INFINITY, f64::min)
}

/// Central finite difference of a uniformly sampled signal, one-sided at the ends.
pub fn finite_difference(x: &[f64], dt_s: f64) -> Vec<f64> {
    let n = x.len();
    if n < 2 {
        return vec![0.0; n];
    }
    (0..n)
        .map(|i| {
            if i == 0 {
                (x[1] - x[0]) / dt_s
            } else if i == n - 1 {
                (x[n - 1] - x[n - 2]) / dt_s
            } else {
                (x[i + 1] - x[i - 1]) / (2.0 * dt_s)
            }
        })
        .collect()
}

/// The kinematic profile of a 10 Hz trajectory with the t0 pose (origin) prepended.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Dynamics {
    /// Longitudinal speed (velocity projected on the heading), m/s, entries 0..=N.
    pub lon_speed_mps: Vec<f64>,
    pub lon_accel_mps2: Vec<f64>,
    pub lon_jerk_mps3: Vec<f64>,
    /// Lateral acceleration v·ψ̇, m/s².
    pub lat_accel_mps2: Vec<f64>,
    /// Magnitude of the 2-D jerk vector, m/s³.
    pub jerk_mps3: Vec<f64>,
    pub yaw_rate_radps: Vec<f64>,
    pub yaw_accel_radps2: Vec<f64>,
}

/// Finite-difference dynamics of `traj` (poses 1..=N) starting from the t0 origin.
pub fn dynamics(traj: &[Pose2], dt_s: f64) -> Dynamics {
    let mut poses = vec![Pose2::default()];
    poses.extend_from_slice(traj);
    let xs: Vec<f64> = poses.iter().map(|p| p.x).collect();
    let ys: Vec<f64> = poses.iter().map(|p| p.y).collect();
    let heading = unwrap_angles(&poses.iter().map(|p| p.heading).collect::<Vec<_>>());
    let (vx, vy) = (finite_difference(&xs, dt_s), finite_difference(&ys, dt_s));
    let (ax, ay) = (finite_difference(&vx, dt_s), finite_difference(&vy, dt_s));
    let (jx, jy) = (finite_difference(&ax, dt_s), finite_difference(&ay, dt_s));
    let lon_speed: Vec<f64> =
        (0..poses.len()).map(|i| Vec2::new(vx[i], vy[i]).dot(Vec2::from_angle(heading[i]))).collect();
    let lon_accel = finite_difference(&lon_speed, dt_s);
    let lon_jerk = finite_difference(&lon_accel, dt_s);
    let yaw_rate = finite_difference(&heading, dt_s);
    let yaw_accel = finite_difference(&yaw_rate, dt_s);
    Dynamics {
        lat_accel_mps2: lon_speed.iter().zip(&yaw_rate).map(|(v, w)| v * w).collect(),
        jerk_mps3: jx.iter().zip(&jy).map(|(a, b)| a.hypot(*b)).collect(),
        lon_speed_mps: lon_speed,
        lon_accel_mps2: lon_accel,
        lon_jerk_mps3: lon_jerk,
        yaw_rate_radps: yaw_rate,
        yaw_accel_radps2: yaw_accel,
    }
}

pub fn rms(x: &[f64]) -> f64 {
    if x.is_empty() {
        return 0.0;
    }
    (x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64).sqrt()
}

pub fn peak_abs(x: &[f64]) -> f64 {
    x.iter().fold(0.0, |m, v| m.max(v.abs()))
}

/// Longitudinal jerk RMS and peak of one trajectory.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct JerkStats {
    pub rms_mps3: f64,
    pub peak_mps3: f64,
}

pub fn longitudinal_jerk(traj: &[Pose2]) -> JerkStats {
    let d = dynamics(traj, DT_S);
    JerkStats { rms_mps3: rms(&d.lon_jerk_mps3), peak_mps3: peak_abs(&d.lon_jerk_mps3) }
}

/// Below this human jerk (m/s³) a clip's ratio is undefined (a perfectly steady cruise) and is
/// left out of the ratio statistics, and counted as such.
pub const MIN_HUMAN_JERK_MPS3: f64 = 1e-3;

/// Model/human longitudinal jerk ratio (RMS, peak) for one clip; `None` where the human's jerk
/// is below `MIN_HUMAN_JERK_MPS3`.
pub fn jerk_ratio(model: &[Pose2], human: &[Pose2]) -> Option<(f64, f64)> {
    let (m, h) = (longitudinal_jerk(model), longitudinal_jerk(human));
    (h.rms_mps3 >= MIN_HUMAN_JERK_MPS3 && h.peak_mps3 >= MIN_HUMAN_JERK_MPS3)
        .then(|| (m.rms_mps3 / h.rms_mps3, m.peak_mps3 / h.peak_mps3))
}

/// NAVSIM / nuPlan comfort bounds per 10 Hz step (DESIGN.md §6).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ComfortBounds {
    pub min_lon_accel_mps2: f64,
    pub max_lon_accel_mps2: f64,
    pub max_abs_lat_accel_mps2: f64,
    pub max_abs_jerk_mps3: f64,
    pub max_abs_lon_jerk_mps3: f64,
    pub max_abs_yaw_rate_radps: f64,
    pub max_abs_yaw_accel_radps2: f64,
}

impl Default for ComfortBounds {
    fn default() -> Self {
        // navsim/planning/simulation/planner/pdm_planner/scoring/pdm_comfort_metrics.py
        Self {
            min_lon_accel_mps2: -4.05,
            max_lon_accel_mps2: 2.40,
            max_abs_lat_accel_mps2: 4.89,
            max_abs_jerk_mps3: 8.37,
            max_abs_lon_jerk_mps3: 4.13,
            max_abs_yaw_rate_radps: 0.95,
            max_abs_yaw_accel_radps2: 1.93,
        }
    }
}

/// Which comfort checks a trajectory passes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ComfortReport {
    pub lon_accel_ok: bool,
    pub lat_accel_ok: bool,
    pub jerk_ok: bool,
    pub lon_jerk_ok: bool,
    pub yaw_rate_ok: bool,
    pub yaw_accel_ok: bool,
    /// Fraction of (step, check) pairs within bounds: the graded comfort the reward uses.
    pub fraction_within: f64,
}

impl ComfortReport {
    /// NAVSIM's binary comfort: every check passes at every step.
    pub fn all_ok(&self) -> bool {
        self.lon_accel_ok
            && self.lat_accel_ok
            && self.jerk_ok
            && self.lon_jerk_ok
            && self.yaw_rate_ok
            && self.yaw_accel_ok
    }
}

pub fn comfort(traj: &[Pose2], bounds: &ComfortBounds) -> ComfortReport {
    let d = dynamics(traj, DT_S);
    let b = bounds;
    let within_bounds: [Vec<bool>; 6] = [
        d.lon_accel_mps2.iter().map(|v| (b.min_lon_accel_mps2..=b.max_lon_accel_mps2).contains(v)).collect(),
        d.lat_accel_mps2.iter().map(|v| v.abs() <= b.max_abs_lat_accel_mps2).collect(),
        d.jerk_mps3.iter().map(|v| v.abs() <= b.max_abs_jerk_mps3).collect(),
        d.lon_jerk_mps3.iter().map(|v| v.abs() <= b.max_abs_lon_jerk_mps3).collect(),
        d.yaw_rate_radps.iter().map(|v| v.abs() <= b.max_abs_yaw_rate_radps).collect(),
        d.yaw_accel_radps2.iter().map(|v| v.abs() <= b.max_abs_yaw_accel_radps2).collect(),
    ];
    let ok = within_bounds.each_ref().map(|c| c.iter().all(|&x| x));
    let total: usize = within_bounds.iter().map(Vec::len).sum();
    let within: usize = within_bounds.iter().map(|c| c.iter().filter(|&&x| x).count()).sum();
    ComfortReport {
        lon_accel_ok: ok[0],
        lat_accel_ok: ok[1],
        jerk_ok: ok[2],
        lon_jerk_ok: ok[3],
        yaw_rate_ok: ok[4],
        yaw_accel_ok: ok[5],
        fraction_within: if total == 0 { 1.0 } else { within as f64 / total as f64 },
    }
}

/// Mean and median of a sample (NaN-free input); `None` when empty.
pub fn mean_median(x: &[f64]) -> Option<(f64, f64)> {
    if x.is_empty() {
        return None;
    }
    let mean = x.iter().sum::<f64>() / x.len() as f64;
    let mut s = x.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let m = s.len() / 2;
    let median = if s.len() % 2 == 1 { s[m] } else { 0.5 * (s[m - 1] + s[m]) };
    Some((mean, median))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn straight(speed: f64, n: usize) -> Vec<Pose2> {
        (1..=n).map(|i| Pose2::new(speed * DT_S * i as f64, 0.0, 0.0)).collect()
    }

    #[test]
    fn ade_fde_l2_by_hand() {
        let gt = straight(10.0, 64);
        let pred: Vec<Pose2> = gt.iter().enumerate().map(|(i, p)| Pose2::new(p.x, (i + 1) as f64 * 0.1, 0.0)).collect();
        // Offsets 0.1, 0.2, …, 6.4: mean 3.25, last 6.4, at 1 s (index 9) 1.0.
        assert!((ade(&pred, &gt) - 3.25).abs() < 1e-12);
        assert!((fde(&pred, &gt) - 6.4).abs() < 1e-12);
        assert!((l2_at(&pred, &gt, 1.0) - 1.0).abs() < 1e-12);
        assert!((l2_at(&pred, &gt, 3.0) - 3.0).abs() < 1e-12);
        assert!((l2_mean_up_to(&pred, &gt, 1.0) - 0.55).abs() < 1e-12);
    }

    #[test]
    fn constant_speed_has_no_jerk_and_is_comfortable() {
        let traj = straight(12.0, 64);
        let d = dynamics(&traj, DT_S);
        // The prepended origin is consistent with the constant speed, so the profile is flat.
        assert!(d.lon_speed_mps.iter().all(|v| (v - 12.0).abs() < 1e-9));
        assert!(peak_abs(&d.lon_jerk_mps3) < 1e-9);
        assert!(comfort(&traj, &ComfortBounds::default()).all_ok());
        assert_eq!(jerk_ratio(&traj, &traj), None);
    }

    #[test]
    fn hard_braking_fails_the_accel_bound() {
        let traj = crate::kinematics::action_to_traj(&vec![[-6.0, 0.0]; 20], 15.0, DT_S);
        let c = comfort(&traj, &ComfortBounds::default());
        assert!(!c.lon_accel_ok && c.lat_accel_ok && c.fraction_within < 1.0);
    }

    #[test]
    fn mean_median_by_hand() {
        assert_eq!(mean_median(&[3.0, 1.0, 2.0, 10.0]), Some((4.0, 2.5)));
        assert_eq!(mean_median(&[]), None);
    }
}
