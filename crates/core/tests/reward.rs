//! The driving reward on hand-built scenes.

use pidrive_core::geometry::{Polygon, Polyline, Pose2, Vec2};
use pidrive_core::kinematics::{DT_S, HORIZON, action_to_traj};
use pidrive_core::reward::{MetaActionThresholds, RewardConfig, RewardError, infer_meta_action, score, score_group};
use pidrive_core::scene::{AgentKind, AgentTrack, Command, DrivableArea, EgoGeometry, SceneContext};

/// A straight two-lane road along +x: ego lane centred on y = 0, a second lane to the left.
fn straight_road(agents: Vec<AgentTrack>) -> SceneContext {
    let road = Polygon::new(vec![
        Vec2::new(-50.0, -1.75),
        Vec2::new(400.0, -1.75),
        Vec2::new(400.0, 5.25),
        Vec2::new(-50.0, 5.25),
    ]);
    let line = Polyline::new(vec![Vec2::new(-50.0, 0.0), Vec2::new(400.0, 0.0)]);
    SceneContext {
        drivable_area: DrivableArea::Polygons { polygons: vec![road] },
        agents,
        route: line.clone(),
        lane_reference: Some(line),
        ego: EgoGeometry::default(),
    }
}

fn straight(speed: f64) -> Vec<Pose2> {
    action_to_traj(&vec![[0.0, 0.0]; HORIZON], speed, DT_S)
}

fn car(id: u32, x0: f64, speed: f64) -> AgentTrack {
    AgentTrack {
        id,
        kind: AgentKind::Vehicle,
        length_m: 4.5,
        width_m: 1.8,
        poses: (0..=HORIZON).map(|i| Pose2::new(x0 + speed * i as f64 * DT_S, 0.0, 0.0)).collect(),
    }
}

#[test]
fn leaving_the_corridor_lowers_dac_in_proportion() {
    let scene = straight_road(vec![]);
    let gt = straight(10.0);
    for inside in [64usize, 48, 32, 16] {
        let cand: Vec<Pose2> =
            gt.iter().enumerate().map(|(i, p)| if i < inside { *p } else { Pose2::new(p.x, -6.0, 0.0) }).collect();
        let r = score(&cand, &scene, Command::FollowLane, &gt, &RewardConfig::default()).unwrap();
        assert!((r.dac - inside as f64 / 64.0).abs() < 1e-12, "inside {inside}: dac {}", r.dac);
        // DAC gates the whole driving term.
        let expected_drive = r.dac * (5.0 * r.ttc + 2.0 * r.comfort + 5.0 * r.progress) / 12.0;
        assert!((r.r_drive - expected_drive).abs() < 1e-12);
    }
}

#[test]
fn a_closing_lead_car_lowers_ttc() {
    let gt = straight(12.0);
    let cfg = RewardConfig::default();
    let cruising_lead = score(&gt, &straight_road(vec![car(1, 25.0, 12.0)]), Command::FollowLane, &gt, &cfg).unwrap();
    // A car stopped 60 m ahead: the ego at 12 m/s closes and hits it.
    let stopped_lead = score(&gt, &straight_road(vec![car(1, 60.0, 0.0)]), Command::FollowLane, &gt, &cfg).unwrap();
    // A slower car: the gap (14 m bumper to bumper) shrinks by 2 m/s to 1.2 m at the horizon's
    // end, under a second of closing, but no overlap happens.
    let slower_lead = score(&gt, &straight_road(vec![car(1, 20.0, 10.0)]), Command::FollowLane, &gt, &cfg).unwrap();
    assert_eq!(cruising_lead.ttc, 1.0);
    assert!(!cruising_lead.collision);
    assert!(stopped_lead.collision && stopped_lead.ttc == 0.0);
    assert!(slower_lead.ttc > 0.0 && slower_lead.ttc < 1.0, "slower lead ttc {}", slower_lead.ttc);
    assert!(stopped_lead.total < slower_lead.total && slower_lead.total < cruising_lead.total);
}

#[test]
fn a_car_behind_is_not_the_egos_fault() {
    let gt = straight(10.0);
    // Closes at 1 m/s from 4.9 m behind: it rear-ends the ego at ~4.9 s.
    let r = score(&gt, &straight_road(vec![car(1, -8.0, 11.0)]), Command::FollowLane, &gt, &RewardConfig::default())
        .unwrap();
    assert_eq!(r.ttc, 1.0);
    assert!(!r.collision);
}

