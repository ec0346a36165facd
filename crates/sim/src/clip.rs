//! Turning a simulated scenario into a `Sample`: run the expert through the scenario, render the
//! camera at t0, and cut history, future and scene context in the t0 frame.
//!
//! A scenario in which the expert collides or leaves the road is rejected and redrawn from the
//! next sub-seed; rejections are counted and reported by `--stats`, never hidden.

use crate::expert::Expert;
use crate::render::{Camera, Palette, RgbImage, render};
use crate::scenario::{Scenario, ScenarioConfig, generate};
use crate::world::World;
use pidrive_core::geometry::{Polygon, Polyline, Pose2, Vec2};
use pidrive_core::kinematics::{DT_S, HISTORY, HORIZON, InverseConfig, traj_to_action};
use pidrive_core::sample::{CameraInfo, PREV_FRAME_STEPS, Sample};
use pidrive_core::scene::{AgentTrack, Command, DrivableArea, EgoGeometry, EgoState, SceneContext};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SynthConfig {
    pub camera: Camera,
    pub scenario: ScenarioConfig,
    /// Scenario redraws before a clip is given up on (an error, not a skip).
    pub max_attempts: u32,
    /// Radius around the ego at t0 of the scene context stored with a sample: 6.4 s at 25 m/s
    /// plus a margin, so every future waypoint lies inside the stored drivable area.
    pub context_radius_m: f64,
    /// Clips per episode and recovery data (`crate::episode`); the default is one clip at
    /// `scenario.t0_s`, unperturbed.
    #[serde(default)]
    pub episode: EpisodeConfig,
    /// Also render the camera `PREV_FRAME_STEPS` records before t0 (`Sample::prev_image_png`),
    /// the second frame of a two-frame policy. Off by default (one frame per clip).
    #[serde(default)]
    pub prev_frame: bool,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            camera: Camera::new(224, 224, 70.0),
            scenario: ScenarioConfig::default(),
            max_attempts: 30,
            context_radius_m: 170.0,
            episode: Default::default(),
            prev_frame: false,
        }
    }
}

/// How an episode is cut into clips.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeConfig {
    /// Clips per scenario episode. 1 keeps the single clip at `ScenarioConfig::t0_s`
    /// (`synthesize`, the data of `WORLD_VERSION` 2 but for the lane changes' commands).
    pub clips_per_episode: usize,
    /// The range the t0s are drawn from (s after the scenario's start; the first needs the
    /// 1.5 s history behind it). The default covers the closed-loop benchmark's drive.
    pub t0_min_s: f64,
    pub t0_max_s: f64,
    /// Fraction of clips whose state at t0 is a perturbed one (recovery data).
    pub recovery_fraction: f64,
    pub recovery: RecoveryConfig,
}

impl Default for EpisodeConfig {
    fn default() -> Self {
        Self {
            clips_per_episode: 1,
            t0_min_s: 1.5,
            t0_max_s: 16.5,
            recovery_fraction: 0.0,
            recovery: Default::default(),
        }
    }
}

/// The bounds of a recovery perturbation (each drawn uniformly within them).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RecoveryConfig {
    /// How long before t0 the expert starts drifting (s).
    pub lead_min_s: f64,
    pub lead_max_s: f64,
    /// The lateral offset from the route the drift aims at by t0 (m; either side; at least a
    /// third of it).
    pub max_offset_m: f64,
    /// A steering bias over the drift (1/m; either sign): heading errors.
    pub max_curvature_bias_per_m: f64,
    /// The desired speed's relative error over the drift (either sign).
    pub max_speed_error: f64,
    /// Of all clips whose drift would start (`lead_*_s` before t0) behind a leader the ego is
    /// closing on (within `episode::LATE_BRAKE_GAP_M`), the fraction cut as late brakes: the
    /// expert does not see the leader until t0 (keeping its line and speed), so that t0 finds
    /// it nearer and faster than it would ever drive, and the label is its braking from there.
    /// Drawn besides `recovery_fraction` (a clip drawn for both is a late brake where it can
    /// be). Without them no clip has a lead close ahead while the ego is not yet braking, and a
    /// policy learns to continue the state's acceleration rather than to brake for what the
    /// camera shows (DESIGN.md §10). Off by default: one frame cannot tell the stopped lead of a
    /// late brake from a followed one at the same gap, and BC trained with them did not brake
    /// (docs/results/braking-2026-12-18.md).
    #[serde(default)]
    pub late_brake_fraction: f64,
}

