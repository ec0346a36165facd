//! Procedural scenarios: a road layout around one manoeuvre, the ego's route with its planned
//! manoeuvres, and traffic. Everything is drawn from one seed.
//!
//! The navigation command is the route planner's intent (DESIGN.md §2, §10): a junction turn on
//! the route within `COMMAND_RANGE_M` is `turn left/right`, a planned lane change within
//! `LANE_CHANGE_COMMAND_M` `change lane left/right`, everything else — bends included — `follow
//! lane`.

use crate::expert::DriverStyle;
use crate::path::{Path, bezier_connector};
use crate::render::Lighting;
use crate::road::{CentrelineBuilder, Junction, Road, RoadNetwork};
use crate::world::{Behaviour, EgoState, Idm, Vehicle};
use pidrive_core::geometry::{Pose2, Vec2};
use pidrive_core::scene::{AgentKind, Command};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::f64::consts::FRAC_PI_2;
use std::sync::Arc;

/// A planned junction turn starting within this route distance is what the command says (the
/// junction itself is in view: its poles and the road's end tell when to turn).
pub const COMMAND_RANGE_M: f64 = 60.0;
/// A planned lane change is commanded from this route distance before it starts: nothing in view
/// marks where the route changes lanes, so the command's onset is what tells when (the expert's
/// pure pursuit, looking 4.5 + 0.6·v m ahead, starts steering about then). With 60 m the change
/// began anywhere in the next 0–5 s of a clip commanding it: its timing was not observable
/// (DESIGN.md §10).
pub const LANE_CHANGE_COMMAND_M: f64 = 20.0;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScenarioKind {
    Cruise,
    Bend,
    JunctionLeft,
    JunctionRight,
    JunctionStraight,
    LaneChangeLeft,
    LaneChangeRight,
    LeadBrakes,
    StoppedVehicle,
}

impl ScenarioKind {
    pub const ALL: [ScenarioKind; 9] = [
        ScenarioKind::Cruise,
        ScenarioKind::Bend,
        ScenarioKind::JunctionLeft,
        ScenarioKind::JunctionRight,
        ScenarioKind::JunctionStraight,
        ScenarioKind::LaneChangeLeft,
        ScenarioKind::LaneChangeRight,
        ScenarioKind::LeadBrakes,
        ScenarioKind::StoppedVehicle,
    ];
    /// Sampling weights of the default mix (sum 1).
    pub const WEIGHTS: [f64; 9] = [0.07, 0.2, 0.14, 0.14, 0.06, 0.1, 0.1, 0.1, 0.09];

    pub fn as_str(self) -> &'static str {
        match self {
            ScenarioKind::Cruise => "cruise",
            ScenarioKind::Bend => "bend",
            ScenarioKind::JunctionLeft => "junction_left",
            ScenarioKind::JunctionRight => "junction_right",
            ScenarioKind::JunctionStraight => "junction_straight",
            ScenarioKind::LaneChangeLeft => "lane_change_left",
            ScenarioKind::LaneChangeRight => "lane_change_right",
            ScenarioKind::LeadBrakes => "lead_brakes",
            ScenarioKind::StoppedVehicle => "stopped_vehicle",
        }
    }

    pub fn sample(rng: &mut impl Rng) -> Self {
        let mut u: f64 = rng.random();
        for (k, w) in Self::ALL.iter().zip(Self::WEIGHTS) {
            if u < w {
                return *k;
            }
            u -= w;
        }
        ScenarioKind::Cruise
    }
}

/// A manoeuvre on the route, between route arc lengths.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manoeuvre {
    pub command: Command,
    pub start_m: f64,
    pub end_m: f64,
    /// A turn through a junction (the lane reference does not turn with it).
    pub at_junction: bool,
}

impl Manoeuvre {
    /// How far before its start the planner commands it.
    pub fn command_range_m(&self) -> f64 {
        if self.at_junction { COMMAND_RANGE_M } else { LANE_CHANGE_COMMAND_M }
    }
}

