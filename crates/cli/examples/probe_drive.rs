//! How a policy drives in closed loop beside the expert: drives it on the validation routes of
//! some kinds (`lead`: braking and stopped leads, the default; `lane`: lane changes; `turn`:
//! junction turns; `bend`; `all`) and prints, every 0.5 s, the gap to the leader, the ego's
//! speed and offset from the route, the command, and the mean acceleration and curvature of the
//! policy's chunk over its first second beside those of the expert's label of the same state
//! (`pidrive_sim::episode::label_state`). Tells a policy that does not see the lead (or the
//! manoeuvre) from one that sees it and does not act on it.
//!
//!     cargo run --release -p pidrive --example probe_drive -- CHECKPOINT [ROUTES] [SPLIT] [KINDS]
//!     cargo run --release -p pidrive --example probe_drive -- CHECKPOINT clips DATA [SPLIT]
//!     cargo run --release -p pidrive --example probe_drive -- CHECKPOINT commands DATA [SPLIT]
//!     cargo run --release -p pidrive --example probe_drive -- CHECKPOINT accel DATA [SPLIT]
//!
//! Every form samples deterministically, as the benchmark drives; `PROBE_NOISE_SCALE=1` samples
//! at that noise scale instead (one fixed noise stream), which shows whether the policy's
//! distribution holds a mode its deterministic sample hides.
//!
//! The fourth form asks whether the policy brakes from the camera or from its own measured
//! deceleration (the copycat shortcut, DESIGN.md §4): on the clips whose ego is already braking
//! harder than 1 m/s² at t0, it prints the label's mean acceleration over 2 s beside the
//! policy's with the true state and with the state's acceleration set to 0 (same frame).
//!
//! The third form takes the data set's lane-change clips and prints how far the policy's plan
//! has moved across the lane reference by 4 s under each command (same frame and state), beside
//! the label's: whether the command moves the plan at all.
//!
//! The second form reads the data set's braking "surprises" (the ego moving and not yet braking
//! at t0, its label braking harder than 1 m/s² over 2 s: what late brakes add) and prints the
//! label's mean acceleration over 2 s beside the policy's with its own camera and with a black
//! frame; then the look-alikes: clips at 6–14 m/s, not braking, with a lead 12–30 m ahead, their
//! labels grouped by whether that lead stands or drives (what one frame cannot tell apart).

use pidrive_eval::closed_loop::{DriveConfig, Driver, RouteSplit, benchmark_routes, drive_recorded};
use pidrive_model::policy::Policy;
use pidrive_sim::scenario::ScenarioKind;
use std::collections::BTreeMap;

const USAGE: &str = "usage: probe_drive CHECKPOINT [ROUTES] [SPLIT] [lead|lane|turn|bend|all] | CHECKPOINT \
                     (clips|commands|accel) DATA [SPLIT]";

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(args.len() >= 2, "{USAGE}");
    match args.get(2).map(String::as_str) {
        Some("clips") | Some("commands") | Some("accel") => {
            anyhow::ensure!(args.len() >= 4, "{USAGE}");
            let split = args.get(4).map_or("train", String::as_str);
            return match args[2].as_str() {
                "clips" => clips(&args[1], &args[3], split),
                "commands" => commands(&args[1], &args[3], split),
                _ => accel(&args[1], &args[3], split),
            };
        }
        _ => {}
    }
    let routes_n: usize = args.get(2).map_or(Ok(54), |s| s.parse())?;
    let split: RouteSplit = args.get(3).map_or("val", String::as_str).parse().map_err(anyhow::Error::msg)?;
    let kinds = kinds(args.get(4).map_or("lead", String::as_str))?;
    drive(&args[1], routes_n, split, &kinds)
}

