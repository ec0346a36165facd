//! The unicycle acceleration/curvature action space (Alpamayo-R1
//! `UnicycleAccelCurvatureActionSpace`, DESIGN.md §1).
//!
//! An action chunk is `HORIZON` steps of `[acceleration m/s², curvature 1/m]` at `DT_S`.
//! Forward (`action_to_traj`), with θ⁰ = 0, x⁰ = y⁰ = 0, v⁰ = v0:
//!   v^{i+1} = v^i + dt·a^i
//!   θ^{i+1} = θ^i + dt·κ^i·v^i + ½dt²·κ^i·a^i         (exact for constant a, κ over the step)
//!   x^{i+1} = x^i + ½dt·(v^i cos θ^i + v^{i+1} cos θ^{i+1}), y likewise with sin (trapezoid)
//! Speed is **not** clamped, exactly as the reference: a chunk that brakes past zero reverses.
//! Closed-loop stepping (`sim`) clamps speed at zero on its own side.
//!
//! Inverse (`traj_to_action`): Tikhonov least squares solved by Cholesky, smoothness weight
//! λ/dt^{2k} for a k-th difference (see `InverseConfig` for the constants and their source).

use crate::geometry::{Pose2, Vec2, unwrap_angles, wrap_angle};
use crate::linalg::{SquareMatrix, cholesky_solve, smoothness_gram, solve_single_constraint, solve_xs_eq_y};
use serde::{Deserialize, Serialize};

/// Control period, seconds (10 Hz).
pub const DT_S: f64 = 0.1;
/// Future steps in a chunk: 6.4 s.
pub const HORIZON: usize = 64;
/// History poses used to estimate v0: 1.6 s at 10 Hz, the last one at t0.
pub const HISTORY: usize = 16;

/// One control: `[acceleration m/s², curvature 1/m]`.
pub type Action = [f64; 2];

#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum KinematicsError {
    #[error("{what} has {got} poses, needs at least {need}")]
    TooShort { what: &'static str, got: usize, need: usize },
    #[error("{what} contains a non-finite value at index {index}")]
    NonFinite { what: &'static str, index: usize },
    #[error("normal equations for {what} are singular: {source}")]
    Singular {
        what: &'static str,
        #[source]
        source: crate::linalg::NotPositiveDefinite,
    },
}

/// Constants of the inverse fit. Defaults are DESIGN.md §1 (Alpamayo-R1's training configuration);
/// the κ guard and bound are newer Alpamayo (Alpamayo's fix for its issue #113, curvature blow-up at standstill).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InverseConfig {
    pub dt_s: f64,
    pub theta_lambda: f64,
    pub theta_ridge: f64,
    pub v_lambda: f64,
    pub v_ridge: f64,
    pub a_lambda: f64,
    pub a_ridge: f64,
    pub kappa_lambda: f64,
    pub kappa_ridge: f64,
    /// |κ| is clamped to this bound after the fit.
    pub kappa_bound_per_m: f64,
    /// κ is set to zero where |v| is below this speed.
    pub kappa_min_speed_mps: f64,
}

impl Default for InverseConfig {
    fn default() -> Self {
        Self {
            dt_s: DT_S,
            theta_lambda: 1e-6,
            theta_ridge: 1e-8,
            v_lambda: 1e-6,
            v_ridge: 1e-4,
            a_lambda: 1e-4,
            a_ridge: 1e-4,
            kappa_lambda: 1e-4,
            kappa_ridge: 1e-4,
            kappa_bound_per_m: 0.33,
            kappa_min_speed_mps: 0.6,
        }
    }
}

/// Integrates an action chunk from the t0 pose (origin, heading 0) at speed `v0_mps`.
///
/// Returns poses 1..=N (t0 itself is not included).
pub fn action_to_traj(actions: &[Action], v0_mps: f64, dt_s: f64) -> Vec<Pose2> {
    let mut out = Vec::with_capacity(actions.len());
    let (mut x, mut y, mut theta, mut v) = (0.0, 0.0, 0.0, v0_mps);
    for &[a, kappa] in actions {
        let v_next = v + dt_s * a;
        let theta_next = theta + dt_s * kappa * v + 0.5 * dt_s * dt_s * kappa * a;
        x += 0.5 * dt_s * (v * theta.cos() + v_next * theta_next.cos());
        y += 0.5 * dt_s * (v * theta.sin() + v_next * theta_next.sin());
        v = v_next;
        theta = theta_next;
        out.push(Pose2::new(x, y, theta));
    }
    out
}

