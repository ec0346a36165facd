//! Whole-episode data (DESIGN.md §10): several clips cut from one scenario episode at t0s spread
//! over its whole timeline — before, inside and after the manoeuvre, braking, standing and
//! pulling away behind a lead — and recovery clips, whose state at t0 the expert was made to
//! drift into (DART / ChauffeurNet), labelled with the unperturbed expert's recovery.
//!
//! An episode is simulated twice. The first pass drives the nominal expert to find how much of
//! the episode is usable (it ends before the expert's first collision or leaving the road, or
//! the end of the mapped route); the t0s are then drawn, stratified over that range, one per
//! equal part. The second pass drives the same (deterministic) episode again, rendering the
//! camera at each nominal t0 and branching a copy of the world at each recovery clip's start:
//! there the expert's intent (`expert::Intent`: a lateral offset ramped in, a curvature bias, a
//! scaled desired speed) drives the ego off its line until t0, then the intent is dropped and
//! the expert's own recovery is the future. A late brake is such a branch in which the expert
//! does not see the leader it is closing on until t0, so that its braking from nearer and
//! faster than it ever drives is the label. A branch that collides or leaves the road is
//! retried at half the perturbation, then the clip falls back to the nominal state (counted).

use crate::clip::{
    ClipStats, EpisodeConfig, Frames, Recording, RecoveryConfig, Rejected, SynthConfig, SynthError, build_sample,
    mix_seed,
};
use crate::expert::{Expert, Intent};
use crate::render::{Palette, RgbImage, render};
use crate::scenario::{Scenario, generate};
use crate::world::World;
use pidrive_core::geometry::Pose2;
use pidrive_core::kinematics::{DT_S, HISTORY, HORIZON};
use pidrive_core::sample::{PREV_FRAME_STEPS, Sample};
use pidrive_core::scene::Command;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// One clip's place in its episode.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Slot {
    t0_index: usize,
    perturbation: Option<Perturbation>,
}

#[derive(Clone, Copy, Debug, PartialEq)]
struct Perturbation {
    lead_steps: usize,
    intent: Intent,
    /// A recovery drift (`EpisodeConfig::recovery_fraction`'s draw) …
    lateral: bool,
    /// … or a late brake, where the branch point has a leader the ego closes on
    /// (`RecoveryConfig::late_brake_fraction`'s draw; it takes precedence).
    late_brake: bool,
    /// Of the drift's `lead_steps`, how many the late brake does not see its leader.
    blind_steps: usize,
}

/// A late brake is drawn only where the ego closes on its leader by more than this …
const LATE_BRAKE_CLOSING_MPS: f64 = 1.0;
/// … within this bumper gap (m): IDM's braking for a stopped car starts about here at 15 m/s.
pub const LATE_BRAKE_GAP_M: f64 = 70.0;

impl Perturbation {
    /// The retry after a collision or leaving the road: half the offset, bias and speed error;
    /// a late brake sees its leader again half-way through the drift.
    fn halved(self) -> Self {
        let i = self.intent;
        Self {
            intent: Intent {
                offset_m: i.offset_m / 2.0,
                curvature_bias_per_m: i.curvature_bias_per_m / 2.0,
                speed_scale: 1.0 + (i.speed_scale - 1.0) / 2.0,
                ..i
            },
            blind_steps: self.blind_steps / 2,
            ..self
        }
    }

    /// What the drift is at its branch point: a late brake (on the expert's own line and speed,
    /// the leader unseen) where one was drawn and the ego `closing` on a leader, else the
    /// recovery drift, else none (the clip is a nominal one).
    fn at_branch(self, closing: bool) -> Option<Self> {
        if self.late_brake && closing {
            let intent = Intent { ignore_leader: true, ..Intent::default() };
            Some(Self { intent, blind_steps: self.lead_steps, ..self })
        } else {
            self.lateral.then_some(Self { late_brake: false, ..self })
        }
    }
}

