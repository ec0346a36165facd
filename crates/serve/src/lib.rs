//! The real-time policy server (DESIGN.md §8): openpi's websocket + msgpack protocol, so an unmodified
//! `openpi_client.websocket_client_policy.WebsocketClientPolicy` drives a π-Drive policy.
//!
//! - `msgpack_numpy`: openpi-client's `__ndarray__` encoding of numpy arrays.
//! - `msgpack_limits`: a request's value count, nesting and lengths checked on its raw bytes.
//! - `protocol`: request keys and validation, the reply and the metadata map.
//! - `engine`: `Engine` (a batched policy) and `PolicyEngine` (π0.5 on burn; feature `engine`,
//!   on by default), per-request noise.
//! - `worker`: the one thread that owns the model; batching, panic isolation.
//! - `server`: tokio accept loop, `/healthz`, API key, client limit, websocket sessions.
//! - `client`: a Rust client of the same protocol (benchmark, tests).
//! - `abuse`: the bad requests the server must refuse (load bench, fuzz seeds, tests).
pub mod abuse;
pub mod client;
pub mod engine;
pub mod msgpack_limits;
pub mod msgpack_numpy;
pub mod protocol;
pub mod server;
pub mod worker;

pub use engine::Engine;
#[cfg(feature = "engine")]
pub use engine::PolicyEngine;
pub use protocol::{InferRequest, ModelInfo};
pub use rmpv;
pub use server::{ServeConfig, log_panics_briefly, serve};
pub use worker::BatchConfig;
