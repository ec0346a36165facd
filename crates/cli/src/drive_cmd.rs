//! `pidrive drive`: closed-loop driving of policies and baselines on the seeded benchmark routes.

use anyhow::{Context, Result};
use clap::Args;
use pidrive_eval::closed_loop::{
    ClosedLoopSummary, DriveConfig, Driver, RouteResult, RouteSplit, benchmark_routes, drive, markdown,
    markdown_by_kind,
};
use pidrive_eval::stats::{PairedDifference, RESAMPLES, paired_difference};
use pidrive_model::policy::load_policy;
use std::collections::BTreeMap;
use std::path::PathBuf;

#[derive(Args, Clone)]
pub struct DriveArgs {
    /// `NAME=CHECKPOINT` (a checkpoint or run directory), repeatable.
    #[arg(long = "model")]
    pub models: Vec<String>,
    /// Benchmark routes (kinds cycle: junction left/right, lane changes, braking and stopped
    /// leads, bend, junction straight, cruise; night on odd routes).
    #[arg(long, default_value_t = 18)]
    pub routes: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Whose route seeds: `val` (development; the default), `test` (final reports only) or
    /// `train` (closed-loop training); the three never share a route.
    #[arg(long, default_value = "val")]
    pub split: RouteSplit,
    /// Replanning rate, Hz (the ego executes 10/rate steps of each chunk).
    #[arg(long, default_value_t = 10.0)]
    pub rate: f64,
    /// The expert's drive after take-over that sets each route's goal, seconds.
    #[arg(long, default_value_t = 12.0)]
    pub duration: f64,
    /// Animated GIFs of the first N routes per driver (camera beside top-down).
    #[arg(long, default_value_t = 2)]
    pub animate: usize,
    #[arg(long)]
    pub out: PathBuf,
    /// Also drive every model with its camera blanked (`NAME (blank camera)`, as `pidrive eval
    /// --blank-camera`).
    #[arg(long)]
    pub blank_camera: bool,
    /// Also drive this model with its camera blanked (repeatable; `--blank-camera` does it for
    /// every model).
    #[arg(long = "blank-camera-model")]
    pub blank_camera_models: Vec<String>,
    /// `NAME=N`: model NAME (or `NAME (blank camera)`) drives only the first N routes (a subset,
    /// to save time; its paired difference to BC is over those routes). Repeatable.
    #[arg(long = "model-routes")]
    pub model_routes: Vec<String>,
    /// Sampling temperature of every policy (as `pidrive eval --noise-scale`).
    #[arg(long, default_value_t = 1.0)]
    pub noise_scale: f32,
    /// Where the model runs: cpu, cuda or cuda:N (CUDA needs a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    pub device: pidrive_model::DeviceSpec,
}

/// `report.json` of a closed-loop run.
#[derive(serde::Serialize)]
pub struct DriveReport {
    pub config: DriveConfig,
    pub routes: Vec<serde_json::Value>,
    pub closed_loop: BTreeMap<String, ClosedLoopSummary>,
    /// The policies' sampling temperature (`--noise-scale`).
    pub noise_scale: f32,
    /// Every driver's strict score minus `bc`'s on the same routes, with its 95% bootstrap
    /// interval (when a model is named `bc`).
    pub paired_vs_bc: BTreeMap<String, PairedDifference>,
    /// The CPU and vector ISA the run was measured on.
    pub machine: String,
}

