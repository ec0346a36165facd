//! The expert driver: pure-pursuit lateral tracking of the route with a per-driver lateral bias,
//! IDM car following with curve-speed preview, and first-order actuation lags with a jerk limit,
//! so trajectories have human-like (non-zero, bounded) jerk.

use crate::world::{EgoMotion, Idm, World};
use rand::Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

/// A driver's style, drawn per clip.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DriverStyle {
    pub speed_factor: f64,
    pub time_headway_s: f64,
    pub max_accel_mps2: f64,
    pub comfortable_decel_mps2: f64,
    /// Comfortable lateral acceleration in curves.
    pub lateral_accel_mps2: f64,
    pub max_jerk_mps3: f64,
    /// Lag of the longitudinal response.
    pub accel_lag_s: f64,
    /// Lag of the steering response.
    pub steer_lag_s: f64,
    /// Pure-pursuit lookahead: `base + gain·v`.
    pub lookahead_base_m: f64,
    pub lookahead_gain_s: f64,
    /// Std and correlation time of the lateral bias (an Ornstein–Uhlenbeck process).
    pub lateral_bias_std_m: f64,
    pub lateral_bias_tau_s: f64,
    /// Std of the white noise on the acceleration command.
    pub accel_noise_mps2: f64,
}

impl DriverStyle {
    pub fn sample(rng: &mut impl Rng) -> Self {
        Self {
            speed_factor: rng.random_range(0.85..1.08),
            time_headway_s: rng.random_range(1.1..2.2),
            max_accel_mps2: rng.random_range(1.0..2.2),
            comfortable_decel_mps2: rng.random_range(1.8..3.2),
            lateral_accel_mps2: rng.random_range(1.6..2.8),
            max_jerk_mps3: rng.random_range(1.5..4.0),
            accel_lag_s: rng.random_range(0.25..0.6),
            steer_lag_s: rng.random_range(0.12..0.3),
            lookahead_base_m: rng.random_range(3.5..5.5),
            lookahead_gain_s: rng.random_range(0.45..0.75),
            lateral_bias_std_m: rng.random_range(0.03..0.18),
            lateral_bias_tau_s: rng.random_range(2.0..5.0),
            accel_noise_mps2: rng.random_range(0.0..0.12),
        }
    }
}

/// The expert's controller state.
#[derive(Clone, Debug)]
pub struct Expert {
    pub style: DriverStyle,
    pub speed_limit_mps: f64,
    lateral_bias_m: f64,
    accel_mps2: f64,
    curvature_per_m: f64,
    rng: rand_chacha::ChaCha8Rng,
    /// A deliberate deviation from the nominal drive (recovery data, DESIGN.md §10): zero/one
    /// when driving normally.
    pub intent: Intent,
}

/// The hardest the expert brakes (m/s²).
pub const MAX_BRAKE_MPS2: f64 = 7.0;

/// What the expert is asked to do besides driving well: hold an extra lateral offset from the
/// route, steer with a curvature bias, drive at a scaled desired speed, not see its leader (a
/// distracted driver, who brakes late). Used to drive the ego into a perturbed state before t0,
/// from which the unperturbed expert's recovery is the label.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Intent {
    pub offset_m: f64,
    pub curvature_bias_per_m: f64,
    pub speed_scale: f64,
    #[serde(default)]
    pub ignore_leader: bool,
    /// Brake as hard as the ego can (`MAX_BRAKE_MPS2`) whatever is ahead: the expert's
    /// continuation of a label past a collision it could not avoid (DAgger, DESIGN.md §5.4).
    #[serde(default)]
    pub emergency_stop: bool,
}

impl Default for Intent {
    fn default() -> Self {
        Self { offset_m: 0.0, curvature_bias_per_m: 0.0, speed_scale: 1.0, ignore_leader: false, emergency_stop: false }
    }
}

impl Expert {
    pub fn new(
        style: DriverStyle,
        speed_limit_mps: f64,
        seed: u64,
        initial_accel_mps2: f64,
        initial_curvature_per_m: f64,
    ) -> Self {
        use rand::SeedableRng;
        Self {
            style,
            speed_limit_mps,
            lateral_bias_m: 0.0,
            accel_mps2: initial_accel_mps2,
            curvature_per_m: initial_curvature_per_m,
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(seed),
            intent: Intent::default(),
        }
    }

