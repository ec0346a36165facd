//! An exponential moving average of the trained weights (openpi's `ema_decay`, the usual
//! companion of diffusion and flow-matching policies): after every optimiser step
//! `ema ← d·ema + (1 − d)·θ` over the parameters that train; frozen ones are the model's own.
//! The decay warms up as `min(decay, (1 + step) / (10 + step))` so that the average does not
//! remember the random start. With EMA on, the average is what a run evaluates, selects as best
//! and exports as its policy (`model.safetensors`); the raw weights only resume training.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::prelude::*;
use pidrive_model::Pi05;
use std::collections::HashMap;

/// The decay used after optimiser step `step` (0-based): `decay`, warmed up.
pub fn decay_at(decay: f64, step: usize) -> f64 {
    decay.min((1 + step) as f64 / (10 + step) as f64)
}

/// The average of a model's trainable parameters, on the model's device without autodiff.
#[derive(Clone, Debug)]
pub struct Ema {
    pub model: Pi05,
    pub decay: f64,
}

impl Ema {
    /// Starts the average at `model`'s current weights.
    pub fn new(model: &Pi05, decay: f64) -> Self {
        Self { model: model.valid(), decay }
    }

    /// Folds in `model`'s weights after optimiser step `step`.
    pub fn update(&mut self, model: &Pi05, step: usize) {
        let d = decay_at(self.decay, step);
        let mut current = Trainable { map: HashMap::new() };
        model.visit(&mut current);
        let mut blend = Blend { current: current.map, d };
        self.model = self.model.clone().map(&mut blend);
    }
}

/// The trainable parameters of a model by id, flattened and without autodiff.
struct Trainable {
    map: HashMap<ParamId, Tensor<1>>,
}

impl ModuleVisitor for Trainable {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val();
        if t.is_require_grad() {
            let n = t.shape().num_elements();
            self.map.insert(param.id, t.inner().reshape([n]));
        }
    }
}

struct Blend {
    current: HashMap<ParamId, Tensor<1>>,
    d: f64,
}

impl ModuleMapper for Blend {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let Some(theta) = self.current.remove(&param.id) else { return param };
        let d = self.d;
        param.map(|avg| {
            let dims = avg.dims();
            avg.mul_scalar(d) + theta.reshape(dims).mul_scalar(1.0 - d)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pidrive_model::finetune::Finetune;
    use pidrive_model::{Pi05Config, Weights};

    /// Adds `delta` to every trainable parameter (ids kept), leaving a leaf that requires grad,
    /// as an optimiser step does.
    struct Shift(f64);
    impl ModuleMapper for Shift {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            if !param.val().is_require_grad() {
                return param;
            }
            let delta = self.0;
            param.map(|t| t.add_scalar(delta).detach().require_grad())
        }
    }

    #[test]
    fn the_average_moves_trainable_weights_by_one_minus_the_decay_and_keeps_frozen_ones() {
        let device = Device::flex().autodiff();
        let cfg = Pi05Config::preset("debug").unwrap();
        let mut model = Pi05::new(&cfg, &Weights::random(3, &device)).unwrap().prepare_finetune(&Finetune::Full, 3);
        model.vision = model.vision.no_grad();
        let before = model.export().tensors;
        let mut ema = Ema::new(&model, 0.75);
        assert_eq!(ema.model.export().tensors, before, "the average starts at the model");
        let moved = model.clone().map(&mut Shift(1.0));
        // Step 100: the warm-up bound (101/110) is above the decay, so d = 0.75.
        assert_eq!(decay_at(0.75, 100), 0.75);
        ema.update(&moved, 100);
        let (mut trained, mut frozen) = (0, 0);
        for (key, (_, avg)) in ema.model.export().tensors {
            let (_, old) = &before[&key];
            let shift = if key.starts_with("paligemma_with_expert.paligemma.model.vision_tower") {
                frozen += 1;
                0.0
            } else {
                trained += 1;
                0.25
            };
            for (a, o) in avg.iter().zip(old) {
                assert!((a - (o + shift)).abs() < 1e-5, "{key}: {a} vs {o} + {shift}");
            }
        }
        assert!(trained > 0 && frozen > 0, "{trained} trained and {frozen} frozen tensors checked");
        // The warm-up: early steps follow the model closely.
        assert!((decay_at(0.999, 0) - 0.1).abs() < 1e-12 && decay_at(0.999, 10_000) == 0.999);
    }
}