/// The checkpoint's policy, sampling deterministically (noise scale 0, as the benchmark drives),
/// or at the noise scale `PROBE_NOISE_SCALE` gives (whether the policy's distribution holds a
/// mode its deterministic sample does not show).
fn deterministic_policy(checkpoint: &str, device: &burn::prelude::Device) -> anyhow::Result<Policy> {
    let mut policy = pidrive_model::policy::load_policy(std::path::Path::new(checkpoint), device)?;
    policy.noise_scale = match std::env::var("PROBE_NOISE_SCALE") {
        Ok(v) => v.parse().map_err(|e| anyhow::anyhow!("PROBE_NOISE_SCALE={v}: {e}"))?,
        Err(_) => 0.0,
    };
    Ok(policy)
}

/// A sample's camera frame at the model's `size`.
fn frame(s: &pidrive_core::sample::Sample, size: usize) -> anyhow::Result<Vec<u8>> {
    Ok(pidrive_model::policy::sample_frames(s, size)?.0)
}

/// The policy's chunk for each input at its noise scale (deterministic at 0), in physical units.
fn plan(
    policy: &Policy,
    inputs: &[pidrive_model::policy::PolicyInput],
    device: &burn::prelude::Device,
) -> anyhow::Result<Vec<Vec<[f64; 2]>>> {
    let obs = pidrive_model::policy::observation(inputs, &policy.model, &policy.norm, device)?;
    let cfg = &policy.model.cfg;
    // ε ~ N(0, I) as training draws it (the policy scales it by its noise scale, so at 0 the
    // draw is irrelevant); one fixed stream, so every run probes alike.
    let draws = pidrive_train::rollout::FlowDraws::sample(
        inputs.len(),
        1,
        cfg.action_horizon * cfg.action_dim,
        (1.0, 1.0),
        &mut pidrive_train::data::step_rng(0x5EED, 0, 0),
    )?;
    policy.sample(&obs, draws.noise, device)
}

/// The kinds a name stands for.
fn kinds(name: &str) -> anyhow::Result<Vec<ScenarioKind>> {
    use ScenarioKind::*;
    Ok(match name {
        "lead" => vec![LeadBrakes, StoppedVehicle],
        "lane" => vec![LaneChangeLeft, LaneChangeRight],
        "turn" => vec![JunctionLeft, JunctionRight],
        "bend" => vec![Bend],
        "all" => ScenarioKind::ALL.to_vec(),
        _ => anyhow::bail!("{USAGE}"),
    })
}

/// Mean (acceleration, curvature) over a chunk's first second.
fn first_second(chunk: &[[f64; 2]]) -> [f64; 2] {
    prefix_mean(chunk, 10)
}

/// Mean (acceleration, curvature) over a chunk's first `steps` steps.
fn prefix_mean(chunk: &[[f64; 2]], steps: usize) -> [f64; 2] {
    let n = steps as f64;
    [0, 1].map(|c| chunk[..steps].iter().map(|a| a[c]).sum::<f64>() / n)
}

/// What the probe records of one visited state.
struct Seen {
    gap_m: f64,
    speed_mps: f64,
    route_offset_m: f64,
    expert: [f64; 2],
}

