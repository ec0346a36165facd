//! Scene labels: what a front camera shows and the ego state does not, computed from a sample's
//! scene context — the lane's lateral offset ahead, the lead's presence, distance and braking —
//! with their train-split statistics and the linear head that regresses them. The vision
//! pre-training stage (`vision`) trains the tower on them; BC's optional scene loss
//! (`scene_loss_weight`) trains the backbone on them, and on the lead's closing speed besides
//! where asked (`closing_speed_label`: what only two frames show, DESIGN.md §2).

use anyhow::Result;
use burn::module::Module;
use burn::prelude::*;
use pidrive_core::geometry::{Polyline, Vec2, wrap_angle};
use pidrive_core::sample::Sample;
use pidrive_core::scene::AgentTrack;
use pidrive_model::Weights;
use pidrive_model::nn::Linear;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The regression targets, in this order.
pub const SCENE_LABELS: [&str; N_LABELS] = [
    "lane_y_10m",
    "lane_y_20m",
    "lane_y_30m",
    "lane_y_40m",
    "lane_y_60m",
    "lead_present",
    "lead_distance_m",
    "lead_decel_mps2",
];

/// How many scene labels there are.
pub const N_LABELS: usize = 8;

/// BC's extra scene label (`bc_scene_labels`): how fast the gap to the lead closes at t0 (m/s).
pub const CLOSING_LABEL: &str = "lead_closing_mps";

/// An agent (of any kind) counts as the lead when its centre is within this lateral distance of
/// the lane's centre line and 0–`LEAD_RANGE_M` ahead along it.
const LEAD_LATERAL_M: f64 = 2.0;
/// Farther leads (and none) read as this distance.
pub const LEAD_RANGE_M: f64 = 80.0;

/// The lane labels are defined only while the ego drives along the lane: its heading within
/// this angle of the lane's (rad, 15°) …
const LANE_ALIGNED_RAD: f64 = 0.26;
/// … and its centre within this distance of the lane's centre line (m; recovery clips start
/// up to ≈ 1.4 m off it, a lane change half-way is ≈ 1.8 m).
const LANE_NEAR_M: f64 = 2.5;

/// What the camera sees and the state does not: the lane centre's lateral offset (m, left
/// positive) at 10, 20, 30, 40 and 60 m of arc ahead of the point nearest the ego, whether an
/// agent is in the lane ahead at t0 (0/1), the nearest one's distance along the lane (capped
/// at `LEAD_RANGE_M`), and how hard it is braking over the first second (m/s², 0 when it is not
/// or there is none: in the synthetic world a braking car's lit brake lamps show it). The lane
/// is `lane_reference`, else the route; `None` when neither has two points.
///
/// The five lane offsets are NaN — no label, left out of every loss and statistic — where the
/// ego is not driving along that lane (`LANE_ALIGNED_RAD`, `LANE_NEAR_M`): half-way through a
/// junction turn the lane reference is the lane the turn left, 30° and more off the ego's
/// heading, its offsets ahead are metres where a bend's are decimetres, and those 6.5% of the
/// whole-episode clips held 87% of the labels' variance (DESIGN.md §4).
pub fn scene_labels(sample: &Sample) -> Option<[f32; N_LABELS]> {
    labels_and_lead(sample).map(|(labels, _)| labels)
}

/// The lead at t0 and its distance along the lane (`lead_ahead`).
type Lead<'a> = Option<(f64, &'a AgentTrack)>;