    /// Takes over from another driver: the actuators start from the ego's current acceleration
    /// and curvature (DAgger's labels, mixed driving), so the first controls are continuous.
    pub fn take_over(&mut self, accel_mps2: f64, curvature_per_m: f64) {
        self.accel_mps2 = accel_mps2;
        self.curvature_per_m = curvature_per_m;
    }

    /// The speed the route allows at preview distances, from its curvature.
    fn curve_limited_accel(&self, world: &World, s_now: f64, v: f64) -> f64 {
        let mut a_req: f64 = f64::INFINITY;
        let horizon = (v * v / (2.0 * 1.5)).clamp(15.0, 120.0);
        let mut ds = 0.0;
        while ds <= horizon {
            let kappa = world.route.curvature_at(s_now + ds, 3.0).abs();
            let v_curve = (self.style.lateral_accel_mps2 / kappa.max(1e-4)).sqrt();
            if v > v_curve {
                // Decelerate to reach v_curve at the point, or now if already there.
                let dist = (ds - 2.0).max(0.5);
                a_req = a_req.min(-(v * v - v_curve * v_curve) / (2.0 * dist));
            }
            ds += 2.0;
        }
        a_req
    }

    /// The expert's control for the next `dt`.
    pub fn control(&mut self, world: &World, dt: f64) -> EgoMotion {
        let st = &self.style;
        let ego = world.ego;
        let v = ego.speed_mps;

        // Lateral: pure pursuit on the route shifted by the driver's slowly varying bias.
        let bias_noise = Normal::new(0.0, 1.0).unwrap().sample(&mut self.rng);
        let theta = dt / st.lateral_bias_tau_s;
        self.lateral_bias_m += -theta * self.lateral_bias_m + st.lateral_bias_std_m * (2.0 * theta).sqrt() * bias_noise;
        let proj = world.ego_on_route();
        let lookahead = st.lookahead_base_m + st.lookahead_gain_s * v;
        let target_pose = world.route.pose_at(proj.s_m + lookahead);
        let offset = self.lateral_bias_m + self.intent.offset_m;
        let target =
            target_pose.position() + pidrive_core::geometry::Vec2::from_angle(target_pose.heading).perp().scale(offset);
        let local = ego.pose.inverse_transform_point(target);
        let alpha = local.y.atan2(local.x);
        let kappa_cmd = (2.0 * alpha.sin() / local.norm().max(1.0) + self.intent.curvature_bias_per_m).clamp(-0.3, 0.3);
        self.curvature_per_m += (kappa_cmd - self.curvature_per_m) * (dt / st.steer_lag_s).min(1.0);

        // Longitudinal: IDM to the leader, curve preview, jerk-limited lagged response.
        let idm = Idm {
            desired_speed_mps: self.speed_limit_mps * st.speed_factor * self.intent.speed_scale,
            time_headway_s: st.time_headway_s,
            min_gap_m: 2.5,
            max_accel_mps2: st.max_accel_mps2,
            comfortable_decel_mps2: st.comfortable_decel_mps2,
        };
        let leader = if self.intent.ignore_leader { None } else { world.ego_leader(1.7) };
        let mut a_cmd = idm.accel(v, leader).min(self.curve_limited_accel(world, proj.s_m, v));
        a_cmd += st.accel_noise_mps2 * Normal::new(0.0, 1.0).unwrap().sample(&mut self.rng);
        a_cmd = a_cmd.clamp(-MAX_BRAKE_MPS2, st.max_accel_mps2);
        if self.intent.emergency_stop {
            a_cmd = -MAX_BRAKE_MPS2;
        }
        if v < 0.05 && a_cmd < 0.0 {
            a_cmd = 0.0;
        }
        let da = ((a_cmd - self.accel_mps2) * (dt / st.accel_lag_s).min(1.0))
            .clamp(-st.max_jerk_mps3 * dt * 2.5, st.max_jerk_mps3 * dt);
        self.accel_mps2 += da;
        EgoMotion::Control { accel_mps2: self.accel_mps2, curvature_per_m: self.curvature_per_m }
    }
}
