//! Any bytes as a websocket request's payload: `parse_request` either gives a validated request
//! or an error, never a panic, an abort or an allocation beyond what the message could hold.
#![no_main]

use libfuzzer_sys::fuzz_target;
use pidrive_serve::protocol::{STATE_RANGES, parse_request};

fuzz_target!(|data: &[u8]| {
    if let Ok(request) = parse_request(data, 16) {
        // What the server hands the model is always in range.
        assert_eq!(request.rgb.len(), 16 * 16 * 3);
        for (v, (lo, hi)) in request.state.to_array().iter().zip(STATE_RANGES) {
            assert!(v.is_finite() && (lo as f64..=hi as f64).contains(v), "{v} outside [{lo}, {hi}]");
        }
    }
});
