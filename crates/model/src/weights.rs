//! Weight sources and sinks in the LeRobot/openpi PyTorch layout.
//!
//! `Weights` is either a safetensors file (every tensor read once, shapes checked, every key
//! used or reported) or a seeded random initialiser; modules build themselves from a `Vb`
//! (a prefixed view, candle's `vb.pp("…")`), so the Rust module tree mirrors the checkpoint keys.
//! Parameter ids are a hash of the key, so optimiser state survives a save and reload.
//!
//! Layout conventions: PyTorch `Linear.weight` is `[out, in]`; ours is `[in, out]` (burn's), so
//! linear weights are transposed at this boundary and nowhere else.

use burn::module::{Param, ParamId};
use burn::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::cell::RefCell;
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("reading {path}: {message}")]
    Io { path: String, message: String },
    #[error("{key}: checkpoint shape {found:?}, model expects {expected:?}")]
    Shape { key: String, expected: Vec<usize>, found: Vec<usize> },
    #[error("{key}: unsupported dtype {dtype} (F32, F16, BF16 are read)")]
    DType { key: String, dtype: String },
    #[error("invalid model config: {0}")]
    Config(String),
    #[error("checkpoint does not match the model:\n  missing ({}): {}\n  unexpected ({}): {}", missing.len(), preview(missing), unexpected.len(), preview(unexpected))]
    Mismatch { missing: Vec<String>, unexpected: Vec<String> },
}

fn preview(keys: &[String]) -> String {
    let mut s = keys.iter().take(12).cloned().collect::<Vec<_>>().join(", ");
    if keys.len() > 12 {
        s.push_str(&format!(", … ({} more)", keys.len() - 12));
    }
    s
}

/// How random initialisation draws a tensor.
#[derive(Clone, Copy, Debug)]
pub enum Init {
    /// U(−1/√fan_in, 1/√fan_in) (PyTorch's Linear default).
    FanIn(usize),
    Normal(f64),
    Zeros,
    Ones,
}

/// Tensors by checkpoint key: shape and values (f32, row-major).
pub type TensorMap = BTreeMap<String, (Vec<usize>, Vec<f32>)>;

enum Source {
    File(TensorMap),
    /// `all`: ignore the structural init (zero gates, unit norms) and draw every tensor
    /// ~ U(±1/√fan_in) — for tests, where zero adaRMS gates would hide bugs.
    Random {
        rng: Box<RefCell<ChaCha8Rng>>,
        all: bool,
    },
}

pub struct Weights {
    source: Source,
    /// Keys under these prefixes that the file lacks are drawn from `fallback` (re-initialised
    /// layers, e.g. action projections for a new action space).
    reinit: Vec<String>,
    fallback: Option<RefCell<ChaCha8Rng>>,
    pub device: Device,
    used: RefCell<BTreeSet<String>>,
    missing: RefCell<Vec<String>>,
    /// Keys a file may hold that nothing reads (`ignoring`).
    ignorable: Vec<String>,
}

/// FNV-1a of the key: a stable parameter id.
pub fn param_id(key: &str) -> ParamId {
    ParamId::from(pidrive_core::fnv1a(key.as_bytes()))
}