/// Everything needed to run a scenario.
#[derive(Clone, Debug)]
pub struct Scenario {
    pub kind: ScenarioKind,
    pub lighting: Lighting,
    pub network: RoadNetwork,
    pub route: Arc<Path>,
    /// The ego's starting lane continued without a manoeuvre, valid from route arc length 0.
    pub lane_reference: Arc<Path>,
    pub manoeuvres: Vec<Manoeuvre>,
    pub vehicles: Vec<Vehicle>,
    pub ego: EgoState,
    pub style: DriverStyle,
    pub speed_limit_mps: f64,
    pub palette_tint: f32,
    /// Radius of the sharpest bend or junction connector on the route (m), for the statistics.
    pub min_route_radius_m: f64,
}

impl Scenario {
    /// The command the route planner issues when the ego is at route arc length `s`.
    pub fn command_at(&self, s_m: f64) -> Command {
        self.manoeuvres
            .iter()
            .find(|m| m.end_m > s_m && m.start_m - s_m < m.command_range_m())
            .map_or(Command::FollowLane, |m| m.command)
    }

    /// The lane a driver at route arc length `s` follows when not manoeuvring: the starting
    /// lane continued (`lane_reference`) until the route's manoeuvres are done, the route after
    /// them (the turn's exit lane, the lane changed into).
    pub fn lane_reference_at(&self, s_m: f64) -> &Arc<Path> {
        if !self.manoeuvres.is_empty() && self.manoeuvres.iter().all(|m| m.end_m <= s_m) {
            &self.route
        } else {
            &self.lane_reference
        }
    }
}

/// Parameters of the layout that the user may want to vary.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScenarioConfig {
    /// Time from the scenario's start to t0 (the sampled instant).
    pub t0_s: f64,
    pub night_fraction: f64,
    /// Draw only this kind (hand-built tests, closed-loop benchmark routes).
    pub force_kind: Option<ScenarioKind>,
    /// Use this radius for bends instead of drawing one.
    pub bend_radius_m: Option<f64>,
}

impl Default for ScenarioConfig {
    fn default() -> Self {
        Self { t0_s: 3.5, night_fraction: 0.35, force_kind: None, bend_radius_m: None }
    }
}

struct Ids(u32);
impl Ids {
    fn next(&mut self) -> u32 {
        self.0 += 1;
        self.0
    }
}

const CAR_COLOURS: [[f32; 3]; 8] = [
    [0.8, 0.1, 0.1],
    [0.1, 0.25, 0.7],
    [0.9, 0.9, 0.9],
    [0.08, 0.08, 0.08],
    [0.55, 0.55, 0.58],
    [0.2, 0.5, 0.25],
    [0.85, 0.7, 0.15],
    [0.35, 0.2, 0.1],
];

fn make_vehicle(
    rng: &mut impl Rng,
    ids: &mut Ids,
    path: Arc<Path>,
    s_m: f64,
    speed_mps: f64,
    behaviour: Behaviour,
    speed_limit: f64,
) -> Vehicle {
    let truck = rng.random_bool(0.1);
    let (length, width, height) = if truck {
        (rng.random_range(6.0..8.5), rng.random_range(2.2..2.5), rng.random_range(2.5..3.2))
    } else {
        (rng.random_range(4.1..4.9), rng.random_range(1.72..1.95), rng.random_range(1.4..1.65))
    };
    Vehicle {
        id: ids.next(),
        kind: AgentKind::Vehicle,
        length_m: length,
        width_m: width,
        height_m: height,
        colour: CAR_COLOURS[rng.random_range(0..CAR_COLOURS.len())],
        path,
        s_m,
        speed_mps,
        idm: Idm {
            desired_speed_mps: speed_limit * rng.random_range(0.8..1.05),
            time_headway_s: rng.random_range(1.2..2.0),
            min_gap_m: 2.5,
            max_accel_mps2: rng.random_range(1.0..2.0),
            comfortable_decel_mps2: rng.random_range(2.0..3.0),
        },
        behaviour,
        brake_lights: crate::world::brake_lights_lit(0.0, speed_mps, behaviour),
    }
}

/// Arms of a junction relative to the incoming direction: straight, left, right.
#[derive(Clone, Copy, PartialEq)]
enum Arm {
    Straight,
    Left,
    Right,
}

impl Arm {
    fn angle(self) -> f64 {
        match self {
            Arm::Straight => 0.0,
            Arm::Left => FRAC_PI_2,
            Arm::Right => -FRAC_PI_2,
        }
    }
}

