//! Behavior cloning (paper §3.1): the flow-matching loss on driving chunks, AdamW with warm-up and
//! cosine decay, global gradient-norm clipping, an optional weight average (`ema`), periodic eval
//! loss, atomic checkpoints, exact resume.

use crate::checkpoint::{self, TrainState};
use crate::config::TrainConfig;
use crate::data::{
    BatchOptions, HostBatch, LoadedSample, ModelNorm, assemble, batch_indices, load_split, oversampled_order, shards,
    step_rng,
};
use crate::ema::Ema;
use crate::init::initial_model;
use crate::optim::{clip_grad_norm, optimizer, sum_grads, take_grads};
use crate::parallel::run_replicas;
use crate::runlog::{TrainSummary, append_jsonl, truncate_metrics};
use anyhow::{Context, Result};
use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use indicatif::ProgressBar;
use pidrive_model::Pi05;
use pidrive_model::nn::Linear;
use pidrive_model::prompt::{BuiltinVocab, Tokenizer};
use std::path::Path;
use std::time::Instant;

/// Streams of `data::step_rng`.
const TRAIN_STREAM: u64 = 2;
const EVAL_STREAM: u64 = 3;
/// Extra (noise, time) draws of `flow_draws > 1`.
const DRAWS_STREAM: u64 = 4;

/// The training losses of one batch: the flow-matching loss (mean over samples, horizon and
/// `draws` (noise, time) draws per sample) and, when asked for, the meta-action cross-entropy
/// of the backbone's language head.
pub struct BatchLoss {
    pub flow: Tensor<1>,
    pub meta: Option<Tensor<1>>,
    /// The backbone's outputs over the prefix `[B, L, W]` (one draw only), for `scene_loss`.
    pub prefix_out: Option<Tensor<3>>,
}

/// Draw 0 is the batch's own (noise, time); the others come from `rng`. With more than one draw
/// the prefix (SigLIP + backbone) runs once and its K/V serve every draw (`Pi05::flow_on_cache`):
/// the same unbiased estimate of the loss with less variance, for the price of extra expert
/// passes. `meta` (one draw only) adds `meta_loss` on the backbone's final outputs.
pub fn batch_loss(
    model: &Pi05,
    batch: &HostBatch,
    draws: usize,
    meta: bool,
    time_beta: (f64, f64),
    rng: &mut rand_chacha::ChaCha8Rng,
    device: &Device,
) -> Result<BatchLoss> {
    batch_loss_weighted(model, batch, draws, meta, time_beta, None, rng, device)
}

/// The mean of a per-element flow loss `[B, H, D]`, each action channel weighted by
/// `weights` (`TrainConfig::action_loss_weights`; `None`: the plain mean).
pub fn channel_weighted_mean(per_element: Tensor<3>, weights: Option<&[f32]>) -> Tensor<1> {
    weighted_flow_mean(per_element, weights, &[])
}

/// `channel_weighted_mean` with each row also weighted by `rows` (`HostBatch::sample_weights`,
/// averaging 1; empty: every row 1): mean over rows, steps and channels of w_row·w_d·(u − v)².
pub fn weighted_flow_mean(per_element: Tensor<3>, weights: Option<&[f32]>, rows: &[f32]) -> Tensor<1> {
    let device = per_element.device();
    let mut per = per_element;
    if let Some(w) = weights {
        let w = Tensor::<1>::from_data(TensorData::new(w.to_vec(), [w.len()]), &device).reshape([1, 1, w.len()]);
        per = per * w;
    }
    if !rows.is_empty() {
        let r =
            Tensor::<1>::from_data(TensorData::new(rows.to_vec(), [rows.len()]), &device).reshape([rows.len(), 1, 1]);
        per = per * r;
    }
    per.mean()
}

/// `batch_loss` with the flow loss's action channels weighted (`channel_weighted_mean`).
#[allow(clippy::too_many_arguments)]
pub fn batch_loss_weighted(
    model: &Pi05,
    batch: &HostBatch,
    draws: usize,
    meta: bool,
    time_beta: (f64, f64),
    weights: Option<&[f32]>,
    rng: &mut rand_chacha::ChaCha8Rng,
    device: &Device,
) -> Result<BatchLoss> {
    batch_loss_parts(model, batch, draws, LossParts { meta, prefix: true }, time_beta, weights, rng, device)
}

