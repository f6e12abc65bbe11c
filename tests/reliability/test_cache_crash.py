"""Robot cache crash safety: ``coral-pull expert`` SIGKILLed at random moments while downloading.

After every kill, the cache must never serve a file that fails its sha256:
``coral-pull verify`` is clean, and an offline pull either finds nothing or
returns a file whose bytes hash to the expert's sha256. The first partial download
after round 0 gets a flipped byte (a torn write on the robot's disk):
the resumed download must be caught by the final hash check, not served.
Finally an online pull returns a valid file.
"""

from __future__ import annotations

import random
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.reliability.conftest import Seeded, expert_files, sha256_bytes
from tests.support.server import REPO, base_env

SEED = 8
ROUNDS = 5
PULL = [sys.executable, "-m", "manager.cli"]


def _pull(args: list[str], cache: Path, registry: str) -> subprocess.Popen[str]:
    env = base_env(CORAL_CACHE_DIR=str(cache), CORAL_REGISTRY_URL=registry)
    return subprocess.Popen(
        [*PULL, *args], env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _run(args: list[str], cache: Path, registry: str) -> subprocess.CompletedProcess[str]:
    proc = _pull(args, cache, registry)
    out, err = proc.communicate(timeout=120)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def _partial_bytes(cache: Path) -> int:
    total = 0
    for p in cache.rglob("*.partial"):
        try:
            total = max(total, p.stat().st_size)
        except FileNotFoundError:  # renamed into place meanwhile
            continue
    return total


def _assert_never_serves_bad(cache: Path, registry: str, expert_id: int, sha: str, note: str) -> bool:
    """verify is clean and an offline pull gives nothing or the right bytes; True if it was served."""
    ver = _run(["verify", "--offline"], cache, registry)
    assert ver.returncode == 0 and "0 corrupt" in ver.stdout, f"{note}\n{ver.stdout}{ver.stderr}"
    off = _run(["expert", str(expert_id), "--offline", "-q"], cache, registry)
    if off.returncode != 0:
        return False
    path = Path(off.stdout.strip().splitlines()[-1])
    assert sha256_bytes(path.read_bytes()) == sha, f"the cache served a bad file ({note})"
    return True


@pytest.mark.slow
def test_killed_pulls_never_leave_a_served_bad_file(seeded: Seeded, tmp_path: Path) -> None:
    rng = random.Random(SEED)
    ((path, instruction),) = expert_files(tmp_path / "files", 1, backbone=seeded.backbone, extra_bytes=6_000_000)
    r = seeded.upload(path, instruction=instruction)
    assert r.status_code == 201, r.text
    expert_id, sha, size = r.json()["id"], r.json()["sha256"], r.json()["size_bytes"]
    cache = tmp_path / "cache"
    registry = seeded.live.url
    kills: list[float] = []
    partial_seen = False
    corrupted = False
    for i in range(ROUNDS):
        # ~6 MB at 4 MB/s: each pull takes ~1.5 s after its start-up, so kills land before, during and after.
        proc = _pull(["expert", str(expert_id), "-q", "--limit-rate", "4MB"], cache, registry)
        if i % 2 == 0:
            # Any phase: start-up, lookup, download, rename, index commit.
            delay = rng.uniform(0.3, 4.0)
            kills.append(round(delay, 2))
            time.sleep(delay)
        else:
            # Surely mid-download: once the partial file holds a random fraction of the bytes.
            fraction = rng.uniform(0.1, 0.9)
            kills.append(round(-fraction, 2))  # negative: a fraction, not a delay
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and proc.poll() is None:
                if _partial_bytes(cache) >= fraction * size:
                    break
                time.sleep(0.01)
        proc.kill()
        proc.communicate(timeout=30)
        note = f"seed {SEED}, round {i}, kill delays (s) or fractions (-) {kills}"
        partials = list(cache.rglob("*.partial"))
        partial_seen = partial_seen or any(p.stat().st_size > 0 for p in partials)
        if not corrupted and i >= 1 and partials and partials[0].stat().st_size > 0:
            p = partials[0]
            data = bytearray(p.read_bytes())
            data[len(data) // 2] ^= 0xFF
            p.write_bytes(bytes(data))
            corrupted = True
        if _assert_never_serves_bad(cache, registry, expert_id, sha, note):
            # Served from the cache: start the next round from an empty cache to keep killing downloads.
            assert _run(["rm", str(expert_id), "--force"], cache, registry).returncode == 0
    assert partial_seen, f"no kill landed during a download; the test proved nothing (kill delays {kills})"
    # Online: whatever the rounds left (partials, a corrupted partial), the next pull gives the right bytes.
    last = _run(["expert", str(expert_id), "-q"], cache, registry)
    if corrupted and last.returncode != 0:
        # A resumed download from the damaged partial fails its hash check and is thrown away; the retry is clean.
        assert last.returncode == 5 and "[integrity_error]" in last.stderr, last.stderr
        last = _run(["expert", str(expert_id), "-q"], cache, registry)
    assert last.returncode == 0, last.stdout + last.stderr
    got = Path(last.stdout.strip().splitlines()[-1])
    assert sha256_bytes(got.read_bytes()) == sha == sha256_bytes(path.read_bytes())
    assert _run(["verify", "--offline"], cache, registry).returncode == 0
    print(f"cache crash: kill delays {kills}, damaged a partial: {corrupted}")