/// Generates a scenario from a seed. The draws happen in a fixed order — the layout, the roads
/// and route, the manoeuvre's traffic, the background traffic, the palette — so that a seed
/// always gives the same scenario (`WORLD_VERSION` changes when it stops doing so).
pub fn generate(seed: u64, kind: Option<ScenarioKind>, cfg: &ScenarioConfig) -> Scenario {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let layout = draw_layout(&mut rng, kind, cfg);
    let roads = if layout.junction { junction_roads(&mut rng, &layout) } else { single_road(&mut rng, &layout, cfg) };
    let route = Arc::new(roads.route);
    let ego_pose = route.pose_at(layout.ego_start_s);
    let ego = EgoState {
        pose: ego_pose,
        speed_mps: layout.v_init,
        accel_mps2: 0.0,
        curvature_per_m: route.curvature_at(layout.ego_start_s, 3.0),
    };
    let mut ids = Ids(0);
    let ego_lane_path = Arc::new(roads.network.roads[0].lane_path(true, layout.ego_lane));
    let mut vehicles: Vec<Vehicle> =
        manoeuvre_traffic(&mut rng, &mut ids, &layout, &route, &ego_lane_path, cfg).into_iter().collect();
    background_traffic(&mut rng, &mut ids, &layout, &roads.lanes, &ego_lane_path, &mut vehicles);
    clear_ego_start(&mut vehicles, ego_pose, &route);
    Scenario {
        kind: layout.kind,
        lighting: layout.lighting,
        network: roads.network,
        route,
        lane_reference: Arc::new(roads.lane_reference),
        manoeuvres: roads.manoeuvres,
        vehicles,
        ego,
        style: layout.style,
        speed_limit_mps: layout.speed_limit,
        palette_tint: rng.random_range(-1.0..1.0),
        min_route_radius_m: roads.min_radius,
    }
}

/// What a scenario is drawn around before any geometry: its kind, light, speeds, lanes and the
/// ego's lane and start.
struct Layout {
    kind: ScenarioKind,
    lighting: Lighting,
    junction: bool,
    lane_change: bool,
    speed_limit: f64,
    lane_width: f64,
    lanes_forward: usize,
    lanes_backward: usize,
    shoulder: f64,
    v_init: f64,
    style: DriverStyle,
    /// The ego starts 50 m into the main road.
    ego_start_s: f64,
    /// About where the ego is at t0 (it covers about v·t0).
    s_t0: f64,
    ego_lane: usize,
}

fn draw_layout(rng: &mut ChaCha8Rng, kind: Option<ScenarioKind>, cfg: &ScenarioConfig) -> Layout {
    let kind = kind.or(cfg.force_kind).unwrap_or_else(|| ScenarioKind::sample(rng));
    let lighting = if rng.random_bool(cfg.night_fraction) { Lighting::Night } else { Lighting::Day };
    let junction =
        matches!(kind, ScenarioKind::JunctionLeft | ScenarioKind::JunctionRight | ScenarioKind::JunctionStraight);
    let speed_limit =
        if junction { [11.1, 13.9][rng.random_range(0..2)] } else { [11.1, 13.9, 16.7, 19.4][rng.random_range(0..4)] };
    let lane_width = rng.random_range(3.2..3.8);
    let lane_change = matches!(kind, ScenarioKind::LaneChangeLeft | ScenarioKind::LaneChangeRight);
    let lanes_forward = if lane_change { rng.random_range(2..=3) } else { rng.random_range(1..=3) };
    let lanes_backward = rng.random_range(1..=2);
    let shoulder = rng.random_range(0.3..1.0);
    let v_init = speed_limit * rng.random_range(0.75..1.0);
    let style = DriverStyle::sample(rng);
    let ego_start_s = 50.0;
    let s_t0 = ego_start_s + v_init * cfg.t0_s;
    let ego_lane = match kind {
        ScenarioKind::JunctionRight => lanes_forward - 1,
        ScenarioKind::JunctionLeft => 0,
        ScenarioKind::LaneChangeLeft => rng.random_range(1..lanes_forward),
        ScenarioKind::LaneChangeRight => rng.random_range(0..lanes_forward - 1),
        _ => rng.random_range(0..lanes_forward),
    };
    Layout {
        kind,
        lighting,
        junction,
        lane_change,
        speed_limit,
        lane_width,
        lanes_forward,
        lanes_backward,
        shoulder,
        v_init,
        style,
        ego_start_s,
        s_t0,
        ego_lane,
    }
}