/// Which parts beside the flow loss a step reads: the meta-action loss, the prefix outputs
/// (`BatchLoss::prefix_out`, for the scene loss). A part nobody reads is not built (DESIGN.md §4).
#[derive(Clone, Copy, Debug)]
pub struct LossParts {
    pub meta: bool,
    pub prefix: bool,
}

/// `batch_loss_weighted` building only `parts` beside the flow loss.
#[allow(clippy::too_many_arguments)]
pub fn batch_loss_parts(
    model: &Pi05,
    batch: &HostBatch,
    draws: usize,
    parts: LossParts,
    time_beta: (f64, f64),
    weights: Option<&[f32]>,
    rng: &mut rand_chacha::ChaCha8Rng,
    device: &Device,
) -> Result<BatchLoss> {
    let meta = parts.meta;
    let rows_w = &batch.sample_weights[..];
    let obs = batch.observation(device);
    if draws <= 1 {
        let (actions, noise) = (batch.actions(device), batch.noise(device));
        if !(meta || parts.prefix) {
            let loss = model.compute_loss(&obs, actions, noise, &batch.time);
            return Ok(BatchLoss { flow: weighted_flow_mean(loss, weights, rows_w), meta: None, prefix_out: None });
        }
        let (loss, prefix_out) = model.compute_loss_with_prefix(&obs, actions, noise, &batch.time);
        let meta = meta.then(|| meta_loss(model, prefix_out.clone(), batch, device));
        let prefix_out = parts.prefix.then_some(prefix_out);
        return Ok(BatchLoss { flow: weighted_flow_mean(loss, weights, rows_w), meta, prefix_out });
    }
    anyhow::ensure!(!meta, "the meta-action loss needs flow_draws = 1");
    let (b, h, d) = (batch.batch_size(), batch.horizon, batch.action_dim);
    let (noise, time) = all_draws(batch, draws, time_beta, rng)?;
    let rows: Vec<usize> = (0..draws).flat_map(|_| 0..b).collect();
    let cache = model.prefix_cache(&obs).select(&rows);
    let actions = batch.actions(device).repeat_dim(0, draws);
    let noise = Tensor::<3>::from_data(TensorData::new(noise, [draws * b, h, d]), device);
    let (v, u) = model.flow_on_cache(&cache, actions, noise, &time);
    let rows_w: Vec<f32> = (0..draws).flat_map(|_| rows_w.iter().copied()).collect();
    Ok(BatchLoss { flow: weighted_flow_mean((v - u).square(), weights, &rows_w), meta: None, prefix_out: None })
}

/// The noise `[draws·B, H, D]` and times `[draws·B]` of `batch_loss`, draw-major: the batch's
/// own first, then `draws − 1` fresh i.i.d. draws from `rng` (`FlowDraws::sample`, openpi's
/// noise and time distributions).
pub fn all_draws(
    batch: &HostBatch,
    draws: usize,
    time_beta: (f64, f64),
    rng: &mut rand_chacha::ChaCha8Rng,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let (b, h, d) = (batch.batch_size(), batch.horizon, batch.action_dim);
    let extra = crate::rollout::FlowDraws::sample(b, draws.saturating_sub(1), h * d, time_beta, rng)?;
    let noise = batch.noise.iter().copied().chain(extra.noise).collect();
    let time = batch.time.iter().copied().chain(extra.t).collect();
    Ok((noise, time))
}

/// The meta-action loss: at the last valid prompt token (`Action:`, which sees the image and
/// the whole prompt), the tied language head (`logits = h · Eᵀ`, Gemma's `lm_head`) scores the
/// three lateral and the three longitudinal words of `data::meta_words`; the loss is the sum of
/// the two 3-way cross-entropies, averaged over the batch. A direct perception signal for the
/// vision tower and backbone, which the flow loss reaches only through the expert's attention.
pub fn meta_loss(model: &Pi05, prefix_out: Tensor<3>, batch: &HostBatch, device: &Device) -> Tensor<1> {
    let b = batch.batch_size();
    let vocab = BuiltinVocab::new();
    let hidden = last_prompt_token(prefix_out, batch, device);
    let mut total = Tensor::<1>::zeros([1], device);
    for (slot, words) in [crate::data::LATERAL_WORDS, crate::data::LONGITUDINAL_WORDS].iter().enumerate() {
        let word_ids: Vec<u32> = words.iter().map(|w| vocab.id(w)).collect();
        let ids: Vec<i64> = word_ids.iter().map(|&i| i as i64).collect();
        let ids = Tensor::<1, Int>::from_data(TensorData::new(ids, [3]), device);
        let head = model.embed_tokens.val().select(0, ids); // [3, W]
        let logits = hidden.clone().matmul(head.transpose()); // [B, 3]
        let log_p = burn::tensor::activation::log_softmax(logits, 1);
        let target: Vec<f32> = batch
            .meta_words
            .iter()
            .flat_map(|m| word_ids.iter().map(move |&id| if id == m[slot] { 1.0 } else { 0.0 }))
            .collect();
        let target = Tensor::<2>::from_data(TensorData::new(target, [b, 3]), device);
        total = total + (log_p * target).sum().neg().div_scalar(b as f64).reshape([1]);
    }
    total
}