fn drive(checkpoint: &str, routes_n: usize, split: RouteSplit, kinds: &[ScenarioKind]) -> anyhow::Result<()> {
    let device = burn::prelude::Device::flex();
    let policy = deterministic_policy(checkpoint, &device)?;
    let cfg = DriveConfig { routes: routes_n, split, duration_s: 10.0, ..Default::default() };
    let routes: Vec<_> = benchmark_routes(&cfg).into_iter().filter(|r| kinds.contains(&r.kind)).collect();
    let synth = pidrive_train::dagger::label_config(&policy.model.cfg);
    // PROBE_LABEL_COLLISIONS=1: the expert's labels run through collisions (DAgger's `label_collisions`).
    let on_collision = if std::env::var("PROBE_LABEL_COLLISIONS").is_ok_and(|v| v == "1") {
        pidrive_sim::episode::OnCollision::BrakeThrough
    } else {
        pidrive_sim::episode::OnCollision::Drop
    };
    let mut seen: BTreeMap<(usize, usize), Seen> = BTreeMap::new();
    let mut observe = |v: pidrive_eval::closed_loop::Visit| -> anyhow::Result<()> {
        if !v.tick.is_multiple_of(5) || v.poses.len() < 16 {
            return Ok(());
        }
        let label = pidrive_train::dagger::label_visit(&v, "probe", &synth, on_collision)?;
        let pos = routes.iter().position(|r| r.index == v.route.index).unwrap();
        let row = Seen {
            gap_m: v.world.ego_leader(1.7).map_or(f64::INFINITY, |(g, _)| g),
            speed_mps: v.world.ego.speed_mps,
            route_offset_m: v.world.ego_on_route().d_m,
            expert: label.map_or([f64::NAN; 2], |l| first_second(&l.sample.actions)),
        };
        seen.insert((pos, v.tick), row);
        Ok(())
    };
    let mut chosen: BTreeMap<(usize, usize), ([f64; 2], String)> = BTreeMap::new();
    let mut decide = |d: pidrive_eval::closed_loop::Decision| -> anyhow::Result<()> {
        chosen.insert((d.route_pos, d.tick), (first_second(d.chunk), d.command.as_str().to_string()));
        Ok(())
    };
    let (results, _) = drive_recorded(&Driver::Policy(&policy), &routes, &cfg, &device, &mut observe, &mut decide)?;
    println!("route\tkind\ttick\tgap_m\tv_mps\td_route_m\tcommand\ta_policy\ta_expert\tk_policy\tk_expert");
    for ((pos, tick), s) in &seen {
        let (p, command) = chosen.get(&(*pos, *tick)).cloned().unwrap_or(([f64::NAN; 2], "-".into()));
        println!(
            "{}\t{:?}\t{tick}\t{:.1}\t{:.2}\t{:+.2}\t{command}\t{:+.2}\t{:+.2}\t{:+.4}\t{:+.4}",
            routes[*pos].index,
            routes[*pos].kind,
            s.gap_m,
            s.speed_mps,
            s.route_offset_m,
            p[0],
            s.expert[0],
            p[1],
            s.expert[1]
        );
    }
    for (r, res) in routes.iter().zip(&results) {
        println!(
            "# route {} {:?}: score {:.3}, collision {}, route deviation {}, completion {:.2}",
            r.index, r.kind, res.driving_score, res.collision_vehicle, res.route_deviation, res.route_completion
        );
    }
    Ok(())
}

/// Mean acceleration over the first 2 s of a chunk.
fn brake_2s(chunk: &[[f64; 2]]) -> f64 {
    prefix_mean(chunk, 20)[0]
}

fn clips(checkpoint: &str, data: &str, split: &str) -> anyhow::Result<()> {
    let reader = pidrive_data::SplitReader::open(std::path::Path::new(data), split)?;
    let rows = brake_rows(
        checkpoint,
        &reader,
        "policy\tpolicy_black",
        |s| s.v0_mps > 3.0 && s.ego_state.accel_mps2 > -0.3 && brake_2s(&s.actions) < -1.0,
        |s, rgb| {
            let black = vec![0u8; rgb.len()];
            [(rgb, s.ego_state), (black, s.ego_state)]
        },
    )?;
    look_alikes(&reader)?;
    let n = rows.len().max(1) as f64;
    let mean = |k: usize| rows.iter().fold(0.0, |acc, r| acc + r[k]) / n;
    let off = |k: usize| rows.iter().fold(0.0, |acc, r| acc + (r[k] - r[0]).abs()) / n;
    println!(
        "# {} surprises in {split}: mean label {:+.2}, policy {:+.2}, policy with a black frame {:+.2} m/s²",
        rows.len(),
        mean(0),
        mean(1),
        mean(2)
    );
    println!("# mean |policy − label|: own camera {:.2}, black frame {:.2} m/s²", off(1), off(2));
    Ok(())
}

