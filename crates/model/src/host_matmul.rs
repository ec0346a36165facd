//! Matrix products of the inference device written straight into their output buffer, and the
//! fused attention built on them (DESIGN.md §3, "host kernels").
//!
//! burn-flex's matmul allocates its output zeroed and then copies it once more to realign it
//! (`FlexTensor::empty` → `Bytes::from_bytes_vec`), and its batched product threads over the
//! batch only through gemm's own splitting: at batch 16 of the `tiny` preset the two copies
//! were 13% and the attention's score/probability tensors a further 13% of an inference. Here
//! each product is one or more single-threaded sgemm calls (the gemm crate burn-flex links)
//! into a fresh buffer that becomes the tensor without a copy; the work is cut into one block
//! per thread by columns (few rows: the expert's 64 action tokens, SigLIP's patches) or by rows
//! (many rows: a batch), and attention runs one (batch row, head) pair per task — scores,
//! masked softmax and the product with the values in a task-local buffer, written into the
//! `[B, S, Nh, Dh]` layout the output projection reads.

use burn::prelude::*;
use burn::tensor::DType;
use burn_flex::{Flex, FlexTensor};
use rayon::prelude::*;

/// Rows below which a product is cut by columns, from which by rows. Measured on the full-size
/// shapes with cold weights (two cores, GFLOP/s, gemm's own threading vs column cut): 64 rows
/// (the expert) 72 vs 158, 256 (SigLIP, one image) 148 vs 252, 456 (the backbone's prefix)
/// 213–252 vs 241–273, 968 (three images) 281 vs 260.
const FEW_ROWS: usize = 400;
/// Work (m·n·k) from which a matmul is worth more than one thread (burn-flex's own threshold).
const PARALLEL_WORK: usize = 192 * 192 * 192;
/// Weight elements (4 MiB of f32) from which a product is bound by reading the weight.
const BIG_WEIGHT: usize = 1 << 20;

/// An f32 matrix inside a host buffer: its first element's address and its strides (elements).
#[derive(Clone, Copy, Debug)]
struct Mat {
    at: usize,
    rs: isize,
    cs: isize,
}

impl Mat {
    /// The sub-matrix starting `rows` rows and `cols` columns further.
    fn offset(self, rows: usize, cols: usize) -> Mat {
        let delta = rows as isize * self.rs + cols as isize * self.cs;
        Mat { at: (self.at as isize + delta * 4) as usize, ..self }
    }

    fn transposed(self) -> Mat {
        Mat { at: self.at, rs: self.cs, cs: self.rs }
    }
}

