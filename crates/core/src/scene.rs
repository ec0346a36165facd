//! Scene types shared by the synthetic world and the real-data importer (DESIGN.md §2).
//!
//! Everything is in the ego frame at t0 (see `geometry`). The synthetic world fills
//! `DrivableArea::Polygons` from its exact road geometry; PhysicalAI-AV has no maps, so its
//! importer fills `DrivableArea::Corridor` (the ground-truth path widened by a lane half-width)
//! and says so through `DrivableArea::is_derived_from_ground_truth`.

use crate::geometry::{OrientedBox, Polygon, Polyline, Pose2, Vec2};
use crate::kinematics::{DT_S, InverseConfig, KinematicsError, history_speeds};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// The navigation command: the route planner's intent, not a function of the future path.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Command {
    FollowLane,
    TurnLeft,
    TurnRight,
    ChangeLaneLeft,
    ChangeLaneRight,
    /// The generic command of prompt dropout; matches any manoeuvre.
    Drive,
}

impl Command {
    pub const ALL: [Command; 6] = [
        Command::FollowLane,
        Command::TurnLeft,
        Command::TurnRight,
        Command::ChangeLaneLeft,
        Command::ChangeLaneRight,
        Command::Drive,
    ];

    /// The text written into the π0.5 prompt.
    pub fn as_str(self) -> &'static str {
        match self {
            Command::FollowLane => "follow lane",
            Command::TurnLeft => "turn left",
            Command::TurnRight => "turn right",
            Command::ChangeLaneLeft => "change lane left",
            Command::ChangeLaneRight => "change lane right",
            Command::Drive => "drive",
        }
    }

    pub fn is_turn(self) -> bool {
        matches!(self, Command::TurnLeft | Command::TurnRight)
    }
}

impl fmt::Display for Command {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error(
    "unknown command {0:?}; expected one of: follow lane, turn left, turn right, change lane left, change lane right, drive"
)]
pub struct UnknownCommand(pub String);

impl FromStr for Command {
    type Err = UnknownCommand;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let norm = s.trim().to_ascii_lowercase().replace(['_', '-'], " ");
        Command::ALL.into_iter().find(|c| c.as_str() == norm).ok_or_else(|| UnknownCommand(s.to_string()))
    }
}

/// Where the ego may drive.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum DrivableArea {
    /// The union of exact road polygons (synthetic world).
    Polygons { polygons: Vec<Polygon> },
    /// A corridor of half-width `half_width_m` around `centreline`. Real data has no maps: the
    /// importer builds it from the ground-truth path and sets `from_ground_truth`.
    Corridor { centreline: Polyline, half_width_m: f64, from_ground_truth: bool },
}

impl DrivableArea {
    pub fn contains(&self, p: Vec2) -> bool {
        match self {
            DrivableArea::Polygons { polygons } => polygons.iter().any(|poly| {
                let (lo, hi) = poly.bounds();
                p.x >= lo.x && p.x <= hi.x && p.y >= lo.y && p.y <= hi.y && poly.contains(p)
            }),
            DrivableArea::Corridor { centreline, half_width_m, .. } => centreline.distance_to(p) <= *half_width_m,
        }
    }

    pub fn is_derived_from_ground_truth(&self) -> bool {
        matches!(self, DrivableArea::Corridor { from_ground_truth: true, .. })
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AgentKind {
    Vehicle,
    Pedestrian,
    Static,
}

/// Another road user over the horizon: `poses[i]` at t0 + i·dt for i = 0..=HORIZON (shorter
/// tracks are extrapolated at constant velocity from their last two poses).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AgentTrack {
    pub id: u32,
    pub kind: AgentKind,
    pub length_m: f64,
    pub width_m: f64,
    pub poses: Vec<Pose2>,
}

impl AgentTrack {
    /// The footprint at `time_s` after t0 (linear between samples, constant velocity beyond).
    pub fn box_at(&self, time_s: f64) -> OrientedBox {
        let pose = self.pose_at(time_s);
        OrientedBox { centre: pose.position(), heading: pose.heading, length_m: self.length_m, width_m: self.width_m }
    }

    pub fn pose_at(&self, time_s: f64) -> Pose2 {
        let n = self.poses.len();
        if n == 1 {
            return self.poses[0];
        }
        let f = (time_s / DT_S).max(0.0);
        let i = (f.floor() as usize).min(n - 2);
        let t = f - i as f64;
        let (a, b) = (self.poses[i], self.poses[i + 1]);
        let p = a.position() + (b.position() - a.position()).scale(t);
        Pose2::new(p.x, p.y, a.heading + crate::geometry::wrap_angle(b.heading - a.heading) * t.min(1.0))
    }
}

/// The ego footprint relative to its reference point (the rear axle, as PhysicalAI-AV's rig).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EgoGeometry {
    pub length_m: f64,
    pub width_m: f64,
    /// Distance from the rear axle forward to the box centre.
    pub rear_axle_to_centre_m: f64,
}

impl Default for EgoGeometry {
    fn default() -> Self {
        // A mid-size car (Hyundai Ioniq 5-ish, the PhysicalAI-AV fleet class): 4.64 × 1.89 m.
        Self { length_m: 4.64, width_m: 1.89, rear_axle_to_centre_m: 1.45 }
    }
}

