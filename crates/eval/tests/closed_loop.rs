//! Closed-loop driving: determinism, and the infraction scoring of a car that drives into a
//! stopped vehicle.

use burn::prelude::*;
use pidrive_eval::closed_loop::{DriveConfig, Driver, PENALTY_VEHICLE, benchmark_routes, drive};
use pidrive_model::policy::{ModelNorm, Policy};
use pidrive_model::{Pi05, Pi05Config, Weights};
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
fn driving_straight_into_a_stopped_car_is_a_vehicle_collision_with_the_0_6_penalty() {
    let device = Device::flex();
    let cfg = DriveConfig { routes: 6, duration_s: 10.0, ..Default::default() };
    let routes = benchmark_routes(&cfg);
    let stopped = routes.iter().position(|r| r.kind == ScenarioKind::StoppedVehicle).unwrap();
    let (results, summary) = drive(&Driver::ConstantVelocity, &routes, &cfg, &device).unwrap();
    let r = &results[stopped];
    assert!(r.collision_vehicle && !r.collision_static && !r.off_road && !r.timeout, "{r:?}");
    assert_eq!(r.penalty, PENALTY_VEHICLE);
    assert!((r.driving_score - r.route_completion * 0.6).abs() < 1e-12);
    // The expert drives every benchmark route cleanly: the upper bound.
    let (expert, es) = drive(&Driver::Expert, &routes, &cfg, &device).unwrap();
    assert!(expert.iter().all(|r| r.penalty == 1.0 && r.completed), "{expert:?}");
    assert_eq!(es.driving_score, 1.0);
    assert!(summary.driving_score < 1.0);
}
