//! `pidrive synth`: the synthetic data set, generated in parallel and written in order, and its
//! statistics (`--stats`).

use anyhow::{Context, Result};
use indicatif::ProgressBar;
use pidrive_core::kinematics::DT_S;
use pidrive_core::metrics::{dynamics, rms};
use pidrive_core::reward::{DacMode, MetaActionThresholds, dac, infer_meta_action, ttc};
use pidrive_core::sample::Sample;
use pidrive_data::{Manifest, SplitWriter};
use pidrive_sim::{ClipStats, SynthConfig, mix_seed, synthesize};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;

/// The seed of clip `index` of `split`.
pub fn clip_seed(seed: u64, split: &str, index: usize) -> u64 {
    let salt = pidrive_core::fnv1a(split.as_bytes());
    mix_seed(mix_seed(seed ^ salt) ^ index as u64)
}

pub fn clip_id(split: &str, index: usize) -> String {
    format!("synth-{split}-{index:06}")
}

/// Generates `count` clips of one split with `threads` workers, in index order. With one clip
/// per episode clip `i` is the scenario of `clip_seed(i)` at `scenario.t0_s` (`synthesize`);
/// with K, clips `eK … eK + K − 1` are cut from the episode of `clip_seed(e)` in t0 order
/// (`synthesize_episode`).
pub fn generate_split(
    split: &str,
    count: usize,
    seed: u64,
    cfg: &SynthConfig,
    threads: usize,
    bar: &ProgressBar,
) -> Result<Vec<(Sample, ClipStats)>> {
    let (threads, per) = (threads.max(1), cfg.episode.clips_per_episode.max(1));
    let episodes = count.div_ceil(per);
    type Clips = Result<Vec<(Sample, ClipStats)>, pidrive_sim::SynthError>;
    let mut slots: Vec<Option<Clips>> = (0..episodes).map(|_| None).collect();
    let chunk_len = episodes.div_ceil(threads).max(1);
    std::thread::scope(|scope| {
        for (c, chunk) in slots.chunks_mut(chunk_len).enumerate() {
            let bar = bar.clone();
            scope.spawn(move || {
                for (k, slot) in chunk.iter_mut().enumerate() {
                    let e = c * chunk_len + k;
                    let ids: Vec<String> = (e * per..((e + 1) * per).min(count)).map(|i| clip_id(split, i)).collect();
                    *slot = Some(episode_clips(clip_seed(seed, split, e), &ids, split, cfg));
                    bar.inc(ids.len() as u64);
                }
            });
        }
    });
    let mut out = Vec::with_capacity(count);
    for slot in slots {
        out.extend(slot.expect("every slot filled")?);
    }
    Ok(out)
}

/// The clips of one episode (one clip: the classic single-t0 clip).
fn episode_clips(
    seed: u64,
    ids: &[String],
    split: &str,
    cfg: &SynthConfig,
) -> Result<Vec<(Sample, ClipStats)>, pidrive_sim::SynthError> {
    if cfg.episode.clips_per_episode <= 1 {
        return ids.iter().map(|id| synthesize(seed, id, split, cfg)).collect();
    }
    pidrive_sim::synthesize_episode(seed, ids, split, cfg)
}

/// Distribution summary of one quantity.
#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    pub count: usize,
    pub mean: f64,
    pub std: f64,
    pub p01: f64,
    pub p50: f64,
    pub p99: f64,
    pub min: f64,
    pub max: f64,
}

