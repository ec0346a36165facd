#!/usr/bin/env bash
# The PyTorch reference for π-Drive's model: LeRobot 0.4.4's PI05Pytorch in a virtual environment,
# from PyPI only, run on the CPU. Used by scripts/gen_parity_fixture.py (the golden fixture in
# crates/model/tests/fixtures) and scripts/bench-model.sh (the speed comparison).
#
# Usage: scripts/reference/setup-lerobot.sh [VENV]   (default .venv-lerobot; idempotent: a VENV
# that already imports the reference is left as it is). ~6.6 GB installed, ~3.2 GB downloaded.
set -euo pipefail
VENV=${1:-.venv-lerobot}
PY="$VENV/bin/python"
check='import lerobot.policies.pi05.modeling_pi05, torch, transformers; print("reference OK: torch", torch.__version__, "transformers", transformers.__version__)'
if [ -x "$PY" ] && "$PY" -c "$check" 2>/dev/null; then
  exit 0
fi
python3 -m venv "$VENV"
PIP=("$PY" -m pip install --quiet --disable-pip-version-check)
"${PIP[@]}" --upgrade pip

# torch 2.8.0. PyPI's x86_64 wheel is the CUDA build (PyPI has no CPU-only torch); it runs on the
# CPU, but `import torch` loads libtorch_global_deps.so, which links these NVIDIA libraries, so they
# are installed (pinned to the versions torch 2.8.0 declares). --no-deps leaves out triton, which
# only GPU compilation uses.
"${PIP[@]}" --no-deps torch==2.8.0 \
  nvidia-cuda-nvrtc-cu12==12.8.93 nvidia-cuda-runtime-cu12==12.8.90 nvidia-cuda-cupti-cu12==12.8.90 \
  nvidia-cudnn-cu12==9.10.2.21 nvidia-cublas-cu12==12.8.4.1 nvidia-cufft-cu12==11.3.3.83 \
  nvidia-curand-cu12==10.3.9.90 nvidia-cusolver-cu12==11.7.3.90 nvidia-cusparse-cu12==12.5.8.93 \
  nvidia-cusparselt-cu12==0.7.1 nvidia-nccl-cu12==2.27.3 nvidia-nvtx-cu12==12.8.90 \
  nvidia-nvjitlink-cu12==12.8.93 nvidia-cufile-cu12==1.13.1.3
"${PIP[@]}" filelock "typing-extensions>=4.10" "sympy>=1.13.3" networkx jinja2 fsspec numpy

# LeRobot's pi05 refuses plain transformers: it needs openpi's patched 4.53.3 (adaRMS Gemma norm,
# gated residuals, a KV cache without update), published as transformers-openpi.
"${PIP[@]}" transformers-openpi==4.53.3 "huggingface-hub>=0.34.2,<0.36" draccus==0.10.0 "safetensors>=0.4.3"

# transformers-openpi installs the `transformers` module under another distribution name, so
# importlib.metadata.version("transformers") fails and LeRobot believes transformers is absent.
# A metadata-only dist-info under the expected name fixes that (and keeps pip from installing the
# unpatched transformers over the patched files).
SITE=$("$PY" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
DIST="$SITE/transformers-4.53.3.dist-info"
mkdir -p "$DIST"
printf 'Metadata-Version: 2.1\nName: transformers\nVersion: 4.53.3\nSummary: metadata for the transformers-openpi files\n' \
  > "$DIST/METADATA"
printf 'transformers-4.53.3.dist-info/METADATA,,\n' > "$DIST/RECORD"

# LeRobot without its hard dependencies, then just what `import lerobot.policies.pi05.modeling_pi05`
# reaches (the policy registry imports every policy's config; the optimiser module imports the
# dataset utilities).
"${PIP[@]}" --no-deps lerobot==0.4.4
"${PIP[@]}" "datasets>=4.0.0,<5.0.0" pillow
"${PIP[@]}" --no-deps torchvision==0.23.0 "accelerate>=1.10.0,<2.0.0" psutil "imageio>=2.34.0,<3.0.0" \
  "diffusers>=0.27.2,<0.36.0" pyserial "deepdiff>=7.0.1,<9.0.0" orderly-set "av>=15.0.0,<16.0.0" \
  "einops>=0.8.0,<0.9.0" "packaging>=24.2,<26.0"
"$PY" -c "$check"
