//! The wire protocol: what a request must hold, what a reply and the metadata hold (DESIGN.md §8).
//!
//! openpi's websocket protocol, unchanged: binary frames of msgpack, numpy arrays in
//! `msgpack_numpy`'s `__ndarray__` form, one reply per request, errors as text frames. The keys
//! are openpi's usual ones (`observation/image`, `observation/state`, `prompt`); a two-frame
//! policy also reads the optional `observation/prev_image`, the same camera 1 s earlier.

use crate::msgpack_numpy::{DType, NdArray, NdArrayError};
use pidrive_core::geometry::Pose2;
use pidrive_core::kinematics::DT_S;
use pidrive_core::scene::{Command, EgoState};
use rmpv::Value;

pub const IMAGE_KEY: &str = "observation/image";
pub const STATE_KEY: &str = "observation/state";
pub const PROMPT_KEY: &str = "prompt";
/// Optional: the same camera `PREV_FRAME_STEPS` records (1 s) before `observation/image`,
/// a two-frame policy's second image (masked out where absent; a one-frame policy ignores it).
pub const PREV_IMAGE_KEY: &str = "observation/prev_image";
/// Optional: the seed of the request's flow-matching noise (a non-negative integer).
pub const NOISE_SEED_KEY: &str = "noise_seed";
pub const ACTION_CHANNELS: [&str; 2] = ["accel_mps2", "curvature_per_m"];
pub const TRAJECTORY_CHANNELS: [&str; 3] = ["x_m", "y_m", "heading_rad"];

/// A validated request, its image already at the model's resolution.
#[derive(Clone, Debug, PartialEq)]
pub struct InferRequest {
    /// RGB8, `image_size × image_size`, row-major HWC.
    pub rgb: Vec<u8>,
    /// `observation/prev_image` at the model's resolution, where the request holds one.
    pub prev_rgb: Option<Vec<u8>>,
    pub state: EgoState,
    pub command: Command,
    pub noise_seed: Option<u64>,
}