pub fn read_safetensors(path: &Path) -> Result<TensorMap, WeightsError> {
    let io = |m: String| WeightsError::Io { path: path.display().to_string(), message: m };
    let bytes = std::fs::read(path).map_err(|e| io(e.to_string()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| io(format!("not a safetensors file: {e}")))?;
    let mut map = BTreeMap::new();
    for (name, view) in st.tensors() {
        let data = view.data();
        let values: Vec<f32> = match view.dtype() {
            safetensors::Dtype::F32 => {
                data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
            }
            safetensors::Dtype::BF16 => {
                data.chunks_exact(2).map(|b| f32::from_bits((u16::from_le_bytes([b[0], b[1]]) as u32) << 16)).collect()
            }
            safetensors::Dtype::F16 => {
                data.chunks_exact(2).map(|b| f16_to_f32(u16::from_le_bytes([b[0], b[1]]))).collect()
            }
            safetensors::Dtype::I64 => {
                data.chunks_exact(8).map(|b| i64::from_le_bytes(b.try_into().unwrap()) as f32).collect()
            }
            safetensors::Dtype::U8 => data.iter().map(|b| *b as f32).collect(),
            safetensors::Dtype::BOOL => data.iter().map(|b| *b as f32).collect(),
            other => return Err(WeightsError::DType { key: name, dtype: format!("{other:?}") }),
        };
        map.insert(name, (view.shape().to_vec(), values));
    }
    Ok(map)
}

fn f16_to_f32(h: u16) -> f32 {
    let sign = ((h >> 15) as u32) << 31;
    let exp = ((h >> 10) & 0x1f) as i32;
    let frac = (h & 0x3ff) as u32;
    let bits = match exp {
        0 if frac == 0 => sign,
        0 => {
            // Subnormal: renormalise.
            let mut e = -14;
            let mut f = frac;
            while f & 0x400 == 0 {
                f <<= 1;
                e -= 1;
            }
            sign | (((e + 127) as u32) << 23) | ((f & 0x3ff) << 13)
        }
        31 => sign | 0x7f80_0000 | (frac << 13),
        _ => sign | (((exp - 15 + 127) as u32) << 23) | (frac << 13),
    };
    f32::from_bits(bits)
}

impl Weights {
    /// A safetensors file; every key must be read (see `finish`) unless marked with `ignoring`.
    pub fn from_file(path: &Path, device: &Device) -> Result<Self, WeightsError> {
        Ok(Self::from_map(read_safetensors(path)?, device))
    }

    pub fn from_map(map: TensorMap, device: &Device) -> Self {
        Self {
            source: Source::File(map),
            reinit: vec![],
            fallback: None,
            device: device.clone(),
            used: Default::default(),
            missing: Default::default(),
            ignorable: vec![],
        }
    }

    /// A tensor a checkpoint may store under either of two names: `alias` is read as `canonical`
    /// when the file lacks `canonical` (and is otherwise left unread: mark it with `ignoring`).
    pub fn with_alias(mut self, canonical: &str, alias: &str) -> Self {
        if let Source::File(map) = &mut self.source
            && !map.contains_key(canonical)
            && let Some(v) = map.remove(alias)
        {
            map.insert(canonical.to_string(), v);
        }
        self
    }

    /// Keys a file may hold that the model does not read (`finish` does not report them).
    pub fn ignoring(mut self, keys: &[&str]) -> Self {
        self.ignorable.extend(keys.iter().map(|k| k.to_string()));
        self
    }

    /// Keys under `prefixes` that the file lacks are drawn at random (seeded) instead of missing.
    pub fn reinit(mut self, prefixes: &[&str], seed: u64) -> Self {
        self.reinit = prefixes.iter().map(|p| p.to_string()).collect();
        self.fallback = Some(RefCell::new(ChaCha8Rng::seed_from_u64(seed)));
        self
    }

    pub fn random(seed: u64, device: &Device) -> Self {
        Self::random_with(seed, device, false)
    }

    /// Every tensor random, gates and norms included (tests and benchmarks).
    pub fn random_all(seed: u64, device: &Device) -> Self {
        Self::random_with(seed, device, true)
    }

    fn random_with(seed: u64, device: &Device, all: bool) -> Self {
        Self {
            source: Source::Random { rng: Box::new(RefCell::new(ChaCha8Rng::seed_from_u64(seed))), all },
            reinit: vec![],
            fallback: None,
            device: device.clone(),
            used: Default::default(),
            missing: Default::default(),
            ignorable: vec![],
        }
    }

    pub fn root(&self) -> Vb<'_> {
        Vb { weights: self, prefix: String::new() }
    }

    /// Raw values of `key` in checkpoint layout (`None` when absent or random).
    fn take(&self, key: &str, shape: &[usize], init: Init) -> Result<Vec<f32>, WeightsError> {
        match &self.source {
            Source::File(map) => match map.get(key) {
                Some((found, values)) => {
                    if found.as_slice() != shape {
                        return Err(WeightsError::Shape {
                            key: key.into(),
                            expected: shape.to_vec(),
                            found: found.clone(),
                        });
                    }
                    self.used.borrow_mut().insert(key.to_string());
                    Ok(values.clone())
                }
                None if self.reinit.iter().any(|p| key.starts_with(p.as_str())) => {
                    let rng = self.fallback.as_ref().expect("reinit has a generator");
                    Ok(draw(&mut rng.borrow_mut(), shape.iter().product(), init))
                }
                None => {
                    self.missing.borrow_mut().push(key.to_string());
                    Ok(vec![0.0; shape.iter().product()])
                }
            },
            Source::Random { rng, all } => {
                let init =
                    if *all { Init::FanIn(if shape.len() > 1 { shape[shape.len() - 1] } else { 16 }) } else { init };
                Ok(draw(&mut rng.borrow_mut(), shape.iter().product(), init))
            }
        }
    }

    /// Checks that every checkpoint key was used and nothing was missing.
    pub fn finish(&self) -> Result<(), WeightsError> {
        let Source::File(map) = &self.source else { return Ok(()) };
        let used = self.used.borrow();
        let unexpected: Vec<String> =
            map.keys().filter(|k| !used.contains(*k) && !self.ignorable.contains(k)).cloned().collect();
        let missing = self.missing.borrow().clone();
        if missing.is_empty() && unexpected.is_empty() {
            Ok(())
        } else {
            Err(WeightsError::Mismatch { missing, unexpected })
        }
    }
}

