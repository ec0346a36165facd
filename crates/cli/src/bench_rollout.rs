//! `pidrive bench rollout`: closed-loop throughput — N routes driven in lockstep by one policy
//! (one batched model call per replanning), route-steps per second split into rendering, the
//! policy and the world — and DAgger's collection (the same drive under the β-mixture with the
//! expert labelling every `label_every`-th visited state on a copy of the world).

use crate::serve_cmd::ModelSource;
use anyhow::Result;
use clap::Args;
use pidrive_eval::closed_loop::{DriveConfig, DriveTiming, Driver, RouteSplit, Visit, benchmark_routes};
use std::time::Instant;

#[derive(Args, Clone, Debug)]
pub struct RolloutBenchArgs {
    #[command(flatten)]
    pub model: ModelSource,
    /// Lockstep sizes: this many training routes driven at once, one size after the other.
    #[arg(long, value_delimiter = ',', default_value = "1,4,16")]
    pub routes: Vec<usize>,
    /// Replanning rate (Hz), as `pidrive drive --rate`.
    #[arg(long, default_value_t = 10.0)]
    pub rate: f64,
    /// The expert's drive that sets each route's goal (s), as `pidrive drive --duration`.
    #[arg(long, default_value_t = 12.0)]
    pub duration: f64,
    /// DAgger's collection: the expert labels every this-many-th replanning state (0: skip).
    #[arg(long, default_value_t = 2)]
    pub label_every: usize,
}

fn timing_json(t: &DriveTiming) -> serde_json::Value {
    let per_step = |s: f64| s * 1e3 / t.route_steps.max(1) as f64;
    let share = |s: f64| s / t.wall_s.max(1e-12);
    serde_json::json!({
        "route_steps": t.route_steps,
        "replans": t.replans,
        "wall_s": t.wall_s,
        "route_steps_per_s": t.route_steps as f64 / t.wall_s.max(1e-12),
        "render_ms_per_step": per_step(t.render_s),
        "policy_ms_per_step": per_step(t.policy_s),
        "world_ms_per_step": per_step(t.world_s),
        "render_share": share(t.render_s),
        "policy_share": share(t.policy_s),
        "world_share": share(t.world_s),
        "other_share": 1.0 - share(t.render_s + t.policy_s + t.world_s),
    })
}

pub fn run(args: &RolloutBenchArgs) -> Result<()> {
    use pidrive_core::range::{Range, check_all, check_count};
    check_all(&[
        ("--rate", args.rate, Range::open(0.0, 10.0 + 1e-9)),
        ("--duration", args.duration, Range::closed(0.5, 600.0)),
    ])
    .and_then(|_| args.routes.iter().try_for_each(|&n| check_count("--routes", n, 1, 4096)))
    .map_err(anyhow::Error::msg)?;
    let engine = args.model.engine()?;
    let (policy, device) = (&engine.policy, &engine.device);
    let preset = policy.model.cfg.preset_name().unwrap_or("custom");
    for &n in &args.routes {
        let cfg = DriveConfig {
            routes: n,
            split: RouteSplit::Train,
            rate_hz: args.rate,
            duration_s: args.duration,
            ..Default::default()
        };
        let routes = benchmark_routes(&cfg);
        let (_, summary) = pidrive_eval::closed_loop::drive(&Driver::Policy(policy), &routes, &cfg, device)?;
        let mut row = timing_json(&summary.timing);
        row["bench"] = "drive".into();
        row["preset"] = preset.into();
        row["routes"] = n.into();
        row["infer_ms_per_route_replan"] = summary.infer_ms.into();
        println!("{row}");
        if args.label_every > 0 {
            println!("{}", dagger_collection(policy, &routes, &cfg, args.label_every, device, preset)?);
        }
    }
    Ok(())
}

/// DAgger's collection on `routes`: the β = 0.5 mixture drives, the expert labels as DAgger does.
fn dagger_collection(
    policy: &pidrive_model::policy::Policy,
    routes: &[pidrive_eval::closed_loop::Route],
    cfg: &DriveConfig,
    label_every: usize,
    device: &burn::prelude::Device,
    preset: &str,
) -> Result<serde_json::Value> {
    let synth = pidrive_train::dagger::label_config(&policy.model.cfg);
    let (mut label_s, mut labelled, mut visited) = (0.0, 0usize, 0usize);
    let mut observe = |v: Visit| -> Result<()> {
        if !v.tick.is_multiple_of(label_every) {
            return Ok(());
        }
        visited += 1;
        let t = Instant::now();
        let id = format!("bench-route{:03}-t{:03}", v.route.index, v.tick);
        let on_collision = pidrive_sim::episode::OnCollision::Drop;
        let label = pidrive_train::dagger::label_visit(&v, &id, &synth, on_collision)?;
        label_s += t.elapsed().as_secs_f64();
        labelled += label.is_some() as usize;
        Ok(())
    };
    let driver = Driver::Mixed { policy, beta: 0.5, seed: 0 };
    let t = Instant::now();
    let (_, summary) = pidrive_eval::closed_loop::drive_observed(&driver, routes, cfg, device, &mut observe)?;
    let wall_s = t.elapsed().as_secs_f64();
    let mut row = timing_json(&summary.timing);
    row["bench"] = "dagger_collection".into();
    row["preset"] = preset.into();
    row["routes"] = routes.len().into();
    row["wall_s"] = wall_s.into();
    row["visited_states"] = visited.into();
    row["labelled_states"] = labelled.into();
    row["label_ms_per_state"] = (label_s * 1e3 / visited.max(1) as f64).into();
    row["label_share"] = (label_s / wall_s.max(1e-12)).into();
    row["labelled_states_per_s"] = (labelled as f64 / wall_s.max(1e-12)).into();
    Ok(row)
}
