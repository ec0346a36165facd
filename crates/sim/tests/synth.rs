//! The synthetic world's guarantees: labels are intent, the expert is safe, output is seeded.

use pidrive_core::reward::{DacMode, dac, ttc};
use pidrive_core::scene::Command;
use pidrive_sim::scenario::{ScenarioConfig, generate};
use pidrive_sim::{ScenarioKind, SynthConfig, synthesize};

fn cfg(kind: Option<ScenarioKind>, bend_radius_m: Option<f64>) -> SynthConfig {
    let scenario = ScenarioConfig { force_kind: kind, bend_radius_m, ..Default::default() };
    SynthConfig { camera: pidrive_sim::Camera::new(48, 48, 70.0), scenario, ..Default::default() }
}

#[test]
fn a_junction_turn_is_labelled_turn_and_a_bend_of_the_same_curvature_is_follow_lane() {
    for (kind, command) in
        [(ScenarioKind::JunctionLeft, Command::TurnLeft), (ScenarioKind::JunctionRight, Command::TurnRight)]
    {
        let (turn, turn_stats) = synthesize(11, "turn", "test", &cfg(Some(kind), None)).unwrap();
        assert_eq!(turn.command, command);
        // The same radius on an open road, no junction: a bend, whatever its sharpness.
        let radius = turn_stats.min_route_radius_m.max(8.0);
        let (bend, bend_stats) = synthesize(11, "bend", "test", &cfg(Some(ScenarioKind::Bend), Some(radius))).unwrap();
        assert_eq!(bend_stats.scenario, "bend");
        assert!((bend_stats.min_route_radius_m - radius).abs() < 1e-9, "{} vs {radius}", bend_stats.min_route_radius_m);
        assert_eq!(bend.command, Command::FollowLane, "bend of radius {radius:.1} m");
    }
    // The planner's labels do not look at the future path: a scenario's command comes from its
    // route manoeuvres alone.
    let sc = generate(5, Some(ScenarioKind::Bend), &ScenarioConfig::default());
    assert!(sc.manoeuvres.is_empty());
    assert_eq!(sc.command_at(0.0), Command::FollowLane);
}

#[test]
fn the_expert_never_collides_or_leaves_the_road() {
    // Checked on the stored data, independently of the simulator's own rejection test.
    let c = cfg(None, None);
    let mut redraws = 0;
    for i in 0..40u64 {
        let (s, stats) = synthesize(1000 + i, &format!("c{i}"), "test", &c).unwrap();
        redraws += stats.attempts - 1;
        let (_, _, collision) = ttc(&s.future, &s.scene, 1.0);
        assert!(!collision, "clip {i} ({}) collides", s.scenario);
        assert_eq!(dac(&s.future, &s.scene, DacMode::Waypoints), 1.0, "clip {i} ({}) leaves the road", s.scenario);
    }
    // Redraws happen (and are reported by --stats) but must stay rare.
    assert!(redraws <= 8, "{redraws} redraws in 40 clips");
}

#[test]
fn the_same_seed_gives_the_same_clip() {
    let c = cfg(None, None);
    let (a, _) = synthesize(77, "x", "train", &c).unwrap();
    let (b, _) = synthesize(77, "x", "train", &c).unwrap();
    assert_eq!(a, b);
    let (other, _) = synthesize(78, "x", "train", &c).unwrap();
    assert_ne!(a.future, other.future);
}

#[test]
fn every_scenario_kind_synthesises() {
    for kind in ScenarioKind::ALL {
        let (s, _) = synthesize(3, "k", "train", &cfg(Some(kind), None)).unwrap();
        assert_eq!(s.history.len(), 16);
        assert_eq!(s.future.len(), 64);
        assert_eq!(s.actions.len(), 64);
        assert_eq!(s.scenario, kind.as_str());
    }
}

#[test]
fn closed_loop_stepping_reports_a_collision_with_a_stopped_car() {
    use pidrive_sim::world::{EgoMotion, World};
    let sc = generate(9, Some(ScenarioKind::StoppedVehicle), &ScenarioConfig::default());
    let mut world = World::new(sc.network.clone(), sc.vehicles.clone(), sc.ego, sc.route.clone());
    let mut hit = None;
    let mut last = None;
    for _ in 0..400 {
        // Drive straight on at constant speed, ignoring the parked car.
        let r = world.step(
            EgoMotion::Control {
                accel_mps2: 0.0,
                curvature_per_m: world.route.curvature_at(world.ego_on_route().s_m, 3.0),
            },
            0.1,
        );
        if r.collision.is_some() {
            hit = r.collision;
            break;
        }
        last = Some(r);
    }
    assert!(hit.is_some(), "never hit the parked car; last report {last:?}");
    assert!(last.unwrap().route_progress_m > 0.0);
}

