//! The training configuration: preset → TOML file → `--set key=value`, validated once, saved
//! with every checkpoint (`config.toml`).

use burn::prelude::Device;
use pidrive_core::range::{Range, check_all};
use pidrive_model::finetune::Finetune;
use pidrive_model::{DeviceSpec, Pi05Config};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Model preset (`debug`, `tiny`, `small`, `pi05`).
    pub preset: String,
    /// A data set directory written by `pidrive synth` or `pidrive import pai`.
    pub data: PathBuf,
    pub seed: u64,
    pub steps: usize,
    pub batch_size: usize,
    /// Peak learning rate after warm-up; cosine decay to `lr * final_lr_fraction` (openpi's
    /// `CosineDecaySchedule`: warmup 1k, peak 2.5e-5, decay to 2.5e-6 for fine-tuning).
    pub lr: f64,
    pub warmup_steps: usize,
    pub final_lr_fraction: f64,
    pub weight_decay: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub grad_clip_norm: f64,
    /// Fraction of samples whose command is replaced by `drive` (paper: 0.3).
    pub command_dropout: f64,
    /// `full`, `lora` or `expert_only`.
    pub finetune: String,
    pub lora_rank: usize,
    pub lora_alpha: f64,
    /// Optional pretrained π0.5 checkpoint in the LeRobot layout (action projections are
    /// re-initialised for the driving action space).
    pub init_checkpoint: Option<PathBuf>,
    pub eval_every: usize,
    /// Validation batches per evaluation (fixed noise and time draws).
    pub eval_batches: usize,
    pub save_every: usize,
    /// Flow-matching time distribution: t = Beta(α, β)·scale + offset (openpi: 1.5, 1, 0.999, 0.001).
    pub time_beta_alpha: f64,
    pub time_beta_beta: f64,
    /// Initial text embedding of the built-in vocabulary's state-bin tokens when training from
    /// scratch: `number` (a smooth code of the bin's value, `BuiltinVocab::number_code`) or
    /// `random` (like every other row). Ignored with `init_checkpoint`. Configs written before
    /// this key existed read as `random`, which is how they were trained.
    #[serde(default = "random_state_tokens")]
    pub state_token_init: String,
    /// (noise, time) draws per sample and step; above 1 the prefix runs once for all of them
    /// (`bc::batch_loss`). openpi draws one.
    #[serde(default = "one_draw")]
    pub flow_draws: usize,
    /// Weight of the meta-action loss of the backbone's language head (`bc::meta_loss`); 0 turns
    /// it off (openpi's BC has none).
    #[serde(default)]
    pub meta_loss_weight: f64,
    /// Keep the SigLIP tower at its initial (or pretrained) weights; the projector still trains.
    #[serde(default)]
    pub freeze_vision: bool,
    /// The SigLIP tower's learning rate as a fraction of `lr` (warm-up and decay included).
    #[serde(default = "one")]
    pub vision_lr_scale: f64,
    /// Weight of the scene-label loss of the backbone (`bc::scene_loss`: a linear head on the
    /// last prompt token regresses `scene::scene_labels`); 0 turns it off (openpi's BC has none).
    #[serde(default)]
    pub scene_loss_weight: f64,
    /// Photometric augmentation of the training images (`data::color_jitter`: brightness ±30%,
    /// contrast ±40%, saturation ±50%, openpi's ColorJitter ranges); nothing geometric, because
    /// where the lane is in the image is what the trajectory depends on. Off by default.
    #[serde(default)]
    pub color_jitter: bool,
    /// Data-parallel replicas (`bc::train`): each step's batch is cut into this many shards, each
    /// replica runs forward and backward on its own (`parallel::run_replicas`), and their
    /// gradients are summed onto the main model before one optimiser step — the same update as
    /// the whole batch on one device. On CPU every replica shares burn's one Flex device. The
    /// `tiny` and `small` presets take 2, the faster on a two-core CPU (1.73× / 1.41× LeRobot's
    /// training step against 1.35× / 1.10× with one, benches/results/2026-12-18b-model.md);
    /// `debug` and `pi05` (one GPU) take 1; a config without the key reads as 1.
    #[serde(default = "one_usize")]
    pub data_parallel: usize,
    /// Exponential moving average of the trained weights (`ema::Ema`, openpi's `ema_decay`):
    /// when above 0 the average is what is evaluated, picked as best and exported as the
    /// policy; 0 turns it off.
    #[serde(default)]
    pub ema_decay: f64,
    /// Where training runs (`pidrive_model::DeviceSpec`): `cpu`, `cuda`, `cuda:N`, or one device
    /// per data-parallel replica, comma-separated (`cuda:0,cuda:1`: replica k on the k-th; the
    /// first holds the weights, the optimiser and the gradient sum). CUDA needs a build with
    /// `--features cuda`.
    #[serde(default = "cpu")]
    pub device: String,
    /// The flow loss's weight on the curvature channel against the acceleration channel (1:
    /// π0.5's plain mean). The two are rescaled to average 1, so the loss keeps its scale. The
    /// normalised curvature of a 100 m bend is a quarter of σ (σ is set by junction turns)
    /// while a 0.001 1/m error there moves the 6.4 s endpoint metres. `train/loss` logs the
    /// weighted loss, `eval/loss` the plain mean (comparable across runs).
    #[serde(default = "one")]
    pub curvature_loss_weight: f64,
    /// How many leading ego-state channels the prompt holds (`ModelNorm::prompt_state_channels`,
    /// stored with the model so every consumer builds the same prompt): 4, π0.5's whole state,
    /// or 1, the speed alone (DESIGN.md §4).
    #[serde(default = "pidrive_model::policy::all_state_channels")]
    pub prompt_state_channels: usize,
    /// Fraction of training samples whose prompt holds the speed alone (ChauffeurNet's
    /// past-motion dropout against the copycat shortcut, DESIGN.md §4); 0 turns it off.
    #[serde(default)]
    pub state_dropout: f64,
    /// Camera frames per observation (`Pi05Config::num_images`, stored with the model): 1, t0's
    /// frame, or 2, also the frame 1 s earlier, which shows how the scene moves (a lead's
    /// closing speed; DESIGN.md §2). 2 needs data with `prev_image_png` (`pidrive synth
    /// --prev-frame`); a config without the key reads as 1.
    #[serde(default = "one_usize")]
    pub num_images: usize,
    /// With the scene loss, also regress the lead's closing speed (`scene::bc_scene_labels`: the
    /// ego's speed minus the lead's), which only two frames show (DESIGN.md §2). Off by default.
    #[serde(default)]
    pub closing_speed_label: bool,
    /// How many times per epoch a training clip with a lead within `data::LEAD_NEAR_M` ahead is
    /// drawn (`data::oversampled_order`): the clips that brake for a lead are few (239 late
    /// surprises in 8,000) and the flow loss averages them away. A lead within that range is
    /// common (29% of the clips with late brakes), so k = 3 makes them over half the draws.
    /// 1 (the default) draws every clip once.
    #[serde(default = "one_usize")]
    pub lead_oversample: usize,
    /// Keyframe weighting of the flow loss, α (`data::keyframe_weights`, DESIGN.md §4): each
    /// sample weighs 1 + α·(how far its label's first second departs from continuing the
    /// state's acceleration and curvature, in σ), rescaled to average 1 per batch. The rare
    /// states where the expert starts to brake or steer then count for more than the many
    /// where it continues (the copycat shortcut). 0 (the default) weighs every sample 1.
    #[serde(default)]
    pub keyframe_weight: f64,
    /// The camera resolution the tower reads, and its patch size, over the preset's (stored with
    /// the model in `model_config.json`, so `eval`, `drive`, DAgger and `serve` follow). At 128
    /// px with 16 px patches the tower keeps the `tiny` preset's 64 tokens and cost while each
    /// token sees four times the pixels: a stopped car 40 m ahead is 4 px wide, not 2
    /// (DESIGN.md §2). The data should be synthesised at that size (`pidrive synth --width`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_size: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub patch_size: Option<usize>,
}