/// The main road the ego starts on, starting at the origin.
fn main_road(l: &Layout, centreline: Path, junction_at_end: bool) -> Road {
    Road {
        id: 0,
        centreline,
        lanes_forward: l.lanes_forward,
        lanes_backward: l.lanes_backward,
        lane_width_m: l.lane_width,
        shoulder_m: l.shoulder,
        junction_at_start: false,
        junction_at_end,
    }
}

/// The lanes background traffic drives on.
#[derive(Default)]
struct TrafficLanes {
    /// Lanes entering the junction, with their stop line's arc length.
    junction_stops: Vec<(Arc<Path>, f64)>,
    /// The junction arms' outgoing lanes.
    exits: Vec<Arc<Path>>,
    /// The main road's oncoming lanes.
    oncoming: Vec<Arc<Path>>,
    /// The main road's other same-direction lanes (index, lane).
    same_dir: Vec<(usize, Arc<Path>)>,
}

/// The road network, the ego's route with its manoeuvres, and the lanes traffic uses.
struct Roads {
    network: RoadNetwork,
    route: Path,
    /// The ego lane continued without the manoeuvre (what a bend-following driver would take).
    lane_reference: Path,
    manoeuvres: Vec<Manoeuvre>,
    /// The tightest radius on the route (∞ when straight).
    min_radius: f64,
    lanes: TrafficLanes,
}

/// A junction ahead: the incoming road, two or three arms, the route through the connector of
/// the scenario's turn (or straight on).
fn junction_roads(rng: &mut ChaCha8Rng, l: &Layout) -> Roads {
    let (network, arm_roads) = junction_network(rng, l);
    let incoming_lane = network.roads[0].lane_path(true, l.ego_lane);
    let road_of = |arm: Arm| arm_roads.iter().find(|(a, _)| *a == arm).map(|(_, id)| *id);
    let target_arm = match l.kind {
        ScenarioKind::JunctionLeft => Arm::Left,
        ScenarioKind::JunctionRight => Arm::Right,
        _ => Arm::Straight,
    };
    let out_road = &network.roads[road_of(target_arm).expect("target arm exists")];
    let out_lane_index = match l.kind {
        ScenarioKind::JunctionRight => out_road.lanes_forward - 1,
        ScenarioKind::JunctionLeft => 0,
        _ => l.ego_lane.min(out_road.lanes_forward - 1),
    };
    let out_lane = out_road.lane_path(true, out_lane_index);
    let conn = bezier_connector(incoming_lane.pose_at(incoming_lane.length_m()), out_lane.pose_at(0.0));
    let mut min_radius = f64::INFINITY;
    let mut manoeuvres = Vec::new();
    let conn_start = incoming_lane.length_m();
    if target_arm != Arm::Straight {
        min_radius = tightest_radius(&conn);
        let command = if target_arm == Arm::Left { Command::TurnLeft } else { Command::TurnRight };
        manoeuvres.push(Manoeuvre {
            command,
            start_m: conn_start,
            end_m: conn_start + conn.length_m(),
            at_junction: true,
        });
    }
    let route = Path::concat(&[incoming_lane.clone(), conn, out_lane]);
    let lane_reference = match road_of(Arm::Straight) {
        Some(id) => {
            let straight_road = &network.roads[id];
            let lane = straight_road.lane_path(true, l.ego_lane.min(straight_road.lanes_forward - 1));
            let through = bezier_connector(incoming_lane.pose_at(incoming_lane.length_m()), lane.pose_at(0.0));
            Path::concat(&[incoming_lane.clone(), through, lane])
        }
        None => incoming_lane,
    };
    let lanes = junction_traffic_lanes(l, &network, &arm_roads);
    Roads { network, route, lane_reference, manoeuvres, min_radius, lanes }
}