#[test]
fn a_braking_lead_lights_its_brake_lamps_and_the_camera_shows_them() {
    use pidrive_sim::render::{Palette, render};
    use pidrive_sim::world::{Behaviour, EgoMotion, World};
    let sc = generate(21, Some(ScenarioKind::LeadBrakes), &ScenarioConfig::default());
    let Behaviour::BrakeToStop { start_s, .. } = sc.vehicles[0].behaviour else { panic!("the lead brakes") };
    let mut world = World::new(sc.network.clone(), sc.vehicles.clone(), sc.ego, sc.route.clone());
    let mut lit_at = None;
    while world.time_s < start_s + 1.0 {
        if world.vehicles[0].brake_lights && lit_at.is_none() {
            lit_at = Some(world.time_s);
        }
        // The ego keeps its distance by braking with the lead (the lamps are the lead's).
        let accel = if world.time_s >= start_s { -3.0 } else { 0.0 };
        world.step(EgoMotion::Control { accel_mps2: accel, curvature_per_m: 0.0 }, 0.1);
    }
    let lit_at = lit_at.expect("brake lamps lit");
    assert!(lit_at >= start_s - 1e-9 && lit_at <= start_s + 0.15, "lit at {lit_at}, braking from {start_s}");
    // Cruising cars keep them dark.
    let cruise = generate(22, Some(ScenarioKind::Cruise), &ScenarioConfig::default());
    let mut w = World::new(cruise.network.clone(), cruise.vehicles.clone(), cruise.ego, cruise.route.clone());
    for _ in 0..20 {
        let curvature = w.route.curvature_at(w.ego_on_route().s_m, 3.0);
        w.step(EgoMotion::Control { accel_mps2: 0.0, curvature_per_m: curvature }, 0.1);
    }
    let moving: Vec<_> = w.vehicles.iter().filter(|v| v.speed_mps > 1.0).collect();
    assert!(!moving.is_empty(), "the cruise scenario has moving traffic to check");
    assert!(moving.iter().all(|v| !v.brake_lights));

    // At the tiny preset's 64 px, a lit lead 10-45 m ahead changes the image visibly, in red.
    let palette = Palette::for_lighting(sc.lighting, sc.palette_tint);
    let camera = pidrive_sim::Camera::new(64, 64, 70.0);
    let gap = world.vehicles[0].pose().position().dist(world.ego.pose.position());
    let lit = render(&camera, &world.network, &world.vehicles, &world.ego, sc.lighting, &palette);
    world.vehicles[0].brake_lights = false;
    let dark = render(&camera, &world.network, &world.vehicles, &world.ego, sc.lighting, &palette);
    let redness = |img: &pidrive_sim::render::RgbImage| -> f64 {
        img.data.chunks_exact(3).map(|p| (p[0] as f64 - (p[1] as f64 + p[2] as f64) / 2.0).max(0.0)).sum()
    };
    let changed = lit.data.chunks_exact(3).zip(dark.data.chunks_exact(3)).filter(|(a, b)| a != b).count();
    eprintln!("gap {gap:.1} m: {changed} pixels differ, redness {:.0} vs {:.0}", redness(&lit), redness(&dark));
    assert!((10.0..45.0).contains(&gap), "lead {gap:.1} m ahead");
    assert!(changed >= 3, "{changed} pixels differ with the lead {gap:.1} m ahead");
    assert!(redness(&lit) > redness(&dark) + 150.0, "{} vs {}", redness(&lit), redness(&dark));
}

fn episode_cfg(kind: Option<ScenarioKind>, clips: usize, recovery_fraction: f64) -> SynthConfig {
    let mut c = cfg(kind, None);
    c.episode = pidrive_sim::EpisodeConfig { clips_per_episode: clips, recovery_fraction, ..Default::default() };
    c
}

fn ids(n: usize) -> Vec<String> {
    (0..n).map(|i| format!("e-{i}")).collect()
}

