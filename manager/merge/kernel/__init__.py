"""The native merge kernel: ``coral_merge.c`` (shipped beside this file), compiled once and loaded with ctypes.

``load_native()`` compiles the C source with the machine's compiler (``-O3 -march=native``) into
``$CORAL_CACHE_DIR/kernels`` the first time it is needed and returns a :class:`Native` handle,
or None where the kernel cannot run (the reason is in :func:`kernel_info`).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import torch

__all__ = ["DTYPE_CODE", "F_AMX", "F_NT", "Job", "Native", "kernel_info", "load_native", "native_reason"]

F_AMX = 1
F_NT = 2
DTYPE_CODE = {torch.float32: 0, torch.bfloat16: 1, torch.float16: 2}
SOURCE_NAME = "coral_merge.c"


class Job(ctypes.Structure):
    """One row range of one target (``coral_job`` in the C source)."""

    _fields_ = [
        ("w", ctypes.c_void_p), ("w0", ctypes.c_void_p), ("l", ctypes.c_void_p), ("R", ctypes.c_void_p),
        ("m0", ctypes.c_int64), ("m1", ctypes.c_int64), ("n", ctypes.c_int64), ("r", ctypes.c_int64),
        ("scale", ctypes.c_float), ("dtype", ctypes.c_int32), ("flags", ctypes.c_int32), ("nonfinite", ctypes.c_int32),
    ]


@dataclass
class Native:
    lib: Any
    amx: bool
    path: Path

    def run(self, jobs: list[Job]) -> list[Job]:
        arr = (Job * len(jobs))(*jobs)
        rc = self.lib.coral_merge(arr, len(jobs))  # ctypes releases the GIL for the call
        if rc != 0:
            raise RuntimeError(f"the native merge kernel refused its arguments (rc={rc})")
        return list(arr)


_native_state: dict[str, Any] = {}
_native_lock = threading.Lock()


def kernel_source() -> str:
    return resources.files(__package__).joinpath(SOURCE_NAME).read_text()


def _kernel_dir() -> Path:
    from manager import constants

    try:
        base = constants.load().cache_dir / "kernels"
        base.mkdir(parents=True, exist_ok=True)
        if os.access(base, os.W_OK):
            return base
    except (OSError, Exception):  # a read-only or misconfigured cache must not stop merging
        pass
    fallback = Path(tempfile.gettempdir()) / f"coral-kernels-{os.getuid()}"
    fallback.mkdir(parents=True, exist_ok=True)
    return fallback


def _cpu_signature() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("flags"):
                    return line.strip()
    except OSError:
        pass
    return platform.processor()


def load_native() -> Native | None:
    """Compile (once per machine and source) and load the kernel; None where it cannot run."""
    with _native_lock:
        if "native" in _native_state:
            return _native_state["native"]  # type: ignore[no-any-return]
        native: Native | None = None
        reason = ""
        try:
            if platform.system() != "Linux" or platform.machine() not in ("x86_64", "AMD64"):
                raise OSError(f"no native kernel for {platform.system()}/{platform.machine()}")
            if " avx512f" not in _cpu_signature() + " ":
                raise OSError("the CPU has no AVX-512")
            cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
            if not cc:
                raise OSError("no C compiler (cc/gcc/clang) on PATH")
            source = kernel_source()
            flags = ["-O3", "-march=native", "-shared", "-fPIC", "-std=gnu11"]
            key = hashlib.sha256("\0".join([source, cc, *flags, _cpu_signature()]).encode()).hexdigest()[:20]
            so = _kernel_dir() / f"merge-{key}.so"
            if not so.exists():
                with tempfile.TemporaryDirectory() as tmp:
                    src = Path(tmp) / SOURCE_NAME
                    src.write_text(source)
                    out = Path(tmp) / "coral_merge.so"
                    res = subprocess.run([cc, *flags, str(src), "-o", str(out)], capture_output=True, text=True, timeout=300)
                    if res.returncode != 0:
                        raise OSError(f"compiling the merge kernel failed: {res.stderr[-2000:]}")
                    staged = so.with_suffix(f".{os.getpid()}.tmp")
                    shutil.copyfile(out, staged)
                    os.replace(staged, so)  # atomic: concurrent processes never load a half-written library
            lib = ctypes.CDLL(str(so))
            lib.coral_merge.argtypes = [ctypes.c_void_p, ctypes.c_int64]
            lib.coral_merge.restype = ctypes.c_int
            if lib.coral_abi() != 1 or not (lib.coral_caps() & 1):
                raise OSError("the compiled kernel has no AVX-512 path")
            amx = bool(lib.coral_caps() & 2) and lib.coral_amx_init() == 0
            native = Native(lib=lib, amx=amx, path=so)
            reason = "avx512+amx" if amx else "avx512"
        except (OSError, subprocess.SubprocessError, AttributeError) as exc:
            native, reason = None, str(exc)
        _native_state["native"] = native
        _native_state["reason"] = reason
        return native


def native_reason() -> str:
    """Why the native kernel is (not) available, after :func:`load_native`."""
    return str(_native_state.get("reason", ""))


def kernel_info() -> dict[str, Any]:
    """Which merge kernel this process uses and why (benchmarks print it)."""
    native = load_native()
    return {
        "native": native is not None,
        "amx": bool(native and native.amx),
        "detail": native_reason(),
        "library": str(native.path) if native else None,
    }
