//! `pidrive import pai`: NVIDIA PhysicalAI-AV → shards (the work is in `pidrive-import`).

use anyhow::{Result, bail};
use pidrive_import::egomotion::PositionInterpolation;
use pidrive_import::{GeometricLabeller, ImportOptions, LabelCache, LabelPipeline, VlmLabeller};
use std::path::PathBuf;
use std::time::Duration;

#[derive(clap::Args)]
pub struct PaiArgs {
    /// The local dataset folder (features.csv, clip_index.parquet, camera/, labels/, calibration/).
    #[arg(long)]
    pub root: PathBuf,
    /// The output data set directory (shards, manifest.json, failures.jsonl, import_summary.json).
    #[arg(long)]
    pub out: PathBuf,
    /// The camera feature whose frames become the images.
    #[arg(long, default_value = "camera_front_wide_120fov")]
    pub camera: String,
    /// Apply splits/NAME.parquet (default: splits/default.parquet when present, else clip_index's split).
    #[arg(long)]
    pub split_name: Option<String>,
    /// Import only this split (repeatable; default: all).
    #[arg(long = "split")]
    pub splits: Vec<String>,
    /// Only the first N clips (sorted by split, chunk, clip id).
    #[arg(long)]
    pub limit: Option<usize>,
    /// Clips per shard (the unit of resumption).
    #[arg(long, default_value_t = 32)]
    pub clips_per_shard: usize,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// First t0, seconds of clip time (default: the earliest with 1.6 s of history).
    #[arg(long)]
    pub t0_first_s: Option<f64>,
    /// Seconds between the t0s of a clip.
    #[arg(long, default_value_t = 2.0)]
    pub t0_stride_s: f64,
    /// At most this many t0 per clip (0: every stride step with 6.4 s of future).
    #[arg(long, default_value_t = 0)]
    pub max_t0_per_clip: usize,
    /// Position interpolation of the egomotion: `cubic` (the devkit's not-a-knot spline) or `linear`.
    #[arg(long, default_value = "cubic")]
    pub positions: String,
    /// Stored image width in pixels, aspect kept (0: the full decoded frame).
    #[arg(long, default_value_t = 640)]
    pub image_width: u32,
    /// Half-width of the drivable corridor around the realised path.
    #[arg(long, default_value_t = 1.75)]
    pub corridor_half_width_m: f64,
    /// `geometric` (offline rule over the realised path) or `vlm` (OpenAI-compatible endpoint).
    #[arg(long, default_value = "geometric")]
    pub labeller: String,
    /// `vlm`: base URL, e.g. https://HOST/v1 (`/chat/completions` is appended).
    #[arg(long)]
    pub vlm_url: Option<String>,
    #[arg(long, default_value = "gemini-2.5-flash")]
    pub vlm_model: String,
    /// `vlm`: the environment variable holding the API key (sent as a Bearer token).
    #[arg(long, default_value = "PIDRIVE_VLM_API_KEY")]
    pub vlm_api_key_env: String,
    #[arg(long, default_value_t = 60)]
    pub vlm_timeout_s: u64,
    #[arg(long, default_value_t = 4)]
    pub vlm_retries: usize,
    /// `vlm`: the label cache (default OUT/label_cache.jsonl).
    #[arg(long)]
    pub label_cache: Option<PathBuf>,
}

pub fn run(a: &PaiArgs) -> Result<pidrive_import::ImportSummary> {
    let mut o = ImportOptions::new(&a.root, &a.out);
    o.camera = a.camera.clone();
    o.split_name = a.split_name.clone();
    o.splits = a.splits.clone();
    o.limit = a.limit;
    o.clips_per_shard = a.clips_per_shard;
    if let Some(t) = a.threads {
        o.threads = t.max(1);
    }
    o.sample.t0_first_s = a.t0_first_s;
    if a.t0_stride_s <= 0.0 {
        bail!("--t0-stride-s must be positive");
    }
    o.sample.t0_stride_s = a.t0_stride_s;
    o.sample.max_t0_per_clip = a.max_t0_per_clip;
    o.sample.positions = match a.positions.as_str() {
        "cubic" => PositionInterpolation::CubicSpline,
        "linear" => PositionInterpolation::Linear,
        p => bail!("--positions {p:?}: expected cubic or linear"),
    };
    o.sample.image_width = a.image_width;
    o.sample.corridor_half_width_m = a.corridor_half_width_m;
    let labels = match a.labeller.as_str() {
        "geometric" => LabelPipeline::geometric(),
        "vlm" => {
            let Some(url) = &a.vlm_url else { bail!("--labeller vlm needs --vlm-url") };
            let key = std::env::var(&a.vlm_api_key_env).ok();
            let vlm = VlmLabeller::new(url, &a.vlm_model, key, Duration::from_secs(a.vlm_timeout_s), a.vlm_retries);
            let cache = a.label_cache.clone().unwrap_or_else(|| a.out.join("label_cache.jsonl"));
            LabelPipeline {
                primary: Box::new(vlm),
                fallback: GeometricLabeller::default(),
                cache: Some(LabelCache::open(&cache)),
            }
        }
        l => bail!("--labeller {l:?}: expected geometric or vlm"),
    };
    let bar = pidrive_train::progress::bar(0, "import", "clips", "");
    let summary = pidrive_import::import(&o, &labels, &bar)?;
    bar.finish_and_clear();
    Ok(summary)
}