#[test]
fn an_episode_is_cut_at_t0s_over_its_whole_timeline_deterministically() {
    let c = episode_cfg(Some(ScenarioKind::JunctionLeft), 8, 0.25);
    let a = pidrive_sim::synthesize_episode(21, &ids(8), "train", &c).unwrap();
    let b = pidrive_sim::synthesize_episode(21, &ids(8), "train", &c).unwrap();
    assert_eq!(a.len(), 8);
    for ((sa, ca), (sb, cb)) in a.iter().zip(&b) {
        assert_eq!(sa, sb);
        assert_eq!(ca, cb);
    }
    let other = pidrive_sim::synthesize_episode(22, &ids(8), "train", &c).unwrap();
    assert_ne!(a[0].0.future, other[0].0.future);
    // Stratified over [1.5, 16.5] s, in order: the first before the junction, the last after it.
    let t0s: Vec<f64> = a.iter().map(|(_, s)| s.t0_s).collect();
    assert!(t0s.windows(2).all(|w| w[0] <= w[1]), "{t0s:?}");
    assert!(t0s[0] < 3.5 && *t0s.last().unwrap() > 10.0, "{t0s:?}");
    let commands: Vec<Command> = a.iter().map(|(s, _)| s.command).collect();
    assert_eq!(commands[0], Command::TurnLeft, "{commands:?}");
    assert_eq!(*commands.last().unwrap(), Command::FollowLane, "{commands:?}");
    for (s, _) in &a {
        assert_eq!((s.history.len(), s.future.len(), s.actions.len()), (16, 64, 64));
        let (_, _, collision) = ttc(&s.future, &s.scene, 1.0);
        assert!(!collision, "{} collides", s.clip_id);
        assert_eq!(dac(&s.future, &s.scene, DacMode::Waypoints), 1.0, "{} leaves the road", s.clip_id);
    }
}

#[test]
fn the_expert_label_of_a_perturbed_state_steers_back_to_the_lane() {
    let c = episode_cfg(None, 6, 1.0);
    let mut checked = 0;
    for seed in 0..12u64 {
        for (s, st) in pidrive_sim::synthesize_episode(300 + seed, &ids(6), "train", &c).unwrap() {
            // Late brakes keep their line.
            if !st.recovery || st.late_brake || st.route_offset_m.abs() < 0.4 || s.command != Command::FollowLane {
                continue;
            }
            // The route in the t0 frame: the ego starts off it and ends the horizon back on it.
            let start = s.scene.route.project(pidrive_core::geometry::Vec2::new(0.0, 0.0)).d_m;
            assert!((start.abs() - st.route_offset_m.abs()).abs() < 0.3, "{start} vs {}", st.route_offset_m);
            // Over the horizon's last 3 s the mean offset is a fraction of the start's (pure
            // pursuit may overshoot a little; the driver's own bias stays).
            let tail = &s.future[34..];
            let back =
                tail.iter().map(|p| s.scene.route.project(p.position()).d_m.abs()).sum::<f64>() / tail.len() as f64;
            assert!(
                back < 0.5 * start.abs(),
                "{}: off by {start:.2} m at t0, {back:.2} m on average after 3.5 s",
                s.clip_id
            );
            checked += 1;
        }
    }
    assert!(checked >= 10, "only {checked} perturbed follow-lane clips");
}

#[test]
fn a_late_brake_finds_the_lead_close_before_braking_and_its_label_brakes() {
    // A "surprise": the ego is moving and not yet braking at t0 while its label brakes harder
    // than 1 m/s² over the next 2 s: the state a policy that brakes late drives into.
    let surprise = |s: &pidrive_core::sample::Sample| {
        let brake_2s = s.actions[..20].iter().map(|a| a[0]).sum::<f64>() / 20.0;
        s.v0_mps > 3.0 && s.ego_state.accel_mps2 > -0.3 && brake_2s < -1.0
    };
    let count = |late_brake_fraction: f64| {
        let mut c = episode_cfg(Some(ScenarioKind::StoppedVehicle), 8, 0.25);
        c.episode.recovery.late_brake_fraction = late_brake_fraction;
        let (mut late, mut surprises) = (0, 0);
        for seed in 0..10u64 {
            for (s, st) in pidrive_sim::synthesize_episode(500 + seed, &ids(8), "train", &c).unwrap() {
                let (_, _, collision) = ttc(&s.future, &s.scene, 1.0);
                assert!(!collision, "{} collides", s.clip_id);
                if st.late_brake {
                    assert!(st.recovery && !st.recovery_fallback, "{}", s.clip_id);
                    // A late brake keeps its line: no lateral perturbation.
                    assert!(st.route_offset_m.abs() < 0.6, "{}: {:.2} m off the route", s.clip_id, st.route_offset_m);
                    late += 1;
                }
                surprises += surprise(&s) as usize;
            }
        }
        (late, surprises)
    };
    let (late, with) = count(1.0);
    let (none, without) = count(0.0);
    eprintln!("{late} late brakes; surprises: {with} with them, {without} without (of 80 clips)");
    assert_eq!(none, 0);
    assert!(late >= 20, "only {late} late-brake clips in 10 stopped-vehicle episodes");
    assert!(with >= 15 && with >= 3 * without.max(1), "surprises: {with} with late brakes, {without} without");
}

