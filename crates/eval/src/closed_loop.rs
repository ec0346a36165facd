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
//! Metrics (Bench2Drive / CARLA leaderboard): route completion RC (progress towards the goal,
//! capped at 1); infractions with their multipliers — vehicle collision 0.6, static collision
//! 0.65, leaving the drivable area 0.65 (CARLA's layout collision: our roads have no kerbs to
//! hit) — each of which ends the route, and timeout 0.7 (the budget ran out before the goal was
//! ever reached);
//! driving score DS = RC × Π multipliers. Comfort (NAVSIM bounds) and longitudinal jerk RMS on the
//! executed 10 Hz trajectory; the model's time per replan (amortised over the routes, which step
//! in lockstep so one batched call serves them all) and the control rate it allows.

use crate::clip_noise;
use anyhow::Result;
use burn::prelude::*;
use pidrive_core::geometry::Pose2;
use pidrive_core::kinematics::{DT_S, HISTORY, InverseConfig};
use pidrive_core::metrics::{ComfortBounds, comfort, longitudinal_jerk};
use pidrive_core::scene::{AgentKind, Command, EgoState};
use pidrive_model::policy::{Policy, PolicyInput};
use pidrive_sim::expert::Expert;
use pidrive_sim::render::{Camera, Palette, RgbImage, render};
use pidrive_sim::scenario::{Scenario, ScenarioConfig, generate};
use pidrive_sim::world::{EgoMotion, StepReport, World};
use pidrive_sim::{Lighting, ScenarioKind, mix_seed};
use serde::Serialize;
use std::time::Instant;

/// Bench2Drive's infraction multipliers.
pub const PENALTY_VEHICLE: f64 = 0.6;
pub const PENALTY_STATIC: f64 = 0.65;
pub const PENALTY_OFF_ROAD: f64 = 0.65;
pub const PENALTY_TIMEOUT: f64 = 0.7;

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
    /// Replanning rate (Hz); the ego executes 10/rate steps of each chunk.
    pub rate_hz: f64,
    /// The expert's drive after take-over that sets each route's goal.
    pub duration_s: f64,
    pub time_factor: f64,
    /// Routes whose every frame is kept (for the animations).
    pub record_routes: usize,
}

