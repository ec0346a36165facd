//! Host kernels on the CPU: masked softmax, softmax, tanh-GELU, RMSNorm with its modulation,
//! LayerNorm and RoPE written as loops the compiler vectorises, run in place on a tensor's buffer.
//!
//! burn-flex computes `exp` one element at a time through libm (`__expf_fma` was 18% of `tiny`
//! inference and 13% of a training step), and every elementwise op of a decomposed GELU
//! allocates a tensor of its own. On a tensor without autodiff whose buffer it owns, Flex hands
//! the buffer out and takes it back without a copy (`into_data` / `from_data`), so these kernels
//! cost one pass over the data. On an autodiff device over Flex (training, GRPO, DPO) softmax,
//! GELU, RMSNorm with its modulation, LayerNorm and RoPE run as custom autodiff operations with fused
//! backward passes (`ad`); everything on any other backend is burn's differentiable ops. Matrix
//! products and attention of the inference device are `host_matmul`'s.

use burn::prelude::*;
use burn::tensor::{DType, activation};
use rayon::prelude::*;

/// `exp(x)` for f32, branch-free (Cephes `expf`: x = n·ln2 + r, |r| ≤ ln2/2, a degree-6
/// polynomial in r, 2ⁿ from the exponent bits); relative error ≲ 2e-7 over the finite range,
/// 0 below −87.3 (where the true value is below f32's normal range), saturating at 88.
/// No integer arithmetic that could overflow and no branches, so loops over it vectorise.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    exp_with::<Plain>(x)
}

/// How a kernel body computes `a·b + c`: two roundings in the portable build, one fused
/// multiply-add in the AVX2 + FMA build (Rust never contracts `a * b + c` itself).
trait MulAdd {
    fn mul_add(a: f32, b: f32, c: f32) -> f32;
}

struct Plain;
struct Fused;

impl MulAdd for Plain {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
}

impl MulAdd for Fused {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
}

/// [`exp_f32`] with the body's multiply-add.
#[inline(always)]
fn exp_with<M: MulAdd>(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5·2²³: adding it rounds to the nearest integer n, which then sits in the low mantissa
    // bits (`bits(v) = 0x4B40_0000 + n`), so 2ⁿ's exponent field is one subtraction away.
    const ROUND: f32 = 12_582_912.0;
    let xc = x.clamp(-87.0, 88.0);
    let v = M::mul_add(xc, LOG2E, ROUND);
    let n = v - ROUND;
    let r = M::mul_add(-n, LN2_LO, M::mul_add(-n, LN2_HI, xc));
    let p = 1.987_569_1e-4;
    let p = M::mul_add(p, r, 1.398_199_9e-3);
    let p = M::mul_add(p, r, 8.333_452e-3);
    let p = M::mul_add(p, r, 4.166_579_6e-2);
    let p = M::mul_add(p, r, 1.666_666_5e-1);
    let p = M::mul_add(p, r, 0.5);
    let y = M::mul_add(p, r * r, r + 1.0);
    let scale = f32::from_bits(v.to_bits().wrapping_sub(0x4B40_0000 - 127) << 23);
    if x < -87.3 { 0.0 } else { y * scale }
}

/// Lanes of the explicit reductions (max, sum): eight partial results, so that the compiler
/// vectorises them without reassociating floats itself.
const LANES: usize = 8;

#[inline(always)]
fn row_max<M: MulAdd>(row: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for c in &mut chunks {
        for (a, v) in acc.iter_mut().zip(c) {
            *a = if *v > *a { *v } else { *a };
        }
    }
    let mut m = chunks.remainder().iter().fold(f32::NEG_INFINITY, |m, &v| if v > m { v } else { m });
    for a in acc {
        m = if a > m { a } else { m };
    }
    m
}

