"""The merge kernel itself: every path against a float64 reference, the C harness (natively and
for aarch64 under qemu-user), non-finite results, and where the library may come from.

Paths: ``torch`` plus every native ISA this CPU runs (``kernel_info()["available"]``: on an
AVX-512 machine ``amx``/``avx512`` *and* ``avx2``, so the AVX2 path is covered there too; on
aarch64 ``neon``). The C harness (``kernel_harness.c``) checks the panel paths bit for bit
against a scalar model of their operation order and within the float64 bound; it runs here
with the machine's compiler and, where Debian's ``gcc-aarch64-linux-gnu`` and ``qemu-user`` are
installed, as an aarch64 binary under ``qemu-aarch64`` (NEON's correctness, not its speed).

Tolerance of the float64 comparisons (``bound``): the kernel rounds the float32 result once
into the weight's dtype, half an ulp of that dtype at the exact value ``x``; before that, ``r + 2``
float32 roundings (the scale folded into a factor, ``r`` products and sums, the sum with ``W0``)
each within ``eps32 / 2`` of the magnitude of what they add, at most ``|W0| + |s| |B| @ |A|``.
``ulp(x)/2 + (r + 2) * eps32 * (|W0| + |s| |B| @ |A|)`` bounds both, with a factor 2 of margin
on the float32 part.
"""

from __future__ import annotations

import copy
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from torch import nn

from manager.errors import ConfigError, NonFiniteError
from manager.expert import Expert
from manager.format import ExpertMetadata
from manager.merge import ExpertManager, kernel_info
from manager.merge.engine import safe_from_overflow
from manager.merge.kernel import library_name, private_dir

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
INFO = kernel_info()
PATHS = ["torch", *INFO["available"]]
CC = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def manager_for(model: nn.Module, path: str) -> ExpertManager:
    return ExpertManager(model, kernel="torch") if path == "torch" else ExpertManager(model, kernel="native", isa=path)


