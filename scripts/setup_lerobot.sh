#!/usr/bin/env bash
# Build .venv-lerobot: LeRobot 0.4.4 (the ACT policy) + PEFT 0.18.1 + our robot side, on the local CPU torch 2.13.0,
# for tests/manager/test_lerobot.py. It cannot share .venv: lerobot pins huggingface-hub<0.36, hence transformers<5.
# lerobot goes in with --no-deps (its torch<2.11 / torchvision<0.26 pins would fetch a multi-GB CUDA torch); what the
# ACT policy's imports need follows, within lerobot's own bounds, each install naming torch==2.13.0 so nothing can
# replace it. torchvision 0.28.0 (the release for torch 2.13.0) is PyPI's CUDA build: its compiled ops cannot load
# next to the CPU torch, and tests/manager/lerobot_act_roundtrip.py says how it imports the Python parts ACT uses.
# Measured here (2 shared cores, torch from the local wheel): cold 2.5 min with pip's cache empty, warm (venv there)
# 19-39 s (load average 1-6); 1.6 GB.   Usage: bash scripts/setup_lerobot.sh [PYTHON]
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${1:-${PYTHON:-python3}}"
VENV=.venv-lerobot
TORCH="torch==2.13.0"
test -x "$VENV/bin/python" || "$PYTHON" -m venv "$VENV"

# After each install pip lists lerobot's unmet pins: the ones left out on purpose above. The import check at the end
# is what proves the venv works; pip's other messages pass through.
pip_install() {
    "$VENV/bin/python" -m pip install -q "$@" 2> >(grep -v -e "^lerobot 0.4.4 requires " \
        -e "^ERROR: pip's dependency resolver does not currently take into account" >&2)
}
pip_install --upgrade pip
pip_install "$TORCH"
pip_install --no-deps "lerobot==0.4.4" "torchvision==0.28.0"
# lerobot's imports on the way to ACTPolicy (lerobot.policies imports every policy's config; lerobot.configs the
# dataset, env and robot modules). Left out: video decoding (torchcodec), opencv, cameras, wandb, rerun, gym envs.
# peft>=0.18 as lerobot's peft extra asks: 0.17's get_peft_model reads the policy's config as a dict and fails on
# ACTConfig (a dataclass).
pip_install "$TORCH" "numpy>=1.26" "pillow>=10" "einops>=0.8,<0.9" "draccus==0.10.0" \
    "huggingface-hub>=0.34.2,<0.36" "accelerate>=1.10,<2" "datasets>=4,<5" "diffusers>=0.27.2,<0.36" \
    "av>=15,<16" "imageio>=2.34,<3" "deepdiff>=7.0.1,<9" "pyserial>=3.5,<4" "packaging>=24.2,<26" \
    "peft==0.18.1" "transformers>=4.57.1,<5"
# Our robot side, editable (the test runs this checkout), with its base dependencies (pyproject.toml's, so this
# list never drifts from them) and none of the extras.
pip_install "$TORCH" -e .
HF_HUB_OFFLINE=1 "$VENV/bin/python" tests/manager/lerobot_act_roundtrip.py --versions | sed 's/^/LeRobot ready: /'