#[test]
fn side_swiping_a_car_alongside_is_a_collision_even_with_its_centre_behind() {
    // The ego at 10 m/s moves 3.5 m left within 2 s, into the lane of a car driving beside it at
    // the same speed, its centre 1 m behind the centre of the ego's box (1.45 m ahead of the
    // rear axle the trajectory gives).
    let gt = straight(10.0);
    let merge: Vec<Pose2> =
        gt.iter().enumerate().map(|(i, p)| Pose2::new(p.x, 3.5 * ((i + 1) as f64 / 20.0).min(1.0), 0.0)).collect();
    let mut alongside = car(1, 0.45, 10.0);
    alongside.poses.iter_mut().for_each(|p| p.y = 3.5);
    let r = score(&merge, &straight_road(vec![alongside]), Command::FollowLane, &gt, &RewardConfig::default()).unwrap();
    assert!(r.collision && r.ttc == 0.0, "collision {} ttc {}", r.collision, r.ttc);
}

fn turn(speed: f64, kappa: f64) -> Vec<Pose2> {
    // 1.5 s straight, then a quarter-turn-ish arc, then straight.
    let actions: Vec<[f64; 2]> =
        (0..HORIZON).map(|i| if (15..40).contains(&i) { [0.0, kappa] } else { [0.0, 0.0] }).collect();
    action_to_traj(&actions, speed, DT_S)
}

/// The straight road's route and lane, drivable everywhere within 100 m (turns stay on it).
fn open_ground() -> SceneContext {
    let mut scene = straight_road(vec![]);
    scene.drivable_area = DrivableArea::Polygons {
        polygons: vec![Polygon::new(vec![
            Vec2::new(-100.0, -100.0),
            Vec2::new(100.0, -100.0),
            Vec2::new(100.0, 100.0),
            Vec2::new(-100.0, 100.0),
        ])],
    };
    scene
}

#[test]
fn a_left_turn_under_turn_right_zeroes_r_cmd() {
    let scene = open_ground();
    let right = turn(6.0, -0.1);
    let left = turn(6.0, 0.1);
    let cfg = RewardConfig::default();
    let wrong = score(&left, &scene, Command::TurnRight, &right, &cfg).unwrap();
    assert_eq!(wrong.meta_action, Command::TurnLeft);
    assert_eq!(wrong.r_cmd, 0.0);
    let good = score(&right, &scene, Command::TurnRight, &right, &cfg).unwrap();
    assert_eq!(good.r_cmd, 1.0);
    assert!(good.total > wrong.total);
    // `drive` matches anything.
    assert_eq!(score(&left, &scene, Command::Drive, &right, &cfg).unwrap().r_cmd, 1.0);
}

#[test]
fn a_bend_of_the_lane_is_follow_lane_but_the_same_path_on_a_straight_lane_is_a_turn() {
    let path = turn(8.0, 0.08);
    // The lane itself bends exactly like the path.
    let bend = Polyline::new(std::iter::once(Vec2::default()).chain(path.iter().map(|p| p.position())).collect());
    let th = MetaActionThresholds::default();
    assert_eq!(infer_meta_action(&path, Some(&bend), &th), Command::FollowLane);
    let straight_lane = Polyline::new(vec![Vec2::new(0.0, 0.0), Vec2::new(100.0, 0.0)]);
    assert_eq!(infer_meta_action(&path, Some(&straight_lane), &th), Command::TurnLeft);
}

#[test]
fn a_lane_change_is_recognised() {
    // Smooth 3.5 m shift to the left lane over the horizon, heading back to zero at the end.
    let path: Vec<Pose2> = (1..=HORIZON)
        .map(|i| {
            let s = (i as f64 / 40.0).min(1.0);
            let y = 3.5 * (3.0 * s * s - 2.0 * s * s * s);
            Pose2::new(10.0 * i as f64 * DT_S, y, 0.0)
        })
        .collect();
    let scene = straight_road(vec![]);
    assert_eq!(
        infer_meta_action(&path, scene.lane_reference.as_ref(), &MetaActionThresholds::default()),
        Command::ChangeLaneLeft
    );
    let r = score(&path, &scene, Command::ChangeLaneRight, &straight(10.0), &RewardConfig::default()).unwrap();
    assert_eq!(r.r_cmd, 0.0);
}