/// Why a request was refused; the text goes back to the client in an error frame.
#[derive(Debug, PartialEq, thiserror::Error)]
pub enum RequestError {
    #[error("the request is not valid msgpack: {0}")]
    NotMsgpack(String),
    #[error("the request is not valid msgpack within the server's limits (checked before decoding): {0}")]
    Structure(String),
    #[error("the request must be a msgpack map of observations, got {0}")]
    NotAMap(&'static str),
    #[error("missing key `{0}` (a request holds `observation/image`, `observation/state` and `prompt`)")]
    Missing(&'static str),
    #[error("`{key}` must be a numpy array (openpi msgpack_numpy encoding): {source}")]
    NotAnArray { key: &'static str, source: NdArrayError },
    #[error("`{key}` must be uint8, got dtype {dtype}. HINT: send the camera frame as np.uint8 H×W×3")]
    ImageDtype { key: &'static str, dtype: &'static str },
    #[error("`{key}` must have shape H×W×3 with H, W > 0, got {shape:?}")]
    ImageShape { key: &'static str, shape: Vec<usize> },
    #[error("`observation/prev_image` must have the shape of `observation/image` ({now:?}), got {prev:?}")]
    PrevImageShape { now: Vec<usize>, prev: Vec<usize> },
    #[error(
        "`observation/state` must be float32, got dtype {0}. HINT: np.asarray(state, dtype=np.float32), fields {fields:?}",
        fields = EgoState::FIELDS
    )]
    StateDtype(&'static str),
    #[error("`observation/state` must have shape [{n}] (fields {fields:?}), got {0:?}", n = EgoState::FIELDS.len(), fields = EgoState::FIELDS)]
    StateShape(Vec<usize>),
    #[error("`observation/state` field {field} is not finite ({value})")]
    StateNotFinite { field: &'static str, value: f32 },
    #[error("`observation/state` field {field} = {value:e} is outside the physically possible [{lo}, {hi}]")]
    StateOutOfRange { field: &'static str, value: f32, lo: f32, hi: f32 },
    #[error("`prompt` must be a string (the navigation command), got {0}")]
    PromptType(&'static str),
    #[error("unknown command {0:?} in `prompt`; expected one of: {list}", list = command_list())]
    UnknownCommand(String),
    #[error("`noise_seed` must be a non-negative integer, got {0}")]
    NoiseSeed(String),
}

/// What a car can physically report, per `EgoState::FIELDS` entry: speed (m/s; a little
/// reversing), acceleration (m/s², ±2 g), curvature (1/m: a 1 m radius), yaw rate (rad/s). The
/// data sets' rows are checked against the same speed range (`pidrive_data`); a state outside
/// these is a sensor or client bug, and the model's answer to it would mean nothing.
pub const STATE_RANGES: [(f32, f32); 4] = [(-1.0, 70.0), (-20.0, 20.0), (-1.0, 1.0), (-5.0, 5.0)];

fn command_list() -> String {
    Command::ALL.iter().map(|c| format!("{:?}", c.as_str())).collect::<Vec<_>>().join(", ")
}

fn kind(v: &Value) -> &'static str {
    match v {
        Value::Nil => "nil",
        Value::Boolean(_) => "a bool",
        Value::Integer(_) => "an integer",
        Value::F32(_) | Value::F64(_) => "a float",
        Value::String(_) => "a string",
        Value::Binary(_) => "bytes",
        Value::Array(_) => "an array",
        Value::Map(_) => "a map",
        Value::Ext(..) => "an extension value",
    }
}

fn get<'a>(map: &'a [(Value, Value)], key: &str) -> Option<&'a Value> {
    map.iter()
        .find(|(k, _)| k.as_str() == Some(key) || matches!(k, Value::Binary(b) if b == key.as_bytes()))
        .map(|(_, v)| v)
}

/// Decodes and validates one request; the image is resized to `image_size` (bilinear).
pub fn parse_request(bytes: &[u8], image_size: usize) -> Result<InferRequest, RequestError> {
    crate::msgpack_limits::check_structure(bytes).map_err(RequestError::Structure)?;
    let value = rmpv::decode::read_value(&mut &bytes[..]).map_err(|e| RequestError::NotMsgpack(e.to_string()))?;
    let Value::Map(map) = &value else { return Err(RequestError::NotAMap(kind(&value))) };
    let array = |key: &'static str| -> Result<NdArray, RequestError> {
        let v = get(map, key).ok_or(RequestError::Missing(key))?;
        NdArray::decode(v).map_err(|source| RequestError::NotAnArray { key, source })
    };

    let image = array(IMAGE_KEY)?;
    let rgb = camera_frame(&image, IMAGE_KEY, image_size)?;
    let prev_rgb = match get(map, PREV_IMAGE_KEY) {
        None | Some(Value::Nil) => None,
        Some(_) => {
            let prev = array(PREV_IMAGE_KEY)?;
            let frame = camera_frame(&prev, PREV_IMAGE_KEY, image_size)?;
            if prev.shape != image.shape {
                return Err(RequestError::PrevImageShape { now: image.shape, prev: prev.shape });
            }
            Some(frame)
        }
    };

    let state = array(STATE_KEY)?;
    if state.dtype != DType::F32 {
        return Err(RequestError::StateDtype(state.dtype.numpy_str()));
    }
    if state.shape != [EgoState::FIELDS.len()] {
        return Err(RequestError::StateShape(state.shape));
    }
    let values = state.to_f32().expect("f32");
    for ((field, &value), (lo, hi)) in EgoState::FIELDS.iter().zip(&values).zip(STATE_RANGES) {
        if !value.is_finite() {
            return Err(RequestError::StateNotFinite { field, value });
        }
        if !(lo..=hi).contains(&value) {
            return Err(RequestError::StateOutOfRange { field, value, lo, hi });
        }
    }
    let state = EgoState::from_array([values[0] as f64, values[1] as f64, values[2] as f64, values[3] as f64]);

    let prompt = get(map, PROMPT_KEY).ok_or(RequestError::Missing(PROMPT_KEY))?;
    let Some(text) = prompt.as_str() else { return Err(RequestError::PromptType(kind(prompt))) };
    let command = text.parse::<Command>().map_err(|_| RequestError::UnknownCommand(text.to_string()))?;

    let noise_seed = match get(map, NOISE_SEED_KEY) {
        None | Some(Value::Nil) => None,
        Some(v) => Some(parse_seed(v)?),
    };
    Ok(InferRequest { rgb, prev_rgb, state, command, noise_seed })
}

/// A camera frame of a request (uint8 H×W×3), resized to `image_size` (bilinear).
fn camera_frame(image: &NdArray, key: &'static str, image_size: usize) -> Result<Vec<u8>, RequestError> {
    if image.dtype != DType::U8 {
        return Err(RequestError::ImageDtype { key, dtype: image.dtype.numpy_str() });
    }
    let &[h, w, 3] = image.shape.as_slice() else {
        return Err(RequestError::ImageShape { key, shape: image.shape.clone() });
    };
    if h == 0 || w == 0 {
        return Err(RequestError::ImageShape { key, shape: image.shape.clone() });
    }
    Ok(pidrive_core::image::resize_rgb(w as u32, h as u32, &image.data, image_size))
}

/// A plain msgpack integer, or a numpy integer scalar (`__npgeneric__`).
fn parse_seed(v: &Value) -> Result<u64, RequestError> {
    if let Some(s) = v.as_u64() {
        return Ok(s);
    }
    if let Value::Map(m) = v
        && get(m, "__npgeneric__").is_some()
        && let Some(s) = get(m, "data").and_then(Value::as_u64)
    {
        return Ok(s);
    }
    Err(RequestError::NoiseSeed(v.to_string()))
}

/// Timings of one request, in the reply's `server_timing` map.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Timing {
    /// The batched model call this request was part of (observation → physical actions, the
    /// work finished: tensors read back), ms.
    pub infer_ms: f64,
    /// Waiting in the queue for the inference worker, ms.
    pub queue_ms: f64,
    /// From the request frame's arrival to the encoded reply, ms.
    pub total_ms: f64,
    /// Requests in that model call.
    pub batch_size: usize,
    /// openpi's `prev_total_ms`: the previous round on this connection, receive to sent, ms.
    pub prev_total_ms: Option<f64>,
}

/// The reply map: `actions` (H×2 float32, physical), `trajectory` (H×3 float32: x, y, heading in
/// the t0 frame), `noise_seed`, `server_timing`.
pub fn encode_reply(actions: &[[f64; 2]], trajectory: &[Pose2], noise_seed: u64, timing: &Timing) -> Vec<u8> {
    let flat: Vec<f32> = actions.iter().flat_map(|a| [a[0] as f32, a[1] as f32]).collect();
    let traj: Vec<f32> = trajectory.iter().flat_map(|p| [p.x as f32, p.y as f32, p.heading as f32]).collect();
    let mut server_timing = vec![
        (Value::from("infer_ms"), Value::F64(timing.infer_ms)),
        (Value::from("queue_ms"), Value::F64(timing.queue_ms)),
        (Value::from("total_ms"), Value::F64(timing.total_ms)),
        (Value::from("batch_size"), Value::from(timing.batch_size as u64)),
    ];
    if let Some(prev) = timing.prev_total_ms {
        server_timing.push((Value::from("prev_total_ms"), Value::F64(prev)));
    }
    let reply = Value::Map(vec![
        (Value::from("actions"), NdArray::from_f32(vec![actions.len(), 2], &flat).encode()),
        (Value::from("trajectory"), NdArray::from_f32(vec![trajectory.len(), 3], &traj).encode()),
        (Value::from(NOISE_SEED_KEY), Value::from(noise_seed)),
        (Value::from("server_timing"), Value::Map(server_timing)),
    ]);
    to_bytes(&reply)
}

pub fn to_bytes(value: &Value) -> Vec<u8> {
    let mut buf = Vec::new();
    rmpv::encode::write_value(&mut buf, value).expect("writing to a Vec cannot fail");
    buf
}

/// What the server says about itself and its model, sent once on connect.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelInfo {
    /// `debug`, `tiny`, `small`, `pi05`, or `custom`.
    pub preset: String,
    pub image_size: usize,
    /// Camera frames the policy reads: 1, or 2 (`observation/prev_image` too).
    pub num_images: usize,
    pub action_horizon: usize,
    pub action_dim: usize,
    pub num_steps: usize,
    /// The sampling temperature (`Policy::noise_scale`).
    pub noise_scale: f32,
    pub parameters: usize,
    pub norm_stats_id: String,
    /// The checkpoint directory, or `None` for random weights.
    pub checkpoint: Option<String>,
}