impl Default for DriveConfig {
    fn default() -> Self {
        Self { routes: 18, seed: 0, rate_hz: 10.0, duration_s: 12.0, time_factor: 1.5, record_routes: 0 }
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
}

const WARMUP_STEPS: usize = HISTORY - 1;

/// The world and the expert of a route at t = 0 (the expert's style and seed are the route's).
fn start(sc: &Scenario, seed: u64) -> (World, Expert) {
    let world = World::new(sc.network.clone(), sc.vehicles.clone(), sc.ego, sc.route.clone());
    let expert = Expert::new(sc.style.clone(), sc.speed_limit_mps, mix_seed(seed), 0.0, sc.ego.curvature_per_m);
    (world, expert)
}

/// The expert drives 0.1 s (two 20 Hz decisions); the end-of-step report.
fn expert_step(world: &mut World, expert: &mut Expert) -> pidrive_sim::world::StepReport {
    let motion = expert.control(world, DT_S / 2.0);
    let first = world.step(motion, DT_S / 2.0);
    let motion = expert.control(world, DT_S / 2.0);
    let mut report = world.step(motion, DT_S / 2.0);
    report.collision = report.collision.or(first.collision);
    report.off_road |= first.off_road;
    report
}

/// The seeded benchmark: route `i` is kind `ROUTE_KINDS[i % 9]`, night on odd `i`.
pub fn benchmark_routes(cfg: &DriveConfig) -> Vec<Route> {
    let steps = (cfg.duration_s / DT_S).round() as usize;
    (0..cfg.routes)
        .map(|index| {
            let kind = ROUTE_KINDS[index % ROUTE_KINDS.len()];
            let night = index % 2 == 1;
            let scfg = ScenarioConfig { night_fraction: if night { 1.0 } else { 0.0 }, ..Default::default() };
            for redraws in 0.. {
                let seed =
                    mix_seed(cfg.seed ^ mix_seed(index as u64) ^ (redraws as u64).wrapping_mul(0xA24B_AED4_963E_E407));
                let scenario = generate(seed, Some(kind), &scfg);
                let (mut world, mut expert) = start(&scenario, seed);
                let mut clean = true;
                let mut start_m = 0.0;
                let mut last = world.report();
                for k in 0..WARMUP_STEPS + steps {
                    last = expert_step(&mut world, &mut expert);
                    if last.collision.is_some() || last.off_road {
                        clean = false;
                        break;
                    }
                    if k + 1 == WARMUP_STEPS {
                        start_m = last.route_progress_m;
                    }
                }
                if clean || redraws >= 30 {
                    return Route {
                        index,
                        kind,
                        night: scenario.lighting == Lighting::Night,
                        seed,
                        goal_m: last.route_progress_m,
                        start_m,
                        scenario,
                        redraws,
                    };
                }
            }
            unreachable!()
        })
        .collect()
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
    pub penalty: f64,
    pub driving_score: f64,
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
    pub driving_score: f64,
    pub route_completion: f64,
    /// Fractions of routes.
    pub collision_vehicle: f64,
    pub collision_static: f64,
    pub off_road: f64,
    pub timeout: f64,
    pub completed: f64,
    pub comfort: f64,
    pub jerk_rms_mps3: f64,
    /// Model time per replan per route (ms; amortised over the lockstep batch) and the control
    /// rate that allows; the expert and constant velocity report their own controller's time.
    pub infer_ms: f64,
    pub control_hz: f64,
    pub rate_hz: f64,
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
    frames: Vec<Frame>,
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
    anyhow::ensure!(cfg.rate_hz > 0.0 && cfg.rate_hz <= 10.0, "rate_hz must be in (0, 10]");
    let exec = ((1.0 / cfg.rate_hz) / DT_S).round().max(1.0) as usize;
    let budget = (cfg.time_factor * cfg.duration_s / DT_S).round() as usize;
    let mut eps: Vec<Episode> = routes.iter().map(start_episode).collect();
    let mut clock = ModelClock::default();
    for tick in 0..budget {
        let active: Vec<usize> = (0..eps.len()).filter(|&i| eps[i].done.is_none()).collect();
        if active.is_empty() {
            break;
        }
        if tick % exec == 0 {
            replan(driver, &mut eps, routes, &active, tick, exec, cfg, device, &mut clock)?;
        }
        for &i in &active {
            execute_step(driver, &mut eps[i], &routes[i], cfg, budget, &mut clock);
        }
    }
    for (e, r) in eps.iter_mut().zip(routes) {
        if e.done.is_none() {
            let rc = e.best_rc;
            e.done = Some(finish(e, rc, false, false, false, rc < 1.0, r));
        }
    }
    let results: Vec<RouteResult> = eps.into_iter().map(|e| e.done.expect("finished")).collect();
    let infer_ms = clock.model_s * 1e3 / clock.replans.max(1) as f64;
    let summary = summarise(&results, infer_ms, cfg.rate_hz);
    Ok((results, summary))
}

/// The driver's time: seconds spent choosing controls, and route-replans made.
#[derive(Default)]
struct ModelClock {
    model_s: f64,
    replans: usize,
}

/// A route's world after the expert's warm-up (the 16-pose history the policy needs).
fn start_episode(r: &Route) -> Episode {
    let (mut world, mut expert) = start(&r.scenario, r.seed);
    let mut poses = vec![world.ego.pose];
    for _ in 0..WARMUP_STEPS {
        expert_step(&mut world, &mut expert);
        poses.push(world.ego.pose);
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
        frames: Vec::new(),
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
) -> Result<()> {
    let t = Instant::now();
    let plans: Vec<Vec<[f64; 2]>> = match driver {
        Driver::Expert => vec![Vec::new(); active.len()],
        Driver::ConstantVelocity => vec![vec![[0.0, 0.0]; exec]; active.len()],
        Driver::Policy(policy) | Driver::Blind(policy) => {
            let inputs = policy_inputs(policy, matches!(driver, Driver::Blind(_)), eps, routes, active)?;
            let t_model = Instant::now();
            let chunks =
                plan_batch(policy, &inputs.rgb, &inputs.states, &inputs.commands, cfg.seed, active, tick, device)?;
            clock.model_s += t_model.elapsed().as_secs_f64();
            chunks
        }
    };
    if !matches!(driver, Driver::Policy(_) | Driver::Blind(_)) {
        clock.model_s += t.elapsed().as_secs_f64();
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

/// What the policy sees of each active route: the camera frame, the state from its last 16
/// executed poses, and the route planner's command.
struct PolicyInputs {
    rgb: Vec<Vec<u8>>,
    states: Vec<EgoState>,
    commands: Vec<Command>,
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
    let mut inputs = PolicyInputs { rgb: Vec::new(), states: Vec::new(), commands: Vec::new() };
    for &i in active {
        let (e, route) = (&eps[i], &routes[i]);
        let origin = *e.poses.last().expect("history");
        let hist: Vec<Pose2> = e.poses[e.poses.len() - HISTORY..].iter().map(|p| origin.relative(*p)).collect();
        inputs.states.push(EgoState::from_history(&hist, &inv)?);
        inputs.commands.push(route.scenario.command_at(e.world.ego_on_route().s_m));
        if blind {
            // Nothing to render: every pixel 0 (→ −1.0), as `evaluate`'s ablation.
            inputs.rgb.push(vec![0; image_size * image_size * 3]);
            continue;
        }
        inputs.rgb.push(render_view(&camera, e, route).data);
    }
    Ok(inputs)
}

/// The route's world through `camera`, in the scenario's light.
fn render_view(camera: &Camera, e: &Episode, route: &Route) -> RgbImage {
    let palette = Palette::for_lighting(route.scenario.lighting, route.scenario.palette_tint);
    render(camera, &e.world.network, &e.world.vehicles, &e.world.ego, route.scenario.lighting, &palette)
}

/// One 10 Hz step of a route: the expert's control, or the plan's next (a, κ) as two 20 Hz world
/// substeps (the 10 Hz pose stream stays uniform for the comfort metrics; an infraction in
/// either counts); then the frame (recorded routes) and the route's end, if this is it.
fn execute_step(
    driver: &Driver,
    e: &mut Episode,
    route: &Route,
    cfg: &DriveConfig,
    budget: usize,
    clock: &mut ModelClock,
) {
    let report = match driver {
        Driver::Expert => {
            let t = Instant::now();
            let r = expert_step(&mut e.world, &mut e.expert);
            clock.model_s += t.elapsed().as_secs_f64() / 2.0;
            r
        }
        _ => {
            let [a, k] = e.plan.get(e.cursor).copied().unwrap_or([0.0, 0.0]);
            e.cursor += 1;
            let motion = EgoMotion::Control { accel_mps2: a, curvature_per_m: k };
            let first = e.world.step(motion, DT_S / 2.0);
            let mut r = e.world.step(motion, DT_S / 2.0);
            r.collision = r.collision.or(first.collision);
            r.off_road |= first.off_road;
            r
        }
    };
    e.poses.push(e.world.ego.pose);
    e.ticks += 1;
    if route.index < cfg.record_routes {
        let camera = render_view(&camera_for(128), e, route);
        e.frames.push(Frame {
            time_s: e.world.time_s,
            camera,
            ego: e.world.ego.pose,
            vehicles: e.world.vehicles.iter().map(|v| v.footprint()).collect(),
            plan: e.plan_poses.clone(),
            command: route.scenario.command_at(report.route_progress_m),
        });
    }
    end_if_over(e, route, &report, budget);
}

/// Ends the route on a collision, leaving the road, the end of the mapped route or the time
/// budget. Reaching the goal does not end it: the world goes on (a car parked just past the
/// expert's stopping point is still there).
fn end_if_over(e: &mut Episode, route: &Route, report: &StepReport, budget: usize) {
    let gained = report.route_progress_m - e.start_m;
    let goal = (route.goal_m - route.start_m).max(1.0);
    let rc = (gained / goal).clamp(0.0, 1.0);
    let (vehicle, stat) = match report.collision.map(|c| c.1) {
        Some(AgentKind::Static) => (false, true),
        Some(_) => (true, false),
        None => (false, false),
    };
    e.best_rc = e.best_rc.max(rc);
    let out_of_time = e.ticks >= budget;
    if vehicle || stat || report.off_road || report.route_completed || out_of_time {
        let rc = if report.route_completed { 1.0 } else { e.best_rc };
        e.done = Some(finish(e, rc, vehicle, stat, report.off_road, rc < 1.0 && out_of_time, route));
    }
}

fn finish(
    e: &mut Episode,
    rc: f64,
    vehicle: bool,
    stat: bool,
    off_road: bool,
    timeout: bool,
    route: &Route,
) -> RouteResult {
    let mut penalty = 1.0;
    for (hit, m) in
        [(vehicle, PENALTY_VEHICLE), (stat, PENALTY_STATIC), (off_road, PENALTY_OFF_ROAD), (timeout, PENALTY_TIMEOUT)]
    {
        if hit {
            penalty *= m;
        }
    }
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
        collision_vehicle: vehicle,
        collision_static: stat,
        off_road,
        timeout,
        completed: rc >= 1.0,
        penalty,
        driving_score: rc * penalty,
        driven_s,
        comfort: comf,
        jerk_rms_mps3: jerk,
        mean_speed_mps: if driven_s > 0.0 { length / driven_s } else { 0.0 },
        frames: std::mem::take(&mut e.frames),
    }
}

/// One batched policy call: a chunk (physical units) per active route.
#[allow(clippy::too_many_arguments)]
fn plan_batch(
    policy: &Policy,
    rgb: &[Vec<u8>],
    states: &[EgoState],
    commands: &[Command],
    seed: u64,
    routes: &[usize],
    tick: usize,
    device: &Device,
) -> Result<Vec<Vec<[f64; 2]>>> {
    let cfg = &policy.model.cfg;
    let (h, d) = (cfg.action_horizon, cfg.action_dim);
    let inputs: Vec<PolicyInput> = rgb
        .iter()
        .zip(states)
        .zip(commands)
        .map(|((rgb, state), command)| PolicyInput { rgb, state: *state, command: *command })
        .collect();
    let obs = pidrive_model::policy::observation(&inputs, &policy.model, &policy.norm, device)?;
    // Noise per (route, tick): every model sees the same draws.
    let noise: Vec<f32> = routes.iter().flat_map(|&r| clip_noise(seed ^ 0xC105_ED10, r, tick, h * d)).collect();
    policy.sample(&obs, noise, device)
}

pub fn summarise(results: &[RouteResult], infer_ms: f64, rate_hz: f64) -> ClosedLoopSummary {
    let n = results.len().max(1) as f64;
    let mean = |f: &dyn Fn(&RouteResult) -> f64| results.iter().map(f).sum::<f64>() / n;
    let finite_mean = |f: &dyn Fn(&RouteResult) -> f64| {
        let v: Vec<f64> = results.iter().map(f).filter(|x| x.is_finite()).collect();
        if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 }
    };
    ClosedLoopSummary {
        routes: results.len(),
        driving_score: mean(&|r| r.driving_score),
        route_completion: mean(&|r| r.route_completion),
        collision_vehicle: mean(&|r| r.collision_vehicle as u8 as f64),
        collision_static: mean(&|r| r.collision_static as u8 as f64),
        off_road: mean(&|r| r.off_road as u8 as f64),
        timeout: mean(&|r| r.timeout as u8 as f64),
        completed: mean(&|r| r.completed as u8 as f64),
        comfort: finite_mean(&|r| r.comfort),
        jerk_rms_mps3: finite_mean(&|r| r.jerk_rms_mps3),
        infer_ms,
        control_hz: if infer_ms > 0.0 { 1e3 / infer_ms } else { f64::INFINITY },
        rate_hz,
    }
}

/// The closed-loop table (Markdown), rows in `order`.
pub fn markdown(rows: &[(String, ClosedLoopSummary)]) -> String {
    let mut md = String::from(
        "| driver | driving score | route completion | vehicle collisions | static collisions | off-road | timeouts | completed | comfort | jerk RMS (m/s³) | ms / replan | Hz |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    let pct = |x: f64| format!("{:.0}%", 100.0 * x);
    for (name, s) in rows {
        md.push_str(&format!(
            "| {name} | {:.3} | {} | {} | {} | {} | {} | {} | {:.2} | {:.2} | {:.2} | {:.0} |\n",
            s.driving_score,
            pct(s.route_completion),
            pct(s.collision_vehicle),
            pct(s.collision_static),
            pct(s.off_road),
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