/// `scene_labels` with the lead they were read from.
fn labels_and_lead(sample: &Sample) -> Option<([f32; N_LABELS], Lead<'_>)> {
    let lane = label_lane(sample)?;
    let foot = lane.project(Vec2::new(0.0, 0.0));
    let s0 = foot.s_m;
    let along = wrap_angle(foot.heading).abs() <= LANE_ALIGNED_RAD && foot.d_m.abs() <= LANE_NEAR_M;
    let mut out = [0.0f32; N_LABELS];
    for (o, ahead) in out.iter_mut().zip([10.0, 20.0, 30.0, 40.0, 60.0]) {
        *o = if along { lane.point_at(s0 + ahead).0.y as f32 } else { f32::NAN };
    }
    let lead = lead_ahead(sample, lane, s0);
    out[5] = lead.is_some() as u8 as f32;
    out[6] = lead.map_or(LEAD_RANGE_M, |l| l.0) as f32;
    out[7] = lead.map_or(0.0, |(_, a)| {
        // Mean speeds over [0, 0.5] and [0.5, 1] s; their difference over 0.5 s.
        ((agent_speed(a, 0.0, 0.5) - agent_speed(a, 0.5, 1.0)) / 0.5).max(0.0)
    }) as f32;
    Some((out, lead))
}

/// BC's scene labels: `scene_labels`, followed by `CLOSING_LABEL` when `closing` — the ego's
/// speed at t0 minus the lead's mean speed over [0, 0.5] s (positive while the gap shrinks; a
/// standing car ahead closes at the ego's own speed, a followed one at about 0), NaN (no
/// label) without a lead within `LEAD_RANGE_M`. One frame cannot tell those two leads apart;
/// two frames 1 s apart can (DESIGN.md §2), so the backbone, which sees both, must compare them.
pub fn bc_scene_labels(sample: &Sample, closing: bool) -> Option<Vec<f32>> {
    let (labels, lead) = labels_and_lead(sample)?;
    let mut out = labels.to_vec();
    if closing {
        out.push(lead.map_or(f32::NAN, |(_, a)| (sample.v0_mps - agent_speed(a, 0.0, 0.5)) as f32));
    }
    Some(out)
}

/// The names of `bc_scene_labels(_, closing)`, in order.
pub fn bc_label_names(closing: bool) -> Vec<&'static str> {
    let mut names = SCENE_LABELS.to_vec();
    if closing {
        names.push(CLOSING_LABEL);
    }
    names
}

/// The distance along the lane to the lead at t0 (`lead_ahead`), `None` without one within
/// `LEAD_RANGE_M` (or without a lane).
pub fn lead_distance(sample: &Sample) -> Option<f64> {
    let lane = label_lane(sample)?;
    lead_ahead(sample, lane, lane.project(Vec2::new(0.0, 0.0)).s_m).map(|(d, _)| d)
}

/// The lane the labels are read along: `lane_reference`, else the route; `None` when neither
/// has two points.
fn label_lane(sample: &Sample) -> Option<&Polyline> {
    let scene = &sample.scene;
    let lane = scene.lane_reference.as_ref().filter(|l| l.points.len() >= 2).unwrap_or(&scene.route);
    (lane.points.len() >= 2).then_some(lane)
}

/// The nearest agent within `LEAD_LATERAL_M` of `lane` and 0–`LEAD_RANGE_M` ahead of the ego
/// (at `s0` along it) at t0, with its distance along the lane.
fn lead_ahead<'a>(sample: &'a Sample, lane: &Polyline, s0: f64) -> Lead<'a> {
    sample
        .scene
        .agents
        .iter()
        .filter_map(|a| {
            let proj = lane.project(a.pose_at(0.0).position());
            let ahead = proj.s_m - s0;
            (ahead > 0.0 && ahead <= LEAD_RANGE_M && proj.d_m.abs() < LEAD_LATERAL_M).then_some((ahead, a))
        })
        .min_by(|a, b| a.0.total_cmp(&b.0))
}

/// An agent's mean speed over [t0, t1] s (the chord over the interval).
fn agent_speed(a: &AgentTrack, t0: f64, t1: f64) -> f64 {
    a.pose_at(t1).position().dist(a.pose_at(t0).position()) / (t1 - t0)
}

/// Per-label mean and standard deviation over the train split (the loss is on standardised labels).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SceneStats {
    pub names: Vec<String>,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
}

impl SceneStats {
    /// Mean and standard deviation of each of `SCENE_LABELS` over the samples that have it
    /// (NaN: none).
    pub fn fit(labels: &[[f32; N_LABELS]]) -> Result<Self> {
        Self::fit_named(labels, &SCENE_LABELS)
    }

