//! π-Drive's pure-geometry core: the unicycle action space, scene types, metrics and the
//! driving reward. No tensors, no IO beyond JSON stats, no async: it builds and tests in seconds,
//! and every number a report prints comes from here, so the RL reward, the evaluation tables and
//! the closed-loop scores agree by construction.
pub mod geometry;
pub mod image;
pub mod kinematics;
pub mod linalg;
pub mod metrics;
pub mod norm;
pub mod range;
pub mod reward;
pub mod sample;
pub mod scene;

pub use geometry::{OrientedBox, Polygon, Polyline, Pose2, Vec2};
pub use kinematics::{Action, DT_S, HISTORY, HORIZON, InverseConfig, action_to_traj, traj_to_action};
pub use sample::{CameraInfo, Sample};
pub use scene::{AgentKind, AgentTrack, Command, DrivableArea, EgoGeometry, EgoState, SceneContext};

/// FNV-1a, 64 bit: a stable hash for seeds, parameter ids and stats ids (never for security).
pub fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ *b as u64).wrapping_mul(0x100_0000_01b3))
}