/// `row ← exp(row − max)`, returning the sum: a plain map loop (which the loop vectoriser
/// takes) and then a lane-wise sum.
#[inline(always)]
fn exp_shift_sum<M: MulAdd>(row: &mut [f32], max: f32) -> f32 {
    for v in row.iter_mut() {
        *v = exp_with::<M>(*v - max);
    }
    let mut acc = [0.0f32; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for c in &mut chunks {
        for (a, v) in acc.iter_mut().zip(c) {
            *a += *v;
        }
    }
    chunks.remainder().iter().sum::<f32>() + acc.iter().sum::<f32>()
}

/// Softmax of one row in place.
#[inline(always)]
fn softmax_row<M: MulAdd>(row: &mut [f32]) {
    let max = row_max::<M>(row);
    let inv = 1.0 / exp_shift_sum::<M>(row, max);
    for v in row.iter_mut() {
        *v *= inv;
    }
}

/// `scores·scale + bias` then softmax over the last dimension, each row in place. `bias` is one
/// `[Sq·Sk]` block per batch row, shared by that row's heads.
#[inline(always)]
fn scaled_masked_softmax_body<M: MulAdd>(buf: &mut [f32], bias: &[f32], batch: usize, sk: usize, scale: f32) {
    let per_batch = buf.len() / batch;
    let block = bias.len() / batch;
    for (b, chunk) in buf.chunks_exact_mut(per_batch).enumerate() {
        let bias = &bias[b * block..(b + 1) * block];
        for head in chunk.chunks_exact_mut(block) {
            for (row, brow) in head.chunks_exact_mut(sk).zip(bias.chunks_exact(sk)) {
                for (v, m) in row.iter_mut().zip(brow) {
                    *v = M::mul_add(*v, scale, *m);
                }
                softmax_row::<M>(row);
            }
        }
    }
}

#[inline(always)]
fn softmax_rows_body<M: MulAdd>(buf: &mut [f32], n: usize) {
    buf.chunks_exact_mut(n).for_each(softmax_row::<M>);
}

/// `x·σ(2·√(2/π)·(x + 0.044715·x³))` = PyTorch's tanh-GELU, in place.
#[inline(always)]
fn gelu_tanh_body<M: MulAdd>(buf: &mut [f32]) {
    const TWO_SQRT_2_OVER_PI: f32 = 2.0 * 0.797_884_6;
    for v in buf.iter_mut() {
        let x = *v;
        let z = x * M::mul_add(x * x, 0.044715, 1.0) * TWO_SQRT_2_OVER_PI;
        *v = x / (exp_with::<M>(-z) + 1.0);
    }
}

/// `x·rsqrt(mean(x²) + eps)` per row of `d`, then `·(1 + scale) + shift` with the row's batch
/// entry of `scale`/`shift` (`[B·d]` each, or one shared `[d]`; `shift` may be absent), in place.
#[inline(always)]
fn rms_modulate_body<M: MulAdd>(
    buf: &mut [f32],
    d: usize,
    eps: f32,
    scale: &[f32],
    shift: Option<&[f32]>,
    batch: usize,
) {
    let per_batch = buf.len() / batch;
    let shared = scale.len() == d;
    for (b, chunk) in buf.chunks_exact_mut(per_batch).enumerate() {
        let at = if shared { 0 } else { b * d };
        let sc = &scale[at..at + d];
        let sh = shift.map(|s| &s[at..at + d]);
        for row in chunk.chunks_exact_mut(d) {
            let mut acc = [0.0f32; LANES];
            let mut chunks = row.chunks_exact(LANES);
            for c in &mut chunks {
                for (a, v) in acc.iter_mut().zip(c) {
                    *a += v * v;
                }
            }
            let ss = chunks.remainder().iter().map(|v| v * v).sum::<f32>() + acc.iter().sum::<f32>();
            let r = 1.0 / (ss / d as f32 + eps).sqrt();
            match sh {
                Some(sh) => {
                    for ((v, s), h) in row.iter_mut().zip(sc).zip(sh) {
                        *v = *v * r * (s + 1.0) + h;
                    }
                }
                None => {
                    for (v, s) in row.iter_mut().zip(sc) {
                        *v = *v * r * (s + 1.0);
                    }
                }
            }
        }
    }
}

/// RoPE rows of `dh` in place against per-position tables (`[S·Dh]` per batch row).
#[inline(always)]
fn rope_body<M: MulAdd>(buf: &mut [f32], cos: &[f32], sin: &[f32], n: usize, s: usize, dh: usize) {
    let half = dh / 2;
    let mut tmp = vec![0f32; dh];
    for (bi, chunk) in buf.chunks_exact_mut(n * s * dh).enumerate() {
        let (c, sn) = (&cos[bi * s * dh..(bi + 1) * s * dh], &sin[bi * s * dh..(bi + 1) * s * dh]);
        for head in chunk.chunks_exact_mut(s * dh) {
            for ((row, cr), sr) in head.chunks_exact_mut(dh).zip(c.chunks_exact(dh)).zip(sn.chunks_exact(dh)) {
                tmp.copy_from_slice(row);
                let (lo, hi) = row.split_at_mut(half);
                let (tlo, thi) = tmp.split_at(half);
                let (clo, chi) = cr.split_at(half);
                let (slo, shi) = sr.split_at(half);
                for i in 0..half {
                    lo[i] = tlo[i] * clo[i] - thi[i] * slo[i];
                    hi[i] = thi[i] * chi[i] + tlo[i] * shi[i];
                }
            }
        }
    }
}

/// `softmax(row·scale + bias_row)` per row of `sk`, in place (bias empty: none), keeping each
/// row's maximum and 1/Σ so that a backward pass recomputes the same probabilities
/// ([`softmax_recompute_body`]) instead of storing them.
#[inline(always)]
fn softmax_stats_body<M: MulAdd>(
    buf: &mut [f32],
    bias: &[f32],
    sk: usize,
    scale: f32,
    max: &mut [f32],
    inv: &mut [f32],
) {
    for (i, row) in buf.chunks_exact_mut(sk).enumerate() {
        scale_bias_row::<M>(row, bias, i, scale);
        let m = row_max::<M>(row);
        let r = 1.0 / exp_shift_sum::<M>(row, m);
        for v in row.iter_mut() {
            *v *= r;
        }
        (max[i], inv[i]) = (m, r);
    }
}

/// `row ← row·scale + bias_row` (row `i` of `bias`; empty: no bias).
#[inline(always)]
fn scale_bias_row<M: MulAdd>(row: &mut [f32], bias: &[f32], i: usize, scale: f32) {
    if bias.is_empty() {
        row.iter_mut().for_each(|v| *v *= scale);
    } else {
        let n = row.len();
        for (v, b) in row.iter_mut().zip(&bias[i * n..(i + 1) * n]) {
            *v = M::mul_add(*v, scale, *b);
        }
    }
}

/// The probabilities [`softmax_stats_body`] produced, from the same scores and its statistics:
/// the same operations in the same order, so the same values.
#[inline(always)]
fn softmax_recompute_body<M: MulAdd>(buf: &mut [f32], bias: &[f32], sk: usize, scale: f32, max: &[f32], inv: &[f32]) {
    for (i, row) in buf.chunks_exact_mut(sk).enumerate() {
        scale_bias_row::<M>(row, bias, i, scale);
        for v in row.iter_mut() {
            *v = exp_with::<M>(*v - max[i]) * inv[i];
        }
    }
}

/// Softmax's backward to the scaled scores, in place on `dp` (the gradient of the
/// probabilities): `dp ← scale · p ⊙ (dp − dᵢ)` with `dᵢ = Σⱼ p ⊙ dp` per row.
#[inline(always)]
fn softmax_score_grad_body<M: MulAdd>(dp: &mut [f32], p: &[f32], sk: usize, scale: f32) {
    for (g, y) in dp.chunks_exact_mut(sk).zip(p.chunks_exact(sk)) {
        let d: f32 = g.iter().zip(y).map(|(a, b)| a * b).sum();
        for (gv, yv) in g.iter_mut().zip(y) {
            *gv = yv * (*gv - d) * scale;
        }
    }
}

/// Each kernel body compiled three times — for the baseline x86-64 target, with AVX2 and FMA
/// (its multiply-adds fused), and with AVX-512F too (16 lanes a vector) — and the widest build
/// the CPU runs chosen at run time. The two vector builds compute the same operations in the
/// same order (the bodies' sums keep their own `LANES` accumulators), so they give the same bits.
macro_rules! multiversion {
    ($name:ident, $avx:ident, $wide:ident, $body:ident, ($($arg:ident: $ty:ty),*)) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma")]
        #[allow(clippy::too_many_arguments)] // the body's own arguments
        fn $avx($($arg: $ty),*) {
            $body::<Fused>($($arg),*)
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx512f,avx2,fma")]
        #[allow(clippy::too_many_arguments)]
        fn $wide($($arg: $ty),*) {
            $body::<Fused>($($arg),*)
        }

        #[allow(clippy::too_many_arguments)] // the body's own arguments
        fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            match isa() {
                // SAFETY: the CPU supports every feature the chosen build is compiled for.
                Isa::Avx512 => return unsafe { $wide($($arg),*) },
                Isa::Avx2 => return unsafe { $avx($($arg),*) },
                Isa::Baseline => {}
            }
            $body::<Plain>($($arg),*)
        }
    };
}

/// The widest kernel build this CPU runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Isa {
    Avx512,
    Avx2,
    Baseline,
}

/// `PIDRIVE_KERNELS=avx2` keeps the kernels at 8 lanes on an AVX-512 CPU (to compare the
/// builds' speed); read once.
fn isa() -> Isa {
    static ISA: std::sync::OnceLock<Isa> = std::sync::OnceLock::new();
    *ISA.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            if has!("avx2") && has!("fma") {
                let avx2_only = std::env::var("PIDRIVE_KERNELS").is_ok_and(|v| v == "avx2");
                return if has!("avx512f") && !avx2_only { Isa::Avx512 } else { Isa::Avx2 };
            }
        }
        Isa::Baseline
    })
}

multiversion!(scaled_masked_softmax_rows, scaled_masked_softmax_avx2, scaled_masked_softmax_avx512, scaled_masked_softmax_body, (buf: &mut [f32], bias: &[f32], batch: usize, sk: usize, scale: f32));
multiversion!(softmax_rows, softmax_rows_avx2, softmax_rows_avx512, softmax_rows_body, (buf: &mut [f32], n: usize));
multiversion!(gelu_tanh_in_place, gelu_tanh_avx2, gelu_tanh_avx512, gelu_tanh_body, (buf: &mut [f32]));
multiversion!(rms_modulate_rows, rms_modulate_avx2, rms_modulate_avx512, rms_modulate_body, (buf: &mut [f32], d: usize, eps: f32, scale: &[f32], shift: Option<&[f32]>, batch: usize));
multiversion!(softmax_stats_rows, softmax_stats_avx2, softmax_stats_avx512, softmax_stats_body, (buf: &mut [f32], bias: &[f32], sk: usize, scale: f32, max: &mut [f32], inv: &mut [f32]));
multiversion!(softmax_recompute_rows, softmax_recompute_avx2, softmax_recompute_avx512, softmax_recompute_body, (buf: &mut [f32], bias: &[f32], sk: usize, scale: f32, max: &[f32], inv: &[f32]));
multiversion!(softmax_score_grad_rows, softmax_score_grad_avx2, softmax_score_grad_avx512, softmax_score_grad_body, (dp: &mut [f32], p: &[f32], sk: usize, scale: f32));
multiversion!(rope_rows, rope_avx2, rope_avx512, rope_body, (buf: &mut [f32], cos: &[f32], sin: &[f32], n: usize, s: usize, dh: usize));

/// The vector instruction set the host kernels run with on this CPU ("avx512f+avx2+fma",
/// "avx2+fma", else the x86-64 baseline); the matmuls' gemm crate picks its own (AVX-512 where
/// the CPU has it).
pub fn vector_isa() -> &'static str {
    match isa() {
        Isa::Avx512 => "avx512f+avx2+fma",
        Isa::Avx2 => "avx2+fma",
        Isa::Baseline => "baseline",
    }
}

/// Whether `t` can take the host path: f32 on the Flex device, no autodiff.
fn takes_host_path<const D: usize>(t: &Tensor<D>) -> bool {
    !t.is_autodiff() && t.dtype() == DType::F32 && t.device() == Device::flex()
}

