//! Core hot paths: the forward and inverse kinematics and the reward over a GRPO group of 8.
//! Run: `scripts/bench-core.sh` (writes benches/results/<date>-core.txt).

use pidrive_core::geometry::{Polygon, Polyline, Pose2, Vec2};
use pidrive_core::kinematics::{DT_S, HISTORY, HORIZON, InverseConfig, action_to_traj, traj_to_action};
use pidrive_core::reward::{RewardConfig, score_group};
use pidrive_core::scene::{AgentKind, AgentTrack, Command, DrivableArea, EgoGeometry, SceneContext};

fn main() {
    divan::main();
}

fn chunk(phase: f64) -> Vec<[f64; 2]> {
    (0..HORIZON)
        .map(|i| {
            let t = i as f64 * DT_S + phase;
            [0.8 * (0.7 * t).sin(), 0.02 * (0.4 * t).cos()]
        })
        .collect()
}

fn history(v0: f64) -> Vec<Pose2> {
    (0..HISTORY).map(|i| Pose2::new(v0 * (i as f64 - (HISTORY - 1) as f64) * DT_S, 0.0, 0.0)).collect()
}

#[divan::bench]
fn action_to_traj_64(b: divan::Bencher) {
    let a = chunk(0.0);
    b.bench(|| action_to_traj(divan::black_box(&a), 12.0, DT_S));
}

#[divan::bench]
fn traj_to_action_64(b: divan::Bencher) {
    let future = action_to_traj(&chunk(0.0), 12.0, DT_S);
    let hist = history(12.0);
    let cfg = InverseConfig::default();
    b.bench(|| traj_to_action(divan::black_box(&hist), divan::black_box(&future), None, &cfg).unwrap());
}

/// A road made of 40 lane polygons (as the synthetic world writes them) and 6 agents.
fn scene() -> SceneContext {
    let polygons = (0..40)
        .map(|k| {
            let x0 = -20.0 + 6.0 * k as f64;
            Polygon::new(vec![
                Vec2::new(x0, -1.75),
                Vec2::new(x0 + 6.5, -1.75),
                Vec2::new(x0 + 6.5, 5.25),
                Vec2::new(x0, 5.25),
            ])
        })
        .collect();
    let agents = (0..6)
        .map(|k| AgentTrack {
            id: k,
            kind: AgentKind::Vehicle,
            length_m: 4.5,
            width_m: 1.8,
            poses: (0..=HORIZON)
                .map(|i| {
                    Pose2::new(25.0 + 15.0 * k as f64 + 9.0 * i as f64 * DT_S, if k % 2 == 0 { 0.0 } else { 3.5 }, 0.0)
                })
                .collect(),
        })
        .collect();
    let line = Polyline::new(vec![Vec2::new(-20.0, 0.0), Vec2::new(220.0, 0.0)]);
    SceneContext {
        drivable_area: DrivableArea::Polygons { polygons },
        agents,
        route: line.clone(),
        lane_reference: Some(line),
        ego: EgoGeometry::default(),
    }
}

#[divan::bench]
fn reward_group_of_8(b: divan::Bencher) {
    let scene = scene();
    let gt = action_to_traj(&chunk(0.0), 12.0, DT_S);
    let group: Vec<Vec<Pose2>> = (0..8).map(|g| action_to_traj(&chunk(g as f64 * 0.3), 12.0, DT_S)).collect();
    let cfg = RewardConfig::default();
    b.bench(|| score_group(divan::black_box(&group), &scene, Command::FollowLane, &gt, &cfg).unwrap());
}
