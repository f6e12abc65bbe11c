"""``coral fsck [--repair]`` on real files: a flipped byte, a truncated blob, a missing blob, an orphan."""

from __future__ import annotations

import json
import os
from pathlib import Path

import httpx

from tests.reliability.conftest import Seeded, expert_files, sha256_bytes


def _blob(root: Path, sha: str) -> Path:
    return root / sha[:2] / sha[2:4] / sha


def _writable(path: Path) -> None:
    os.chmod(path, 0o644)  # blobs are stored read-only; the "disk" that corrupts them is not


def test_fsck_finds_and_quarantines_corruption(seeded: Seeded, tmp_path: Path) -> None:
    live = seeded.live
    files = expert_files(tmp_path / "files", 5, backbone=seeded.backbone)
    records = []
    for path, instruction in files:
        r = seeded.upload(path, instruction=instruction)
        assert r.status_code == 201, r.text
        records.append(r.json())
    root = live.data_dir / "blobs"

    clean = live.cli("fsck")
    assert "5 blob(s) verified" in clean.stdout and "0 bad" in clean.stdout, clean.stdout

    flipped, truncated, missing, healthy, _ = records
    p = _blob(root, flipped["sha256"])
    _writable(p)
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit, same size: only a full hash finds it
    p.write_bytes(bytes(data))
    p = _blob(root, truncated["sha256"])
    _writable(p)
    os.truncate(p, p.stat().st_size - 7)
    _blob(root, missing["sha256"]).unlink()
    orphan = b"bytes no row points to"
    orphan_sha = sha256_bytes(orphan)
    _blob(root, orphan_sha).parent.mkdir(parents=True, exist_ok=True)
    _blob(root, orphan_sha).write_bytes(orphan)

    res = live.cli("fsck", check=False)
    assert res.returncode == 1, res.stdout + res.stderr
    out = res.stdout
    assert f"BAD      {flipped['sha256']} (hash:" in out
    assert f"BAD      {truncated['sha256']} (size:" in out
    assert f"BAD      {missing['sha256']} (missing:" in out
    assert f"ORPHAN   {orphan_sha}" in out
    assert healthy["sha256"] not in out
    assert "3 bad" in out and "1 orphan(s)" in out
    # A check alone changes nothing.
    assert not (live.data_dir / "quarantine").exists()
    assert _blob(root, flipped["sha256"]).exists()

    # The corrupt file is still served before the repair (fsck is what finds it).
    before = httpx.get(f"{live.api}/experts/{flipped['id']}/file", timeout=30)
    assert before.status_code == 200 and sha256_bytes(before.content) != flipped["sha256"]

    rep = live.cli("fsck", "--repair", check=False)
    assert rep.returncode == 0, rep.stdout + rep.stderr
    qdir = live.data_dir / "quarantine"
    kept = sorted(p.name for p in qdir.iterdir())
    # The bad bytes are moved, never deleted; every bad blob has a note naming its experts.
    for rec in (flipped, truncated):
        moved = [n for n in kept if n.startswith(rec["sha256"]) and not n.endswith(".json")]
        assert len(moved) == 1, kept
        assert not _blob(root, rec["sha256"]).exists()
    notes = {json.loads(p.read_text())["sha256"]: json.loads(p.read_text()) for p in qdir.glob("*.json")}
    assert set(notes) == {flipped["sha256"], truncated["sha256"], missing["sha256"]}
    assert notes[flipped["sha256"]]["problem"] == "hash" and notes[flipped["sha256"]]["expert_ids"] == [flipped["id"]]
    flipped_copy = next(qdir / n for n in kept if n.startswith(flipped["sha256"]) and not n.endswith(".json"))
    assert flipped_copy.read_bytes() == bytes(data)
    # The orphan is gc's job: still there.
    assert _blob(root, orphan_sha).exists()

    # Affected experts are yanked (not listed) and their files are never served: 410, not the bad bytes.
    listed = {e["id"] for e in httpx.get(f"{live.api}/experts", params={"limit": 100}, timeout=30).json()["data"]}
    assert listed == {healthy["id"], records[4]["id"]}
    for rec in (flipped, truncated, missing):
        got = httpx.get(f"{live.api}/experts/{rec['id']}", timeout=30).json()
        assert got["yanked"] is True
        dl = httpx.get(f"{live.api}/experts/{rec['id']}/file", timeout=30)
        assert dl.status_code == 410 and dl.json()["error"] == "blob_missing", dl.text
    ok = httpx.get(f"{live.api}/experts/{healthy['id']}/file", timeout=30)
    assert ok.status_code == 200 and sha256_bytes(ok.content) == healthy["sha256"]

    # Repaired: the next check passes (quarantined rows are accounted for), gc removes the orphan.
    again = live.cli("fsck", check=False)
    assert again.returncode == 0, again.stdout
    assert "0 bad, 3 quarantined earlier" in again.stdout
    live.cli("gc", "--grace-seconds", "0")
    assert not _blob(root, orphan_sha).exists()
    assert live.cli("fsck").stdout.count("ORPHAN") == 0

    # The same good bytes uploaded again put the file back under the existing (still yanked) record.
    path, instruction = files[0]
    r = seeded.upload(path, instruction=instruction)
    assert r.status_code == 200 and r.json()["id"] == flipped["id"] and r.json()["yanked"] is True
    dl = httpx.get(f"{live.api}/experts/{flipped['id']}/file", timeout=30)
    assert dl.status_code == 200 and sha256_bytes(dl.content) == flipped["sha256"] == sha256_bytes(path.read_bytes())
    assert live.cli("fsck").returncode == 0