impl Summary {
    pub fn of(values: &[f64]) -> Option<Self> {
        if values.is_empty() {
            return None;
        }
        let mut v = values.to_vec();
        v.sort_by(|a, b| a.total_cmp(b));
        let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        let std = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
        Some(Self {
            count: v.len(),
            mean,
            std,
            p01: q(0.01),
            p50: q(0.5),
            p99: q(0.99),
            min: v[0],
            max: v[v.len() - 1],
        })
    }
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct SynthStats {
    pub clips: usize,
    pub night_fraction: f64,
    pub commands: BTreeMap<String, usize>,
    pub scenarios: BTreeMap<String, usize>,
    /// How often the ground truth's own meta-action (relative to the lane reference) equals the
    /// command, per command: turn labels should be executed within the horizon.
    pub command_executed_fraction: BTreeMap<String, f64>,
    pub scenario_redraws: usize,
    pub rejected_collision: usize,
    pub rejected_off_road: usize,
    /// Clips per episode, and the recovery clips (perturbed state at t0), those that fell back
    /// to the nominal state, and the recovery clips' |offset from the route| at t0.
    pub clips_per_episode: usize,
    pub recovery_clips: usize,
    pub recovery_fallbacks: usize,
    /// Recovery clips whose drift was a late brake (the leader unseen until t0).
    pub late_brake_clips: usize,
    pub recovery_offset_m: Option<Summary>,
    /// Where in the episode the clips' t0s lie (s).
    pub t0_s: Option<Summary>,
    /// Re-checked on the stored clips with `core`'s reward geometry: expert futures that overlap
    /// an agent, and that leave the drivable area. Both must be zero.
    pub stored_collisions: usize,
    pub stored_off_road: usize,
    pub turn_radius_m: Option<Summary>,
    pub bend_radius_m: Option<Summary>,
    pub speed_mps: Option<Summary>,
    pub accel_mps2: Option<Summary>,
    pub curvature_per_m: Option<Summary>,
    pub lon_jerk_rms_mps3: Option<Summary>,
    pub fit_round_trip_ade_m: Option<Summary>,
}

pub fn stats(clips: &[(Sample, ClipStats)]) -> SynthStats {
    let mut s = SynthStats { clips: clips.len(), ..Default::default() };
    let (mut speed, mut accel, mut kappa, mut jerk) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut fit, mut turn_r, mut bend_r) = (Vec::new(), Vec::new(), Vec::new());
    let (mut t0s, mut offsets) = (Vec::new(), Vec::new());
    let mut executed: BTreeMap<String, (usize, usize)> = BTreeMap::new();
    let mut nights = 0;
    for (sample, cs) in clips {
        *s.commands.entry(cs.command.clone()).or_default() += 1;
        *s.scenarios.entry(cs.scenario.clone()).or_default() += 1;
        nights += sample.is_night as usize;
        s.scenario_redraws += (cs.attempts - 1) as usize;
        s.rejected_collision += cs.rejected_collision as usize;
        s.rejected_off_road += cs.rejected_off_road as usize;
        t0s.push(cs.t0_s);
        if cs.recovery {
            s.recovery_clips += 1;
            offsets.push(cs.route_offset_m.abs());
        }
        s.recovery_fallbacks += cs.recovery_fallback as usize;
        s.late_brake_clips += cs.late_brake as usize;
        if cs.min_route_radius_m.is_finite() {
            if cs.scenario.starts_with("junction") {
                turn_r.push(cs.min_route_radius_m);
            } else if cs.scenario == "bend" {
                bend_r.push(cs.min_route_radius_m);
            }
        }
        s.stored_collisions += ttc(&sample.future, &sample.scene, 1.0).2 as usize;
        s.stored_off_road += (dac(&sample.future, &sample.scene, DacMode::Waypoints) < 1.0) as usize;
        let d = dynamics(&sample.future, DT_S);
        speed.extend_from_slice(&d.lon_speed_mps);
        accel.extend(sample.actions.iter().map(|a| a[0]));
        kappa.extend(sample.actions.iter().map(|a| a[1]));
        jerk.push(rms(&d.lon_jerk_mps3));
        fit.push(cs.fit_ade_m);
        let meta =
            infer_meta_action(&sample.future, sample.scene.lane_reference.as_ref(), &MetaActionThresholds::default());
        let e = executed.entry(cs.command.clone()).or_default();
        e.0 += (meta == sample.command) as usize;
        e.1 += 1;
    }
    s.night_fraction = nights as f64 / clips.len().max(1) as f64;
    s.command_executed_fraction = executed.into_iter().map(|(k, (a, n))| (k, a as f64 / n as f64)).collect();
    s.turn_radius_m = Summary::of(&turn_r);
    s.bend_radius_m = Summary::of(&bend_r);
    s.speed_mps = Summary::of(&speed);
    s.accel_mps2 = Summary::of(&accel);
    s.curvature_per_m = Summary::of(&kappa);
    s.lon_jerk_rms_mps3 = Summary::of(&jerk);
    s.fit_round_trip_ade_m = Summary::of(&fit);
    s.t0_s = Summary::of(&t0s);
    s.recovery_offset_m = Summary::of(&offsets);
    s
}

