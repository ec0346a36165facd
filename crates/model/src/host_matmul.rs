//! Matrix products of the Flex device written straight into their output buffer (DESIGN.md §3,
//! "host kernels"); `host_attention` builds the fused attention on them.
//!
//! burn-flex's matmul allocates its output zeroed and then copies it once more to realign it
//! (`FlexTensor::empty` → `Bytes::from_bytes_vec`), and its batched product threads over the
//! batch only through gemm's own splitting: at batch 16 of the `tiny` preset the two copies
//! were 13% and the attention's score/probability tensors a further 13% of an inference. Here
//! each product is one or more single-threaded sgemm calls (the gemm crate burn-flex links)
//! into a fresh buffer that becomes the tensor without a copy; the work is cut into one block
//! per thread by columns (few rows: the expert's 64 action tokens, SigLIP's patches) or by rows
//! (many rows: a batch). On an autodiff device over Flex the same products run as a custom
//! autodiff op (`ad`), both backward products included.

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

/// Sets up the host kernels' pool (rayon's global one) before its first use: one worker per
/// core, each with the 8 MiB stack of a main thread, since whole commands run on a worker
/// ([`on_pool`]). Later calls, and a pool already built, leave it as it is.
pub fn init_pool() {
    let _ = rayon::ThreadPoolBuilder::new().stack_size(8 << 20).build_global();
}

/// Runs `f` on a worker of the host kernels' pool (where it already is, in place). Called from
/// outside the pool, every attention and every product that splits its work would hand all its
/// blocks to the workers and put the caller to sleep until they finish — a wake-up and a sleep
/// per call, 30% of a `tiny` inference at batch 1 in the kernel's scheduler. On a worker, the
/// caller runs one block itself while the other worker takes the rest.
pub fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() {
        return f();
    }
    let mut out = None;
    rayon::scope(|_| out = Some(f()));
    out.expect("the scope ran its body")
}

/// An f32 matrix inside a host buffer: its first element's address and its strides (elements).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Mat {
    pub(crate) at: usize,
    pub(crate) rs: isize,
    pub(crate) cs: isize,
}

impl Mat {
    /// The sub-matrix starting `rows` rows and `cols` columns further.
    fn offset(self, rows: usize, cols: usize) -> Mat {
        let delta = rows as isize * self.rs + cols as isize * self.cs;
        Mat { at: (self.at as isize + delta * 4) as usize, ..self }
    }

    pub(crate) fn transposed(self) -> Mat {
        Mat { at: self.at, rs: self.cs, cs: self.rs }
    }
}

/// `dst ← beta · lhs · rhs` for an `m × k` by `k × n` product on this thread; `dst` is
/// row-major with row stride `dst_rs`.
///
/// # Safety
/// `lhs`, `rhs` address live f32 buffers holding the `m × k` and `k × n` matrices their
/// strides describe, and `dst` is valid for writes of the `m × n` matrix (it is only written),
/// which no other thread touches meanwhile.
#[allow(clippy::too_many_arguments)] // gemm's own shape: sizes, destination, operands, scale
pub(crate) unsafe fn sgemm(m: usize, n: usize, k: usize, dst: *mut f32, dst_rs: isize, lhs: Mat, rhs: Mat, beta: f32) {
    // SAFETY: the caller's contract.
    unsafe { sgemm_into(m, n, k, dst, dst_rs, lhs, rhs, beta, false) }
}