/// Whether the ego is closing on a leader near enough for a late brake to matter.
fn closing_on_leader(world: &World) -> bool {
    world
        .ego_leader(1.7)
        .is_some_and(|(gap, v_lead)| gap < LATE_BRAKE_GAP_M && world.ego.speed_mps - v_lead > LATE_BRAKE_CLOSING_MPS)
}

/// Simulates one episode and cuts `clip_ids.len()` clips from it (ids in t0 order).
pub fn synthesize_episode(
    seed: u64,
    clip_ids: &[String],
    split: &str,
    cfg: &SynthConfig,
) -> Result<Vec<(Sample, ClipStats)>, SynthError> {
    let (mut rejected_collision, mut rejected_off_road) = (0, 0);
    for attempt in 0..cfg.max_attempts {
        let sub_seed = mix_seed(seed ^ (attempt as u64).wrapping_mul(0xA24B_AED4_963E_E407));
        let sc = generate(sub_seed, None, &cfg.scenario);
        let usable = match usable_steps(&sc, sub_seed, &cfg.episode) {
            Ok(n) => n,
            Err(Rejected::Collision) => {
                rejected_collision += 1;
                continue;
            }
            Err(Rejected::OffRoad) => {
                rejected_off_road += 1;
                continue;
            }
        };
        let Some(slots) = draw_slots(sub_seed, usable, clip_ids.len(), &cfg.episode) else {
            // Too short an episode for one clip: counted with the expert's failures.
            rejected_off_road += 1;
            continue;
        };
        let cut = cut_clips(&sc, sub_seed, &slots, cfg);
        let mut out = Vec::with_capacity(slots.len());
        for (clip_id, c) in clip_ids.iter().zip(cut) {
            let frames = Frames { now: c.image, prev: c.prev };
            let (sample, fit_ade) =
                build_sample(seed, clip_id, split, cfg, &sc, &c.rec, c.t0_index, frames, c.command)?;
            let stats = ClipStats {
                scenario: sc.kind.as_str().into(),
                command: c.command.as_str().into(),
                is_night: sample.is_night,
                attempts: attempt + 1,
                rejected_collision,
                rejected_off_road,
                min_route_radius_m: sc.min_route_radius_m,
                fit_ade_m: fit_ade,
                t0_s: c.t0_index as f64 * DT_S,
                recovery: c.recovery,
                recovery_fallback: c.fallback,
                late_brake: c.late_brake,
                route_offset_m: c.route_offset_m,
            };
            out.push((sample, stats));
        }
        return Ok(out);
    }
    Err(SynthError::NoValidScenario { seed, attempts: cfg.max_attempts })
}

/// The world and the expert at the episode's start.
fn start(sc: &Scenario, sub_seed: u64) -> (World, Expert) {
    let world = World::new(sc.network.clone(), sc.vehicles.clone(), sc.ego, sc.route.clone());
    let expert = Expert::new(sc.style.clone(), sc.speed_limit_mps, mix_seed(sub_seed), 0.0, sc.ego.curvature_per_m);
    (world, expert)
}

/// One 10 Hz step of the expert (two 20 Hz decisions); whether it stayed clean, or why not.
fn expert_step(world: &mut World, expert: &mut Expert) -> Result<crate::world::StepReport, Rejected> {
    expert_step_on(world, expert, OnCollision::Drop).map(|(report, _)| report)
}

/// `expert_step`, where `OnCollision::BrakeThrough` goes on through collisions: from the
/// first, the expert brakes as hard as it can (`Intent::emergency_stop`). The step's report
/// and whether it collided; leaving the road always ends it.
fn expert_step_on(
    world: &mut World,
    expert: &mut Expert,
    on_collision: OnCollision,
) -> Result<(crate::world::StepReport, bool), Rejected> {
    let (mut report, mut collided) = (Default::default(), false);
    for _ in 0..2 {
        let motion = expert.control(world, DT_S / 2.0);
        report = world.step(motion, DT_S / 2.0);
        if report.collision.is_some() {
            if on_collision == OnCollision::Drop {
                return Err(Rejected::Collision);
            }
            collided = true;
            expert.intent.emergency_stop = true;
        }
        if report.off_road {
            return Err(Rejected::OffRoad);
        }
    }
    Ok((report, collided))
}