/// For every clip `keep` accepts, the label's mean acceleration over 2 s and the policy's on the
/// two `variants` of its input (frame, state) made from the clip and its frame; each printed as
/// a row (`columns` names the two policy columns), all returned.
fn brake_rows(
    checkpoint: &str,
    reader: &pidrive_data::SplitReader,
    columns: &str,
    keep: impl Fn(&pidrive_core::sample::Sample) -> bool,
    variants: impl Fn(&pidrive_core::sample::Sample, Vec<u8>) -> [(Vec<u8>, pidrive_core::scene::EgoState); 2],
) -> anyhow::Result<Vec<[f64; 3]>> {
    use pidrive_model::policy::PolicyInput;
    let device = burn::prelude::Device::flex();
    let policy = deterministic_policy(checkpoint, &device)?;
    let size = policy.model.cfg.vision.image_size;
    let mut rows = Vec::new();
    println!("clip\tv_mps\ta_t0\tlabel\t{columns}");
    for sample in reader.iter() {
        let s = sample?;
        if !keep(&s) {
            continue;
        }
        let (now, prev) = pidrive_model::policy::sample_frames(&s, size)?;
        let pair = variants(&s, now.clone());
        // A variant with the clip's own frame sees its earlier frame too; a blacked-out one a
        // black earlier frame.
        let earlier: Vec<Option<Vec<u8>>> = pair
            .iter()
            .map(|(rgb, _)| if *rgb == now { prev.clone() } else { prev.as_ref().map(|p| vec![0; p.len()]) })
            .collect();
        let inputs: Vec<PolicyInput> = pair
            .iter()
            .zip(&earlier)
            .map(|((rgb, state), prev)| PolicyInput {
                rgb,
                prev_rgb: prev.as_deref(),
                state: *state,
                command: s.command,
            })
            .collect();
        let chunks = plan(&policy, &inputs, &device)?;
        let row = [brake_2s(&s.actions), brake_2s(&chunks[0]), brake_2s(&chunks[1])];
        println!(
            "{}\t{:.2}\t{:+.2}\t{:+.2}\t{:+.2}\t{:+.2}",
            s.clip_id, s.v0_mps, s.ego_state.accel_mps2, row[0], row[1], row[2]
        );
        rows.push(row);
    }
    Ok(rows)
}

/// The labels of clips one frame cannot tell apart: the ego at 6–14 m/s and not braking, a lead
/// 12–30 m ahead, grouped by the lead's speed (standing: < 0.5 m/s; driving: ≥ 70% of the ego's).
fn look_alikes(reader: &pidrive_data::SplitReader) -> anyhow::Result<()> {
    let mut groups = [(0usize, 0.0f64, 0usize); 2];
    for sample in reader.iter() {
        let s = sample?;
        let Some(labels) = pidrive_train::scene::scene_labels(&s) else { continue };
        let (present, gap) = (labels[5] > 0.5, labels[6] as f64);
        if !(present && (12.0..30.0).contains(&gap) && (6.0..14.0).contains(&s.v0_mps) && s.ego_state.accel_mps2 > -0.3)
        {
            continue;
        }
        // The lead: the agent nearest that gap ahead; its speed over the first 0.1 s.
        let lead = s.scene.agents.iter().min_by(|a, b| {
            let d = |x: &pidrive_core::scene::AgentTrack| (x.pose_at(0.0).position().norm() - gap).abs();
            d(a).total_cmp(&d(b))
        });
        let Some(lead) = lead else { continue };
        let v_lead = (lead.pose_at(0.1).position() - lead.pose_at(0.0).position()).norm() / 0.1;
        let g = if v_lead < 0.5 {
            0
        } else if v_lead >= 0.7 * s.v0_mps {
            1
        } else {
            continue;
        };
        let label = brake_2s(&s.actions);
        groups[g].0 += 1;
        groups[g].1 += label;
        groups[g].2 += (label < -1.0) as usize;
    }
    for (name, (n, sum, braking)) in ["standing", "driving"].iter().zip(groups) {
        println!(
            "# look-alikes, lead {name}: {n} clips, mean label {:+.2} m/s² over 2 s, {braking} braking harder than 1 m/s²",
            sum / n.max(1) as f64
        );
    }
    Ok(())
}

