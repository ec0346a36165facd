//! openpi-client's `msgpack_numpy`: a numpy array travels as a msgpack map with *binary* keys
//! `__ndarray__` (true), `data` (raw little-endian bytes), `dtype` (numpy's `dtype.str`, e.g.
//! `<f4`) and `shape` (an array of ints) — `openpi_client/msgpack_numpy.py::pack_array`.

use rmpv::Value;

/// The dtypes the protocol carries for us.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DType {
    F32,
    F64,
    U8,
    I32,
    I64,
    Bool,
}

impl DType {
    pub fn numpy_str(self) -> &'static str {
        match self {
            DType::F32 => "<f4",
            DType::F64 => "<f8",
            DType::U8 => "|u1",
            DType::I32 => "<i4",
            DType::I64 => "<i8",
            DType::Bool => "|b1",
        }
    }

    pub fn item_size(self) -> usize {
        match self {
            DType::F32 | DType::I32 => 4,
            DType::F64 | DType::I64 => 8,
            DType::U8 | DType::Bool => 1,
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        [DType::F32, DType::F64, DType::U8, DType::I32, DType::I64, DType::Bool]
            .into_iter()
            .find(|d| d.numpy_str() == s)
    }
}

/// A decoded numpy array: dtype, shape and raw bytes (C order, little endian).
#[derive(Clone, Debug, PartialEq)]
pub struct NdArray {
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

#[derive(Debug, PartialEq, thiserror::Error)]
pub enum NdArrayError {
    #[error("not an ndarray map (no binary key `__ndarray__`)")]
    NotAnArray,
    #[error("ndarray field `{0}` is missing or has the wrong msgpack type")]
    Field(&'static str),
    #[error("unsupported dtype {0:?} (supported: <f4 <f8 |u1 <i4 <i8 |b1)")]
    DType(String),
    #[error("ndarray shape {0:?} has more elements than this machine can address")]
    Overflow(Vec<usize>),
    #[error("ndarray of shape {shape:?} and dtype {dtype} needs {need} bytes, got {got}")]
    Size { shape: Vec<usize>, dtype: &'static str, need: usize, got: usize },
}

impl NdArray {
    pub fn from_f32(shape: Vec<usize>, values: &[f32]) -> Self {
        assert_eq!(shape.iter().product::<usize>(), values.len(), "shape does not match the values");
        Self { dtype: DType::F32, shape, data: values.iter().flat_map(|v| v.to_le_bytes()).collect() }
    }

    /// The values as f32 (f32 and f64 arrays; f64 is narrowed).
    pub fn to_f32(&self) -> Option<Vec<f32>> {
        match self.dtype {
            DType::F32 => {
                Some(self.data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
            }
            DType::F64 => {
                Some(self.data.chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().unwrap()) as f32).collect())
            }
            _ => None,
        }
    }

    pub fn encode(&self) -> Value {
        Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (Value::Binary(b"data".to_vec()), Value::Binary(self.data.clone())),
            (Value::Binary(b"dtype".to_vec()), Value::String(self.dtype.numpy_str().into())),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(self.shape.iter().map(|&d| Value::from(d as u64)).collect()),
            ),
        ])
    }

    pub fn decode(value: &Value) -> Result<Self, NdArrayError> {
        let Value::Map(entries) = value else { return Err(NdArrayError::NotAnArray) };
        let get = |key: &[u8]| {
            entries
                .iter()
                .find(|(k, _)| {
                    matches!(k, Value::Binary(b) if b == key) || k.as_str().is_some_and(|s| s.as_bytes() == key)
                })
                .map(|(_, v)| v)
        };
        if get(b"__ndarray__").is_none() {
            return Err(NdArrayError::NotAnArray);
        }
        let data = match get(b"data") {
            Some(Value::Binary(b)) => b.clone(),
            _ => return Err(NdArrayError::Field("data")),
        };
        let dtype_str = match get(b"dtype") {
            Some(Value::String(s)) => s.as_str().unwrap_or_default().to_string(),
            Some(Value::Binary(b)) => String::from_utf8_lossy(b).into_owned(),
            _ => return Err(NdArrayError::Field("dtype")),
        };
        let dtype = DType::parse(&dtype_str).ok_or(NdArrayError::DType(dtype_str))?;
        let shape = match get(b"shape") {
            Some(Value::Array(a)) => a
                .iter()
                .map(|d| d.as_u64().map(|d| d as usize))
                .collect::<Option<Vec<_>>>()
                .ok_or(NdArrayError::Field("shape"))?,
            _ => return Err(NdArrayError::Field("shape")),
        };
        // Checked: a shape such as 2³² × 2³² × 3 must be an error, not a wrapped product.
        let need = shape
            .iter()
            .try_fold(dtype.item_size(), |n, &d| n.checked_mul(d))
            .ok_or_else(|| NdArrayError::Overflow(shape.clone()))?;
        if need != data.len() {
            return Err(NdArrayError::Size { shape, dtype: dtype.numpy_str(), need, got: data.len() });
        }
        Ok(Self { dtype, shape, data })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `openpi_client.msgpack_numpy.packb({'a': np.arange(3, dtype=np.float32)}).hex()`, produced
    /// with openpi-client 0.1.2 on this machine.
    const OPENPI_GOLDEN: &str = "81a16184c40b5f5f6e6461727261795f5fc3c40464617461c40c000000000000803f00000040c4056474797065a33c6634c40573686170659103";

    fn hex(bytes: &[u8]) -> String {
        bytes.iter().map(|b| format!("{b:02x}")).collect()
    }

    #[test]
    fn encodes_byte_for_byte_like_openpi_client() {
        let msg = Value::Map(vec![(Value::from("a"), NdArray::from_f32(vec![3], &[0.0, 1.0, 2.0]).encode())]);
        let mut buf = Vec::new();
        rmpv::encode::write_value(&mut buf, &msg).unwrap();
        assert_eq!(hex(&buf), OPENPI_GOLDEN);
    }

    #[test]
    fn decodes_openpi_client_bytes() {
        let bytes: Vec<u8> = (0..OPENPI_GOLDEN.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&OPENPI_GOLDEN[i..i + 2], 16).unwrap())
            .collect();
        let msg = rmpv::decode::read_value(&mut bytes.as_slice()).unwrap();
        let arr = NdArray::decode(&msg.as_map().unwrap()[0].1).unwrap();
        assert_eq!(arr.shape, vec![3]);
        assert_eq!(arr.to_f32().unwrap(), vec![0.0, 1.0, 2.0]);
    }

    #[test]
    fn rejects_a_size_mismatch_and_unknown_dtypes() {
        let mut arr = NdArray::from_f32(vec![2, 2], &[1.0; 4]).encode();
        if let Value::Map(m) = &mut arr {
            m[1].1 = Value::Binary(vec![0; 12]);
        }
        assert!(matches!(NdArray::decode(&arr), Err(NdArrayError::Size { need: 16, got: 12, .. })));
        let mut arr = NdArray::from_f32(vec![1], &[1.0]).encode();
        if let Value::Map(m) = &mut arr {
            m[2].1 = Value::from("<c8");
        }
        assert_eq!(NdArray::decode(&arr), Err(NdArrayError::DType("<c8".into())));
        assert_eq!(NdArray::decode(&Value::from(3)), Err(NdArrayError::NotAnArray));
    }
}