pub(crate) fn cpu() -> String {
    "cpu".into()
}

/// The one device of a stage that runs on one (`cpu`, `cuda`, `cuda:N`).
pub fn single_device(name: &str) -> Result<Device, String> {
    match DeviceSpec::parse_list(name)?.as_slice() {
        [one] => one.device(),
        _ => Err(format!("device {name:?}: this stage runs on one device")),
    }
}

fn one_usize() -> usize {
    1
}

fn one() -> f64 {
    1.0
}

fn one_draw() -> usize {
    1
}

fn random_state_tokens() -> String {
    "random".into()
}

impl TrainConfig {
    /// Per-preset defaults (the demo's BC config for `tiny`).
    pub fn preset(name: &str) -> Result<Self, String> {
        Pi05Config::preset(name).map_err(|e| e.to_string())?;
        let base = Self {
            preset: name.into(),
            data: PathBuf::from("runs/data"),
            seed: 0,
            steps: 2000,
            batch_size: 16,
            lr: 1e-3,
            warmup_steps: 100,
            final_lr_fraction: 0.1,
            weight_decay: 1e-4,
            beta1: 0.9,
            beta2: 0.95,
            grad_clip_norm: 1.0,
            command_dropout: 0.3,
            finetune: "full".into(),
            lora_rank: 32,
            lora_alpha: 64.0,
            init_checkpoint: None,
            eval_every: 200,
            eval_batches: 4,
            save_every: 500,
            time_beta_alpha: 1.5,
            time_beta_beta: 1.0,
            state_token_init: "number".into(),
            flow_draws: 1,
            meta_loss_weight: 0.0,
            freeze_vision: false,
            vision_lr_scale: 1.0,
            scene_loss_weight: 0.0,
            color_jitter: false,
            data_parallel: 2,
            ema_decay: 0.0,
            device: cpu(),
            curvature_loss_weight: 1.0,
            prompt_state_channels: pidrive_model::policy::all_state_channels(),
            state_dropout: 0.0,
            num_images: 1,
            closing_speed_label: false,
            lead_oversample: 1,
            keyframe_weight: 0.0,
            image_size: None,
            patch_size: None,
        };
        Ok(match name {
            "debug" => Self {
                steps: 4,
                batch_size: 2,
                warmup_steps: 1,
                eval_every: 2,
                eval_batches: 1,
                save_every: 2,
                data_parallel: 1,
                ..base
            },
            // The paper's recipe at full size: LoRA on the backbone from pi05_base.
            "pi05" => Self {
                finetune: "lora".into(),
                lr: 2.5e-5,
                warmup_steps: 1000,
                steps: 15_000,
                batch_size: 32,
                data_parallel: 1,
                ..base
            },
            _ => base,
        })
    }

