//! Closed-loop driving: determinism, and the scoring on hand-picked routes — a collision with a
//! stopped vehicle, straight on where the route turns, the wrong turn, the expert's safe stop,
//! a drift into the oncoming lane — and route seeds that keep the splits apart.

use burn::prelude::*;
use pidrive_eval::closed_loop::{
    DriveConfig, Driver, PENALTY_VEHICLE, Route, RouteResult, RouteSplit, benchmark_routes, drive, route_from,
    route_seed,
};
use pidrive_model::policy::{ModelNorm, Policy};
use pidrive_model::{Pi05, Pi05Config, Weights};
use pidrive_sim::scenario::{ScenarioConfig, generate};
use pidrive_sim::world::World;
use pidrive_sim::{ScenarioKind, SynthConfig, synthesize};

fn debug_policy(device: &Device) -> Policy {
    policy_with(Weights::random(3, device))
}

fn policy_with(weights: Weights) -> Policy {
    let cfg = SynthConfig { camera: pidrive_sim::Camera::new(32, 32, 70.0), ..Default::default() };
    let samples: Vec<_> = (0..4).map(|i| synthesize(500 + i, "c", "train", &cfg).unwrap().0).collect();
    Policy::new(
        Pi05::new(&Pi05Config::debug(), &weights).unwrap(),
        ModelNorm::fit(&samples).unwrap(),
        Default::default(),
    )
}

#[test]
fn the_same_seed_gives_the_same_metrics() {
    let device = Device::flex();
    let policy = debug_policy(&device);
    let cfg = DriveConfig { routes: 3, duration_s: 3.0, rate_hz: 5.0, ..Default::default() };
    // Every weight random (at the structural init the zero adaRMS gates hide the image).
    let seeing = policy_with(Weights::random_all(3, &device));
    let mut runs = Vec::new();
    for driver in [
        Driver::Expert,
        Driver::ConstantVelocity,
        Driver::Policy(&policy),
        Driver::Policy(&seeing),
        Driver::Blind(&seeing),
    ] {
        let once = serde_json::to_string(&drive(&driver, &benchmark_routes(&cfg), &cfg, &device).unwrap().0).unwrap();
        let twice = serde_json::to_string(&drive(&driver, &benchmark_routes(&cfg), &cfg, &device).unwrap().0).unwrap();
        assert_eq!(once, twice);
        runs.push(once);
    }
    // The blanked camera reaches the model: the same policy and seeds drive differently blind.
    assert_ne!(runs[3], runs[4], "blanking the camera changed nothing");
    // A different seed draws different routes.
    let other = DriveConfig { seed: 1, ..cfg.clone() };
    let a: Vec<u64> = benchmark_routes(&cfg).iter().map(|r| r.seed).collect();
    let b: Vec<u64> = benchmark_routes(&other).iter().map(|r| r.seed).collect();
    assert_ne!(a, b);
}

#[test]
fn driving_straight_into_a_stopped_car_scores_0_6_in_bench2drive_and_0_strictly() {
    let device = Device::flex();
    let cfg = DriveConfig { routes: 6, duration_s: 10.0, ..Default::default() };
    let routes = benchmark_routes(&cfg);
    let stopped = routes.iter().position(|r| r.kind == ScenarioKind::StoppedVehicle).unwrap();
    let (results, summary) = drive(&Driver::ConstantVelocity, &routes, &cfg, &device).unwrap();
    let r = &results[stopped];
    assert!(r.collision_vehicle && r.at_fault_collision && !r.off_road && !r.timeout, "{r:?}");
    assert_eq!(r.penalty, PENALTY_VEHICLE);
    assert!((r.driving_score_b2d - r.route_completion * 0.6).abs() < 1e-12);
    assert_eq!(r.driving_score, 0.0, "an at-fault collision zeroes the strict score");
    // The expert drives every benchmark route cleanly: the upper bound of both scores.
    let (expert, es) = drive(&Driver::Expert, &routes, &cfg, &device).unwrap();
    assert!(expert.iter().all(|r| r.penalty == 1.0 && r.completed && r.driving_score == 1.0), "{expert:?}");
    assert_eq!((es.driving_score, es.driving_score_b2d), (1.0, 1.0));
    assert!(summary.driving_score < 1.0);
}

