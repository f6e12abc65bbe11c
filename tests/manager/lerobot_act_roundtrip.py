"""A PEFT adapter on a real LeRobot ACT policy, through ``coral import``, merged by ``ExpertManager``.

Runs inside ``.venv-lerobot`` (``bash scripts/setup_lerobot.sh``), started by
``tests/manager/test_lerobot.py``, which makes the assertions on what this prints::

    .venv-lerobot/bin/python tests/manager/lerobot_act_roundtrip.py WORKDIR   # one JSON object, last line
    .venv-lerobot/bin/python tests/manager/lerobot_act_roundtrip.py --versions

The policy is a small ACT (random init, fixed seed, no pretrained backbone weights, nothing
from the hub). The adapter is PEFT LoRA on the feed-forward and projection ``nn.Linear``
layers plus one ``modules_to_save`` module (the 1x1 ``Conv2d`` projecting the ResNet
features), with B set to seeded random values so that it changes the actions. The CORAL
expert comes from the real CLI (``coral import``, as ``python -m manager.tools import``), its
backbone hash from the base checkpoint LeRobot saved. The reference is PEFT's own
``merge_and_unload`` on a copy; the pristine policy is snapshotted before anything is
activated. A second adapter targets ``nn.MultiheadAttention`` (PEFT's
``lora.MultiheadAttention``): activated, it must act like PEFT's merged policy, and the policy
must be bit-identical to the pristine one after ``deactivate``.
"""

from __future__ import annotations

import copy
import importlib.metadata
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch

torch.set_num_threads(1)
SEED = 0
STATE_DIM = ACTION_DIM = 6
IMAGE_SHAPE = (3, 64, 64)
# Every nn.Linear ACT runs at inference, except MultiheadAttention's out_proj: MultiheadAttention reads
# out_proj.weight directly, so PEFT's wrapper there never adds its LoRA term (nor trains it) while
# merge_and_unload does merge it; the unmerged and merged PEFT models would disagree.
TARGETS = (
    r"model\.(encoder|decoder)\.layers\.\d+\.(linear1|linear2)"
    r"|model\.(encoder_robot_state_input_proj|encoder_latent_input_proj|action_head)"
)
SAVED = ["encoder_img_feat_input_proj"]


