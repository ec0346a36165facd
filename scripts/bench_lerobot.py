#!/usr/bin/env python3
"""LeRobot 0.4.4 PyTorch PI05 at a pidrive preset's exact config: the speed peer.

    VENV/bin/python scripts/bench_lerobot.py CONFIG.json --batch 8 --iters 5 [--inference-only] [--dtype float32]

CONFIG.json is `pidrive model info --preset P --json`. Measures what `pidrive bench model` does:
`sample_actions` (batch 1, the preset's steps) and a training step (forward with the flow loss,
backward, AdamW β 0.9/0.95) at the given batch; median of `iters` after one warm-up; one JSON line.
"""
import argparse, json, os, sys, time
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "reference"))
import torch
import lerobot_sized
from lerobot.policies.pi05.configuration_pi05 import PI05Config

ap = argparse.ArgumentParser()
ap.add_argument("config")
ap.add_argument("--batch", type=int, default=8)
ap.add_argument("--iters", type=int, default=5)
ap.add_argument("--inference-only", action="store_true")
ap.add_argument("--dtype", default="float32")
ap.add_argument("--full-size", action="store_true", help="use LeRobot's own full-size model (pi05 preset)")
args = ap.parse_args()
c = json.load(open(args.config))
torch.manual_seed(0)
size = c["vision"]["image_size"]
if not args.full_size:
    vision = {k: c["vision"][k] for k in ["hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads", "patch_size"]}
    vision["image_size"] = size
    lerobot_sized.resize(c["paligemma"], c["action_expert"], vision, c["vocab_size"])
cfg = PI05Config(dtype=args.dtype, chunk_size=c["action_horizon"], n_action_steps=c["action_horizon"],
                 max_action_dim=c["action_dim"], num_inference_steps=c["num_steps"], image_resolution=(size, size))
t0 = time.time()
model = lerobot_sized.modeling.PI05Pytorch(cfg)
init_s = time.time() - t0
n_tokens = max(c.get("max_tokens", 24), 24)
vocab = c["vocab_size"]

def median(v):
    v = sorted(v); return v[len(v) // 2]

res = {"impl": "lerobot-0.4.4-pytorch", "torch": torch.__version__, "threads": torch.get_num_threads(), "batch": args.batch, "dtype": args.dtype, "init_s": init_s}
model.eval()
images, img_masks, tokens, masks, actions, noise, t = lerobot_sized.random_inputs(cfg, 1, c.get("num_images", 1), n_tokens, vocab)
times = []
with torch.no_grad():
    for i in range(args.iters + 1):
        s = time.perf_counter()
        model.sample_actions(images, img_masks, tokens, masks, noise=noise, num_steps=c["num_steps"])
        if i: times.append((time.perf_counter() - s) * 1e3)
res["infer_ms"] = median(times)
if not args.inference_only:
    model.train()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4, betas=(0.9, 0.95), eps=1e-8, weight_decay=1e-10)
    images, img_masks, tokens, masks, actions, noise, t = lerobot_sized.random_inputs(cfg, args.batch, c.get("num_images", 1), n_tokens, vocab)
    times = []
    for i in range(args.iters + 1):
        s = time.perf_counter()
        loss = model.forward(images, img_masks, tokens, masks, actions, noise=noise, time=t).mean()
        opt.zero_grad(); loss.backward(); opt.step()
        if i: times.append((time.perf_counter() - s) * 1e3)
    res["train_step_ms"] = median(times)
    res["train_samples_per_s"] = args.batch / (res["train_step_ms"] / 1e3)
print(json.dumps(res))