/// Speeds 0..=N implied by an action chunk (v⁰ = v0).
pub fn action_speeds(actions: &[Action], v0_mps: f64, dt_s: f64) -> Vec<f64> {
    let mut v = vec![v0_mps];
    for &[a, _] in actions {
        v.push(v.last().unwrap() + dt_s * a);
    }
    v
}

fn check_finite(what: &'static str, poses: &[Pose2]) -> Result<(), KinematicsError> {
    match poses.iter().position(|p| !p.is_finite()) {
        Some(index) => Err(KinematicsError::NonFinite { what, index }),
        None => Ok(()),
    }
}

/// The trapezoid least squares `v_t u_t + v_{t+1} u_{t+1} ≈ 2Δp_t/dt` over `N+1` speeds,
/// with a third-difference smoothness term (Alpamayo `dxy_theta_to_v[_without_v0]`).
///
/// `dxy` has N entries, `theta` N+1. With `v0` given, v⁰ is fixed and v¹..v^N solved.
fn dxy_theta_to_v(
    dxy: &[Vec2],
    theta: &[f64],
    v0: Option<f64>,
    lam: f64,
    ridge: f64,
    dt_s: f64,
) -> Result<Vec<f64>, KinematicsError> {
    let n = dxy.len();
    debug_assert_eq!(theta.len(), n + 1);
    // AᵀA for A with rows (cos θ_t, cos θ_{t+1}) and (sin θ_t, sin θ_{t+1}) on columns t, t+1.
    let mut ata = smoothness_gram(n + 1, 3, lam, dt_s);
    let mut atb = vec![0.0; n + 1];
    for t in 0..n {
        let (u0, u1) = (Vec2::from_angle(theta[t]), Vec2::from_angle(theta[t + 1]));
        let g = dxy[t].scale(2.0 / dt_s);
        ata.add(t, t, u0.dot(u0));
        ata.add(t + 1, t + 1, u1.dot(u1));
        ata.add(t, t + 1, u0.dot(u1));
        ata.add(t + 1, t, u0.dot(u1));
        atb[t] += u0.dot(g);
        atb[t + 1] += u1.dot(g);
    }
    let singular = |source| KinematicsError::Singular { what: "speed", source };
    match v0 {
        None => {
            ata.add_ridge(ridge);
            cholesky_solve(&ata, &atb).map_err(singular)
        }
        Some(v0) => {
            let mut lhs: SquareMatrix = ata.without_first();
            lhs.add_ridge(ridge);
            let rhs: Vec<f64> = (0..n).map(|i| atb[i + 1] - ata.get(i + 1, 0) * v0).collect();
            let mut v = vec![v0];
            v.extend(cholesky_solve(&lhs, &rhs).map_err(singular)?);
            Ok(v)
        }
    }
}

/// Estimates the speed at t0 from the history (oldest first, t0 last) by the trapezoid least
/// squares over all history speeds; v0 is the last one (Alpamayo `estimate_t0_states`).
///
/// Invariant to any rigid transform of the history.
pub fn estimate_v0(history: &[Pose2], cfg: &InverseConfig) -> Result<f64, KinematicsError> {
    Ok(*history_speeds(history, cfg)?.last().unwrap())
}

/// All history speeds from the trapezoid fit (oldest first).
pub fn history_speeds(history: &[Pose2], cfg: &InverseConfig) -> Result<Vec<f64>, KinematicsError> {
    if history.len() < 2 {
        return Err(KinematicsError::TooShort { what: "history", got: history.len(), need: 2 });
    }
    check_finite("history", history)?;
    let dxy: Vec<Vec2> = history.windows(2).map(|w| w[1].position() - w[0].position()).collect();
    let theta = unwrap_angles(&history.iter().map(|p| p.heading).collect::<Vec<_>>());
    dxy_theta_to_v(&dxy, &theta, None, cfg.v_lambda, cfg.v_ridge, cfg.dt_s)
}

/// The inverse fit and the states it passed through.
#[derive(Clone, Debug, PartialEq)]
pub struct ActionFit {
    pub actions: Vec<Action>,
    pub v0_mps: f64,
    /// Smoothed speeds 0..=N.
    pub speeds_mps: Vec<f64>,
    /// Smoothed, unwrapped headings 0..=N in the t0 frame.
    pub headings: Vec<f64>,
}