/// How many 10 Hz records of the nominal episode are usable: up to the last t0 the range allows
/// plus the horizon, ended early by the expert's first collision or leaving the road (the
/// records before it stay usable) or by nearing the end of the mapped route. A failure before
/// the first possible clip's future is complete (record `HISTORY + HORIZON`) rejects the
/// scenario.
fn usable_steps(sc: &Scenario, sub_seed: u64, cfg: &EpisodeConfig) -> Result<usize, Rejected> {
    let last = ((cfg.t0_max_s.max(0.0) / DT_S).round() as usize).max(HISTORY) + HORIZON;
    let (mut world, mut expert) = start(sc, sub_seed);
    let route_len = sc.route.length_m();
    for k in 1..=last {
        match expert_step(&mut world, &mut expert) {
            Ok(report) if report.route_progress_m < route_len - 15.0 => {}
            Ok(_) => return Ok(k - 1),
            Err(why) if k <= HISTORY + HORIZON => return Err(why),
            Err(_) => return Ok(k - 1),
        }
    }
    Ok(last)
}

/// The clips' t0s, stratified over the usable range (one uniform draw per equal part), and
/// which of them are perturbed; `None` when not even one clip fits.
fn draw_slots(sub_seed: u64, usable: usize, n: usize, cfg: &EpisodeConfig) -> Option<Vec<Slot>> {
    let lo = ((cfg.t0_min_s / DT_S).round() as usize).max(HISTORY - 1);
    let hi = ((cfg.t0_max_s / DT_S).round() as usize).min(usable.checked_sub(HORIZON)?);
    // Fewer usable t0s than clips: too short an episode (the clips would repeat).
    if hi < lo || n == 0 || hi - lo + 1 < n {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(sub_seed ^ 0x0e15_0de5));
    let span = hi - lo + 1;
    let mut slots: Vec<Slot> = (0..n)
        .map(|j| {
            let (a, b) = (lo + span * j / n, (lo + span * (j + 1) / n).max(lo + span * j / n + 1));
            let t0_index = rng.random_range(a..b.min(hi + 1).max(a + 1));
            let lateral = rng.random_bool(cfg.recovery_fraction.clamp(0.0, 1.0));
            // Drawn only when asked for, so that data without late brakes keeps its draws.
            let late_fraction = cfg.recovery.late_brake_fraction.clamp(0.0, 1.0);
            let late_brake = late_fraction > 0.0 && rng.random_bool(late_fraction);
            let perturbation =
                (lateral || late_brake).then(|| draw_perturbation(&mut rng, &cfg.recovery, lateral, late_brake));
            Slot { t0_index, perturbation }
        })
        .collect();
    for s in &mut slots {
        // A drift needs its lead inside the episode, after the scenario's start.
        if let Some(p) = &mut s.perturbation {
            p.lead_steps = p.lead_steps.min(s.t0_index.saturating_sub(1));
            if p.lead_steps == 0 {
                s.perturbation = None;
            }
        }
    }
    Some(slots)
}

fn draw_perturbation(rng: &mut ChaCha8Rng, r: &RecoveryConfig, lateral: bool, late_brake: bool) -> Perturbation {
    let sign = |rng: &mut ChaCha8Rng| if rng.random_bool(0.5) { 1.0 } else { -1.0 };
    let lead_s = rng.random_range(r.lead_min_s..=r.lead_max_s.max(r.lead_min_s));
    let offset = sign(rng) * rng.random_range(r.max_offset_m / 3.0..=r.max_offset_m.max(1e-9));
    let bias = rng.random_range(-r.max_curvature_bias_per_m..=r.max_curvature_bias_per_m);
    let speed = 1.0 + rng.random_range(-r.max_speed_error..=r.max_speed_error);
    Perturbation {
        lead_steps: (lead_s / DT_S).round().max(1.0) as usize,
        intent: Intent { offset_m: offset, curvature_bias_per_m: bias, speed_scale: speed, ..Intent::default() },
        lateral,
        late_brake,
        blind_steps: 0,
    }
}

