#!/usr/bin/env python3
"""Writes a golden parity fixture from LeRobot 0.4.4's PyTorch PI05 (the reference).

Run by hand, not in CI (it needs the reference venv of scripts/reference/setup-lerobot.sh):

    VENV/bin/python scripts/gen_parity_fixture.py --out crates/model/tests/fixtures/parity_tiny

Writes OUT/config.json (the `pidrive model parity` contract), OUT/weights.safetensors (a
PI05Pytorch state dict with EVERY weight randomised: at LeRobot's init the adaRMS gates are zero
and the prefix would have no influence), OUT/inputs.safetensors (LeRobot argument names) and
OUT/outputs.safetensors (`loss` of the training forward and `sampled_actions` of the sampler,
both from the given noise and time; openpi convention, t = 1 is noise).
"""
import argparse, json, os, sys
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "reference"))
import torch
from safetensors.torch import save_file
import lerobot_sized
from lerobot.policies.pi05.configuration_pi05 import PI05Config

ap = argparse.ArgumentParser()
ap.add_argument("--out", required=True)
ap.add_argument("--seed", type=int, default=0)
ap.add_argument("--batch", type=int, default=2)
ap.add_argument("--images", type=int, default=2)
ap.add_argument("--tokens", type=int, default=12)
ap.add_argument("--image-size", type=int, default=32)
args = ap.parse_args()

vlm = dict(width=64, depth=2, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16)
expert = dict(width=32, depth=2, mlp_dim=64, num_heads=8, num_kv_heads=1, head_dim=16)
vision = dict(hidden_size=48, intermediate_size=96, num_hidden_layers=2, num_attention_heads=4, patch_size=8, image_size=args.image_size)
vocab = 300
horizon, action_dim, steps = 10, 32, 4

lerobot_sized.resize(vlm, expert, vision, vocab)
torch.manual_seed(args.seed)
cfg = PI05Config(dtype="float32", chunk_size=horizon, n_action_steps=horizon, max_action_dim=action_dim,
                 num_inference_steps=steps, image_resolution=(args.image_size, args.image_size))
model = lerobot_sized.modeling.PI05Pytorch(cfg).eval()
g = torch.Generator().manual_seed(args.seed + 1)
with torch.no_grad():
    for name, p in model.named_parameters():
        # Norm weights around 0 (they enter as 1 + w), everything else ~ N(0, 1/fan_in).
        fan_in = p.shape[-1] if p.ndim > 1 else 16
        p.copy_(torch.randn(p.shape, generator=g) * (0.3 if "norm" in name or p.ndim == 1 else fan_in ** -0.5))
    # The expert's lm_head is unused but present in the checkpoint layout.
images, img_masks, tokens, masks, actions, noise, t = lerobot_sized.random_inputs(cfg, args.batch, args.images, args.tokens, vocab, seed=args.seed + 2)
t = torch.tensor([0.37, 0.81][: args.batch] + [0.5] * max(0, args.batch - 2))
img_masks[-1][0] = False  # one masked image, so masking is exercised
with torch.no_grad():
    loss = model.forward(images, img_masks, tokens, masks, actions, noise=noise.clone(), time=t)
    sampled = model.sample_actions(images, img_masks, tokens, masks, noise=noise.clone(), num_steps=steps)

os.makedirs(args.out, exist_ok=True)
sd = {k: v.detach().clone().contiguous() for k, v in model.state_dict().items()}
# As in the published pi05_base: the tied text embedding is stored only under the lm_head name.
del sd["paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"]
save_file(sd, os.path.join(args.out, "weights.safetensors"))
inputs = {f"image{i}": im.contiguous() for i, im in enumerate(images)}
inputs.update({f"img_mask{i}": mk.to(torch.uint8) for i, mk in enumerate(img_masks)})
inputs.update(tokens=tokens.to(torch.int64), lang_mask=masks.to(torch.uint8), actions=actions, noise=noise, time=t)
save_file(inputs, os.path.join(args.out, "inputs.safetensors"))
save_file({"loss": loss.contiguous(), "sampled_actions": sampled.contiguous()}, os.path.join(args.out, "outputs.safetensors"))
config = {"paligemma": vlm, "action_expert": expert,
          "vision": {k: v for k, v in vision.items()},
          "vocab_size": vocab, "action_dim": action_dim, "action_horizon": horizon, "num_steps": steps}
with open(os.path.join(args.out, "config.json"), "w") as f:
    json.dump(config, f, indent=2)
print("wrote", args.out, "loss mean", float(loss.mean()), "sampled |mean|", float(sampled.abs().mean()))
for k, v in sd.items():
    print(k, tuple(v.shape))
