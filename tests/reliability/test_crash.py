"""Crash safety: SIGKILL a real ``coral serve`` during many concurrent uploads, several rounds.

What is checked at the end, on the data the killed servers left behind:

* every upload the server acknowledged (201 or 200 received by the client) is
  listed, and its downloaded bytes hash to its sha256 (and to the file sent);
* ``coral fsck`` exits 0: no row points to a missing or damaged blob;
* ``coral gc`` with ``CORAL_GC_GRACE_SECONDS=0`` removes every leftover (temp
  files of killed uploads, blobs stored just before a kill but never catalogued),
  after which fsck reports no orphan and no temp file.

The kill moments (after a random number of acknowledged uploads, plus a random
few milliseconds) are random but seeded (printed on failure), so a failure replays.
"""

from __future__ import annotations

import json
import queue
import random
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

from tests.reliability.conftest import expert_files, register_backbone, sha256_bytes
from tests.support.server import LiveRegistry

SEED = 8
ROUNDS = 4
UPLOADERS = 8
FILES = 48


@dataclass
class Ledger:
    acked: dict[str, tuple[int, str]] = field(default_factory=dict)  # file path -> (expert id, sha256)
    failed_in_flight: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)


def _uploader(
    api: str,
    headers: dict[str, str],
    backbone: str,
    work: queue.Queue[tuple[Path, str]],
    ledger: Ledger,
    stop: threading.Event,
) -> None:
    with httpx.Client(timeout=httpx.Timeout(20.0, connect=2.0)) as client:
        while not stop.is_set():
            try:
                path, instruction = work.get_nowait()
            except queue.Empty:
                return
            meta = {"task_instruction": instruction, "backbone_hash": backbone, "alpha": 8.0}
            try:
                with open(path, "rb") as fh:
                    r = client.post(
                        f"{api}/experts",
                        headers=headers,
                        data={"metadata": json.dumps(meta)},
                        files={"file": (path.name, fh, "application/octet-stream")},
                    )
            except httpx.HTTPError:
                with ledger.lock:
                    ledger.failed_in_flight += 1
                continue  # never acknowledged: the next round sends it again
            assert r.status_code in (200, 201), r.text  # a live server never refuses a valid upload
            body = r.json()
            with ledger.lock:
                ledger.acked[str(path)] = (int(body["id"]), body["sha256"])


@pytest.mark.slow
def test_acknowledged_uploads_survive_sigkill(tmp_path: Path) -> None:
    rng = random.Random(SEED)
    live = LiveRegistry(tmp_path / "data")
    live.start()
    admin = live.headers(live.token("admin", name="admin"))
    writer = live.headers(live.token("write", name="writer"))
    backbone = register_backbone(live, admin)
    # Sizes from 40 KB to ~3 MB so kills land in every phase: receiving, validating, renaming, committing.
    files = []
    for i in range(FILES):
        files += expert_files(
            tmp_path / f"f{i}", 1, backbone=backbone, seed=1000 + i, extra_bytes=rng.choice([0, 300_000, 3_000_000])
        )
    ledger = Ledger()
    kills: list[tuple[int, float]] = []  # (acknowledgments before the kill, extra seconds)
    try:
        for _round in range(ROUNDS):
            work: queue.Queue[tuple[Path, str]] = queue.Queue()
            pending = [f for f in files if str(f[0]) not in ledger.acked]
            # Acknowledged ones are sent again too: a retried upload must answer 200 with the same record.
            for f in pending + rng.sample(files, 4):
                work.put(f)
            stop = threading.Event()
            threads = [
                threading.Thread(target=_uploader, args=(live.api, writer, backbone, work, ledger, stop), daemon=True)
                for _ in range(UPLOADERS)
            ]
            for t in threads:
                t.start()
            # Kill after a random number of acknowledgments (plus a random few ms), not after a
            # fixed time: on a fast or an idle machine a timed kill may land after all uploads ended.
            start_acks = len(ledger.acked)
            target = rng.randint(1, max(1, len(pending) // 2))
            jitter = rng.uniform(0.0, 0.2)
            kills.append((target, round(jitter, 3)))
            deadline = time.monotonic() + 60
            while (
                len(ledger.acked) - start_acks < target
                and time.monotonic() < deadline
                and any(t.is_alive() for t in threads)
            ):
                time.sleep(0.002)
            time.sleep(jitter)
            live.kill()  # SIGKILL: no shutdown, no cleanup, as in a power cut
            stop.set()
            for t in threads:
                t.join(30)
            live.start()
        # A last round without a kill, so every file ends up acknowledged.
        for path, instruction in files:
            if str(path) not in ledger.acked:
                meta = {"task_instruction": instruction, "backbone_hash": backbone, "alpha": 8.0}
                with open(path, "rb") as fh:
                    r = httpx.post(
                        f"{live.api}/experts",
                        headers=writer,
                        data={"metadata": json.dumps(meta)},
                        files={"file": (path.name, fh, "application/octet-stream")},
                        timeout=60,
                    )
                assert r.status_code in (200, 201), r.text
                ledger.acked[str(path)] = (int(r.json()["id"]), r.json()["sha256"])

        note = f"seed {SEED}, kills after (acks, s) {kills}, {ledger.failed_in_flight} uploads cut by a kill"
        assert ledger.failed_in_flight > 0, f"no kill hit an upload in flight; the test proved nothing ({note})"
        by_name = {str(p): p for p, _ in files}
        listed = httpx.get(f"{live.api}/experts", params={"limit": 1000}, timeout=30).json()
        listed_ids = {e["id"]: e for e in listed["data"]}
        assert listed["count"] == FILES, note  # no duplicates from retried uploads either
        for name, (expert_id, sha) in ledger.acked.items():
            assert expert_id in listed_ids, f"acknowledged expert {expert_id} ({name}) is not listed ({note})"
            assert listed_ids[expert_id]["sha256"] == sha == sha256_bytes(by_name[name].read_bytes())
            dl = httpx.get(f"{live.api}/experts/{expert_id}/file", timeout=60)
            assert dl.status_code == 200 and sha256_bytes(dl.content) == sha, f"expert {expert_id} ({note})"

        fsck = live.cli("fsck", check=False)
        assert fsck.returncode == 0, f"{note}\n{fsck.stdout}{fsck.stderr}"
        assert f"{FILES} blob(s) verified" in fsck.stdout
        live.stop()  # gc with no server: every temp file left is a dead upload's
        live.extra_env["CORAL_GC_GRACE_SECONDS"] = "0"
        gc = live.cli("gc")
        after = live.cli("fsck").stdout
        assert "0 orphan(s), 0 temp file(s)" in after, f"{note}\n{gc.stdout}\n{after}"
        assert not list((live.data_dir / "blobs" / ".incoming").iterdir())
        print(f"crash test: {note}; gc: {gc.stdout.strip().splitlines()[-1]}")
    finally:
        live.stop()