/// A clip as cut from the episode: its recording (nominal, or the branch's), t0, the camera
/// there (and `PREV_FRAME_STEPS` before, where the branch rendered it; else the nominal
/// drive's), the planner's command and the ego's offset from the route at t0.
struct Cut {
    rec: Recording,
    t0_index: usize,
    image: RgbImage,
    prev: Option<RgbImage>,
    command: Command,
    recovery: bool,
    late_brake: bool,
    fallback: bool,
    route_offset_m: f64,
}

/// The second pass: the nominal drive again, a camera frame at every nominal t0 (and
/// `PREV_FRAME_STEPS` before it, where asked for), a branch at every recovery clip's start.
fn cut_clips(sc: &Scenario, sub_seed: u64, slots: &[Slot], cfg: &SynthConfig) -> Vec<Cut> {
    let last = slots.iter().map(|s| s.t0_index).max().unwrap_or(0) + HORIZON;
    let (mut world, mut expert) = start(sc, sub_seed);
    let mut rec = Recording::start(&world);
    let mut cuts: Vec<Option<Cut>> = (0..slots.len()).map(|_| None).collect();
    let mut fallback = vec![false; slots.len()];
    // The nominal drive's earlier frame of each slot: a branch that starts later keeps it.
    let mut prev: Vec<Option<RgbImage>> = (0..slots.len()).map(|_| None).collect();
    let mut report = world.report();
    for k in 0..=last {
        if k > 0 {
            report = expert_step(&mut world, &mut expert).unwrap_or_else(|_| world.report());
            rec.push(&world);
        }
        for (j, slot) in slots.iter().enumerate() {
            if cfg.prev_frame && k + PREV_FRAME_STEPS == slot.t0_index && cuts[j].is_none() {
                prev[j] = Some(camera(sc, &world, cfg));
            }
            match slot.perturbation {
                Some(p) if k + p.lead_steps == slot.t0_index && !fallback[j] => {
                    if let Some(p) = p.at_branch(closing_on_leader(&world)) {
                        cuts[j] = branch(sc, &world, &expert, &rec, slot.t0_index, p, cfg);
                        fallback[j] = cuts[j].is_none();
                    }
                }
                _ => {}
            }
            if k == slot.t0_index && cuts[j].is_none() {
                let image = camera(sc, &world, cfg);
                let command = sc.command_at(report.route_progress_m);
                let (recovery, route_offset_m) = (false, report.route_offset_m);
                cuts[j] = Some(Cut {
                    rec: Recording::default(),
                    t0_index: k,
                    image,
                    prev: None,
                    command,
                    recovery,
                    late_brake: false,
                    fallback: fallback[j],
                    route_offset_m,
                });
            }
        }
    }
    cuts.into_iter()
        .zip(prev)
        .map(|(c, nominal_prev)| {
            let mut c = c.expect("every slot cut");
            if !c.recovery {
                c.rec = rec.truncated(c.t0_index + HORIZON + 1);
            }
            c.prev = c.prev.or(nominal_prev);
            c
        })
        .collect()
}

fn camera(sc: &Scenario, world: &World, cfg: &SynthConfig) -> RgbImage {
    let palette = Palette::for_lighting(sc.lighting, sc.palette_tint);
    render(&cfg.camera, &world.network, &world.vehicles, &world.ego, sc.lighting, &palette)
}

/// A recovery clip branched off the nominal episode at its record `t0 − lead`: the drift, then
/// the expert's own driving over the horizon. Retried at half the perturbation when the drift
/// or the recovery collides or leaves the road; `None` when that fails too.
fn branch(
    sc: &Scenario,
    world: &World,
    expert: &Expert,
    rec: &Recording,
    t0_index: usize,
    p: Perturbation,
    cfg: &SynthConfig,
) -> Option<Cut> {
    [p, p.halved()].into_iter().find_map(|p| try_branch(sc, world, expert, rec, t0_index, p, cfg).ok())
}

