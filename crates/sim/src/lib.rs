//! The synthetic driving world, π-Drive's embedded default data: procedural roads
//! (`road`, `path`), traffic and stepping (`world`), the expert driver (`expert`), scenarios with
//! the route planner's commands (`scenario`), the front camera (`render`) and samples (`clip`).
//! Depends on `pidrive-core` only: no tensors, no IO.
pub mod clip;
pub mod episode;
pub mod expert;
pub mod path;
pub mod render;
pub mod road;
pub mod scenario;
pub mod world;

/// What the world draws and how it behaves, as a number: bumped whenever the same seed stops
/// giving the same clips (2: brake lights, lead braking mostly before t0; 3: lane changes are
/// commanded from 20 m before they start, not 60 m). Shards record it in
/// their manifest (`generator.world_version`), and `pidrive demo` regenerates data of another.
pub const WORLD_VERSION: u32 = 3;

pub use clip::{ClipStats, EpisodeConfig, RecoveryConfig, SynthConfig, SynthError, mix_seed, synthesize};
pub use episode::synthesize_episode;
pub use render::{Camera, Lighting};
pub use scenario::{Scenario, ScenarioKind};
