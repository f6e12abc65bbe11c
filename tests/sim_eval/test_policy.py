"""The VLA-shaped policy: shapes, addressable LoRA targets, checkpoints, training reduces the loss."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from manager.errors import ConfigError, FormatError, TargetNotFoundError
from manager.format import LORA_A_SUFFIX, LORA_B_SUFFIX, validate_expert_file
from sim_eval.demonstrations import DemoSet, record_demos
from sim_eval.lora import inject_lora, write_lora_expert
from sim_eval.policy import LORA_TARGETS, CoralPolicy, build_policy, load_policy, save_policy
from sim_eval.suites import get_suite
from sim_eval.train import (
    behavior_clone,
    train_base,
    train_expert,
    train_independent,
    train_joint,
    train_sequential,
    validation_loss,
)

torch.set_num_threads(1)
INSTRUCTIONS = [t.instruction for t in get_suite("coral-tabletop").tasks()]
TINY = {"d_model": 32, "n_heads": 2, "encoder_layers": 1, "head_layers": 1}


@pytest.fixture(scope="module")
def demos() -> DemoSet:
    return record_demos(tasks=["push-red-left", "push-blue-right"], episodes_per_task=3)


def test_forward_shapes_and_action_range() -> None:
    model = build_policy(INSTRUCTIONS)
    ids, pad = model.tokenizer.encode(INSTRUCTIONS[:3])
    out = model(ids, pad, torch.randn(3, model.cfg.state_dim))
    assert out.shape == (3, model.cfg.chunk, model.cfg.action_dim)
    acts = model.act(INSTRUCTIONS[:2], np.random.default_rng(0).normal(size=(2, model.cfg.state_dim)) * 5)
    assert acts.shape == (2, model.cfg.chunk, 2) and np.all(np.abs(acts) <= 1.0)
    with pytest.raises(ValueError, match="states must be"):
        model.act(INSTRUCTIONS[:1], np.zeros((1, 3)))


def test_lora_targets_are_addressable_in_both_parts() -> None:
    model = build_policy(INSTRUCTIONS)
    modules = dict(model.named_modules())
    for part in ("encoder", "action_head"):
        for proj in LORA_TARGETS:
            assert isinstance(modules[f"{part}.layers.0.attn.{proj}"], nn.Linear)
    paths = model.lora_target_paths()
    assert len(paths) == 4 * (model.cfg.encoder_layers + model.cfg.head_layers)
    assert {p.split(".")[0] for p in paths} == {"encoder", "action_head"}


def test_tokenizer_is_word_level_and_tolerant() -> None:
    model = build_policy(INSTRUCTIONS)
    ids, pad = model.tokenizer.encode(["Push the RED block to the left zone!", "push the purple block"])
    assert not ((ids[0] == 1) & ~pad[0]).any()  # every word known (1 is <unk>)
    assert ids[1, 2].item() == 1  # 'purple' is unknown, not a crash
    assert pad[1, 4:].all()
    with pytest.raises(ConfigError, match="at least one word"):
        model.tokenizer.encode(["  ?! "])


def test_checkpoint_round_trip(tmp_path: Path) -> None:
    model = build_policy(INSTRUCTIONS, **TINY)
    path = save_policy(model, tmp_path / "base.safetensors")
    again = load_policy(path)
    state = np.random.default_rng(1).normal(size=(4, model.cfg.state_dim)) * 0.1
    np.testing.assert_array_equal(model.act(INSTRUCTIONS[:4], state), again.act(INSTRUCTIONS[:4], state))
    (tmp_path / "junk.safetensors").write_bytes(b"not a checkpoint")
    with pytest.raises(FormatError):
        load_policy(tmp_path / "junk.safetensors")
    with pytest.raises(ConfigError, match="no policy checkpoint"):
        load_policy(tmp_path / "missing.safetensors")


def test_tiny_training_run_reduces_the_loss(demos: DemoSet) -> None:
    _, result = train_base(demos, steps=80, batch_size=16, lr=3e-3, **TINY)  # type: ignore[arg-type]
    assert result.steps == 80 and all(np.isfinite(result.losses))
    assert result.last_loss < 0.7 * result.first_loss, (result.first_loss, result.last_loss)


def test_lora_training_touches_only_lora_and_writes_a_valid_expert(demos: DemoSet, tmp_path: Path) -> None:
    base = build_policy(demos.instructions, **TINY)
    before = copy.deepcopy(base.state_dict())
    ex = train_expert(base, demos, "push-red-left", steps=40, batch_size=16, rank=4, alpha=8)
    for k, v in base.state_dict().items():  # the base passed in is never modified
        assert torch.equal(v, before[k]), k
    assert ex.result.last_loss < ex.result.first_loss
    paths = {n[: -len(LORA_A_SUFFIX)] for n in ex.tensors if n.endswith(LORA_A_SUFFIX)}
    assert paths == set(base.lora_target_paths())
    assert any(np.abs(ex.tensors[p + LORA_B_SUFFIX]).max() > 0 for p in paths)  # B left zero-init: nothing learned
    out = write_lora_expert(
        tmp_path / "e.safetensors",
        ex.tensors,
        task_instruction=ex.instruction,
        backbone_hash="a" * 64,
        rank=ex.rank,
        alpha=ex.alpha,
        targets=ex.targets,
    )
    spec = validate_expert_file(out)
    assert spec.metadata.rank == 4 and spec.metadata.alpha == 8 and spec.metadata.backbone_hash == "a" * 64
    assert spec.metadata.task_instruction == "push the red block to the left zone"
    assert {m.split(".")[0] for m in spec.lora} == {"encoder", "action_head"}


def test_lora_rejects_targets_that_match_nothing() -> None:
    with pytest.raises(TargetNotFoundError):
        inject_lora(build_policy(INSTRUCTIONS, **TINY), ["nonexistent_proj"])


def test_behavior_clone_rejects_empty_data(demos: DemoSet) -> None:
    model = build_policy(demos.instructions, **TINY)
    with pytest.raises(ConfigError, match="no demonstrations"):
        behavior_clone(model, demos.subset([]), list(model.parameters()), steps=1, lr=1e-3)


def test_demos_round_trip_and_labels(demos: DemoSet, tmp_path: Path) -> None:
    path = demos.save(tmp_path / "d.npz")
    again = DemoSet.load(path)
    np.testing.assert_array_equal(again.states, demos.states)
    assert again.task_names == demos.task_names and again.chunk == demos.chunk
    assert set(again.task_ids.tolist()) == {
        demos.task_names.index("push-red-left"),
        demos.task_names.index("push-blue-right"),
    }
    assert np.abs(demos.actions).max() <= 1.0
    # Chunk labels are shifted copies of the per-step actions within an episode.
    first = demos.episode_ids == demos.episode_ids[0]
    acts = demos.actions[first]
    np.testing.assert_array_equal(acts[1:, 0], acts[:-1, 1])


def test_merged_expert_equals_the_lora_model_and_restores_exactly(demos: DemoSet, tmp_path: Path) -> None:
    """What training optimised (base + LoRA branch) is what the evaluation runs (merged weights)."""
    from sim_eval.compat import backbone_hash, expert_manager

    base = build_policy(demos.instructions, **TINY)
    h = backbone_hash(base)
    ex = train_expert(base, demos, "push-blue-right", steps=30, batch_size=16)
    path = write_lora_expert(
        tmp_path / "e.safetensors",
        ex.tensors,
        task_instruction=ex.instruction,
        backbone_hash=h,
        rank=ex.rank,
        alpha=ex.alpha,
        targets=ex.targets,
    )
    wrapped = copy.deepcopy(base)
    for name, layer in inject_lora(wrapped, ex.targets, rank=ex.rank, alpha=ex.alpha).items():
        layer.lora_A.data = torch.from_numpy(ex.tensors[name + LORA_A_SUFFIX])
        layer.lora_B.data = torch.from_numpy(ex.tensors[name + LORA_B_SUFFIX])
    merged = copy.deepcopy(base)
    pristine = copy.deepcopy(merged.state_dict())
    manager = expert_manager(merged, h)
    manager.activate(path)
    state = np.random.default_rng(2).normal(size=(5, base.cfg.state_dim)) * 0.1
    instr = [ex.instruction] * 5
    np.testing.assert_allclose(merged.act(instr, state), wrapped.act(instr, state), atol=1e-5)
    assert not np.allclose(merged.act(instr, state), base.act(instr, state), atol=1e-4)
    manager.deactivate()
    for k, v in merged.state_dict().items():
        assert torch.equal(v, pristine[k]), k


def test_validation_split_holds_out_whole_episodes_of_every_task(demos: DemoSet) -> None:
    train, val = demos.split_validation(0.34, seed=3)
    assert len(train) + len(val) == len(demos)
    assert not set(train.episode_ids.tolist()) & set(val.episode_ids.tolist())
    for task in ("push-red-left", "push-blue-right"):
        tid = demos.task_names.index(task)
        assert len(set(val.episode_ids[val.task_ids == tid].tolist())) == 1  # 3 episodes: one held out
        assert len(set(train.episode_ids[train.task_ids == tid].tolist())) == 2
    again, _ = demos.split_validation(0.34, seed=3)
    np.testing.assert_array_equal(again.episode_ids, train.episode_ids)
    with pytest.raises(ConfigError, match="validation fraction"):
        demos.split_validation(1.0)
    with pytest.raises(ConfigError, match="too few to hold one out"):
        demos.where(demos.episode_ids == demos.episode_ids[0]).split_validation(0.5)


def _already_perfect(model: CoralPolicy, val: DemoSet) -> DemoSet:
    """Validation episodes labelled with ``model``'s own chunks: at step 0 the loss is 0, any update is worse."""
    labelled = val.where(np.ones(len(val), dtype=bool))
    ids, pad = model.tokenizer.encode(labelled.sample_instructions())
    with torch.no_grad():
        labelled.actions = model(ids, pad, torch.from_numpy(labelled.states)).numpy()
    return labelled