pub fn run(args: &DriveArgs) -> Result<DriveReport> {
    use pidrive_core::range::{Range, check_count};
    check_count("--routes", args.routes, 1, 100_000)
        .and_then(|_| Range { lo: 0.0, lo_open: true, hi: 10.0, hi_open: false }.check("--rate", args.rate))
        .and_then(|_| Range { lo: 0.0, lo_open: true, hi: 600.0, hi_open: false }.check("--duration", args.duration))
        .map_err(anyhow::Error::msg)?;
    std::fs::create_dir_all(&args.out)?;
    let cfg = DriveConfig {
        routes: args.routes,
        seed: args.seed,
        split: args.split,
        rate_hz: args.rate,
        duration_s: args.duration,
        time_factor: 1.5,
        record_routes: args.animate,
        ..DriveConfig::default()
    };
    let device = args.device.device().map_err(anyhow::Error::msg)?;
    let routes = benchmark_routes(&cfg);
    let mut rows: Vec<(String, ClosedLoopSummary)> = Vec::new();
    let mut per_route: Vec<(String, Vec<RouteResult>)> = Vec::new();
    let mut policies = Vec::new();
    for spec in &args.models {
        let (name, path) =
            spec.split_once('=').with_context(|| format!("--model {spec:?}: expected NAME=CHECKPOINT"))?;
        let mut policy = load_policy(std::path::Path::new(path), &device)?;
        policy.noise_scale = crate::eval_cmd::noise_scale(args.noise_scale)?;
        policies.push((name.to_string(), policy));
    }
    let mut drivers: Vec<(String, Driver)> =
        vec![("expert".into(), Driver::Expert), ("constant_velocity".into(), Driver::ConstantVelocity)];
    for (n, p) in &policies {
        drivers.push((n.clone(), Driver::Policy(p)));
        if args.blank_camera || args.blank_camera_models.contains(n) {
            drivers.push((format!("{n} (blank camera)"), Driver::Blind(p)));
        }
    }
    let subsets = route_subsets(&args.model_routes)?;
    if let Some(name) = subsets.keys().find(|n| !drivers.iter().any(|(d, _)| d == *n)) {
        anyhow::bail!(
            "--model-routes {name:?}: no such driver (drivers: {})",
            drivers.iter().map(|(d, _)| d.as_str()).collect::<Vec<_>>().join(", ")
        );
    }
    for (name, driver) in &drivers {
        let base = name.trim_end_matches(" (blank camera)");
        let n = subsets.get(name).or_else(|| subsets.get(base)).map_or(routes.len(), |&n| n.min(routes.len()));
        eprintln!("driving {name} on {n} routes");
        let (results, summary) = drive(driver, &routes[..n], &cfg, &device)?;
        for r in results.iter().filter(|r| !r.frames.is_empty()) {
            write_animation(name, r, &routes[r.route], &args.out)?;
        }
        rows.push((name.clone(), summary));
        per_route.push((name.clone(), results));
    }
    std::fs::write(args.out.join("per_route.csv"), per_route_csv(&per_route))?;
    let report = DriveReport {
        config: cfg.clone(),
        routes: routes
            .iter()
            .map(|r| {
                serde_json::json!({"route": r.index, "kind": r.kind.as_str(), "night": r.night, "seed": r.seed,
                    "goal_m": r.goal_m - r.start_m, "expert_redraws": r.redraws, "expert_stopped": r.expert_stopped})
            })
            .collect(),
        closed_loop: rows.iter().cloned().collect(),
        noise_scale: args.noise_scale,
        paired_vs_bc: paired_vs_bc(&per_route),
        machine: pidrive_eval::machine(),
    };
    std::fs::write(args.out.join("report.json"), serde_json::to_string_pretty(&report)?)?;
    std::fs::write(args.out.join("REPORT.md"), report_markdown(&cfg, args.noise_scale, &rows, &per_route, &report))?;
    Ok(report)
}

/// The drive's `REPORT.md`: what was driven and how it is scored, the summary table, the paired
/// differences to BC and the per-kind table.
fn report_markdown(
    cfg: &DriveConfig,
    noise_scale: f32,
    rows: &[(String, ClosedLoopSummary)],
    per_route: &[(String, Vec<RouteResult>)],
    report: &DriveReport,
) -> String {
    let mut md = format!(
        "Closed-loop driving on {} synthetic **{}** routes (seed {}), replanning at {} Hz, goal = the expert's \
         progress in {} s after take-over (less {} m where it ended standing), budget {:.0} s. Driving score \
         (strict, the headline) = 0 after an at-fault collision or leaving the road, else route completion × \
         timeout 0.7 × (1 − time on an oncoming lane); DS (Bench2Drive) = route completion × vehicle collision \
         0.6 × static 0.65 × off-road 0.65 × timeout 0.7. Leaving the route corridor ({} m for {:.1} s) ends a \
         route (route deviation). 95% intervals: bootstrap over routes ({} resamples). Policies sample at noise \
         scale {}. Machine: {}.\n\n",
        cfg.routes,
        cfg.split.as_str(),
        cfg.seed,
        cfg.rate_hz,
        cfg.duration_s,
        pidrive_eval::closed_loop::STOP_TOLERANCE_M,
        cfg.duration_s * cfg.time_factor,
        pidrive_eval::closed_loop::DEVIATION_M,
        pidrive_eval::closed_loop::DEVIATION_STEPS as f64 * pidrive_core::kinematics::DT_S,
        RESAMPLES,
        noise_scale,
        report.machine
    );
    md.push_str(&markdown(rows));
    if !report.paired_vs_bc.is_empty() {
        md.push_str("\n**Paired difference to BC** (strict driving score, same routes; 95% bootstrap interval)\n\n");
        md.push_str("| driver | routes | mean difference | 95% CI |\n|---|---:|---:|---|\n");
        for (name, d) in &report.paired_vs_bc {
            md.push_str(&format!(
                "| {name} | {} | {:+.3} | [{:+.3}, {:+.3}] |\n",
                d.routes, d.mean, d.ci95[0], d.ci95[1]
            ));
        }
    }
    md.push_str(
        "\n**By scenario kind**: strict score · route completion · routes with an at-fault collision (C), \
         off-road (O), a route deviation (D), a timeout (T), a wrong-lane entry (W)\n\n",
    );
    md.push_str(&markdown_by_kind(per_route));
    md
}

