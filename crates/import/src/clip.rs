//! One PhysicalAI-AV clip → `Sample`s, one per chosen t0.
//!
//! **t0 choice.** On the 100 ms grid of the clip clock, from `t0_first_s` (default: the earliest
//! valid t0) every `t0_stride_s` seconds, at most `max_t0_per_clip` (0: all). A t0 is valid when
//! the egomotion covers [t0 − 1.6 s, t0 + 6.4 s] (`history_s`, the 6.4 s horizon) and a camera
//! frame exists at or before it.
//!
//! **Poses.** The 16 history poses (t0 − 1.5 s … t0) and 64 future poses (t0 + 0.1 s … t0 + 6.4 s)
//! are interpolated from the ~100 Hz egomotion (`egomotion::EgoInterpolator`: spline or linear
//! positions, slerp rotations) and expressed in the rig frame at t0, projected on its ground
//! plane; the last history pose is exactly the origin. The (a, κ) chunk is `traj_to_action`'s fit;
//! the ego state is `EgoState::from_history`.
//!
//! **Scene.** No maps: the drivable area is a corridor of `corridor_half_width_m` around the
//! realised path (history and future, extended `corridor_extension_m` straight beyond both ends),
//! with `from_ground_truth: true`; the route is that path; there is no lane reference and no
//! agents (the dataset's obstacle labels are not imported yet).
//!
//! **Image.** The last frame with timestamp ≤ t0, scaled to `image_width` (0: full frame), PNG.
//! **Camera.** Intrinsics from `camera_intrinsics` when the dataset has them for the clip (the
//! f-theta model's linear term `fw_poly_1` as the pinhole-equivalent focal length, principal
//! point `cx cy`, scaled to the stored image), else a 120° equidistant f-theta with the principal
//! point at the centre. The mount (`forward_m`, `height_m`, `pitch_rad`) is a documented default.
//! **Night** is a heuristic: mean luma of the frame below `night_luma`.

use crate::egomotion::{EgoInterpolator, Egomotion, Pose3, PositionInterpolation};
use crate::label::{LabelInput, LabelPipeline};
use crate::table::Table;
use crate::video::{RgbImage, VideoSource, decode_frames, frame_at_or_before, output_size};
use pidrive_core::geometry::{Polyline, Pose2, Vec2};
use pidrive_core::kinematics::{DT_S, HISTORY, HORIZON, InverseConfig, traj_to_action};
use pidrive_core::sample::{CameraInfo, Sample};
use pidrive_core::scene::{DrivableArea, EgoGeometry, EgoState, SceneContext};
use serde::{Deserialize, Serialize};

pub const GRID_US: i64 = 100_000;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SampleConfig {
    /// First t0 in seconds of clip time; `None`: the earliest valid one.
    pub t0_first_s: Option<f64>,
    pub t0_stride_s: f64,
    /// At most this many t0 per clip (0: no limit).
    pub max_t0_per_clip: usize,
    /// Egomotion required before t0.
    pub history_s: f64,
    pub positions: PositionInterpolation,
    pub corridor_half_width_m: f64,
    pub corridor_extension_m: f64,
    /// Stored image width (0: the full decoded frame).
    pub image_width: u32,
    pub night_luma: f64,
    pub camera_forward_m: f64,
    pub camera_height_m: f64,
    pub camera_pitch_rad: f64,
    pub decoder_threads: usize,
}

impl Default for SampleConfig {
    fn default() -> Self {
        Self {
            t0_first_s: None,
            t0_stride_s: 2.0,
            max_t0_per_clip: 0,
            history_s: 1.6,
            positions: PositionInterpolation::CubicSpline,
            // Half of a 3.5 m lane.
            corridor_half_width_m: 1.75,
            corridor_extension_m: 5.0,
            image_width: 640,
            night_luma: 40.0,
            // Windscreen camera of a mid-size car, from the rear axle.
            camera_forward_m: 1.9,
            camera_height_m: 1.45,
            camera_pitch_rad: 0.0,
            decoder_threads: 1,
        }
    }
}

/// Intrinsics of one camera of one clip (`calibration/camera_intrinsics`, the devkit's
/// `FThetaCameraModel.from_camera_row` columns).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub cx: f64,
    pub cy: f64,
    pub fw_poly: [f64; 5],
}

impl Intrinsics {
    /// A 120° equidistant f-theta lens with the principal point at the centre.
    pub fn default_for(width: u32, height: u32) -> Self {
        let f = (width as f64 / 2.0) / 60f64.to_radians();
        Self { width, height, cx: width as f64 / 2.0, cy: height as f64 / 2.0, fw_poly: [0.0, f, 0.0, 0.0, 0.0] }
    }