/// The lane-change clips' mean move across the lane reference by 4 s of the policy's plan under
/// each command, the label's beside it (m, left positive; the lane reference is the lane the
/// change leaves, so a road's own curve does not count).
fn commands(checkpoint: &str, data: &str, split: &str) -> anyhow::Result<()> {
    use pidrive_core::scene::Command;
    use pidrive_model::policy::PolicyInput;
    let device = burn::prelude::Device::flex();
    let policy = deterministic_policy(checkpoint, &device)?;
    let size = policy.model.cfg.vision.image_size;
    let reader = pidrive_data::SplitReader::open(std::path::Path::new(data), split)?;
    let commands = [Command::ChangeLaneLeft, Command::FollowLane, Command::ChangeLaneRight];
    // [side][all clips, onsets only][told left, follow, right, label]
    let mut sums = [[[0.0f64; 4]; 2]; 2];
    let mut counts = [[0usize; 2]; 2];
    for sample in reader.iter() {
        let s = sample?;
        let side = match s.command {
            Command::ChangeLaneLeft => 0,
            Command::ChangeLaneRight => 1,
            _ => continue,
        };
        let Some(lane) = s.scene.lane_reference.clone() else { continue };
        // The onset: the ego still on the lane it leaves, heading along it.
        let foot = lane.project(pidrive_core::geometry::Vec2::new(0.0, 0.0));
        let onset = foot.d_m.abs() < 0.3 && pidrive_core::geometry::wrap_angle(foot.heading).abs() < 0.02;
        // How far a path has moved across the lane by 4 s.
        let across = |p: pidrive_core::geometry::Vec2| lane.project(p).d_m - foot.d_m;
        let rgb = frame(&s, size)?;
        let inputs: Vec<PolicyInput> = commands
            .iter()
            .map(|&command| PolicyInput { rgb: &rgb, prev_rgb: None, state: s.ego_state, command })
            .collect();
        for (k, chunk) in plan(&policy, &inputs, &device)?.iter().enumerate() {
            let path = pidrive_core::kinematics::action_to_traj(chunk, s.v0_mps, pidrive_core::kinematics::DT_S);
            let moved = across(path[39].position());
            sums[side][0][k] += moved;
            if onset {
                sums[side][1][k] += moved;
            }
        }
        let label = across(s.future[39].position());
        sums[side][0][3] += label;
        counts[side][0] += 1;
        if onset {
            sums[side][1][3] += label;
            counts[side][1] += 1;
        }
    }
    println!("mean move across the lane reference by 4 s (m, left positive), by the clip's own command:");
    for (side, name) in ["change lane left", "change lane right"].iter().enumerate() {
        for (which, what) in ["all", "at the onset"].iter().enumerate() {
            let n = counts[side][which];
            let m = |x: f64| x / n.max(1) as f64;
            let v = sums[side][which];
            println!(
                "  {name}, {what} ({n} clips): policy told left {:+.2}, follow {:+.2}, right {:+.2}; label {:+.2}",
                m(v[0]),
                m(v[1]),
                m(v[2]),
                m(v[3])
            );
        }
    }
    Ok(())
}

/// Clips whose ego brakes harder than 1 m/s² at t0: the label's mean acceleration over 2 s, the
/// policy's with the true state, and with the state's measured acceleration set to 0.
fn accel(checkpoint: &str, data: &str, split: &str) -> anyhow::Result<()> {
    let reader = pidrive_data::SplitReader::open(std::path::Path::new(data), split)?;
    let rows = brake_rows(
        checkpoint,
        &reader,
        "policy\tpolicy_a0",
        |s| s.v0_mps > 3.0 && s.ego_state.accel_mps2 < -1.0,
        |s, rgb| {
            let coasting = pidrive_core::scene::EgoState { accel_mps2: 0.0, ..s.ego_state };
            [(rgb.clone(), s.ego_state), (rgb, coasting)]
        },
    )?;
    let n = rows.len().max(1) as f64;
    let mean = |k: usize| rows.iter().fold(0.0, |acc, r| acc + r[k]) / n;
    println!(
        "# {} braking clips in {split}: mean label {:+.2}, policy {:+.2}, policy with the acceleration set to 0 {:+.2} m/s²",
        rows.len(),
        mean(0),
        mean(1),
        mean(2)
    );
    Ok(())
}