/// [`sgemm`], adding to `dst` (which is then also read) when `accumulate`.
///
/// # Safety
/// As [`sgemm`]; with `accumulate`, `dst` holds initialised values.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn sgemm_into(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    dst_rs: isize,
    lhs: Mat,
    rhs: Mat,
    beta: f32,
    accumulate: bool,
) {
    // SAFETY: the caller's contract is gemm's (`read_dst` = `accumulate`, dst ← 1·dst + β·l·r).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs,
            accumulate,
            lhs.at as *const f32,
            lhs.cs,
            lhs.rs,
            rhs.at as *const f32,
            rhs.cs,
            rhs.rs,
            1.0,
            beta,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// A tensor on the host path (f32 on the Flex device, no autodiff) as its Flex primitive.
pub(crate) fn host_primitive<const D: usize>(t: &Tensor<D>) -> Option<FlexTensor> {
    if t.is_autodiff() || t.dtype() != DType::F32 || t.device() != Device::flex() {
        return None;
    }
    t.clone().try_into_primitive::<Flex>().ok()
}

/// The address of a Flex tensor's first element and its strides.
pub(crate) fn layout(t: &FlexTensor) -> (usize, Vec<isize>) {
    let data = &t.storage::<f32>()[t.layout().start_offset()..];
    (data.as_ptr() as usize, t.layout().strides().to_vec())
}

/// A buffer of `len` f32 that `fill` writes completely (through its raw address) before it is
/// read.
pub(crate) fn written(len: usize, fill: impl FnOnce(usize)) -> Vec<f32> {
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

/// A 2-D Flex tensor as a matrix (transposed: its strides swapped).
fn mat(t: &FlexTensor, transpose: bool) -> Mat {
    let (at, s) = layout(t);
    let m = Mat { at, rs: s[0], cs: s[1] };
    if transpose { m.transposed() } else { m }
}

/// The product of [`matmul`] on Flex tensors.
fn blocked_product(x: &FlexTensor, w: &FlexTensor, m: usize, k: usize, n: usize, threads: usize) -> Vec<f32> {
    blocked(mat(x, false), mat(w, false), m, k, n, threads)
}

/// `lhs · rhs` (`m × k` by `k × n`) cut into at most `threads` blocks: by columns (a multiple
/// of 16) when there are few rows, by rows otherwise, one block when the work is too small to
/// share.
///
/// The operands must address live buffers laid out as their strides say (every caller passes
/// a borrowed Flex tensor's).
fn blocked(lhs: Mat, rhs: Mat, m: usize, k: usize, n: usize, threads: usize) -> Vec<f32> {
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

/// The matmul of an autodiff device over Flex (training, GRPO, DPO) as a custom autodiff
/// operation: the forward and both backward products (`dx = g·wᵀ`, `dw = xᵀ·g`) are
/// [`blocked`] products, threaded as the inference device's, where burn-flex threads only
/// products of more than 192³ multiply-adds. Anything else — another backend, a dtype other
/// than f32 — gets `None`, and the caller runs burn's matmul.
pub mod ad {
    use super::*;
    use burn_autodiff::Autodiff;
    use burn_autodiff::checkpoint::base::Checkpointer;
    use burn_autodiff::checkpoint::strategy::NoCheckpointing;
    use burn_autodiff::grads::Gradients;
    use burn_autodiff::ops::{Backward, Ops, OpsKind, binary};

    type Ad = Autodiff<Flex>;

    /// The operands a product's backward pass reads.
    #[derive(Clone)]
    pub struct Operands {
        x: FlexTensor,
        w: FlexTensor,
    }

    impl core::fmt::Debug for Operands {
        fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
            write!(f, "Operands({:?} · {:?})", self.x.layout().shape(), self.w.layout().shape())
        }
    }

    #[derive(Debug)]
    struct MatmulBackward;

    impl Backward<Flex, 2> for MatmulBackward {
        type State = Operands;
        fn backward(self, ops: Ops<Operands, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
            let Operands { x, w } = ops.state;
            binary::<Flex, _, _>(
                ops.parents,
                ops.node,
                grads,
                |g| product(&g, false, &w, true),
                |g| product(&x, true, &g, false),
            );
        }
    }

    /// `a·b` with either operand transposed (a stride swap, no copy), as a new Flex tensor.
    fn product(a: &FlexTensor, ta: bool, b: &FlexTensor, tb: bool) -> FlexTensor {
        let dims = |t: &FlexTensor, tr: bool| {
            let s = t.layout().shape();
            if tr { (s[1], s[0]) } else { (s[0], s[1]) }
        };
        let ((m, k), (_, n)) = (dims(a, ta), dims(b, tb));
        let out = blocked(mat(a, ta), mat(b, tb), m, k, n, rayon::current_num_threads());
        FlexTensor::from_data(TensorData::new(out, [m, n]))
    }

    /// `x · w` (`[M, K]` by `[K, N]`) as a tracked product on `Autodiff<Flex>`.
    pub fn matmul(x: &Tensor<2>, w: &Tensor<2>) -> Option<Tensor<2>> {
        if x.dtype() != DType::F32 || w.dtype() != DType::F32 || !x.is_autodiff() || !w.is_autodiff() {
            return None;
        }
        let (xa, wa) = (x.clone().try_into_primitive::<Ad>().ok()?, w.clone().try_into_primitive::<Ad>().ok()?);
        let (xp, wp) = (xa.primitive().clone(), wa.primitive().clone());
        let y = product(&xp, false, &wp, false);
        let out = match MatmulBackward.prepare::<NoCheckpointing>([xa.node(), wa.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(Operands { x: xp, w: wp }, y),
            OpsKind::UnTracked(prep) => prep.finish(y),
        };
        Some(Tensor::from_primitive::<Ad>(out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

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

    /// `on_pool` runs its closure on a worker of the pool and returns its value; on a worker it
    /// runs in place (the same thread).
    #[test]
    fn on_pool_runs_on_a_worker_and_in_place_there() {
        assert_eq!(rayon::current_thread_index(), None, "the test thread is not a worker");
        let (outer, inner) = on_pool(|| {
            let here = rayon::current_thread_index();
            (here, on_pool(rayon::current_thread_index))
        });
        assert!(outer.is_some(), "the closure ran outside the pool");
        assert_eq!(inner, outer, "a nested call moved to another worker");
        assert_eq!(on_pool(|| 6 * 7), 42);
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

    /// The autodiff product gives burn's values and both gradients, on a strided operand too,
    /// and with only one operand tracked.
    #[test]
    fn autodiff_product_matches_burns_values_and_gradients() {
        let device = Device::flex();
        device.seed(3);
        let dist = Distribution::Normal(0.0, 1.0);
        for (m, k, n) in [(500, 64, 96), (40, 300, 1000), (3, 5, 7)] {
            let x0 = Tensor::<2>::random([m, k], dist, &device);
            let w0 = strided(Tensor::<2>::random([k, n], dist, &device));
            let probe = Tensor::<2>::random([m, n], dist, &device).autodiff();
            let run = |ours: bool| {
                let (x, w) = (x0.clone().autodiff().require_grad(), w0.clone().autodiff().require_grad());
                let y = if ours { ad::matmul(&x, &w).expect("the custom op") } else { x.clone().matmul(w.clone()) };
                let grads = (y.clone() * probe.clone()).sum().backward();
                (values(y.inner()), values(x.grad(&grads).unwrap()), values(w.grad(&grads).unwrap()))
            };
            let (a, b) = (run(true), run(false));
            assert!(close(&a.0, &b.0) && close(&a.1, &b.1) && close(&a.2, &b.2), "{m}×{k}×{n} differs");
        }
        // Only the weight tracked (an input that needs no gradient).
        let w = Tensor::<2>::ones([4, 3], &device).autodiff().require_grad();
        let y = ad::matmul(&Tensor::<2>::ones([2, 4], &device).autodiff(), &w).unwrap();
        let g = w.grad(&y.sum().backward()).unwrap();
        assert_eq!(values(g), vec![2.0; 12]);
    }
}
