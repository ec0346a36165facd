//! Closed-loop driving in the synthetic world (the paper's open question, DESIGN.md §7): the policy sees
//! the rendered front camera, its ego state and the route's command at a replanning rate,
//! outputs a 6.4 s chunk, and the ego executes its first steps through the unicycle model while
//! traffic reacts.
//!
//! The benchmark: `routes` seeded routes cycling through the scenario kinds (junction turns,
//! lane changes, braking and stopped lead vehicles, bends, cruising), day and night alternating.
//! Every route is checked with the expert driver first (a route the expert cannot drive cleanly
//! is redrawn, counted). The expert drives the first 1.5 s (the policy needs its 16-pose history), then
//! the driver under test takes over; the route's goal is the progress the expert makes in
//! `duration_s` after take-over, and the time budget is `time_factor` × `duration_s`. A route
//! runs for the whole budget (reaching the goal early does not end it: the traffic is still
//! there) unless an infraction ends it or the ego reaches the end of the mapped route.
//!
//! Route following (CARLA leaderboard semantics, DESIGN.md §7): progress counts along the
//! commanded route only; leaving the route corridor (`DEVIATION_M` off the route for
//! `DEVIATION_STEPS` steps: a wrong turn, straight on where the command turns, a lane change
//! missed past its deadline) is a route deviation that ends the route; route completion RC
//! counts progress only at steps with the ego in the route's lane (`IN_LANE_M`), so it stops
//! where the ego left the route. Where the expert stopped (behind a stopped vehicle),
//! stopping within `STOP_TOLERANCE_M` of its stop point completes the route. Driving with the
//! footprint's centre on an oncoming lane outside junctions is a wrong-lane infraction (count and
//! fraction of time).
//!
//! Two scores per route. The headline `driving_score` is the strict one, NAVSIM's closed-loop
//! reading: an at-fault collision (the ego is at fault unless it was standing or was hit from
//! behind) or leaving the drivable area zeroes it; otherwise DS = RC × timeout 0.7 (the budget
//! ran out before the goal) × (1 − the wrong-lane fraction of time). `driving_score_b2d` is the
//! Bench2Drive form: RC × vehicle collision 0.6 × static collision 0.65 × off-road 0.65 (CARLA's
//! layout collision: our roads have no kerbs to hit) × timeout 0.7. Collisions and leaving the
//! road end the route. Comfort (NAVSIM bounds) and longitudinal jerk RMS on the executed 10 Hz
//! trajectory; the model's time per replan (amortised over the routes, which step in lockstep so
//! one batched call serves them all) and the control rate it allows. Summaries carry a 95%
//! bootstrap interval of the mean score over routes (`crate::stats`).

use crate::clip_noise;
use anyhow::Result;
use burn::prelude::*;
use pidrive_core::geometry::Pose2;
use pidrive_core::kinematics::{DT_S, HISTORY, InverseConfig};
use pidrive_core::metrics::{ComfortBounds, comfort, longitudinal_jerk};
use pidrive_core::sample::PREV_FRAME_STEPS;
use pidrive_core::scene::{AgentKind, Command, EgoState};
use pidrive_model::policy::{Policy, PolicyInput};
use pidrive_sim::expert::Expert;
use pidrive_sim::render::{Camera, Palette, RgbImage, render};
use pidrive_sim::scenario::{Scenario, ScenarioConfig, generate};
use pidrive_sim::world::{EgoMotion, StepReport, World};
use pidrive_sim::{Lighting, ScenarioKind, mix_seed};
use serde::Serialize;
use std::collections::VecDeque;
use std::time::Instant;

/// Bench2Drive's infraction multipliers.
pub const PENALTY_VEHICLE: f64 = 0.6;
pub const PENALTY_STATIC: f64 = 0.65;
pub const PENALTY_OFF_ROAD: f64 = 0.65;
pub const PENALTY_TIMEOUT: f64 = 0.7;

/// Leaving the route corridor: farther than this from the route (m; a lane width is 3.2–3.8 m)…
pub const DEVIATION_M: f64 = 3.0;
/// … for this many consecutive 10 Hz steps is a route deviation.
pub const DEVIATION_STEPS: usize = 10;
/// Progress counts only at steps with the ego's position (its rear axle) within this of the
/// route, so a deviated or off-road route's completion stops where it left the route's lane.
pub const IN_LANE_M: f64 = 1.5;
/// Where the expert ended standing, progress within this of its stop point completes the route.
pub const STOP_TOLERANCE_M: f64 = 3.0;
/// Below this speed the ego is standing: a collision then is not its fault.
pub const STANDING_MPS: f64 = 0.5;

/// Which route seeds a benchmark draws: validation routes for development, test routes for the
/// final report, training routes for closed-loop training; the three never coincide.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RouteSplit {
    #[default]
    Val,
    Test,
    Train,
}

impl RouteSplit {
    /// Mixed into every route seed of the split.
    fn salt(self) -> u64 {
        match self {
            RouteSplit::Val => 0x7661_6c5f_726f_7574,
            RouteSplit::Test => 0x7465_7374_5f72_6f75,
            RouteSplit::Train => 0x7472_6169_6e5f_726f,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            RouteSplit::Val => "val",
            RouteSplit::Test => "test",
            RouteSplit::Train => "train",
        }
    }
}

impl std::str::FromStr for RouteSplit {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "val" => Ok(RouteSplit::Val),
            "test" => Ok(RouteSplit::Test),
            "train" => Ok(RouteSplit::Train),
            other => Err(format!("route split {other:?}: expected val, test or train")),
        }
    }
}

