//! The policy server (SPEC §6). Today: openpi's msgpack-numpy wire encoding, which every
//! request and reply uses; the websocket server arrives with issue 9.
pub mod msgpack_numpy;
