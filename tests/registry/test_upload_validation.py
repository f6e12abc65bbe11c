"""Every bad upload gets its own clear 4xx and leaves no blob, temp file or row behind.

Each case runs against a real server on SQLite and on PostgreSQL; the files
are real bytes on the wire, built with numpy and ``manager.format``.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from manager.format import ExpertMetadata, serialize
from tests.registry.conftest import SHARED_ENV, Reg, error_of, unique_task
from tests.support.factories import fake_backbone_hash

LIMIT = int(SHARED_ENV["CORAL_MAX_UPLOAD_BYTES"])
A = "encoder.layers.0.attn.q_proj"
B = "encoder.layers.0.attn.v_proj"


def _rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def lora(rank: int = 4, n_in: int = 16, n_out: int = 16, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = _rng(seed)
    return (
        rng.standard_normal((rank, n_in)).astype(np.float32),
        rng.standard_normal((n_out, rank)).astype(np.float32),
    )


def file_bytes(tensors: dict[str, np.ndarray], **meta: object) -> bytes:
    header = ExpertMetadata(**meta).to_header() if meta else None  # type: ignore[arg-type]
    return serialize(tensors, header)


def good_tensors(rank: int = 4) -> dict[str, np.ndarray]:
    a1, b1 = lora(rank, seed=1)
    a2, b2 = lora(rank, seed=2)
    return {f"{A}.lora_A": a1, f"{A}.lora_B": b1, f"{B}.lora_A": a2, f"{B}.lora_B": b2}


def meta_for(reg: Reg, **extra: object) -> dict[str, object]:
    return {"task_instruction": unique_task(), "backbone_hash": reg.backbone, "alpha": 8, **extra}


@pytest.fixture
def clean(reg: Reg) -> Iterator[Reg]:
    """Snapshot before the test; after it, assert no blob, temp file or row was left behind."""
    before = reg.snapshot()
    yield reg
    reg.assert_nothing_left(before)


def expect(r: httpx.Response, status: int, code: str, field: str | None = None) -> dict[str, object]:
    assert r.status_code == status, r.text
    body = error_of(r)
    assert body["error"] == code, body
    if field is not None:
        assert body["field"] == field, body
    return body


# --------------------------------------------------------------------------- the file itself
def test_too_short_is_not_safetensors(clean: Reg) -> None:
    body = expect(clean.upload(b"hello", meta_for(clean)), 422, "not_safetensors", "file")
    assert "safetensors" in str(body["detail"])


def test_garbage_header_is_not_safetensors(clean: Reg) -> None:
    data = struct.pack("<Q", 16) + b"this is not json"
    expect(clean.upload(data, meta_for(clean)), 422, "not_safetensors", "file")


def test_header_length_larger_than_file(clean: Reg) -> None:
    data = struct.pack("<Q", 500_000) + b'{"__metadata__": {}}'
    body = expect(clean.upload(data, meta_for(clean)), 422, "header_length_exceeds_file", "file")
    assert "500000" in str(body["detail"])


def test_truncated_file(clean: Reg) -> None:
    data = file_bytes(good_tensors())
    expect(clean.upload(data[:-100], meta_for(clean)), 422, "truncated_file")


def test_overlapping_offsets(clean: Reg) -> None:
    header = {
        f"{A}.lora_A": {"dtype": "F32", "shape": [4, 4], "data_offsets": [0, 64]},
        f"{A}.lora_B": {"dtype": "F32", "shape": [4, 4], "data_offsets": [32, 96]},
    }
    raw = json.dumps(header).encode()
    data = struct.pack("<Q", len(raw)) + raw + bytes(96)
    body = expect(clean.upload(data, meta_for(clean)), 422, "overlapping_tensors")
    assert "overlap" in str(body["detail"])


def test_unpaired_lora(clean: Reg) -> None:
    a, _ = lora()
    body = expect(clean.upload(file_bytes({f"{A}.lora_A": a}), meta_for(clean)), 422, "unpaired_lora", f"{A}.lora_B")
    assert "lora_B" in str(body["detail"])


def test_mixed_ranks(clean: Reg) -> None:
    a1, b1 = lora(rank=4)
    a2, b2 = lora(rank=8)
    tensors = {f"{A}.lora_A": a1, f"{A}.lora_B": b1, f"{B}.lora_A": a2, f"{B}.lora_B": b2}
    body = expect(clean.upload(file_bytes(tensors), meta_for(clean)), 422, "rank_mismatch")
    assert "rank 4" in str(body["detail"]) and "rank 8" in str(body["detail"])


@pytest.mark.parametrize("bad", [np.nan, np.inf], ids=["nan", "inf"])
def test_non_finite_values(clean: Reg, bad: float) -> None:
    tensors = good_tensors()
    tensors[f"{B}.lora_B"][3, 1] = bad
    expect(clean.upload(file_bytes(tensors), meta_for(clean)), 422, "non_finite", f"{B}.lora_B")


def test_stray_tensor_not_in_modules_to_save(clean: Reg) -> None:
    tensors = {**good_tensors(), "action_head.weight": np.ones((2, 2), np.float32)}
    expect(clean.upload(file_bytes(tensors), meta_for(clean)), 422, "invalid_metadata", "modules_to_save")


# --------------------------------------------------------------------------- metadata vs file
def test_metadata_instruction_disagrees_with_header(clean: Reg) -> None:
    data = file_bytes(
        good_tensors(), task_instruction="open the drawer", backbone_hash=clean.backbone, rank=4, alpha=8.0
    )
    meta = {"task_instruction": "close the drawer", "backbone_hash": clean.backbone, "alpha": 8}
    body = expect(clean.upload(data, meta), 422, "invalid_metadata", "task_instruction")
    assert "open the drawer" in str(body["detail"]) and "close the drawer" in str(body["detail"])


def test_metadata_rank_disagrees_with_header(clean: Reg) -> None:
    data = file_bytes(
        good_tensors(), task_instruction="open the drawer", backbone_hash=clean.backbone, rank=4, alpha=8.0
    )
    expect(clean.upload(data, {"rank": 8}), 422, "invalid_metadata", "rank")


def test_metadata_rank_disagrees_with_tensors(clean: Reg) -> None:
    expect(clean.upload(file_bytes(good_tensors(rank=4)), meta_for(clean, rank=8)), 422, "rank_mismatch", "rank")


def test_metadata_targets_disagree_with_tensors(clean: Reg) -> None:
    meta = meta_for(clean, target_modules=["q_proj", "k_proj"])
    body = expect(clean.upload(file_bytes(good_tensors()), meta), 422, "invalid_metadata", "target_modules")
    assert "k_proj" in str(body["detail"])


def test_required_metadata_missing(clean: Reg) -> None:
    meta = {"backbone_hash": clean.backbone, "alpha": 8}
    expect(clean.upload(file_bytes(good_tensors()), meta), 422, "invalid_metadata", "task_instruction")


def test_unknown_metadata_key(clean: Reg) -> None:
    meta = meta_for(clean, instruction="typo for task_instruction")
    expect(clean.upload(file_bytes(good_tensors()), meta), 422, "invalid_metadata", "instruction")


def test_metadata_part_not_json(clean: Reg) -> None:
    files = [
        ("file", ("e.safetensors", file_bytes(good_tensors()), "application/octet-stream")),
        ("metadata", (None, "{not json", "application/json")),
    ]
    expect(
        clean.http.post(clean.api + "/experts", files=files, headers=clean.writer), 422, "invalid_metadata", "metadata"
    )


def test_malformed_backbone_hash(clean: Reg) -> None:
    expect(
        clean.upload(file_bytes(good_tensors()), meta_for(clean, backbone_hash="../../etc")),
        422,
        "invalid_metadata",
        "backbone_hash",
    )


def test_unknown_backbone(clean: Reg) -> None:
    meta = meta_for(clean, backbone_hash=fake_backbone_hash("never-registered"))
    body = expect(clean.upload(file_bytes(good_tensors()), meta), 422, "unknown_backbone", "backbone_hash")
    assert "POST /api/v1/backbones" in str(body["detail"])


# --------------------------------------------------------------------------- size
def test_oversize_file_with_content_length(clean: Reg) -> None:
    path = clean.expert_file(extra_bytes=LIMIT + 200_000)
    body = expect(clean.upload(path, meta_for(clean)), 413, "file_too_large", "file")
    assert "CORAL_MAX_UPLOAD_BYTES" in str(body["detail"])


def test_oversize_file_streamed_without_content_length(clean: Reg) -> None:
    """A chunked body has no Content-Length: the limit is enforced while streaming."""
    data = clean.expert_file(extra_bytes=LIMIT + 200_000).read_bytes()
    boundary = "coraltestboundary"
    head = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="big.safetensors"\r\n'
        "Content-Type: application/octet-stream\r\n\r\n"
    ).encode()

    def body() -> Iterator[bytes]:
        yield head
        for i in range(0, len(data), 65536):
            yield data[i : i + 65536]
        yield f"\r\n--{boundary}--\r\n".encode()

    r = clean.http.post(
        clean.api + "/experts",
        content=body(),
        headers={**clean.writer, "Content-Type": f"multipart/form-data; boundary={boundary}"},
    )
    expect(r, 413, "file_too_large", "file")


def test_oversize_metadata_part(clean: Reg) -> None:
    meta = meta_for(clean, name="x" * 10, tags=["t"] * 10)
    meta["task_instruction"] = "long " * 20_000
    expect(clean.upload(file_bytes(good_tensors()), meta), 413, "payload_too_large", "metadata")


# --------------------------------------------------------------------------- auth
def test_missing_token(clean: Reg) -> None:
    r = clean.upload(file_bytes(good_tensors()), meta_for(clean), headers={})
    expect(r, 401, "unauthorized", "Authorization")
    assert r.headers["www-authenticate"].startswith("Bearer")


def test_not_a_coral_token(clean: Reg) -> None:
    expect(
        clean.upload(file_bytes(good_tensors()), meta_for(clean), headers={"Authorization": "Bearer abc"}),
        401,
        "unauthorized",
    )
    expect(
        clean.upload(file_bytes(good_tensors()), meta_for(clean), headers={"Authorization": "Basic dXNlcjpwYXNz"}),
        401,
        "unauthorized",
    )


def test_unknown_token(clean: Reg) -> None:
    headers = {"Authorization": "Bearer coral_thisTokenWasNeverIssuedByTheRegistry000000"}
    expect(clean.upload(file_bytes(good_tensors()), meta_for(clean), headers=headers), 401, "unauthorized")


def test_read_only_token_cannot_upload(clean: Reg) -> None:
    body = expect(
        clean.upload(file_bytes(good_tensors()), meta_for(clean), headers=clean.reader),
        403,
        "forbidden",
        "Authorization",
    )
    assert "write" in str(body["detail"])


def test_revoked_token(clean: Reg) -> None:
    name = f"soon-revoked-{unique_task()[-10:]}"
    token = clean.post("/tokens", json={"name": name, "scope": "write"}, headers=clean.admin).json()["token"]
    headers = {"Authorization": f"Bearer {token}"}
    assert clean.get("/experts", params={"limit": 1}, headers=headers).status_code == 200
    assert clean.http.delete(f"{clean.api}/tokens/{name}", headers=clean.admin).status_code == 200
    body = expect(clean.upload(file_bytes(good_tensors()), meta_for(clean), headers=headers), 401, "unauthorized")
    assert "revoked" in str(body["detail"])


# --------------------------------------------------------------------------- path-like names
@pytest.mark.parametrize("name", ["../evil", "a/b", "..", ".hidden", "x\\y", "bad\x00name"])
def test_path_like_expert_names(clean: Reg, name: str) -> None:
    expect(clean.upload(file_bytes(good_tensors()), meta_for(clean, name=name)), 422, "invalid_metadata", "name")


def test_path_like_tag(clean: Reg) -> None:
    expect(clean.upload(file_bytes(good_tensors()), meta_for(clean, tags=["../../x"])), 422, "invalid_metadata", "tags")


def test_path_like_name_in_file_header(clean: Reg) -> None:
    data = file_bytes(
        good_tensors(), task_instruction=unique_task(), backbone_hash=clean.backbone, alpha=8.0, name="../../up"
    )
    expect(clean.upload(data, None), 422, "invalid_metadata", "name")


def test_client_file_name_never_reaches_the_filesystem(reg: Reg, tmp_path: Path) -> None:
    """The multipart filename is ignored: the bytes land under their sha256 and nowhere else."""
    record = reg.upload_ok(
        file_bytes(good_tensors(rank=2)), meta_for(reg), filename="../../../../tmp/coral-escape.safetensors"
    )
    assert (reg.blob_root / record["sha256"][:2] / record["sha256"][2:4] / record["sha256"]).is_file()
    assert not Path("/tmp/coral-escape.safetensors").exists()
    assert not (reg.live.data_dir.parent / "coral-escape.safetensors").exists()


# --------------------------------------------------------------------------- malformed requests
def test_not_multipart(clean: Reg) -> None:
    r = clean.http.post(clean.api + "/experts", json=meta_for(clean), headers=clean.writer)
    expect(r, 415, "unsupported_media_type", "Content-Type")


def test_no_file_part(clean: Reg) -> None:
    files = [("metadata", (None, json.dumps(meta_for(clean)), "application/json"))]
    expect(clean.http.post(clean.api + "/experts", files=files, headers=clean.writer), 422, "invalid_request", "file")


def test_unexpected_part(clean: Reg) -> None:
    files = [
        ("file", ("e.safetensors", file_bytes(good_tensors()), "application/octet-stream")),
        ("payload", (None, "x", "text/plain")),
    ]
    expect(
        clean.http.post(clean.api + "/experts", files=files, headers=clean.writer), 422, "invalid_request", "payload"
    )


def test_file_part_twice(clean: Reg) -> None:
    data = file_bytes(good_tensors())
    files = [
        ("file", ("a.safetensors", data, "application/octet-stream")),
        ("file", ("b.safetensors", data, "application/octet-stream")),
    ]
    expect(clean.http.post(clean.api + "/experts", files=files, headers=clean.writer), 422, "invalid_request", "file")


def test_body_cut_before_closing_boundary(clean: Reg) -> None:
    boundary = "cutboundary"
    body = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="e.safetensors"\r\n\r\n'.encode()
        + file_bytes(good_tensors())
    )
    r = clean.http.post(
        clean.api + "/experts",
        content=body,
        headers={**clean.writer, "Content-Type": f"multipart/form-data; boundary={boundary}"},
    )
    expect(r, 400, "invalid_multipart", "multipart")


def test_missing_boundary(clean: Reg) -> None:
    r = clean.http.post(
        clean.api + "/experts", content=b"x", headers={**clean.writer, "Content-Type": "multipart/form-data"}
    )
    expect(r, 400, "invalid_multipart", "Content-Type")


# --------------------------------------------------------------------------- the good path, for contrast
@pytest.mark.parametrize("metadata_first", [False, True], ids=["file-first", "metadata-first"])
def test_valid_upload_either_part_order(reg: Reg, metadata_first: bool) -> None:
    before = reg.snapshot()
    data = file_bytes(good_tensors())
    record = reg.upload_ok(data, meta_for(reg), metadata_first=metadata_first)
    assert record["rank"] == 4 and record["target_modules"] == ["q_proj", "v_proj"]
    after = reg.snapshot()
    assert after.rows == before.rows + 1
    assert after.incoming == before.incoming
    assert record["sha256"] in after.blobs