    /// Preset, then an optional TOML file, then `key=value` overrides.
    pub fn resolve(preset: &str, file: Option<&Path>, sets: &[String]) -> Result<Self, String> {
        let cfg: Self = layered(&Self::preset(preset)?, file, sets)?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<(), String> {
        Pi05Config::preset(&self.preset).map_err(|e| e.to_string())?;
        self.finetune_mode()?;
        let bad = |m: &str| Err(m.to_string());
        if self.steps == 0 || self.batch_size == 0 || self.flow_draws == 0 {
            return bad("steps, batch_size and flow_draws must be positive");
        }
        self.optimiser_ranges()?;
        check_all(&[
            ("command_dropout", self.command_dropout, Range::UNIT),
            ("state_dropout", self.state_dropout, Range::UNIT),
            ("prompt_state_channels", self.prompt_state_channels as f64, Range::closed(1.0, 4.0)),
            ("time_beta_alpha", self.time_beta_alpha, Range::POSITIVE),
            ("time_beta_beta", self.time_beta_beta, Range::POSITIVE),
            ("lora_alpha", self.lora_alpha, Range::POSITIVE),
        ])?;
        if self.eval_every == 0 || self.save_every == 0 {
            return bad("eval_every and save_every must be positive");
        }
        if !(self.meta_loss_weight >= 0.0 && self.meta_loss_weight.is_finite()) {
            return bad("meta_loss_weight must be a non-negative number");
        }
        if self.meta_loss_weight > 0.0 && self.flow_draws > 1 {
            return bad("meta_loss_weight needs flow_draws = 1");
        }
        if !(self.scene_loss_weight >= 0.0 && self.scene_loss_weight.is_finite()) {
            return bad("scene_loss_weight must be a non-negative number");
        }
        if self.scene_loss_weight > 0.0 && self.flow_draws > 1 {
            return bad("scene_loss_weight needs flow_draws = 1");
        }
        if self.data_parallel == 0 || self.data_parallel > self.batch_size {
            return bad("data_parallel must be between 1 and batch_size");
        }
        if self.image_size.is_some_and(|v| !(8..=1024).contains(&v))
            || self.patch_size.is_some_and(|v| !(1..=64).contains(&v))
        {
            return bad("image_size must be in 8..=1024 and patch_size in 1..=64");
        }
        self.model_config().validate().map_err(|e| e.to_string())?;
        if !(0.0..=100.0).contains(&self.keyframe_weight) {
            return bad("keyframe_weight must be in [0, 100] (0 weighs every sample 1)");
        }
        if self.lead_oversample == 0 {
            return bad("lead_oversample must be at least 1 (1 draws every clip once per epoch)");
        }
        if self.closing_speed_label && self.scene_loss_weight <= 0.0 {
            return bad("closing_speed_label is a scene label: it needs scene_loss_weight > 0");
        }
        if !(1..=2).contains(&self.num_images) {
            return bad("num_images must be 1 (t0's frame) or 2 (also the frame 1 s earlier)");
        }
        if self.data_parallel > 1 && self.flow_draws > 1 {
            return bad(
                "data_parallel > 1 needs flow_draws = 1 (set data_parallel = 1 to draw several flow times per sample)",
            );
        }
        let devices = self.devices()?;
        if devices.len() > 1 && devices.len() != self.data_parallel {
            return Err(format!(
                "device lists {} devices, one per replica: data_parallel must be {0} (it is {})",
                devices.len(),
                self.data_parallel
            ));
        }
        if !(self.curvature_loss_weight > 0.0 && self.curvature_loss_weight.is_finite()) {
            return bad("curvature_loss_weight must be positive (1 = the plain mean)");
        }
        if !(0.0..1.0).contains(&self.ema_decay) {
            return bad("ema_decay must be in [0, 1) (0 turns the average off)");
        }
        if !(self.vision_lr_scale > 0.0 && self.vision_lr_scale.is_finite()) {
            return bad("vision_lr_scale must be positive (freeze_vision = true stops the tower)");
        }
        if !matches!(self.state_token_init.as_str(), "number" | "random") {
            return bad("state_token_init must be number or random");
        }
        Ok(())
    }

    pub fn finetune_mode(&self) -> Result<Finetune, String> {
        finetune_mode(&self.finetune, self.lora_rank, self.lora_alpha)
    }

    /// The optimiser's keys, each in its range (a NaN β or weight decay would train a NaN model).
    fn optimiser_ranges(&self) -> Result<(), String> {
        optimiser_ranges(
            self.lr,
            self.beta1,
            self.beta2,
            self.weight_decay,
            self.grad_clip_norm,
            self.final_lr_fraction,
        )
    }

    /// The burn devices of `device` (without autodiff), one per replica when it lists several.
    pub fn devices(&self) -> Result<Vec<Device>, String> {
        DeviceSpec::parse_list(&self.device)?.into_iter().map(DeviceSpec::device).collect()
    }

    /// The flow loss's per-channel weights (acceleration, curvature), averaging 1; `None` for
    /// the plain mean.
    pub fn action_loss_weights(&self) -> Option<[f32; 2]> {
        channel_weights(self.curvature_loss_weight)
    }

    pub fn model_config(&self) -> Pi05Config {
        let preset = Pi05Config::preset(&self.preset).expect("validated");
        let vision = pidrive_model::config::VisionConfig {
            image_size: self.image_size.unwrap_or(preset.vision.image_size),
            patch_size: self.patch_size.unwrap_or(preset.vision.patch_size),
            ..preset.vision.clone()
        };
        Pi05Config { num_images: self.num_images, vision, ..preset }
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }

    /// Learning rate at `step` (0-based): linear warm-up, then cosine to `final_lr_fraction·lr`.
    pub fn lr_at(&self, step: usize) -> f64 {
        warmup_cosine(self.lr, self.warmup_steps, self.steps, self.final_lr_fraction, step)
    }
}

/// The ranges every trainer's AdamW and schedule keys share: lr (0, ∞), beta1 and beta2 [0, 1),
/// weight_decay [0, ∞), grad_clip_norm (0, ∞), final_lr_fraction [0, 1].
pub fn optimiser_ranges(
    lr: f64,
    beta1: f64,
    beta2: f64,
    weight_decay: f64,
    grad_clip_norm: f64,
    final_lr_fraction: f64,
) -> Result<(), String> {
    check_all(&[
        ("lr", lr, Range::POSITIVE),
        ("beta1", beta1, Range::UNIT_HALF_OPEN),
        ("beta2", beta2, Range::UNIT_HALF_OPEN),
        ("weight_decay", weight_decay, Range::NON_NEGATIVE),
        ("grad_clip_norm", grad_clip_norm, Range::POSITIVE),
        ("final_lr_fraction", final_lr_fraction, Range::UNIT),
    ])
}

/// The `finetune` key of every trainer's config: `full`, `lora` (rank, α) or `expert_only`.
pub fn finetune_mode(name: &str, lora_rank: usize, lora_alpha: f64) -> Result<Finetune, String> {
    match name {
        "full" => Ok(Finetune::Full),
        "lora" => Ok(Finetune::Lora { rank: lora_rank, alpha: lora_alpha }),
        "expert_only" | "expert-only" => Ok(Finetune::ExpertOnly),
        other => Err(format!("finetune {other:?}: expected full, lora or expert_only")),
    }
}

/// Linear warm-up over `warmup` steps to `lr`, then cosine decay to `final_fraction·lr` at `steps`.
pub fn warmup_cosine(lr: f64, warmup: usize, steps: usize, final_fraction: f64, step: usize) -> f64 {
    if step < warmup {
        return lr * (step + 1) as f64 / warmup as f64;
    }
    let span = (steps - warmup.min(steps)).max(1) as f64;
    let progress = ((step - warmup) as f64 / span).min(1.0);
    let floor = lr * final_fraction;
    floor + (lr - floor) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
}

/// `base`, then the keys of an optional TOML file, then `key=value` overrides (values in TOML
/// syntax; a bare word is a string). Unknown keys are errors, listing the known ones (every
/// config type is `deny_unknown_fields`, which is how an unset optional key is told apart).
/// Every training config (BC, vision, GRPO, DPO) resolves through this.
pub fn layered<T: Serialize + serde::de::DeserializeOwned>(
    base: &T,
    file: Option<&Path>,
    sets: &[String],
) -> Result<T, String> {
    let mut value = toml::Value::try_from(base).map_err(|e| e.to_string())?;
    if let Some(path) = file {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let file_value: toml::Value = toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
        merge(&mut value, file_value);
    }
    for set in sets {
        let (k, v) = set.split_once('=').ok_or_else(|| format!("--set {set:?}: expected key=value"))?;
        let parsed: toml::Value = toml::from_str(&format!("x = {v}"))
            .map(|t: toml::Table| t["x"].clone())
            .unwrap_or(toml::Value::String(v.to_string()));
        let table = value.as_table_mut().expect("config is a table");
        // An optional key that is unset (`init_checkpoint`) is absent from the table: known iff
        // the config accepts it.
        let mut probe = table.clone();
        probe.insert(k.to_string(), parsed.clone());
        let unknown =
            matches!(toml::Value::Table(probe).try_into::<T>(), Err(e) if e.to_string().contains("unknown field"));
        if !table.contains_key(k) && unknown {
            return Err(format!(
                "--set {k}: unknown key (known: {})",
                table.keys().cloned().collect::<Vec<_>>().join(", ")
            ));
        }
        table.insert(k.to_string(), parsed);
    }
    value.try_into().map_err(|e: toml::de::Error| e.to_string())
}

fn merge(base: &mut toml::Value, over: toml::Value) {
    if let (Some(b), toml::Value::Table(o)) = (base.as_table_mut(), over) {
        for (k, v) in o {
            b.insert(k, v);
        }
    }
}

/// Per-channel flow-loss weights (acceleration, curvature) averaging 1 for a curvature weight
/// `c` relative to acceleration; `None` for the plain mean (c = 1).
pub fn channel_weights(c: f64) -> Option<[f32; 2]> {
    (c != 1.0).then(|| [(2.0 / (1.0 + c)) as f32, (2.0 * c / (1.0 + c)) as f32])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn precedence_is_preset_then_file_then_set() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("c.toml");
        std::fs::write(&file, "steps = 50\nlr = 0.5\n").unwrap();
        let c = TrainConfig::resolve("tiny", Some(&file), &["lr=0.25".into(), "data=\"/d\"".into()]).unwrap();
        assert_eq!((c.steps, c.lr, c.data.to_str().unwrap()), (50, 0.25, "/d"));
        assert!(TrainConfig::resolve("tiny", None, &["nope=1".into()]).unwrap_err().contains("unknown key"));
        // An optional key the preset leaves unset can be set.
        let c2 = TrainConfig::resolve("tiny", None, &["init_checkpoint=\"/m.safetensors\"".into()]).unwrap();
        assert_eq!(c2.init_checkpoint.as_deref(), Some(Path::new("/m.safetensors")));
        assert!(TrainConfig::resolve("tiny", None, &["lr=-1".into()]).is_err());
        // The closing-speed label is a scene label; a clip is drawn at least once.
        let closing = TrainConfig::resolve("tiny", None, &["closing_speed_label=true".into()]).unwrap_err();
        assert!(closing.contains("scene_loss_weight"), "{closing}");
        assert!(TrainConfig::resolve("tiny", None, &["lead_oversample=0".into()]).unwrap_err().contains("at least 1"));
        let hi = TrainConfig::resolve("tiny", None, &["image_size=128".into(), "patch_size=16".into()]).unwrap();
        let v = hi.model_config().vision;
        assert_eq!((v.image_size, v.patch_size, v.num_patches()), (128, 16, 64));
        assert_eq!(TrainConfig::resolve("tiny", None, &[]).unwrap().model_config(), Pi05Config::tiny());
        for bad in ["image_size=100", "patch_size=0", "image_size=4"] {
            assert!(TrainConfig::resolve("tiny", None, &[bad.into()]).is_err(), "{bad}");
        }
        for bad in ["keyframe_weight=-1", "keyframe_weight=nan", "keyframe_weight=1e9"] {
            assert!(
                TrainConfig::resolve("tiny", None, &[bad.into()]).unwrap_err().contains("keyframe_weight"),
                "{bad}"
            );
        }
        // Round trip through the saved form.
        let back: TrainConfig = toml::from_str(&c.to_toml()).unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn schedule_warms_up_then_decays() {
        let c = TrainConfig {
            steps: 100,
            warmup_steps: 10,
            lr: 1.0,
            final_lr_fraction: 0.1,
            ..TrainConfig::preset("tiny").unwrap()
        };
        assert!((c.lr_at(0) - 0.1).abs() < 1e-12 && (c.lr_at(9) - 1.0).abs() < 1e-12);
        assert!(c.lr_at(50) < 1.0 && c.lr_at(50) > 0.1);
        assert!((c.lr_at(100) - 0.1).abs() < 1e-9);
    }
}