/// The backbone's output at each sample's last valid prompt token (`Action:`, which sees the
/// image and the whole prompt): `[B, W]` of the prefix outputs `[B, L, W]`.
fn last_prompt_token(prefix_out: Tensor<3>, batch: &HostBatch, device: &Device) -> Tensor<2> {
    let [b, l, w] = prefix_out.dims();
    let n_image = l - batch.token_mask[0].len();
    // Row of each sample's last valid text token in the flattened [B·L, W] outputs.
    let rows: Vec<i64> = batch
        .token_mask
        .iter()
        .enumerate()
        .map(|(i, m)| (i * l + n_image + m.iter().rposition(|v| *v).unwrap_or(0)) as i64)
        .collect();
    let rows = Tensor::<1, Int>::from_data(TensorData::new(rows, [b]), device);
    prefix_out.reshape([b * l, w]).select(0, rows)
}

/// The scene-label loss: a linear `head` on the last prompt token's output regresses the
/// standardised `scene::bc_scene_labels` (`labels`, `[B·N]`), mean squared error over the
/// labels that exist (`scene::masked_mse`). Like
/// `meta_loss` a π0.5-style perception target for the backbone, but of what only the camera
/// shows (the lane ahead, the lead), so the backbone must gather it from the image tokens.
pub fn scene_loss(
    head: &Linear,
    prefix_out: Tensor<3>,
    batch: &HostBatch,
    labels: &[f32],
    device: &Device,
) -> Tensor<1> {
    let pred = head.forward(last_prompt_token(prefix_out, batch, device)); // [B, N]
    crate::scene::masked_mse(pred, labels, device)
}

/// One replica's share of a step: its losses and gradients, weighted by its share of the batch
/// so that the replicas' sum is the whole batch's.
pub struct ShardGrads {
    pub flow: f64,
    pub meta: Option<f64>,
    pub scene: Option<f64>,
    pub model: GradientsParams,
    pub head: Option<GradientsParams>,
}

/// Forward and backward of one replica on its shard: the flow loss, plus the meta-action and
/// scene losses when configured (`labels`: the shard's standardised scene labels), times `weight`.
#[allow(clippy::too_many_arguments)]
pub fn shard_grads(
    model: &Pi05,
    head: Option<&Linear>,
    batch: &HostBatch,
    labels: Option<&[f32]>,
    weight: f64,
    cfg: &TrainConfig,
    step: usize,
    device: &Device,
) -> Result<ShardGrads> {
    let losses = batch_loss_parts(
        model,
        batch,
        cfg.flow_draws,
        loss_parts(cfg, head, labels),
        (cfg.time_beta_alpha, cfg.time_beta_beta),
        cfg.action_loss_weights().as_ref().map(|w| w.as_slice()),
        &mut step_rng(cfg.seed, DRAWS_STREAM, step as u64),
        device,
    )?;
    let flow = losses.flow.clone().into_scalar::<f32>() as f64;
    let meta = losses.meta.as_ref().map(|m| m.clone().into_scalar::<f32>() as f64);
    let mut loss = match losses.meta {
        Some(m) => losses.flow + m.mul_scalar(cfg.meta_loss_weight),
        None => losses.flow,
    };
    let mut scene = None;
    if let (Some(head), Some(labels), Some(prefix_out)) = (head, labels, losses.prefix_out) {
        let l = scene_loss(head, prefix_out, batch, labels, device);
        scene = Some(l.clone().into_scalar::<f32>() as f64);
        loss = loss + l.mul_scalar(cfg.scene_loss_weight);
    }
    if weight != 1.0 {
        loss = loss.mul_scalar(weight);
    }
    let mut raw = loss.backward();
    let head_grads = head.map(|h| GradientsParams::from_module(&mut raw, h));
    Ok(ShardGrads {
        flow: flow * weight,
        meta: meta.map(|m| m * weight),
        scene: scene.map(|s| s * weight),
        model: GradientsParams::from_grads(raw, model),
        head: head_grads,
    })
}