/// The incoming road up to a junction 6–38 m past t0's position and its arms (straight on with
/// probability 0.65, always for `JunctionStraight`); the arms' road ids.
fn junction_network(rng: &mut ChaCha8Rng, l: &Layout) -> (RoadNetwork, Vec<(Arm, usize)>) {
    let mut network = RoadNetwork::default();
    let dist_to_junction = rng.random_range(6.0..38.0);
    let incoming_len = l.s_t0 + dist_to_junction;
    let incoming = CentrelineBuilder::new(Pose2::default()).straight(incoming_len).build();
    let end = incoming.pose_at(incoming_len);
    let cross_lanes = rng.random_range(1..=2);
    let four_way = l.kind == ScenarioKind::JunctionStraight || rng.random_bool(0.65);
    let arms: Vec<Arm> =
        if four_way { vec![Arm::Straight, Arm::Left, Arm::Right] } else { vec![Arm::Left, Arm::Right] };
    let max_lanes = l.lanes_forward.max(l.lanes_backward).max(cross_lanes) as f64;
    let half = max_lanes * l.lane_width + l.shoulder + 1.0;
    let centre = end.compose(Pose2::new(half, 0.0, 0.0));
    network.junctions.push(Junction { centre, half_size_m: half });
    network.roads.push(main_road(l, incoming, true));
    let mut arm_roads = Vec::new();
    for arm in &arms {
        let start = centre.compose(Pose2::new(0.0, 0.0, arm.angle())).compose(Pose2::new(half, 0.0, 0.0));
        let (fwd, bwd) =
            if *arm == Arm::Straight { (l.lanes_forward, l.lanes_backward) } else { (cross_lanes, cross_lanes) };
        let road = Road {
            id: network.roads.len(),
            centreline: CentrelineBuilder::new(start).straight(220.0).build(),
            lanes_forward: fwd,
            lanes_backward: bwd,
            lane_width_m: l.lane_width,
            shoulder_m: l.shoulder,
            junction_at_start: true,
            junction_at_end: false,
        };
        arm_roads.push((*arm, road.id));
        network.roads.push(road);
    }
    (network, arm_roads)
}

/// The radius of a path's tightest part, from its curvature sampled every metre.
fn tightest_radius(path: &Path) -> f64 {
    let mut min_radius = f64::INFINITY;
    let mut s = 1.0;
    while s < path.length_m() - 1.0 {
        min_radius = min_radius.min(1.0 / path.curvature_at(s, 1.0).abs().max(1e-6));
        s += 1.0;
    }
    min_radius
}

/// Traffic lanes around a junction: the main road's oncoming and other lanes, every lane that
/// enters the junction with its stop line, and the arms' outgoing lanes.
fn junction_traffic_lanes(l: &Layout, network: &RoadNetwork, arm_roads: &[(Arm, usize)]) -> TrafficLanes {
    let mut lanes = TrafficLanes::default();
    for k in 0..l.lanes_backward {
        lanes.oncoming.push(Arc::new(network.roads[0].lane_path(false, k)));
    }
    for k in 0..l.lanes_forward {
        let lane = network.roads[0].lane_path(true, k);
        let stop = lane.length_m() - 2.5;
        if k != l.ego_lane {
            lanes.same_dir.push((k, Arc::new(lane.clone())));
        }
        lanes.junction_stops.push((Arc::new(lane), stop));
    }
    for (_, id) in arm_roads {
        let road = &network.roads[*id];
        for k in 0..road.lanes_backward {
            let lane = road.lane_path(false, k);
            let stop = lane.length_m() - 2.5;
            lanes.junction_stops.push((Arc::new(lane), stop));
        }
        for k in 0..road.lanes_forward {
            lanes.exits.push(Arc::new(road.lane_path(true, k)));
        }
    }
    lanes
}

/// Straight, bend or lane change on one long road.
fn single_road(rng: &mut ChaCha8Rng, l: &Layout, cfg: &ScenarioConfig) -> Roads {
    let (centreline, min_radius) = single_centreline(rng, l, cfg);
    let mut network = RoadNetwork::default();
    network.roads.push(main_road(l, centreline, false));
    let road = &network.roads[0];
    let own_lane = road.lane_path(true, l.ego_lane);
    let mut lanes = TrafficLanes::default();
    let mut manoeuvres = Vec::new();
    let route = if l.lane_change {
        let (route, manoeuvre, target) = lane_change_route(rng, l, road);
        manoeuvres.push(manoeuvre);
        for k in 0..l.lanes_forward {
            if k != l.ego_lane && k != target {
                lanes.same_dir.push((k, Arc::new(road.lane_path(true, k))));
            }
        }
        route
    } else {
        for k in 0..l.lanes_forward {
            if k != l.ego_lane {
                lanes.same_dir.push((k, Arc::new(road.lane_path(true, k))));
            }
        }
        own_lane.clone()
    };
    for k in 0..l.lanes_backward {
        lanes.oncoming.push(Arc::new(road.lane_path(false, k)));
    }
    Roads { network, route, lane_reference: own_lane, manoeuvres, min_radius, lanes }
}

