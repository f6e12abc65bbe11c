"""Backbone hash: one digest per set of weights, whatever the layout; any changed byte changes it."""

from __future__ import annotations

import hashlib
import json
import tracemalloc
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file
from torch import nn

from manager.errors import NotSafetensorsError
from manager.hashing import backbone_hash


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def small_model() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(16, 32), nn.LayerNorm(32), nn.Linear(32, 8, bias=False)).to(torch.bfloat16)


def save_sharded(state: dict[str, torch.Tensor], folder: Path, shards: int) -> Path:
    """A Hugging Face style sharded checkpoint: model-0000i-of-0000n.safetensors + index."""
    folder.mkdir(parents=True, exist_ok=True)
    names = sorted(state, reverse=True)  # a save order unlike the hash's
    weight_map = {}
    for i in range(shards):
        part = {n: state[n].contiguous() for n in names[i::shards]}
        fname = f"model-{i + 1:05d}-of-{shards:05d}.safetensors"
        save_file(part, str(folder / fname))
        weight_map.update(dict.fromkeys(part, fname))
    (folder / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))
    return folder


def test_same_hash_for_module_state_dict_file_sharded_dir_and_save_order(tmp_path: Path) -> None:
    model = small_model()
    state = model.state_dict()
    want = backbone_hash(model)
    save_file(state, str(tmp_path / "model.safetensors"))
    reordered = {k: state[k].clone() for k in sorted(state, reverse=True)}
    save_file(reordered, str(tmp_path / "reordered.safetensors"))
    layouts = {
        "state dict": backbone_hash(state),
        "reordered dict": backbone_hash(reordered),
        "file": backbone_hash(tmp_path / "model.safetensors"),
        "folder": backbone_hash(str(tmp_path)),
        "reordered file": backbone_hash(tmp_path / "reordered.safetensors"),
        "sharded folder": backbone_hash(save_sharded(state, tmp_path / "sharded", 3)),
        "index file": backbone_hash(tmp_path / "sharded" / "model.safetensors.index.json"),
        "ddp wrapper": backbone_hash({f"module.{k}": v for k, v in state.items()}),
        "compiled wrapper": backbone_hash({f"_orig_mod.{k}": v for k, v in state.items()}),
    }
    assert layouts == dict.fromkeys(layouts, want)


def test_the_byte_recipe_is_the_documented_one() -> None:
    state = {"b": torch.arange(3, dtype=torch.int32), "a.weight": torch.tensor([[1.5, -2.0]], dtype=torch.float32)}
    h = hashlib.sha256()
    for name in ("a.weight", "b"):
        t = state[name]
        h.update(json.dumps([name, str(t.dtype).removeprefix("torch."), list(t.shape)]).encode())
        h.update(t.numpy().tobytes())
    assert backbone_hash(state) == h.hexdigest()


@pytest.mark.parametrize(
    "change",
    [
        lambda s: s["0.weight"].view(torch.int16).view(-1)[5].add_(1),  # one bit of one weight
        lambda s: s.__setitem__("2.weight", s["2.weight"].to(torch.float32)),  # same values, another dtype
        lambda s: s.__setitem__("2.renamed", s.pop("2.weight")),
        lambda s: s.__setitem__("0.bias", s["0.bias"].reshape(2, 16)),
        lambda s: s.pop("1.bias"),
    ],
    ids=["one-bit", "dtype", "name", "shape", "missing-tensor"],
)
def test_any_change_changes_the_hash(change: Callable[[dict[str, torch.Tensor]], object]) -> None:
    state = {k: v.clone() for k, v in small_model().state_dict().items()}
    before = backbone_hash(state)
    change(state)
    assert backbone_hash(state) != before


def test_one_byte_changed_in_the_file(tmp_path: Path) -> None:
    path = tmp_path / "model.safetensors"
    save_file(small_model().state_dict(), str(path))
    before = backbone_hash(path)
    data = bytearray(path.read_bytes())
    data[-1] ^= 0x01
    path.write_bytes(bytes(data))
    assert backbone_hash(path) != before


def test_peft_wrapping_and_tied_weights_hash_like_the_base(
    tmp_path: Path, minilm_model: Callable[..., nn.Module], minilm_dir: Path
) -> None:
    from peft import LoraConfig, get_peft_model
    from transformers import GPT2Config, GPT2LMHeadModel

    base = minilm_model()
    want = backbone_hash(base)
    assert backbone_hash(minilm_dir) == want  # the packaged file has embeddings.position_ids, a derived buffer
    wrapped = get_peft_model(base, LoraConfig(r=4, target_modules=["query"], modules_to_save=["pooler.dense"]))
    assert backbone_hash(wrapped) == want
    torch.manual_seed(0)
    gpt = GPT2LMHeadModel(GPT2Config(n_layer=1, n_embd=32, n_head=2, vocab_size=50, n_positions=8))
    assert gpt.lm_head.weight is gpt.transformer.wte.weight
    gpt.save_pretrained(tmp_path / "gpt")  # writes the tied tensor once
    assert backbone_hash(tmp_path / "gpt") == backbone_hash(gpt)


def test_files_are_streamed_not_loaded(tmp_path: Path) -> None:
    path = tmp_path / "big.safetensors"
    save_file({"w": torch.zeros(16 << 20, dtype=torch.float32)}, str(path))  # 64 MiB
    tracemalloc.start()
    try:
        backbone_hash(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 20 << 20  # 8 MiB chunks: well under a copy of the file


def test_pickle_checkpoints_and_adapter_folders_are_refused(tmp_path: Path) -> None:
    (tmp_path / "pytorch_model.bin").write_bytes(b"\x80\x04 not to be unpickled")
    with pytest.raises(NotSafetensorsError, match="pickle"):
        backbone_hash(tmp_path / "pytorch_model.bin")
    adapter = tmp_path / "adapter"
    adapter.mkdir()
    (adapter / "adapter_config.json").write_text("{}")
    save_file({"x": torch.zeros(1)}, str(adapter / "adapter_model.safetensors"))
    with pytest.raises(NotSafetensorsError, match="PEFT adapter"):
        backbone_hash(adapter)


def test_cli_prints_the_digest_on_the_last_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    try:
        from registry.cli import main
    except ImportError:
        from manager.tools import main
    model = small_model()
    save_sharded(model.state_dict(), tmp_path / "m", 2)
    assert main(["backbone-hash", str(tmp_path / "m")]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == backbone_hash(model)