/// The scenario kinds of the benchmark, in route order.
pub const ROUTE_KINDS: [ScenarioKind; 9] = [
    ScenarioKind::JunctionLeft,
    ScenarioKind::JunctionRight,
    ScenarioKind::LaneChangeLeft,
    ScenarioKind::LaneChangeRight,
    ScenarioKind::LeadBrakes,
    ScenarioKind::StoppedVehicle,
    ScenarioKind::Bend,
    ScenarioKind::JunctionStraight,
    ScenarioKind::Cruise,
];

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DriveConfig {
    pub routes: usize,
    pub seed: u64,
    /// Whose route seeds: validation (the default), test or training.
    pub split: RouteSplit,
    /// Replanning rate (Hz); the ego executes 10/rate steps of each chunk.
    pub rate_hz: f64,
    /// The expert's drive after take-over that sets each route's goal.
    pub duration_s: f64,
    pub time_factor: f64,
    /// Routes whose every frame is kept (for the animations).
    pub record_routes: usize,
    /// A branched drive (`Branch`): one per driven route, or empty (every route its own).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub branches: Vec<Branch>,
}

/// One copy of a route in a branched drive (closed-loop GRPO's per-decision advantages,
/// DESIGN.md §5.5). The copies of a `group` share every decision's noise, drawn as a plain drive
/// draws route `group`'s, at `base_scale`; at `tick` each copy draws its own at `explore_scale`
/// and executes the chunk it sampled for `hold_ticks` steps without replanning. A copy ends at
/// `end_tick` (as a budget run out) or earlier, as any route. The policy's `noise_scale`
/// multiplies both scales.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Branch {
    pub group: usize,
    pub tick: usize,
    pub base_scale: f32,
    pub explore_scale: f32,
    pub hold_ticks: usize,
    pub end_tick: usize,
}

impl Branch {
    /// The noise of this copy's decision at `tick`: the group's, or at the branch its own.
    fn noise(&self, seed: u64, pos: usize, tick: usize, len: usize) -> Vec<f32> {
        let (key, scale) = if tick == self.tick {
            (BRANCH_NOISE_KEY + pos, self.explore_scale)
        } else {
            (self.group, self.base_scale)
        };
        clip_noise(seed, key, tick, len).into_iter().map(|x| x * scale).collect()
    }
}

/// Offsets a branch copy's own noise from every group's (a route's position in a drive).
const BRANCH_NOISE_KEY: usize = 1 << 32;

impl DriveConfig {
    /// World steps (10 Hz) between replannings: the ego executes this many steps of each chunk.
    pub fn steps_per_replan(&self) -> usize {
        ((1.0 / self.rate_hz) / DT_S).round().max(1.0) as usize
    }
}

impl Default for DriveConfig {
    fn default() -> Self {
        Self {
            routes: 18,
            seed: 0,
            split: RouteSplit::Val,
            rate_hz: 10.0,
            duration_s: 12.0,
            time_factor: 1.5,
            record_routes: 0,
            branches: Vec::new(),
        }
    }
}

/// Who drives.
pub enum Driver<'a> {
    Expert,
    /// Keep the speed, drive straight (zero acceleration and curvature).
    ConstantVelocity,
    Policy(&'a Policy),
    /// The policy with its camera blanked (every pixel 0 → −1.0, as `pidrive eval
    /// --blank-camera`): what it drives from the ego state and the command alone.
    Blind(&'a Policy),
    /// A scripted controller: (the route's position in the driven list, its world) → (a, κ), held for
    /// the replanning interval (tests, hand-written baselines).
    Scripted(&'a dyn Fn(usize, &World) -> [f64; 2]),
    /// DAgger's mixture: at every replanning the expert drives the next interval with
    /// probability `beta` (a seeded draw per route and tick), the policy otherwise.
    Mixed {
        policy: &'a Policy,
        beta: f64,
        seed: u64,
    },
}

impl Driver<'_> {
    /// The policy that plans, if any.
    fn policy(&self) -> Option<(&Policy, bool)> {
        match self {
            Driver::Policy(p) | Driver::Mixed { policy: p, .. } => Some((p, false)),
            Driver::Blind(p) => Some((p, true)),
            _ => None,
        }
    }
}

/// A state a driver visited, as the policy sees it at a replanning: the route, its world and
/// the route's expert (to label the state: `pidrive_sim::episode::label_state`), the executed
/// 10 Hz poses so far (world frame, oldest first), the tick, and a two-frame policy's camera
/// `PREV_FRAME_STEPS` before (its second image; `None` for any other driver).
pub struct Visit<'a> {
    pub route: &'a Route,
    pub world: &'a World,
    pub expert: &'a Expert,
    pub poses: &'a [Pose2],
    pub tick: usize,
    pub prev_view: Option<&'a RgbImage>,
}

/// One benchmark route, validated with the expert.
#[derive(Clone)]
pub struct Route {
    pub index: usize,
    pub kind: ScenarioKind,
    pub night: bool,
    pub seed: u64,
    pub scenario: Scenario,
    /// Route arc length at take-over and the goal.
    pub start_m: f64,
    pub goal_m: f64,
    /// Expert redraws before this route was clean.
    pub redraws: u32,
    /// The expert ended its drive standing (behind a stopped vehicle or a queue).
    pub expert_stopped: bool,
}

impl Route {
    /// The route arc length that completes the route: the expert's progress, less
    /// `STOP_TOLERANCE_M` where the expert ended standing.
    pub fn goal_for_completion_m(&self) -> f64 {
        if self.expert_stopped { self.goal_m - STOP_TOLERANCE_M } else { self.goal_m }
    }
}

const WARMUP_STEPS: usize = HISTORY - 1;

/// The world and the expert of a route at t = 0 (the expert's style and seed are the route's).
fn start(sc: &Scenario, seed: u64) -> (World, Expert) {
    let world = World::new(sc.network.clone(), sc.vehicles.clone(), sc.ego, sc.route.clone());
    let expert = Expert::new(sc.style.clone(), sc.speed_limit_mps, mix_seed(seed), 0.0, sc.ego.curvature_per_m);
    (world, expert)
}

