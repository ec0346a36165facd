//! Round trips of the unicycle action space.

use pidrive_core::geometry::{Pose2, wrap_angle};
use pidrive_core::kinematics::{
    DT_S, HISTORY, HORIZON, InverseConfig, action_speeds, action_to_traj, estimate_v0, traj_to_action,
};
use pidrive_core::metrics::ade;
use proptest::prelude::*;

/// A trajectory sampled from a continuous path at 10 Hz, t ∈ [−1.5, 6.4]: (history, future).
fn sample(path: impl Fn(f64) -> Pose2) -> (Vec<Pose2>, Vec<Pose2>) {
    let history = (0..HISTORY).map(|i| path((i as f64 - (HISTORY - 1) as f64) * DT_S)).collect();
    let future = (1..=HORIZON).map(|i| path(i as f64 * DT_S)).collect();
    (history, future)
}

/// Integrates speed v(t) and curvature κ(t) finely (RK-free: 1 ms Euler on exact heading),
/// giving a smooth "logged" trajectory independent of the discrete model under test.
fn smooth_path(v: impl Fn(f64) -> f64, kappa: impl Fn(f64) -> f64) -> impl Fn(f64) -> Pose2 {
    move |t_end: f64| {
        let h = 1e-3;
        let steps = (t_end.abs() / h).round() as i64;
        let sign = t_end.signum();
        let (mut x, mut y, mut th) = (0.0, 0.0, 0.0);
        for k in 0..steps {
            let t = sign * (k as f64 + 0.5) * h;
            let ds = v(t) * h * sign;
            th += kappa(t) * ds;
            x += ds * (th - 0.5 * kappa(t) * ds).cos();
            y += ds * (th - 0.5 * kappa(t) * ds).sin();
        }
        Pose2::new(x, y, th)
    }
}

fn round_trip_ade(history: &[Pose2], future: &[Pose2]) -> f64 {
    let cfg = InverseConfig::default();
    let fit = traj_to_action(history, future, None, &cfg).unwrap();
    let back = action_to_traj(&fit.actions, fit.v0_mps, DT_S);
    ade(&back, future)
}

#[test]
fn round_trip_straight() {
    let (h, f) = sample(|t| Pose2::new(14.0 * t, 0.0, 0.0));
    let e = round_trip_ade(&h, &f);
    assert!(e < 0.05, "ADE {e}");
}

#[test]
fn round_trip_constant_curvature_arc() {
    let (h, f) = sample(smooth_path(|_| 11.0, |_| 0.03));
    let e = round_trip_ade(&h, &f);
    assert!(e < 0.05, "ADE {e}");
}

#[test]
fn round_trip_s_curve() {
    let (h, f) = sample(smooth_path(|t| 9.0 + 0.3 * t, |t| 0.04 * (t * std::f64::consts::PI / 3.2).sin()));
    let e = round_trip_ade(&h, &f);
    assert!(e < 0.05, "ADE {e}");
}

#[test]
fn round_trip_stop_and_go() {
    let (h, f) = sample(smooth_path(|t| 6.0 + 4.0 * (t * 1.1).cos(), |_| 0.005));
    let e = round_trip_ade(&h, &f);
    assert!(e < 0.05, "ADE {e}");
}

#[test]
fn round_trip_stop_to_standstill() {
    // Smooth braking from 10 m/s to rest at t = 4 s, then standing: κ must not blow up.
    let v = |t: f64| if t < 4.0 { 10.0 * (1.0 - t / 4.0).powi(2) } else { 0.0 };
    let (h, f) = sample(smooth_path(v, |_| 0.01));
    let cfg = InverseConfig::default();
    let fit = traj_to_action(&h, &f, None, &cfg).unwrap();
    assert!(fit.actions.iter().all(|a| a[1].abs() <= cfg.kappa_bound_per_m));
    let back = action_to_traj(&fit.actions, fit.v0_mps, DT_S);
    let e = ade(&back, &f);
    assert!(e < 0.05, "ADE {e}");
}

#[test]
fn constant_accel_straight_matches_kinematics_exactly() {
    // κ = 0: trapezoid on a linear speed is exact, x = v0·t + ½·a·t².
    let (v0, a) = (8.0, 1.3);
    let traj = action_to_traj(&vec![[a, 0.0]; HORIZON], v0, DT_S);
    for (i, p) in traj.iter().enumerate() {
        let t = (i + 1) as f64 * DT_S;
        assert!((p.x - (v0 * t + 0.5 * a * t * t)).abs() < 1e-6 && p.y.abs() < 1e-12);
    }
}

