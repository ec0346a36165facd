//! The world state and its stepping: IDM traffic on paths, the ego under a unicycle model, and
//! what a step reports (collisions, off-road, route progress) for closed-loop use.

use crate::path::Path;
use crate::road::RoadNetwork;
use pidrive_core::geometry::{OrientedBox, Pose2, Vec2};
use pidrive_core::scene::{AgentKind, EgoGeometry};
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// Intelligent Driver Model parameters (Treiber, Hennecke & Helbing 2000).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Idm {
    pub desired_speed_mps: f64,
    pub time_headway_s: f64,
    pub min_gap_m: f64,
    pub max_accel_mps2: f64,
    pub comfortable_decel_mps2: f64,
}

impl Idm {
    /// IDM acceleration for speed `v`, and optionally a leader at bumper gap `gap` moving at `v_lead`.
    pub fn accel(&self, v: f64, leader: Option<(f64, f64)>) -> f64 {
        let free = 1.0 - (v / self.desired_speed_mps.max(0.1)).powi(4);
        let interaction = match leader {
            Some((gap, v_lead)) => {
                let s_star = self.min_gap_m
                    + (v * self.time_headway_s
                        + v * (v - v_lead) / (2.0 * (self.max_accel_mps2 * self.comfortable_decel_mps2).sqrt()))
                    .max(0.0);
                (s_star / gap.max(0.1)).powi(2)
            }
            None => 0.0,
        };
        self.max_accel_mps2 * (free - interaction)
    }
}

/// A scripted change of a traffic vehicle's behaviour.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Behaviour {
    /// Follows its path under IDM.
    Drive,
    /// Parked: never moves.
    Parked,
    /// Brakes at `decel` from `start_s` (sim time) until it stands (a lead car stopping).
    BrakeToStop { start_s: f64, decel_mps2: f64 },
    /// Drives, but stops before arc length `stop_at_m` of its path (a junction's stop line).
    StopAt { stop_at_m: f64 },
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Vehicle {
    pub id: u32,
    pub kind: AgentKind,
    pub length_m: f64,
    pub width_m: f64,
    pub height_m: f64,
    /// Body colour, linear RGB in [0, 1].
    pub colour: [f32; 3],
    pub path: Arc<Path>,
    /// Arc length of the vehicle's centre along its path.
    pub s_m: f64,
    pub speed_mps: f64,
    pub idm: Idm,
    pub behaviour: Behaviour,
    /// Its brake lights are lit (`brake_lights_lit`, set by each traffic step, drawn by the
    /// renderer).
    #[serde(default)]
    pub brake_lights: bool,
}

/// A traffic vehicle's brake lights come on at this deceleration (a driver's foot on the pedal;
/// IDM's gentle speed keeping stays below it).
pub const BRAKE_LIGHT_DECEL_MPS2: f64 = 0.8;

/// Whether a vehicle's brake lights are lit at acceleration `accel_mps2` and speed `speed_mps`:
/// braking harder than `BRAKE_LIGHT_DECEL_MPS2`, or standing still without being parked.
pub fn brake_lights_lit(accel_mps2: f64, speed_mps: f64, behaviour: Behaviour) -> bool {
    (accel_mps2 < -BRAKE_LIGHT_DECEL_MPS2 || speed_mps < 0.05) && behaviour != Behaviour::Parked
}

impl Vehicle {
    pub fn pose(&self) -> Pose2 {
        self.path.pose_at(self.s_m)
    }

    pub fn footprint(&self) -> OrientedBox {
        let p = self.pose();
        OrientedBox { centre: p.position(), heading: p.heading, length_m: self.length_m, width_m: self.width_m }
    }
}

/// The ego's kinematic state (rear-axle reference point).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EgoState {
    pub pose: Pose2,
    pub speed_mps: f64,
    pub accel_mps2: f64,
    pub curvature_per_m: f64,
}

/// How the ego moves over one step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum EgoMotion {
    /// Constant (acceleration, curvature) over the step, integrated exactly as the action space.
    Control { accel_mps2: f64, curvature_per_m: f64 },
    /// Teleport to a pose with a speed (e.g. a policy's waypoint, or a replayed log).
    Pose { pose: Pose2, speed_mps: f64 },
}