/// Fits the action chunk that reproduces `future` (poses 1..=N) from the t0 state.
///
/// `history` is oldest first with t0 last. Both are moved into the frame of the last history
/// pose first, so the input may be in any frame. `v0_mps` overrides the history estimate.
pub fn traj_to_action(
    history: &[Pose2],
    future: &[Pose2],
    v0_mps: Option<f64>,
    cfg: &InverseConfig,
) -> Result<ActionFit, KinematicsError> {
    if future.is_empty() {
        return Err(KinematicsError::TooShort { what: "future", got: 0, need: 1 });
    }
    check_finite("future", future)?;
    let v0 = match v0_mps {
        Some(v) => v,
        None => estimate_v0(history, cfg)?,
    };
    let origin = *history.last().ok_or(KinematicsError::TooShort { what: "history", got: 0, need: 1 })?;
    let local: Vec<Pose2> = future.iter().map(|p| origin.relative(*p)).collect();

    // Heading: unwrapped targets θ¹..θ^N, θ⁰ fixed at 0.
    let target = unwrap_angles(&local.iter().map(|p| p.heading).collect::<Vec<_>>());
    let theta = solve_single_constraint(0.0, &target, 3, cfg.theta_lambda, cfg.theta_ridge, cfg.dt_s)
        .map_err(|source| KinematicsError::Singular { what: "heading", source })?;

    // Speed: trapezoid conditions on the t0-anchored positions, v⁰ fixed.
    let mut positions = vec![Vec2::default()];
    positions.extend(local.iter().map(|p| p.position()));
    let dxy: Vec<Vec2> = positions.windows(2).map(|w| w[1] - w[0]).collect();
    let v = dxy_theta_to_v(&dxy, &theta, Some(v0), cfg.v_lambda, cfg.v_ridge, cfg.dt_s)?;

    // Acceleration: a_t ≈ Δv_t/dt with a second-difference smoothness term.
    let n = local.len();
    let dv: Vec<f64> = v.windows(2).map(|w| (w[1] - w[0]) / cfg.dt_s).collect();
    let accel = solve_xs_eq_y(&vec![1.0; n], &dv, 2, cfg.a_lambda, cfg.a_ridge, cfg.dt_s);

    // Curvature: s_t κ_t ≈ Δθ_t with s_t = dt·v_t + ½dt²·a_t.
    let s: Vec<f64> = (0..n).map(|t| cfg.dt_s * v[t] + 0.5 * cfg.dt_s * cfg.dt_s * accel[t]).collect();
    let dtheta: Vec<f64> = theta.windows(2).map(|w| w[1] - w[0]).collect();
    let mut kappa = solve_xs_eq_y(&s, &dtheta, 2, cfg.kappa_lambda, cfg.kappa_ridge, cfg.dt_s);
    for t in 0..n {
        if v[t].abs() < cfg.kappa_min_speed_mps {
            kappa[t] = 0.0;
        }
        kappa[t] = kappa[t].clamp(-cfg.kappa_bound_per_m, cfg.kappa_bound_per_m);
    }

    Ok(ActionFit {
        actions: accel.into_iter().zip(kappa).map(|(a, k)| [a, k]).collect(),
        v0_mps: v0,
        speeds_mps: v,
        headings: theta,
    })
}

/// Moves a pose sequence into the frame of `origin` (used to bring logs into the t0 frame).
pub fn to_frame(origin: Pose2, poses: &[Pose2]) -> Vec<Pose2> {
    poses.iter().map(|p| origin.relative(*p)).collect()
}

/// Physical bounds of an action, for validity checks (Alpamayo `is_within_bounds` defaults for
/// acceleration; curvature as the guard above).
pub fn action_within_bounds(a: &Action) -> bool {
    (-9.8..=9.8).contains(&a[0]) && (-0.33..=0.33).contains(&a[1])
}

/// Heading difference between two poses, wrapped.
pub fn heading_change(from: Pose2, to: Pose2) -> f64 {
    wrap_angle(to.heading - from.heading)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_controls_match_the_closed_form_arc() {
        // Constant speed, constant curvature: exact circle. The trapezoid position rule is
        // second-order, so compare with a fine-step integration error bound instead of 1e-6:
        // the 1e-6 check lives in tests/kinematics.rs against the same discrete recursion.
        let kappa = 0.02;
        let v0 = 10.0;
        let traj = action_to_traj(&vec![[0.0, kappa]; HORIZON], v0, DT_S);
        let last = traj.last().unwrap();
        let t = HORIZON as f64 * DT_S;
        let theta = kappa * v0 * t;
        assert!((last.heading - theta).abs() < 1e-12);
        let (x, y) = (theta.sin() / kappa, (1.0 - theta.cos()) / kappa);
        assert!((last.x - x).abs() < 0.02 && (last.y - y).abs() < 0.02);
    }
}