    /// The row for (`clip_id`, `camera`) of an intrinsics table, if present.
    pub fn from_table(t: &Table, clip_id: &str, camera: &str) -> Result<Option<Self>, crate::ImportError> {
        let ids = t.clip_ids()?;
        let cam_col = ["camera_id", "camera_name", "camera", "sensor_id", "sensor_name", "__index_level_1__"]
            .into_iter()
            .find(|c| t.has_column(c))
            .ok_or_else(|| crate::ImportError::file(&t.name, "no camera column (camera_id, sensor_id, …)"))?;
        let cams = t.strings(cam_col)?;
        let Some(row) = (0..ids.len()).find(|&i| ids[i] == clip_id && cams[i].as_deref() == Some(camera)) else {
            return Ok(None);
        };
        let f = |c: &str| t.f64s(c).map(|v| v[row]);
        Ok(Some(Self {
            width: f("width")? as u32,
            height: f("height")? as u32,
            cx: f("cx")?,
            cy: f("cy")?,
            fw_poly: [f("fw_poly_0")?, f("fw_poly_1")?, f("fw_poly_2")?, f("fw_poly_3")?, f("fw_poly_4")?],
        }))
    }

    pub fn camera_info(&self, out_w: u32, out_h: u32, cfg: &SampleConfig) -> CameraInfo {
        let (sx, sy) = (out_w as f64 / self.width as f64, out_h as f64 / self.height as f64);
        CameraInfo {
            width: out_w,
            height: out_h,
            fx_px: self.fw_poly[1] * sx,
            fy_px: self.fw_poly[1] * sy,
            cx_px: self.cx * sx,
            cy_px: self.cy * sy,
            forward_m: cfg.camera_forward_m,
            height_m: cfg.camera_height_m,
            pitch_rad: cfg.camera_pitch_rad,
        }
    }
}

/// The t0s (µs, clip clock) a clip yields.
pub fn choose_t0s(ego_range_us: (i64, i64), first_frame_us: i64, cfg: &SampleConfig) -> Vec<i64> {
    let history_us = (cfg.history_s * 1e6).round() as i64;
    let horizon_us = HORIZON as i64 * GRID_US;
    let lo = (ego_range_us.0 + history_us).max(first_frame_us);
    let hi = ego_range_us.1 - horizon_us;
    let ceil_grid = |t: i64| t.div_euclid(GRID_US) * GRID_US + if t.rem_euclid(GRID_US) > 0 { GRID_US } else { 0 };
    let mut t = match cfg.t0_first_s {
        Some(s) => ceil_grid(((s * 1e6).round() as i64).max(lo)),
        None => ceil_grid(lo),
    };
    let stride = ((cfg.t0_stride_s * 1e6 / GRID_US as f64).round() as i64).max(1) * GRID_US;
    let mut out = Vec::new();
    while t <= hi && (cfg.max_t0_per_clip == 0 || out.len() < cfg.max_t0_per_clip) {
        out.push(t);
        t += stride;
    }
    out
}

/// History (16) and future (64) poses at `t0_us` in the t0 frame.
pub fn poses_at(interp: &EgoInterpolator, t0_us: i64) -> Option<(Vec<Pose2>, Vec<Pose2>)> {
    let origin: Pose3 = interp.pose(t0_us)?;
    let at = |k: i64| interp.pose(t0_us + k * GRID_US).map(|p| origin.relative_2d(&p));
    let mut history = (1 - HISTORY as i64..=0).map(at).collect::<Option<Vec<_>>>()?;
    *history.last_mut().unwrap() = Pose2::new(0.0, 0.0, 0.0);
    let future = (1..=HORIZON as i64).map(at).collect::<Option<Vec<_>>>()?;
    Some((history, future))
}

/// The corridor's centreline: the realised path, de-duplicated to 1 cm, extended straight.
pub fn corridor_centreline(history: &[Pose2], future: &[Pose2], extension_m: f64) -> Polyline {
    let mut pts: Vec<Vec2> = Vec::new();
    let first = history[0];
    pts.push(first.position() - Vec2::from_angle(first.heading).scale(extension_m));
    for p in history.iter().chain(future) {
        if pts.last().is_none_or(|q| q.dist(p.position()) >= 0.01) {
            pts.push(p.position());
        }
    }
    let last = *future.last().unwrap_or(&history[history.len() - 1]);
    pts.push(last.position() + Vec2::from_angle(last.heading).scale(extension_m));
    Polyline::new(pts)
}

/// Why one clip yielded nothing (or less than planned), for `failures.jsonl`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClipFailure {
    pub clip_id: String,
    pub chunk: i64,
    pub split: String,
    /// `egomotion`, `frame_timestamps`, `video`, `intrinsics`, `no_valid_t0`, `kinematics`.
    pub stage: String,
    /// The file (`zip!member` inside a zip) it concerns.
    pub file: String,
    pub reason: String,
}

/// What one clip gave.
pub struct ClipOutput {
    pub samples: Vec<Sample>,
    /// Non-fatal problems: a failed labeller fell back to the geometric rule, a cache write failed.
    pub label_problems: Vec<String>,
    pub intrinsics_from_data: bool,
}

/// Everything a clip is built from, already read.
pub struct ClipInputs<'a> {
    pub clip_id: &'a str,
    pub split: &'a str,
    pub egomotion: &'a Egomotion,
    pub frame_timestamps_us: &'a [i64],
    pub video: &'a VideoSource,
    pub intrinsics: Option<Intrinsics>,
}

