"""A bounded run of the coverage-guided fuzzer in CI (longer runs: see fuzz/fuzz_format.py)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def test_atheris_fuzz_format_validators(tmp_path: Path) -> None:
    pytest.importorskip("atheris", reason="atheris is in the dev extra; `make test` installs it")
    # The harness runs under a wrapper whose exit hook, registered first, runs last: it reports whether
    # libFuzzer's timeout alarm is still armed while the interpreter finalises (it would kill the run).
    wrapper = (
        "import atexit, runpy, signal, sys\n"
        "atexit.register(lambda: print('itimer at exit:', signal.getitimer(signal.ITIMER_REAL), file=sys.stderr))\n"
        "sys.argv = sys.argv[1:]\n"
        "runpy.run_path(sys.argv[0], run_name='__main__')\n"
    )
    res = subprocess.run(
        [
            sys.executable,
            "-c",
            wrapper,
            str(REPO / "fuzz" / "fuzz_format.py"),
            "-atheris_runs=30000",
            "-rss_limit_mb=1024",
            "-timeout=5",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=300,
        env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"},
    )
    # libFuzzer exits non-zero on a crash, a leak over the RSS limit, or a per-input timeout.
    assert res.returncode == 0, res.stderr[-4000:]
    assert "Done 30000" in res.stderr
    assert "itimer at exit: (0.0, 0.0)" in res.stderr, res.stderr[-400:]