#[test]
fn constant_curvature_matches_the_closed_form_of_the_scheme() {
    // a = 0, κ const: θᵢ = iφ with φ = κ·v·dt, and the trapezoid sums have the closed form
    // x_n = ½·v·dt·Σ_{i<n}(cos iφ + cos (i+1)φ), via Σ_{i=0}^{n-1} e^{iiφ} (Dirichlet kernel).
    let (v, kappa) = (12.0, 0.04);
    let phi = kappa * v * DT_S;
    let traj = action_to_traj(&vec![[0.0, kappa]; HORIZON], v, DT_S);
    let sum_cos = |n: usize| ((n as f64 * phi / 2.0).sin() / (phi / 2.0).sin()) * ((n as f64 - 1.0) * phi / 2.0).cos();
    let sum_sin = |n: usize| ((n as f64 * phi / 2.0).sin() / (phi / 2.0).sin()) * ((n as f64 - 1.0) * phi / 2.0).sin();
    for (k, p) in traj.iter().enumerate() {
        let n = k + 1;
        let x = 0.5 * v * DT_S * (sum_cos(n) + sum_cos(n + 1) - 1.0);
        let y = 0.5 * v * DT_S * (sum_sin(n) + sum_sin(n + 1));
        assert!((p.x - x).abs() < 1e-6 && (p.y - y).abs() < 1e-6, "step {n}: {p:?} vs ({x}, {y})");
        assert!((p.heading - n as f64 * phi).abs() < 1e-12);
    }
}

#[test]
fn v0_estimate_of_constant_speed_history() {
    let (h, _) = sample(smooth_path(|_| 13.0, |_| 0.02));
    let v0 = estimate_v0(&h, &InverseConfig::default()).unwrap();
    assert!((v0 - 13.0).abs() < 0.01, "{v0}");
}

#[test]
fn nan_in_future_is_an_error() {
    let (h, mut f) = sample(|t| Pose2::new(10.0 * t, 0.0, 0.0));
    f[7].y = f64::NAN;
    let err = traj_to_action(&h, &f, None, &InverseConfig::default()).unwrap_err();
    assert!(err.to_string().contains("index 7"), "{err}");
}

/// Random feasible chunks: smooth (a, κ) profiles of bounded magnitude, and a moving start.
fn feasible_chunk() -> impl Strategy<Value = (f64, Vec<[f64; 2]>)> {
    (3.0f64..25.0, -1.5f64..1.5, -1.0f64..1.0, -0.04f64..0.04, -0.03f64..0.03, 0.2f64..2.0).prop_map(
        |(v0, a0, a1, k0, k1, w)| {
            let actions: Vec<[f64; 2]> = (0..HORIZON)
                .map(|i| {
                    let t = i as f64 * DT_S;
                    let a = a0 * (w * t).cos() + a1 * (0.5 * w * t).sin();
                    let k = k0 + k1 * (w * t).sin();
                    [a, k]
                })
                .collect();
            (v0, actions)
        },
    )
}

fn history_for(v0: f64) -> Vec<Pose2> {
    (0..HISTORY).map(|i| Pose2::new(v0 * (i as f64 - (HISTORY - 1) as f64) * DT_S, 0.0, 0.0)).collect()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn action_traj_action_round_trip((v0, actions) in feasible_chunk()) {
        // Keep speeds positive (the κ guard zeroes curvature below 0.6 m/s by design).
        prop_assume!(action_speeds(&actions, v0, DT_S).iter().all(|v| *v > 1.0));
        let future = action_to_traj(&actions, v0, DT_S);
        let fit = traj_to_action(&history_for(v0), &future, Some(v0), &InverseConfig::default()).unwrap();
        let back = action_to_traj(&fit.actions, fit.v0_mps, DT_S);
        prop_assert!(ade(&back, &future) < 0.05, "ADE {}", ade(&back, &future));
    }

    #[test]
    fn fit_is_invariant_to_rigid_transforms(
        (v0, actions) in feasible_chunk(),
        dx in -500.0f64..500.0, dy in -500.0f64..500.0, rot in -std::f64::consts::PI..std::f64::consts::PI,
    ) {
        prop_assume!(action_speeds(&actions, v0, DT_S).iter().all(|v| *v > 1.0));
        let cfg = InverseConfig::default();
        let history = history_for(v0);
        let future = action_to_traj(&actions, v0, DT_S);
        let frame = Pose2::new(dx, dy, rot);
        let moved_history: Vec<Pose2> = history.iter().map(|p| frame.compose(*p)).collect();
        let moved_future: Vec<Pose2> = future.iter().map(|p| frame.compose(*p)).collect();
        let a = traj_to_action(&history, &future, None, &cfg).unwrap();
        let b = traj_to_action(&moved_history, &moved_future, None, &cfg).unwrap();
        prop_assert!((a.v0_mps - b.v0_mps).abs() < 1e-6, "v0 {} vs {}", a.v0_mps, b.v0_mps);
        for (x, y) in a.actions.iter().zip(&b.actions) {
            prop_assert!((x[0] - y[0]).abs() < 1e-5 && (x[1] - y[1]).abs() < 1e-7, "{x:?} vs {y:?}");
        }
        prop_assert!((estimate_v0(&moved_history, &cfg).unwrap() - v0).abs() < 0.05);
    }

    #[test]
    fn headings_stay_consistent_with_motion((v0, actions) in feasible_chunk()) {
        prop_assume!(action_speeds(&actions, v0, DT_S).iter().all(|v| *v > 1.0));
        let traj = action_to_traj(&actions, v0, DT_S);
        // The chord between consecutive poses points within half a step's turn of the heading.
        let mut prev = Pose2::default();
        for p in &traj {
            let chord = (p.y - prev.y).atan2(p.x - prev.x);
            let mid = 0.5 * (p.heading + prev.heading);
            prop_assert!(wrap_angle(chord - mid).abs() < 0.01);
            prev = *p;
        }
    }
}
