"""CORAL experts on a real LeRobot policy: PEFT LoRA on ACT -> ``coral import`` -> ``ExpertManager``.

LeRobot 0.4.4 runs in ``.venv-lerobot`` (it pins huggingface-hub<0.36, so transformers 4.x),
built by ``bash scripts/setup_lerobot.sh``; without it this module is skipped, saying so.
The work happens in that venv (``tests/manager/lerobot_act_roundtrip.py``, read its
docstring for what it builds); this side checks what it reports.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]
VENV_PYTHON = REPO / ".venv-lerobot" / "bin" / "python"
SCRIPT = Path(__file__).with_name("lerobot_act_roundtrip.py")
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not VENV_PYTHON.is_file(),
        reason=f"LeRobot is not installed here: {VENV_PYTHON} is missing (bash scripts/setup_lerobot.sh builds it)",
    ),
]

# Actions of the CORAL-merged policy vs PEFT's merge_and_unload, both float32. Each merged weight is
# W0 + s * (B @ A) on both sides, rounded differently (PEFT rounds the delta, then the sum; CORAL once),
# so weights differ by about an ulp and the actions (of order 1) by ~5e-7 through the layers. 1e-5 leaves
# room for other CPUs' summation orders and is far below the adapter's effect (EFFECT_MIN).
ATOL = 1e-5
# The adapter must move the actions by far more than ATOL, or a merge that did nothing would pass.
EFFECT_MIN = 1e-2


@pytest.fixture(scope="module")
def roundtrip(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    work = tmp_path_factory.mktemp("lerobot")
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "HF_HOME": str(work / "hf"),
        "CORAL_CACHE_DIR": str(work / "cache"),
        "OMP_NUM_THREADS": "1",
        "PYTHONPATH": "",
    }
    done = subprocess.run(
        [str(VENV_PYTHON), str(SCRIPT), str(work)], capture_output=True, text=True, env=env, cwd=REPO, timeout=300
    )
    assert done.returncode == 0, f"the LeRobot run failed ({done.returncode}):\n{done.stderr[-4000:]}"
    result: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def test_runs_a_real_lerobot_act_policy(roundtrip: dict[str, Any]) -> None:
    v = roundtrip["versions"]
    assert v["lerobot"] == "0.4.4" and v["torch"].startswith("2.13.0")
    assert roundtrip["policy_class"] == "lerobot.policies.act.modeling_act.ACTPolicy"
    assert roundtrip["action_shape"] == [1, 6] and roundtrip["chunk_shape"] == [1, 10, 6]


def test_coral_import_keeps_every_linear_target_and_the_saved_module(roundtrip: dict[str, Any]) -> None:
    assert roundtrip["targets"] == [
        "model.action_head",
        "model.decoder.layers.0.linear1",
        "model.decoder.layers.0.linear2",
        "model.encoder.layers.0.linear1",
        "model.encoder.layers.0.linear2",
        "model.encoder.layers.1.linear1",
        "model.encoder.layers.1.linear2",
        "model.encoder_latent_input_proj",
        "model.encoder_robot_state_input_proj",
    ]
    assert roundtrip["saved_modules"] == ["model.encoder_img_feat_input_proj"]
    assert "9 targets, 1 saved modules" in roundtrip["cli"]
    # `--backbone` hashed LeRobot's saved checkpoint; the manager hashed the policy in memory: the same digest
    assert len(roundtrip["backbone_hash"]) == 64 and roundtrip["expert_backbone_hash"] == roundtrip["backbone_hash"]


def test_activated_expert_acts_like_peft_merged_policy(roundtrip: dict[str, Any]) -> None:
    assert roundtrip["effect"] > EFFECT_MIN, f"the adapter barely changes the actions ({roundtrip['effect']:.3g})"
    # PEFT itself, unmerged vs merged: the targets are ones whose LoRA term PEFT applies in forward.
    assert roundtrip["peft_unmerged_vs_merged"] <= ATOL
    assert roundtrip["chunk_vs_peft_merged"] <= ATOL, roundtrip
    assert roundtrip["action_vs_peft_merged"] <= ATOL, roundtrip


def test_deactivate_restores_every_tensor_bit_exactly(roundtrip: dict[str, Any]) -> None:
    assert roundtrip["state_tensors"] > 100  # the whole state dict was compared, backbone included
    assert roundtrip["after_deactivate_changed"] == []
    assert roundtrip["after_deactivate_chunk_equal"] and roundtrip["after_deactivate_action_equal"]


def test_multihead_attention_targets_act_like_peft_and_restore_bit_exactly(roundtrip: dict[str, Any]) -> None:
    assert roundtrip["mha_error"] is None, roundtrip["mha_error"]
    assert roundtrip["mha_effect"] > EFFECT_MIN, (
        f"the attention adapter barely changes the actions ({roundtrip['mha_effect']:.3g})"
    )
    # Against W + s·B·A on every packed q/k/v and out_proj, as PEFT computes each delta (its 0.18.1 merge
    # adds out_proj's twice; the reference takes one off and says so).
    assert roundtrip["mha_vs_peft_merged"] <= ATOL, roundtrip["mha_vs_peft_merged"]
    assert roundtrip["after_mha_changed"] == []
