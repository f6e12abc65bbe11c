"""The native merge kernel: ``coral_merge.c`` (shipped beside this file), built once and loaded with ctypes.

The library is compiled for the machine's architecture only (``cc -O3 -shared -fPIC``, no
``-march``): its SIMD paths carry their own target attributes and the ISA is chosen at run
time (CPUID on x86-64), so one build serves every CPU of its architecture (see the C file).

Where it is built and loaded from (no code is ever loaded from a folder another user can write):

* ``$CORAL_CACHE_DIR/kernels``, created ``0700``; used only while it is a real folder owned
  by this user that no group or other user can write, and whose parent folders no other user
  can write either (sticky ones like ``/tmp`` aside). Its ``.so`` is loaded only if it is a
  regular file owned by this user and writable by no one else; otherwise it is not used.
* else a fresh private folder (``tempfile.mkdtemp``, ``0700``), built into for this process
  and removed at exit.

``CORAL_MERGE_ISA`` (or ``ExpertManager(isa=...)``) picks the path: ``amx``, ``avx512``,
``avx2``, ``neon``, or ``torch`` (no native kernel); by default the best one the CPU has.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import hashlib
import os
import platform
import shutil
import stat
import subprocess
import tempfile
import threading
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from manager.errors import ConfigError

__all__ = [
    "DTYPE_CODE",
    "F_AMX",
    "F_CHECK",
    "F_NT",
    "ISAS",
    "ISA_ENV",
    "PANEL",
    "Job",
    "Native",
    "cpu_description",
    "kernel_info",
    "library_name",
    "load_native",
    "native_reason",
    "private_dir",
]

F_AMX = 1
F_NT = 2
F_CHECK = 4
PANEL = 16  # columns per packed panel of R on the AVX2 and NEON paths
DTYPE_CODE = {torch.float32: 0, torch.bfloat16: 1, torch.float16: 2}
SOURCE_NAME = "coral_merge.c"
ABI = 2
ISA_ENV = "CORAL_MERGE_ISA"
_BIT = {"avx2": 1, "avx512": 2, "bf16": 4, "amx": 8, "neon": 16}
#: Paths in order of preference; "amx" is the AVX-512 path plus AMX tiles for bf16-exact factors.
ISAS = ("amx", "avx512", "avx2", "neon")
_CHOICES = (*ISAS, "torch")


class Job(ctypes.Structure):
    """One row range of one target (``coral_job`` in the C source)."""

    _fields_ = [
        ("w", ctypes.c_void_p),
        ("w0", ctypes.c_void_p),
        ("l", ctypes.c_void_p),
        ("R", ctypes.c_void_p),
        ("m0", ctypes.c_int64),
        ("m1", ctypes.c_int64),
        ("n", ctypes.c_int64),
        ("r", ctypes.c_int64),
        ("scale", ctypes.c_float),
        ("dtype", ctypes.c_int32),
        ("flags", ctypes.c_int32),
        ("nonfinite", ctypes.c_int32),
    ]


@dataclass(frozen=True)
class Native:
    """The loaded library and the ISA path this handle runs."""

    lib: Any
    path: Path
    isa: str  # "amx", "avx512", "avx2" or "neon"
    mask: int  # the ISA bits passed to coral_merge

    @property
    def amx(self) -> bool:
        return self.isa == "amx"

    @property
    def panels(self) -> bool:
        """The AVX2 and NEON paths take L pre-scaled and R packed in panels (see the C file)."""
        return self.isa in ("avx2", "neon")

    def run(self, jobs: list[Job]) -> list[Job]:
        arr = (Job * len(jobs))(*jobs)
        rc = self.lib.coral_merge(arr, len(jobs), self.mask)  # ctypes releases the GIL for the call
        if rc != 0:
            raise RuntimeError(f"the native merge kernel refused its arguments (rc={rc})")
        return list(arr)


_state: dict[str, Any] = {}
_lock = threading.Lock()


def kernel_source() -> str:
    return resources.files(__package__).joinpath(SOURCE_NAME).read_text()


# ============================================================================ private folders
def _safe_ancestors(path: Path) -> str | None:
    """Why a parent of ``path`` lets another user replace it (None when none does)."""
    uid = os.geteuid()
    for parent in path.parents:
        try:
            st = os.stat(parent)
        except OSError as exc:
            return f"{parent}: {exc}"
        if st.st_uid not in (uid, 0):
            return f"{parent} belongs to uid {st.st_uid}"
        if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH) and not st.st_mode & stat.S_ISVTX:
            return f"{parent} is writable by other users"
    return None


def private_dir(path: Path) -> tuple[Path | None, str]:
    """``path`` created ``0700`` or checked private; (None, why) where it cannot be trusted.

    Private: a real folder (not a link), owned by this user, writable by no group or other
    user, under parents that no other user can write (sticky folders such as ``/tmp`` excepted).
    """
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.mkdir(path, 0o700)
        except FileExistsError:
            pass
        st = os.lstat(path)
    except OSError as exc:
        return None, f"{path}: {exc}"
    if not stat.S_ISDIR(st.st_mode):
        return None, f"{path} is not a folder (a link or a file)"
    if st.st_uid != os.geteuid():
        return None, f"{path} belongs to uid {st.st_uid}, not to this user ({os.geteuid()})"
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return None, f"{path} is writable by other users (mode {stat.S_IMODE(st.st_mode):o})"
    why = _safe_ancestors(path)
    if why:
        return None, why
    if stat.S_IMODE(st.st_mode) != 0o700:
        try:
            os.chmod(path, 0o700)  # ours and never writable by others: tighten what an older version made
        except OSError:
            pass
    return path, ""


def _trusted_file(path: Path) -> str | None:
    """Why ``path`` must not be loaded (None when it may): a regular file of ours, writable by us alone."""
    st = os.lstat(path)
    if not stat.S_ISREG(st.st_mode):
        return f"{path} is not a regular file"
    if st.st_uid != os.geteuid():
        return f"{path} belongs to uid {st.st_uid}"
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return f"{path} is writable by other users"
    return None


def _cache_kernel_dir() -> tuple[Path | None, str]:
    from manager import constants

    try:
        base = constants.load().cache_dir / "kernels"
    except Exception as exc:  # a misconfigured cache must not stop merging: a private temp folder serves
        return None, f"no cache folder ({exc})"
    return private_dir(base)


def _ephemeral_dir() -> Path:
    tmp = Path(tempfile.mkdtemp(prefix="coral-kernels-"))  # 0700, a fresh name
    atexit.register(shutil.rmtree, tmp, True)
    return tmp


# ============================================================================ building and loading
def _compiler() -> str:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if not cc:
        raise OSError("no C compiler (cc/gcc/clang) on PATH")
    return cc


def _compile(cc: str, flags: list[str], source: str) -> bytes:
    with tempfile.TemporaryDirectory(prefix="coral-build-") as tmp:  # 0700, a fresh name
        src = Path(tmp) / SOURCE_NAME
        src.write_text(source)
        out = Path(tmp) / "coral_merge.so"
        res = subprocess.run([cc, *flags, str(src), "-o", str(out)], capture_output=True, text=True, timeout=300)
        if res.returncode != 0:
            raise OSError(f"compiling the merge kernel failed: {res.stderr[-2000:]}")
        return out.read_bytes()


def _install(data: bytes, dest: Path) -> None:
    """Write ``data`` to ``dest`` (mode 0700) atomically: a concurrent process never loads a half-written library."""
    fd, staged = tempfile.mkstemp(dir=dest.parent, prefix=dest.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.chmod(staged, 0o700)
        os.replace(staged, dest)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(staged)
        raise


FLAGS = ("-O3", "-std=gnu11", "-shared", "-fPIC")


def library_name(cc: str | None = None, source: str | None = None) -> str:
    """The file name of the built library: a digest of the source, the compiler, the flags and the platform."""
    cc = cc or _compiler()
    source = source if source is not None else kernel_source()
    parts = [source, cc, *FLAGS, platform.system(), platform.machine().lower()]
    return f"merge-{hashlib.sha256(chr(0).join(parts).encode()).hexdigest()[:20]}.so"


def _library() -> tuple[Any, Path, int]:
    """(ctypes library, its path, the CPU's ISA bits), built and loaded once per process."""
    if "lib" in _state:
        return _state["lib"]  # type: ignore[no-any-return]
    system, machine = platform.system(), platform.machine().lower()
    if system not in ("Linux", "Darwin") or machine not in ("x86_64", "amd64", "aarch64", "arm64"):
        raise OSError(f"no native kernel for {system}/{machine}")
    cc = _compiler()
    source = kernel_source()
    name = library_name(cc, source)
    folder, why = _cache_kernel_dir()
    notes: list[str] = []
    so: Path | None = None
    data: bytes | None = None
    if folder is not None:
        candidate = folder / name
        if not os.path.lexists(candidate):
            data = _compile(cc, list(FLAGS), source)
            try:
                _install(data, candidate)
            except OSError as exc:
                notes.append(f"cannot write {folder}: {exc}")
        if os.path.lexists(candidate):
            bad = _trusted_file(candidate)
            if bad is None:
                so = candidate
            else:
                notes.append(f"not loaded: {bad}")
    else:
        notes.append(f"cache folder not used: {why}")
    if so is None:
        so = _ephemeral_dir() / name
        _install(data if data is not None else _compile(cc, list(FLAGS), source), so)
    lib = ctypes.CDLL(str(so))
    lib.coral_merge.argtypes = [ctypes.c_void_p, ctypes.c_int64, ctypes.c_int]
    lib.coral_merge.restype = ctypes.c_int
    if lib.coral_abi() != ABI:
        raise OSError(f"{so} has kernel ABI {lib.coral_abi()}, not {ABI}")
    _state["lib"] = (lib, so, int(lib.coral_isas()))
    _state["notes"] = notes
    return _state["lib"]  # type: ignore[no-any-return]


def available_isas(bits: int) -> list[str]:
    """The ISA paths a CPU with these capability bits runs, best first."""
    have = []
    if bits & _BIT["avx512"] and bits & _BIT["amx"]:
        have.append("amx")
    if bits & _BIT["avx512"]:
        have.append("avx512")
    if bits & _BIT["avx2"]:
        have.append("avx2")
    if bits & _BIT["neon"]:
        have.append("neon")
    return have


def _mask(isa: str, bits: int) -> int:
    if isa == "amx":
        return _BIT["avx512"] | _BIT["amx"] | (bits & _BIT["bf16"])
    if isa == "avx512":
        return _BIT["avx512"] | (bits & _BIT["bf16"])
    return _BIT[isa]


def requested_isa(isa: str | None) -> str | None:
    """The ISA asked for by ``isa`` or ``$CORAL_MERGE_ISA`` (None: the best available)."""
    choice = isa if isa is not None else (os.environ.get(ISA_ENV) or None)
    if choice is None:
        return None
    choice = choice.strip().lower()
    if choice not in _CHOICES:
        where = "isa" if isa is not None else ISA_ENV
        raise ConfigError(
            f"{where}={choice!r} is not one of {', '.join(_CHOICES)}",
            field=where,
            fix=f"Unset {ISA_ENV} for the best path this CPU has, or name one of those.",
        )
    return choice


def load_native(isa: str | None = None) -> Native | None:
    """The kernel for ``isa`` (or ``$CORAL_MERGE_ISA``, else the best the CPU has); None where none runs.

    Raises :class:`ConfigError` when a named ISA is unknown or this CPU cannot run it.
    """
    choice = requested_isa(isa)
    if choice == "torch":
        _state.setdefault("reason", f"{ISA_ENV}/isa asks for the torch path")
        return None
    with _lock:
        try:
            lib, so, bits = _library()
        except (OSError, subprocess.SubprocessError, AttributeError) as exc:
            _state["reason"] = str(exc)
            if choice is not None:
                raise ConfigError(
                    f"the native merge kernel ({choice}) is not available here: {exc}",
                    field="isa",
                    fix="Install a C compiler (cc), or use the torch path.",
                ) from None
            return None
        have = available_isas(bits)
        if choice is None:
            if not have:
                _state["reason"] = "the CPU has none of the kernel's paths (AVX2+FMA+F16C, AVX-512, NEON)"
                return None
            choice = have[0]
        elif choice not in have:
            raise ConfigError(
                f"this CPU cannot run the {choice} merge path (it has: {', '.join(have) or 'none'})",
                field="isa",
                fix=f"Use one of {have} or 'torch', or unset {ISA_ENV}.",
            )
        if choice == "amx" and lib.coral_amx_init() != 0:
            if isa is not None or os.environ.get(ISA_ENV):
                raise ConfigError("the kernel cannot enable AMX here (the OS refused the tile state)", field="isa")
            choice = "avx512"
        _state["reason"] = choice
        return Native(lib=lib, path=so, isa=choice, mask=_mask(choice, bits))


def native_reason() -> str:
    """Which path runs, or why no native kernel does (after :func:`load_native`)."""
    return str(_state.get("reason", ""))


def cpu_description() -> dict[str, Any]:
    """The CPU's model and the SIMD flags that choose a path (benchmarks print them)."""
    fields: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                key, _, value = line.partition(":")
                fields.setdefault(key.strip(), value.strip())  # the first processor's
    except OSError:
        pass
    model = fields.get("model name") or fields.get("Model") or platform.processor() or platform.machine()
    if "CPU implementer" in fields and "model name" not in fields:
        model += f" (implementer {fields['CPU implementer']}, part {fields.get('CPU part', '?')})"
    flags = set((fields.get("flags") or fields.get("Features") or "").split())
    wanted = (
        "avx2",
        "fma",
        "f16c",
        "avx512f",
        "avx512bw",
        "avx512vl",
        "avx512dq",
        "avx512_bf16",
        "amx_tile",
        "amx_bf16",
        "asimd",
        "fphp",
        "asimdhp",
        "bf16",
        "sve",
    )
    return {"model": model, "machine": platform.machine(), "flags": [f for f in wanted if f in flags]}


def kernel_info(isa: str | None = None) -> dict[str, Any]:
    """Which merge path this process uses and why, with the CPU it runs on (benchmarks print it)."""
    try:
        native = load_native(isa)
    except ConfigError as exc:
        native, reason = None, exc.message
    else:
        reason = native_reason()
    lib = _state.get("lib")
    return {
        "native": native is not None,
        "isa": native.isa if native else "torch",
        "amx": bool(native and native.amx),
        "available": available_isas(lib[2]) if lib else [],
        "detail": reason,
        "library": str(native.path) if native else None,
        "notes": list(_state.get("notes", [])),
        "cpu": cpu_description(),
    }