fn try_branch(
    sc: &Scenario,
    world: &World,
    expert: &Expert,
    rec: &Recording,
    t0_index: usize,
    p: Perturbation,
    cfg: &SynthConfig,
) -> Result<Cut, Rejected> {
    let (mut world, mut expert, mut rec) = (world.clone(), expert.clone(), rec.clone());
    let start = t0_index - p.lead_steps;
    let mut at_t0 = None;
    let mut prev = None;
    for k in start + 1..=t0_index + HORIZON {
        if k <= t0_index {
            // Ramped in over the first half of the drift, then held.
            let ramp = (2.0 * (k - start) as f64 / p.lead_steps as f64).min(1.0);
            let ignore_leader = p.intent.ignore_leader && k - start <= p.blind_steps;
            expert.intent = Intent { offset_m: p.intent.offset_m * ramp, ignore_leader, ..p.intent };
        } else {
            expert.intent = Intent::default();
        }
        let report = expert_step(&mut world, &mut expert)?;
        rec.push(&world);
        if cfg.prev_frame && k + PREV_FRAME_STEPS == t0_index {
            prev = Some(camera(sc, &world, cfg));
        }
        if k == t0_index {
            at_t0 = Some((camera(sc, &world, cfg), sc.command_at(report.route_progress_m), report.route_offset_m));
        }
    }
    let (image, command, route_offset_m) = at_t0.expect("t0 inside the branch");
    let (recovery, late_brake, fallback) = (true, p.late_brake, false);
    Ok(Cut { rec, t0_index, image, prev, command, recovery, late_brake, fallback, route_offset_m })
}

/// The expert's label of a state another driver brought the world into (DAgger, DESIGN.md §5.4):
/// the camera there, the driver's own last 16 executed poses as the history (`poses`, world
/// frame, oldest first, the last the ego's current pose) and, as the future, the expert's own
/// 6.4 s drive from that exact state, simulated on a copy of the world (its actuators taking
/// over from the ego's current acceleration and curvature); `seed` (the route's) names the clip
/// in an error; `prev`, the frame the driver saw `PREV_FRAME_STEPS` before (at `cfg.camera`),
/// is stored where `cfg.prev_frame` asks for it. `None` when the state is already in a collision
/// or off the road, when the expert leaves the road within the horizon, and when it collides
/// there and `on_collision` is `OnCollision::Drop`; with `OnCollision::BrakeThrough` the label
/// goes on past the collision with the expert braking as hard as it can to a stand
/// (`Intent::emergency_stop`), the label of a state in which it is too late to stop cleanly.
#[allow(clippy::too_many_arguments)]
pub fn label_state(
    seed: u64,
    sc: &Scenario,
    world: &World,
    expert: &Expert,
    poses: &[Pose2],
    prev: Option<&RgbImage>,
    clip_id: &str,
    split: &str,
    cfg: &SynthConfig,
    on_collision: OnCollision,
) -> Result<Option<Label>, SynthError> {
    assert!(poses.len() >= HISTORY, "a state needs {HISTORY} executed poses");
    let (mut world, mut expert) = (world.clone(), expert.clone());
    expert.intent = Intent::default();
    expert.take_over(world.ego.accel_mps2, world.ego.curvature_per_m);
    let report = world.report();
    if report.collision.is_some() || report.off_road {
        return Ok(None);
    }
    let image = camera(sc, &world, cfg);
    let command = sc.command_at(report.route_progress_m);
    let t0_index = HISTORY - 1;
    let mut rec = Recording {
        ego: poses[poses.len() - HISTORY..].to_vec(),
        // The history's agents are not stored: their poses before t0 are padding.
        vehicles: world.vehicles.iter().map(|v| (v.id, v.length_m, v.width_m, vec![v.pose(); HISTORY])).collect(),
    };
    let mut collided = false;
    for _ in 0..HORIZON {
        match expert_step_on(&mut world, &mut expert, on_collision) {
            Ok((_, c)) => collided |= c,
            Err(_) => return Ok(None),
        }
        rec.push(&world);
    }
    // `build_sample`'s seed only names the clip in an error: a labelled state's is its route's.
    let frames = Frames { now: image, prev: prev.filter(|_| cfg.prev_frame).cloned() };
    let (sample, _) = build_sample(seed, clip_id, split, cfg, sc, &rec, t0_index, frames, command)?;
    Ok(Some(Label { sample, collided }))
}