#[test]
fn r_ref_saturates_at_minus_three() {
    let gt = straight(10.0);
    let scene = straight_road(vec![]);
    let near: Vec<Pose2> = gt.iter().map(|p| Pose2::new(p.x, p.y + 1.0, 0.0)).collect();
    let far: Vec<Pose2> = gt.iter().map(|p| Pose2::new(p.x - 20.0, p.y, 0.0)).collect();
    let cfg = RewardConfig::default();
    assert!((score(&near, &scene, Command::FollowLane, &gt, &cfg).unwrap().r_ref + 1.0).abs() < 1e-12);
    assert_eq!(score(&far, &scene, Command::FollowLane, &gt, &cfg).unwrap().r_ref, -3.0);
}

#[test]
fn progress_compares_with_the_ground_truth() {
    let scene = straight_road(vec![]);
    let gt = straight(10.0);
    let cfg = RewardConfig::default();
    let half = straight(5.0);
    let r = score(&half, &scene, Command::FollowLane, &gt, &cfg).unwrap();
    assert!((r.progress - 0.5).abs() < 1e-9, "{}", r.progress);
    // A standing human makes any progress full marks (NAVSIM's minimum-progress rule).
    let parked = vec![Pose2::default(); HORIZON];
    assert_eq!(score(&half, &scene, Command::FollowLane, &parked, &cfg).unwrap().progress, 1.0);
}

#[test]
fn perfect_candidate_scores_the_maximum() {
    let scene = straight_road(vec![]);
    let gt = straight(10.0);
    let r = score(&gt, &scene, Command::FollowLane, &gt, &RewardConfig::default()).unwrap();
    assert_eq!((r.dac, r.ttc, r.comfort, r.progress, r.r_cmd, r.r_ref), (1.0, 1.0, 1.0, 1.0, 1.0, 0.0));
    assert!((r.total - 0.8).abs() < 1e-12);
}

#[test]
fn nan_in_a_trajectory_is_an_error_not_a_score() {
    let scene = straight_road(vec![]);
    let gt = straight(10.0);
    let mut bad = gt.clone();
    bad[12].heading = f64::NAN;
    let err = score(&bad, &scene, Command::FollowLane, &gt, &RewardConfig::default()).unwrap_err();
    assert_eq!(err, RewardError::NonFinite { what: "candidate", index: 12 });
    let group = score_group(&[gt.clone(), bad], &scene, Command::FollowLane, &gt, &RewardConfig::default());
    assert!(group.is_err());
    let short = &gt[..10];
    assert!(matches!(
        score(short, &scene, Command::FollowLane, &gt, &RewardConfig::default()),
        Err(RewardError::LengthMismatch { .. })
    ));
}

#[test]
fn r_cmd_accepts_the_ground_truths_own_manoeuvre_and_nothing_else_off_command() {
    let scene = open_ground();
    let cfg = RewardConfig::default();
    // Commanded to turn left, the driver waited behind a stopped car: its path goes straight.
    let waited = straight(3.0);
    let straight_on = score(&straight(3.0), &scene, Command::TurnLeft, &waited, &cfg).unwrap();
    assert_eq!((straight_on.meta_action, straight_on.r_cmd), (Command::FollowLane, 1.0));
    // Turning left as commanded is right whatever the ground truth did.
    let left = score(&turn(6.0, 0.1), &scene, Command::TurnLeft, &waited, &cfg).unwrap();
    assert_eq!((left.meta_action, left.r_cmd), (Command::TurnLeft, 1.0));
    // Turning right is neither the command nor the ground truth's manoeuvre.
    let right = score(&turn(6.0, -0.1), &scene, Command::TurnLeft, &waited, &cfg).unwrap();
    assert_eq!((right.meta_action, right.r_cmd), (Command::TurnRight, 0.0));
    // When the ground truth turned right under `turn left`, a right turn is accepted as its own.
    let gt_right = turn(6.0, -0.1);
    assert_eq!(score(&gt_right, &scene, Command::TurnLeft, &gt_right, &cfg).unwrap().r_cmd, 1.0);
}
