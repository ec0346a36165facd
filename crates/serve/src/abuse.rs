//! Bad requests of every kind the server must refuse: the load bench's abusive clients send them,
//! the fuzz targets start from them, the tests check each is refused.

use crate::client::{Message, observation};
use crate::msgpack_numpy::{DType, NdArray};
use crate::protocol::{IMAGE_KEY, PROMPT_KEY, STATE_KEY, to_bytes};
use rmpv::Value;

/// The bad requests, in the order an abusive client cycles through them.
pub const ABUSE_KINDS: [&str; 8] =
    ["million_nils", "huge_shape", "nan_state", "absurd_speed", "garbage", "deep_nesting", "text_frame", "bad_prompt"];

/// A request of one abuse kind; `i` varies the garbage.
pub fn abusive_message(kind: &str, i: usize) -> Message {
    let good_state = [8.0, 0.0, 0.0, 0.0];
    let image = |h: usize, w: usize| vec![100u8; h * w * 3];
    match kind {
        // An array header claiming a million values, and the million nils (1 MB of 0xc0).
        "million_nils" => {
            let n: u32 = 1_000_000;
            let mut b = vec![0xdd];
            b.extend_from_slice(&n.to_be_bytes());
            b.resize(5 + n as usize, 0xc0);
            Message::binary(b)
        }
        // A 2³² × 2³² × 3 image carrying 12 bytes.
        "huge_shape" => {
            let img = NdArray { dtype: DType::U8, shape: vec![1 << 32, 1 << 32, 3], data: vec![0; 12] };
            let map = vec![
                (Value::from(IMAGE_KEY), img.encode()),
                (Value::from(STATE_KEY), NdArray::from_f32(vec![4], &good_state).encode()),
                (Value::from(PROMPT_KEY), Value::from("follow lane")),
            ];
            Message::binary(to_bytes(&Value::Map(map)))
        }
        "nan_state" => Message::binary(observation(8, 8, image(8, 8), [f32::NAN, 0.0, 0.0, 0.0], "follow lane", None)),
        "absurd_speed" => Message::binary(observation(8, 8, image(8, 8), [1e20, 0.0, 0.0, 0.0], "turn left", None)),
        "garbage" => Message::binary((0..4096).map(|p| ((p * 131 + i * 17) % 256) as u8).collect::<Vec<u8>>()),
        "deep_nesting" => {
            let mut b = vec![0x91; 40];
            b.push(0xc0);
            Message::binary(b)
        }
        "text_frame" => Message::text("{\"observation/image\": \"not msgpack\"}"),
        "bad_prompt" => Message::binary(observation(8, 8, image(8, 8), good_state, "drive into the river", None)),
        other => unreachable!("unknown abuse kind {other}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_abusive_request_is_refused_by_the_request_parser() {
        for kind in ABUSE_KINDS {
            match abusive_message(kind, 3) {
                Message::Binary(b) => {
                    let err = crate::protocol::parse_request(&b, 16);
                    assert!(err.is_err(), "{kind} was accepted");
                }
                Message::Text(_) => assert_eq!(kind, "text_frame"),
                other => panic!("{kind}: {other:?}"),
            }
        }
    }
}