    /// `fit` over rows of any one length, the labels named `names` (one per column).
    pub fn fit_named<L: AsRef<[f32]>>(labels: &[L], names: &[&str]) -> Result<Self> {
        anyhow::ensure!(labels.len() >= 2, "scene statistics need at least two labelled samples");
        anyhow::ensure!(labels.iter().all(|l| l.as_ref().len() == names.len()), "scene label rows of unequal length");
        let column =
            |j: usize| labels.iter().map(|l| l.as_ref()[j] as f64).filter(|v| v.is_finite()).collect::<Vec<_>>();
        let (mut mean, mut std) = (Vec::with_capacity(names.len()), Vec::with_capacity(names.len()));
        for (j, name) in names.iter().enumerate() {
            let v = column(j);
            anyhow::ensure!(v.len() >= 2, "scene label {name} is missing on all but {} samples", v.len());
            let m = v.iter().sum::<f64>() / v.len() as f64;
            mean.push(m);
            std.push((v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt().max(1e-3));
        }
        Ok(Self { names: names.iter().map(|s| s.to_string()).collect(), mean, std })
    }

    /// Standardised labels; a missing one stays NaN.
    pub fn standardise(&self, l: &[f32; N_LABELS]) -> [f32; N_LABELS] {
        std::array::from_fn(|j| self.z(j, l[j]))
    }

    /// `standardise` for a row of any length (the statistics' own).
    pub fn standardise_row(&self, l: &[f32]) -> Vec<f32> {
        l.iter().enumerate().map(|(j, &v)| self.z(j, v)).collect()
    }

    /// Label `j`'s value `v` standardised.
    fn z(&self, j: usize, v: f32) -> f32 {
        ((v as f64 - self.mean[j]) / self.std[j]) as f32
    }
}

/// Mean squared error of `pred` (`[B, N]`) against the standardised `labels` (`[B·N]`, row-major)
/// over the labels that exist (a NaN label is left out); 0 when none does.
pub fn masked_mse(pred: Tensor<2>, labels: &[f32], device: &Device) -> Tensor<1> {
    let [b, n] = pred.dims();
    let mask: Vec<f32> = labels.iter().map(|v| v.is_finite() as u8 as f32).collect();
    let count = mask.iter().sum::<f32>().max(1.0);
    let target: Vec<f32> = labels.iter().map(|v| if v.is_finite() { *v } else { 0.0 }).collect();
    let target = Tensor::<2>::from_data(TensorData::new(target, [b, n]), device);
    let mask = Tensor::<2>::from_data(TensorData::new(mask, [b, n]), device);
    ((pred - target).square() * mask).sum().div_scalar(count)
}

/// A fresh linear head `[d_in] → [N_LABELS]` (seeded; its parameter ids are its own).
pub fn scene_head(seed: u64, d_in: usize, device: &Device) -> Result<Linear> {
    scene_head_of(seed, d_in, N_LABELS, device)
}

/// `scene_head` with `n_out` outputs (BC's with `CLOSING_LABEL`: one more).
pub fn scene_head_of(seed: u64, d_in: usize, n_out: usize, device: &Device) -> Result<Linear> {
    Ok(Linear::new(&Weights::random(seed ^ 0x5ce7e, device).root().pp("scene_head"), d_in, n_out, true)?)
}

/// Writes a scene head into a checkpoint directory (`scene_head.bpk`, for resume).
pub fn save_head(head: &Linear, dir: &Path) -> Result<()> {
    head.clone().save_file(dir.join("scene_head.bpk")).map_err(|e| anyhow::anyhow!("saving the scene head: {e:?}"))
}

/// Loads a checkpoint's scene head into `head` (same shape).
pub fn load_head(head: Linear, dir: &Path) -> Result<Linear> {
    head.try_load_file(dir.join("scene_head.bpk")).map_err(|e| anyhow::anyhow!("loading the scene head: {e:?}"))
}