/// Runs `f` on `t`'s f32 buffer (taken without a copy when `t` owns it) and rewraps it.
fn with_buffer<const D: usize>(t: Tensor<D>, f: impl FnOnce(&mut [f32])) -> Tensor<D> {
    let device = t.device();
    let mut data = t.into_data();
    f(data.as_mut_slice::<f32>().expect("an f32 tensor"));
    Tensor::from_data(data, &device)
}

/// Attention probabilities: `softmax(scores·scale + bias)` over the last dimension. `scores`
/// `[B, N, Sq, Sk]`, `bias` `[B, 1, Sq, Sk]` (additive mask, broadcast over heads).
pub fn attention_probs(scores: Tensor<4>, bias: &Tensor<4>, scale: f64) -> Tensor<4> {
    if !takes_host_path(&scores) || !takes_host_path(bias) {
        return softmax_last(scores.mul_scalar(scale) + bias.clone());
    }
    let [b, _, _, sk] = scores.dims();
    let bias_data = bias.to_data();
    let bias_values = bias_data.as_slice::<f32>().expect("an f32 bias");
    with_buffer(scores, |buf| scaled_masked_softmax_rows(buf, bias_values, b, sk, scale as f32))
}

/// Softmax over the last dimension.
pub fn softmax_last<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if !takes_host_path(&x) {
        return ad::softmax_last(&x).unwrap_or_else(|| activation::softmax(x, D - 1));
    }
    let n = x.dims()[D - 1];
    with_buffer(x, |buf| softmax_rows(buf, n))
}

/// PyTorch's `gelu(approximate="tanh")`, written as the identical x·σ(2z) with
/// z = √(2/π)·(x + 0.044715·x³): one `exp` instead of burn's `powf(3)` + `tanh`.
pub fn gelu_tanh<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if takes_host_path(&x) {
        return with_buffer(x, gelu_tanh_in_place);
    }
    if let Some(y) = ad::gelu_tanh(&x) {
        return y;
    }
    const TWO_SQRT_2_OVER_PI: f64 = 2.0 * 0.797_884_560_802_865_4;
    let inner = x.clone() * (x.clone() * x.clone() * 0.044715 + 1.0) * TWO_SQRT_2_OVER_PI;
    x / (inner.neg().exp() + 1.0)
}

/// Gemma's RMSNorm with its modulation: `x·rsqrt(mean(x²) + eps)·(1 + scale) + shift` over the
/// last dimension, `x` `[B, S, d]`, `scale` and `shift` `[B, 1, d]` or `[1, 1, d]`. One pass on
/// the inference device, burn's ops elsewhere.
pub fn rms_modulate(x: Tensor<3>, eps: f64, scale: &Tensor<3>, shift: Option<&Tensor<3>>) -> Tensor<3> {
    if !takes_host_path(&x) || !takes_host_path(scale) || shift.is_some_and(|s| !takes_host_path(s)) {
        if let Some(y) = ad::rms_modulate(&x, eps, scale, shift) {
            return y;
        }
        let var = x.clone().square().mean_dim(2);
        let normed = x * (var + eps).sqrt().recip() * (scale.clone() + 1.0);
        return match shift {
            Some(s) => normed + s.clone(),
            None => normed,
        };
    }
    let [b, _, d] = x.dims();
    let scale = scale.to_data();
    let shift = shift.map(|s| s.to_data());
    let sc = scale.as_slice::<f32>().expect("f32 scale");
    let sh = shift.as_ref().map(|s| s.as_slice::<f32>().expect("f32 shift"));
    with_buffer(x, |buf| rms_modulate_rows(buf, d, eps as f32, sc, sh, b))
}

/// SigLIP's LayerNorm over the last dimension: `(x − mean)·rsqrt(var + eps)·weight + bias`.
/// One pass on the inference device, a custom autodiff op on `Autodiff<Flex>`, burn's ops
/// elsewhere.
pub fn layer_norm<const D: usize>(x: Tensor<D>, weight: &Tensor<1>, bias: &Tensor<1>, eps: f64) -> Tensor<D> {
    if takes_host_path(&x) && takes_host_path(weight) && takes_host_path(bias) && x.dims()[D - 1] > 0 {
        let d = x.dims()[D - 1];
        let (w, b) = (weight.to_data(), bias.to_data());
        let (wv, bv) = (w.as_slice::<f32>().expect("f32 weight"), b.as_slice::<f32>().expect("f32 bias"));
        return with_buffer(x, |buf| layer_norm_par(buf, d, eps as f32, wv, bv));
    }
    if let Some(y) = ad::layer_norm(&x, weight, bias, eps) {
        return y;
    }
    let mean = x.clone().mean_dim(D - 1);
    let centred = x - mean;
    let var = centred.clone().square().mean_dim(D - 1);
    let normed = centred * (var + eps).sqrt().recip();
    let last = |v: &Tensor<1>| {
        let mut shape = [1usize; D];
        shape[D - 1] = v.dims()[0];
        v.clone().reshape(shape)
    };
    normed * last(weight) + last(bias)
}

/// Rotary embedding `x·cos + rotate_half(x)·sin`, `x` `[B, N, S, Dh]`, tables `[B, 1, S, Dh]`.
/// One pass on the inference device, burn's ops elsewhere.
pub fn rope(x: Tensor<4>, cos: &Tensor<4>, sin: &Tensor<4>) -> Tensor<4> {
    if !takes_host_path(&x) || !takes_host_path(cos) || !takes_host_path(sin) {
        if let Some(y) = ad::rope(&x, cos, sin) {
            return y;
        }
        let halves = x.clone().chunk(2, 3);
        let rotated = Tensor::cat(vec![halves[1].clone().neg(), halves[0].clone()], 3);
        return x * cos.clone() + rotated * sin.clone();
    }
    let [_, n, s, dh] = x.dims();
    let (cos, sin) = (cos.to_data(), sin.to_data());
    let (c, sn) = (cos.as_slice::<f32>().expect("f32 table"), sin.as_slice::<f32>().expect("f32 table"));
    with_buffer(x, |buf| rope_rows(buf, c, sn, n, s, dh))
}

/// `x · w`, `x` `[M, K]`, `w` `[K, N]`: on the inference device the blocked host product
/// (`host_matmul`), on an autodiff device over Flex the same as a custom autodiff op
/// (`host_matmul::ad`), elsewhere burn's matmul.
pub fn matmul(x: Tensor<2>, w: Tensor<2>) -> Tensor<2> {
    crate::host_matmul::matmul(&x, &w).or_else(|| crate::host_matmul::ad::matmul(&x, &w)).unwrap_or_else(|| x.matmul(w))
}

/// `softmax(block·scale + bias)` per row of `sk`, in place: one head's `[Sq, Sk]` scores and its
/// batch row's bias block (the fused attention's task).
pub(crate) fn masked_softmax_block(block: &mut [f32], bias: &[f32], sk: usize, scale: f32) {
    scaled_masked_softmax_rows(block, bias, 1, sk, scale)
}

/// Softmax per row of `n`, in place.
pub(crate) fn softmax_block(block: &mut [f32], n: usize) {
    softmax_rows(block, n)
}

/// The autodiff attention's softmax rows (`host_attention::ad`): forward with statistics, the
/// recomputation from them, and the backward to the scores.
pub(crate) mod attention_rows {
    pub(crate) fn forward(block: &mut [f32], bias: &[f32], sk: usize, scale: f32, max: &mut [f32], inv: &mut [f32]) {
        super::softmax_stats_rows(block, bias, sk, scale, max, inv)
    }

    pub(crate) fn recompute(block: &mut [f32], bias: &[f32], sk: usize, scale: f32, max: &[f32], inv: &[f32]) {
        super::softmax_recompute_rows(block, bias, sk, scale, max, inv)
    }

    pub(crate) fn score_grad(dp: &mut [f32], p: &[f32], sk: usize, scale: f32) {
        super::softmax_score_grad_rows(dp, p, sk, scale)
    }
}

