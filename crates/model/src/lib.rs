//! π0.5 on burn. See `config.rs` for the presets; the network itself arrives with issue 4.
pub mod config;
