"""Expert switch benchmark: ExpertManager vs the copy floor, the naive algorithm, PEFT's paths.

A ~0.8B VLA-shaped model is built from a config with random weights: a Qwen2-style
encoder (hidden 1536, 24 layers, 12 query / 2 KV heads, MLP 5632, vocab 32000) plus a small
attention action head (2 blocks of width 512). Two rank-16 experts (alpha 32, in the
model's dtype) target q/k/v/o of both parts. For each dtype (fp32, then bf16, with memory
freed in between) and each pinned thread count it measures, in one process:

* ``switch``: ``ExpertManager.activate`` alternating between the two experts (decoded);
* (a) ``copy floor``: a plain ``copy_`` of exactly the targeted tensors, interleaved
  with the switches so both see the same machine load (ratios are per pair, then median);
* (b) ``naive``: the paper's algorithm done naively: full state-dict restore, load the
  expert file, merge each target in PyTorch;
* (c) ``reference``: full state-dict restore + ``PeftModel.from_pretrained`` +
  ``merge_and_unload`` (the public reference code);
* (d) ``peft cycle``: ``unmerge_adapter`` / ``set_adapter`` / ``merge_adapter`` on a
  PeftModel holding both adapters; also its drift from the pristine weights;
* ``prepared``: the critical-path time of ``activate`` after ``prepare(..., background=True)``;
* ``FMA bound``: the least time one core can spend on the switch's float32 multiply-adds,
  ``sum over targets of rows x columns (padded to the 16-column panels) x rank`` lane
  operations at this core's measured FMA peak (``benchmarks/fma_peak.c``, thread CPU time,
  best of 7), beside the switch and the copy floor in thread CPU time. The copy floor reads
  and writes the targeted bytes once each (plus the line reads a cached store makes); the
  switch moves the same bytes and adds the multiply-adds, so ``bound / floor`` is the best
  ratio any float32-exact switch can reach on one such core.

The switch is measured on every merge path this CPU runs, in the same process (``--paths``;
default: each native ISA, best first, and the torch path), so that a forced AVX2 row stands
beside the native AVX-512/AMX one on such a CPU. The header and the table name the CPU (model,
SIMD flags) and each row its path.

    .venv/bin/python benchmarks/switch_bench.py --threads 1       # full size, 1 thread, every path
    .venv/bin/python benchmarks/switch_bench.py --threads 1 2     # both counts
    .venv/bin/python benchmarks/switch_bench.py --paths avx2      # one path (CORAL_MERGE_ISA does the same)
    .venv/bin/python benchmarks/switch_bench.py --quick           # small model, smoke test
    # the bound and the switch only:
    .venv/bin/python benchmarks/switch_bench.py --fma-bound --dtypes bfloat16 --paths avx2
    # model on the GPU: the bf16 switch time:
    .venv/bin/python benchmarks/switch_bench.py --device cuda --dtypes bfloat16

Prints a table and writes ``benchmarks/results/switch.json``.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import json
import math
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402
from torch import nn  # noqa: E402

from manager.expert import Expert, save_expert  # noqa: E402
from manager.format import LORA_A_SUFFIX, LORA_B_SUFFIX, ExpertMetadata  # noqa: E402
from manager.merge import ExpertManager, kernel_info  # noqa: E402
from manager.merge.kernel import cpu_description  # noqa: E402
from manager.peft import export_peft  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "switch.json"
BOUND_RESULTS = ROOT / "benchmarks" / "results" / "switch_fma_bound.json"
FMA_SOURCE = ROOT / "benchmarks" / "fma_peak.c"
FMA_ITERS = 20_000_000  # x 12 instructions: about 40 ms per rep on a 3 GHz core
PROJ = ("q_proj", "k_proj", "v_proj", "o_proj")


# ============================================================================ the model
class HeadBlock(nn.Module):
    def __init__(self, width: int) -> None:
        super().__init__()
        self.self_attn = nn.Module()
        for name in PROJ:
            setattr(self.self_attn, name, nn.Linear(width, width, bias=False))
        self.mlp = nn.Sequential(nn.Linear(width, 4 * width), nn.GELU(), nn.Linear(4 * width, width))


class ActionHead(nn.Module):
    """A small attention action head (flow/diffusion heads of VLAs look like this)."""

    def __init__(self, hidden: int, width: int, blocks: int, action_dim: int = 7) -> None:
        super().__init__()
        self.proj_in = nn.Linear(hidden, width)
        self.layers = nn.ModuleList(HeadBlock(width) for _ in range(blocks))
        self.proj_out = nn.Linear(width, action_dim)


class VLA(nn.Module):
    def __init__(self, encoder: nn.Module, head: ActionHead) -> None:
        super().__init__()
        self.encoder = encoder
        self.action_head = head


def build_model(quick: bool, dtype: torch.dtype, device: str) -> VLA:
    from transformers import Qwen2Config, Qwen2Model

    if quick:
        cfg = Qwen2Config(
            hidden_size=256,
            num_hidden_layers=4,
            num_attention_heads=4,
            num_key_value_heads=2,
            intermediate_size=704,
            vocab_size=1000,
            max_position_embeddings=128,
        )
        head = ActionHead(256, 128, 1)
    else:
        cfg = Qwen2Config(
            hidden_size=1536,
            num_hidden_layers=24,
            num_attention_heads=12,
            num_key_value_heads=2,
            intermediate_size=5632,
            vocab_size=32000,
            max_position_embeddings=4096,
        )
        head = ActionHead(1536, 512, 2)
    prev = torch.get_default_dtype()
    torch.set_default_dtype(dtype)  # initialize in the target dtype: no second full-size copy
    try:
        with torch.device(device), torch.no_grad():
            model = VLA(Qwen2Model(cfg), head.to(device=device, dtype=dtype))
    finally:
        torch.set_default_dtype(prev)
    return model.eval().requires_grad_(False)


def targets_of(model: nn.Module) -> list[str]:
    return [n for n, m in model.named_modules() if isinstance(m, nn.Linear) and n.rsplit(".", 1)[-1] in PROJ]


def make_expert(model: nn.Module, targets: list[str], seed: int, dtype: torch.dtype, r: int = 16) -> Expert:
    gen = torch.Generator().manual_seed(seed)
    modules = dict(model.named_modules())
    lora = {}
    for path in targets:
        out_f, in_f = modules[path].weight.shape
        a = (torch.randn(r, in_f, generator=gen) / in_f**0.5).to(dtype)
        b = (torch.randn(out_f, r, generator=gen) * 0.01).to(dtype)
        lora[path] = (a, b)
    return Expert(
        metadata=ExpertMetadata(task_instruction=f"task {seed}", alpha=32.0, name=f"expert-{seed}"), lora=lora
    )


# ============================================================================ timing
def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def timed_cpu(fn: Callable[[], Any]) -> tuple[float, float]:
    """(wall, CPU time of this thread) of one call: on a shared machine the second is what one thread really spent."""
    c, t = time.thread_time(), time.perf_counter()
    fn()
    return time.perf_counter() - t, time.thread_time() - c


def timed(fn: Callable[[], Any], device: str) -> float:
    sync(device)
    t = time.perf_counter()
    fn()
    sync(device)
    return time.perf_counter() - t


def med(xs: list[float]) -> float:
    return statistics.median(xs) if xs else float("nan")


# ============================================================================ the compute bound
def fma_peak(reps: int = 7) -> dict[str, Any] | None:
    """This core's float32 FMA peak (``benchmarks/fma_peak.c``).

    None where it cannot be measured (not x86-64 AVX2+FMA).
    """
    flags = set(cpu_description()["flags"])
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if platform.machine().lower() not in ("x86_64", "amd64") or not {"avx2", "fma"} <= flags or cc is None:
        return None
    with tempfile.TemporaryDirectory(prefix="coral-fma-") as tmp:
        so = Path(tmp) / "fma_peak.so"
        subprocess.run(
            [cc, "-O2", "-shared", "-fPIC", str(FMA_SOURCE), "-o", str(so)],
            check=True,
            capture_output=True,
            timeout=120,
        )
        lib = ctypes.CDLL(str(so))
        lib.coral_fma_rate.argtypes = [ctypes.c_int64]
        lib.coral_fma_rate.restype = ctypes.c_double
        rates = [float(lib.coral_fma_rate(FMA_ITERS)) for _ in range(reps)]
        lanes = int(lib.coral_fma_lanes())
    best = max(rates)
    return {
        "source": "benchmarks/fma_peak.c",
        "reps": reps,
        "instructions_per_rep": 12 * FMA_ITERS,
        "lanes": lanes,
        "fma_instructions_per_s": best,
        "fma_instructions_per_s_median": med(rates),
        "lane_fmas_per_s": best * lanes,
    }


def fma_work(su: Setup) -> dict[str, Any]:
    """The switch's float32 multiply-adds: each weight needs ``rank`` of them; the panel paths pad columns to 16."""
    ranks = sorted({int(su.e1.lora[p][0].shape[0]) for p in su.targets})
    lanes = 0
    for p, w in zip(su.targets, su.weights(), strict=True):
        m, n = w.shape
        lanes += m * math.ceil(n / 16) * 16 * int(su.e1.lora[p][0].shape[0])
    elements = sum(w.numel() for w in su.weights())
    size = su.weights()[0].element_size()
    return {
        "ranks": ranks,
        "weights": elements,
        "lane_fmas": lanes,
        "copy_floor_reads_bytes": elements * size,
        "copy_floor_writes_bytes": elements * size,
    }