def test_an_expert_that_only_gets_worse_is_the_base(demos: DemoSet) -> None:
    """Validation keeps the best checkpoint, the untouched base (B = 0) included."""
    base = build_policy(demos.instructions, **TINY)
    train, val = demos.split_validation(0.34, seed=0)
    ruined = train_expert(
        base, train, "push-red-left", steps=20, lr=3e-3, batch_size=16, rank=4, alpha=8, val=_already_perfect(base, val)
    )
    assert ruined.result.best_step == 0
    assert ruined.result.val_losses[0][0] == 0 and len(ruined.result.val_losses) == 6
    assert all(not np.any(v) for k, v in ruined.tensors.items() if k.endswith(LORA_B_SUFFIX))
    good = train_expert(base, train, "push-red-left", steps=20, lr=3e-3, batch_size=16, rank=4, alpha=8, val=val)
    assert good.result.best_step > 0
    assert good.result.best_val_loss is not None and good.result.best_val_loss < good.result.val_losses[0][1]


def test_full_fine_tuning_keeps_its_best_checkpoint(demos: DemoSet) -> None:
    base = build_policy(demos.instructions, **TINY)
    train, val = demos.split_validation(0.34, seed=0)
    start = validation_loss(base, val)
    model, res = train_joint(base, train, steps=30, lr=3e-3, batch_size=16, val=val)
    assert res.val_losses[0][1] == pytest.approx(start)
    assert validation_loss(model, val) == pytest.approx(res.best_val_loss)
    ruined, res = train_independent(
        base, train, "push-blue-right", steps=10, lr=3e-3, batch_size=16, val=_already_perfect(base, val)
    )
    assert res.best_step == 0
    for k, v in ruined.state_dict().items():
        assert torch.equal(v, base.state_dict()[k]), k
    _, stages = train_sequential(
        base, train, ["push-red-left", "push-blue-right"], steps_per_task=10, lr=3e-3, batch_size=16, val=val
    )
    assert [len(r.val_losses) for r in stages] == [6, 6]
