//! How a policy brakes in closed loop: drives it on the validation routes of the lead kinds
//! (braking and stopped leads) and prints, every 0.5 s, the gap to the leader, the ego's speed,
//! the mean acceleration of the policy's chunk over its first second and that of the expert's
//! label of the same state (`pidrive_sim::episode::label_state`). Tells a policy that does not
//! see the lead from one that sees it and does not act on it.
//!
//!     cargo run --release -p pidrive --example probe_braking -- CHECKPOINT [ROUTES] [SPLIT]
//!     cargo run --release -p pidrive --example probe_braking -- CHECKPOINT clips DATA [SPLIT]
//!
//! The second form reads the data set's "surprises" (the ego moving and not yet braking at t0,
//! its label braking harder than 1 m/s² over 2 s: what late brakes add) and prints the label's
//! mean acceleration over 2 s beside the policy's with its own camera and with a black frame;
//! then the look-alikes: clips at 6–14 m/s, not braking, with a lead 12–30 m ahead, their
//! labels grouped by whether that lead stands or drives (what one frame cannot tell apart).

use pidrive_eval::closed_loop::{DriveConfig, Driver, RouteSplit, benchmark_routes, drive_recorded};
use pidrive_sim::scenario::ScenarioKind;
use std::collections::BTreeMap;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(
        args.len() >= 2,
        "usage: probe_braking CHECKPOINT [ROUTES] [SPLIT] | CHECKPOINT clips DATA [SPLIT]"
    );
    if args.get(2).map(String::as_str) == Some("clips") {
        anyhow::ensure!(args.len() >= 4, "usage: probe_braking CHECKPOINT clips DATA [SPLIT]");
        return clips(&args[1], &args[3], args.get(4).map_or("train", String::as_str));
    }
    let routes_n: usize = args.get(2).map_or(Ok(54), |s| s.parse())?;
    let split: RouteSplit = args.get(3).map_or("val", String::as_str).parse().map_err(anyhow::Error::msg)?;
    let device = burn::prelude::Device::flex();
    let mut policy = pidrive_model::policy::load_policy(std::path::Path::new(&args[1]), &device)?;
    policy.noise_scale = 0.0;
    let cfg = DriveConfig { routes: routes_n, split, duration_s: 10.0, ..Default::default() };
    let routes: Vec<_> = benchmark_routes(&cfg)
        .into_iter()
        .filter(|r| matches!(r.kind, ScenarioKind::StoppedVehicle | ScenarioKind::LeadBrakes))
        .collect();
    let synth = pidrive_train::dagger::label_config(policy.model.cfg.vision.image_size);
    // (route, tick) → (gap m, speed m/s, expert's mean acceleration over 1 s).
    let mut seen: BTreeMap<(usize, usize), (f64, f64, f64)> = BTreeMap::new();
    let mut observe = |v: pidrive_eval::closed_loop::Visit| -> anyhow::Result<()> {
        if !v.tick.is_multiple_of(5) || v.poses.len() < 16 {
            return Ok(());
        }
        let gap = v.world.ego_leader(1.7).map_or(f64::INFINITY, |(g, _)| g);
        let label = pidrive_train::dagger::label_visit(&v, "probe", &synth)?;
        let a_exp = label.map_or(f64::NAN, |s| s.actions[..10].iter().map(|a| a[0]).sum::<f64>() / 10.0);
        let pos = routes.iter().position(|r| r.index == v.route.index).unwrap();
        seen.insert((pos, v.tick), (gap, v.world.ego.speed_mps, a_exp));
        Ok(())
    };
    let mut chosen: BTreeMap<(usize, usize), f64> = BTreeMap::new();
    let mut decide = |d: pidrive_eval::closed_loop::Decision| -> anyhow::Result<()> {
        chosen.insert((d.route_pos, d.tick), d.chunk[..10].iter().map(|a| a[0]).sum::<f64>() / 10.0);
        Ok(())
    };
    let (results, _) = drive_recorded(&Driver::Policy(&policy), &routes, &cfg, &device, &mut observe, &mut decide)?;
    println!("route\tkind\ttick\tgap_m\tv_mps\ta_policy\ta_expert");
    for ((pos, tick), (gap, v, a_exp)) in &seen {
        let a_pol = chosen.get(&(*pos, *tick)).copied().unwrap_or(f64::NAN);
        println!("{}\t{:?}\t{tick}\t{gap:.1}\t{v:.2}\t{a_pol:+.2}\t{a_exp:+.2}", routes[*pos].index, routes[*pos].kind);
    }
    for (r, res) in routes.iter().zip(&results) {
        println!(
            "# route {} {:?}: score {:.3}, collision {}",
            r.index, r.kind, res.driving_score, res.collision_vehicle
        );
    }
    Ok(())
}

/// Mean acceleration over the first 2 s of a chunk.
fn brake_2s(chunk: &[[f64; 2]]) -> f64 {
    chunk[..20].iter().map(|a| a[0]).sum::<f64>() / 20.0
}

fn clips(checkpoint: &str, data: &str, split: &str) -> anyhow::Result<()> {
    use pidrive_model::policy::{PolicyInput, decode_png, observation, resize_rgb};
    let device = burn::prelude::Device::flex();
    let mut policy = pidrive_model::policy::load_policy(std::path::Path::new(checkpoint), &device)?;
    policy.noise_scale = 0.0;
    let size = policy.model.cfg.vision.image_size;
    let reader = pidrive_data::SplitReader::open(std::path::Path::new(data), split)?;
    let mut n = 0;
    let (mut sums, mut all) = ([0.0f64; 3], [0.0f64; 3]);
    println!("clip\tv_mps\ta_t0\tlabel\tpolicy\tpolicy_black");
    for sample in reader.iter() {
        let s = sample?;
        let label = brake_2s(&s.actions);
        if !(s.v0_mps > 3.0 && s.ego_state.accel_mps2 > -0.3 && label < -1.0) {
            continue;
        }
        let (w, h, rgb) = decode_png(&s.image_png)?;
        let rgb = resize_rgb(w, h, &rgb, size);
        let black = vec![0u8; rgb.len()];
        let inputs: Vec<PolicyInput> =
            [&rgb, &black].iter().map(|img| PolicyInput { rgb: img, state: s.ego_state, command: s.command }).collect();
        let obs = observation(&inputs, &policy.model, &policy.norm, &device)?;
        let noise = vec![0.0f32; 2 * policy.model.cfg.action_horizon * policy.model.cfg.action_dim];
        let chunks = policy.sample(&obs, noise, &device)?;
        let row = [label, brake_2s(&chunks[0]), brake_2s(&chunks[1])];
        println!(
            "{}\t{:.2}\t{:+.2}\t{:+.2}\t{:+.2}\t{:+.2}",
            s.clip_id, s.v0_mps, s.ego_state.accel_mps2, row[0], row[1], row[2]
        );
        for k in 0..3 {
            sums[k] += row[k];
            all[k] += (row[k] - row[0]).abs();
        }
        n += 1;
    }
    look_alikes(&reader)?;
    let m = |x: f64| x / n.max(1) as f64;
    println!(
        "# {n} surprises in {split}: mean label {:+.2}, policy {:+.2}, policy with a black frame {:+.2} m/s²",
        m(sums[0]),
        m(sums[1]),
        m(sums[2])
    );
    println!("# mean |policy − label|: own camera {:.2}, black frame {:.2} m/s²", m(all[1]), m(all[2]));
    Ok(())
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
