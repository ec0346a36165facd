//! One training/evaluation sample (DESIGN.md §2): a clip at one t0. Plain data; the shards crate
//! stores it, the synthetic world and the PhysicalAI-AV importer produce it.

use crate::geometry::Pose2;
use crate::kinematics::Action;
use crate::scene::{Command, EgoState, SceneContext};
use serde::{Deserialize, Serialize};

/// The pinhole intrinsics and mount of the front camera that took `Sample::image_png`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    pub width: u32,
    pub height: u32,
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    pub forward_m: f64,
    pub height_m: f64,
    pub pitch_rad: f64,
}

/// How many 10 Hz records before t0 a clip's second camera frame (`Sample::prev_image_png`)
/// was taken, and a two-frame policy's second image (model input 1; input 0 is t0's frame).
pub const PREV_FRAME_STEPS: usize = 10;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    /// Unique within a data set, e.g. `synth-train-000042`.
    pub clip_id: String,
    /// `train`, `val` or `test`.
    pub split: String,
    /// `synthetic` or `physical_ai_av`.
    pub source: String,
    /// What kind of situation the clip shows (`junction_left`, `bend`, …; `unknown` on real data).
    pub scenario: String,
    pub is_night: bool,
    pub command: Command,
    /// Who labelled the command: `route_planner` (synthetic), `vlm`, or `geometric` (fallback).
    pub command_source: String,
    /// The front-camera frame at t0, PNG-encoded RGB8.
    pub image_png: Vec<u8>,
    /// The same camera's frame `PREV_FRAME_STEPS` records (1 s) before t0, PNG-encoded RGB8
    /// at the size of `image_png`; empty where the data set holds one frame per clip
    /// (DESIGN.md §2: a second frame shows how the scene moves, a lead's closing speed above all).
    #[serde(default)]
    pub prev_image_png: Vec<u8>,
    pub camera: CameraInfo,
    /// 16 poses, oldest first, the last one at t0 (the origin); t0 frame.
    pub history: Vec<Pose2>,
    /// 64 poses at t0 + 0.1 s … t0 + 6.4 s; t0 frame.
    pub future: Vec<Pose2>,
    /// The fitted (a, κ) chunk reproducing `future` (`kinematics::traj_to_action`).
    pub actions: Vec<Action>,
    pub v0_mps: f64,
    pub ego_state: EgoState,
    pub scene: SceneContext,
}