/// What one step observed.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StepReport {
    /// The first vehicle (id, kind) the ego's footprint overlaps, if any.
    pub collision: Option<(u32, AgentKind)>,
    /// A corner of the ego footprint is outside the drivable area.
    pub off_road: bool,
    /// Arc length of the ego along its route.
    pub route_progress_m: f64,
    /// Lateral offset from the route.
    pub route_offset_m: f64,
    pub route_completed: bool,
}

#[derive(Clone)]
pub struct World {
    pub network: RoadNetwork,
    pub vehicles: Vec<Vehicle>,
    pub ego: EgoState,
    pub ego_geometry: EgoGeometry,
    pub route: Arc<Path>,
    pub time_s: f64,
    route_s_hint: f64,
}

/// Substep of traffic integration (two per 10 Hz control step).
pub const SUBSTEP_S: f64 = 0.05;

impl World {
    pub fn new(network: RoadNetwork, vehicles: Vec<Vehicle>, ego: EgoState, route: Arc<Path>) -> Self {
        let route_s_hint = route.project(ego.pose.position()).s_m;
        Self { network, vehicles, ego, ego_geometry: EgoGeometry::default(), route, time_s: 0.0, route_s_hint }
    }

    pub fn ego_footprint(&self) -> OrientedBox {
        self.ego_geometry.footprint(self.ego.pose)
    }

    /// Whether the ego footprint's centre is on an oncoming lane (outside junctions): the
    /// closed-loop benchmark's wrong-lane test, asked for by it alone (it projects onto every
    /// road, too costly for every step of data synthesis).
    pub fn ego_in_oncoming_lane(&self) -> bool {
        let fp = self.ego_footprint();
        self.network.in_oncoming_lane(fp.centre, fp.heading)
    }

    /// The ego's projection on its route (windowed search around the last one).
    pub fn ego_on_route(&self) -> pidrive_core::geometry::Projection {
        self.route.project_near(self.ego.pose.position(), Some((self.route_s_hint, 40.0)))
    }

    /// The closest vehicle ahead of a point on `path` at arc length `s`, within `lateral_m` of the
    /// path: (bumper gap from a body of half-length `half_length`, its speed along the path).
    fn leader_on(
        &self,
        path: &Path,
        s: f64,
        half_length: f64,
        lateral_m: f64,
        skip: Option<u32>,
        include_ego: bool,
    ) -> Option<(f64, f64)> {
        let mut best: Option<(f64, f64)> = None;
        let mut consider = |centre: Vec2, heading: f64, length: f64, speed: f64| {
            let proj = path.project_near(centre, Some((s + 40.0, 45.0)));
            let ds = proj.s_m - s;
            if ds > 0.0 && ds < 90.0 && proj.d_m.abs() < lateral_m {
                let gap = ds - half_length - length / 2.0;
                let along = speed * (heading - proj.heading).cos();
                if best.is_none_or(|(g, _)| gap < g) {
                    best = Some((gap, along));
                }
            }
        };
        for v in &self.vehicles {
            if Some(v.id) == skip {
                continue;
            }
            let p = v.pose();
            consider(p.position(), p.heading, v.length_m, v.speed_mps);
        }
        if include_ego {
            let fp = self.ego_footprint();
            consider(fp.centre, fp.heading, fp.length_m, self.ego.speed_mps);
        }
        best
    }

    /// The ego's leader along its route: bumper gap and speed.
    pub fn ego_leader(&self, lateral_m: f64) -> Option<(f64, f64)> {
        let fp = self.ego_footprint();
        let s = self.route.project_near(fp.centre, Some((self.route_s_hint, 40.0))).s_m;
        self.leader_on(&self.route, s, fp.length_m / 2.0, lateral_m, None, false)
    }