/// The first route of `kind` (from seeds 0, 1, …) that the expert drives cleanly and `keep`
/// accepts.
fn hand_picked(kind: ScenarioKind, cfg: &DriveConfig, keep: impl Fn(&Route) -> bool) -> Route {
    for seed in 0..400u64 {
        let scenario = generate(seed, Some(kind), &ScenarioConfig { night_fraction: 0.0, ..Default::default() });
        let (route, clean) = route_from(0, seed, scenario, cfg);
        if clean && keep(&route) {
            return route;
        }
    }
    panic!("no {kind:?} route found");
}

fn drive_one(driver: &Driver, route: Route, cfg: &DriveConfig) -> RouteResult {
    drive(driver, &[route], cfg, &Device::flex()).unwrap().0.remove(0)
}

/// Where a junction route's turn begins, metres after take-over.
fn turn_ahead_m(r: &Route) -> f64 {
    r.scenario.manoeuvres.first().map_or(f64::INFINITY, |m| m.start_m - r.start_m)
}

#[test]
fn straight_on_where_the_route_turns_is_a_route_deviation_with_little_completion() {
    // A 16 s route at a four-way junction (straight on stays on a road) whose left turn is the
    // nearest to its take-over among the first 400 seeds.
    let cfg = DriveConfig { duration_s: 16.0, ..Default::default() };
    let route = (0..400u64)
        .filter_map(|seed| {
            let scenario = generate(seed, Some(ScenarioKind::JunctionLeft), &ScenarioConfig::default());
            let (route, clean) = route_from(0, seed, scenario, &cfg);
            (clean && route.scenario.network.roads.len() == 4).then_some(route)
        })
        .min_by(|a, b| turn_ahead_m(a).total_cmp(&turn_ahead_m(b)))
        .unwrap();
    eprintln!("turn {:.1} m ahead, goal {:.1} m", turn_ahead_m(&route), route.goal_m - route.start_m);
    let r = drive_one(&Driver::ConstantVelocity, route, &cfg);
    assert!(r.route_deviation && !r.off_road && !r.collision_vehicle, "{r:?}");
    assert!(r.route_completion <= 0.3, "completion {} counted past the deviation", r.route_completion);
    assert!(!r.timeout, "a deviation is not a timeout");
}

#[test]
fn turning_the_wrong_way_is_a_route_deviation() {
    let cfg = DriveConfig { duration_s: 12.0, ..Default::default() };
    let route = hand_picked(ScenarioKind::JunctionLeft, &cfg, |r| turn_ahead_m(r) < 40.0);
    let turn_at = route.scenario.manoeuvres[0].start_m;
    // Keeps its speed, and turns right (κ −1/12 m) once it reaches the junction.
    let right = move |_: usize, w: &World| -> [f64; 2] {
        let s = w.ego_on_route().s_m;
        [0.0, if s >= turn_at { -1.0 / 12.0 } else { 0.0 }]
    };
    let r = drive_one(&Driver::Scripted(&right), route, &cfg);
    assert!(r.route_deviation, "{r:?}");
    assert!(r.route_completion < 1.0);
}

#[test]
fn the_expert_stopping_behind_a_stopped_vehicle_completes_the_route() {
    let cfg = DriveConfig { duration_s: 12.0, ..Default::default() };
    let route = hand_picked(ScenarioKind::StoppedVehicle, &cfg, |r| r.expert_stopped);
    let r = drive_one(&Driver::Expert, route.clone(), &cfg);
    assert!(r.completed && !r.timeout && !r.collision_vehicle, "{r:?}");
    assert_eq!((r.driving_score, r.driving_score_b2d), (1.0, 1.0));
    // Constant velocity passes the expert's stop point, then hits the stopped car: completion 1,
    // Bench2Drive 0.6, strict 0.
    let cv = drive_one(&Driver::ConstantVelocity, route, &cfg);
    assert!(cv.collision_vehicle && cv.at_fault_collision, "{cv:?}");
    assert_eq!(cv.route_completion, 1.0, "the goal was passed before the collision");
    assert!((cv.driving_score_b2d - 0.6).abs() < 1e-12);
    assert_eq!(cv.driving_score, 0.0);
}

