//! What trains: the paper's LoRA recipe, full fine-tuning, or the expert only; and parameter
//! counts per group.
//!
//! `Lora` (paper §3.1.1): LoRA (rank 32, α 64 in the paper) on the Gemma backbone's attention and
//! MLP projections with the base frozen; the action expert, the action/time projections, SigLIP
//! and its projector train fully (openpi's `gemma_2b_lora` freeze filter freezes only `.*llm.*`
//! base weights; the text embedding is part of the LLM and frozen too).

use crate::pi05::Pi05;
use burn::module::{Module, ModuleVisitor, Param};
use burn::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Finetune {
    Full,
    Lora { rank: usize, alpha: f64 },
    ExpertOnly,
}

impl Finetune {
    /// The paper's recipe.
    pub fn paper() -> Self {
        Finetune::Lora { rank: 32, alpha: 64.0 }
    }
}

impl Pi05 {
    /// Freezes and adapts the model for `mode`. LoRA A is Kaiming-uniform (PEFT's default,
    /// bound √(6/((1 + 5)·in)) = 1/√in), B zero, so the adapted model starts equal to the base.
    pub fn prepare_finetune(mut self, mode: &Finetune, seed: u64) -> Self {
        match mode {
            Finetune::Full => self,
            Finetune::ExpertOnly => {
                self.vision = self.vision.no_grad();
                self.projector = self.projector.no_grad();
                self.embed_tokens = self.embed_tokens.set_require_grad(false);
                self.backbone = self.backbone.no_grad();
                self
            }
            Finetune::Lora { rank, alpha } => {
                self.embed_tokens = self.embed_tokens.set_require_grad(false);
                self.backbone = self.backbone.no_grad();
                let device = self.device();
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                for (l, layer) in self.backbone.layers.iter_mut().enumerate() {
                    for (k, linear) in layer.linears_mut().into_iter().enumerate() {
                        let d_in = linear.weight.dims()[0];
                        let bound = 1.0 / (d_in as f64).sqrt();
                        let a: Vec<f32> = (0..d_in * rank).map(|_| rng.random_range(-bound..bound) as f32).collect();
                        linear.add_lora(
                            &format!("{}.layers.{l}.linear{k}", crate::pi05::BACKBONE_KEY),
                            *rank,
                            *alpha,
                            a,
                            &device,
                        );
                    }
                }
                self
            }
        }
    }

    /// Freezes what only the prefix outputs read — the last backbone layer after its attention
    /// (output projection, norm, MLP) and the backbone's final norm — for a training step whose
    /// losses read the action expert alone. Their gradients are absent either way; frozen, a
    /// data-parallel replica does not make them leaves that no backward reaches (DESIGN.md §4).
    /// The last layer's query projection stays: backward reaches it through the joint attention
    /// (a zero gradient, so AdamW's weight decay still applies), and freezing it would change that.
    pub fn freeze_prefix_tail(mut self) -> Self {
        if let Some(last) = self.backbone.layers.pop() {
            let last = crate::gemma::GemmaLayer {
                o_proj: last.o_proj.no_grad(),
                post_attention_layernorm: last.post_attention_layernorm.no_grad(),
                gate_proj: last.gate_proj.no_grad(),
                up_proj: last.up_proj.no_grad(),
                down_proj: last.down_proj.no_grad(),
                ..last
            };
            self.backbone.layers.push(last);
        }
        self.backbone.norm = self.backbone.norm.no_grad();
        self
    }

    /// Parameter counts per group: `vision`, `projector`, `embedding`, `backbone`, `backbone_lora`,
    /// `expert`, `projections`.
    pub fn param_groups(&self) -> BTreeMap<String, usize> {
        let mut counter = GroupCounter::default();
        self.visit(&mut counter);
        counter.counts
    }
}

/// Whether each group trains under `mode`.
pub fn trainable_groups(mode: &Finetune) -> BTreeMap<&'static str, bool> {
    let all = ["vision", "projector", "embedding", "backbone", "backbone_lora", "expert", "projections"];
    all.iter()
        .map(|g| {
            let trains = match mode {
                Finetune::Full => true,
                Finetune::ExpertOnly => matches!(*g, "expert" | "projections"),
                Finetune::Lora { .. } => !matches!(*g, "embedding" | "backbone"),
            };
            (*g, trains)
        })
        .collect()
}

#[derive(Default)]
struct GroupCounter {
    path: Vec<String>,
    counts: BTreeMap<String, usize>,
}

impl GroupCounter {
    fn group(&self) -> String {
        let top = self.path.first().map(String::as_str).unwrap_or("");
        let lora = self.path.iter().any(|p| p == "lora");
        match top {
            "vision" => "vision",
            "projector" => "projector",
            "embed_tokens" => "embedding",
            "backbone" if lora => "backbone_lora",
            "backbone" => "backbone",
            "expert" => "expert",
            _ => "projections",
        }
        .to_string()
    }
}

impl ModuleVisitor for GroupCounter {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let n = param.lazy_shape().num_elements();
        *self.counts.entry(self.group()).or_default() += n;
    }
}

/// A printable table of the groups, what trains, and the totals.
pub fn param_table(groups: &BTreeMap<String, usize>, mode: &Finetune) -> String {
    let trains = trainable_groups(mode);
    let mut out = String::from("| group | parameters | trains |\n|---|---:|---|\n");
    let (mut total, mut trainable) = (0, 0);
    for (g, n) in groups {
        let t = trains.get(g.as_str()).copied().unwrap_or(true);
        out.push_str(&format!("| {g} | {n} | {} |\n", if t { "yes" } else { "frozen" }));
        total += n;
        if t {
            trainable += n;
        }
    }
    out.push_str(&format!("| total | {total} | {trainable} trainable |\n"));
    out
}