/// What a step's losses read beside the flow loss.
fn loss_parts(cfg: &TrainConfig, head: Option<&Linear>, labels: Option<&[f32]>) -> LossParts {
    LossParts { meta: cfg.meta_loss_weight > 0.0, prefix: head.is_some() && labels.is_some() }
}

/// Where a run's data-parallel replicas go and how their gradients meet, fixed once per run.
///
/// Replica k runs on `devices[k % devices.len()]` (autodiff devices); the first owns the weights
/// and the optimiser. With one distinct CUDA device per replica the gradients are summed by
/// burn's collective all-reduce (`burn::tensor::distributed::all_reduce`, NCCL in burn's CUDA
/// backend), each replica's thread joining it after its backward pass. Otherwise — CPU
/// replicas, or several replicas sharing a device — each gradient is copied to `devices[0]` and
/// summed there (`sum_grads`): burn's CPU backend has no collectives (burn-flex 0.22 implements
/// `DistributedOps` with its unimplemented defaults), and burn has one CPU device.
pub struct Replicas {
    pub devices: Vec<Device>,
    /// The inner (non-autodiff) devices of an all-reduce, and the communication server that
    /// lives as long as the run.
    collective: Option<(Vec<Device>, burn::tensor::distributed::DistributedContext)>,
    on_cpu: bool,
}

impl Replicas {
    pub fn new(cfg: &TrainConfig) -> Result<Self> {
        let specs = pidrive_model::DeviceSpec::parse_list(&cfg.device).map_err(anyhow::Error::msg)?;
        let inner: Vec<Device> =
            specs.iter().map(|d| d.device()).collect::<Result<_, _>>().map_err(anyhow::Error::msg)?;
        let all_gpus = specs.iter().all(|d| matches!(d, pidrive_model::DeviceSpec::Cuda(_)));
        let collective = (cfg.data_parallel > 1 && all_gpus && specs.len() == cfg.data_parallel).then(|| {
            use burn::tensor::distributed::{DistributedConfig, DistributedContext, ReduceOperation};
            let ctx =
                DistributedContext::init(inner.clone(), DistributedConfig { all_reduce_op: ReduceOperation::Sum });
            (inner.clone(), ctx)
        });
        let on_cpu = specs.iter().all(|d| matches!(d, pidrive_model::DeviceSpec::Cpu));
        Ok(Self { devices: inner.into_iter().map(Device::autodiff).collect(), collective, on_cpu })
    }

    /// Whether gradients meet by burn's all-reduce (else by copies summed on the first device).
    pub fn all_reduce(&self) -> bool {
        self.collective.is_some()
    }

    /// Whether the replicas run as tasks of the host kernels' pool (`parallel::run_replicas`):
    /// every device is the CPU.
    pub fn on_host_pool(&self) -> bool {
        self.on_cpu
    }
}

/// The sum of one module's gradients over every replica, by burn's all-reduce on `devices`:
/// every replica calls this in its own thread, on the same module, so that the parameters come
/// in the same (visiting) order on every device; each gets the sum on its own device.
fn all_reduce_grads<M: Module>(module: &M, grads: GradientsParams, devices: &[Device]) -> GradientsParams {
    use burn::tensor::distributed::{CollectiveTensor, ReduceOperation, all_reduce};
    /// Registers one resolved sum (each parameter has its own tensor rank).
    type Register = Box<dyn FnOnce(&mut GradientsParams)>;
    struct Reduce<'a> {
        grads: GradientsParams,
        pending: Vec<Register>,
        devices: &'a [Device],
    }
    impl ModuleVisitor for Reduce<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.remove::<D>(param.id) {
                let reduced: CollectiveTensor<D> = all_reduce(g, ReduceOperation::Sum, self.devices.to_vec());
                let id = param.id;
                self.pending.push(Box::new(move |out| out.register(id, reduced.resolve())));
            }
        }
    }
    let mut r = Reduce { grads, pending: Vec::new(), devices };
    module.visit(&mut r);
    let mut out = GradientsParams::new();
    for f in r.pending {
        f(&mut out);
    }
    out
}