impl Default for RecoveryConfig {
    fn default() -> Self {
        Self {
            lead_min_s: 0.8,
            lead_max_s: 2.0,
            max_offset_m: 1.2,
            max_curvature_bias_per_m: 0.008,
            max_speed_error: 0.3,
            late_brake_fraction: 0.0,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    #[error("clip seed {seed}: no collision-free, on-road scenario in {attempts} attempts")]
    NoValidScenario { seed: u64, attempts: u32 },
    #[error("clip seed {seed}: inverse kinematics failed: {source}")]
    Kinematics {
        seed: u64,
        #[source]
        source: pidrive_core::kinematics::KinematicsError,
    },
}

/// Per-clip facts for `pidrive synth --stats`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClipStats {
    pub scenario: String,
    pub command: String,
    pub is_night: bool,
    pub attempts: u32,
    pub rejected_collision: u32,
    pub rejected_off_road: u32,
    pub min_route_radius_m: f64,
    /// Round-trip ADE of the fitted chunk against the recorded future.
    pub fit_ade_m: f64,
    /// Time of t0 into the episode (s).
    pub t0_s: f64,
    /// The state at t0 is a perturbed one (recovery data, `episode`).
    pub recovery: bool,
    /// A recovery clip whose perturbation collided or left the road at both sizes: cut from the
    /// nominal drive instead.
    pub recovery_fallback: bool,
    /// The recovery clip's drift was a late brake (`RecoveryConfig::late_brake_fraction`).
    #[serde(default)]
    pub late_brake: bool,
    /// The ego's lateral offset from the route at t0 (m; left positive).
    pub route_offset_m: f64,
}

/// SplitMix64: decorrelates consecutive seeds.
pub fn mix_seed(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn r3(x: f64) -> f64 {
    (x * 1000.0).round() / 1000.0
}

fn round_pose(p: Pose2) -> Pose2 {
    Pose2::new(r3(p.x), r3(p.y), (p.heading * 1e5).round() / 1e5)
}

fn round_vec(v: Vec2) -> Vec2 {
    Vec2::new(r3(v.x), r3(v.y))
}

/// What the simulation recorded at 10 Hz.
#[derive(Clone, Default)]
pub(crate) struct Recording {
    pub(crate) ego: Vec<Pose2>,
    /// Per vehicle id: length, width and poses at every record.
    pub(crate) vehicles: Vec<(u32, f64, f64, Vec<Pose2>)>,
}

impl Recording {
    pub(crate) fn start(world: &World) -> Self {
        Self {
            ego: vec![world.ego.pose],
            vehicles: world.vehicles.iter().map(|v| (v.id, v.length_m, v.width_m, vec![v.pose()])).collect(),
        }
    }

    pub(crate) fn push(&mut self, world: &World) {
        self.ego.push(world.ego.pose);
        for (v, r) in world.vehicles.iter().zip(self.vehicles.iter_mut()) {
            r.3.push(v.pose());
        }
    }

    /// The first `n` records.
    pub(crate) fn truncated(&self, n: usize) -> Self {
        Self {
            ego: self.ego[..n].to_vec(),
            vehicles: self.vehicles.iter().map(|(id, l, w, p)| (*id, *l, *w, p[..n].to_vec())).collect(),
        }
    }
}

/// A clip's camera frames: at t0, and `PREV_FRAME_STEPS` records before it where
/// `SynthConfig::prev_frame` asks for one.
pub(crate) struct Frames {
    pub(crate) now: RgbImage,
    pub(crate) prev: Option<RgbImage>,
}

/// Simulates one clip. `clip_id` and `split` are copied into the sample.
pub fn synthesize(seed: u64, clip_id: &str, split: &str, cfg: &SynthConfig) -> Result<(Sample, ClipStats), SynthError> {
    let t0_index = (cfg.scenario.t0_s / DT_S).round() as usize;
    let (mut rejected_collision, mut rejected_off_road) = (0, 0);
    for attempt in 0..cfg.max_attempts {
        let sub_seed = mix_seed(seed ^ (attempt as u64).wrapping_mul(0xA24B_AED4_963E_E407));
        let sc = generate(sub_seed, None, &cfg.scenario);
        let (rec, frames, command, route_offset_m) = match simulate(&sc, sub_seed, cfg, t0_index) {
            Ok(done) => done,
            Err(Rejected::Collision) => {
                rejected_collision += 1;
                continue;
            }
            Err(Rejected::OffRoad) => {
                rejected_off_road += 1;
                continue;
            }
        };
        let (sample, fit_ade) = build_sample(seed, clip_id, split, cfg, &sc, &rec, t0_index, frames, command)?;
        let stats = ClipStats {
            scenario: sc.kind.as_str().into(),
            command: command.as_str().into(),
            is_night: sample.is_night,
            attempts: attempt + 1,
            rejected_collision,
            rejected_off_road,
            min_route_radius_m: sc.min_route_radius_m,
            fit_ade_m: fit_ade,
            t0_s: t0_index as f64 * DT_S,
            recovery: false,
            recovery_fallback: false,
            late_brake: false,
            route_offset_m,
        };
        return Ok((sample, stats));
    }
    Err(SynthError::NoValidScenario { seed, attempts: cfg.max_attempts })
}

/// Why a simulated scenario is not a clip: the expert collided or left the road within the
/// clip's window (history and future).
pub(crate) enum Rejected {
    Collision,
    OffRoad,
}

/// The expert drives the scenario up to t0 + the horizon (it decides at 20 Hz; records are at
/// 10 Hz): the recording, the camera frame at t0 and the route planner's command there.
fn simulate(
    sc: &Scenario,
    sub_seed: u64,
    cfg: &SynthConfig,
    t0_index: usize,
) -> Result<(Recording, Frames, Command, f64), Rejected> {
    let last_index = t0_index + HORIZON;
    let first_checked = t0_index + 1 - HISTORY;
    let mut world = World::new(sc.network.clone(), sc.vehicles.clone(), sc.ego, sc.route.clone());
    let mut expert = Expert::new(sc.style.clone(), sc.speed_limit_mps, mix_seed(sub_seed), 0.0, sc.ego.curvature_per_m);
    let mut rec = Recording::start(&world);
    let mut at_t0 = None;
    let mut prev = None;
    let palette = Palette::for_lighting(sc.lighting, sc.palette_tint);
    for k in 1..=last_index {
        let mut report = Default::default();
        for _ in 0..2 {
            let motion = expert.control(&world, DT_S / 2.0);
            report = world.step(motion, DT_S / 2.0);
            if k >= first_checked && (report.collision.is_some() || report.off_road) {
                break;
            }
        }
        if k >= first_checked {
            if report.collision.is_some() {
                return Err(Rejected::Collision);
            }
            if report.off_road {
                return Err(Rejected::OffRoad);
            }
        }
        rec.push(&world);
        let view = || render(&cfg.camera, &world.network, &world.vehicles, &world.ego, sc.lighting, &palette);
        if cfg.prev_frame && k + PREV_FRAME_STEPS == t0_index {
            prev = Some(view());
        }
        if k == t0_index {
            at_t0 = Some((view(), sc.command_at(report.route_progress_m), report.route_offset_m));
        }
    }
    let (now, command, offset) = at_t0.expect("t0 reached");
    Ok((rec, Frames { now, prev }, command, offset))
}

/// The sample of a recording at t0 (history, future, the fitted actions, the ego state, the
/// scene context, all in the t0 frame), and the fit's ADE against the recorded future.
#[allow(clippy::too_many_arguments)]
pub(crate) fn build_sample(
    seed: u64,
    clip_id: &str,
    split: &str,
    cfg: &SynthConfig,
    sc: &Scenario,
    rec: &Recording,
    t0_index: usize,
    frames: Frames,
    command: Command,
) -> Result<(Sample, f64), SynthError> {
    let last_index = t0_index + HORIZON;
    let origin = rec.ego[t0_index];
    let history: Vec<Pose2> =
        rec.ego[t0_index + 1 - HISTORY..=t0_index].iter().map(|p| round_pose(origin.relative(*p))).collect();
    let future: Vec<Pose2> =
        rec.ego[t0_index + 1..=last_index].iter().map(|p| round_pose(origin.relative(*p))).collect();
    let inv = InverseConfig::default();
    let fit =
        traj_to_action(&history, &future, None, &inv).map_err(|source| SynthError::Kinematics { seed, source })?;
    let ego_state = EgoState::from_history(&history, &inv).map_err(|source| SynthError::Kinematics { seed, source })?;
    let back = pidrive_core::kinematics::action_to_traj(&fit.actions, fit.v0_mps, DT_S);
    let fit_ade = pidrive_core::metrics::ade(&back, &future);
    let sample = Sample {
        clip_id: clip_id.to_string(),
        split: split.to_string(),
        source: "synthetic".into(),
        scenario: sc.kind.as_str().into(),
        is_night: sc.lighting == crate::render::Lighting::Night,
        command,
        command_source: "route_planner".into(),
        image_png: frames.now.encode_png(),
        prev_image_png: frames.prev.map(|f| f.encode_png()).unwrap_or_default(),
        camera: camera_info(&cfg.camera),
        history,
        future,
        actions: fit.actions.iter().map(|a| [(a[0] * 1e6).round() / 1e6, (a[1] * 1e8).round() / 1e8]).collect(),
        v0_mps: (fit.v0_mps * 1e6).round() / 1e6,
        ego_state,
        scene: scene_context(sc, rec, origin, t0_index, cfg),
    };
    Ok((sample, fit_ade))
}

/// The scene context in the t0 frame: road polygons and agents within `context_radius_m`, the
/// route and the lane reference cropped around the ego.
fn scene_context(sc: &Scenario, rec: &Recording, origin: Pose2, t0_index: usize, cfg: &SynthConfig) -> SceneContext {
    let last_index = t0_index + HORIZON;
    let centre = origin.position();
    let to_local = |p: Vec2| round_vec(origin.inverse_transform_point(p));
    let polygons = sc
        .network
        .polygons_near(centre, cfg.context_radius_m)
        .into_iter()
        .map(|poly| Polygon::new(poly.points.into_iter().map(to_local).collect()))
        .collect();
    let agents = rec
        .vehicles
        .iter()
        .filter(|(_, _, _, poses)| poses[t0_index].position().dist(centre) < cfg.context_radius_m)
        .map(|(id, l, w, poses)| AgentTrack {
            id: *id,
            kind: pidrive_core::scene::AgentKind::Vehicle,
            length_m: r3(*l),
            width_m: r3(*w),
            poses: poses[t0_index..=last_index].iter().map(|p| round_pose(origin.relative(*p))).collect(),
        })
        .collect();
    let crop = |path: &crate::path::Path| -> Polyline {
        let s = path.project(centre).s_m;
        let sub = path.sub_path(s - 20.0, s + cfg.context_radius_m + 40.0).unwrap_or_else(|| path.clone());
        Polyline::new(sub.points().into_iter().map(to_local).collect())
    };
    SceneContext {
        drivable_area: DrivableArea::Polygons { polygons },
        agents,
        route: crop(&sc.route),
        lane_reference: Some(crop(sc.lane_reference_at(sc.route.project(centre).s_m))),
        ego: EgoGeometry::default(),
    }
}

/// The pinhole camera as a sample records it.
fn camera_info(cam: &Camera) -> CameraInfo {
    let f = cam.focal_px();
    CameraInfo {
        width: cam.width,
        height: cam.height,
        fx_px: f,
        fy_px: f,
        cx_px: cam.width as f64 / 2.0,
        cy_px: cam.height as f64 / 2.0,
        forward_m: cam.forward_m,
        height_m: cam.height_m,
        pitch_rad: cam.pitch_rad,
    }
}