    fn step_traffic(&mut self, dt: f64) {
        let accels: Vec<f64> = self
            .vehicles
            .iter()
            .map(|v| {
                let leader = self.leader_on(&v.path, v.s_m, v.length_m / 2.0, 1.6, Some(v.id), true);
                match v.behaviour {
                    Behaviour::Parked => 0.0,
                    Behaviour::BrakeToStop { start_s, decel_mps2 } if self.time_s >= start_s => -decel_mps2,
                    Behaviour::StopAt { stop_at_m } => {
                        let gap = stop_at_m - (v.s_m + v.length_m / 2.0);
                        let line = if gap > -1.0 { Some((gap.max(0.05), 0.0)) } else { None };
                        let tightest = match (leader, line) {
                            (Some(a), Some(b)) => Some(if a.0 < b.0 { a } else { b }),
                            (a, b) => a.or(b),
                        };
                        v.idm.accel(v.speed_mps, tightest)
                    }
                    _ => v.idm.accel(v.speed_mps, leader),
                }
            })
            .collect();
        for (v, a) in self.vehicles.iter_mut().zip(accels) {
            let a = a.clamp(-8.0, v.idm.max_accel_mps2);
            let v_new = (v.speed_mps + a * dt).max(0.0);
            v.s_m += 0.5 * (v.speed_mps + v_new) * dt;
            v.speed_mps = v_new;
            v.brake_lights = brake_lights_lit(a, v_new, v.behaviour);
        }
    }

    fn step_ego(&mut self, motion: EgoMotion, dt: f64) {
        match motion {
            EgoMotion::Control { accel_mps2, curvature_per_m } => {
                // The action space's exact step, with speed clamped at standstill: the world
                // does not reverse even where a chunk brakes past zero.
                let accel =
                    if self.ego.speed_mps + accel_mps2 * dt < 0.0 { -self.ego.speed_mps / dt } else { accel_mps2 };
                let step =
                    pidrive_core::kinematics::action_to_traj(&[[accel, curvature_per_m]], self.ego.speed_mps, dt)[0];
                self.ego.pose = self.ego.pose.compose(step);
                self.ego.speed_mps = (self.ego.speed_mps + accel * dt).max(0.0);
                self.ego.accel_mps2 = accel;
                self.ego.curvature_per_m = curvature_per_m;
            }
            EgoMotion::Pose { pose, speed_mps } => {
                self.ego.accel_mps2 = (speed_mps - self.ego.speed_mps) / dt;
                self.ego.pose = pose;
                self.ego.speed_mps = speed_mps;
            }
        }
    }

    /// Advances the world by `dt` (traffic in `SUBSTEP_S` substeps, the ego by `motion`) and
    /// reports what happened at the end of the step.
    pub fn step(&mut self, motion: EgoMotion, dt: f64) -> StepReport {
        self.step_ego(motion, dt);
        let substeps = (dt / SUBSTEP_S).round().max(1.0) as usize;
        for _ in 0..substeps {
            self.step_traffic(dt / substeps as f64);
        }
        self.time_s += dt;
        self.report()
    }

    /// The state checks of a step, without advancing.
    pub fn report(&mut self) -> StepReport {
        let fp = self.ego_footprint();
        let collision = self.vehicles.iter().find(|v| v.footprint().intersects(&fp)).map(|v| (v.id, v.kind));
        let off_road = fp.corners().iter().any(|c| !self.network.contains(*c));
        let proj = self.ego_on_route();
        self.route_s_hint = proj.s_m;
        StepReport {
            collision,
            off_road,
            route_progress_m: proj.s_m,
            route_offset_m: proj.d_m,
            route_completed: proj.s_m >= self.route.length_m() - 5.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn idm_brakes_for_a_close_stopped_leader() {
        let idm = Idm {
            desired_speed_mps: 15.0,
            time_headway_s: 1.5,
            min_gap_m: 2.0,
            max_accel_mps2: 1.5,
            comfortable_decel_mps2: 2.5,
        };
        assert!(idm.accel(10.0, None) > 0.0);
        assert!(idm.accel(10.0, Some((15.0, 0.0))) < -2.0);
        assert!(idm.accel(15.0, None).abs() < 1e-9);
    }
}