/// `--model-routes NAME=N` as a map.
fn route_subsets(specs: &[String]) -> Result<BTreeMap<String, usize>> {
    specs
        .iter()
        .map(|spec| {
            let (name, n) =
                spec.rsplit_once('=').with_context(|| format!("--model-routes {spec:?}: expected NAME=N"))?;
            let n: usize = n.parse().with_context(|| format!("--model-routes {spec:?}: N must be a count"))?;
            anyhow::ensure!(n > 0, "--model-routes {spec:?}: N must be positive");
            Ok((name.to_string(), n))
        })
        .collect()
}

/// Every driver's strict score minus `bc`'s, route by route (over the driver's routes when it
/// drove a subset), with its bootstrap interval.
fn paired_vs_bc(per_route: &[(String, Vec<RouteResult>)]) -> BTreeMap<String, PairedDifference> {
    let Some((_, bc)) = per_route.iter().find(|(n, _)| n == "bc") else { return BTreeMap::new() };
    let bc_scores: Vec<f64> = bc.iter().map(|r| r.driving_score).collect();
    per_route
        .iter()
        .filter(|(n, _)| n != "bc")
        .map(|(n, results)| {
            let scores: Vec<f64> = results.iter().map(|r| r.driving_score).collect();
            let common = scores.len().min(bc_scores.len());
            (n.clone(), paired_difference(&scores[..common], &bc_scores[..common], RESAMPLES, 0))
        })
        .collect()
}

/// `per_route.csv`: a row per driver and route.
fn per_route_csv(per_route: &[(String, Vec<RouteResult>)]) -> String {
    let mut csv = String::from(
        "driver,route,kind,night,route_completion,collision_vehicle,collision_static,off_road,timeout,completed,penalty,driving_score,driven_s,comfort,jerk_rms_mps3,mean_speed_mps,driving_score_b2d,route_deviation,at_fault_collision,wrong_lane_count,wrong_lane_fraction\n",
    );
    for (name, results) in per_route {
        for r in results {
            csv.push_str(&format!(
                "{name},{},{},{},{:.4},{},{},{},{},{},{:.3},{:.4},{:.1},{:.4},{:.4},{:.3},{:.4},{},{},{},{:.4}\n",
                r.route,
                r.kind,
                r.night,
                r.route_completion,
                r.collision_vehicle,
                r.collision_static,
                r.off_road,
                r.timeout,
                r.completed,
                r.penalty,
                r.driving_score,
                r.driven_s,
                r.comfort,
                r.jerk_rms_mps3,
                r.mean_speed_mps,
                r.driving_score_b2d,
                r.route_deviation,
                r.at_fault_collision,
                r.wrong_lane_count,
                r.wrong_lane_fraction
            ));
        }
    }
    csv
}

/// The GIF of a recorded route (camera beside top-down, every second frame).
fn write_animation(
    name: &str,
    r: &RouteResult,
    route: &pidrive_eval::closed_loop::Route,
    out: &std::path::Path,
) -> Result<()> {
    let start = route.scenario.ego.pose.position();
    let roads = route.scenario.network.polygons_near(start, 400.0);
    let frames: Vec<pidrive_viz::AnimFrame> = r
        .frames
        .iter()
        .step_by(2)
        .map(|f| pidrive_viz::AnimFrame {
            camera: (f.camera.width, f.camera.height, f.camera.data.clone()),
            ego: pidrive_core::scene::EgoGeometry::default().footprint(f.ego),
            vehicles: f.vehicles.clone(),
            plan: f.plan.iter().map(|p| p.position()).collect(),
            title: format!(
                "{name} · route {} {} · {} · t {:.1} s · DS {:.2}",
                r.route, r.kind, f.command, f.time_s, r.driving_score
            ),
        })
        .collect();
    // `bc (blank camera)` → `anim_bc_blank_camera_…`.
    let stem: String = name.replace(['(', ')'], "").split_whitespace().collect::<Vec<_>>().join("_");
    let path = out.join(format!("anim_{stem}_route{:02}_{}.gif", r.route, r.kind));
    pidrive_viz::animate(&frames, &roads, &path, 200)?;
    Ok(())
}