def snapshot(model: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def bit_identical(model: nn.Module, snap: dict[str, torch.Tensor]) -> bool:
    return all(torch.equal(v, snap[k]) for k, v in model.state_dict().items())


class Odd(nn.Module):
    """Row and column tails of every kind, Conv1D orientation, a MultiheadAttention's packed in_proj."""

    def __init__(self) -> None:
        super().__init__()
        from transformers.pytorch_utils import Conv1D

        self.a = nn.Linear(37, 100)  # 100 rows: 16 tiles of 6 + 4
        self.b = nn.Linear(100, 17)  # 17 rows, 100 columns: a 4-column tail
        self.c = nn.Linear(200, 129)  # 129 rows: ... + 2 + 1
        self.d = nn.Linear(1, 1)
        self.e = Conv1D(70, 33)  # weight [33, 70]: the delta transposed
        self.f = nn.MultiheadAttention(24, 4)  # in_proj_weight [72, 24]


TARGETS = {
    "a": "weight",
    "b": "weight",
    "c": "weight",
    "d": "weight",
    "e": "weight",
    "f": "in_proj_weight",
    "f.out_proj": "weight",
}


def expert_for(model: nn.Module, r: int, seed: int, factor_dtype: torch.dtype, b_std: float = 0.05) -> Expert:
    gen = torch.Generator().manual_seed(seed)
    modules = dict(model.named_modules())
    lora = {}
    for path, attr in TARGETS.items():
        w = getattr(modules[path], attr)
        in_f, out_f = (w.shape[0], w.shape[1]) if path == "e" else (w.shape[1], w.shape[0])
        lora[path] = (
            (torch.randn(r, in_f, generator=gen) * 0.1).to(factor_dtype),
            (torch.randn(out_f, r, generator=gen) * b_std).to(factor_dtype),
        )
    return Expert(metadata=ExpertMetadata(alpha=float(2 * r)), lora=lora)


def exact(
    w0: torch.Tensor, a: torch.Tensor, b: torch.Tensor, s: float, transposed: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """(x = W0 + s B @ A in float64, |W0| + |s| |B| @ |A|) in the weight's orientation."""
    d, mag = s * (b.double() @ a.double()), abs(s) * (b.double().abs() @ a.double().abs())
    if transposed:
        d, mag = d.t(), mag.t()
    return w0.double() + d, w0.double().abs() + mag


def ulp(x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    fi = torch.finfo(dtype)
    return torch.clamp(fi.eps * x.abs(), min=fi.smallest_normal * fi.eps)


# ============================================================================ every path vs float64
CASES = [
    (r, dtype, fdt)
    for r in (1, 2, 3, 8, 16, 31, 40, 64)
    for dtype in (torch.float32, torch.bfloat16, torch.float16)
    for fdt in (torch.float32, torch.bfloat16)
]


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize(
    ("r", "dtype", "factor_dtype"), CASES, ids=[f"r{r}-{str(d)[6:]}-{str(f)[6:]}factors" for r, d, f in CASES]
)
def test_every_path_against_float64(path: str, r: int, dtype: torch.dtype, factor_dtype: torch.dtype) -> None:
    torch.manual_seed(r)
    model = Odd().to(dtype)
    pristine = snapshot(model)
    expert = expert_for(model, r, seed=r, factor_dtype=factor_dtype)
    manager = manager_for(model, path)
    report = manager.activate(expert)
    assert report.kernel == ("avx512" if path == "amx" and factor_dtype == torch.float32 else path)
    eps32 = torch.finfo(torch.float32).eps
    state = model.state_dict()
    for target, attr in TARGETS.items():
        name = f"{target}.{attr}"
        a, b = expert.lora[target]
        x, mag = exact(pristine[name], a, b, expert.scale, transposed=target == "e")
        bound = ulp(x, dtype) / 2 + (r + 2) * eps32 * mag  # see the module docstring
        err = (state[name].double() - x).abs()
        assert (err <= bound).all(), f"{name}: worst {float((err - bound).max()):.3g} over the bound"
    manager.deactivate()
    assert bit_identical(model, pristine)


@pytest.mark.parametrize("path", [p for p in PATHS if p != "torch"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=["fp32", "bf16", "fp16"])
def test_native_paths_are_deterministic_and_split_independent(path: str, dtype: torch.dtype) -> None:
    """The same bits for any thread count (rows split differently), so a rollback re-merge is exact."""
    model = Odd().to(dtype)
    expert = expert_for(model, 16, seed=3, factor_dtype=torch.float32)
    results = []
    for threads in (1, 2, 3):
        m = copy.deepcopy(model)
        ExpertManager(m, kernel="native", isa=path, num_threads=threads).activate(expert)
        results.append(snapshot(m))
    assert all(bit_identical_dicts(results[0], other) for other in results[1:])


def bit_identical_dicts(x: dict[str, torch.Tensor], y: dict[str, torch.Tensor]) -> bool:
    return x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x)


# ============================================================================ non-finite results
def _overflow_fp16(model: nn.Module) -> Expert:
    e = expert_for(model, 4, seed=1, factor_dtype=torch.float32)
    a, b = e.lora["c"]
    e.lora["c"] = (a, b * 1e6)  # finite factors, merged weights beyond 65504
    return e


def _overflow_fp32(model: nn.Module) -> Expert:
    e = expert_for(model, 4, seed=1, factor_dtype=torch.float32)
    a, b = e.lora["b"]
    e.lora["b"] = (a * 1e20, b * 1e20)  # the float32 product itself overflows
    return e


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize(
    ("dtype", "make"),
    [(torch.float16, _overflow_fp16), (torch.bfloat16, _overflow_fp32), (torch.float32, _overflow_fp32)],
    ids=["fp16", "bf16", "fp32"],
)
@pytest.mark.parametrize("over_active", [False, True], ids=["from-base", "rollback-to-active"])
def test_non_finite_results_are_refused_and_rolled_back(
    path: str, dtype: torch.dtype, make: object, over_active: bool
) -> None:
    model = Odd().to(dtype)
    manager = manager_for(model, path)
    if over_active:
        manager.activate(expert_for(model, 4, seed=9, factor_dtype=torch.float32))
    before = snapshot(model)
    with pytest.raises(NonFiniteError, match="NaN or Inf"):
        manager.activate(make(model))  # type: ignore[operator]
    assert bit_identical(model, before)


@pytest.mark.parametrize("path", PATHS)
def test_a_weight_holding_inf_is_checked_not_assumed_finite(path: str) -> None:
    model = Odd()
    with torch.no_grad():
        model.a.weight[3, 5] = float("inf")  # max |W0| is Inf: no bound can skip the check
    before = snapshot(model)
    with pytest.raises(NonFiniteError):
        manager_for(model, path).activate(expert_for(model, 4, seed=2, factor_dtype=torch.float32))
    assert bit_identical(model, before)


def test_the_overflow_bound_holds_and_refuses_what_it_cannot_prove() -> None:
    from manager.merge.engine import Engine

    gen = torch.Generator().manual_seed(0)
    for trial in range(20):
        w = nn.Parameter(torch.randn(40, 30, generator=gen))
        a, b = torch.randn(8, 30, generator=gen) * 10 ** (trial % 5), torch.randn(40, 8, generator=gen)
        target = Engine(None, 1).factors("t", "linear", w, a, b, False, -1.5)
        assert target.delta_bound >= float((1.5 * (b.double() @ a.double())).abs().max())
    assert safe_from_overflow(1.0, 10.0, torch.float16)
    assert not safe_from_overflow(65000.0, 600.0, torch.float16)
    assert not safe_from_overflow(float("nan"), 1.0, torch.float32)
    assert not safe_from_overflow(float("inf"), 1.0, torch.bfloat16)


# ============================================================================ the C harness
def _run_harness(binary: Path, isa: str, runner: list[str]) -> str:
    res = subprocess.run([*runner, str(binary), isa], capture_output=True, text=True, timeout=600)
    if res.returncode == 2:
        pytest.skip(f"the harness found no {isa} path to check: {res.stdout.strip()}")
    assert res.returncode == 0 and "FAIL" not in res.stdout, res.stdout[-4000:] + res.stderr[-2000:]
    return res.stdout


@pytest.mark.parametrize("isa", [i for i in ("avx2", "avx512", "neon") if i in INFO["available"]] or ["none"])
def test_c_harness_native(isa: str, tmp_path: Path) -> None:
    if isa == "none":
        pytest.skip(f"no native path on this CPU ({INFO['detail']})")
    if CC is None:
        pytest.skip("no C compiler")
    binary = tmp_path / "harness"
    subprocess.run(
        [CC, "-O2", "-std=gnu11", str(HERE / "kernel_harness.c"), "-o", str(binary), "-lm"],
        check=True,
        capture_output=True,
        timeout=300,
    )
    out = _run_harness(binary, isa, [])
    assert "ok 393 cases" in out


def test_c_harness_neon_under_qemu(tmp_path: Path) -> None:
    """The NEON path's results, as an aarch64 binary under qemu-user (correctness only; no ARM timing)."""
    cross, qemu = shutil.which("aarch64-linux-gnu-gcc"), shutil.which("qemu-aarch64")
    if cross is None or qemu is None:
        pytest.skip("needs aarch64-linux-gnu-gcc and qemu-aarch64 (apt-get install gcc-aarch64-linux-gnu qemu-user)")
    binary = tmp_path / "harness-aarch64"
    built = subprocess.run(
        [cross, "-O2", "-std=gnu11", "-static", str(HERE / "kernel_harness.c"), "-o", str(binary), "-lm"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert built.returncode == 0, built.stderr[-2000:]
    out = _run_harness(binary, "neon", [qemu])
    assert "ok 393 cases" in out


# ============================================================================ choosing the path
def _kernel_info_in_subprocess(env: dict[str, str]) -> dict[str, object]:
    code = (
        "import json, os; from manager.merge import kernel_info; i = kernel_info(); "
        "i['library_dir_mode'] = os.stat(os.path.dirname(i['library'])).st_mode & 0o777 if i['library'] else None; "
        "print(json.dumps(i))"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env={**os.environ, **env}, cwd=ROOT, timeout=300
    )
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])  # type: ignore[no-any-return]


@pytest.mark.skipif("avx2" not in INFO["available"], reason="the CPU has no AVX2 path")
def test_coral_merge_isa_forces_the_avx2_path(tmp_path: Path) -> None:
    info = _kernel_info_in_subprocess({"CORAL_MERGE_ISA": "avx2", "CORAL_CACHE_DIR": str(tmp_path)})
    assert info["isa"] == "avx2" and info["native"]
    model = Odd()
    assert ExpertManager(model, isa="avx2").activate(expert_for(model, 8, 1, torch.float32)).kernel == "avx2"


def test_an_unknown_or_missing_isa_is_a_clear_error() -> None:
    with pytest.raises(ConfigError, match="is not one of"):
        ExpertManager(Odd(), isa="sse9")
    missing = next((i for i in ("neon", "avx2", "avx512", "amx") if i not in INFO["available"]), None)
    if missing is not None:
        with pytest.raises(ConfigError, match=f"cannot run the {missing}") as info:
            ExpertManager(Odd(), isa=missing)
        assert "torch" in (info.value.fix or "")
    assert ExpertManager(Odd(), isa="torch").activate(expert_for(Odd(), 4, 1, torch.float32)).kernel == "torch"


# ============================================================================ where the library comes from
def test_private_dir_is_created_0700_and_checked(tmp_path: Path) -> None:
    made, why = private_dir(tmp_path / "a" / "kernels")
    assert made is not None and why == "" and (made.stat().st_mode & 0o777) == 0o700
    open_dir = tmp_path / "open"
    open_dir.mkdir()
    open_dir.chmod(0o777)
    assert private_dir(open_dir)[0] is None and "writable by other users" in private_dir(open_dir)[1]
    (tmp_path / "link").symlink_to(made)
    assert private_dir(tmp_path / "link")[0] is None
    shared_parent = tmp_path / "shared"
    shared_parent.mkdir()
    shared_parent.chmod(0o777)  # another user could rename the folder below and put their own in its place
    assert private_dir(shared_parent / "kernels")[0] is None
    sticky = tmp_path / "sticky"
    sticky.mkdir()
    sticky.chmod(0o1777)  # like /tmp: others cannot rename what is ours
    assert private_dir(sticky / "kernels")[0] is not None
    loose = tmp_path / "loose"
    loose.mkdir(mode=0o755)  # ours, never writable by others: tightened to 0700
    assert private_dir(loose)[0] == loose and (loose.stat().st_mode & 0o777) == 0o700
    if os.geteuid() == 0:
        theirs = tmp_path / "theirs"
        theirs.mkdir(mode=0o700)
        os.chown(theirs, 65534, 65534)
        assert private_dir(theirs)[0] is None and "belongs to uid 65534" in private_dir(theirs)[1]


PLANT = textwrap.dedent("""
    #include <stdio.h>
    __attribute__((constructor)) static void planted(void) { FILE* f = fopen(MARKER, "w"); if (f) fclose(f); }
    int coral_abi(void) { return 2; }
""")


def _plant(path: Path, marker: Path, tmp: Path) -> None:
    src = tmp / "plant.c"
    src.write_text(PLANT)
    subprocess.run([CC, "-shared", "-fPIC", f'-DMARKER="{marker}"', str(src), "-o", str(path)], check=True, timeout=120)  # type: ignore[list-item]


@pytest.mark.skipif(CC is None or not INFO["native"], reason="needs a C compiler and a native path")
@pytest.mark.parametrize("how", ["file-writable-by-others", "folder-writable-by-others", "file-of-another-user"])
def test_a_planted_library_is_never_loaded(how: str, tmp_path: Path) -> None:
    if how == "file-of-another-user" and os.geteuid() != 0:
        pytest.skip("making a file of another user needs root")
    cache = tmp_path / "cache"
    kernels = cache / "kernels"
    kernels.mkdir(parents=True, mode=0o700)
    planted, marker = kernels / library_name(CC), tmp_path / "planted-code-ran"
    _plant(planted, marker, tmp_path)
    if how == "file-writable-by-others":
        planted.chmod(0o666)
    elif how == "folder-writable-by-others":
        planted.chmod(0o700)
        kernels.chmod(0o777)
    else:
        os.chown(planted, 65534, 65534)
    info = _kernel_info_in_subprocess({"CORAL_CACHE_DIR": str(cache), "CC": str(CC)})
    assert not marker.exists(), "the planted library's code ran"
    assert info["native"] and info["library"] != str(planted)
    assert any(("not loaded" in n or "not used" in n) for n in info["notes"]), info["notes"]  # type: ignore[union-attr]
    assert not str(info["library"]).startswith(str(kernels))


@pytest.mark.skipif(CC is None or not INFO["native"], reason="needs a C compiler and a native path")
def test_an_unwritable_cache_builds_into_a_fresh_private_folder(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "kernels").write_text("not a folder")
    info = _kernel_info_in_subprocess({"CORAL_CACHE_DIR": str(cache), "CC": str(CC)})
    library = Path(str(info["library"]))
    assert info["native"] and library.name == library_name(CC)
    assert not str(library).startswith(str(cache))
    assert "coral-kernels-" in library.parent.name  # tempfile.mkdtemp: a name no one can predict
    assert info["library_dir_mode"] == 0o700