def bound_row(row: dict[str, Any], peak: dict[str, Any] | None, work: dict[str, Any]) -> dict[str, Any] | None:
    if peak is None or "switch_cpu_s" not in row:
        return None
    bound = work["lane_fmas"] / peak["lane_fmas_per_s"]
    return {
        "bound_s": bound,
        "bound_over_floor": bound / row["copy_floor_cpu_s"],
        "switch_over_bound": row["switch_cpu_s"] / bound,
        **work,
    }


@dataclass
class Setup:
    """One dtype's model and experts (the model object may be re-wrapped by PEFT and come back)."""

    model: nn.Module
    targets: list[str]
    e1: Expert
    e2: Expert
    files: tuple[Path, Path]
    adapters: tuple[Path, Path]
    device: str

    def weights(self) -> list[torch.Tensor]:
        modules = dict(self.model.named_modules())
        return [modules[p].weight for p in self.targets]  # type: ignore[misc]


def manager_for(model: nn.Module, path: str) -> ExpertManager:
    if path == "torch":
        return ExpertManager(model, kernel="torch")
    return ExpertManager(model, kernel="native", isa=path)


def measure_ours(su: Setup, reps: int, path: str) -> tuple[dict[str, Any], list[torch.Tensor]]:
    """Switches interleaved with the copy floor; then prepared switches. Returns the row and the base weights."""
    dev = su.device
    weights = su.weights()
    mgr = manager_for(su.model, path)
    mgr.activate(su.e1)
    mgr.activate(su.e2)  # pristine copies and device factors exist now: the steady state
    kernel = mgr.activate(su.e1).kernel
    pristine = [mgr._pristine[p] for p in su.targets]

    def floor() -> None:
        for w, w0 in zip(weights, pristine, strict=True):
            w.data.copy_(w0)

    pairs: list[tuple[float, float]] = []
    cpu_pairs: list[tuple[float, float]] = []  # thread CPU time: meaningful with one thread on the CPU only
    nxt = su.e2
    for _ in range(reps):
        if dev == "cpu":
            (f, fc), (s, sc) = timed_cpu(floor), timed_cpu(partial(mgr.activate, nxt))
            cpu_pairs.append((fc, sc))
        else:
            f, s = timed(floor, dev), timed(partial(mgr.activate, nxt), dev)
        pairs.append((f, s))
        nxt = su.e1 if nxt is su.e2 else su.e2
    row: dict[str, Any] = {
        "path": path,
        "kernel": kernel,
        "copy_floor_s": med([f for f, _ in pairs]),
        "switch_s": med([s for _, s in pairs]),
        "switch_over_floor": med([s / f for f, s in pairs]),
        "pairs_ms": [[round(f * 1e3, 2), round(s * 1e3, 2)] for f, s in pairs],
    }
    if cpu_pairs and torch.get_num_threads() == 1:
        row.update(
            {
                "copy_floor_cpu_s": med([f for f, _ in cpu_pairs]),
                "switch_cpu_s": med([s for _, s in cpu_pairs]),
                "switch_over_floor_cpu": med([s / f for f, s in cpu_pairs]),
            }
        )
    crit, prep = [], []
    for _ in range(max(3, reps // 3)):
        target = su.e2 if mgr.active is su.e1 else su.e1
        t = time.perf_counter()
        fut = mgr.prepare(target, background=True)
        fut.result()  # type: ignore[union-attr]
        prep.append(time.perf_counter() - t)
        crit.append(timed(partial(mgr.activate, target), dev))
    row["prepared_critical_path_s"] = med(crit)
    row["prepare_background_s"] = med(prep)
    mgr.deactivate()
    mgr.release_prepared()
    return row, [w.detach().clone() for w in weights]


def restore_full(state: dict[str, torch.Tensor], full: dict[str, torch.Tensor]) -> None:
    for k, v in state.items():
        v.copy_(full[k])


def naive(su: Setup, full: dict[str, torch.Tensor], path: Path) -> None:
    """Full state-dict restore, load the expert file, merge each target in PyTorch (float32, one cast)."""
    from safetensors.torch import load_file

    state = su.model.state_dict()
    restore_full(state, full)
    tensors = load_file(str(path))
    modules = dict(su.model.named_modules())
    scale = 32.0 / 16
    with torch.no_grad():
        for p in su.targets:
            a, b = tensors[p + LORA_A_SUFFIX].to(su.device), tensors[p + LORA_B_SUFFIX].to(su.device)
            w = modules[p].weight
            w.copy_((w.float() + scale * (b.float() @ a.float())).to(w.dtype))  # type: ignore[operator]


def reference(su: Setup, full: dict[str, torch.Tensor], adapter: Path) -> None:
    """The public reference code: full restore, PeftModel.from_pretrained, merge_and_unload."""
    from peft import PeftModel

    restore_full(su.model.state_dict(), full)
    su.model = PeftModel.from_pretrained(su.model, str(adapter)).merge_and_unload()


def measure_baselines(su: Setup, slow_reps: int) -> dict[str, Any]:
    dev = su.device
    full = {k: v.detach().clone() for k, v in su.model.state_dict().items()}  # the naive paths keep a full copy
    row: dict[str, Any] = {}
    row["naive_s"] = med([timed(partial(naive, su, full, p), dev) for p in (*su.files, su.files[0])[:slow_reps]])
    row["reference_s"] = med(
        [timed(partial(reference, su, full, d), dev) for d in (*su.adapters, su.adapters[0])[:slow_reps]]
    )
    restore_full(su.model.state_dict(), full)
    del full
    gc.collect()
    return row


def measure_peft_cycle(su: Setup, base: list[torch.Tensor], slow_reps: int) -> dict[str, Any]:
    """PEFT's unmerge_adapter / set_adapter / merge_adapter with both adapters loaded, and its drift."""
    from peft import PeftModel

    pm = PeftModel.from_pretrained(su.model, str(su.adapters[0]), adapter_name="one")
    pm.load_adapter(str(su.adapters[1]), adapter_name="two")
    # PEFT's tuner, typed by torch's Module.__getattr__ as a Tensor or Module.
    tuner: Any = pm.base_model
    tuner.merge_adapter(["one"])

    def cycle(name: str) -> None:
        tuner.unmerge_adapter()
        tuner.set_adapter(name)
        tuner.merge_adapter()

    times = [timed(partial(cycle, "two" if i % 2 == 0 else "one"), su.device) for i in range(2 * slow_reps)]
    tuner.unmerge_adapter()
    modules = dict(tuner.model.named_modules())
    drift = max(
        float((modules[p].base_layer.weight.float() - b.float()).abs().max())
        for p, b in zip(su.targets, base, strict=True)
    )
    su.model = pm.unload()
    with torch.no_grad():  # PEFT's drift must not leak into the next measurement
        for w, b in zip(su.weights(), base, strict=True):
            w.copy_(b)
    return {"peft_cycle_s": med(times), "peft_cycle_drift_after": {"cycles": len(times), "max_abs_error": drift}}


def run_dtype(dtype: torch.dtype, threads: list[int], args: argparse.Namespace, workdir: Path) -> dict[str, Any]:
    name = str(dtype).removeprefix("torch.")
    t0 = time.perf_counter()
    model = build_model(args.quick, dtype, args.device)
    params = sum(p.numel() for p in model.parameters())
    targets = targets_of(model)
    e1, e2 = make_expert(model, targets, 1, dtype), make_expert(model, targets, 2, dtype)
    su = Setup(
        model=model,
        targets=targets,
        e1=e1,
        e2=e2,
        files=(
            save_expert(e1, workdir / f"e1-{name}.safetensors"),
            save_expert(e2, workdir / f"e2-{name}.safetensors"),
        ),
        adapters=(export_peft(e1, workdir / f"peft1-{name}"), export_peft(e2, workdir / f"peft2-{name}")),
        device=args.device,
    )
    del model
    touched = sum(w.numel() * w.element_size() for w in su.weights())
    print(
        f"\n== {name}: {params / 1e9:.3f}B parameters ({params * su.weights()[0].element_size() / 1e9:.2f} GB), "
        f"{len(targets)} targets ({touched / 1e6:.0f} MB), built in {time.perf_counter() - t0:.1f}s",
        flush=True,
    )
    out: dict[str, Any] = {
        "dtype": name,
        "parameters": params,
        "targets": len(targets),
        "targeted_bytes": touched,
        "expert_bytes": su.files[0].stat().st_size,
        "by_threads": {},
    }
    work = fma_work(su)
    out["fma_work"] = work
    for n in threads:
        torch.set_num_threads(n)
        paths: dict[str, dict[str, Any]] = {}
        base: list[torch.Tensor] = []
        for path in args.paths:
            paths[path], base = measure_ours(su, args.reps, path)
            paths[path]["threads"] = n
            paths[path]["fma_bound"] = bound_row(paths[path], args.peak, work)
            gc.collect()
        if args.fma_bound:
            for row in paths.values():
                print_bound(name, row)
            out["by_threads"][str(n)] = {"threads": n, "paths": paths}
            continue
        baselines = measure_baselines(su, args.slow_reps)
        baselines.update(measure_peft_cycle(su, base, args.slow_reps))
        del base
        gc.collect()
        for row in paths.values():
            row.update({"threads": n, **baselines})
            s = row["switch_s"]
            row["ratios"] = {
                "switch/copy_floor": row["switch_over_floor"],
                "naive/switch": row["naive_s"] / s,
                "reference/switch": row["reference_s"] / s,
                "peft_cycle/switch": row["peft_cycle_s"] / s,
            }
            print_row(name, row)
        out["by_threads"][str(n)] = {"threads": n, "paths": paths}
    del su
    gc.collect()
    return out


def print_bound(name: str, row: dict[str, Any]) -> None:
    ms = 1e3
    print(f"{name:9s} threads={row['threads']}  path={row['path']} (kernel={row['kernel']})", flush=True)
    print(
        f"  switch {row['switch_s'] * ms:8.1f} ms | copy floor {row['copy_floor_s'] * ms:8.1f} ms"
        f" -> {row['switch_over_floor']:.2f}x floor (wall)"
    )
    if "switch_cpu_s" in row:
        print(
            f"  thread CPU time: switch {row['switch_cpu_s'] * ms:8.1f} ms"
            f" | copy floor {row['copy_floor_cpu_s'] * ms:8.1f} ms -> {row['switch_over_floor_cpu']:.2f}x floor"
        )
    b = row.get("fma_bound")
    if b:
        print(
            f"  FMA bound (rank {', '.join(map(str, b['ranks']))}, {b['lane_fmas'] / 1e9:.3f} G lane FMAs):"
            f" {b['bound_s'] * ms:.1f} ms = {b['bound_over_floor']:.2f}x floor;"
            f" the switch takes {b['switch_over_bound']:.2f}x the bound",
            flush=True,
        )


def print_row(name: str, row: dict[str, Any]) -> None:
    print_bound(name, row)
    r = row["ratios"]
    ms = 1e3
    print("  target: switch <= 1.3x the copy floor")
    print(f"  naive  {row['naive_s'] * ms:8.1f} ms -> {r['naive/switch']:.1f}x slower than switch (target >= 4x)")
    print(
        f"  reference (restore + PeftModel.from_pretrained + merge_and_unload) {row['reference_s'] * ms:8.1f} ms"
        f" -> {r['reference/switch']:.1f}x (target >= 7x)"
    )
    d = row["peft_cycle_drift_after"]
    print(
        f"  PEFT unmerge/set_adapter/merge {row['peft_cycle_s'] * ms:8.1f} ms -> {r['peft_cycle/switch']:.1f}x;"
        f" drift after {d['cycles']} cycles: max |W - W0| = {d['max_abs_error']:.2e} (ours: 0)"
    )
    print(
        f"  prepared: critical path {row['prepared_critical_path_s'] * ms:.2f} ms, built in the background in"
        f" {row['prepare_background_s'] * ms:.0f} ms",
        flush=True,
    )


def cpu_line() -> str:
    cpu = cpu_description()
    return f"{cpu['model']} ({cpu['machine']}; {' '.join(cpu['flags']) or 'no SIMD flags listed'})"


def cpu_ratio(row: dict[str, Any]) -> str:
    if "switch_cpu_s" not in row:
        return "—"
    return (
        f"{row['switch_over_floor_cpu']:.2f}x"
        f" ({row['switch_cpu_s'] * 1e3:.1f} / {row['copy_floor_cpu_s'] * 1e3:.1f} ms)"
    )


def bound_cell(row: dict[str, Any]) -> str:
    b = row.get("fma_bound")
    return f"{b['bound_over_floor']:.2f}x ({b['bound_s'] * 1e3:.1f} ms)" if b else "—"


def bound_table(results: list[dict[str, Any]]) -> str:
    head = (
        "| dtype | threads | path | switch ms | copy floor ms | switch/floor | switch/floor (CPU time) |"
        " FMA bound/floor (CPU time) | switch/bound |"
    )
    lines = [f"{cpu_line()}:", "", head, "|" + "|".join("---" for _ in range(9)) + "|"]
    for res in results:
        for by in res["by_threads"].values():
            for row in by["paths"].values():
                b = row.get("fma_bound")
                over = f"{b['switch_over_bound']:.2f}x" if b else "—"
                lines.append(
                    f"| {res['dtype']} | {row['threads']} | {row['kernel']} | {row['switch_s'] * 1e3:.1f} |"
                    f" {row['copy_floor_s'] * 1e3:.1f} | {row['switch_over_floor']:.2f}x | {cpu_ratio(row)} |"
                    f" {bound_cell(row)} | {over} |"
                )
    return "\n".join(lines)


def table(results: list[dict[str, Any]], device: str) -> str:
    where = torch.cuda.get_device_name() if device.startswith("cuda") else cpu_line()
    head = (
        "| dtype | threads | path | switch ms | copy floor ms | switch/floor | switch/floor (CPU time) |"
        " FMA bound/floor (CPU time) | naive ms | naive/switch | reference ms | reference/switch | PEFT cycle ms |"
        " PEFT/switch | prepared critical path ms |"
    )
    lines = [f"{where}:", "", head, "|" + "|".join("---" for _ in range(15)) + "|"]
    for res in results:
        for by in res["by_threads"].values():
            for row in by["paths"].values():
                r = row["ratios"]
                lines.append(
                    f"| {res['dtype']} | {row['threads']} | {row['kernel']} | {row['switch_s'] * 1e3:.1f} |"
                    f" {row['copy_floor_s'] * 1e3:.1f} | {r['switch/copy_floor']:.2f}x | {cpu_ratio(row)} |"
                    f" {bound_cell(row)} | {row['naive_s'] * 1e3:.0f} | {r['naive/switch']:.1f}x |"
                    f" {row['reference_s'] * 1e3:.0f} | {r['reference/switch']:.1f}x |"
                    f" {row['peft_cycle_s'] * 1e3:.0f} | {r['peft_cycle/switch']:.1f}x |"
                    f" {row['prepared_critical_path_s'] * 1e3:.2f} |"
                )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a small model (smoke test)")
    ap.add_argument("--threads", type=int, nargs="+", default=[1], help="pinned torch/kernel thread counts (default 1)")
    ap.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"])
    ap.add_argument("--reps", type=int, default=15, help="switches (and paired floor copies) per setting")
    ap.add_argument(
        "--slow-reps", type=int, default=3, help="iterations of the naive/reference baselines (seconds each)"
    )
    ap.add_argument("--device", default="cpu")
    ap.add_argument(
        "--paths",
        nargs="+",
        default=None,
        help="merge paths to time: amx, avx512, avx2, neon, torch (default: every native one this CPU runs, "
        "then torch; on CUDA: torch)",
    )
    ap.add_argument(
        "--fma-bound",
        action="store_true",
        help="only the switch, the copy floor and the FMA bound (no naive/reference/PEFT baselines); "
        "writes benchmarks/results/switch_fma_bound.json",
    )
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    torch.set_flush_denormal(True)  # random weights have no denormals; this only guards the torch baselines
    info = kernel_info()
    if args.paths is None:
        args.paths = ["torch"] if args.device.startswith("cuda") else [*info["available"], "torch"]
    print(f"torch {torch.__version__}, {os.cpu_count()} CPUs; threads pinned to {args.threads}; device {args.device}")
    print(f"CPU: {cpu_line()}")
    print(
        f"merge paths: {', '.join(args.paths)} (native: {info['detail'] or 'none'};"
        f" this CPU runs {info['available'] or 'none'})"
    )
    if args.device.startswith("cuda"):
        print(f"GPU: {torch.cuda.get_device_name()}")
    args.peak = fma_peak() if args.device == "cpu" else None
    if args.peak:
        print(
            f"FMA peak of this core: {args.peak['fma_instructions_per_s'] / 1e9:.2f} G {args.peak['lanes']}-lane"
            f" float32 FMA instructions/s of thread CPU time (best of {args.peak['reps']}; median"
            f" {args.peak['fma_instructions_per_s_median'] / 1e9:.2f}), {args.peak['source']}"
        )
    else:
        print("FMA peak: not measured here (the probe needs x86-64 AVX2+FMA and a C compiler, and a CPU run)")
    print(f"load average at start: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for dt in args.dtypes:
            results.append(run_dtype(getattr(torch, dt), args.threads, args, Path(tmp)))
            gc.collect()
    print("\n" + (bound_table(results) if args.fma_bound else table(results, args.device)))
    if args.device.startswith("cuda"):
        for res in results:
            for by in res["by_threads"].values():
                for row in by["paths"].values():
                    print(
                        f"CUDA {res['dtype']} switch ({row['kernel']}): {row['switch_s'] * 1e3:.2f} ms, copy floor "
                        f"{row['copy_floor_s'] * 1e3:.2f} ms ({row['switch_over_floor']:.2f}x)"
                    )
    payload = {
        "command": "benchmarks/switch_bench.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "quick": args.quick,
        "device": args.device,
        "torch": torch.__version__,
        "cpus": os.cpu_count(),
        "paths": args.paths,
        "kernel": info,
        "fma_peak": args.peak,
        "load_average_end": list(os.getloadavg()),
        "results": results,
        "generated_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    out = args.out or (BOUND_RESULTS if args.fma_bound else RESULTS)
    if args.quick and args.out is None:
        out = out.with_name(out.stem + "_quick.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(payload, indent=2) + "\n")
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