/// One step's gradients over `cfg.data_parallel` replicas: the batch cut into shards, each
/// replica (`fork`ed onto its device, `Replicas`) run as a task of the host kernels' pool on
/// the CPU and in a thread of its own on a GPU (`parallel::run_replicas`), the gradients summed
/// for `replicas.devices[0]`, the owner of the weights. One replica is the plain single-device
/// step.
pub fn step_grads(
    model: &Pi05,
    head: Option<&Linear>,
    batch: &HostBatch,
    labels: Option<&[f32]>,
    cfg: &TrainConfig,
    step: usize,
    replicas: &Replicas,
) -> Result<ShardGrads> {
    let devices = &replicas.devices;
    let device = &devices[0];
    let n = batch.batch_size();
    let parts = shards(n, cfg.data_parallel);
    if parts.len() == 1 {
        let one = || shard_grads(model, head, batch, labels, 1.0, cfg, step, device);
        // On the CPU the step runs on a worker of the host kernels' pool, which then takes the
        // products' and attention's other halves without waking the caller (DESIGN.md §3).
        return if replicas.on_host_pool() { pidrive_model::host_matmul::on_pool(one) } else { one() };
    }
    let label_dim = labels.map_or(0, |l| l.len() / n.max(1));
    let collective = replicas.collective.as_ref().map(|(inner, _)| inner.as_slice());
    // Parameters no loss of the step reads are frozen in the replicas: as leaves no backward
    // reaches they would pile up in the autodiff graph registry (DESIGN.md §4).
    let reads = loss_parts(cfg, head, labels);
    let expert_only = !(reads.meta || reads.prefix);
    // Replica k on the config's k-th device (`device = "cuda:0,cuda:1"`); with one device
    // listed (burn has one CPU device) every replica shares it.
    let jobs: Vec<_> = parts
        .iter()
        .zip(devices.iter().cycle())
        .map(|(r, dev)| {
            let replica = if expert_only { model.clone().freeze_prefix_tail() } else { model.clone() };
            let replica = replica.fork(dev);
            let replica_head = head.map(|h| h.clone().fork(dev));
            let shard = batch.rows(r.clone());
            let shard_labels = labels.map(|l| l[r.start * label_dim..r.end * label_dim].to_vec());
            let weight = r.len() as f64 / n as f64;
            move || {
                let mut out = shard_grads(
                    &replica,
                    replica_head.as_ref(),
                    &shard,
                    shard_labels.as_deref(),
                    weight,
                    cfg,
                    step,
                    dev,
                )?;
                if let Some(inner) = collective {
                    out.model = all_reduce_grads(&replica, out.model, inner);
                    if let (Some(h), Some(g)) = (replica_head.as_ref(), out.head.take()) {
                        out.head = Some(all_reduce_grads(h, g, inner));
                    }
                }
                Ok(out)
            }
        })
        .collect();
    let outs: Vec<ShardGrads> = run_replicas(jobs, replicas.on_host_pool())?;
    let sum = |f: fn(&ShardGrads) -> Option<f64>| outs.iter().map(f).sum::<Option<f64>>();
    let (flow, meta, scene) = (outs.iter().map(|o| o.flow).sum(), sum(|o| o.meta), sum(|o| o.scene));
    if collective.is_some() {
        // Every replica holds the sum; the first one's is on the weights' device.
        let first = outs.into_iter().next().expect("two or more replicas");
        return Ok(ShardGrads { flow, meta, scene, ..first });
    }
    let mut model_sets = Vec::with_capacity(outs.len());
    let mut head_sets = Vec::with_capacity(outs.len());
    for o in outs {
        model_sets.push(o.model);
        head_sets.extend(o.head);
    }
    Ok(ShardGrads {
        flow,
        meta,
        scene,
        model: sum_grads(model, model_sets, device),
        head: head.map(|h| sum_grads(h, head_sets, device)),
    })
}

/// The eval flow loss on fixed (noise, time) draws of the first `cfg.eval_batches` val batches.
pub fn eval_loss(
    model: &Pi05,
    val: &[LoadedSample],
    cfg: &TrainConfig,
    norm: &ModelNorm,
    tokenizer: &dyn Tokenizer,
    device: &Device,
) -> Result<f64> {
    let mcfg = &model.cfg;
    let opts = BatchOptions::plain((cfg.time_beta_alpha, cfg.time_beta_beta));
    let (mut total, mut n) = (0.0, 0usize);
    for k in 0..cfg.eval_batches {
        let idx: Vec<usize> = (0..cfg.batch_size).map(|i| (k * cfg.batch_size + i) % val.len()).collect();
        let b = assemble(val, &idx, mcfg, norm, tokenizer, &opts, &mut step_rng(cfg.seed, EVAL_STREAM, k as u64))?;
        let loss = model
            .compute_loss(&b.observation(device), b.actions(device), b.noise(device), &b.time)
            .mean()
            .into_scalar::<f32>() as f64;
        total += loss;
        n += 1;
    }
    Ok(total / n.max(1) as f64)
}