/// Server-side limits the client may want to know.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Limits {
    pub max_message_bytes: usize,
    pub max_batch: usize,
    pub queue_capacity: usize,
    pub max_clients: usize,
}

/// The metadata map (openpi sends the policy's metadata dict; ours describes the driving policy).
pub fn metadata(info: &ModelInfo, limits: &Limits) -> Value {
    let strings = |v: &[&str]| Value::Array(v.iter().map(|s| Value::from(*s)).collect());
    let commands: Vec<&str> = Command::ALL.iter().map(|c| c.as_str()).collect();
    Value::Map(vec![
        (Value::from("server"), Value::from("pidrive-serve")),
        (Value::from("version"), Value::from(env!("CARGO_PKG_VERSION"))),
        (Value::from("preset"), Value::from(info.preset.as_str())),
        (Value::from("action_space"), Value::from("unicycle_accel_curvature")),
        (Value::from("dt_s"), Value::F64(DT_S)),
        (Value::from("horizon"), Value::from(info.action_horizon as u64)),
        (Value::from("action_dim"), Value::from(info.action_dim as u64)),
        (Value::from("action_channels"), strings(&ACTION_CHANNELS)),
        (Value::from("trajectory_channels"), strings(&TRAJECTORY_CHANNELS)),
        (Value::from("commands"), strings(&commands)),
        (Value::from("state_fields"), strings(&EgoState::FIELDS)),
        (Value::from("norm_stats_id"), Value::from(info.norm_stats_id.as_str())),
        (Value::from("image_size"), Value::from(info.image_size as u64)),
        (Value::from("image_key"), Value::from(IMAGE_KEY)),
        (Value::from("num_images"), Value::from(info.num_images as u64)),
        (Value::from("prev_image_key"), Value::from(PREV_IMAGE_KEY)),
        (Value::from("state_key"), Value::from(STATE_KEY)),
        (Value::from("prompt_key"), Value::from(PROMPT_KEY)),
        (Value::from("num_steps"), Value::from(info.num_steps as u64)),
        (Value::from("noise_scale"), Value::F64(info.noise_scale as f64)),
        (Value::from("parameters"), Value::from(info.parameters as u64)),
        (Value::from("random_weights"), Value::Boolean(info.checkpoint.is_none())),
        (Value::from("checkpoint"), info.checkpoint.as_deref().map_or(Value::Nil, Value::from)),
        (Value::from("max_message_bytes"), Value::from(limits.max_message_bytes as u64)),
        (Value::from("max_batch"), Value::from(limits.max_batch as u64)),
        (Value::from("queue_capacity"), Value::from(limits.queue_capacity as u64)),
        (Value::from("max_clients"), Value::from(limits.max_clients as u64)),
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(image: NdArray, state: NdArray, prompt: Value) -> Vec<u8> {
        to_bytes(&Value::Map(vec![
            (Value::from(IMAGE_KEY), image.encode()),
            (Value::from(STATE_KEY), state.encode()),
            (Value::from(PROMPT_KEY), prompt),
        ]))
    }

    fn image(h: usize, w: usize) -> NdArray {
        NdArray { dtype: DType::U8, shape: vec![h, w, 3], data: vec![128; h * w * 3] }
    }

    fn state(v: [f32; 4]) -> NdArray {
        NdArray::from_f32(vec![4], &v)
    }

    #[test]
    fn a_good_request_is_resized_and_parsed() {
        let r = parse_request(&request(image(48, 80), state([5.0, 0.1, 0.0, 0.0]), "turn_left".into()), 16).unwrap();
        assert_eq!(r.rgb.len(), 16 * 16 * 3);
        assert_eq!(r.command, Command::TurnLeft);
        assert_eq!(r.state.speed_mps, 5.0);
        assert_eq!(r.noise_seed, None);
    }

    #[test]
    fn bad_requests_say_what_is_wrong() {
        let good_state = state([5.0, 0.0, 0.0, 0.0]);
        let err = |bytes: Vec<u8>| parse_request(&bytes, 16).unwrap_err();
        let f32_image = NdArray::from_f32(vec![2, 2, 3], &[0.0; 12]);
        assert_eq!(
            err(request(f32_image, good_state.clone(), "drive".into())),
            RequestError::ImageDtype { key: IMAGE_KEY, dtype: "<f4" }
        );
        let flat = NdArray { dtype: DType::U8, shape: vec![4, 12], data: vec![0; 48] };
        assert_eq!(
            err(request(flat, good_state.clone(), "drive".into())).to_string(),
            "`observation/image` must have shape H×W×3 with H, W > 0, got [4, 12]"
        );
        assert_eq!(
            err(request(image(4, 4), state([5.0, f32::NAN, 0.0, 0.0]), "drive".into())).to_string(),
            "`observation/state` field accel_mps2 is not finite (NaN)"
        );
        let msg = err(request(image(4, 4), good_state.clone(), "fly".into())).to_string();
        assert!(msg.contains("\"fly\"") && msg.contains("\"change lane left\""), "{msg}");
        let f64_state = NdArray { dtype: DType::F64, shape: vec![4], data: vec![0; 32] };
        assert!(err(request(image(4, 4), f64_state, "drive".into())).to_string().contains("float32"));
        assert_eq!(err(request(image(4, 4), state([0.0; 4]), Value::from(3))), RequestError::PromptType("an integer"));
        assert!(matches!(err(vec![0x85, 0xa1]), RequestError::Structure(_)));
        // Finite but impossible states are refused, naming the field and the range.
        for (bad, field) in [
            ([1e20, 0.0, 0.0, 0.0], "speed_mps"),
            ([-50.0, 0.0, 0.0, 0.0], "speed_mps"),
            ([5.0, 0.0, 3.0, 0.0], "curvature_per_m"),
        ] {
            let msg = err(request(image(4, 4), state(bad), "drive".into())).to_string();
            assert!(msg.contains(field) && msg.contains("physically possible"), "{msg}");
        }
        // A shape whose byte count overflows is an error, not a panic or a wrapped size.
        let huge = NdArray { dtype: DType::U8, shape: vec![1 << 32, 1 << 32, 3], data: Vec::new() };
        let msg = err(request(huge, good_state.clone(), "drive".into())).to_string();
        assert!(msg.contains("more elements than this machine can address"), "{msg}");
        assert_eq!(err(to_bytes(&Value::from(1))), RequestError::NotAMap("an integer"));
    }

    fn with_prev(prev: NdArray) -> Vec<u8> {
        to_bytes(&Value::Map(vec![
            (Value::from(IMAGE_KEY), image(48, 80).encode()),
            (Value::from(PREV_IMAGE_KEY), prev.encode()),
            (Value::from(STATE_KEY), state([5.0, 0.0, 0.0, 0.0]).encode()),
            (Value::from(PROMPT_KEY), "drive".into()),
        ]))
    }

    #[test]
    fn the_earlier_frame_is_optional_and_checked_like_the_first() {
        let mut prev = image(48, 80);
        prev.data.fill(7);
        let r = parse_request(&with_prev(prev), 16).unwrap();
        assert_eq!(r.prev_rgb, Some(vec![7; 16 * 16 * 3]));
        assert_eq!(r.rgb, vec![128; 16 * 16 * 3]);
        assert_eq!(
            parse_request(&request(image(4, 4), state([5.0, 0.0, 0.0, 0.0]), "drive".into()), 16).unwrap().prev_rgb,
            None
        );
        let err = |bytes: Vec<u8>| parse_request(&bytes, 16).unwrap_err().to_string();
        assert_eq!(
            err(with_prev(NdArray::from_f32(vec![2, 2, 3], &[0.0; 12]))),
            "`observation/prev_image` must be uint8, got dtype <f4. HINT: send the camera frame as np.uint8 H×W×3"
        );
        let msg = err(with_prev(image(24, 40)));
        assert!(msg.contains("must have the shape of `observation/image` ([48, 80, 3])"), "{msg}");
    }
}