/// The expert drives 0.1 s (two 20 Hz decisions); the end-of-step report.
fn expert_step(world: &mut World, expert: &mut Expert) -> StepReport {
    let motion = expert.control(world, DT_S / 2.0);
    let first = world.step(motion, DT_S / 2.0);
    let motion = expert.control(world, DT_S / 2.0);
    let second = world.step(motion, DT_S / 2.0);
    over_both_substeps(first, second)
}

/// A 10 Hz step's report from its two 20 Hz substeps: the second's state, with a collision or
/// leaving the road in either.
fn over_both_substeps(first: StepReport, mut second: StepReport) -> StepReport {
    second.collision = second.collision.or(first.collision);
    second.off_road |= first.off_road;
    second
}

/// The seeded benchmark: route `i` is kind `ROUTE_KINDS[i % 9]`, night on odd `i`, its seed a
/// function of (`cfg.seed`, `cfg.split`, `i`, redraw).
pub fn benchmark_routes(cfg: &DriveConfig) -> Vec<Route> {
    (0..cfg.routes)
        .map(|index| {
            let kind = ROUTE_KINDS[index % ROUTE_KINDS.len()];
            let night = index % 2 == 1;
            let scfg = ScenarioConfig { night_fraction: if night { 1.0 } else { 0.0 }, ..Default::default() };
            for redraws in 0u32.. {
                let seed = route_seed(cfg, index, redraws);
                let scenario = generate(seed, Some(kind), &scfg);
                let (route, clean) = route_from(index, seed, scenario, cfg);
                if clean || redraws >= 30 {
                    return Route { redraws, ..route };
                }
            }
            unreachable!()
        })
        .collect()
}

/// The seed of route `index`'s `redraws`-th draw in `cfg.split`.
pub fn route_seed(cfg: &DriveConfig, index: usize, redraws: u32) -> u64 {
    mix_seed(
        cfg.seed ^ cfg.split.salt() ^ mix_seed(index as u64) ^ (redraws as u64).wrapping_mul(0xA24B_AED4_963E_E407),
    )
}

/// A route from a scenario: the expert drives the warm-up and `duration_s` after take-over,
/// which sets the start, the goal and whether the expert ended standing; and whether it drove
/// cleanly (no collision, on the road, in its lane, in the route corridor).
pub fn route_from(index: usize, seed: u64, scenario: Scenario, cfg: &DriveConfig) -> (Route, bool) {
    let steps = (cfg.duration_s / DT_S).round() as usize;
    let (mut world, mut expert) = start(&scenario, seed);
    let mut clean = true;
    let mut start_m = 0.0;
    let mut last = world.report();
    for k in 0..WARMUP_STEPS + steps {
        last = expert_step(&mut world, &mut expert);
        let wrong_lane = world.ego_in_oncoming_lane();
        if last.collision.is_some() || last.off_road || wrong_lane || last.route_offset_m.abs() > DEVIATION_M {
            clean = false;
            break;
        }
        if k + 1 == WARMUP_STEPS {
            start_m = last.route_progress_m;
        }
    }
    let route = Route {
        index,
        kind: scenario.kind,
        night: scenario.lighting == Lighting::Night,
        seed,
        goal_m: last.route_progress_m,
        start_m,
        expert_stopped: world.ego.speed_mps < STANDING_MPS,
        scenario,
        redraws: 0,
    };
    (route, clean)
}

/// A recorded frame (for the animations): the camera and the world state.
#[derive(Clone, Debug)]
pub struct Frame {
    pub time_s: f64,
    pub camera: RgbImage,
    pub ego: Pose2,
    pub vehicles: Vec<pidrive_core::geometry::OrientedBox>,
    /// The current plan, world frame.
    pub plan: Vec<Pose2>,
    pub command: Command,
}

/// What happened on one route.
#[derive(Clone, Debug, Serialize)]
pub struct RouteResult {
    pub route: usize,
    pub kind: String,
    pub night: bool,
    pub route_completion: f64,
    pub collision_vehicle: bool,
    pub collision_static: bool,
    pub off_road: bool,
    pub timeout: bool,
    pub completed: bool,
    /// The Bench2Drive multipliers' product.
    pub penalty: f64,
    /// The strict score (NAVSIM's closed-loop reading; see the module doc).
    pub driving_score: f64,
    /// RC × the Bench2Drive multipliers.
    pub driving_score_b2d: f64,
    /// The route ended by leaving the route corridor.
    pub route_deviation: bool,
    /// A collision the ego is at fault for (it was moving, and was not hit from behind).
    pub at_fault_collision: bool,
    /// Entries into an oncoming lane, and the fraction of the driven time spent there.
    pub wrong_lane_count: usize,
    pub wrong_lane_fraction: f64,
    pub driven_s: f64,
    pub comfort: f64,
    pub jerk_rms_mps3: f64,
    pub mean_speed_mps: f64,
    #[serde(skip)]
    pub frames: Vec<Frame>,
}

/// Aggregates over routes (the `closed_loop` entry of `report.json`).
#[derive(Clone, Debug, Serialize)]
pub struct ClosedLoopSummary {
    pub routes: usize,
    /// The strict score's mean over routes, and its 95% bootstrap interval.
    pub driving_score: f64,
    pub driving_score_ci95: [f64; 2],
    /// The Bench2Drive score's mean over routes.
    pub driving_score_b2d: f64,
    pub route_completion: f64,
    /// Fractions of routes.
    pub collision_vehicle: f64,
    pub collision_static: f64,
    pub off_road: f64,
    pub timeout: f64,
    pub completed: f64,
    pub route_deviation: f64,
    pub at_fault_collision: f64,
    /// Routes with a wrong-lane entry (fraction), entries per route, and the mean fraction of
    /// driven time on an oncoming lane.
    pub wrong_lane: f64,
    pub wrong_lane_count: f64,
    pub wrong_lane_time: f64,
    pub comfort: f64,
    pub jerk_rms_mps3: f64,
    /// Model time per replan per route (ms; amortised over the lockstep batch) and the control
    /// rate that allows; the expert and constant velocity report their own controller's time.
    pub infer_ms: f64,
    pub control_hz: f64,
    pub rate_hz: f64,
    /// Where the drive's wall time went (`pidrive bench rollout` reads it).
    pub timing: DriveTiming,
}

