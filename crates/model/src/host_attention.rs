//! Attention on the Flex device (DESIGN.md §3, "host kernels"): one task per (batch row, query
//! head) — or, for a backward pass, per (batch row, kv head) — whose scores, softmax and
//! products with the values live in a task-local buffer, built on `host_matmul`'s single-threaded
//! products. The `[B, Nh, Sq, Sk]` score and probability tensors burn's decomposed attention
//! allocates are never materialised: at batch 16 of the `tiny` preset they were 13% of an
//! inference, and in training their fresh multi-megabyte buffers cost a page fault per 4 KiB
//! (14% of a step in the kernel's page clearing).
//!
//! Inference: [`attention`] writes `[B, Sq, Nh, Dh]`, the layout the output projection reads.
//! Training (`ad`): a custom autodiff op keeping only each row's softmax maximum and 1/Σ; the
//! backward recomputes the probabilities from them (the same operations, so the same values)
//! and runs `dV = Pᵀ·dO`, `dP = dO·Vᵀ`, `dS = scale·P ⊙ (dP − rowsum(P ⊙ dP))`, `dQ = dS·K`,
//! `dK = dSᵀ·Q`, the query heads of a kv group accumulating into its dK and dV.

use crate::host_matmul::{Mat, host_primitive, layout, sgemm, written};
use crate::kernels::attention_rows;
use burn::prelude::*;
use burn_flex::FlexTensor;
use rayon::prelude::*;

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
    let ([b, nh, sq, dh], [_, nkv, sk, _]) = (q.dims(), k.dims());
    let d = Dims { b, nh, nkv, sq, sk, dh };
    let bias_values = bp.as_ref().map_or(&[][..], |p| &p.storage::<f32>()[..b * sq * sk]);
    let layouts = (layout(&qp), layout(&kp), layout(&vp));
    let out = written(b * sq * nh * dh, |out| {
        (0..b * nh).into_par_iter().for_each(|task| {
            let (bi, h) = (task / nh, task % nh);
            let bias =
                if bias_values.is_empty() { bias_values } else { &bias_values[bi * sq * sk..(bi + 1) * sq * sk] };
            // SAFETY: q, k, v are borrowed for the call; task (bi, h) writes only its own
            // `[Sq, Dh]` slots of the `[B, Sq, Nh, Dh]` output, which no other task touches.
            unsafe { attend_head(&d, &layouts, bias, scale, out, (bi, h), None) }
        })
    });
    Some(Tensor::<4>::from_data(TensorData::new(out, [b, sq, nh, dh]), &q.device()).swap_dims(1, 2))
}

/// Sizes of one attention call.
#[derive(Clone, Copy, Debug)]
struct Dims {
    b: usize,
    nh: usize,
    nkv: usize,
    sq: usize,
    sk: usize,
    dh: usize,
}

type Strided = (usize, Vec<isize>);

/// Head `head` of batch row `bi` of a `[B, N, S, Dh]` tensor (its rows S, columns Dh).
fn head((addr, s): &Strided, bi: usize, head: usize) -> Mat {
    Mat { at: (*addr as isize + 4 * (bi as isize * s[0] + head as isize * s[1])) as usize, rs: s[2], cs: s[3] }
}