/// `dst ← beta · lhs · rhs` for an `m × k` by `k × n` product on this thread; `dst` is
/// row-major with row stride `dst_rs`.
///
/// # Safety
/// `lhs`, `rhs` address live f32 buffers holding the `m × k` and `k × n` matrices their
/// strides describe, and `dst` is valid for writes of the `m × n` matrix (it is only written:
/// `read_dst` is false), which no other thread touches meanwhile.
unsafe fn sgemm(m: usize, n: usize, k: usize, dst: *mut f32, dst_rs: isize, lhs: Mat, rhs: Mat, beta: f32) {
    // SAFETY: the caller's contract is gemm's.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs,
            false,
            lhs.at as *const f32,
            lhs.cs,
            lhs.rs,
            rhs.at as *const f32,
            rhs.cs,
            rhs.rs,
            0.0,
            beta,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// A tensor on the host path (f32 on the Flex device, no autodiff) as its Flex primitive.
fn host_primitive<const D: usize>(t: &Tensor<D>) -> Option<FlexTensor> {
    if t.is_autodiff() || t.dtype() != DType::F32 || t.device() != Device::flex() {
        return None;
    }
    t.clone().try_into_primitive::<Flex>().ok()
}

/// The address of a Flex tensor's first element and its strides.
fn layout(t: &FlexTensor) -> (usize, Vec<isize>) {
    let data = &t.storage::<f32>()[t.layout().start_offset()..];
    (data.as_ptr() as usize, t.layout().strides().to_vec())
}

/// A buffer of `len` f32 that `fill` writes completely (through its raw address) before it is
/// read.
fn written(len: usize, fill: impl FnOnce(usize)) -> Vec<f32> {
    let mut out = Vec::<f32>::with_capacity(len);
    fill(out.as_mut_ptr() as usize);
    // SAFETY: `fill` wrote every one of the `len` elements (the callers' products cover their
    // whole `m × n` output), and the capacity is `len`.
    unsafe { out.set_len(len) };
    out
}

/// `x · w` (`x` `[M, K]`, `w` `[K, N]`) on the host path; `None` where it does not apply (then
/// burn's matmul runs).
pub fn matmul(x: &Tensor<2>, w: &Tensor<2>) -> Option<Tensor<2>> {
    let (xp, wp) = (host_primitive(x)?, host_primitive(w)?);
    let ([m, k], n) = (x.dims(), w.dims()[1]);
    let threads = rayon::current_num_threads();
    Some(Tensor::from_data(TensorData::new(blocked_product(&xp, &wp, m, k, n, threads), [m, n]), &x.device()))
}

/// The product of [`matmul`] cut into at most `threads` blocks: by columns (a multiple of 16)
/// when there are few rows, by rows otherwise, one block when the work is too small to share.
fn blocked_product(x: &FlexTensor, w: &FlexTensor, m: usize, k: usize, n: usize, threads: usize) -> Vec<f32> {
    let ((xa, xs), (wa, ws)) = (layout(x), layout(w));
    let (lhs, rhs) = (Mat { at: xa, rs: xs[0], cs: xs[1] }, Mat { at: wa, rs: ws[0], cs: ws[1] });
    // Enough work, or a weight big enough that reading it dominates (the adaRMS projections'
    // single row per Euler step: 14 → 19 GB/s read on two threads).
    let worth = threads > 1 && (m * n * k >= PARALLEL_WORK || k * n >= BIG_WEIGHT);
    let by_columns = worth && m < FEW_ROWS && n >= 32 * threads;
    let by_rows = worth && m >= FEW_ROWS;
    written(m * n, |out| {
        let block = |r0: usize, rows: usize, c0: usize, cols: usize| {
            let dst = (out as *mut f32).wrapping_add(r0 * n + c0);
            // SAFETY: x and w are borrowed for the call and laid out as their strides say; the
            // blocks tile the `[m, n]` output, each writing only its own rows and columns.
            unsafe { sgemm(rows, cols, k, dst, n as isize, lhs.offset(r0, 0), rhs.offset(0, c0), 1.0) }
        };
        if by_columns {
            let chunk = n.div_ceil(threads * 16) * 16;
            (0..n).into_par_iter().step_by(chunk).for_each(|c0| block(0, m, c0, chunk.min(n - c0)));
        } else if by_rows {
            let chunk = m.div_ceil(threads);
            (0..m).into_par_iter().step_by(chunk).for_each(|r0| block(r0, chunk.min(m - r0), 0, n));
        } else {
            block(0, m, 0, n);
        }
    })
}

/// Scaled dot-product attention on the host path, `None` where it does not apply. q
/// `[B, Nh, Sq, Dh]`, k/v `[B, Nkv, Sk, Dh]` (any strides), bias `[B, 1, Sq, Sk]` (contiguous;
/// absent: no mask). Returns `[B, Nh, Sq, Dh]` as a view of a `[B, Sq, Nh, Dh]` buffer, so the
/// callers' `swap_dims(1, 2)` to `[B, Sq, Nh·Dh]` costs nothing.
pub fn attention(
    q: &Tensor<4>,
    k: &Tensor<4>,
    v: &Tensor<4>,
    bias: Option<&Tensor<4>>,
    scale: f32,
) -> Option<Tensor<4>> {
    let (qp, kp, vp) = (host_primitive(q)?, host_primitive(k)?, host_primitive(v)?);
    let bp = match bias {
        Some(b) => Some(host_primitive(b)?).filter(|p| p.is_contiguous() && p.layout().start_offset() == 0),
        None => None,
    };
    if bias.is_some() && bp.is_none() {
        return None;
    }
    let [b, nh, sq, dh] = q.dims();
    let [_, nkv, sk, _] = k.dims();
    let bias_values = bp.as_ref().map(|p| &p.storage::<f32>()[..b * sq * sk]);
    let shape = Shape { nh, rep: nh / nkv, sq, sk, dh };
    let out = written(b * sq * nh * dh, |out| {
        (0..b * nh).into_par_iter().for_each(|task| {
            let (bi, h) = (task / nh, task % nh);
            let bias = bias_values.map(|all| &all[bi * sq * sk..(bi + 1) * sq * sk]);
            // SAFETY: q, k, v are borrowed for the call; task (bi, h) writes only its own
            // `[Sq, Dh]` slots of the `[B, Sq, Nh, Dh]` output, which no other task touches.
            unsafe { attend_head(&shape, (layout(&qp), layout(&kp), layout(&vp)), bias, scale, out, bi, h) }
        })
    });
    Some(Tensor::<4>::from_data(TensorData::new(out, [b, sq, nh, dh]), &q.device()).swap_dims(1, 2))
}

/// Sizes of one attention call.
struct Shape {
    nh: usize,
    rep: usize,
    sq: usize,
    sk: usize,
    dh: usize,
}

type Strided = (usize, Vec<isize>);

/// One (batch row, query head) pair of [`attention`]: scores, softmax, then the values.
///
/// # Safety
/// The addresses and strides describe live q/k/v buffers of `shape`, and `out` is valid for
/// writes of the whole `[B, Sq, Nh, Dh]` output, of which this call writes row `bi`, head `h`.
unsafe fn attend_head(
    shape: &Shape,
    (q, k, v): (Strided, Strided, Strided),
    bias: Option<&[f32]>,
    scale: f32,
    out: usize,
    bi: usize,
    h: usize,
) {
    let Shape { rep, sq, sk, .. } = *shape;
    let g = h / rep;
    let head = |(addr, s): &Strided, head: usize| {
        let base = Mat { at: *addr, rs: s[2], cs: s[3] };
        let delta = bi as isize * s[0] + head as isize * s[1];
        Mat { at: (base.at as isize + 4 * delta) as usize, ..base }
    };
    let (qm, km, vm) = (head(&q, h), head(&k, g), head(&v, g));
    SCORES.with_borrow_mut(|scores| {
        scores.resize(sq * sk, 0.0);
        // SAFETY: the caller's contract; `scores` is this thread's own buffer.
        unsafe { scores_softmax_values(shape, (qm, km, vm), bias, scale, scores, out, bi, h) }
    })
}

thread_local! {
    /// Each thread's `[Sq, Sk]` score buffer, reused from task to task (a fresh one per head
    /// cost a zeroing pass and page faults).
    static SCORES: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// [`attend_head`]'s work on one head's q and its group's k, v, with `scores` as scratch.
///
/// # Safety
/// As [`attend_head`]; `scores` holds `Sq·Sk` elements.
#[allow(clippy::too_many_arguments)]
unsafe fn scores_softmax_values(
    shape: &Shape,
    (qm, km, vm): (Mat, Mat, Mat),
    bias: Option<&[f32]>,
    scale: f32,
    scores: &mut [f32],
    out: usize,
    bi: usize,
    h: usize,
) {
    let Shape { nh, sq, sk, dh, .. } = *shape;
    let probs = Mat { at: scores.as_ptr() as usize, rs: sk as isize, cs: 1 };
    // SAFETY: the caller's contract.
    unsafe {
        match bias {
            Some(bias) => {
                sgemm(sq, sk, dh, scores.as_mut_ptr(), sk as isize, qm, km.transposed(), 1.0);
                crate::kernels::masked_softmax_block(scores, bias, sk, scale);
            }
            None => {
                sgemm(sq, sk, dh, scores.as_mut_ptr(), sk as isize, qm, km.transposed(), scale);
                crate::kernels::softmax_block(scores, sk);
            }
        }
        let dst = (out as *mut f32).wrapping_add((bi * sq * nh + h) * dh);
        sgemm(sq, dh, sk, dst, (nh * dh) as isize, probs, vm, 1.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Distribution, activation};

    fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    fn close(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-4 + 1e-5 * y.abs())
    }

    /// Transposed views of row-major transposes: the same values, strided.
    fn strided(t: Tensor<2>) -> Tensor<2> {
        Tensor::<2>::from_data(t.clone().transpose().into_data(), &t.device()).transpose()
    }

    /// Every cut (columns, rows, one block) and thread count gives burn's product, on contiguous
    /// and strided operands.
    #[test]
    fn blocked_products_equal_burns() {
        let device = Device::flex();
        device.seed(11);
        let dist = Distribution::Normal(0.0, 1.0);
        for (m, k, n) in [(64, 300, 1000), (900, 64, 250), (7, 5, 3)] {
            let x = Tensor::<2>::random([m, k], dist, &device);
            let w = Tensor::<2>::random([k, n], dist, &device);
            let reference = values(x.clone().matmul(w.clone()));
            for (xs, ws) in [(x.clone(), w.clone()), (strided(x.clone()), strided(w.clone()))] {
                let (xp, wp) = (host_primitive(&xs).unwrap(), host_primitive(&ws).unwrap());
                for threads in [1, 2, 3, 5] {
                    let ours = blocked_product(&xp, &wp, m, k, n, threads);
                    assert!(close(&ours, &reference), "{m}×{k}×{n}, {threads} threads differ");
                }
                assert!(close(&values(matmul(&xs, &ws).expect("host path")), &reference));
            }
        }
        assert!(matmul(&Tensor::<2>::ones([2, 2], &device).autodiff(), &Tensor::ones([2, 2], &device)).is_none());
    }

    /// The fused attention equals the decomposed one (burn's matmuls and softmax): grouped
    /// queries, a padding mask, no mask, and strided (heads-first view) queries and keys.
    #[test]
    fn fused_attention_equals_the_decomposed_ops() {
        let device = Device::flex();
        device.seed(5);
        let dist = Distribution::Normal(0.0, 1.5);
        let (b, nh, nkv, sq, sk, dh) = (2, 4, 2, 5, 9, 8);
        let q = Tensor::<4>::random([b, sq, nh, dh], dist, &device).swap_dims(1, 2);
        let k = Tensor::<4>::random([b, sk, nkv, dh], dist, &device).swap_dims(1, 2);
        let v = Tensor::<4>::random([b, nkv, sk, dh], dist, &device);
        let allowed: Vec<bool> = (0..b * sq * sk).map(|i| i % 5 != 2).collect();
        let bias = crate::nn::mask_bias(&allowed, b, sq, sk, &device);
        let scale = 0.35;
        let reference = |bias: Option<&Tensor<4>>| {
            let mut scores = q.clone().matmul(repeat_kv(k.clone(), nh / nkv).swap_dims(2, 3)).mul_scalar(scale);
            if let Some(bias) = bias {
                scores = scores + bias.clone();
            }
            values(activation::softmax(scores, 3).matmul(repeat_kv(v.clone(), nh / nkv)))
        };
        for bias in [Some(&bias), None] {
            let ours = attention(&q, &k, &v, bias, scale as f32).expect("host path");
            assert_eq!(ours.dims(), [b, nh, sq, dh]);
            assert!(close(&values(ours), &reference(bias)), "mask {}: attention differs", bias.is_some());
        }
    }

    /// `[B, Nkv, S, Dh]` → `[B, Nkv·rep, S, Dh]`, each kv head repeated for its `rep` query heads.
    fn repeat_kv(t: Tensor<4>, rep: usize) -> Tensor<4> {
        let [b, nkv, s, dh] = t.dims();
        t.unsqueeze_dim::<5>(2).repeat_dim(2, rep).reshape([b, nkv * rep, s, dh])
    }
}