/// Softmax's backward per row, in place on the incoming gradient: `g ← y ⊙ (g − Σ g ⊙ y)`.
#[inline(always)]
fn softmax_backward_body<M: MulAdd>(grad: &mut [f32], y: &[f32], n: usize) {
    for (g, y) in grad.chunks_exact_mut(n).zip(y.chunks_exact(n)) {
        let mut acc = [0.0f32; LANES];
        let (mut gc, mut yc) = (g.chunks_exact(LANES), y.chunks_exact(LANES));
        for (a8, b8) in (&mut gc).zip(&mut yc) {
            for ((a, x), w) in acc.iter_mut().zip(a8).zip(b8) {
                *a += x * w;
            }
        }
        let dot = gc.remainder().iter().zip(yc.remainder()).map(|(x, w)| x * w).sum::<f32>() + acc.iter().sum::<f32>();
        for (gv, yv) in g.iter_mut().zip(y) {
            *gv = yv * (*gv - dot);
        }
    }
}

/// tanh-GELU's derivative times the incoming gradient, in place: with s = σ(2z),
/// z = c·(x + 0.044715·x³), d/dx [x·s] = s + x·s·(1 − s)·2c·(1 + 3·0.044715·x²).
#[inline(always)]
fn gelu_backward_body<M: MulAdd>(grad: &mut [f32], x: &[f32]) {
    const C: f32 = 0.797_884_6;
    for (g, &x) in grad.iter_mut().zip(x) {
        let z = C * (x + 0.044715 * x * x * x);
        let s = 1.0 / (1.0 + exp_with::<M>(-2.0 * z));
        let dz = 2.0 * C * (1.0 + 3.0 * 0.044715 * x * x);
        *g *= s + x * s * (1.0 - s) * dz;
    }
}

multiversion!(softmax_backward, softmax_backward_avx2, softmax_backward_avx512, softmax_backward_body, (grad: &mut [f32], y: &[f32], n: usize));
multiversion!(gelu_backward, gelu_backward_avx2, gelu_backward_avx512, gelu_backward_body, (grad: &mut [f32], x: &[f32]));

/// RMSNorm-with-modulation's backward over rows of `d` of one batch entry (`g`, `x`, `dx` its
/// rows; `scale` its `d` entries): with r = rsqrt(mean(x²) + eps) and u = g·(1 + scale),
/// dx = r·u − x·r³·Σ(u·x)/d; `ds` accumulates Σ g·x·r and `dh` Σ g over the rows.
#[inline(always)]
#[allow(clippy::too_many_arguments)] // the rows, their scale and the three gradients
fn rms_modulate_grad_body<M: MulAdd>(
    g: &[f32],
    x: &[f32],
    scale: &[f32],
    d: usize,
    eps: f32,
    dx: &mut [f32],
    ds: &mut [f32],
    dh: &mut [f32],
) {
    for ((gr, xr), dxr) in g.chunks_exact(d).zip(x.chunks_exact(d)).zip(dx.chunks_exact_mut(d)) {
        let (mut sq, mut dot) = ([0.0f32; LANES], [0.0f32; LANES]);
        let (mut xc, mut gc, mut sc) = (xr.chunks_exact(LANES), gr.chunks_exact(LANES), scale.chunks_exact(LANES));
        for ((x8, g8), s8) in (&mut xc).zip(&mut gc).zip(&mut sc) {
            for i in 0..LANES {
                sq[i] += x8[i] * x8[i];
                dot[i] += g8[i] * (s8[i] + 1.0) * x8[i];
            }
        }
        let tail = xc.remainder().iter().zip(gc.remainder()).zip(sc.remainder());
        let (mut sq_tail, mut dot_tail) = (0.0f32, 0.0f32);
        for ((x, g), s) in tail {
            sq_tail += x * x;
            dot_tail += g * (s + 1.0) * x;
        }
        // The forward's r, summed in its order.
        let r = 1.0 / ((sq_tail + sq.iter().sum::<f32>()) / d as f32 + eps).sqrt();
        let k = r * r * r * (dot.iter().sum::<f32>() + dot_tail) / d as f32;
        for j in 0..d {
            dh[j] += gr[j];
            ds[j] += gr[j] * xr[j] * r;
            dxr[j] = r * gr[j] * (scale[j] + 1.0) - xr[j] * k;
        }
    }
}

/// The sin table whose rotation in [`rope_body`] is the transpose of `sin`'s — RoPE's backward:
/// per row of `dh`, lo ← −sin_hi and hi ← −sin_lo, so that the forward pass on the incoming
/// gradient gives lo ← g_lo·cos_lo + g_hi·sin_hi and hi ← g_hi·cos_hi − g_lo·sin_lo.
fn transposed_rotation(sin: &[f32], dh: usize) -> Vec<f32> {
    let half = dh / 2;
    let mut out = Vec::with_capacity(sin.len());
    for row in sin.chunks_exact(dh) {
        out.extend(row[half..].iter().chain(&row[..half]).map(|v| -v));
    }
    out
}

multiversion!(rms_modulate_grad_rows, rms_modulate_grad_avx2, rms_modulate_grad_avx512, rms_modulate_grad_body, (g: &[f32], x: &[f32], scale: &[f32], d: usize, eps: f32, dx: &mut [f32], ds: &mut [f32], dh: &mut [f32]));

/// The sum of a row, in `LANES` partial sums (the order every LayerNorm pass uses).
#[inline(always)]
fn lane_sum(row: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0.0f32; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for c in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += f(v);
        }
    }
    chunks.remainder().iter().map(|&v| f(v)).sum::<f32>() + acc.iter().sum::<f32>()
}

/// A LayerNorm row's mean and 1/σ: `rsqrt(var + eps)` of the centred row.
#[inline(always)]
fn row_moments(row: &[f32], eps: f32) -> (f32, f32) {
    let d = row.len() as f32;
    let mean = lane_sum(row, |v| v) / d;
    let var = lane_sum(row, |v| (v - mean) * (v - mean)) / d;
    (mean, 1.0 / (var + eps).sqrt())
}

/// SigLIP's LayerNorm per row of `d`, in place: `(x − mean)·rsqrt(var + eps)·w + b`.
#[inline(always)]
fn layer_norm_body<M: MulAdd>(buf: &mut [f32], d: usize, eps: f32, w: &[f32], b: &[f32]) {
    for row in buf.chunks_exact_mut(d) {
        let (mean, r) = row_moments(row, eps);
        for ((v, wj), bj) in row.iter_mut().zip(w).zip(b) {
            *v = (*v - mean) * r * wj + bj;
        }
    }
}

/// LayerNorm's backward over rows of `d`: with x̂ = (x − mean)·r and u = g·w,
/// dx = r·(u − mean(u) − x̂·mean(u·x̂)); `dw` accumulates Σ g·x̂ and `db` Σ g over the rows.
#[inline(always)]
#[allow(clippy::too_many_arguments)] // the rows, the weight and the three gradients
fn layer_norm_grad_body<M: MulAdd>(
    g: &[f32],
    x: &[f32],
    w: &[f32],
    d: usize,
    eps: f32,
    dx: &mut [f32],
    dw: &mut [f32],
    db: &mut [f32],
) {
    let mut xhat = vec![0.0f32; d];
    for ((gr, xr), dxr) in g.chunks_exact(d).zip(x.chunks_exact(d)).zip(dx.chunks_exact_mut(d)) {
        let (mean, r) = row_moments(xr, eps);
        let (mut su, mut sux) = (0.0f32, 0.0f32);
        for j in 0..d {
            xhat[j] = (xr[j] - mean) * r;
            let u = gr[j] * w[j];
            su += u;
            sux += u * xhat[j];
            dw[j] += gr[j] * xhat[j];
            db[j] += gr[j];
        }
        let (mu, mux) = (su / d as f32, sux / d as f32);
        for j in 0..d {
            dxr[j] = r * (gr[j] * w[j] - mu - xhat[j] * mux);
        }
    }
}

multiversion!(layer_norm_rows, layer_norm_avx2, layer_norm_avx512, layer_norm_body, (buf: &mut [f32], d: usize, eps: f32, w: &[f32], b: &[f32]));
multiversion!(layer_norm_grad_rows, layer_norm_grad_avx2, layer_norm_grad_avx512, layer_norm_grad_body, (g: &[f32], x: &[f32], w: &[f32], d: usize, eps: f32, dx: &mut [f32], dw: &mut [f32], db: &mut [f32]));

/// Rows per task of the LayerNorm passes: a fixed cut, so that the weight's gradient sums in
/// the same order whatever the thread count.
const NORM_BLOCK_ROWS: usize = 64;

