"""Expert objects and files: save/load round trips, reproducible bytes, refusals before anything is written."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
import torch

from manager.errors import MetadataError, NonFiniteError, RankMismatchError, TensorSpecError, TruncatedFileError
from manager.expert import Expert, save_expert
from manager.format import LORA_A_SUFFIX, ExpertMetadata, parse_header, validate_expert_file
from manager.loading import load_expert
from tests.support.factories import fake_backbone_hash, make_expert_file


def expert(dtype: torch.dtype = torch.bfloat16, *, saved: bool = True, seed: int = 0) -> Expert:
    gen = torch.Generator().manual_seed(seed)
    lora = {
        "encoder.layers.0.attn.q_proj": (
            torch.randn(4, 32, generator=gen).to(dtype),
            torch.randn(48, 4, generator=gen).to(dtype),
        ),
        "action_head.attn.o_proj": (
            torch.randn(4, 16, generator=gen).to(dtype),
            torch.randn(16, 4, generator=gen).to(dtype),
        ),
    }
    full = (
        {"action_head.decoder": {"0.weight": torch.randn(7, 16, generator=gen), "0.bias": torch.zeros(7)}}
        if saved
        else {}
    )
    meta = ExpertMetadata(
        task_instruction="put the bowl on the plate",
        backbone_hash=fake_backbone_hash(),
        alpha=32.0,
        scaling="rslora",
        name="bowl-r4",
        tags=("libero_10",),
    )
    return Expert(metadata=meta, lora=lora, full=full)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16])
def test_save_load_round_trip(tmp_path: Path, dtype: torch.dtype) -> None:
    e = expert(dtype)
    path = save_expert(e, tmp_path / "e.safetensors")
    back = load_expert(path, compute_sha256=True)
    assert back.sha256 == hashlib.sha256(path.read_bytes()).hexdigest() and back.source == path.resolve()
    assert back.metadata == e.metadata  # resolved: rank, dtype, targets, modules_to_save filled in
    m = back.metadata
    assert (m.rank, m.dtype, m.scaling, m.modules_to_save, m.target_modules) == (
        4,
        str(dtype).removeprefix("torch."),
        "rslora",
        ("action_head.decoder",),
        ("o_proj", "q_proj"),
    )
    assert back.scale == pytest.approx(32 / 2)
    for module, (a, b) in e.lora.items():
        assert torch.equal(back.lora[module][0], a) and torch.equal(back.lora[module][1], b)
    assert all(torch.equal(back.full["action_head.decoder"][k], v) for k, v in e.full["action_head.decoder"].items())
    assert back.nbytes == e.nbytes == sum(t.numel() * t.element_size() for t in e.tensors().values())
    assert f"encoder.layers.0.attn.q_proj{LORA_A_SUFFIX}" in parse_header(path).tensors


def test_bytes_are_reproducible(tmp_path: Path) -> None:
    one = save_expert(expert(seed=3), tmp_path / "one.safetensors").read_bytes()
    two = save_expert(expert(seed=3), tmp_path / "two.safetensors").read_bytes()
    assert one == two  # one expert, one sha256 (content addressing in the registry and cache)


def test_factory_files_load(tmp_path: Path) -> None:
    path = make_expert_file(tmp_path / "f.safetensors", rank=4, alpha=8.0, modules_to_save=("head",))
    e = load_expert(path)
    assert e.rank == 4 and e.scale == 2.0 and set(e.full) == {"head"}


@pytest.mark.parametrize(
    ("build", "error"),
    [
        (lambda: Expert(ExpertMetadata(alpha=1.0), {"m": (torch.randn(4, 8), torch.randn(8, 3))}), RankMismatchError),
        (
            lambda: Expert(ExpertMetadata(alpha=1.0, rank=8), {"m": (torch.randn(4, 8), torch.randn(8, 4))}),
            RankMismatchError,
        ),
        (
            lambda: Expert(ExpertMetadata(alpha=1.0), {"m": (torch.randn(4, 8), torch.randn(8, 4).half())}),
            TensorSpecError,
        ),
        (lambda: Expert(ExpertMetadata(alpha=1.0), {"m": (torch.randn(4), torch.randn(8, 4))}), TensorSpecError),
        (lambda: Expert(ExpertMetadata(alpha=1.0), {}), TensorSpecError),
        (
            lambda: Expert(ExpertMetadata(alpha=1.0, dtype="float16"), {"m": (torch.randn(4, 8), torch.randn(8, 4))}),
            MetadataError,
        ),
    ],
    ids=["ranks-disagree", "rank-vs-metadata", "mixed-dtypes", "not-2d", "no-pair", "dtype-vs-metadata"],
)
def test_inconsistent_experts_are_refused_at_construction(build: object, error: type[Exception]) -> None:
    with pytest.raises(error):
        build()  # type: ignore[operator]


def test_invalid_expert_is_not_written(tmp_path: Path) -> None:
    e = expert()
    e.lora["bad name with spaces"] = e.lora["action_head.attn.o_proj"]
    target = tmp_path / "bad.safetensors"
    target.write_bytes(b"the previous file")
    with pytest.raises(TensorSpecError, match="dotted module path"):
        save_expert(e, target)
    assert target.read_bytes() == b"the previous file"  # not clobbered
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.safetensors"]  # no temp file left


def test_load_refuses_corrupt_files(tmp_path: Path) -> None:
    path = save_expert(expert(torch.float32, saved=False), tmp_path / "e.safetensors")
    data = path.read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(data[:-4])
    with pytest.raises(TruncatedFileError):
        load_expert(tmp_path / "cut.safetensors")
    header_len = int.from_bytes(data[:8], "little")
    poisoned = bytearray(data)
    poisoned[8 + header_len : 8 + header_len + 4] = torch.tensor([float("nan")]).numpy().tobytes()
    (tmp_path / "nan.safetensors").write_bytes(bytes(poisoned))
    with pytest.raises(NonFiniteError):
        load_expert(tmp_path / "nan.safetensors")
    assert validate_expert_file(path).metadata.task_instruction == "put the bowl on the plate"