#[test]
fn a_configuration_without_the_late_brake_key_reads_as_none() {
    // Manifests written before late brakes existed describe data that had none.
    let mut json = serde_json::to_value(pidrive_sim::RecoveryConfig::default()).unwrap();
    json.as_object_mut().unwrap().remove("late_brake_fraction");
    let old: pidrive_sim::RecoveryConfig = serde_json::from_value(json).unwrap();
    assert_eq!(old.late_brake_fraction, 0.0);
    let mut c = episode_cfg(Some(ScenarioKind::LeadBrakes), 6, 1.0);
    c.episode.recovery = old;
    let clips = pidrive_sim::synthesize_episode(77, &ids(6), "train", &c).unwrap();
    assert!(clips.iter().any(|(_, st)| st.recovery));
    assert!(clips.iter().all(|(_, st)| !st.late_brake));
}

#[test]
fn a_lane_change_is_commanded_when_it_begins() {
    // Nothing in view marks where the route changes lanes, so the command's onset must: in every
    // clip commanding the change before it is half done, the expert has moved over by 3.5 s.
    let mut checked = 0;
    for (kind, side) in [(ScenarioKind::LaneChangeLeft, 1.0), (ScenarioKind::LaneChangeRight, -1.0)] {
        let c = episode_cfg(Some(kind), 8, 0.0);
        for seed in 0..8u64 {
            for (s, _) in pidrive_sim::synthesize_episode(700 + seed, &ids(8), "train", &c).unwrap() {
                if !matches!(s.command, Command::ChangeLaneLeft | Command::ChangeLaneRight) {
                    continue;
                }
                let lane = s.scene.lane_reference.as_ref().expect("a lane reference");
                let d = |p: pidrive_core::geometry::Vec2| side * lane.project(p).d_m;
                let now = d(pidrive_core::geometry::Vec2::new(0.0, 0.0));
                if now > 1.5 {
                    continue;
                }
                let later = d(s.future[34].position());
                assert!(later - now > 0.75, "{}: {now:.2} → {later:.2} m toward the target lane in 3.5 s", s.clip_id);
                checked += 1;
            }
        }
    }
    assert!(checked >= 10, "only {checked} commanded clips");
}

#[test]
fn the_earlier_frame_is_the_camera_a_second_before_t0_and_changes_nothing_else() {
    let one = episode_cfg(Some(ScenarioKind::StoppedVehicle), 30, 0.0);
    let two = SynthConfig { prev_frame: true, ..one.clone() };
    let mut pairs = 0;
    for seed in 0..2u64 {
        let a = pidrive_sim::synthesize_episode(700 + seed, &ids(30), "train", &two).unwrap();
        assert_eq!(a, pidrive_sim::synthesize_episode(700 + seed, &ids(30), "train", &two).unwrap());
        let b = pidrive_sim::synthesize_episode(700 + seed, &ids(30), "train", &one).unwrap();
        for ((sa, _), (sb, _)) in a.iter().zip(&b) {
            assert!(sb.prev_image_png.is_empty(), "one frame unless asked for");
            assert!(sa.prev_image_png.starts_with(b"\x89PNG") && sa.prev_image_png != sa.image_png);
            assert_eq!(pidrive_core::sample::Sample { prev_image_png: Vec::new(), ..sa.clone() }, *sb);
        }
        // Where two clips of the episode lie 1 s apart, the later one's earlier frame is the
        // camera frame of the first.
        for (i, (_, si)) in a.iter().enumerate() {
            for (sj, stj) in &a[i + 1..] {
                if ((stj.t0_s - si.t0_s) - 1.0).abs() < 1e-9 {
                    assert_eq!(sj.prev_image_png, a[i].0.image_png, "{}", sj.clip_id);
                    pairs += 1;
                }
            }
        }
    }
    assert!(pairs >= 3, "only {pairs} clip pairs 1 s apart");
    // The recovery clips' branches and the one-clip path render it too.
    let recovery = SynthConfig { prev_frame: true, ..episode_cfg(None, 6, 1.0) };
    for (s, _) in pidrive_sim::synthesize_episode(9, &ids(6), "train", &recovery).unwrap() {
        assert!(s.prev_image_png.starts_with(b"\x89PNG"), "{}", s.clip_id);
    }
    let (s, _) = synthesize(3, "c", "train", &SynthConfig { prev_frame: true, ..cfg(None, None) }).unwrap();
    assert!(s.prev_image_png.starts_with(b"\x89PNG") && s.prev_image_png != s.image_png);
}