/// The sums, in order, of the tasks' partial gradients of two `[d]` parameters (each task's
/// `2·d` entries: the first parameter's, then the second's).
fn sum_parts(parts: &[f32], d: usize) -> [Vec<f32>; 2] {
    let (mut first, mut second) = (vec![0.0f32; d], vec![0.0f32; d]);
    for part in parts.chunks_exact(2 * d) {
        for j in 0..d {
            first[j] += part[j];
            second[j] += part[d + j];
        }
    }
    [first, second]
}

/// [`layer_norm_body`] over every row of `buf`, one rayon task per block of rows.
fn layer_norm_par(buf: &mut [f32], d: usize, eps: f32, w: &[f32], b: &[f32]) {
    buf.par_chunks_mut(NORM_BLOCK_ROWS * d).for_each(|block| layer_norm_rows(block, d, eps, w, b));
}

/// LayerNorm's gradients for an incoming `g`: `dx` and the weight's and bias's (`[d]` each,
/// the blocks' partial sums added in order).
fn layer_norm_grads(g: &[f32], x: &[f32], w: &[f32], d: usize, eps: f32) -> [Vec<f32>; 3] {
    let block = NORM_BLOCK_ROWS * d;
    let mut dx = vec![0.0f32; x.len()];
    let mut parts = vec![0.0f32; x.len().div_ceil(block) * 2 * d];
    dx.par_chunks_mut(block).zip(parts.par_chunks_mut(2 * d)).enumerate().for_each(|(k, (dxb, part))| {
        let rows = k * block..(k * block + dxb.len());
        let (dw, db) = part.split_at_mut(d);
        layer_norm_grad_rows(&g[rows.clone()], &x[rows], w, d, eps, dxb, dw, db);
    });
    let [dw, db] = sum_parts(&parts, d);
    [dx, dw, db]
}

/// [`rms_modulate_body`] over `batch` entries of `x` (`[B·S·d]`), one rayon task per entry.
fn rms_modulate_par(buf: &mut [f32], d: usize, eps: f32, scale: &[f32], shift: Option<&[f32]>, batch: usize) {
    let per = buf.len() / batch;
    let shared = scale.len() == d;
    buf.par_chunks_mut(per).enumerate().for_each(|(b, chunk)| {
        let at = if shared { 0 } else { b * d };
        rms_modulate_rows(chunk, d, eps, &scale[at..at + d], shift.map(|h| &h[at..at + d]), 1)
    });
}

/// The gradients of `x·rsqrt(mean(x²) + eps)·(1 + scale) + shift` for an incoming `g`: `dx`
/// (`[B·S·d]`), and `dscale`, `dshift` of `scale`'s size (`[B·d]`, or `[d]` summed over every
/// entry when shared). One rayon task per batch entry; a shared scale's sums add the entries'
/// in order.
fn rms_modulate_grads(g: &[f32], x: &[f32], scale: &[f32], d: usize, eps: f32, batch: usize) -> [Vec<f32>; 3] {
    let per = x.len() / batch;
    let shared = scale.len() == d;
    let mut dx = vec![0.0f32; x.len()];
    let mut parts = vec![0.0f32; batch * 2 * d];
    dx.par_chunks_mut(per).zip(parts.par_chunks_mut(2 * d)).enumerate().for_each(|(b, (dxb, part))| {
        let at = if shared { 0 } else { b * d };
        let (ds, dh) = part.split_at_mut(d);
        let rows = b * per..(b + 1) * per;
        rms_modulate_grad_rows(&g[rows.clone()], &x[rows], &scale[at..at + d], d, eps, dxb, ds, dh);
    });
    let [ds, dh] = if shared {
        sum_parts(&parts, d)
    } else {
        let pick = |from: usize| parts.chunks_exact(2 * d).flat_map(|p| p[from..from + d].iter().copied()).collect();
        [pick(0), pick(d)]
    };
    [dx, ds, dh]
}

/// The same kernels on an autodiff device over Flex, as custom autodiff operations: one fused
/// forward pass and one fused backward pass (burn decomposes softmax into five tracked ops and
/// recomputes `exp` for GELU's backward). Anything else — another backend, gradient
/// checkpointing, a dtype other than f32 — gets `None`, and the caller runs burn's own ops.
pub mod ad {
    use super::*;
    use burn_autodiff::Autodiff;
    use burn_autodiff::checkpoint::base::Checkpointer;
    use burn_autodiff::checkpoint::strategy::NoCheckpointing;
    use burn_autodiff::grads::Gradients;
    use burn_autodiff::ops::{Backward, Ops, OpsKind, unary};
    use burn_flex::{Flex, FlexTensor};

    type Ad = Autodiff<Flex>;

    /// A Flex tensor kept for a backward pass (the state must be `Debug`).
    #[derive(Clone)]
    pub struct Saved(FlexTensor);

