"""The expert file format: every structural rule, checked on real bytes.

The same validator runs in the registry (uploads) and on the robot (loads), so
these cases are the contract for both.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from safetensors.numpy import load_file

from manager import errors
from manager.format import (
    DEFAULT_MAX_HEADER_BYTES,
    ExpertMetadata,
    RawTensor,
    check_finite,
    inspect_expert,
    parse_header,
    serialize,
    validate_expert_file,
    write_expert_file,
)
from tests.support.factories import fake_backbone_hash, make_expert_file

HASH = fake_backbone_hash("format-tests")


def _meta(**kw: object) -> ExpertMetadata:
    base: dict[str, object] = {"task_instruction": "open the drawer", "backbone_hash": HASH, "alpha": 8.0}
    base.update(kw)
    return ExpertMetadata(**base)  # type: ignore[arg-type]


def _pair(rank: int = 4, n_in: int = 8, n_out: int = 6, dtype: type = np.float32) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(rank)
    return rng.standard_normal((rank, n_in)).astype(dtype), rng.standard_normal((n_out, rank)).astype(dtype)


def _raw_file(header: dict[str, object], data: bytes, *, declared_len: int | None = None) -> bytes:
    raw = json.dumps(header).encode()
    return struct.pack("<Q", declared_len if declared_len is not None else len(raw)) + raw + data


# ---------------------------------------------------------------------------- round trip
def test_written_file_loads_with_reference_safetensors(tmp_path: Path) -> None:
    a, b = _pair()
    path = write_expert_file(
        tmp_path / "e.safetensors",
        {"enc.q.lora_A": a, "enc.q.lora_B": b, "head.dec.weight": np.ones((2, 2), np.float32)},
        _meta(modules_to_save=("head.dec",), tags=("libero",)),
    )
    loaded = load_file(path)
    np.testing.assert_array_equal(loaded["enc.q.lora_A"], a)
    spec = validate_expert_file(path)
    assert spec.rank == 4
    assert spec.metadata.scale == 2.0  # alpha / r
    assert spec.metadata.target_modules == ("q",)
    assert set(spec.full) == {"head.dec"} and set(spec.full["head.dec"]) == {"weight"}
    assert spec.lora["enc.q"].in_features == 8 and spec.lora["enc.q"].out_features == 6


def test_rslora_scale() -> None:
    assert ExpertMetadata(rank=16, alpha=32, scaling="rslora").scale == pytest.approx(8.0)


def test_declared_metadata_fills_gaps(tmp_path: Path) -> None:
    path = make_expert_file(tmp_path / "e.safetensors", header_metadata=False)
    spec = validate_expert_file(path, {"task_instruction": "x", "backbone_hash": HASH, "alpha": 16})
    assert spec.metadata.alpha == 16 and spec.metadata.task_instruction == "x"


def test_bf16_raw_tensor_round_trip(tmp_path: Path) -> None:
    ones_bf16 = np.full(4, 0x3F80, dtype="<u2").tobytes()  # 1.0 in bfloat16
    tensors = {"m.lora_A": RawTensor("BF16", (2, 2), ones_bf16), "m.lora_B": RawTensor("BF16", (2, 2), ones_bf16)}
    spec = validate_expert_file(write_expert_file(tmp_path / "bf.safetensors", tensors, _meta()))
    assert spec.metadata.dtype == "bfloat16"


# ---------------------------------------------------------------------------- structural rejections
def _valid_bytes() -> bytes:
    a, b = _pair()
    return serialize({"m.lora_A": a, "m.lora_B": b}, _meta().to_header())


CORRUPTIONS = [
    # (id, bytes, expected error)
    ("empty", b"", errors.NotSafetensorsError),
    ("short", b"\x01\x02", errors.NotSafetensorsError),
    ("text-file", b"hello world, this is not a tensor file at all", errors.NotSafetensorsError),
    ("header-len-beyond-file", struct.pack("<Q", 10_000) + b"{}", errors.HeaderLengthError),
    ("header-not-json", struct.pack("<Q", 4) + b"{{{{", errors.NotSafetensorsError),
    ("header-is-list", struct.pack("<Q", 2) + b"[]", errors.NotSafetensorsError),
    ("truncated-data", _valid_bytes()[:-10], errors.TruncatedFileError),
    ("trailing-bytes", _valid_bytes() + b"\0" * 8, errors.TensorSpecError),
]


@pytest.mark.parametrize(("data", "error"), [c[1:] for c in CORRUPTIONS], ids=[c[0] for c in CORRUPTIONS])
def test_corrupt_files_rejected(data: bytes, error: type[Exception]) -> None:
    with pytest.raises(error) as info:
        parse_header(data)
    assert isinstance(info.value, errors.FormatError) and isinstance(info.value, ValueError)
    assert "How to fix" in str(info.value)


def test_header_length_bound() -> None:
    data = struct.pack("<Q", DEFAULT_MAX_HEADER_BYTES + 1) + b" " * (DEFAULT_MAX_HEADER_BYTES + 2)
    with pytest.raises(errors.HeaderTooLargeError):
        parse_header(data)


def test_overlapping_offsets() -> None:
    header = {
        "m.lora_A": {"dtype": "F32", "shape": [2, 2], "data_offsets": [0, 16]},
        "m.lora_B": {"dtype": "F32", "shape": [2, 2], "data_offsets": [8, 24]},
    }
    with pytest.raises(errors.OverlappingTensorsError):
        parse_header(_raw_file(header, b"\0" * 24))


def test_hole_between_tensors() -> None:
    header = {
        "m.lora_A": {"dtype": "F32", "shape": [2, 2], "data_offsets": [0, 16]},
        "m.lora_B": {"dtype": "F32", "shape": [2, 2], "data_offsets": [20, 36]},
    }
    with pytest.raises(errors.TensorSpecError, match="hole"):
        parse_header(_raw_file(header, b"\0" * 36))


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ({"dtype": "F99", "shape": [1], "data_offsets": [0, 4]}, "unknown dtype"),
        ({"dtype": "F32", "shape": [-1], "data_offsets": [0, 4]}, "shape"),
        ({"dtype": "F32", "shape": "1", "data_offsets": [0, 4]}, "shape"),
        ({"dtype": "F32", "shape": [2], "data_offsets": [0, 4]}, "needs 8 bytes"),
        ({"dtype": "F32", "shape": [1], "data_offsets": [4, 0]}, "data_offsets"),
        ({"dtype": "F32", "shape": [1]}, "data_offsets"),
        ("not-an-object", "must be an object"),
    ],
)
def test_bad_tensor_entries(entry: object, message: str) -> None:
    with pytest.raises(errors.TensorSpecError, match=message):
        parse_header(_raw_file({"m.lora_A": entry}, b"\0" * 4))


@pytest.mark.parametrize("name", ["../../etc/passwd", "a..b", "/abs.lora_A", "", "a b.lora_A"])
def test_path_like_tensor_names_rejected(name: str) -> None:
    header = {name: {"dtype": "F32", "shape": [1], "data_offsets": [0, 4]}}
    with pytest.raises(errors.TensorSpecError, match="dotted module path"):
        parse_header(_raw_file(header, b"\0" * 4))


# ---------------------------------------------------------------------------- expert rules
def _inspect(tensors: dict[str, np.ndarray], meta: ExpertMetadata | None = None, declared: dict | None = None):
    return inspect_expert(parse_header(serialize(tensors, (meta or _meta()).to_header())), declared)


def test_unpaired_lora() -> None:
    a, _ = _pair()
    with pytest.raises(errors.UnpairedLoraError, match="no lora_B"):
        _inspect({"m.lora_A": a})


def test_no_lora_at_all() -> None:
    with pytest.raises(errors.UnpairedLoraError, match="no LoRA pair"):
        _inspect({"m.weight": np.ones(2, np.float32)}, _meta(modules_to_save=("m",)))


def test_mixed_ranks() -> None:
    a4, b4 = _pair(4)
    a8, b8 = _pair(8)
    with pytest.raises(errors.RankMismatchError, match="mixes ranks"):
        _inspect({"x.lora_A": a4, "x.lora_B": b4, "y.lora_A": a8, "y.lora_B": b8})


def test_pair_rank_disagrees() -> None:
    a, _ = _pair(4)
    _, b = _pair(8)
    with pytest.raises(errors.RankMismatchError):
        _inspect({"x.lora_A": a, "x.lora_B": b})


def test_lora_must_be_2d() -> None:
    with pytest.raises(errors.TensorSpecError, match="2-D"):
        _inspect({"x.lora_A": np.ones((2, 2, 2), np.float32), "x.lora_B": np.ones((2, 2), np.float32)})


def test_integer_lora_rejected() -> None:
    with pytest.raises(errors.TensorSpecError, match="floats"):
        _inspect({"x.lora_A": np.ones((2, 2), np.int32), "x.lora_B": np.ones((2, 2), np.int32)})


@pytest.mark.parametrize(
    ("declared", "field"),
    [
        ({"rank": 8}, "rank"),
        ({"task_instruction": "close the drawer"}, "task_instruction"),
        ({"backbone_hash": fake_backbone_hash("other")}, "backbone_hash"),
        ({"alpha": 16}, "alpha"),
        ({"target_modules": ["k_proj"]}, "target_modules"),
        ({"dtype": "bfloat16"}, "dtype"),
    ],
)
def test_declared_metadata_must_agree(declared: dict, field: str) -> None:
    a, b = _pair()
    with pytest.raises((errors.MetadataError, errors.RankMismatchError)) as info:
        _inspect({"layer.q_proj.lora_A": a, "layer.q_proj.lora_B": b}, declared=declared)
    assert info.value.field == field


def test_target_without_pair() -> None:
    a, b = _pair()
    with pytest.raises(errors.MetadataError, match="no LoRA pair"):
        _inspect({"l.q_proj.lora_A": a, "l.q_proj.lora_B": b}, declared={"target_modules": ["q_proj", "v_proj"]})


def test_stray_tensor_needs_modules_to_save() -> None:
    a, b = _pair()
    with pytest.raises(errors.MetadataError, match="modules_to_save"):
        _inspect({"m.lora_A": a, "m.lora_B": b, "head.weight": np.ones(3, np.float32)})


def test_modules_to_save_without_tensors() -> None:
    a, b = _pair()
    with pytest.raises(errors.MetadataError, match="holds none"):
        _inspect({"m.lora_A": a, "m.lora_B": b}, _meta(modules_to_save=("head",)))


@pytest.mark.parametrize("missing", ["task_instruction", "backbone_hash", "alpha"])
def test_required_metadata(missing: str) -> None:
    a, b = _pair()
    meta = ExpertMetadata(
        **{k: v for k, v in {"task_instruction": "t", "backbone_hash": HASH, "alpha": 1.0}.items() if k != missing}
    )
    with pytest.raises(errors.MetadataError) as info:
        _inspect({"m.lora_A": a, "m.lora_B": b}, meta)
    assert info.value.field == missing


@pytest.mark.parametrize(
    ("declared", "field"),
    [
        ({"alpha": "nan"}, "alpha"),
        ({"alpha": -1}, "alpha"),
        ({"alpha": "lots"}, "alpha"),
        ({"rank": 2.5}, "rank"),
        ({"rank": 0}, "rank"),
        ({"backbone_hash": "abc"}, "backbone_hash"),
        ({"scaling": "quadratic"}, "scaling"),
        ({"format_version": 99}, "format_version"),
        ({"target_modules": 5}, "target_modules"),
        ({"task_instruction": "x" * 5000}, "task_instruction"),
    ],
)
def test_malformed_metadata(declared: dict, field: str) -> None:
    with pytest.raises(errors.MetadataError) as info:
        ExpertMetadata.from_mapping(declared)
    assert info.value.field == field


# ---------------------------------------------------------------------------- finiteness
@pytest.mark.parametrize(
    ("dtype", "bad"),
    [
        (np.float32, np.nan),
        (np.float32, np.inf),
        (np.float16, -np.inf),
        (np.float64, np.nan),
    ],
)
def test_non_finite_rejected(tmp_path: Path, dtype: type, bad: float) -> None:
    a, b = _pair(dtype=dtype)
    b[3, 1] = bad
    path = tmp_path / "nan.safetensors"
    path.write_bytes(serialize({"m.lora_A": a, "m.lora_B": b}, _meta().to_header()))
    with pytest.raises(errors.NonFiniteError, match=r"m\.lora_B"):
        validate_expert_file(path)


@pytest.mark.parametrize("bits", [0x7FC0, 0x7F80, 0xFF80])  # bf16 NaN, +Inf, -Inf
def test_non_finite_bf16(tmp_path: Path, bits: int) -> None:
    good = np.full(4, 0x3F80, dtype="<u2")
    bad = good.copy()
    bad[2] = bits
    tensors = {
        "m.lora_A": RawTensor("BF16", (2, 2), good.tobytes()),
        "m.lora_B": RawTensor("BF16", (2, 2), bad.tobytes()),
    }
    path = tmp_path / "bf.safetensors"
    path.write_bytes(serialize(tensors, _meta().to_header()))
    with pytest.raises(errors.NonFiniteError):
        validate_expert_file(path)


def test_finite_scan_in_small_chunks_finds_late_nan(tmp_path: Path) -> None:
    a = np.zeros((4, 4096), np.float32)
    a[3, 4095] = np.nan
    b = np.zeros((4, 4), np.float32)
    path = tmp_path / "late.safetensors"
    path.write_bytes(serialize({"m.lora_A": a, "m.lora_B": b}, _meta().to_header()))
    with pytest.raises(errors.NonFiniteError, match="flat index 16383"):
        check_finite(path, parse_header(path), chunk_bytes=1000)


def test_file_too_large(tmp_path: Path) -> None:
    path = make_expert_file(tmp_path / "big.safetensors")
    with pytest.raises(errors.FileTooLargeError) as info:
        validate_expert_file(path, max_bytes=100)
    assert info.value.http_status == 413


def test_atomic_write_leaves_no_temp_on_failure(tmp_path: Path) -> None:
    a, _ = _pair()
    with pytest.raises(errors.UnpairedLoraError):
        write_expert_file(tmp_path / "bad.safetensors", {"m.lora_A": a}, _meta())
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------- fuzzing (property based)
_FORMAT_ERRORS = (errors.FormatError,)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=512))
def test_fuzz_arbitrary_bytes_never_crash(data: bytes) -> None:
    try:
        header = parse_header(data)
        inspect_expert(header, require=())
    except _FORMAT_ERRORS:
        pass


_json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner, max_size=4),
    max_leaves=12,
)


@settings(max_examples=300, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(["m.lora_A", "m.lora_B", "x.weight", "__metadata__", "n.lora_A"]),
        st.fixed_dictionaries(
            {"dtype": st.sampled_from(["F32", "BF16", "I8", "X"]), "shape": _json_values, "data_offsets": _json_values}
        )
        | _json_values,
        max_size=4,
    ),
    st.binary(max_size=64),
)
def test_fuzz_structured_headers_never_crash(header: dict, data: bytes) -> None:
    try:
        raw = json.dumps(header).encode()
    except (ValueError, TypeError):
        return
    try:
        inspect_expert(parse_header(struct.pack("<Q", len(raw)) + raw + data), require=())
    except _FORMAT_ERRORS:
        pass


@settings(max_examples=200, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(
            [
                "task_instruction",
                "backbone_hash",
                "rank",
                "alpha",
                "scaling",
                "target_modules",
                "modules_to_save",
                "dtype",
                "tags",
                "format_version",
                "name",
            ]
        ),
        _json_values,
        max_size=6,
    )
)
def test_fuzz_metadata_never_crash(data: dict) -> None:
    try:
        ExpertMetadata.from_mapping(data)
    except errors.MetadataError:
        pass