pub fn print_stats(s: &SynthStats) {
    println!("\n## Synthetic data statistics ({} clips)\n", s.clips);
    println!(
        "night fraction {:.2}; scenario redraws {} (expert collided {}, left the road {}); \
         stored clips re-checked: {} collisions, {} off-road",
        s.night_fraction,
        s.scenario_redraws,
        s.rejected_collision,
        s.rejected_off_road,
        s.stored_collisions,
        s.stored_off_road
    );
    println!(
        "{} clips per episode; {} recovery clips ({} of them late brakes; {} fell back to the nominal state)",
        s.clips_per_episode, s.recovery_clips, s.late_brake_clips, s.recovery_fallbacks
    );
    println!("\n| command | clips | share | GT executes it |\n|---|---:|---:|---:|");
    for (c, n) in &s.commands {
        println!(
            "| {c} | {n} | {:.1}% | {:.1}% |",
            100.0 * *n as f64 / s.clips as f64,
            100.0 * s.command_executed_fraction.get(c).copied().unwrap_or(0.0)
        );
    }
    println!("\n| scenario | clips |\n|---|---:|");
    for (c, n) in &s.scenarios {
        println!("| {c} | {n} |");
    }
    println!("\n| quantity | mean | std | p01 | p50 | p99 |\n|---|---:|---:|---:|---:|---:|");
    let rows = [
        ("speed (m/s)", &s.speed_mps),
        ("accel a (m/s²)", &s.accel_mps2),
        ("curvature κ (1/m)", &s.curvature_per_m),
        ("lon. jerk RMS per clip (m/s³)", &s.lon_jerk_rms_mps3),
        ("junction turn radius (m)", &s.turn_radius_m),
        ("bend radius (m)", &s.bend_radius_m),
        ("fit round-trip ADE (m)", &s.fit_round_trip_ade_m),
        ("t0 into the episode (s)", &s.t0_s),
        ("recovery clips' |offset| at t0 (m)", &s.recovery_offset_m),
    ];
    for (name, v) in rows {
        if let Some(v) = v {
            println!("| {name} | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} |", v.mean, v.std, v.p01, v.p50, v.p99);
        }
    }
    println!("\nPhysicalAI-AV (Alpamayo's released stats): accel σ 0.681 m/s², curvature σ 0.0262 1/m.");
}

/// Writes a whole data set: every split, the manifest, and `stats.json`.
pub fn run(
    out: &Path,
    counts: &[(&str, usize)],
    seed: u64,
    cfg: &SynthConfig,
    threads: usize,
    show_stats: bool,
) -> Result<SynthStats> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let total: usize = counts.iter().map(|c| c.1).sum();
    let bar = pidrive_train::progress::bar(total as u64, "synth", "clips", "");
    let mut splits = BTreeMap::new();
    let mut all = Vec::new();
    for (split, count) in counts {
        let clips = generate_split(split, *count, seed, cfg, threads, &bar)?;
        let mut writer = SplitWriter::new(out, split)?;
        for (sample, _) in &clips {
            writer.push(sample.clone())?;
        }
        splits.insert(split.to_string(), writer.finish()?);
        all.extend(clips);
    }
    bar.finish();
    let generator = serde_json::json!({ "kind": "pidrive-sim", "world_version": pidrive_sim::WORLD_VERSION, "seed": seed, "config": cfg, "counts": counts.iter().map(|(s, n)| (s.to_string(), *n)).collect::<BTreeMap<_, _>>() });
    Manifest { schema_version: pidrive_data::SCHEMA_VERSION, source: "synthetic".into(), generator, splits }
        .save(out)?;
    let mut st = stats(&all);
    st.clips_per_episode = cfg.episode.clips_per_episode.max(1);
    std::fs::write(out.join("stats.json"), serde_json::to_string_pretty(&st)?)?;
    if show_stats {
        print_stats(&st);
    }
    Ok(st)
}
