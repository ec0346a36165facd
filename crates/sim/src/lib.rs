//! The synthetic driving world, π-Drive's embedded default data (issue 3): procedural roads
//! (`road`, `path`), traffic and stepping (`world`), the expert driver (`expert`), scenarios with
//! the route planner's commands (`scenario`), the front camera (`render`) and samples (`clip`).
//! Depends on `pidrive-core` only: no tensors, no IO.
pub mod clip;
pub mod expert;
pub mod path;
pub mod render;
pub mod road;
pub mod scenario;
pub mod world;

pub use clip::{ClipStats, SynthConfig, SynthError, mix_seed, synthesize};
pub use render::{Camera, Lighting};
pub use scenario::{Scenario, ScenarioKind};