/// A drive's time by part, seconds over all routes: rendering the policy's camera frames (and
/// its state), the driver's controls (the policy's batched calls, the expert's planner), the
/// world's steps (and the benchmark's bookkeeping); `route_steps` 10 Hz steps were driven.
#[derive(Clone, Debug, Default, Serialize)]
pub struct DriveTiming {
    pub route_steps: usize,
    pub replans: usize,
    pub render_s: f64,
    pub policy_s: f64,
    pub world_s: f64,
    pub wall_s: f64,
}

struct Episode {
    world: World,
    expert: Expert,
    /// 10 Hz poses, oldest first.
    poses: Vec<Pose2>,
    plan: Vec<[f64; 2]>,
    plan_poses: Vec<Pose2>,
    cursor: usize,
    done: Option<RouteResult>,
    ticks: usize,
    start_m: f64,
    /// The best route completion so far.
    best_rc: f64,
    /// Consecutive steps out of the route corridor.
    deviation_steps: usize,
    /// Steps and entries on an oncoming lane.
    wrong_lane_steps: usize,
    wrong_lane_count: usize,
    in_wrong_lane: bool,
    frames: Vec<Frame>,
    /// The expert drives the current replanning interval (`Driver::Mixed`).
    expert_drives: bool,
    /// A two-frame policy's camera at the last `PREV_FRAME_STEPS + 1` steps, oldest first (the
    /// last is now): its second image is the first. Empty for any other driver.
    views: VecDeque<RgbImage>,
    /// The route's time budget (steps): the drive's, or a branch copy's end.
    budget: usize,
    /// No replanning before this tick (a branch copy executing its exploring chunk).
    hold_until: usize,
}

impl Episode {
    /// A two-frame policy's second image now: the frame `PREV_FRAME_STEPS` ago.
    fn prev_view(&self) -> Option<&RgbImage> {
        (self.views.len() == PREV_FRAME_STEPS + 1).then(|| &self.views[0])
    }
}

/// The earlier camera frames a two-frame policy reads (`Episode::views`): rendered after every
/// step, at the policy's camera.
struct ViewHistory {
    camera: Camera,
}

impl ViewHistory {
    fn for_driver(driver: &Driver) -> Option<Self> {
        let (policy, blind) = driver.policy()?;
        (policy.model.cfg.num_images == 2 && !blind)
            .then(|| Self { camera: camera_for(policy.model.cfg.vision.image_size) })
    }

    fn remember(&self, e: &mut Episode, route: &Route) {
        e.views.push_back(render_world(&self.camera, &e.world, route));
        while e.views.len() > PREV_FRAME_STEPS + 1 {
            e.views.pop_front();
        }
    }
}

fn camera_for(size: usize) -> Camera {
    Camera::new(size as u32, size as u32, 70.0)
}

/// Drives every route with `driver`.
pub fn drive(
    driver: &Driver,
    routes: &[Route],
    cfg: &DriveConfig,
    device: &Device,
) -> Result<(Vec<RouteResult>, ClosedLoopSummary)> {
    drive_observed(driver, routes, cfg, device, &mut |_| Ok(()))
}

/// `drive`, showing `observe` every active route's state at every replanning, before the plan.
pub fn drive_observed(
    driver: &Driver,
    routes: &[Route],
    cfg: &DriveConfig,
    device: &Device,
    observe: &mut dyn FnMut(Visit) -> Result<()>,
) -> Result<(Vec<RouteResult>, ClosedLoopSummary)> {
    drive_recorded(driver, routes, cfg, device, observe, &mut |_| Ok(()))
}

/// One decision of a policy driver: the route's position in the driven list, the tick, what the
/// policy saw (camera frame, state, command) and the chunk it chose (physical units). Under
/// `Driver::Mixed` an interval the expert drives still has its (unexecuted) decision.
pub struct Decision<'a> {
    pub route_pos: usize,
    pub tick: usize,
    pub rgb: &'a [u8],
    pub prev_rgb: Option<&'a [u8]>,
    pub state: EgoState,
    pub command: Command,
    pub chunk: &'a [[f64; 2]],
}