/// The main road's centreline: a straight lead-in, then for bends (and 30% of the other kinds but
/// cruise) an arc — radius log-uniform in [25, 400] m for bends, a gentle 250–600 m elsewhere —
/// then 260 m straight; and the arc's radius (∞ without one).
fn single_centreline(rng: &mut ChaCha8Rng, l: &Layout, cfg: &ScenarioConfig) -> (Path, f64) {
    let lead_in = l.s_t0 + rng.random_range(0.0..40.0);
    let mut builder = CentrelineBuilder::new(Pose2::default()).straight(lead_in);
    let mut min_radius = f64::INFINITY;
    if l.kind == ScenarioKind::Bend || (l.kind != ScenarioKind::Cruise && rng.random_bool(0.3)) {
        let radius = if l.kind == ScenarioKind::Bend {
            let drawn = (25f64.ln() + rng.random::<f64>() * (400f64 / 25.0).ln()).exp();
            cfg.bend_radius_m.unwrap_or(drawn)
        } else {
            rng.random_range(250.0..600.0)
        };
        let max_angle = (150.0 / radius).min(FRAC_PI_2);
        let angle =
            rng.random_range(0.3f64.min(max_angle * 0.5)..max_angle) * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        builder = builder.arc(radius, angle);
        min_radius = radius;
    }
    (builder.straight(260.0).build(), min_radius)
}

/// The route of a lane change: the ego lane's offset blended (smoothstep) into the neighbour's
/// over 3.5–5.5 s of driving, starting near t0's position; the manoeuvre and the target lane.
fn lane_change_route(rng: &mut ChaCha8Rng, l: &Layout, road: &Road) -> (Path, Manoeuvre, usize) {
    let target = if l.kind == ScenarioKind::LaneChangeLeft { l.ego_lane - 1 } else { l.ego_lane + 1 };
    let (d_from, d_to) = (road.lane_offset_m(true, l.ego_lane), road.lane_offset_m(true, target));
    let start = l.s_t0 + rng.random_range(-4.0..25.0);
    let length = l.v_init * rng.random_range(3.5..5.5);
    let c = &road.centreline;
    let mut pts = Vec::new();
    let mut s = 0.0;
    while s <= c.length_m() {
        let u = ((s - start) / length).clamp(0.0, 1.0);
        let d = d_from + (d_to - d_from) * u * u * (3.0 - 2.0 * u);
        let p = c.pose_at(s);
        pts.push(p.position() + Vec2::from_angle(p.heading).perp().scale(d));
        s += 1.0;
    }
    let route = Path::new(pts);
    let command =
        if l.kind == ScenarioKind::LaneChangeLeft { Command::ChangeLaneLeft } else { Command::ChangeLaneRight };
    let (a, b) =
        (route.project(c.pose_at(start).position()).s_m, route.project(c.pose_at(start + length).position()).s_m);
    (route, Manoeuvre { command, start_m: a, end_m: b, at_junction: false }, target)
}