impl EgoGeometry {
    pub fn footprint(&self, pose: Pose2) -> OrientedBox {
        OrientedBox {
            centre: pose.transform_point(Vec2::new(self.rear_axle_to_centre_m, 0.0)),
            heading: pose.heading,
            length_m: self.length_m,
            width_m: self.width_m,
        }
    }
}

/// Everything the reward and metrics need besides the trajectories themselves.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SceneContext {
    pub drivable_area: DrivableArea,
    pub agents: Vec<AgentTrack>,
    /// The planned route's centreline, from behind the ego through the horizon.
    pub route: Polyline,
    /// The ego's current lane continued without a manoeuvre (no turn, no lane change), the
    /// reference the inferred meta-action is measured against. `None` where there is no map;
    /// then the straight line along the t0 heading stands in (and a bend reads as a turn).
    pub lane_reference: Option<Polyline>,
    pub ego: EgoGeometry,
}

/// The ego state at t0, estimated from the history; what the prompt discretises.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EgoState {
    pub speed_mps: f64,
    pub accel_mps2: f64,
    pub curvature_per_m: f64,
    pub yaw_rate_radps: f64,
}

impl EgoState {
    /// The field names, in the order `to_array` writes them (the server's metadata names them).
    pub const FIELDS: [&'static str; 4] = ["speed_mps", "accel_mps2", "curvature_per_m", "yaw_rate_radps"];

    pub fn to_array(self) -> [f64; 4] {
        [self.speed_mps, self.accel_mps2, self.curvature_per_m, self.yaw_rate_radps]
    }

    pub fn from_array(a: [f64; 4]) -> Self {
        Self { speed_mps: a[0], accel_mps2: a[1], curvature_per_m: a[2], yaw_rate_radps: a[3] }
    }

    /// From the history (oldest first, t0 last): speed from the trapezoid fit, acceleration and
    /// yaw rate as differences over the last 0.5 s of it, curvature = yaw rate / speed (0 below
    /// the kinematics' low-speed guard).
    pub fn from_history(history: &[Pose2], cfg: &InverseConfig) -> Result<Self, KinematicsError> {
        if history.len() < 6 {
            return Err(KinematicsError::TooShort { what: "history", got: history.len(), need: 6 });
        }
        let v = history_speeds(history, cfg)?;
        let n = v.len() - 1;
        let window = 5.min(n);
        let span = window as f64 * cfg.dt_s;
        let accel = (v[n] - v[n - window]) / span;
        let headings = crate::geometry::unwrap_angles(&history.iter().map(|p| p.heading).collect::<Vec<_>>());
        let yaw_rate = (headings[n] - headings[n - window]) / span;
        let curvature = if v[n].abs() < cfg.kappa_min_speed_mps { 0.0 } else { yaw_rate / v[n] };
        Ok(Self { speed_mps: v[n], accel_mps2: accel, curvature_per_m: curvature, yaw_rate_radps: yaw_rate })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn commands_round_trip_through_text() {
        for c in Command::ALL {
            assert_eq!(c.as_str().parse::<Command>().unwrap(), c);
        }
        assert_eq!("TURN_LEFT".parse::<Command>().unwrap(), Command::TurnLeft);
        assert!("fly".parse::<Command>().is_err());
    }

    #[test]
    fn corridor_contains_by_distance() {
        let area = DrivableArea::Corridor {
            centreline: Polyline::new(vec![Vec2::new(0.0, 0.0), Vec2::new(50.0, 0.0)]),
            half_width_m: 1.75,
            from_ground_truth: true,
        };
        assert!(area.contains(Vec2::new(10.0, 1.7)));
        assert!(!area.contains(Vec2::new(10.0, 1.8)));
        assert!(area.is_derived_from_ground_truth());
    }

    #[test]
    fn agent_pose_interpolates_and_extrapolates() {
        let track = AgentTrack {
            id: 1,
            kind: AgentKind::Vehicle,
            length_m: 4.5,
            width_m: 1.8,
            poses: vec![Pose2::new(10.0, 0.0, 0.0), Pose2::new(11.0, 0.0, 0.0)],
        };
        assert!((track.pose_at(0.05).x - 10.5).abs() < 1e-12);
        assert!((track.pose_at(1.0).x - 20.0).abs() < 1e-12);
    }

    #[test]
    fn ego_state_of_a_steady_arc() {
        let (v, kappa) = (10.0, 0.01);
        // History on a circle ending at the origin with heading 0.
        let history: Vec<Pose2> = (0..16)
            .map(|i| {
                let t = (i as f64 - 15.0) * 0.1;
                let th = kappa * v * t;
                Pose2::new(th.sin() / kappa, (1.0 - th.cos()) / kappa, th)
            })
            .collect();
        let s = EgoState::from_history(&history, &InverseConfig::default()).unwrap();
        assert!((s.speed_mps - v).abs() < 0.01, "{s:?}");
        assert!(s.accel_mps2.abs() < 0.05);
        assert!((s.yaw_rate_radps - 0.1).abs() < 1e-6);
        assert!((s.curvature_per_m - kappa).abs() < 1e-4);
    }
}