/// `drive_observed`, also handing `decide` every policy decision as it is made (closed-loop
/// GRPO trains on them).
pub fn drive_recorded(
    driver: &Driver,
    routes: &[Route],
    cfg: &DriveConfig,
    device: &Device,
    observe: &mut dyn FnMut(Visit) -> Result<()>,
    decide: &mut dyn FnMut(Decision) -> Result<()>,
) -> Result<(Vec<RouteResult>, ClosedLoopSummary)> {
    anyhow::ensure!(cfg.rate_hz > 0.0 && cfg.rate_hz <= 10.0, "rate_hz must be in (0, 10]");
    let exec = cfg.steps_per_replan();
    let budget = (cfg.time_factor * cfg.duration_s / DT_S).round() as usize;
    let wall = Instant::now();
    anyhow::ensure!(
        cfg.branches.is_empty() || cfg.branches.len() == routes.len(),
        "a branched drive needs one branch per route ({} for {} routes)",
        cfg.branches.len(),
        routes.len()
    );
    let horizon = driver.policy().map_or(usize::MAX, |(p, _)| p.model.cfg.action_horizon);
    for b in &cfg.branches {
        anyhow::ensure!(
            b.tick % exec == 0 && b.end_tick > b.tick && (1..=horizon).contains(&b.hold_ticks),
            "branch {b:?}: its tick must be a decision tick (a multiple of {exec}), its end after it, and its \
             hold 1 to {horizon} steps (the chunk)"
        );
    }
    let history = ViewHistory::for_driver(driver);
    let mut eps: Vec<Episode> = (0..routes.len())
        .map(|i| {
            let budget = cfg.branches.get(i).map_or(budget, |b| b.end_tick.min(budget));
            start_episode(&routes[i], history.as_ref(), budget)
        })
        .collect();
    let mut clock = ModelClock::default();
    for tick in 0..budget {
        let active: Vec<usize> = (0..eps.len()).filter(|&i| eps[i].done.is_none()).collect();
        if active.is_empty() {
            break;
        }
        if tick % exec == 0 {
            let planning: Vec<usize> = active.iter().copied().filter(|&i| eps[i].hold_until <= tick).collect();
            for &i in &planning {
                let (e, route) = (&eps[i], &routes[i]);
                let prev_view = e.prev_view();
                observe(Visit { route, world: &e.world, expert: &e.expert, poses: &e.poses, tick, prev_view })?;
            }
            if !planning.is_empty() {
                replan(driver, &mut eps, routes, &planning, tick, exec, cfg, device, &mut clock, decide)?;
            }
            for &i in &planning {
                if let Some(b) = cfg.branches.get(i).filter(|b| b.tick == tick) {
                    eps[i].hold_until = tick + b.hold_ticks;
                }
            }
        }
        let t = Instant::now();
        for &i in &active {
            execute_step(driver, &mut eps[i], &routes[i], cfg, &mut clock);
        }
        clock.world_s += t.elapsed().as_secs_f64();
        if let Some(h) = &history {
            let t = Instant::now();
            for &i in &active {
                if eps[i].done.is_none() {
                    h.remember(&mut eps[i], &routes[i]);
                }
            }
            clock.render_s += t.elapsed().as_secs_f64();
        }
        clock.route_steps += active.len();
    }
    for (e, r) in eps.iter_mut().zip(routes) {
        if e.done.is_none() {
            let rc = e.best_rc;
            e.done = Some(finish(e, rc, Ending { timeout: rc < 1.0, ..Default::default() }, r));
        }
    }
    let results: Vec<RouteResult> = eps.into_iter().map(|e| e.done.expect("finished")).collect();
    let infer_ms = clock.model_s * 1e3 / clock.replans.max(1) as f64;
    let mut summary = summarise(&results, infer_ms, cfg.rate_hz);
    summary.timing = DriveTiming {
        route_steps: clock.route_steps,
        replans: clock.replans,
        render_s: clock.render_s,
        policy_s: clock.model_s,
        // The expert's planner runs inside its step and was booked as the driver's.
        world_s: (clock.world_s - clock.expert_s).max(0.0),
        wall_s: wall.elapsed().as_secs_f64(),
    };
    Ok((results, summary))
}

/// The driver's time: seconds spent choosing controls (`expert_s` of it inside the world
/// steps), rendering its inputs and stepping the world; route-replans and route-steps made.
#[derive(Default)]
struct ModelClock {
    model_s: f64,
    expert_s: f64,
    render_s: f64,
    world_s: f64,
    replans: usize,
    route_steps: usize,
}

/// A route's world after the expert's warm-up (the 16-pose history the policy needs, and the
/// earlier frames a two-frame policy reads), with `budget` steps to drive.
fn start_episode(r: &Route, history: Option<&ViewHistory>, budget: usize) -> Episode {
    let (mut world, mut expert) = start(&r.scenario, r.seed);
    let mut poses = vec![world.ego.pose];
    let mut views = VecDeque::new();
    for k in 1..=WARMUP_STEPS {
        expert_step(&mut world, &mut expert);
        poses.push(world.ego.pose);
        if let Some(v) = history.filter(|_| k + PREV_FRAME_STEPS >= WARMUP_STEPS) {
            views.push_back(render_world(&v.camera, &world, r));
        }
    }
    let start_m = world.report().route_progress_m;
    Episode {
        world,
        expert,
        poses,
        plan: Vec::new(),
        plan_poses: Vec::new(),
        cursor: 0,
        done: None,
        ticks: 0,
        start_m,
        best_rc: 0.0,
        deviation_steps: 0,
        wrong_lane_steps: 0,
        wrong_lane_count: 0,
        in_wrong_lane: false,
        frames: Vec::new(),
        expert_drives: false,
        views,
        budget,
        hold_until: 0,
    }
}

/// A new plan for every active route: one batched policy call (or the baseline's plan), each
/// plan's poses for the animation, its cursor reset.
#[allow(clippy::too_many_arguments)]
fn replan(
    driver: &Driver,
    eps: &mut [Episode],
    routes: &[Route],
    active: &[usize],
    tick: usize,
    exec: usize,
    cfg: &DriveConfig,
    device: &Device,
    clock: &mut ModelClock,
    decide: &mut dyn FnMut(Decision) -> Result<()>,
) -> Result<()> {
    let t = Instant::now();
    let plans: Vec<Vec<[f64; 2]>> = match driver {
        Driver::Expert => vec![Vec::new(); active.len()],
        Driver::ConstantVelocity => vec![vec![[0.0, 0.0]; exec]; active.len()],
        Driver::Scripted(control) => active.iter().map(|&i| vec![control(i, &eps[i].world); exec]).collect(),
        Driver::Policy(_) | Driver::Blind(_) | Driver::Mixed { .. } => {
            let (policy, blind) = driver.policy().expect("a policy driver");
            let t_render = Instant::now();
            let inputs = policy_inputs(policy, blind, eps, routes, active)?;
            clock.render_s += t_render.elapsed().as_secs_f64();
            let t_model = Instant::now();
            let chunks = plan_batch(policy, &inputs, cfg, active, tick, device)?;
            clock.model_s += t_model.elapsed().as_secs_f64();
            for (j, (&i, chunk)) in active.iter().zip(&chunks).enumerate() {
                let input = inputs.get(j);
                let (rgb, prev_rgb, state, command) = (input.rgb, input.prev_rgb, input.state, input.command);
                decide(Decision { route_pos: i, tick, rgb, prev_rgb, state, command, chunk })?;
            }
            chunks
        }
    };
    if driver.policy().is_none() {
        clock.model_s += t.elapsed().as_secs_f64();
    }
    if let Driver::Mixed { beta, seed, .. } = driver {
        for &i in active {
            let u = (mix_seed(*seed ^ mix_seed(routes[i].index as u64) ^ (tick as u64).wrapping_mul(0x9E37)) >> 11)
                as f64
                / (1u64 << 53) as f64;
            eps[i].expert_drives = u < *beta;
        }
    }
    clock.replans += active.len();
    for (&i, plan) in active.iter().zip(plans) {
        let e = &mut eps[i];
        e.plan_poses = pidrive_core::kinematics::action_to_traj(&plan, e.world.ego.speed_mps, DT_S)
            .iter()
            .map(|p| e.world.ego.pose.compose(*p))
            .collect();
        e.plan = plan;
        e.cursor = 0;
    }
    Ok(())
}