thread_local! {
    /// Each thread's `[Sq, Sk]` score buffer, reused from task to task (a fresh one per head
    /// cost a zeroing pass and page faults).
    static SCORES: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// One (batch row `bi`, query head `h`) pair of the forward: scores, mask and softmax (`bias`
/// this row's `[Sq, Sk]` block, empty without a mask), then the values, written as head h of
/// row bi of the `[B, Sq, Nh, Dh]` output at `out`. With `stats` the softmax also keeps each
/// row's maximum and 1/Σ there (the autodiff op's backward reads them).
///
/// # Safety
/// The addresses and strides describe live q/k/v buffers of `d`, and `out` is valid for writes
/// of the whole output, of which no other task writes head h of row bi.
unsafe fn attend_head(
    d: &Dims,
    (q, k, v): &(Strided, Strided, Strided),
    bias: &[f32],
    scale: f32,
    out: usize,
    (bi, h): (usize, usize),
    stats: Option<(&mut [f32], &mut [f32])>,
) {
    let g = h / (d.nh / d.nkv);
    let (qm, km, vm) = (head(q, bi, h), head(k, bi, g), head(v, bi, g));
    let dst = (out as *mut f32).wrapping_add((bi * d.sq * d.nh + h) * d.dh);
    SCORES.with_borrow_mut(|p| {
        p.resize(d.sq * d.sk, 0.0);
        let pm = Mat { at: p.as_ptr() as usize, rs: d.sk as isize, cs: 1 };
        // SAFETY: the caller's contract; `p` is this thread's own buffer of Sq·Sk values.
        unsafe {
            // Without a mask or statistics the scale goes into the product (one pass fewer).
            let beta = if bias.is_empty() && stats.is_none() { scale } else { 1.0 };
            sgemm(d.sq, d.sk, d.dh, p.as_mut_ptr(), d.sk as isize, qm, km.transposed(), beta);
            match stats {
                Some((mx, iv)) => attention_rows::forward(p, bias, d.sk, scale, mx, iv),
                None if bias.is_empty() => crate::kernels::softmax_block(p, d.sk),
                None => crate::kernels::masked_softmax_block(p, bias, d.sk, scale),
            }
            sgemm(d.sq, d.dh, d.sk, dst, (d.nh * d.dh) as isize, pm, vm, 1.0);
        }
    })
}

/// Attention as a custom autodiff op on `Autodiff<Flex>` (the module docs give the passes).
pub mod ad {
    use super::*;
    use crate::host_matmul::sgemm_into;
    use burn::tensor::DType;
    use burn_autodiff::Autodiff;
    use burn_autodiff::checkpoint::base::Checkpointer;
    use burn_autodiff::checkpoint::strategy::NoCheckpointing;
    use burn_autodiff::grads::Gradients;
    use burn_autodiff::ops::{Backward, Ops, OpsKind};
    use burn_flex::Flex;
    use std::sync::Arc;

    type Ad = Autodiff<Flex>;

    /// What the backward pass reads: the inputs, the bias, each row's softmax maximum and 1/Σ
    /// (`[B, Nh, Sq]`).
    #[derive(Clone)]
    pub struct Saved {
        q: FlexTensor,
        k: FlexTensor,
        v: FlexTensor,
        bias: Option<FlexTensor>,
        max: Arc<Vec<f32>>,
        inv: Arc<Vec<f32>>,
        dims: Dims,
        scale: f32,
    }

    impl core::fmt::Debug for Saved {
        fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
            write!(f, "Saved({:?})", self.dims)
        }
    }

    #[derive(Debug)]
    struct AttentionBackward;

    impl Backward<Flex, 3> for AttentionBackward {
        type State = Saved;
        fn backward(self, ops: Ops<Saved, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
            let grad = grads.consume::<Flex>(&ops.node);
            let [dq, dk, dv] = backward(&ops.state, &grad);
            for (parent, g) in ops.parents.iter().zip([dq, dk, dv]) {
                if let Some(node) = parent {
                    grads.register::<Flex>(node.id, g);
                }
            }
        }
    }

    /// Batch row `bi`'s block of the bias (empty without one).
    fn bias_block(bias: &Option<FlexTensor>, d: Dims, bi: usize) -> &[f32] {
        bias.as_ref().map_or(&[][..], |t| &t.storage::<f32>()[bi * d.sq * d.sk..(bi + 1) * d.sq * d.sk])
    }

    /// q `[B, Nh, Sq, Dh]`, k/v `[B, Nkv, Sk, Dh]` on `Autodiff<Flex>` (any strides), bias
    /// `[B, 1, Sq, Sk]` untracked (absent: no mask) → `[B, Nh, Sq, Dh]`; `None` where the op
    /// does not apply.
    pub fn attention(
        q: &Tensor<4>,
        k: &Tensor<4>,
        v: &Tensor<4>,
        bias: Option<&Tensor<4>>,
        scale: f32,
    ) -> Option<Tensor<4>> {
        if [q, k, v].iter().any(|t| t.dtype() != DType::F32 || !t.is_autodiff()) {
            return None;
        }
        let prim = |t: &Tensor<4>| t.clone().try_into_primitive::<Ad>().ok();
        let (qa, ka, va) = (prim(q)?, prim(k)?, prim(v)?);
        let bias = match bias.map(prim) {
            Some(None) => return None,
            Some(Some(b)) if b.is_tracked() => return None,
            Some(Some(b)) => Some(contiguous(b.primitive().clone())),
            None => None,
        };
        let ([b, nh, sq, dh], [_, nkv, sk, _]) = (q.dims(), k.dims());
        let d = Dims { b, nh, nkv, sq, sk, dh };
        let (qp, kp, vp) = (qa.primitive().clone(), ka.primitive().clone(), va.primitive().clone());
        let (out, max, inv) = forward(&qp, &kp, &vp, &bias, d, scale);
        let y = FlexTensor::from_data(TensorData::new(out, [b, sq, nh, dh]));
        let saved = Saved { q: qp, k: kp, v: vp, bias, max: Arc::new(max), inv: Arc::new(inv), dims: d, scale };
        let out = match AttentionBackward
            .prepare::<NoCheckpointing>([qa.node(), ka.node(), va.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => prep.finish(saved, y),
            OpsKind::UnTracked(prep) => prep.finish(y),
        };
        Some(Tensor::<4>::from_primitive::<Ad>(out).swap_dims(1, 2))
    }

    fn contiguous(t: FlexTensor) -> FlexTensor {
        if t.is_contiguous() && t.layout().start_offset() == 0 { t } else { t.to_contiguous() }
    }

    /// The output `[B, Sq, Nh, Dh]` and the rows' maxima and 1/Σ, one task per (row, head).
    fn forward(
        q: &FlexTensor,
        k: &FlexTensor,
        v: &FlexTensor,
        bias: &Option<FlexTensor>,
        d: Dims,
        scale: f32,
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let layouts = (layout(q), layout(k), layout(v));
        let (mut max, mut inv) = (vec![0.0f32; d.b * d.nh * d.sq], vec![0.0f32; d.b * d.nh * d.sq]);
        let out = written(d.b * d.sq * d.nh * d.dh, |out| {
            max.par_chunks_mut(d.sq).zip(inv.par_chunks_mut(d.sq)).enumerate().for_each(|(task, (mx, iv))| {
                let (bi, h) = (task / d.nh, task % d.nh);
                // SAFETY: q, k, v are borrowed for the call and laid out as their strides say;
                // the task writes only head h of row bi of the output.
                unsafe { attend_head(&d, &layouts, bias_block(bias, d, bi), scale, out, (bi, h), Some((mx, iv))) }
            })
        });
        (out, max, inv)
    }

    /// dq `[B, Nh, Sq, Dh]`, dk and dv `[B, Nkv, Sk, Dh]` from the output's gradient
    /// (`[B, Sq, Nh, Dh]`, any strides), one task per (row, kv head).
    fn backward(s: &Saved, grad: &FlexTensor) -> [FlexTensor; 3] {
        let d = s.dims;
        let (ql, kl, vl, gl) = (layout(&s.q), layout(&s.k), layout(&s.v), layout(grad));
        let rep = d.nh / d.nkv;
        let (mut dq, mut dk, mut dv) = (
            vec![0.0f32; d.b * d.nh * d.sq * d.dh],
            vec![0.0f32; d.b * d.nkv * d.sk * d.dh],
            vec![0.0f32; d.b * d.nkv * d.sk * d.dh],
        );
        let (q_block, kv_block) = (rep * d.sq * d.dh, d.sk * d.dh);
        dq.par_chunks_mut(q_block)
            .zip(dk.par_chunks_mut(kv_block))
            .zip(dv.par_chunks_mut(kv_block))
            .enumerate()
            .for_each(|(task, ((dq, dk), dv))| {
                let (bi, g) = (task / d.nkv, task % d.nkv);
                let (mut p, mut dp) = (vec![0.0f32; d.sq * d.sk], vec![0.0f32; d.sq * d.sk]);
                for (r, dq) in dq.chunks_exact_mut(d.sq * d.dh).enumerate() {
                    let h = g * rep + r;
                    let (qm, km, vm) = (head(&ql, bi, h), head(&kl, bi, g), head(&vl, bi, g));
                    // The output's gradient is `[B, Sq, Nh, Dh]`: head h's rows step by dim 1.
                    let gm = Mat {
                        at: (gl.0 as isize + 4 * (bi as isize * gl.1[0] + h as isize * gl.1[2])) as usize,
                        rs: gl.1[1],
                        cs: gl.1[3],
                    };
                    let stats = (bi * d.nh + h) * d.sq..(bi * d.nh + h + 1) * d.sq;
                    let (pm, dsm) = (
                        Mat { at: p.as_ptr() as usize, rs: d.sk as isize, cs: 1 },
                        Mat { at: dp.as_ptr() as usize, rs: d.sk as isize, cs: 1 },
                    );
                    // SAFETY: the saved tensors and the gradient are borrowed for the call and laid
                    // out as their strides say; p, dp and the dq/dk/dv blocks are this task's own.
                    unsafe {
                        sgemm(d.sq, d.sk, d.dh, p.as_mut_ptr(), d.sk as isize, qm, km.transposed(), 1.0);
                        attention_rows::recompute(
                            &mut p,
                            bias_block(&s.bias, d, bi),
                            d.sk,
                            s.scale,
                            &s.max[stats.clone()],
                            &s.inv[stats],
                        );
                        sgemm(d.sq, d.sk, d.dh, dp.as_mut_ptr(), d.sk as isize, gm, vm.transposed(), 1.0);
                        attention_rows::score_grad(&mut dp, &p, d.sk, s.scale);
                        sgemm(d.sq, d.dh, d.sk, dq.as_mut_ptr(), d.dh as isize, dsm, km, 1.0);
                        sgemm_into(d.sk, d.dh, d.sq, dk.as_mut_ptr(), d.dh as isize, dsm.transposed(), qm, 1.0, true);
                        sgemm_into(d.sk, d.dh, d.sq, dv.as_mut_ptr(), d.dh as isize, pm.transposed(), gm, 1.0, true);
                    }
                }
            });
        let t = |v: Vec<f32>, n: usize, s: usize| FlexTensor::from_data(TensorData::new(v, [d.b, n, s, d.dh]));
        [t(dq, d.nh, d.sq), t(dk, d.nkv, d.sk), t(dv, d.nkv, d.sk)]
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
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-4 + 1e-4 * y.abs())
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

    /// The decomposed attention (burn's ops, k and v repeated per query head).
    fn decomposed(q: Tensor<4>, k: Tensor<4>, v: Tensor<4>, bias: Option<Tensor<4>>, scale: f64) -> Tensor<4> {
        let rep = q.dims()[1] / k.dims()[1];
        let mut scores = q.matmul(repeat_kv(k, rep).swap_dims(2, 3)).mul_scalar(scale);
        if let Some(bias) = bias {
            scores = scores + bias;
        }
        activation::softmax(scores, 3).matmul(repeat_kv(v, rep))
    }

    /// The autodiff attention's values and its gradients to q, k and v equal the decomposed
    /// ops' on the same autodiff device: grouped queries, a mask with fully masked (padding)
    /// rows, no mask, strided inputs.
    #[test]
    fn autodiff_attention_matches_burns_values_and_gradients() {
        let device = Device::flex();
        device.seed(13);
        let dist = Distribution::Normal(0.0, 1.5);
        let (b, nh, nkv, sq, sk, dh) = (2, 4, 2, 6, 6, 8);
        let q0 = Tensor::<4>::random([b, sq, nh, dh], dist, &device);
        let k0 = Tensor::<4>::random([b, sk, nkv, dh], dist, &device);
        let v0 = Tensor::<4>::random([b, nkv, sk, dh], dist, &device);
        let probe = Tensor::<4>::random([b, nh, sq, dh], dist, &device).autodiff();
        // Row 5 of batch row 1 sees nothing (a padding token), as make_att_2d_masks gives.
        let allowed: Vec<bool> =
            (0..b * sq * sk).map(|i| i % 7 != 3 && !(i / (sq * sk) == 1 && (i / sk) % sq == 5)).collect();
        let bias = crate::nn::mask_bias(&allowed, b, sq, sk, &device.clone().autodiff());
        for mask in [true, false] {
            let run = |ours: bool| {
                let q = q0.clone().autodiff().require_grad();
                let k = k0.clone().autodiff().require_grad();
                let v = v0.clone().autodiff().require_grad();
                let (qv, kv) = (q.clone().swap_dims(1, 2), k.clone().swap_dims(1, 2));
                let bias = mask.then(|| bias.clone());
                let y = if ours {
                    ad::attention(&qv, &kv, &v, bias.as_ref(), 0.3).expect("the custom op")
                } else {
                    decomposed(qv, kv, v.clone(), bias, 0.3)
                };
                let grads = (y.clone() * probe.clone()).sum().backward();
                let g = |t: &Tensor<4>| values(t.grad(&grads).expect("a gradient"));
                (values(y.inner()), g(&q), g(&k), g(&v))
            };
            let (a, r) = (run(true), run(false));
            assert!(close(&a.0, &r.0), "mask {mask}: values differ");
            assert!(close(&a.1, &r.1) && close(&a.2, &r.2) && close(&a.3, &r.3), "mask {mask}: gradients differ");
        }
    }

    /// `[B, Nkv, S, Dh]` → `[B, Nkv·rep, S, Dh]`, each kv head repeated for its `rep` query heads.
    fn repeat_kv(t: Tensor<4>, rep: usize) -> Tensor<4> {
        let [b, nkv, s, dh] = t.dims();
        t.unsqueeze_dim::<5>(2).repeat_dim(2, rep).reshape([b, nkv * rep, s, dh])
    }
}