#[test]
fn drifting_into_the_oncoming_lane_on_a_straight_road_is_a_wrong_lane_infraction() {
    let cfg = DriveConfig { duration_s: 8.0, ..Default::default() };
    let route = hand_picked(ScenarioKind::Cruise, &cfg, |r| {
        let road = &r.scenario.network.roads[0];
        road.lanes_forward == 1 && r.scenario.vehicles.iter().all(|v| v.speed_mps > 0.5)
    });
    let lane_width = route.scenario.network.roads[0].lane_width_m;
    // Steers to hold its centre 0.6 m past the centre line (the route is its lane's centre,
    // half a lane right of the centre line), under the route-deviation distance.
    let target = lane_width / 2.0 + 0.6;
    let drift = move |_: usize, w: &World| -> [f64; 2] {
        let p = w.ego_on_route();
        let heading_err = w.ego.pose.heading - p.heading;
        [0.0, (0.08 * (target - p.d_m) - 0.6 * heading_err.sin()).clamp(-0.05, 0.05)]
    };
    let r = drive_one(&Driver::Scripted(&drift), route, &cfg);
    assert!(r.wrong_lane_count >= 1 && r.wrong_lane_fraction > 0.2, "{r:?}");
    assert!(!r.route_deviation && !r.off_road, "{r:?}");
    assert!(r.driving_score < r.route_completion, "the time on the oncoming lane costs score");
}

#[test]
fn validation_test_and_training_routes_never_share_a_seed() {
    let mut seen = std::collections::HashMap::new();
    for split in [RouteSplit::Val, RouteSplit::Test, RouteSplit::Train] {
        let cfg = DriveConfig { split, ..Default::default() };
        for index in 0..500 {
            for redraws in 0..4 {
                let previous = seen.insert(route_seed(&cfg, index, redraws), split);
                assert!(previous.is_none_or(|p| p == split), "{split:?} route {index} reuses a {previous:?} seed");
            }
        }
    }
    let val = benchmark_routes(&DriveConfig { routes: 4, ..Default::default() });
    let test = benchmark_routes(&DriveConfig { routes: 4, split: RouteSplit::Test, ..Default::default() });
    assert!(val.iter().zip(&test).all(|(a, b)| a.seed != b.seed));
}

#[test]
fn a_two_frame_policy_sees_the_camera_a_second_before() {
    use pidrive_sim::render::{Camera, Palette, RgbImage, render};
    let device = Device::flex();
    let mut policy = policy_with(Weights::random_all(3, &device));
    policy.model.cfg.num_images = 2;
    let cfg = DriveConfig { routes: 2, duration_s: 2.5, rate_hz: 10.0, ..Default::default() };
    let routes = benchmark_routes(&cfg);
    let size = policy.model.cfg.vision.image_size as u32;
    let camera = Camera::new(size, size, 70.0);
    let mut seen: std::collections::HashMap<(usize, usize), (RgbImage, Option<RgbImage>)> = Default::default();
    let mut observe = |v: pidrive_eval::closed_loop::Visit| {
        let sc = &v.route.scenario;
        let palette = Palette::for_lighting(sc.lighting, sc.palette_tint);
        let now = render(&camera, &v.world.network, &v.world.vehicles, &v.world.ego, sc.lighting, &palette);
        seen.insert((v.route.index, v.tick), (now, v.prev_view.cloned()));
        Ok(())
    };
    pidrive_eval::closed_loop::drive_observed(&Driver::Policy(&policy), &routes, &cfg, &device, &mut observe).unwrap();
    let mut checked = 0;
    for (&(route, tick), (now, prev)) in &seen {
        let prev = prev.as_ref().expect("an earlier frame from the first replanning on (the warm-up's)");
        assert_eq!((prev.width, prev.height), (now.width, now.height));
        if tick >= 10 {
            assert!(*prev == seen[&(route, tick - 10)].0, "route {route} tick {tick}: not the frame of 1 s before");
            checked += 1;
        }
    }
    assert!(checked >= 10, "{checked}");
    // One-frame policies are shown none.
    policy.model.cfg.num_images = 1;
    let mut none = true;
    let mut observe = |v: pidrive_eval::closed_loop::Visit| {
        none &= v.prev_view.is_none();
        Ok(())
    };
    pidrive_eval::closed_loop::drive_observed(&Driver::Policy(&policy), &routes, &cfg, &device, &mut observe).unwrap();
    assert!(none);
}