/// What `label_state` does with a state from which the expert collides within the horizon.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum OnCollision {
    /// No label (the clean expert's data only).
    #[default]
    Drop,
    /// The expert's drive to the collision, then its hardest braking to a stand.
    BrakeThrough,
}

/// An expert's label of a visited state; `collided`: the label ran through a collision
/// (`OnCollision::BrakeThrough`).
#[derive(Clone, Debug)]
pub struct Label {
    pub sample: Sample,
    pub collided: bool,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::ScenarioKind;

    /// A state of a stopped-vehicle episode driven by an expert that does not see its leader:
    /// the first with the standing leader within `gap_m` and the ego faster than `min_speed`.
    fn blind_approach(
        seed: u64,
        gap_m: f64,
        min_speed: f64,
        cfg: &SynthConfig,
    ) -> Option<(Scenario, World, Expert, Vec<Pose2>)> {
        let sc = generate(seed, Some(ScenarioKind::StoppedVehicle), &cfg.scenario);
        let (mut world, mut expert) = start(&sc, seed);
        expert.intent = Intent { ignore_leader: true, ..Intent::default() };
        let mut poses = vec![world.ego.pose; HISTORY];
        while world.time_s < 20.0 {
            expert_step(&mut world, &mut expert).ok()?;
            poses.push(world.ego.pose);
            let standing_ahead = world.ego_leader(1.7).filter(|&(gap, v)| gap < gap_m && v.abs() < 0.1);
            if standing_ahead.is_some() && world.ego.speed_mps > min_speed {
                return Some((sc, world, expert, poses));
            }
        }
        None
    }

    #[test]
    fn a_state_too_late_to_stop_from_is_labelled_braking_through_the_collision() {
        let cfg = SynthConfig { camera: crate::Camera::new(32, 32, 70.0), ..Default::default() };
        let label = |(sc, world, expert, poses): &(Scenario, World, Expert, Vec<Pose2>), on: OnCollision| {
            label_state(1, sc, world, expert, poses, None, "probe", "train", &cfg, on).unwrap()
        };
        let (mut checked, mut clean) = (0, 0);
        for seed in 0..30u64 {
            let (Some(far), Some(near)) = (blind_approach(seed, 45.0, 5.0, &cfg), blind_approach(seed, 8.0, 6.0, &cfg))
            else {
                continue;
            };
            // Where the expert stops cleanly both modes give the same label.
            if let Some(drop) = label(&far, OnCollision::Drop) {
                let through = label(&far, OnCollision::BrakeThrough).unwrap();
                assert!(!drop.collided && !through.collided);
                assert_eq!(drop.sample.actions, through.sample.actions);
                clean += 1;
            }
            // 8 m behind it at over 6 m/s it cannot: no label, or its hardest braking to a stand.
            assert!(label(&near, OnCollision::Drop).is_none(), "seed {seed}: a clean label from 8 m");
            let l = label(&near, OnCollision::BrakeThrough).expect("labelled through the collision");
            assert!(l.collided);
            // Harder than any style's comfortable braking (1.8–3.2 m/s²) to a stand it keeps to the
            // horizon; the actuators' lag and jerk limit ramp it in.
            let f = &l.sample.future;
            let moved = |k: usize| (f[k].position() - f[k - 1].position()).norm();
            let stop = (1..f.len()).find(|&k| moved(k) < 1e-6).expect("stands within the horizon");
            let mean_decel = l.sample.v0_mps / (stop as f64 * DT_S);
            assert!(mean_decel > 4.0, "seed {seed}: {mean_decel:.2} m/s² on average to the stand");
            assert!((stop..f.len()).all(|k| moved(k) < 1e-6), "seed {seed}: moves again after stopping");
            checked += 1;
        }
        assert!(
            checked >= 5 && clean >= 3,
            "{checked} stopped-vehicle episodes approached blind, {clean} clean from 45 m"
        );
    }
}