/// The vehicle the scenario is about: a lead that brakes to a stop, a stopped vehicle in the ego
/// lane, the slower car a lane change passes (60%), or a lead on cruise and bend routes (50%).
fn manoeuvre_traffic(
    rng: &mut ChaCha8Rng,
    ids: &mut Ids,
    l: &Layout,
    route: &Arc<Path>,
    ego_lane_path: &Arc<Path>,
    cfg: &ScenarioConfig,
) -> Option<Vehicle> {
    let (kind, v_init, speed_limit) = (l.kind, l.v_init, l.speed_limit);
    match kind {
        ScenarioKind::LeadBrakes => {
            let gap = rng.random_range(14.0..35.0);
            // Mostly before the policy's frame, so that its brake lights show there; a fifth
            // start after t0 (unforeseeable from one frame, as on a real road).
            let brake_at = rng.random_range(cfg.t0_s - 2.5..cfg.t0_s + 0.6);
            let decel = rng.random_range(2.0..5.0);
            let braking = Behaviour::BrakeToStop { start_s: brake_at, decel_mps2: decel };
            Some(make_vehicle(rng, ids, route.clone(), l.ego_start_s + gap + 4.0, v_init, braking, speed_limit))
        }
        ScenarioKind::StoppedVehicle => {
            let ahead = l.s_t0 + rng.random_range(22.0..80.0);
            Some(make_vehicle(rng, ids, ego_lane_path.clone(), ahead, 0.0, Behaviour::Parked, speed_limit))
        }
        ScenarioKind::LaneChangeLeft | ScenarioKind::LaneChangeRight if rng.random_bool(0.6) => {
            // A slower car in the lane the ego leaves, the reason for the change.
            let ahead = l.s_t0 + rng.random_range(35.0..70.0);
            let (speed, limit) = (v_init * 0.55, speed_limit * 0.55);
            Some(make_vehicle(rng, ids, ego_lane_path.clone(), ahead, speed, Behaviour::Drive, limit))
        }
        ScenarioKind::Cruise | ScenarioKind::Bend if rng.random_bool(0.5) => {
            let gap = rng.random_range(25.0..60.0);
            let speed = v_init * rng.random_range(0.9..1.05);
            Some(make_vehicle(rng, ids, route.clone(), l.ego_start_s + gap, speed, Behaviour::Drive, speed_limit))
        }
        _ => None,
    }
}

/// Oncoming traffic on the main road, same-direction traffic in its other lanes (spaced so it
/// never blocks the ego's own lane), cross traffic waiting at the junction's stop lines, and
/// cars leaving along the arms.
fn background_traffic(
    rng: &mut ChaCha8Rng,
    ids: &mut Ids,
    l: &Layout,
    lanes: &TrafficLanes,
    ego_lane_path: &Arc<Path>,
    vehicles: &mut Vec<Vehicle>,
) {
    let speed_limit = l.speed_limit;
    for lane in &lanes.oncoming {
        for _ in 0..rng.random_range(0..=2) {
            let s = rng.random_range(0.0..(lane.length_m() - 20.0).max(10.0));
            let speed = speed_limit * rng.random_range(0.8..1.0);
            vehicles.push(make_vehicle(rng, ids, lane.clone(), s, speed, Behaviour::Drive, speed_limit));
        }
    }
    for (_, lane) in &lanes.same_dir {
        let n = rng.random_range(0..=2);
        let mut s = l.ego_start_s + rng.random_range(-30.0..40.0);
        for _ in 0..n {
            let behaviour =
                if l.junction { Behaviour::StopAt { stop_at_m: lane.length_m() - 2.5 } } else { Behaviour::Drive };
            let speed = l.v_init * rng.random_range(0.8..1.0);
            vehicles.push(make_vehicle(rng, ids, lane.clone(), s, speed, behaviour, speed_limit));
            s += rng.random_range(18.0..45.0);
        }
    }
    for (lane, stop) in &lanes.junction_stops {
        if Arc::ptr_eq(lane, ego_lane_path)
            || lane.point_slice() == ego_lane_path.point_slice()
            || rng.random_bool(0.45)
        {
            continue;
        }
        let queue = rng.random_range(1..=2);
        for q in 0..queue {
            let s = stop - 3.0 - q as f64 * rng.random_range(7.0..10.0);
            let waiting = Behaviour::StopAt { stop_at_m: *stop };
            vehicles.push(make_vehicle(rng, ids, lane.clone(), s, 0.0, waiting, speed_limit));
        }
    }
    for lane in &lanes.exits {
        if rng.random_bool(0.5) {
            let s = rng.random_range(25.0..120.0);
            vehicles.push(make_vehicle(rng, ids, lane.clone(), s, speed_limit * 0.9, Behaviour::Drive, speed_limit));
        }
    }
}

/// Keeps the ego's own starting spot clear.
fn clear_ego_start(vehicles: &mut Vec<Vehicle>, ego_pose: Pose2, route: &Path) {
    let ego_box = pidrive_core::scene::EgoGeometry::default().footprint(ego_pose);
    vehicles
        .retain(|v| v.footprint().centre.dist(ego_box.centre) > 12.0 || v.path.point_slice() != route.point_slice());
    vehicles.retain(|v| !v.footprint().intersects(&ego_box) && v.footprint().centre.dist(ego_box.centre) > 8.0);
}