/// What the policy sees of each active route: the camera frame (and a two-frame policy's
/// earlier one), the state from its last 16 executed poses, and the route planner's command.
struct PolicyInputs {
    rgb: Vec<Vec<u8>>,
    prev_rgb: Vec<Option<Vec<u8>>>,
    states: Vec<EgoState>,
    commands: Vec<Command>,
}

impl PolicyInputs {
    fn get(&self, j: usize) -> PolicyInput<'_> {
        let (rgb, prev_rgb) = (&self.rgb[j][..], self.prev_rgb[j].as_deref());
        PolicyInput { rgb, prev_rgb, state: self.states[j], command: self.commands[j] }
    }
}

fn policy_inputs(
    policy: &Policy,
    blind: bool,
    eps: &[Episode],
    routes: &[Route],
    active: &[usize],
) -> Result<PolicyInputs> {
    let image_size = policy.model.cfg.vision.image_size;
    let camera = camera_for(image_size);
    let inv = InverseConfig::default();
    let two_frames = policy.model.cfg.num_images == 2;
    let mut inputs = PolicyInputs { rgb: Vec::new(), prev_rgb: Vec::new(), states: Vec::new(), commands: Vec::new() };
    for &i in active {
        let (e, route) = (&eps[i], &routes[i]);
        let origin = *e.poses.last().expect("history");
        let hist: Vec<Pose2> = e.poses[e.poses.len() - HISTORY..].iter().map(|p| origin.relative(*p)).collect();
        inputs.states.push(EgoState::from_history(&hist, &inv)?);
        inputs.commands.push(route.scenario.command_at(e.world.ego_on_route().s_m));
        if blind {
            // Nothing to render: every pixel 0 (→ −1.0), as `evaluate`'s ablation.
            let black = vec![0; image_size * image_size * 3];
            inputs.prev_rgb.push(two_frames.then(|| black.clone()));
            inputs.rgb.push(black);
            continue;
        }
        match e.views.back() {
            // A two-frame policy's frames were rendered as the steps were made.
            Some(now) => inputs.rgb.push(now.data.clone()),
            None => inputs.rgb.push(render_world(&camera, &e.world, route).data),
        }
        inputs.prev_rgb.push(e.prev_view().map(|v| v.data.clone()));
    }
    Ok(inputs)
}

/// The route's world through `camera`, in the scenario's light.
fn render_world(camera: &Camera, world: &World, route: &Route) -> RgbImage {
    let palette = Palette::for_lighting(route.scenario.lighting, route.scenario.palette_tint);
    render(camera, &world.network, &world.vehicles, &world.ego, route.scenario.lighting, &palette)
}

/// One 10 Hz step of a route: the expert's control, or the plan's next (a, κ) as two 20 Hz world
/// substeps (the 10 Hz pose stream stays uniform for the comfort metrics; a collision or leaving
/// the road in either counts, `over_both_substeps`); then the frame (recorded routes) and the
/// route's end, if this is it.
fn execute_step(driver: &Driver, e: &mut Episode, route: &Route, cfg: &DriveConfig, clock: &mut ModelClock) {
    let report = match driver {
        Driver::Expert => {
            let t = Instant::now();
            let r = expert_step(&mut e.world, &mut e.expert);
            let planner = t.elapsed().as_secs_f64() / 2.0;
            clock.model_s += planner;
            clock.expert_s += planner;
            r
        }
        Driver::Mixed { .. } if e.expert_drives => {
            // The expert's actuators start where the executed controls left them.
            e.expert.take_over(e.world.ego.accel_mps2, e.world.ego.curvature_per_m);
            expert_step(&mut e.world, &mut e.expert)
        }
        _ => {
            let [a, k] = e.plan.get(e.cursor).copied().unwrap_or([0.0, 0.0]);
            e.cursor += 1;
            let motion = EgoMotion::Control { accel_mps2: a, curvature_per_m: k };
            let first = e.world.step(motion, DT_S / 2.0);
            let second = e.world.step(motion, DT_S / 2.0);
            over_both_substeps(first, second)
        }
    };
    e.poses.push(e.world.ego.pose);
    e.ticks += 1;
    if route.index < cfg.record_routes {
        let camera = render_world(&camera_for(128), &e.world, route);
        e.frames.push(Frame {
            time_s: e.world.time_s,
            camera,
            ego: e.world.ego.pose,
            vehicles: e.world.vehicles.iter().map(|v| v.footprint()).collect(),
            plan: e.plan_poses.clone(),
            command: route.scenario.command_at(report.route_progress_m),
        });
    }
    end_if_over(e, route, &report);
}

/// What ended a route (nothing: the budget ran out, or the world's end of the mapped route).
#[derive(Clone, Copy, Default)]
struct Ending {
    vehicle: bool,
    stat: bool,
    off_road: bool,
    timeout: bool,
    deviation: bool,
    at_fault: bool,
}

