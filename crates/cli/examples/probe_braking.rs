//! How a policy brakes in closed loop: drives it on the validation routes of the lead kinds
//! (braking and stopped leads) and prints, every 0.5 s, the gap to the leader, the ego's speed,
//! the mean acceleration of the policy's chunk over its first second and that of the expert's
//! label of the same state (`pidrive_sim::episode::label_state`). Tells a policy that does not
//! see the lead from one that sees it and does not act on it.
//!
//!     cargo run --release -p pidrive --example probe_braking -- CHECKPOINT [ROUTES] [SPLIT]

use pidrive_eval::closed_loop::{DriveConfig, Driver, RouteSplit, benchmark_routes, drive_recorded};
use pidrive_sim::scenario::ScenarioKind;
use std::collections::BTreeMap;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(args.len() >= 2, "usage: probe_braking CHECKPOINT [ROUTES] [SPLIT]");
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
        if v.tick % 5 != 0 || v.poses.len() < 16 {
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
