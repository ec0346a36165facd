//! The optimiser and gradient helpers every trainer shares: AdamW as configured, global
//! gradient-norm clipping (torch's `clip_grad_norm_`), moving one module's gradients into a set
//! of their own (another learning rate), and summing data-parallel replicas' gradients.

use crate::config::TrainConfig;
use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;

/// AdamW with a BC config's β's and weight decay.
pub fn optimizer(cfg: &TrainConfig) -> ModuleOptimizer {
    optimizer_with(cfg.beta1, cfg.beta2, cfg.weight_decay)
}

/// AdamW (ε = 1e-8), as every trainer uses it.
pub fn optimizer_with(beta1: f64, beta2: f64, weight_decay: f64) -> ModuleOptimizer {
    AdamWConfig::new()
        .with_beta_1(beta1 as f32)
        .with_beta_2(beta2 as f32)
        .with_epsilon(1e-8)
        .with_weight_decay(weight_decay as f32)
        .init()
}

/// Global L2 norm of all gradients, and scaling them in place (torch's `clip_grad_norm_`; burn's
/// own clipping is per parameter).
struct GradNorm<'a> {
    grads: &'a mut GradientsParams,
    sum_sq: f64,
    scale: Option<f64>,
}

impl ModuleVisitor for GradNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        match self.scale {
            None => {
                if let Some(g) = self.grads.get::<D>(param.id) {
                    self.sum_sq += g.square().sum().into_scalar::<f32>() as f64;
                }
            }
            Some(s) => {
                if let Some(g) = self.grads.remove::<D>(param.id) {
                    self.grads.register(param.id, g.mul_scalar(s));
                }
            }
        }
    }
}

/// Clips the gradients to `max_norm` (global) and returns the norm before clipping.
pub fn clip_grad_norm<M: Module>(model: &M, grads: &mut GradientsParams, max_norm: f64) -> f64 {
    let mut v = GradNorm { grads, sum_sq: 0.0, scale: None };
    model.visit(&mut v);
    let norm = v.sum_sq.sqrt();
    if norm > max_norm && norm.is_finite() {
        let mut s = GradNorm { grads: v.grads, sum_sq: 0.0, scale: Some(max_norm / (norm + 1e-6)) };
        model.visit(&mut s);
    }
    norm
}

/// Moves the gradients of `module`'s parameters out of `grads` into a set of their own (to step
/// them with another learning rate).
pub fn take_grads<M: Module>(module: &M, grads: &mut GradientsParams) -> GradientsParams {
    struct Take<'a> {
        from: &'a mut GradientsParams,
        to: GradientsParams,
    }
    impl ModuleVisitor for Take<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.from.remove::<D>(param.id) {
                self.to.register(param.id, g);
            }
        }
    }
    let mut take = Take { from: grads, to: GradientsParams::new() };
    module.visit(&mut take);
    take.to
}

/// Sums gradient sets of one module — the data-parallel replicas' — onto `device`: the reduce
/// of an all-reduce, done on the owner of the weights.
pub fn sum_grads<M: Module>(module: &M, sets: Vec<GradientsParams>, device: &Device) -> GradientsParams {
    struct Sum<'a> {
        sets: Vec<GradientsParams>,
        out: GradientsParams,
        device: &'a Device,
    }
    impl ModuleVisitor for Sum<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let mut acc: Option<Tensor<D>> = None;
            for g in self.sets.iter_mut() {
                if let Some(t) = g.remove::<D>(param.id) {
                    let t = t.to_device(self.device);
                    acc = Some(match acc {
                        Some(a) => a + t,
                        None => t,
                    });
                }
            }
            if let Some(a) = acc {
                self.out.register(param.id, a);
            }
        }
    }
    let mut sum = Sum { sets, out: GradientsParams::new(), device };
    module.visit(&mut sum);
    sum.out
}

/// Stops a run at a non-finite training loss or gradient norm (`what`), naming the step, the
/// value and the folder whose last good checkpoint stays `latest`. Every trainer calls it
/// before the optimiser step, so a NaN never reaches the weights.
pub fn ensure_finite(step: usize, what: &str, value: f64, run: &std::path::Path) -> anyhow::Result<()> {
    anyhow::ensure!(
        value.is_finite(),
        "step {step}: the {what} is {value}; stopping (the last good checkpoint is kept under {})",
        run.display()
    );
    Ok(())
}