def _torchvision_ops() -> torch.library.Library | None:
    """Declare torchvision's two import-time op schemas when its compiled ops cannot load here.

    torchvision's Linux wheels on PyPI are built against CUDA torch; next to the CPU torch of
    this venv their ``_C`` extension cannot load, and ``import torchvision`` then fails while
    registering fake kernels for ``torchvision::nms``/``qnms`` (operators that were never
    defined). Declaring those two schemas lets the pure-Python parts ACT uses (ResNet,
    ``FrozenBatchNorm2d``, ``IntermediateLayerGetter``) import; the compiled ops stay
    unavailable. Where ``_C`` loads (a matching torch and torchvision), nothing is declared.
    """
    spec = importlib.util.find_spec("torchvision")
    if spec is None or spec.origin is None:
        return None
    compiled = sorted(Path(spec.origin).parent.glob("_C*.so"))
    try:
        if compiled:
            torch.ops.load_library(str(compiled[0]))
        return None
    except OSError:
        pass
    lib = torch.library.Library("torchvision", "DEF")  # the definitions live as long as this object
    lib.define("nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    lib.define("qnms(Tensor qdets, Tensor scores, float iou_threshold) -> Tensor")
    return lib


_TORCHVISION_LIB = _torchvision_ops()


def versions() -> dict[str, str]:
    """The versions this venv runs, after importing everything ``run`` needs."""
    import lerobot
    import lerobot.policies.act.modeling_act
    import peft
    import torchvision
    import transformers

    import manager.merge
    import manager.peft  # noqa: F401

    return {
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "torchvision": torchvision.__version__,
        "lerobot": lerobot.__version__,
        "peft": peft.__version__,
        "transformers": transformers.__version__,
        "coral-registry": importlib.metadata.version("coral-registry"),
    }


def make_policy() -> Any:
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    config = ACTConfig(
        input_features={
            "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
            "observation.images.top": PolicyFeature(FeatureType.VISUAL, IMAGE_SHAPE),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        pretrained_backbone_weights=None,  # random ResNet-18: no torchvision download
        dim_model=64,
        n_heads=4,
        dim_feedforward=128,
        n_encoder_layers=2,
        n_decoder_layers=1,
        n_vae_encoder_layers=1,
        latent_dim=8,
        chunk_size=10,
        n_action_steps=10,
        device="cpu",
    )
    torch.manual_seed(SEED)
    return ACTPolicy(config).eval()


def make_batch() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(SEED + 1)
    return {
        "observation.state": torch.randn(1, STATE_DIM, generator=g),
        "observation.images.top": torch.rand(1, *IMAGE_SHAPE, generator=g),
    }


def actions(policy: Any, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """(the whole predicted chunk, the first ``select_action`` after a reset)."""
    chunk = policy.predict_action_chunk(batch)
    policy.reset()
    return chunk, policy.select_action(batch)


def make_adapter(policy: Any, out: Path, *, target_modules: Any, modules_to_save: list[str] | None, seed: int) -> Any:
    """A PEFT LoRA adapter on a copy of ``policy``, B (and the saved modules) seeded random; saved to ``out``."""
    from peft import LoraConfig, get_peft_model

    torch.manual_seed(seed)  # LoRA A's init
    peft_model = get_peft_model(
        copy.deepcopy(policy),
        LoraConfig(r=4, lora_alpha=8, lora_dropout=0.0, target_modules=target_modules, modules_to_save=modules_to_save),
    )
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for name, param in peft_model.named_parameters():
            if ".lora_B." in name:
                param.copy_(torch.randn(param.shape, generator=g) * 0.05)
            elif ".modules_to_save." in name:
                param.add_(torch.randn(param.shape, generator=g) * 0.05)
    peft_model.save_pretrained(str(out))
    return peft_model


def merged_as_peft_means_it(peft_model: Any, pristine: dict[str, torch.Tensor]) -> tuple[Any, bool]:
    """PEFT's ``merge_and_unload`` of a copy, with each MultiheadAttention's out_proj at W + s·B·A.

    PEFT 0.18.1's ``lora.MultiheadAttention.merge`` adds the out_proj delta itself and then calls
    ``out_proj.merge()``, which adds it again (its unmerged forward merges the same way, so both
    show W + 2·s·B·A; PEFT 0.22 adds it once). The reference is the adapter's own arithmetic, with
    PEFT's own ``get_delta_weight``: where PEFT doubled it, one delta is taken off. Returns the model
    and whether PEFT had doubled it.
    """
    from peft.tuners.lora.layer import MultiheadAttention as LoraMHA

    deltas = {
        name.removeprefix("base_model.model."): m.base_layer.out_proj.get_delta_weight("default").detach().clone()
        for name, m in peft_model.named_modules()
        if isinstance(m, LoraMHA)
    }
    merged = copy.deepcopy(peft_model).merge_and_unload().eval()
    doubled = False
    with torch.no_grad():
        for path, delta in deltas.items():
            weight = merged.get_submodule(path).out_proj.weight
            applied = weight - pristine[f"{path}.out_proj.weight"]
            if torch.allclose(applied, 2 * delta, atol=1e-6):
                weight -= delta
                doubled = True
            else:
                assert torch.allclose(applied, delta, atol=1e-6), f"PEFT merged {path}.out_proj neither once nor twice"
    return merged, doubled


def coral_import(adapter: Path, out: Path, instruction: str, backbone: Path) -> str:
    """The real ``coral import ADAPTER --out FILE --instruction TEXT``, as ``python -m manager.tools``.

    That entry point is ``coral import`` without the registry's CLI around it, which needs
    pydantic; this venv holds only the robot side.
    """
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "manager.tools",
            "import",
            str(adapter),
            "--out",
            str(out),
            "--instruction",
            instruction,
            "--backbone",
            str(backbone),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    if done.returncode != 0:
        raise RuntimeError(f"coral import failed ({done.returncode}): {done.stderr.strip()}")
    return done.stdout.strip()


def snapshot(policy: Any) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in policy.state_dict().items()}


def differing(policy: Any, pristine: dict[str, torch.Tensor]) -> list[str]:
    """Names of the state-dict tensors that are not bit-identical to ``pristine`` (or are missing/extra)."""

    def bits(t: torch.Tensor) -> torch.Tensor:  # compare the bytes: 0.0 vs -0.0 and NaN payloads count
        return t.detach().contiguous().view(torch.uint8) if t.is_floating_point() else t.detach()

    now = policy.state_dict()
    bad = sorted(set(now) ^ set(pristine))
    for name, tensor in now.items():
        ref = pristine.get(name)
        if ref is not None and not (
            tensor.dtype == ref.dtype and tensor.shape == ref.shape and torch.equal(bits(tensor), bits(ref))
        ):
            bad.append(name)
    return bad


def run(work: Path) -> dict[str, Any]:
    from manager import ExpertManager, backbone_hash
    from manager.errors import CoralError

    policy = make_policy()
    batch = make_batch()
    pristine = snapshot(policy)
    # The base checkpoint as LeRobot writes it (config.json + model.safetensors): `coral import --backbone`
    # hashes that folder, the manager hashes the policy in memory, and activate compares the two.
    policy.save_pretrained(work / "base")
    policy_hash = backbone_hash(policy)
    base_chunk, base_action = actions(policy, batch)

    peft_model = make_adapter(policy, work / "adapter", target_modules=TARGETS, modules_to_save=SAVED, seed=SEED + 10)
    merged = copy.deepcopy(peft_model).merge_and_unload().eval()
    ref_chunk, ref_action = actions(merged, batch)
    peft_chunk = peft_model.base_model.model.predict_action_chunk(batch)  # PEFT unmerged: LoRA added in forward
    cli = coral_import(work / "adapter", work / "expert.safetensors", "pick up the cube", work / "base")

    manager = ExpertManager(policy, backbone_hash=policy_hash)
    report = manager.activate(work / "expert.safetensors")
    with manager.inference():
        act_chunk, act_action = actions(policy, batch)
    expert = manager.active
    expert_hash = expert.metadata.backbone_hash if expert else None
    manager.deactivate()
    with manager.inference():
        after_chunk, after_action = actions(policy, batch)
    changed_after = differing(policy, pristine)

    # An adapter on the attention modules themselves (PEFT's lora.MultiheadAttention: the packed q/k/v
    # in_proj_weight and out_proj): merged like PEFT merges it, restored bit-exactly after.
    mha_model = make_adapter(
        policy,
        work / "mha_adapter",
        target_modules=["self_attn", "multihead_attn"],
        modules_to_save=None,
        seed=SEED + 20,
    )
    mha_merged, peft_doubles = merged_as_peft_means_it(mha_model, pristine)
    mha_ref_chunk, _ = actions(mha_merged, batch)
    coral_import(work / "mha_adapter", work / "mha.safetensors", "stack the cubes", work / "base")
    try:
        manager.activate(work / "mha.safetensors")
        mha_error = None
        with manager.inference():
            mha_chunk, _ = actions(policy, batch)
        mha_gap: float | None = float((mha_chunk - mha_ref_chunk).abs().max())
        mha_effect: float | None = float((mha_ref_chunk - base_chunk).abs().max())
        manager.deactivate()
    except CoralError as exc:
        mha_error, mha_gap, mha_effect = {"class": type(exc).__name__, "message": str(exc)}, None, None
    changed_after_mha = differing(policy, pristine)

    def gap(a: torch.Tensor, b: torch.Tensor) -> float:
        return float((a - b).abs().max())

    return {
        "versions": versions(),
        "cli": cli,
        "targets": sorted(expert.lora) if expert else [],
        "saved_modules": sorted(expert.full) if expert else [],
        "report": repr(report),
        "backbone_hash": policy_hash,
        "expert_backbone_hash": expert_hash,
        "policy_class": f"{type(policy).__module__}.{type(policy).__name__}",
        "action_shape": list(act_action.shape),
        "chunk_shape": list(act_chunk.shape),
        # the adapter's effect: how far the merged policy's actions are from the base policy's
        "effect": gap(ref_chunk, base_chunk),
        "peft_unmerged_vs_merged": gap(peft_chunk, ref_chunk),
        "chunk_vs_peft_merged": gap(act_chunk, ref_chunk),
        "action_vs_peft_merged": gap(act_action, ref_action),
        "after_deactivate_changed": changed_after,
        "after_deactivate_chunk_equal": bool(torch.equal(after_chunk, base_chunk)),
        "after_deactivate_action_equal": bool(torch.equal(after_action, base_action)),
        "state_tensors": len(pristine),
        "mha_error": mha_error,
        "peft_doubles_mha_out_proj": peft_doubles,
        "mha_effect": mha_effect,
        "mha_vs_peft_merged": mha_gap,
        "after_mha_changed": changed_after_mha,
    }


if __name__ == "__main__":
    if sys.argv[1:] == ["--versions"]:
        print(" ".join(f"{k} {v}" for k, v in versions().items()))
    elif len(sys.argv) == 2:
        print(json.dumps(run(Path(sys.argv[1]))))
    else:
        sys.exit(f"usage: {sys.argv[0]} WORKDIR | --versions")