fn draw(rng: &mut ChaCha8Rng, n: usize, init: Init) -> Vec<f32> {
    match init {
        Init::Zeros => vec![0.0; n],
        Init::Ones => vec![1.0; n],
        Init::FanIn(fan_in) => {
            let b = 1.0 / (fan_in.max(1) as f64).sqrt();
            (0..n).map(|_| rng.random_range(-b..b) as f32).collect()
        }
        Init::Normal(std) => (0..n)
            .map(|_| {
                // Box–Muller.
                let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-12), rng.random());
                (std * (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
            })
            .collect(),
    }
}

/// A prefixed view of `Weights`.
#[derive(Clone)]
pub struct Vb<'a> {
    weights: &'a Weights,
    prefix: String,
}

impl<'a> Vb<'a> {
    pub fn pp(&self, name: impl AsRef<str>) -> Vb<'a> {
        let name = name.as_ref();
        let prefix = if self.prefix.is_empty() { name.to_string() } else { format!("{}.{name}", self.prefix) };
        Vb { weights: self.weights, prefix }
    }

    pub fn key(&self, name: &str) -> String {
        if self.prefix.is_empty() { name.to_string() } else { format!("{}.{name}", self.prefix) }
    }

    pub fn device(&self) -> &Device {
        &self.weights.device
    }

    /// A parameter in checkpoint layout.
    pub fn param<const D: usize>(
        &self,
        name: &str,
        shape: [usize; D],
        init: Init,
    ) -> Result<Param<Tensor<D>>, WeightsError> {
        let key = self.key(name);
        let values = self.weights.take(&key, &shape, init)?;
        let t = Tensor::<D>::from_data(TensorData::new(values, shape), &self.weights.device);
        let mut p = Param::from_tensor(t);
        p.id = param_id(&key);
        Ok(p)
    }

    /// A PyTorch `[out, in]` linear weight, stored transposed as `[in, out]`.
    pub fn linear_weight(
        &self,
        name: &str,
        d_in: usize,
        d_out: usize,
        init: Init,
    ) -> Result<Param<Tensor<2>>, WeightsError> {
        let key = self.key(name);
        let values = self.weights.take(&key, &[d_out, d_in], init)?;
        // Transposed on the host so the stored tensor is contiguous: a strided view would be
        // re-packed by every matmul.
        let mut t_values = vec![0f32; values.len()];
        for o in 0..d_out {
            for i in 0..d_in {
                t_values[i * d_out + o] = values[o * d_in + i];
            }
        }
        let t = Tensor::<2>::from_data(TensorData::new(t_values, [d_in, d_out]), &self.weights.device);
        let mut p = Param::from_tensor(t);
        p.id = param_id(&key);
        Ok(p)
    }
}

/// Collects tensors for saving, in checkpoint layout.
#[derive(Default)]
pub struct Export {
    pub tensors: TensorMap,
}

impl Export {
    pub fn put<const D: usize>(&mut self, key: String, t: &Tensor<D>) {
        let shape = t.dims().to_vec();
        let values = t.clone().try_into_vec_as::<f32>().expect("float tensor");
        self.tensors.insert(key, (shape, values));
    }

    /// Writes a safetensors file (F32), atomically.
    pub fn save(&self, path: &Path) -> Result<(), WeightsError> {
        let io = |m: String| WeightsError::Io { path: path.display().to_string(), message: m };
        let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = self
            .tensors
            .iter()
            .map(|(k, (s, v))| (k.clone(), s.clone(), v.iter().flat_map(|x| x.to_le_bytes()).collect()))
            .collect();
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = bytes
            .iter()
            .map(|(k, s, b)| {
                (k.clone(), safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b).expect("view"))
            })
            .collect();
        let data = safetensors::serialize(views, None).map_err(|e| io(e.to_string()))?;
        let tmp = path.with_extension("safetensors.tmp");
        std::fs::write(&tmp, data).map_err(|e| io(e.to_string()))?;
        std::fs::rename(&tmp, path).map_err(|e| io(e.to_string()))
    }
}