/// A branched drive (closed-loop GRPO's per-decision advantages): every copy repeats the plain
/// drive of its group's route (the same noise) up to the branch, each draws its own chunk
/// there, executes it for the hold without replanning, and ends at its end tick.
#[test]
fn a_branched_drive_repeats_its_trunk_up_to_the_branch_and_explores_there() {
    use pidrive_eval::closed_loop::{Branch, Decision, drive_recorded};
    let device = Device::flex();
    let mut policy = policy_with(Weights::random_all(3, &device));
    policy.noise_scale = 0.3;
    let cfg = DriveConfig { routes: 1, duration_s: 3.0, rate_hz: 10.0, ..Default::default() };
    let route = benchmark_routes(&cfg).remove(0);
    type Chunks = std::collections::BTreeMap<(usize, usize), Vec<[f64; 2]>>;
    let run = |routes: &[Route], cfg: &DriveConfig| -> (Vec<RouteResult>, Chunks) {
        let mut chunks = Chunks::new();
        let mut decide = |d: Decision| {
            chunks.insert((d.route_pos, d.tick), d.chunk.to_vec());
            Ok(())
        };
        let (results, _) =
            drive_recorded(&Driver::Policy(&policy), routes, cfg, &device, &mut |_| Ok(()), &mut decide).unwrap();
        (results, chunks)
    };
    let (trunk, trunk_chunks) = run(std::slice::from_ref(&route), &cfg);
    let (tick, hold, end) = (8, 5, 20);
    assert!(trunk[0].driven_s > 2.0, "the trunk ended at {} s, before the branch", trunk[0].driven_s);
    let b = Branch { group: 0, tick, base_scale: 1.0, explore_scale: 3.0, hold_ticks: hold, end_tick: end };
    let copies = vec![route.clone(); 3];
    let branched = DriveConfig { routes: 3, branches: vec![b; 3], ..cfg.clone() };
    let (results, chunks) = run(&copies, &branched);
    for pos in 0..3 {
        for t in 0..tick {
            // The copies are one batch, alike to the bit; the trunk was a batch of one, whose
            // products may round differently in the last bits.
            assert_eq!(chunks[&(pos, t)], chunks[&(0, t)], "copy {pos} left its group at tick {t}");
            let gap = chunks[&(pos, t)]
                .iter()
                .zip(&trunk_chunks[&(0, t)])
                .map(|(a, b)| (a[0] - b[0]).abs().max((a[1] - b[1]).abs()));
            let gap = gap.fold(0.0, f64::max);
            assert!(gap < 1e-4, "copy {pos} left its trunk at tick {t} by {gap}");
        }
        for t in tick + 1..tick + hold {
            assert!(!chunks.contains_key(&(pos, t)), "copy {pos} replanned at tick {t}, inside its hold");
        }
        assert!(chunks.contains_key(&(pos, tick + hold)) || results[pos].driven_s < (tick + hold) as f64 * 0.1);
        assert!(results[pos].driven_s <= end as f64 * 0.1 + 1e-9, "copy {pos} drove {} s", results[pos].driven_s);
    }
    assert_ne!(chunks[&(0, tick)], chunks[&(1, tick)], "the copies explored alike");
    assert_ne!(chunks[&(1, tick)], chunks[&(2, tick)]);
    // One branch per driven route, or the drive is refused.
    let wrong = DriveConfig { routes: 3, branches: vec![b; 2], ..cfg };
    let err = drive(&Driver::Policy(&policy), &copies, &wrong, &device).map(drop).unwrap_err();
    assert!(err.to_string().contains("one branch per route"), "{err}");
    // A branch off the decision ticks, ending before it starts, or holding past the chunk.
    for bad in [Branch { tick: 7, ..b }, Branch { end_tick: tick, ..b }, Branch { hold_ticks: 65, ..b }] {
        let cfg = DriveConfig { routes: 1, rate_hz: 5.0, branches: vec![bad], ..wrong.clone() };
        let err = drive(&Driver::Policy(&policy), &copies[..1], &cfg, &device).map(drop).unwrap_err();
        assert!(err.to_string().contains("must be a decision tick"), "{err}");
    }
}