/// Runs (or resumes) behavior cloning into `run`. `stop_after` ends early after that many
/// completed steps (tests: "stop" a run), saving a checkpoint.
pub fn train(
    cfg: &TrainConfig,
    run: &Path,
    resume: bool,
    stop_after: Option<usize>,
    show_progress: bool,
) -> Result<TrainSummary> {
    let started = Instant::now();
    std::fs::create_dir_all(run)?;
    // One per data-parallel replica when the config lists several; the first owns the weights.
    let replicas = Replicas::new(cfg)?;
    let device = replicas.devices[0].clone();
    let mcfg = cfg.model_config();
    anyhow::ensure!(
        mcfg.vocab_size >= BuiltinVocab::SIZE,
        "preset {} has a vocabulary of {} < the built-in {}",
        cfg.preset,
        mcfg.vocab_size,
        BuiltinVocab::SIZE
    );
    let tokenizer = BuiltinVocab::new();
    let train_data = load_split(&cfg.data, "train", mcfg.vision.image_size, None)?;
    let val_data = load_split(&cfg.data, "val", mcfg.vision.image_size, Some(cfg.eval_batches * cfg.batch_size))?;
    if cfg.num_images == 2 {
        let without = train_data.iter().filter(|p| p.prev_rgb.is_none()).count();
        anyhow::ensure!(
            without < train_data.len(),
            "num_images = 2 reads the frame 1 s before t0, and no clip of {} holds one (pidrive synth --prev-frame)",
            cfg.data.display()
        );
    }
    let samples: Vec<_> = train_data.iter().map(|p| p.sample.clone()).collect();
    let mut norm = ModelNorm::fit(&samples).context("normalisation stats of the train split")?;
    norm.prompt_state_channels = cfg.prompt_state_channels;
    let scene = scene_targets(cfg, &train_data)?;
    let order = oversampled_order(&train_data, cfg.lead_oversample);
    if cfg.lead_oversample > 1 && show_progress {
        let near = (order.len() - train_data.len()) / (cfg.lead_oversample - 1);
        eprintln!(
            "lead_oversample {}: {near} of {} clips have a lead within {} m; an epoch draws {}",
            cfg.lead_oversample,
            train_data.len(),
            crate::data::LEAD_NEAR_M,
            order.len()
        );
    }
    let metrics = run.join("metrics.jsonl");
    let scene_width = scene.as_ref().map(|t| t[0].len());
    let (mut learner, mut model) = Learner::start(cfg, run, resume, scene_width, &device, &metrics)?;
    std::fs::write(run.join("config.toml"), cfg.to_toml())?;
    std::fs::write(run.join("norm_stats.json"), serde_json::to_string_pretty(&norm)?)?;

    let end = stop_after.map_or(cfg.steps, |s| s.min(cfg.steps));
    let bar = if show_progress {
        crate::progress::bar(cfg.steps as u64, "bc", "steps", "loss")
    } else {
        ProgressBar::hidden()
    };
    bar.set_position(learner.state.step as u64);
    let opts = BatchOptions {
        command_dropout: cfg.command_dropout,
        color_jitter: cfg.color_jitter,
        state_dropout: cfg.state_dropout,
        keyframe_weight: cfg.keyframe_weight,
        ..BatchOptions::plain((cfg.time_beta_alpha, cfg.time_beta_beta))
    };
    let run_ctx = RunContext { cfg, run, metrics: &metrics, norm: &norm, end };
    let mut last_loss = f64::NAN;
    // Batches are assembled one step ahead on a second thread.
    let (tx, rx) = std::sync::mpsc::sync_channel::<Result<(usize, Vec<usize>, HostBatch)>>(2);
    std::thread::scope(|scope| -> Result<()> {
        // Owned here, so that a failed step drops the receiver before the scope joins the batch
        // thread, which then stops instead of waiting on a full channel.
        let rx = rx;
        let (data, mcfg, norm, opts, tokenizer) = (&train_data, &mcfg, &norm, &opts, &tokenizer);
        let first = learner.state.step;
        let order = &order;
        scope.spawn(move || {
            for step in first..end {
                let idx: Vec<usize> =
                    batch_indices(order.len(), cfg.batch_size, cfg.seed, step).into_iter().map(|k| order[k]).collect();
                let rng = &mut step_rng(cfg.seed, TRAIN_STREAM, step as u64);
                let b = assemble(data, &idx, mcfg, norm, tokenizer, opts, rng);
                if tx.send(b.map(|b| (step, idx, b))).is_err() {
                    break;
                }
            }
        });
        for _ in first..end {
            let (step, idx, batch) = rx.recv().context("data thread ended early")??;
            let labels: Option<Vec<f32>> =
                scene.as_ref().map(|table| idx.iter().flat_map(|&i| table[i].iter().copied()).collect());
            (model, last_loss) = learner.step(&run_ctx, model, step, &batch, labels.as_deref(), &replicas)?;
            bar.set_position(learner.state.step as u64);
            bar.set_message(format!("{last_loss:.4}"));
            let val_device = device.clone().without_autodiff();
            learner.evaluate_and_checkpoint(&run_ctx, &model, &val_data, tokenizer, &val_device)?;
        }
        Ok(())
    })?;
    bar.finish();
    Ok(TrainSummary {
        steps: learner.state.step,
        final_train_loss: last_loss,
        best_eval_loss: learner.state.best_eval_loss,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

/// The scene-label targets of the train split (`scene::bc_scene_labels`, one row per clip),
/// standardised over it, when the scene loss is on.
fn scene_targets(cfg: &TrainConfig, train_data: &[LoadedSample]) -> Result<Option<Vec<Vec<f32>>>> {
    if cfg.scene_loss_weight <= 0.0 {
        return Ok(None);
    }
    let closing = cfg.closing_speed_label;
    let raw = train_data
        .iter()
        .map(|p| {
            crate::scene::bc_scene_labels(&p.sample, closing)
                .with_context(|| format!("{}: no lane to label", p.sample.clip_id))
        })
        .collect::<Result<Vec<_>>>()?;
    let stats = crate::scene::SceneStats::fit_named(&raw, &crate::scene::bc_label_names(closing))?;
    Ok(Some(raw.iter().map(|l| stats.standardise_row(l)).collect()))
}

/// What every step of a run reads.
struct RunContext<'a> {
    cfg: &'a TrainConfig,
    run: &'a Path,
    metrics: &'a Path,
    norm: &'a ModelNorm,
    /// The step this invocation stops after.
    end: usize,
}

/// What a BC run carries from step to step besides the model (which the optimiser takes by
/// value each step, so that it updates the parameters in place).
struct Learner {
    /// The scene-label head, with the scene loss.
    scene_head: Option<Linear>,
    optim: ModuleOptimizer,
    ema: Option<Ema>,
    state: TrainState,
}

impl Learner {
    /// A fresh start, or the latest checkpoint's state when resuming (its metrics after the
    /// checkpoint dropped: they belong to the lost part of the run).
    fn start(
        cfg: &TrainConfig,
        run: &Path,
        resume: bool,
        scene_width: Option<usize>,
        device: &Device,
        metrics: &Path,
    ) -> Result<(Self, Pi05)> {
        let mcfg = cfg.model_config();
        let mut scene_head =
            scene_width.map(|n| crate::scene::scene_head_of(cfg.seed, mcfg.paligemma.width, n, device)).transpose()?;
        let (mut model, mut optim) = (initial_model(cfg, device)?, optimizer(cfg));
        let mut state = TrainState { step: 0, best_eval_loss: None, best_step: None };
        let latest = if resume { checkpoint::latest(run)? } else { None };
        if let Some(dir) = &latest {
            (model, optim, state) = checkpoint::restore(dir, cfg, model, optim)?;
            if let Some(head) = scene_head.take() {
                scene_head = Some(crate::scene::load_head(head, dir)?);
            }
            truncate_metrics(metrics, state.step)?;
        } else {
            let _ = std::fs::remove_file(metrics);
        }
        // The weight average starts at the (restored) model; a resume reloads it.
        let mut ema = (cfg.ema_decay > 0.0).then(|| Ema::new(&model, cfg.ema_decay));
        if let (Some(e), Some(dir)) = (ema.as_mut(), &latest) {
            e.model = e
                .model
                .clone()
                .try_load_file(dir.join("ema.bpk"))
                .map_err(|err| anyhow::anyhow!("loading the weight average {}/ema.bpk: {err:?}", dir.display()))?;
        }
        Ok((Self { scene_head, optim, ema, state }, model))
    }

    /// One training step: the replicas' gradients, clipped and applied (the tower's at its own
    /// rate, the scene head's clipped on its own), the average updated, the metrics line written.
    /// Returns the updated model and the flow loss.
    fn step(
        &mut self,
        ctx: &RunContext,
        model: Pi05,
        step: usize,
        batch: &HostBatch,
        labels: Option<&[f32]>,
        replicas: &Replicas,
    ) -> Result<(Pi05, f64)> {
        let cfg = ctx.cfg;
        let t = Instant::now();
        let out = step_grads(&model, self.scene_head.as_ref(), batch, labels, cfg, step, replicas)?;
        let (loss_value, meta_value, scene_value) = (out.flow, out.meta, out.scene);
        crate::optim::ensure_finite(step, "training loss", loss_value, ctx.run)?;
        let (mut grads, head_grads) = (out.model, out.head);
        let grad_norm = clip_grad_norm(&model, &mut grads, cfg.grad_clip_norm);
        crate::optim::ensure_finite(step, "gradient norm", grad_norm, ctx.run)?;
        let lr = cfg.lr_at(step);
        if let (Some(head), Some(mut g)) = (self.scene_head.take(), head_grads) {
            clip_grad_norm(&head, &mut g, cfg.grad_clip_norm);
            self.scene_head = Some(self.optim.step(lr, head, g));
        }
        let model = if cfg.vision_lr_scale == 1.0 {
            self.optim.step(lr, model, grads)
        } else {
            let vision = take_grads(&model.vision, &mut grads);
            let model = self.optim.step(lr * cfg.vision_lr_scale, model, vision);
            self.optim.step(lr, model, grads)
        };
        if let Some(e) = self.ema.as_mut() {
            e.update(&model, step);
        }
        self.state.step = step + 1;
        let sps = batch.batch_size() as f64 / t.elapsed().as_secs_f64();
        append_jsonl(
            ctx.metrics,
            &serde_json::json!({"step": self.state.step, "train/loss": loss_value, "train/meta_loss": meta_value, "train/scene_loss": scene_value, "train/lr": lr, "train/grad_norm": grad_norm, "train/samples_per_s": sps}),
        )?;
        Ok((model, loss_value))
    }

    /// The policy: the weight average when there is one.
    fn policy(&self, model: &Pi05) -> Pi05 {
        self.ema.as_ref().map_or_else(|| model.valid(), |e| e.model.clone())
    }

    /// The eval loss every `eval_every` steps and at the end; a checkpoint every `save_every`
    /// steps, at this invocation's end and whenever the eval loss improved (then also `best`).
    fn evaluate_and_checkpoint(
        &mut self,
        ctx: &RunContext,
        model: &Pi05,
        val_data: &[LoadedSample],
        tokenizer: &dyn Tokenizer,
        val_device: &Device,
    ) -> Result<()> {
        let (cfg, step) = (ctx.cfg, self.state.step);
        let mut improved = false;
        if step.is_multiple_of(cfg.eval_every) || step == cfg.steps {
            let e = eval_loss(&self.policy(model), val_data, cfg, ctx.norm, tokenizer, val_device)?;
            append_jsonl(ctx.metrics, &serde_json::json!({"step": step, "eval/loss": e}))?;
            if self.state.best_eval_loss.is_none_or(|b| e < b) {
                self.state.best_eval_loss = Some(e);
                self.state.best_step = Some(step);
                improved = true;
            }
        }
        if !(step.is_multiple_of(cfg.save_every) || step == ctx.end || improved) {
            return Ok(());
        }
        let (ema, scene_head) = (&self.ema, &self.scene_head);
        let extra = |dir: &Path| {
            if let Some(e) = ema {
                e.model
                    .clone()
                    .save_file(dir.join("ema.bpk"))
                    .map_err(|err| anyhow::anyhow!("saving the weight average: {err:?}"))?;
            }
            scene_head.as_ref().map_or(Ok(()), |h| crate::scene::save_head(h, dir))
        };
        let (policy, toml_text) = (self.policy(model), cfg.to_toml());
        let dir = checkpoint::save_policy(
            ctx.run,
            model,
            &policy,
            &self.optim,
            step,
            &self.state,
            &toml_text,
            ctx.norm,
            extra,
        )?;
        if improved {
            checkpoint::mark_best(ctx.run, &dir)?;
        }
        Ok(())
    }
}