/// Builds a clip's samples. Errors carry (stage, reason).
pub fn build_samples(
    inputs: &ClipInputs,
    cfg: &SampleConfig,
    labels: &LabelPipeline,
) -> Result<ClipOutput, (String, String)> {
    let ts = inputs.frame_timestamps_us;
    if ts.is_empty() {
        return Err(("frame_timestamps".into(), "no frames".into()));
    }
    if let Some(i) = (1..ts.len()).find(|&i| ts[i] <= ts[i - 1]) {
        return Err(("frame_timestamps".into(), format!("not strictly increasing at row {i}")));
    }
    let t0s = choose_t0s(inputs.egomotion.time_range_us(), ts[0], cfg);
    if t0s.is_empty() {
        let (a, b) = inputs.egomotion.time_range_us();
        return Err((
            "no_valid_t0".into(),
            format!(
                "egomotion covers {:.2}…{:.2} s and the first frame is at {:.2} s: no t0 with {} s of history and 6.4 s of future",
                a as f64 / 1e6,
                b as f64 / 1e6,
                ts[0] as f64 / 1e6,
                cfg.history_s
            ),
        ));
    }
    let interp = EgoInterpolator::new(inputs.egomotion, cfg.positions);
    let frames: Vec<usize> = t0s.iter().map(|&t| frame_at_or_before(ts, t).expect("t0 ≥ first frame")).collect();
    let (images, (full_w, full_h)): (Vec<RgbImage>, _) =
        decode_frames(inputs.video, &frames, cfg.image_width, cfg.decoder_threads).map_err(|e| ("video".into(), e))?;
    let inv = InverseConfig::default();
    let mut out = ClipOutput { samples: Vec::new(), label_problems: Vec::new(), intrinsics_from_data: false };
    for ((&t0, image), &frame) in t0s.iter().zip(&images).zip(&frames) {
        let (history, future) = poses_at(&interp, t0).expect("t0 chosen inside the egomotion range");
        let kin = |e: pidrive_core::kinematics::KinematicsError| ("kinematics".to_string(), format!("t0 {t0} µs: {e}"));
        let fit = traj_to_action(&history, &future, None, &inv).map_err(kin)?;
        let ego_state = EgoState::from_history(&history, &inv).map_err(kin)?;
        let sample_id = format!("{}@{t0}", inputs.clip_id);
        let image_png = image.encode_png();
        let (label, problem) = labels.label(&LabelInput {
            sample_id: &sample_id,
            image_png: &image_png,
            history: &history,
            future: &future,
            speed_mps: ego_state.speed_mps,
            curvature_per_m: ego_state.curvature_per_m,
        });
        if let Some(p) = problem {
            out.label_problems.push(format!("{sample_id} (frame {frame}): {p}"));
        }
        let intr = match &inputs.intrinsics {
            Some(i) => {
                out.intrinsics_from_data = true;
                i.clone()
            }
            None => Intrinsics::default_for(full_w, full_h),
        };
        debug_assert_eq!(output_size(full_w, full_h, cfg.image_width), (image.width, image.height));
        let centreline = corridor_centreline(&history, &future, cfg.corridor_extension_m);
        let scene = SceneContext {
            drivable_area: DrivableArea::Corridor {
                centreline: centreline.clone(),
                half_width_m: cfg.corridor_half_width_m,
                from_ground_truth: true,
            },
            agents: Vec::new(),
            route: centreline,
            lane_reference: None,
            ego: EgoGeometry::default(),
        };
        out.samples.push(Sample {
            clip_id: sample_id,
            split: inputs.split.to_string(),
            source: "physical_ai_av".into(),
            scenario: "unknown".into(),
            is_night: image.mean_luma() < cfg.night_luma,
            command: label.command,
            command_source: label.source,
            camera: intr.camera_info(image.width, image.height, cfg),
            image_png,
            // One frame per clip: the importer decodes t0's frame only (README: Importing).
            prev_image_png: Vec::new(),
            history,
            future,
            actions: fit.actions,
            v0_mps: fit.v0_mps,
            ego_state,
            scene,
        });
    }
    debug_assert!(out.samples.iter().all(|s| s.history.len() == HISTORY && s.future.len() == HORIZON));
    let _ = DT_S;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn t0s_respect_history_future_and_frames() {
        let cfg = SampleConfig::default();
        // Egomotion −0.05 … 20.0 s, first frame at 0.03 s.
        let t = choose_t0s((-50_000, 20_000_000), 30_000, &cfg);
        assert_eq!(t[0], 1_600_000);
        assert_eq!(*t.last().unwrap(), 13_600_000);
        assert!(t.windows(2).all(|w| w[1] - w[0] == 2_000_000));
        let few = choose_t0s((-50_000, 20_000_000), 30_000, &SampleConfig { max_t0_per_clip: 2, ..cfg.clone() });
        assert_eq!(few, vec![1_600_000, 3_600_000]);
        let late = choose_t0s((0, 20_000_000), 0, &SampleConfig { t0_first_s: Some(5.05), ..cfg.clone() });
        assert_eq!(late[0], 5_100_000);
        assert!(choose_t0s((0, 7_000_000), 0, &cfg).is_empty());
    }
}