    impl core::fmt::Debug for Saved {
        fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
            write!(f, "Saved({:?})", self.0.layout().shape())
        }
    }

    /// Runs `f` on a Flex tensor's f32 buffer (taken without a copy when unshared).
    fn on_buffer(t: FlexTensor, f: impl FnOnce(&mut [f32])) -> FlexTensor {
        let mut data = t.into_data();
        f(data.as_mut_slice::<f32>().expect("an f32 tensor"));
        FlexTensor::from_data(data)
    }

    fn contiguous(t: FlexTensor) -> FlexTensor {
        if t.is_contiguous() && t.layout().start_offset() == 0 { t } else { t.to_contiguous() }
    }

    /// Whether `x` can take the custom op (f32 on an autodiff device); the primitive conversion
    /// below still decides whether that device is `Autodiff<Flex>` without checkpointing.
    fn eligible<const D: usize>(x: &Tensor<D>) -> bool {
        x.dtype() == DType::F32 && x.is_autodiff()
    }

    /// A unary op over the last dimension with a fused backward: `grad(g, saved, n)` turns the
    /// incoming gradient `g` into the input's, in place, from the saved tensor (the op's input
    /// or output, by `keep_output`) and the row length `n`.
    #[derive(Debug)]
    struct FusedUnary {
        grad: fn(&mut [f32], &[f32], usize),
    }

    impl Backward<Flex, 1> for FusedUnary {
        type State = Saved;
        fn backward(self, ops: Ops<Saved, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
            let saved = ops.state.0;
            let n = *saved.layout().shape().last().expect("rank ≥ 1");
            unary::<Flex, _>(ops.parents, ops.node, grads, |g| {
                let sv = saved.storage::<f32>();
                on_buffer(contiguous(g), |gb| (self.grad)(gb, sv, n))
            });
        }
    }

    /// Runs `forward(buffer, n)` on a copy of `x` as a tracked op whose backward is `grad`.
    fn fused<const D: usize>(
        x: &Tensor<D>,
        forward: impl FnOnce(&mut [f32], usize),
        grad: fn(&mut [f32], &[f32], usize),
        keep_output: bool,
    ) -> Option<Tensor<D>> {
        if !eligible(x) {
            return None;
        }
        let t = x.clone().try_into_primitive::<Ad>().ok()?;
        let node = t.node();
        let n = *t.primitive().layout().shape().last().expect("rank ≥ 1");
        let input = contiguous(t.primitive().clone());
        let y = on_buffer(input.clone(), |b| forward(b, n));
        let out = match (FusedUnary { grad }).prepare::<NoCheckpointing>([node]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(Saved(if keep_output { y.clone() } else { input }), y),
            OpsKind::UnTracked(prep) => prep.finish(y),
        };
        Some(Tensor::from_primitive::<Ad>(out))
    }

    /// Softmax over the last dimension with a fused backward (it needs the output).
    pub fn softmax_last<const D: usize>(x: &Tensor<D>) -> Option<Tensor<D>> {
        fused(x, softmax_rows, softmax_backward, true)
    }

    /// tanh-GELU with a fused backward (it needs the input).
    pub fn gelu_tanh<const D: usize>(x: &Tensor<D>) -> Option<Tensor<D>> {
        fused(x, |b, _| gelu_tanh_in_place(b), |g, x, _| gelu_backward(g, x), false)
    }

    /// What RMSNorm-with-modulation's backward reads: the input `[B, S, d]` and the scale
    /// (`[B, 1, d]`, or `[1, 1, d]` shared), both contiguous.
    #[derive(Clone)]
    pub struct RmsSaved {
        x: FlexTensor,
        scale: FlexTensor,
        eps: f32,
    }

    impl core::fmt::Debug for RmsSaved {
        fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
            write!(f, "RmsSaved({:?}, scale {:?})", self.x.layout().shape(), self.scale.layout().shape())
        }
    }

    /// The backward of [`rms_modulate`] with `N` parents: x, scale and (N = 3) shift.
    #[derive(Debug)]
    struct RmsModulateBackward;

    impl<const N: usize> Backward<Flex, N> for RmsModulateBackward {
        type State = RmsSaved;
        fn backward(self, ops: Ops<RmsSaved, N>, grads: &mut Gradients, _: &mut Checkpointer) {
            let RmsSaved { x, scale, eps } = ops.state;
            let g = contiguous(grads.consume::<Flex>(&ops.node));
            let (x_shape, scale_shape) = (x.layout().shape().to_vec(), scale.layout().shape().to_vec());
            let (batch, d) = (x_shape[0], x_shape[2]);
            let [dx, ds, dh] =
                rms_modulate_grads(g.storage::<f32>(), x.storage::<f32>(), scale.storage::<f32>(), d, eps, batch);
            let tensor = |v: Vec<f32>, shape: &[usize]| FlexTensor::from_data(TensorData::new(v, shape.to_vec()));
            for (parent, (grad, shape)) in
                ops.parents.iter().zip([(dx, &x_shape), (ds, &scale_shape), (dh, &scale_shape)])
            {
                if let Some(node) = parent {
                    grads.register::<Flex>(node.id, tensor(grad, shape));
                }
            }
        }
    }

    /// Gemma's RMSNorm with its modulation (`kernels::rms_modulate`) as one tracked op: one
    /// pass forward, one backward for x, scale and shift together (burn's decomposition is
    /// nine tracked element-wise ops), one rayon task per batch entry. `None` where the custom
    /// op does not apply (another device, a shift shaped unlike the scale).
    pub fn rms_modulate(x: &Tensor<3>, eps: f64, scale: &Tensor<3>, shift: Option<&Tensor<3>>) -> Option<Tensor<3>> {
        let [b, _, d] = x.dims();
        let [sb, one, sd] = scale.dims();
        if !eligible(x) || !eligible(scale) || shift.is_some_and(|h| !eligible(h) || h.dims() != scale.dims()) {
            return None;
        }
        if one != 1 || sd != d || (sb != b && sb != 1) || x.shape().num_elements() == 0 {
            return None;
        }
        let prim = |t: &Tensor<3>| t.clone().try_into_primitive::<Ad>().ok();
        let (xa, sa) = (prim(x)?, prim(scale)?);
        let ha = match shift {
            Some(h) => Some(prim(h)?),
            None => None,
        };
        let (input, sc) = (contiguous(xa.primitive().clone()), contiguous(sa.primitive().clone()));
        let sh = ha.as_ref().map(|h| contiguous(h.primitive().clone()));
        let eps = eps as f32;
        let y = on_buffer(input.clone(), |buf| {
            rms_modulate_par(buf, d, eps, sc.storage::<f32>(), sh.as_ref().map(|h| h.storage::<f32>()), b)
        });
        let saved = RmsSaved { x: input, scale: sc, eps };
        let out = match ha {
            Some(ha) => match RmsModulateBackward
                .prepare::<NoCheckpointing>([xa.node(), sa.node(), ha.node()])
                .compute_bound()
                .stateful()
            {
                OpsKind::Tracked(prep) => prep.finish(saved, y),
                OpsKind::UnTracked(prep) => prep.finish(y),
            },
            None => {
                match RmsModulateBackward.prepare::<NoCheckpointing>([xa.node(), sa.node()]).compute_bound().stateful()
                {
                    OpsKind::Tracked(prep) => prep.finish(saved, y),
                    OpsKind::UnTracked(prep) => prep.finish(y),
                }
            }
        };
        Some(Tensor::from_primitive::<Ad>(out))
    }

    /// What LayerNorm's backward reads: the input and the weight, both contiguous.
    #[derive(Clone)]
    pub struct NormSaved {
        x: FlexTensor,
        weight: FlexTensor,
        eps: f32,
    }

    impl core::fmt::Debug for NormSaved {
        fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
            write!(f, "NormSaved({:?})", self.x.layout().shape())
        }
    }

    /// The backward of [`layer_norm`]: parents x, weight, bias.
    #[derive(Debug)]
    struct LayerNormBackward;

    impl Backward<Flex, 3> for LayerNormBackward {
        type State = NormSaved;
        fn backward(self, ops: Ops<NormSaved, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
            let NormSaved { x, weight, eps } = ops.state;
            let g = contiguous(grads.consume::<Flex>(&ops.node));
            let shape = x.layout().shape().to_vec();
            let d = *shape.last().expect("rank ≥ 1");
            let [dx, dw, db] =
                layer_norm_grads(g.storage::<f32>(), x.storage::<f32>(), weight.storage::<f32>(), d, eps);
            let tensor = |v: Vec<f32>, shape: Vec<usize>| FlexTensor::from_data(TensorData::new(v, shape));
            for (parent, (grad, shape)) in ops.parents.iter().zip([(dx, shape), (dw, vec![d]), (db, vec![d])]) {
                if let Some(node) = parent {
                    grads.register::<Flex>(node.id, tensor(grad, shape));
                }
            }
        }
    }

    /// LayerNorm (`kernels::layer_norm`) as one tracked op of x, weight and bias: one pass
    /// forward, one backward (burn's decomposition is eight tracked ops).
    pub fn layer_norm<const D: usize>(
        x: &Tensor<D>,
        weight: &Tensor<1>,
        bias: &Tensor<1>,
        eps: f64,
    ) -> Option<Tensor<D>> {
        let d = x.dims()[D - 1];
        if !eligible(x) || !eligible(weight) || !eligible(bias) || weight.dims() != [d] || bias.dims() != [d] || d == 0
        {
            return None;
        }
        let xa = x.clone().try_into_primitive::<Ad>().ok()?;
        let (wa, ba) = (weight.clone().try_into_primitive::<Ad>().ok()?, bias.clone().try_into_primitive::<Ad>().ok()?);
        let (input, w, b) = (
            contiguous(xa.primitive().clone()),
            contiguous(wa.primitive().clone()),
            contiguous(ba.primitive().clone()),
        );
        let eps = eps as f32;
        let y = on_buffer(input.clone(), |buf| layer_norm_par(buf, d, eps, w.storage::<f32>(), b.storage::<f32>()));
        let out = match LayerNormBackward
            .prepare::<NoCheckpointing>([xa.node(), wa.node(), ba.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => prep.finish(NormSaved { x: input, weight: w, eps }, y),
            OpsKind::UnTracked(prep) => prep.finish(y),
        };
        Some(Tensor::from_primitive::<Ad>(out))
    }

    /// What RoPE's backward reads: the cos table, the transposed rotation's sin table
    /// (`transposed_rotation`) and the sizes.
    #[derive(Clone)]
    pub struct RopeSaved {
        cos: std::sync::Arc<Vec<f32>>,
        sin_t: std::sync::Arc<Vec<f32>>,
        n: usize,
        s: usize,
        dh: usize,
    }

    impl core::fmt::Debug for RopeSaved {
        fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
            write!(f, "RopeSaved(n {}, s {}, dh {})", self.n, self.s, self.dh)
        }
    }

    #[derive(Debug)]
    struct RopeBackward;

    impl Backward<Flex, 1> for RopeBackward {
        type State = RopeSaved;
        fn backward(self, ops: Ops<RopeSaved, 1>, grads: &mut Gradients, _: &mut Checkpointer) {
            let RopeSaved { cos, sin_t, n, s, dh } = ops.state;
            unary::<Flex, _>(ops.parents, ops.node, grads, |g| {
                on_buffer(contiguous(g), |gb| rope_rows(gb, &cos, &sin_t, n, s, dh))
            });
        }
    }

    /// RoPE (`kernels::rope`) as one tracked op on `x`; the tables are constants (`None` when
    /// either needs a gradient, or on another device).
    pub fn rope(x: &Tensor<4>, cos: &Tensor<4>, sin: &Tensor<4>) -> Option<Tensor<4>> {
        if !eligible(x) || cos.is_require_grad() || sin.is_require_grad() || x.shape().num_elements() == 0 {
            return None;
        }
        let [_, n, s, dh] = x.dims();
        let t = x.clone().try_into_primitive::<Ad>().ok()?;
        let table = |v: &Tensor<4>| v.to_data().try_to_vec::<f32>().ok();
        let (c, sn) = (std::sync::Arc::new(table(cos)?), table(sin)?);
        let y = on_buffer(contiguous(t.primitive().clone()), |b| rope_rows(b, &c, &sn, n, s, dh));
        let out = match RopeBackward.prepare::<NoCheckpointing>([t.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let sin_t = std::sync::Arc::new(transposed_rotation(&sn, dh));
                prep.finish(RopeSaved { cos: c, sin_t, n, s, dh }, y)
            }
            OpsKind::UnTracked(prep) => prep.finish(y),
        };
        Some(Tensor::from_primitive::<Ad>(out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_matches_libm_to_float_precision() {
        let mut worst = 0.0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let (ours, exact) = (exp_f32(x) as f64, (x as f64).exp());
            worst = worst.max((ours - exact).abs() / exact);
            x += 0.0137;
        }
        assert!(worst < 5e-7, "worst relative error {worst:e}");
        assert_eq!(exp_f32(-1e30), 0.0);
        assert_eq!(exp_f32(crate::nn::MASK_VALUE), 0.0);
        assert_eq!(exp_f32(0.0), 1.0);
    }

    fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    /// The AVX-512 build of a kernel gives the AVX2 build's bits: the same operations in the
    /// same order, only more lanes a vector (rows of lengths that leave remainders of both).
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx512_build_gives_the_avx2_builds_bits() {
        use std::arch::is_x86_feature_detected as has;
        if !(has!("avx512f") && has!("avx2") && has!("fma")) {
            eprintln!("skipped: this CPU has no AVX-512F (the AVX-512 build never runs here)");
            return;
        }
        let mut rng = 0x2545_f491_4f6c_dd1du64;
        let mut draw = |n: usize| -> Vec<f32> {
            (0..n)
                .map(|_| {
                    rng ^= rng << 13;
                    rng ^= rng >> 7;
                    rng ^= rng << 17;
                    (rng >> 40) as f32 / (1u64 << 24) as f32 * 8.0 - 4.0
                })
                .collect()
        };
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        type Kernel = unsafe fn(&mut [f32], &[f32], &[f32]);
        // Each case: (name, AVX2 build, AVX-512 build) over (buffer, a, b) of one shape.
        let cases: [(&str, Kernel, Kernel); 5] = [
            // SAFETY (every closure): the test checked the CPU for every feature both builds use.
            (
                "masked softmax",
                |x, b, _| unsafe { scaled_masked_softmax_avx2(x, b, 2, 152, 0.25) },
                |x, b, _| unsafe { scaled_masked_softmax_avx512(x, b, 2, 152, 0.25) },
            ),
            ("gelu", |x, _, _| unsafe { gelu_tanh_avx2(x) }, |x, _, _| unsafe { gelu_tanh_avx512(x) }),
            (
                "rms modulate",
                |x, s, h| unsafe { rms_modulate_avx2(x, 76, 1e-6, &s[..152], Some(&h[..152]), 2) },
                |x, s, h| unsafe { rms_modulate_avx512(x, 76, 1e-6, &s[..152], Some(&h[..152]), 2) },
            ),
            (
                "rope",
                |x, c, s| unsafe { rope_avx2(x, c, s, 3, 38, 16) },
                |x, c, s| unsafe { rope_avx512(x, c, s, 3, 38, 16) },
            ),
            (
                "layer norm",
                |x, w, b| unsafe { layer_norm_avx2(x, 19, 1e-6, &w[..19], &b[..19]) },
                |x, w, b| unsafe { layer_norm_avx512(x, 19, 1e-6, &w[..19], &b[..19]) },
            ),
        ];
        for (name, avx2, avx512) in cases {
            // 2 batch rows × 3 heads × 38 rows × 16: 3,648 values; the operands are as long.
            let (x, a, b) = (draw(3648), draw(3648), draw(3648));
            let (mut one, mut two) = (x.clone(), x);
            // SAFETY: as above.
            unsafe {
                avx2(&mut one, &a, &b);
                avx512(&mut two, &a, &b);
            }
            assert_eq!(bits(&one), bits(&two), "{name}: the builds differ");
        }
    }

    /// The host kernels equal burn's ops (what the autodiff path runs) on the same inputs.
    #[test]
    fn host_kernels_equal_the_differentiable_ops() {
        let device = Device::flex();
        device.seed(7);
        let dist = burn::tensor::Distribution::Normal(0.0, 3.0);
        let scores = Tensor::<4>::random([2, 3, 5, 7], dist, &device);
        let allowed: Vec<bool> = (0..2 * 5 * 7).map(|i| i % 4 != 1 || i % 7 == 0).collect();
        let bias = crate::nn::mask_bias(&allowed, 2, 5, 7, &device);
        let ours = values(attention_probs(scores.clone(), &bias, 0.25));
        let reference = values(activation::softmax(scores.clone().mul_scalar(0.25) + bias, 3));
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-6 + 1e-5 * y.abs());
        assert!(close(&ours, &reference), "masked softmax differs");
        // A masked entry is exactly 0, as burn's.
        assert_eq!(ours[1], 0.0);
        let plain = values(softmax_last(scores.clone()));
        assert!(close(&plain, &values(activation::softmax(scores.clone(), 3))));
        let x = scores.reshape([2, 105]);
        let reference = {
            let inner = x.clone() * (x.clone() * x.clone() * 0.044715 + 1.0) * (2.0 * 0.797_884_560_802_865_4);
            x.clone() / (inner.neg().exp() + 1.0)
        };
        assert!(close(&values(gelu_tanh(x)), &values(reference)), "gelu differs");
    }

    /// The custom autodiff ops give burn's values and gradients (burn's decomposed ops on the
    /// same autodiff device are the reference), and they really are the ones running.
    #[test]
    fn fused_autodiff_ops_match_burns_values_and_gradients() {
        let device = Device::flex().autodiff();
        device.seed(11);
        let dist = burn::tensor::Distribution::Normal(0.0, 2.0);
        let x0 = Tensor::<3>::random([2, 5, 13], dist, &device.clone().without_autodiff());
        let w = Tensor::<3>::random([2, 5, 13], dist, &device.clone().without_autodiff());
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-5 + 1e-4 * y.abs());
        type Op = fn(Tensor<3>) -> Tensor<3>;
        let cases: [(&str, Op, Op); 2] = [
            ("softmax", softmax_last::<3>, |x| activation::softmax(x, 2)),
            ("gelu", gelu_tanh::<3>, |x| {
                let inner = x.clone() * (x.clone() * x.clone() * 0.044715 + 1.0) * (2.0 * 0.797_884_560_802_865_4);
                x.clone() / (inner.neg().exp() + 1.0)
            }),
        ];
        for (name, ours, reference) in cases {
            assert!(ad::softmax_last(&x0.clone().autodiff().require_grad()).is_some(), "the custom op did not run");
            let run = |f: Op| {
                let x = x0.clone().autodiff().require_grad();
                let y = f(x.clone());
                let grads = (y.clone() * w.clone().autodiff()).sum().backward();
                (values(y.inner()), values(x.grad(&grads).expect("a gradient")))
            };
            let ((ya, ga), (yb, gb)) = (run(ours), run(reference));
            assert!(close(&ya, &yb), "{name}: values differ");
            assert!(close(&ga, &gb), "{name}: gradients differ");
        }
    }

    /// The fused RMSNorm-with-modulation and RoPE give burn's values and gradients on the
    /// autodiff device — x, scale and shift for the adaptive norm, x and the shared weight for
    /// the plain one (through the reshape a `[d]` parameter takes), x for RoPE on a strided view.
    #[test]
    fn fused_norm_and_rope_match_burns_values_and_gradients() {
        let device = Device::flex().autodiff();
        device.seed(12);
        let plain = device.clone().without_autodiff();
        let dist = burn::tensor::Distribution::Normal(0.0, 2.0);
        let close = |a: &[f32], b: &[f32]| {
            a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-5 + 1e-4 * y.abs())
        };
        let x0 = Tensor::<3>::random([3, 5, 19], dist, &plain);
        let w = Tensor::<3>::random([3, 5, 19], dist, &plain).autodiff();
        let (s0, h0) = (Tensor::<3>::random([3, 1, 19], dist, &plain), Tensor::<3>::random([3, 1, 19], dist, &plain));
        let reference = |x: Tensor<3>, sc: &Tensor<3>, sh: Option<&Tensor<3>>| {
            let normed = x.clone() * (x.clone().square().mean_dim(2) + 1e-6).sqrt().recip() * (sc.clone() + 1.0);
            match sh {
                Some(h) => normed + h.clone(),
                None => normed,
            }
        };
        // Adaptive: scale and shift per batch entry, all three tracked.
        let run = |fused: bool| {
            let (x, sc, sh) = (
                x0.clone().autodiff().require_grad(),
                s0.clone().autodiff().require_grad(),
                h0.clone().autodiff().require_grad(),
            );
            let y = if fused {
                ad::rms_modulate(&x, 1e-6, &sc, Some(&sh)).expect("the custom op runs")
            } else {
                reference(x.clone(), &sc, Some(&sh))
            };
            let grads = (y.clone() * w.clone()).sum().backward();
            let g = |t: &Tensor<3>| values(t.grad(&grads).expect("a gradient"));
            [values(y.inner()), g(&x), g(&sc), g(&sh)]
        };
        for (name, (a, b)) in ["values", "dx", "dscale", "dshift"].iter().zip(run(true).iter().zip(&run(false))) {
            assert!(close(a, b), "adaptive norm: {name} differ");
        }
        // Plain: one `[d]` weight shared by every row, as `RmsNorm::plain` holds it.
        let w0 = Tensor::<1>::random([19], dist, &plain);
        let run = |fused: bool| {
            let (x, wt) = (x0.clone().autodiff().require_grad(), w0.clone().autodiff().require_grad());
            let sc = wt.clone().reshape([1, 1, 19]);
            assert!(ad::rms_modulate(&x, 1e-6, &sc, None).is_some(), "the custom op did not run");
            let y = if fused { rms_modulate(x.clone(), 1e-6, &sc, None) } else { reference(x.clone(), &sc, None) };
            let grads = (y.clone() * w.clone()).sum().backward();
            [values(y.inner()), values(x.grad(&grads).unwrap()), values(wt.grad(&grads).unwrap())]
        };
        for (name, (a, b)) in ["values", "dx", "dweight"].iter().zip(run(true).iter().zip(&run(false))) {
            assert!(close(a, b), "plain norm: {name} differ");
        }
        // RoPE on the heads-first view the layers pass.
        let q0 = Tensor::<4>::random([2, 5, 3, 8], dist, &plain);
        let wq = Tensor::<4>::random([2, 3, 5, 8], dist, &plain).autodiff();
        let pos = vec![vec![0i64, 1, 2, 3, 4], vec![3, 4, 5, 6, 7]];
        let (cos, sin) = crate::nn::rope_tables(&pos, 8, &device);
        let run = |fused: bool| {
            let q = q0.clone().autodiff().require_grad();
            let view = q.clone().swap_dims(1, 2);
            let y = if fused {
                ad::rope(&view, &cos, &sin).expect("the custom op runs")
            } else {
                let halves = view.clone().chunk(2, 3);
                let rotated = Tensor::cat(vec![halves[1].clone().neg(), halves[0].clone()], 3);
                view.clone() * cos.clone() + rotated * sin.clone()
            };
            let grads = (y.clone() * wq.clone()).sum().backward();
            [values(y.inner()), values(q.grad(&grads).unwrap())]
        };
        for (name, (a, b)) in ["values", "dx"].iter().zip(run(true).iter().zip(&run(false))) {
            assert!(close(a, b), "rope: {name} differ");
        }
    }

    /// LayerNorm: the host pass (inference) and the custom autodiff op give burn's decomposed
    /// values and the gradients of x, weight and bias, over more rows than one task's block.
    #[test]
    fn layer_norm_matches_burns_values_and_gradients() {
        let device = Device::flex().autodiff();
        device.seed(13);
        let plain = device.clone().without_autodiff();
        let dist = burn::tensor::Distribution::Normal(0.5, 2.0);
        let close = |a: &[f32], b: &[f32]| {
            a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-5 + 1e-4 * y.abs())
        };
        let (x0, w0, b0) = (
            Tensor::<3>::random([3, 50, 21], dist, &plain),
            Tensor::<1>::random([21], dist, &plain),
            Tensor::<1>::random([21], dist, &plain),
        );
        let reference = |x: Tensor<3>, w: &Tensor<1>, b: &Tensor<1>| {
            let centred = x.clone() - x.mean_dim(2);
            let normed = centred.clone() * (centred.square().mean_dim(2) + 1e-6).sqrt().recip();
            normed * crate::nn::expand_last::<3>(w.clone()) + crate::nn::expand_last::<3>(b.clone())
        };
        let host = values(layer_norm(x0.clone(), &w0, &b0, 1e-6));
        assert!(close(&host, &values(reference(x0.clone(), &w0, &b0))), "host LayerNorm differs");
        let g0 = Tensor::<3>::random([3, 50, 21], dist, &plain).autodiff();
        let run = |fused: bool| {
            let (x, w, b) = (
                x0.clone().autodiff().require_grad(),
                w0.clone().autodiff().require_grad(),
                b0.clone().autodiff().require_grad(),
            );
            let y = if fused {
                ad::layer_norm(&x, &w, &b, 1e-6).expect("the custom op runs")
            } else {
                reference(x.clone(), &w, &b)
            };
            let grads = (y.clone() * g0.clone()).sum().backward();
            [
                values(y.inner()),
                values(x.grad(&grads).unwrap()),
                values(w.grad(&grads).unwrap()),
                values(b.grad(&grads).unwrap()),
            ]
        };
        for (name, (a, b)) in ["values", "dx", "dweight", "dbias"].iter().zip(run(true).iter().zip(&run(false))) {
            assert!(close(a, b), "LayerNorm: {name} differ");
        }
    }

    #[test]
    fn host_norm_and_rope_equal_the_differentiable_ops() {
        let device = Device::flex();
        device.seed(9);
        let dist = burn::tensor::Distribution::Normal(0.0, 2.0);
        let x = Tensor::<3>::random([2, 5, 8], dist, &device);
        let (scale, shift) =
            (Tensor::<3>::random([2, 1, 8], dist, &device), Tensor::<3>::random([2, 1, 8], dist, &device));
        let normed = x.clone() * (x.clone().square().mean_dim(2) + 1e-6).sqrt().recip();
        let reference = normed.clone() * (scale.clone() + 1.0) + shift.clone();
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-5 + 1e-5 * y.abs());
        let ours = rms_modulate(x.clone(), 1e-6, &scale, Some(&shift));
        assert!(close(&values(ours), &values(reference)), "adaptive norm differs");
        let w = Tensor::<3>::random([1, 1, 8], dist, &device);
        let ours = rms_modulate(x.clone(), 1e-6, &w, None);
        assert!(close(&values(ours), &values(normed * (w + 1.0))), "plain norm differs");
        // RoPE on a strided (heads-first view) input, as the layers call it.
        let q = Tensor::<4>::random([2, 5, 3, 8], dist, &device).swap_dims(1, 2); // [2, 3, 5, 8]
        let pos = vec![vec![0i64, 1, 2, 3, 4], vec![3, 4, 5, 6, 7]];
        let (cos, sin) = crate::nn::rope_tables(&pos, 8, &device);
        let halves = q.clone().chunk(2, 3);
        let rotated = Tensor::cat(vec![halves[1].clone().neg(), halves[0].clone()], 3);
        let reference = q.clone() * cos.clone() + rotated * sin.clone();
        let ours = rope(q, &cos, &sin);
        assert!(close(&values(ours), &values(reference)), "rope differs");
    }
}
