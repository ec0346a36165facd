//! How much a policy's actions depend on its camera: the sampled chunk with each clip's own
//! image, a black frame, and another clip's image, all with the same noise and prompt.
//!
//!     cargo run --release -p pidrive --example probe_vision -- CHECKPOINT|random DATA [N]

use burn::prelude::*;
use pidrive_model::policy::{PolicyInput, decode_png, load_policy, observation, resize_rgb};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    anyhow::ensure!(args.len() >= 3, "usage: probe_vision CHECKPOINT DATA [N]");
    let n: usize = args.get(3).map_or(Ok(32), |s| s.parse())?;
    let device = Device::flex();
    // `random`: a freshly initialised tiny model with the nominal stats (the init's behaviour).
    let policy = if args[1] == "random" {
        let model =
            pidrive_model::Pi05::new(&pidrive_model::Pi05Config::tiny(), &pidrive_model::Weights::random(0, &device))?;
        pidrive_model::policy::Policy::new(model, pidrive_model::policy::ModelNorm::nominal(), "random".into())
    } else {
        load_policy(std::path::Path::new(&args[1]), &device)?
    };
    let size = policy.model.cfg.vision.image_size;
    let reader = pidrive_data::SplitReader::open(std::path::Path::new(&args[2]), "test")?;
    let samples: Vec<_> = reader.iter().take(n).collect::<Result<_, _>>()?;
    let rgbs: Vec<Vec<u8>> = samples
        .iter()
        .map(|s| {
            let (w, h, rgb) = decode_png(&s.image_png).unwrap();
            resize_rgb(w, h, &rgb, size)
        })
        .collect();
    let blank = vec![0u8; size * size * 3];
    let cfg = &policy.model.cfg;
    let noise: Vec<f32> = (0..n).flat_map(|i| pidrive_eval::clip_noise(0, i, 0, cfg.action_horizon * 2)).collect();
    type Run = (Vec<f32>, Tensor<3>, Tensor<4>);
    let run = |pick: &dyn Fn(usize) -> (usize, bool), drive: bool| -> anyhow::Result<Run> {
        let inputs: Vec<PolicyInput> = (0..n)
            .map(|i| {
                let (img, black) = pick(i);
                PolicyInput {
                    rgb: if black { &blank } else { &rgbs[img] },
                    prev_rgb: None,
                    state: samples[i].ego_state,
                    command: if drive { pidrive_core::scene::Command::Drive } else { samples[i].command },
                }
            })
            .collect();
        let obs = observation(&inputs, &policy.model, &policy.norm, &device)?;
        let prefix = policy.model.embed_prefix(&obs).embs;
        let eps = Tensor::<3>::from_data(TensorData::new(noise.clone(), [n, cfg.action_horizon, 2]), &device);
        let actions = policy.model.sample_actions(&obs, eps, cfg.num_steps).try_into_vec_as()?;
        Ok((actions, prefix, obs.images[0].clone()))
    };
    let (own, prefix, images) = run(&|i| (i, false), false)?;
    let (black, ..) = run(&|i| (i, true), false)?;
    let (other, ..) = run(&|i| ((i + 1) % n, false), false)?;
    let (drive, ..) = run(&|i| (i, false), true)?;
    let diff = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs() as f64).sum::<f64>() / a.len() as f64;
    let n_img = prefix.dims()[1] - cfg.max_tokens;
    // Spread of the prefix embeddings across clips: image tokens vs text tokens.
    let spread = |t: Tensor<3>| -> f64 {
        let v: Vec<f32> = t.clone().var(0).mean().try_into_vec_as().unwrap();
        let m: Vec<f32> = t.square().mean().try_into_vec_as().unwrap();
        (v[0] / m[0].max(1e-12)) as f64
    };
    let [b, l, w] = prefix.dims();
    // The same ratio at each stage of the vision tower, for the clips' own images.
    let v = &policy.model.vision;
    let pixels: Tensor<3> = images.clone().reshape([n, 1, 3 * size * size]);
    println!("vision stages (variance across clips / mean square): pixels {:.4}", spread(pixels));
    let mut x = v.embed(images);
    let position = v.position_embedding.val().unsqueeze_dim::<3>(0);
    println!("  patch embedding {:.4}", spread(x.clone() - position));
    println!("  + position {:.4}", spread(x.clone()));
    for (i, layer) in v.layers.iter().enumerate() {
        x = layer.forward(x);
        println!("  after layer {i} {:.4}", spread(x.clone()));
    }
    let x = v.post_layernorm.forward(x);
    println!("  post layernorm {:.4}", spread(x.clone()));
    println!("  projector {:.4}", spread(policy.model.projector.forward(x)));
    println!("{n} test clips, normalised action units (mean |Δ| per element):");
    println!("  own image vs black frame       {:.4}", diff(&own, &black));
    println!("  own image vs another clip's    {:.4}", diff(&own, &other));
    println!("  own command vs `drive`         {:.4}", diff(&own, &drive));
    println!(
        "prefix embedding variance across clips / mean square: image tokens {:.4}, text tokens {:.4}",
        spread(prefix.clone().slice([0..b, 0..n_img, 0..w])),
        spread(prefix.slice([0..b, n_img..l, 0..w]))
    );
    Ok(())
}