/// Books the step's route following and lane keeping, and ends the route on a collision,
/// leaving the road, a route deviation, the end of the mapped route or the route's time budget.
/// Reaching the goal does not end it: the world goes on (a car parked just past the expert's
/// stopping point is still there).
fn end_if_over(e: &mut Episode, route: &Route, report: &StepReport) {
    let gained = report.route_progress_m - e.start_m;
    let goal = (route.goal_for_completion_m() - route.start_m).max(1.0);
    let rc = (gained / goal).clamp(0.0, 1.0);
    let offset = report.route_offset_m.abs();
    e.deviation_steps = if offset > DEVIATION_M { e.deviation_steps + 1 } else { 0 };
    if offset <= IN_LANE_M {
        e.best_rc = e.best_rc.max(rc);
    }
    let wrong_lane = e.world.ego_in_oncoming_lane();
    if wrong_lane {
        e.wrong_lane_steps += 1;
        e.wrong_lane_count += usize::from(!e.in_wrong_lane);
    }
    e.in_wrong_lane = wrong_lane;
    let (vehicle, stat) = match report.collision.map(|c| c.1) {
        Some(AgentKind::Static) => (false, true),
        Some(_) => (true, false),
        None => (false, false),
    };
    let deviation = e.deviation_steps >= DEVIATION_STEPS;
    let out_of_time = e.ticks >= e.budget;
    if vehicle || stat || report.off_road || deviation || report.route_completed || out_of_time {
        let rc = if report.route_completed && !deviation { 1.0 } else { e.best_rc };
        let at_fault = stat || (vehicle && at_fault(&e.world, report.collision.map(|c| c.0)));
        let ending = Ending {
            vehicle,
            stat,
            off_road: report.off_road,
            timeout: rc < 1.0 && out_of_time && !deviation,
            deviation,
            at_fault,
        };
        e.done = Some(finish(e, rc, ending, route));
    }
}

/// Whether the ego is at fault for a collision with vehicle `id` (NAVSIM's rule): not when it
/// was standing, nor when the other vehicle's centre is behind the ego's rear bumper (hit from
/// behind).
fn at_fault(world: &World, id: Option<u32>) -> bool {
    if world.ego.speed_mps < STANDING_MPS {
        return false;
    }
    let Some(other) = id.and_then(|id| world.vehicles.iter().find(|v| v.id == id)) else { return true };
    let fp = world.ego_footprint();
    let local = Pose2::new(fp.centre.x, fp.centre.y, fp.heading).inverse_transform_point(other.pose().position());
    local.x > -fp.length_m / 2.0
}

fn finish(e: &mut Episode, rc: f64, end: Ending, route: &Route) -> RouteResult {
    let mut penalty = 1.0;
    for (hit, m) in [
        (end.vehicle, PENALTY_VEHICLE),
        (end.stat, PENALTY_STATIC),
        (end.off_road, PENALTY_OFF_ROAD),
        (end.timeout, PENALTY_TIMEOUT),
    ] {
        if hit {
            penalty *= m;
        }
    }
    let wrong_lane_fraction = e.wrong_lane_steps as f64 / e.ticks.max(1) as f64;
    let strict = if end.at_fault || end.off_road {
        0.0
    } else {
        rc * if end.timeout { PENALTY_TIMEOUT } else { 1.0 } * (1.0 - wrong_lane_fraction)
    };
    // The executed trajectory after take-over, in the take-over frame.
    let origin = e.poses[WARMUP_STEPS];
    let driven: Vec<Pose2> = e.poses[WARMUP_STEPS + 1..].iter().map(|p| origin.relative(*p)).collect();
    let (comf, jerk) = if driven.len() >= 4 {
        (comfort(&driven, &ComfortBounds::default()).fraction_within, longitudinal_jerk(&driven).rms_mps3)
    } else {
        (f64::NAN, f64::NAN)
    };
    let length: f64 = e.poses[WARMUP_STEPS..].windows(2).map(|w| w[0].position().dist(w[1].position())).sum();
    let driven_s = e.ticks as f64 * DT_S;
    RouteResult {
        route: route.index,
        kind: route.kind.as_str().into(),
        night: route.night,
        route_completion: rc,
        collision_vehicle: end.vehicle,
        collision_static: end.stat,
        off_road: end.off_road,
        timeout: end.timeout,
        completed: rc >= 1.0,
        penalty,
        driving_score: strict,
        driving_score_b2d: rc * penalty,
        route_deviation: end.deviation,
        at_fault_collision: end.at_fault,
        wrong_lane_count: e.wrong_lane_count,
        wrong_lane_fraction,
        driven_s,
        comfort: comf,
        jerk_rms_mps3: jerk,
        mean_speed_mps: if driven_s > 0.0 { length / driven_s } else { 0.0 },
        frames: std::mem::take(&mut e.frames),
    }
}

/// One batched policy call: a chunk (physical units) per active route.
fn plan_batch(
    policy: &Policy,
    inputs: &PolicyInputs,
    drive: &DriveConfig,
    routes: &[usize],
    tick: usize,
    device: &Device,
) -> Result<Vec<Vec<[f64; 2]>>> {
    let cfg = &policy.model.cfg;
    let len = cfg.action_horizon * cfg.action_dim;
    let inputs: Vec<PolicyInput> = (0..inputs.rgb.len()).map(|j| inputs.get(j)).collect();
    let obs = pidrive_model::policy::observation(&inputs, &policy.model, &policy.norm, device)?;
    // Noise per (route, tick): every model sees the same draws.
    let seed = drive.seed ^ 0xC105_ED10;
    let noise: Vec<f32> = routes
        .iter()
        .flat_map(|&r| match drive.branches.get(r) {
            Some(b) => b.noise(seed, r, tick, len),
            None => clip_noise(seed, r, tick, len),
        })
        .collect();
    policy.sample(&obs, noise, device)
}

