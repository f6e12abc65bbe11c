"""``make bench`` runs ``benchmarks/run_all.py``: it must know every benchmark script and only real ones."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _runner():
    spec = importlib.util.spec_from_file_location("run_all", REPO / "benchmarks" / "run_all.py")
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    sys.modules["run_all"] = mod  # dataclasses look their module up while building the class
    spec.loader.exec_module(mod)
    return mod


def test_runner_lists_every_benchmark_script() -> None:
    # A script is a file that runs as a program; the rest are modules the scripts share.
    scripts = {p.name for p in (REPO / "benchmarks").glob("*.py") if "__main__" in p.read_text()} - {"run_all.py"}
    assert {b.script for b in _runner().BENCHES} == scripts


def test_make_bench_target_calls_the_runner() -> None:
    out = subprocess.run(["make", "-n", "bench"], cwd=REPO, capture_output=True, text=True, check=True).stdout
    assert "benchmarks/run_all.py" in out


def test_quick_outputs_never_land_in_results() -> None:
    # Smoke figures would overwrite the recorded ones: every quick run that writes JSON names its own output.
    for b in _runner().BENCHES:
        assert "{out}" in b.quick, f"{b.name}'s quick arguments write to benchmarks/results"


def test_unknown_benchmark_is_a_usage_error() -> None:
    proc = subprocess.run(
        [sys.executable, "benchmarks/run_all.py", "--only", "nope"], cwd=REPO, capture_output=True, text=True
    )
    assert proc.returncode == 2 and "unknown benchmark" in proc.stderr and "switch" in proc.stderr