pub fn summarise(results: &[RouteResult], infer_ms: f64, rate_hz: f64) -> ClosedLoopSummary {
    let n = results.len().max(1) as f64;
    let mean = |f: &dyn Fn(&RouteResult) -> f64| results.iter().map(f).sum::<f64>() / n;
    let finite_mean = |f: &dyn Fn(&RouteResult) -> f64| {
        let v: Vec<f64> = results.iter().map(f).filter(|x| x.is_finite()).collect();
        if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 }
    };
    let scores: Vec<f64> = results.iter().map(|r| r.driving_score).collect();
    ClosedLoopSummary {
        routes: results.len(),
        driving_score: mean(&|r| r.driving_score),
        driving_score_ci95: crate::stats::bootstrap_mean_ci(&scores, crate::stats::RESAMPLES, 0),
        driving_score_b2d: mean(&|r| r.driving_score_b2d),
        route_completion: mean(&|r| r.route_completion),
        collision_vehicle: mean(&|r| r.collision_vehicle as u8 as f64),
        collision_static: mean(&|r| r.collision_static as u8 as f64),
        off_road: mean(&|r| r.off_road as u8 as f64),
        timeout: mean(&|r| r.timeout as u8 as f64),
        completed: mean(&|r| r.completed as u8 as f64),
        route_deviation: mean(&|r| r.route_deviation as u8 as f64),
        at_fault_collision: mean(&|r| r.at_fault_collision as u8 as f64),
        wrong_lane: mean(&|r| (r.wrong_lane_count > 0) as u8 as f64),
        wrong_lane_count: mean(&|r| r.wrong_lane_count as f64),
        wrong_lane_time: mean(&|r| r.wrong_lane_fraction),
        comfort: finite_mean(&|r| r.comfort),
        jerk_rms_mps3: finite_mean(&|r| r.jerk_rms_mps3),
        infer_ms,
        control_hz: if infer_ms > 0.0 { 1e3 / infer_ms } else { f64::INFINITY },
        rate_hz,
        timing: DriveTiming::default(),
    }
}

/// The closed-loop table (Markdown), rows in `order`: the strict score with its 95% interval,
/// the Bench2Drive score, completion and every infraction's rate.
pub fn markdown(rows: &[(String, ClosedLoopSummary)]) -> String {
    let mut md = String::from(
        "| driver | routes | driving score (strict) | 95% CI | DS (Bench2Drive) | route completion | at-fault collisions | vehicle collisions | static collisions | off-road | route deviations | wrong lane (routes / time) | timeouts | completed | comfort | jerk RMS (m/s³) | ms / replan | Hz |\n\
         |---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    let pct = |x: f64| format!("{:.0}%", 100.0 * x);
    for (name, s) in rows {
        md.push_str(&format!(
            "| {name} | {} | {:.3} | [{:.3}, {:.3}] | {:.3} | {} | {} | {} | {} | {} | {} | {} / {} | {} | {} | {:.2} | {:.2} | {:.2} | {:.0} |\n",
            s.routes,
            s.driving_score,
            s.driving_score_ci95[0],
            s.driving_score_ci95[1],
            s.driving_score_b2d,
            pct(s.route_completion),
            pct(s.at_fault_collision),
            pct(s.collision_vehicle),
            pct(s.collision_static),
            pct(s.off_road),
            pct(s.route_deviation),
            pct(s.wrong_lane),
            pct(s.wrong_lane_time),
            pct(s.timeout),
            pct(s.completed),
            s.comfort,
            s.jerk_rms_mps3,
            s.infer_ms,
            s.control_hz
        ));
    }
    md
}

/// Per scenario kind (rows) and driver (columns): the strict score, then completion and the
/// routes with an at-fault collision (C), off-road (O), a route deviation (D), a timeout (T) or a
/// wrong-lane entry (W), counted over the kind's routes.
pub fn markdown_by_kind(per_route: &[(String, Vec<RouteResult>)]) -> String {
    let mut md = String::from("| kind | routes |");
    for (name, _) in per_route {
        md.push_str(&format!(" {name} |"));
    }
    md.push_str("\n|---|---:|");
    md.push_str(&"---|".repeat(per_route.len()));
    md.push('\n');
    for kind in ROUTE_KINDS {
        let of_kind = |results: &[RouteResult]| -> Vec<RouteResult> {
            results.iter().filter(|r| r.kind == kind.as_str()).cloned().collect()
        };
        let n = per_route.first().map_or(0, |(_, r)| of_kind(r).len());
        if n == 0 {
            continue;
        }
        md.push_str(&format!("| {} | {n} |", kind.as_str()));
        for (_, results) in per_route {
            // A driver of a subset of the routes: its own count.
            let rs = of_kind(results);
            let cell = match rs.len() {
                0 => "—".to_string(),
                m if m == n => kind_cell(&rs),
                m => format!("{} ({m} routes)", kind_cell(&rs)),
            };
            md.push_str(&format!(" {cell} |"));
        }
        md.push('\n');
    }
    md
}

/// "0.85 · RC 97% · C1 D2": the mean strict score, completion and infraction counts.
fn kind_cell(rs: &[RouteResult]) -> String {
    if rs.is_empty() {
        return "–".into();
    }
    let n = rs.len() as f64;
    let ds = rs.iter().map(|r| r.driving_score).sum::<f64>() / n;
    let rc = rs.iter().map(|r| r.route_completion).sum::<f64>() / n;
    let count = |f: &dyn Fn(&RouteResult) -> bool| rs.iter().filter(|r| f(r)).count();
    let tags: Vec<String> = [
        ("C", count(&|r| r.at_fault_collision)),
        ("O", count(&|r| r.off_road)),
        ("D", count(&|r| r.route_deviation)),
        ("T", count(&|r| r.timeout)),
        ("W", count(&|r| r.wrong_lane_count > 0)),
    ]
    .iter()
    .filter(|(_, c)| *c > 0)
    .map(|(t, c)| format!("{t}{c}"))
    .collect();
    let tags = if tags.is_empty() { String::new() } else { format!(" · {}", tags.join(" ")) };
    format!("{ds:.2} · RC {:.0}%{tags}", 100.0 * rc)
}
