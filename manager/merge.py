"""The merge engine: switch a frozen backbone between LoRA experts, exactly and near memory speed.

``ExpertManager(model)`` keeps a *pristine* copy of every tensor an expert touches (made
lazily, the first time a target is touched; never the whole state dict) and builds each
merged weight straight from it::

    W <- cast_to_W_dtype( W0 + scale * (B @ A) )        # B @ A in float32, one rounding at the end

so restoring is a plain copy of ``W0`` and is bit-exact after any number of switches, in
every dtype (a delta is never subtracted). Saved whole modules (PEFT ``modules_to_save``)
are swapped in by pointer and the originals put back the same way.

Guarantees
----------
* **Validated before touched.** ``activate`` checks all of an expert first: backbone hash
  (when both sides know one), every target exists and is an ``nn.Linear`` or transformers'
  ``Conv1D`` (whose weight is ``[in, out]``: the delta is added transposed), the factor
  shapes fit the layer, one rank, finite values, saved modules exist with the right shapes,
  no target inside a saved module. Any failure raises a :mod:`manager.errors` class and
  the model is bit-identical to before the call. An expert that matches no module is an
  error, not a silent base model.
* **Non-finite results are refused too.** The kernel flags NaN/Inf produced by the cast
  (a float16 overflow, say); the switch is then rolled back (targets re-merged from the
  pristine copies for the previous expert, or restored) and :class:`NonFiniteError` raised.
* **Thread safety.** Wrap forward passes in ``with manager.inference():`` (a shared lock;
  many threads may run inference at once). ``activate``/``deactivate`` load and validate
  outside the lock and take it exclusively only to write tensors, so a forward pass never
  sees a half-switched model and inference keeps running while an expert loads. Forward
  passes *outside* ``inference()`` are not protected. ``inference()`` may nest in one
  thread; calling ``activate`` inside it raises (it would deadlock).
* **Prepared switching.** ``prepare(expert)`` (or ``prepare(expert, background=True)``)
  builds the merged weights off the critical path; activating that expert then swaps
  ``param.data`` pointers (microseconds per target). Memory cost: one extra copy of the
  targeted tensors per prepared expert (for a 0.8B VLA with q/k/v/o of 24 layers targeted:
  264 MB in bf16, 528 MB in fp32), plus the replaced buffers, recycled by the next
  ``prepare``; ``release_prepared()`` frees both. Pointer swaps change tensor identity:
  do not combine them with CUDA graphs or anything else holding the old storage.
* **Cache.** Decoded experts loaded from paths and their device-ready factors live in an
  in-memory LRU bounded by ``cache_bytes`` (the active expert is held besides).

Kernel
------
On x86-64 CPUs with AVX-512 a small C kernel (source below, compiled once per machine
with ``cc -O3 -march=native`` into ``$CORAL_CACHE_DIR/kernels``) fuses restore and merge
per row block: a block of ``B @ A`` is computed in float32 (AMX bf16 tiles when both
factors are exactly bf16 and the CPU has AMX: their products are exact in float32; AVX-512
FMA otherwise), added to the pristine block and cast once while the block is in L1, then
stored with streaming stores for large switches, so memory traffic is that of one read of
``W0`` and one write of ``W``. Rows are split over ``num_threads`` threads (default:
``torch.get_num_threads()``). Elsewhere (CUDA, other CPUs, no compiler, ``kernel="torch"``)
the same formula runs blocked in torch: ``addmm`` on a float32 copy of a block of ``W0``,
one cast into ``W``.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import math
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import time
from collections import OrderedDict
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from manager.errors import (
    BackboneMismatchError,
    ConfigError,
    ExpertValidationError,
    NonFiniteError,
    RankMismatchError,
    RoutingError,
    ShapeMismatchError,
    TargetNotFoundError,
    UnsupportedLayerError,
)
from manager.expert import Expert, load_expert
from manager.types import Resolution, Resolver

__all__ = ["ActivationReport", "ExpertManager", "PreparedExpert", "kernel_info"]

DEFAULT_CACHE_BYTES = 1 << 30
#: Switches moving more than this many bytes use streaming stores (the result would not fit in cache anyway).
STREAMING_STORE_BYTES = 64 << 20
_TORCH_BLOCK_ELEMS = 1 << 18  # 1 MiB of float32 scratch per block on the torch path (fits in L2)


# ============================================================================ the native kernel
_KERNEL_SOURCE = r"""/* CORAL fused restore-and-merge kernel: W[i, :] = cast(W0[i, :] + scale * (L[i, :] @ R)).
 * Built at first use by manager.merge with the machine's compiler (-O3 -march=native). */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#if defined(__x86_64__) && defined(__AVX512F__) && defined(__AVX512BW__) && defined(__AVX512VL__)
#define CORAL_AVX512 1
#include <immintrin.h>
#if defined(__AMX_TILE__) && defined(__AMX_BF16__) && defined(__linux__)
#define CORAL_AMX 1
#include <unistd.h>
#include <sys/syscall.h>
#endif
#endif

typedef struct {
  void* w; const void* w0; const void* l; const void* R;
  int64_t m0, m1, n, r;
  float scale; int32_t dtype; int32_t flags; int32_t nonfinite;
} coral_job;

enum { F_AMX = 1, F_NT = 2 };

int coral_abi(void) { return 1; }

#ifndef CORAL_AVX512
int coral_caps(void) { return 0; }
int coral_amx_init(void) { return -1; }
int coral_merge(coral_job* jobs, int64_t njobs) { (void)jobs; (void)njobs; return -2; }
#else

/* ---------------------------------------------------------------- conversions (exactly torch's rounding) */
static inline float ld1(const void* p, int64_t i, int dt) {
  if (dt == 0) return ((const float*)p)[i];
  if (dt == 1) { uint32_t u = (uint32_t)((const uint16_t*)p)[i] << 16; float f; memcpy(&f, &u, 4); return f; }
  return _cvtsh_ss(((const uint16_t*)p)[i]);
}
static inline int st1(void* p, int64_t i, float f, int dt) {
  if (dt == 0) { ((float*)p)[i] = f; uint32_t u; memcpy(&u, &f, 4); return (u & 0x7F800000u) == 0x7F800000u; }
  if (dt == 1) { uint32_t u; memcpy(&u, &f, 4); uint16_t h;
    if ((u & 0x7FFFFFFFu) > 0x7F800000u) h = 0x7FC0; else h = (uint16_t)((u + 0x7FFFu + ((u >> 16) & 1u)) >> 16);
    ((uint16_t*)p)[i] = h; return (h & 0x7F80) == 0x7F80; }
  uint16_t h = _cvtss_sh(f, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC); ((uint16_t*)p)[i] = h; return (h & 0x7C00) == 0x7C00;
}
static inline __m512 ldv(const void* p, int dt) {
  if (dt == 0) return _mm512_loadu_ps(p);
  if (dt == 1) return _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_cvtepu16_epi32(_mm256_loadu_si256((const __m256i*)p)), 16));
  return _mm512_cvtph_ps(_mm256_loadu_si256((const __m256i*)p));
}
/* stores 16 values, returns a mask of the lanes that are NaN or Inf after the cast */
static inline __mmask16 stv(void* p, __m512 f, int dt, int nt) {
  if (dt == 0) { if (nt) _mm512_stream_ps((float*)p, f); else _mm512_storeu_ps(p, f); return _mm512_fpclass_ps_mask(f, 0x99); }
  __m256i h;
  if (dt == 1) {
#ifdef __AVX512BF16__
    /* one instruction rounds to nearest even; it flushes denormals and quiets NaN unlike torch,
     * so those (rare) lanes are redone with torch's integer rounding below */
    h = (__m256i)_mm512_cvtneps_pbh(f);
    const __mmask16 odd = _mm512_fpclass_ps_mask(f, 0x20 | 0x01 | 0x80);
#else
    h = _mm256_setzero_si256();
    const __mmask16 odd = 0xFFFF;
#endif
    if (__builtin_expect(odd != 0, 0)) {
      __m512i u = _mm512_castps_si512(f);
      __m512i rnd = _mm512_srli_epi32(_mm512_add_epi32(_mm512_add_epi32(u, _mm512_set1_epi32(0x7FFF)),
                                                       _mm512_and_si512(_mm512_srli_epi32(u, 16), _mm512_set1_epi32(1))), 16);
      rnd = _mm512_mask_mov_epi32(rnd, _mm512_cmp_ps_mask(f, f, _CMP_UNORD_Q), _mm512_set1_epi32(0x7FC0));
      h = _mm256_mask_mov_epi16(h, odd, _mm512_cvtepi32_epi16(rnd));
    }
    if (nt) _mm256_stream_si256((__m256i*)p, h); else _mm256_storeu_si256((__m256i*)p, h);
    return _mm256_cmpeq_epi16_mask(_mm256_and_si256(h, _mm256_set1_epi16(0x7F80)), _mm256_set1_epi16(0x7F80));
  }
  h = _mm512_cvtps_ph(f, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  if (nt) _mm256_stream_si256((__m256i*)p, h); else _mm256_storeu_si256((__m256i*)p, h);
  return _mm256_cmpeq_epi16_mask(_mm256_and_si256(h, _mm256_set1_epi16(0x7C00)), _mm256_set1_epi16(0x7C00));
}

/* ---------------------------------------------------------------- FMA path: L fp32 [M, r], R fp32 [r, n] */
#define RB 4
static int merge_fma(coral_job* J) {
  const int dt = J->dtype; const int64_t es = dt == 0 ? 4 : 2, n = J->n, r = J->r;
  const float* L = (const float*)J->l; const float* R = (const float*)J->R;
  const float s = J->scale; const __m512 sv = _mm512_set1_ps(s);
  int bad = 0;
  float* lpad = (float*)calloc((size_t)(RB * r), sizeof(float));
  if (!lpad) return -3;
  for (int64_t i = J->m0; i < J->m1; i += RB) {
    const int rows = (int)((J->m1 - i) < RB ? (J->m1 - i) : RB);
    const float* l = L + i * r;
    if (rows < RB) { memset(lpad, 0, (size_t)(RB * r) * 4); memcpy(lpad, l, (size_t)(rows * r) * 4); l = lpad; }
    char* w = (char*)J->w + i * n * es; const char* w0 = (const char*)J->w0 + i * n * es;
    const int nt = (J->flags & F_NT) && ((uintptr_t)w % 64) == 0 && ((n * es) % 64) == 0;
    int64_t j0 = 0;
    __mmask16 m = 0;
    for (; j0 + 64 <= n; j0 += 64) {
      __m512 c[RB][4];
      for (int a = 0; a < RB; a++) for (int v = 0; v < 4; v++) c[a][v] = _mm512_setzero_ps();
      const float* Rk = R + j0;
      for (int64_t k = 0; k < r; k++, Rk += n) {
        const __m512 r0 = _mm512_loadu_ps(Rk), r1 = _mm512_loadu_ps(Rk + 16), r2 = _mm512_loadu_ps(Rk + 32), r3 = _mm512_loadu_ps(Rk + 48);
        for (int a = 0; a < RB; a++) {
          const __m512 b = _mm512_set1_ps(l[a * r + k]);
          c[a][0] = _mm512_fmadd_ps(b, r0, c[a][0]); c[a][1] = _mm512_fmadd_ps(b, r1, c[a][1]);
          c[a][2] = _mm512_fmadd_ps(b, r2, c[a][2]); c[a][3] = _mm512_fmadd_ps(b, r3, c[a][3]);
        }
      }
      for (int a = 0; a < rows; a++) for (int v = 0; v < 4; v++) {
        const int64_t off = (a * n + j0 + 16 * v) * es;
        m |= stv(w + off, _mm512_fmadd_ps(c[a][v], sv, ldv(w0 + off, dt)), dt, nt);
      }
    }
    for (int a = 0; a < rows; a++) for (int64_t j = j0; j < n; j++) {
      float t = 0.f;
      for (int64_t k = 0; k < r; k++) t = __builtin_fmaf(l[a * r + k], R[k * n + j], t);
      bad |= st1(w + a * n * es, j, __builtin_fmaf(t, s, ld1(w0 + a * n * es, j, dt)), dt);
    }
    bad |= m != 0;
  }
  free(lpad);
  return bad;
}

#ifdef CORAL_AMX
/* ---------------------------------------------------------------- AMX path: L bf16 [M, kp], R bf16 VNNI [kp/2, n, 2]
 * Products of bf16 values are exact in fp32 and TDPBF16PS accumulates in fp32, so this is the
 * fp32 product of the (bf16-exact) factors; denormal products are flushed to zero. */
typedef struct { uint8_t palette, start; uint8_t res[14]; uint16_t colsb[16]; uint8_t rows[16]; } tilecfg;
static int amx_ok = 0;
int coral_amx_init(void) {
  if (amx_ok) return 0;
  /* ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA: Linux asks each process to opt in to AMX state. */
  if (syscall(SYS_arch_prctl, 0x1023, 18) != 0) return -1;
  amx_ok = 1; return 0;
}
static void amx_config(int rows, int kc) {
  tilecfg c; memset(&c, 0, sizeof c); c.palette = 1;
  for (int q = 0; q < 4; q++) { c.colsb[q] = 64; c.rows[q] = (uint8_t)rows; }
  c.colsb[4] = (uint16_t)(kc * 2); c.rows[4] = (uint8_t)rows;
  for (int q = 5; q < 8; q++) { c.colsb[q] = 64; c.rows[q] = (uint8_t)(kc / 2); }
  _tile_loadconfig(&c);
}
static inline float vnni_at(const uint16_t* R, int64_t n, int64_t k, int64_t j) {
  uint32_t u = (uint32_t)R[((k / 2) * n + j) * 2 + (k & 1)] << 16; float f; memcpy(&f, &u, 4); return f;
}
static inline float bf_at(const uint16_t* L, int64_t i) { uint32_t u = (uint32_t)L[i] << 16; float f; memcpy(&f, &u, 4); return f; }

/* 64 columns per panel: 4 tiles of 16; prefetch the pristine rows 512 bytes ahead (the 16 row
 * streams are too many for the hardware prefetcher alone). */
#define CW 64
#define PFD 512
static int merge_amx(coral_job* J) {
  const int dt = J->dtype; const int64_t es = dt == 0 ? 4 : 2, n = J->n, kp = J->r;
  const uint16_t* L = (const uint16_t*)J->l; const uint16_t* R = (const uint16_t*)J->R;
  float C[16 * CW] __attribute__((aligned(64)));
  int cfg_rows = -1; int bad = 0;
  /* streaming stores need aligned rows: a 64-byte aligned base and rows a multiple of 64 bytes */
  const int nt = (J->flags & F_NT) && ((uintptr_t)J->w % 64) == 0 && ((n * es) % 64) == 0;
  const __m512 sv = _mm512_set1_ps(J->scale);
  const int64_t kc = kp < 32 ? kp : 32;
  for (int64_t i = J->m0; i < J->m1; i += 16) {
    const int rows = (int)((J->m1 - i) < 16 ? (J->m1 - i) : 16);
    if (cfg_rows != rows) { amx_config(rows, (int)kc); cfg_rows = rows; }
    const int64_t full = (n / CW) * CW;
    for (int64_t j0 = 0; j0 < full; j0 += CW) {
      for (int64_t t = 0; t < CW / 16; t += 4) {
        _tile_zero(0); _tile_zero(1); _tile_zero(2); _tile_zero(3);
        for (int64_t k0 = 0; k0 < kp; k0 += kc) {
          const uint16_t* Rk = R + (k0 / 2) * n * 2 + (j0 + t * 16) * 2;
          _tile_loadd(4, L + i * kp + k0, kp * 2);
          _tile_loadd(5, Rk, n * 4); _tile_dpbf16ps(0, 4, 5);
          _tile_loadd(6, Rk + 32, n * 4); _tile_dpbf16ps(1, 4, 6);
          _tile_loadd(7, Rk + 64, n * 4); _tile_dpbf16ps(2, 4, 7);
          _tile_loadd(5, Rk + 96, n * 4); _tile_dpbf16ps(3, 4, 5);
        }
        _tile_stored(0, C + t * 16, CW * 4); _tile_stored(1, C + t * 16 + 16, CW * 4);
        _tile_stored(2, C + t * 16 + 32, CW * 4); _tile_stored(3, C + t * 16 + 48, CW * 4);
      }
      __mmask16 m = 0;
      for (int a = 0; a < rows; a++) {
        char* wr = (char*)J->w + ((i + a) * n + j0) * es; const char* w0r = (const char*)J->w0 + ((i + a) * n + j0) * es;
        /* near the end of a row, fetch the start of the same row of the next block instead: its
         * 16 streams would otherwise start cold at every block */
        for (int64_t q = 0; q < CW * es; q += 64) {
          const int64_t off = j0 * es + PFD + q;
          if (off < n * es) _mm_prefetch(w0r + PFD + q, _MM_HINT_T0);
          else if (i + a + 16 < J->m1) _mm_prefetch((const char*)J->w0 + (i + a + 16) * n * es + (off - n * es), _MM_HINT_T0);
        }
        for (int v = 0; v < CW / 16; v++) m |= stv(wr + 16 * v * es, _mm512_fmadd_ps(_mm512_load_ps(C + a * CW + 16 * v), sv, ldv(w0r + 16 * v * es, dt)), dt, nt);
      }
      bad |= m != 0;
    }
    if (full < n) {  /* tail columns: scalar from the bf16 factors */
      for (int a = 0; a < rows; a++) for (int64_t j = full; j < n; j++) {
        float acc = 0.f;
        for (int64_t k = 0; k < kp; k++) acc = __builtin_fmaf(bf_at(L, (i + a) * kp + k), vnni_at(R, n, k, j), acc);
        bad |= st1((char*)J->w + (i + a) * n * es, j, __builtin_fmaf(acc, J->scale, ld1((const char*)J->w0 + (i + a) * n * es, j, dt)), dt);
      }
    }
  }
  return bad;
}
#endif

int coral_caps(void) {
#ifdef CORAL_AMX
  return 1 | 2;
#else
  return 1;
#endif
}
#ifndef CORAL_AMX
int coral_amx_init(void) { return -1; }
#endif

int coral_merge(coral_job* jobs, int64_t njobs) {
  int any_nt = 0;
#ifdef CORAL_AMX
  int used_amx = 0;
#endif
  for (int64_t t = 0; t < njobs; t++) {
    coral_job* J = &jobs[t];
    if (J->dtype < 0 || J->dtype > 2 || J->n <= 0 || J->r <= 0 || J->m0 < 0 || J->m1 < J->m0) return -1;
    int rc;
    if (J->flags & F_AMX) {
#ifdef CORAL_AMX
      if (!amx_ok || (J->r % 2) != 0 || (J->r > 32 && (J->r % 32) != 0)) return -1;
      rc = merge_amx(J); used_amx = 1;
#else
      return -1;
#endif
    } else {
      rc = merge_fma(J);
    }
    if (rc < 0) return rc;
    J->nonfinite = rc;
    any_nt |= (J->flags & F_NT) != 0;
  }
  if (any_nt) _mm_sfence();  /* make streaming stores visible before the caller signals other threads */
#ifdef CORAL_AMX
  if (used_amx) _tile_release();
#endif
  return 0;
}
#endif
"""

_F_AMX = 1
_F_NT = 2
_DTYPE_CODE = {torch.float32: 0, torch.bfloat16: 1, torch.float16: 2}


class _Job(ctypes.Structure):
    _fields_ = [
        ("w", ctypes.c_void_p), ("w0", ctypes.c_void_p), ("l", ctypes.c_void_p), ("R", ctypes.c_void_p),
        ("m0", ctypes.c_int64), ("m1", ctypes.c_int64), ("n", ctypes.c_int64), ("r", ctypes.c_int64),
        ("scale", ctypes.c_float), ("dtype", ctypes.c_int32), ("flags", ctypes.c_int32), ("nonfinite", ctypes.c_int32),
    ]


@dataclass
class _Native:
    lib: Any
    amx: bool
    path: Path

    def run(self, jobs: list[_Job]) -> list[_Job]:
        arr = (_Job * len(jobs))(*jobs)
        rc = self.lib.coral_merge(arr, len(jobs))  # ctypes releases the GIL for the call
        if rc != 0:
            raise RuntimeError(f"the native merge kernel refused its arguments (rc={rc})")
        return list(arr)


_native_state: dict[str, Any] = {}
_native_lock = threading.Lock()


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


def _load_native() -> _Native | None:
    """Compile (once per machine and source) and load the kernel; None where it cannot run."""
    with _native_lock:
        if "native" in _native_state:
            return _native_state["native"]  # type: ignore[no-any-return]
        native: _Native | None = None
        reason = ""
        try:
            if platform.system() != "Linux" or platform.machine() not in ("x86_64", "AMD64"):
                raise OSError(f"no native kernel for {platform.system()}/{platform.machine()}")
            if " avx512f" not in _cpu_signature() + " ":
                raise OSError("the CPU has no AVX-512")
            cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
            if not cc:
                raise OSError("no C compiler (cc/gcc/clang) on PATH")
            flags = ["-O3", "-march=native", "-shared", "-fPIC", "-std=gnu11"]
            key = hashlib.sha256("\0".join([_KERNEL_SOURCE, cc, *flags, _cpu_signature()]).encode()).hexdigest()[:20]
            so = _kernel_dir() / f"merge-{key}.so"
            if not so.exists():
                with tempfile.TemporaryDirectory() as tmp:
                    src = Path(tmp) / "coral_merge.c"
                    src.write_text(_KERNEL_SOURCE)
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
            native = _Native(lib=lib, amx=amx, path=so)
            reason = "avx512+amx" if amx else "avx512"
        except (OSError, subprocess.SubprocessError, AttributeError) as exc:
            native, reason = None, str(exc)
        _native_state["native"] = native
        _native_state["reason"] = reason
        return native


def kernel_info() -> dict[str, Any]:
    """Which merge kernel this process uses and why (benchmarks print it)."""
    native = _load_native()
    return {
        "native": native is not None,
        "amx": bool(native and native.amx),
        "detail": _native_state.get("reason", ""),
        "library": str(native.path) if native else None,
    }


# ============================================================================ locking and caching
class _RWLock:
    """Many readers (forward passes) or one writer (a switch), phase-fair.

    A waiting writer blocks new readers (a switch is not starved by a stream of forward
    passes), and the readers that queued while a writer held the lock go first when it
    releases (back-to-back switches do not starve inference). Reads nest within a thread.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition(threading.Lock())
        self._readers = 0
        self._readers_waiting = 0
        self._writer = False
        self._writers_waiting = 0
        self._reader_turn = False
        self._local = threading.local()

    def read_depth(self) -> int:
        return int(getattr(self._local, "depth", 0))

    @contextlib.contextmanager
    def read(self) -> Iterator[None]:
        depth = self.read_depth()
        if depth == 0:
            with self._cond:
                self._readers_waiting += 1
                try:
                    while self._writer or (self._writers_waiting and not self._reader_turn):
                        self._cond.wait()
                    self._readers += 1
                finally:
                    self._readers_waiting -= 1
                    if self._readers_waiting == 0 and self._reader_turn:
                        self._reader_turn = False
                        self._cond.notify_all()
        self._local.depth = depth + 1
        try:
            yield
        finally:
            self._local.depth = depth
            if depth == 0:
                with self._cond:
                    self._readers -= 1
                    if self._readers == 0:
                        self._cond.notify_all()

    @contextlib.contextmanager
    def write(self) -> Iterator[None]:
        with self._cond:
            self._writers_waiting += 1
            try:
                while self._writer or self._readers or self._reader_turn:
                    self._cond.wait()
            finally:
                self._writers_waiting -= 1
            self._writer = True
        try:
            yield
        finally:
            with self._cond:
                self._writer = False
                self._reader_turn = self._readers_waiting > 0
                self._cond.notify_all()


class _ByteLRU:
    """An LRU bounded by the bytes of its values (entries bigger than the bound are not kept)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._items: OrderedDict[Any, tuple[Any, int]] = OrderedDict()
        self.nbytes = 0
        self._lock = threading.Lock()

    def get(self, key: Any) -> Any:
        with self._lock:
            item = self._items.get(key)
            if item is None:
                return None
            self._items.move_to_end(key)
            return item[0]

    def put(self, key: Any, value: Any, nbytes: int) -> None:
        with self._lock:
            old = self._items.pop(key, None)
            if old is not None:
                self.nbytes -= old[1]
            if nbytes > self.capacity:
                return
            self._items[key] = (value, nbytes)
            self.nbytes += nbytes
            while self.nbytes > self.capacity:
                _, (_, n) = self._items.popitem(last=False)
                self.nbytes -= n

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self.nbytes = 0

    def __len__(self) -> int:
        return len(self._items)


# ============================================================================ plans
@dataclass(eq=False)
class _Target:
    """One LoRA target, validated, with its factors in the layout the kernel wants.

    The weight (as stored, ``[M, N]``) becomes ``W0 + scale * L @ R``: ``L = B``, ``R = A``
    for ``nn.Linear``; ``L = A^T``, ``R = B^T`` for ``Conv1D`` (weight ``[in, out]``).
    """

    path: str
    param: nn.Parameter
    conv1d: bool
    L: torch.Tensor
    R: torch.Tensor
    amx: bool  # L, R are bf16 (R in VNNI pairs) for the AMX path
    rank: int  # the (padded) inner size the kernel sees
    shared: bool  # the weight's storage is shared with another parameter (no pointer swaps)

    @property
    def nbytes(self) -> int:
        return self.param.numel() * self.param.element_size()


@dataclass(eq=False)
class _Saved:
    """One parameter of a saved module, with the expert's value cast to the model's dtype/device."""

    module_path: str
    name: str
    owner: nn.Module
    attr: str
    value: torch.Tensor


@dataclass(eq=False)
class _Plan:
    expert: Expert
    device: torch.device
    targets: list[_Target]
    saved: list[_Saved]
    scale: float

    @property
    def nbytes(self) -> int:
        """Bytes of the device-ready factors and saved values this plan holds."""
        n = sum(t.L.numel() * t.L.element_size() + t.R.numel() * t.R.element_size() for t in self.targets)
        return n + sum(s.value.numel() * s.value.element_size() for s in self.saved)

    @property
    def touched_bytes(self) -> int:
        return sum(t.nbytes for t in self.targets)


@dataclass(eq=False)
class PreparedExpert:
    """Merged weights of one expert, ready to be swapped in (see ``ExpertManager.prepare``)."""

    plan: _Plan
    weights: dict[str, torch.Tensor]  # target path -> merged weight (same shape/dtype/device)
    seconds: float

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.weights.values())


@dataclass(frozen=True)
class ActivationReport:
    """What ``activate``/``deactivate`` did and how long each step took (seconds)."""

    expert: str | None  # the expert's label, or None when the base model runs
    path: Path | None
    sha256: str | None
    method: str  # "object", "path", or the resolver's method ("exact", "embedding", "id", "sha256", "none")
    instruction: str | None = None
    score: float | None = None
    runner_up: str | None = None
    reason: str = ""
    kernel: str = ""  # "amx", "avx512", "torch", "swap" (prepared), "" (nothing merged)
    targets: int = 0
    saved_modules: int = 0
    bytes_written: int = 0
    already_active: bool = False
    resolution: Resolution | None = None
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def abstained(self) -> bool:
        return self.expert is None


def _is_conv1d(module: nn.Module) -> bool:
    # transformers.pytorch_utils.Conv1D, recognized without importing transformers (slow to import).
    return type(module).__name__ == "Conv1D" and hasattr(module, "nf") and isinstance(getattr(module, "weight", None), torch.Tensor)


def _bf16_exact(t: torch.Tensor) -> bool:
    return t.dtype == torch.bfloat16 or bool(torch.equal(t.to(torch.bfloat16).to(t.dtype), t))


def _vnni(r_factor: torch.Tensor, kp: int) -> torch.Tensor:
    """``R [k, N]`` -> bf16 ``[kp/2, N, 2]`` (pairs of k interleaved), zero padded to kp."""
    k, n = r_factor.shape
    padded = torch.zeros(kp, n, dtype=torch.bfloat16, device=r_factor.device)
    padded[:k] = r_factor.to(torch.bfloat16)
    return padded.t().reshape(n, kp // 2, 2).transpose(0, 1).contiguous()


def _amx_rank(r: int) -> int:
    return r + (r % 2) if r <= 32 else -(-r // 32) * 32


# ============================================================================ the manager
class ExpertManager:
    """Switch ``model`` between experts: ``activate(expert | path | instruction)``, ``deactivate()``.

    ``backbone_hash``: the model's :func:`manager.backbone_hash`; experts declaring another
    are refused. ``resolver``: turns instructions into expert files (``RegistryResolver``).
    ``cache_bytes``: bound of the LRU of decoded experts and device-ready factors.
    ``num_threads``: threads of the CPU kernel (default ``torch.get_num_threads()`` at each
    switch). ``kernel``: ``"auto"`` (native where possible), ``"native"`` (required) or
    ``"torch"``.
    """

    def __init__(
        self,
        model: nn.Module,
        backbone_hash: str | None = None,
        *,
        resolver: Resolver | None = None,
        cache_bytes: int = DEFAULT_CACHE_BYTES,
        num_threads: int | None = None,
        kernel: str = "auto",
    ) -> None:
        if kernel not in ("auto", "native", "torch"):
            raise ConfigError(f"kernel={kernel!r} is not one of 'auto', 'native', 'torch'", field="kernel")
        self.model = model
        self.backbone_hash = backbone_hash.strip().lower() if backbone_hash else None
        self.resolver = resolver
        self.num_threads = num_threads
        self._kernel_choice = kernel
        self._native = _load_native() if kernel != "torch" else None
        if kernel == "native" and self._native is None:
            raise ConfigError(f"the native merge kernel is not available here: {_native_state.get('reason')}",
                              field="kernel", fix="Use kernel='auto' (falls back to torch) or install a C compiler.")
        self._cache = _ByteLRU(cache_bytes)
        self._rw = _RWLock()
        self._switch = threading.RLock()  # one switch (or prepare's pristine copies) at a time
        self._pristine: dict[str, torch.Tensor] = {}  # target path -> W0 (never written after creation)
        self._saved_originals: dict[tuple[str, str], torch.Tensor] = {}
        self._active_plan: _Plan | None = None
        self._prepared: dict[int, PreparedExpert] = {}
        self._pool: dict[tuple[tuple[int, ...], torch.dtype, torch.device], list[torch.Tensor]] = {}
        self._executor: ThreadPoolExecutor | None = None
        self._background: ThreadPoolExecutor | None = None
        self._modules: dict[str, nn.Module] = dict(model.named_modules())

    # ------------------------------------------------------------------ public API
    @property
    def active(self) -> Expert | None:
        """The expert merged into the model now, or None (base model)."""
        plan = self._active_plan
        return plan.expert if plan else None

    @property
    def pristine_bytes(self) -> int:
        """Memory held by the pristine copies (only the tensors experts touched so far)."""
        return sum(t.numel() * t.element_size() for t in self._pristine.values()) + sum(
            t.numel() * t.element_size() for t in self._saved_originals.values()
        )

    @contextlib.contextmanager
    def inference(self) -> Iterator[nn.Module]:
        """``with manager.inference() as model: model(x)``: no switch happens inside the block."""
        with self._rw.read():
            yield self.model

    def activate(self, expert: Expert | str | os.PathLike[str]) -> ActivationReport:
        """Merge an expert (object, file, PEFT folder, or instruction through the resolver)."""
        self._refuse_inside_inference()
        t_start = time.perf_counter()
        timings: dict[str, float] = {}
        resolution: Resolution | None = None
        method = "object"
        obj: Expert | None = expert if isinstance(expert, Expert) else None
        path: Path | None = None
        if obj is None:
            text = os.fspath(expert)  # type: ignore[arg-type]
            if isinstance(expert, os.PathLike) or os.path.exists(text):
                path, method = Path(text), "path"
            elif self.resolver is not None:
                t = time.perf_counter()
                resolution = self.resolver.resolve(text)
                timings["resolve"] = time.perf_counter() - t
                for step, seconds in resolution.timings.items():
                    timings[f"resolve.{step}"] = seconds
                method = resolution.method
                if resolution.path is None:
                    report = self.deactivate()
                    timings.update({k: v for k, v in report.timings.items() if k != "total"})
                    timings["total"] = time.perf_counter() - t_start
                    return ActivationReport(
                        expert=None, path=None, sha256=None, method=resolution.method, instruction=resolution.instruction,
                        score=resolution.score, runner_up=resolution.runner_up,
                        reason=resolution.reason or "the resolver abstained: the base model runs",
                        kernel=report.kernel, bytes_written=report.bytes_written, resolution=resolution, timings=timings,
                    )
                path = Path(resolution.path)
            else:
                raise RoutingError(
                    f"{text!r} is not an expert file or folder, and this manager has no resolver for instructions",
                    field="expert",
                    fix="Pass a path or an Expert, or create ExpertManager(model, resolver=RegistryResolver(...)).",
                )
        t = time.perf_counter()
        if obj is None:
            assert path is not None
            obj = self._load(path, sha256=resolution.sha256 if resolution else None)
        timings["load"] = time.perf_counter() - t
        t = time.perf_counter()
        plan = self._plan(obj)
        timings["validate"] = time.perf_counter() - t
        with self._switch:
            if self._active_plan is not None and self._active_plan.expert is obj:
                timings["merge"] = 0.0
                timings["total"] = time.perf_counter() - t_start
                return self._report(plan, method, resolution, path, "", 0, timings, already_active=True)
            t = time.perf_counter()
            kernel, written = self._switch_to(plan)
            timings["merge"] = time.perf_counter() - t
        timings["total"] = time.perf_counter() - t_start
        return self._report(plan, method, resolution, path, kernel, written, timings)

    def deactivate(self) -> ActivationReport:
        """Restore the base model exactly (pristine copies and original saved tensors)."""
        self._refuse_inside_inference()
        t0 = time.perf_counter()
        with self._switch:
            kernel, written = self._switch_to(None)
        dt = time.perf_counter() - t0
        return ActivationReport(expert=None, path=None, sha256=None, method="deactivate", kernel=kernel,
                                bytes_written=written, timings={"merge": dt, "total": dt})

    def prepare(self, expert: Expert | str | os.PathLike[str], *, background: bool = False) -> PreparedExpert | Future[PreparedExpert]:
        """Build the merged weights of ``expert`` now, so that activating it is a pointer swap.

        ``expert`` may be an instruction when a resolver is set (it is resolved, fetched and
        decoded ahead; a later ``activate`` of the same instruction finds it prepared).
        ``background=True`` returns a :class:`concurrent.futures.Future` (one background
        thread; inference and switches continue meanwhile). See the module docstring for
        the memory it costs.
        """
        if background:
            if self._background is None:
                self._background = ThreadPoolExecutor(1, thread_name_prefix="coral-prepare")
            return self._background.submit(self._prepare, expert)
        return self._prepare(expert)

    def release_prepared(self) -> None:
        """Drop every prepared expert and the recycled buffers (frees their memory)."""
        with self._switch:
            self._prepared.clear()
            self._pool.clear()

    def clear_cache(self) -> None:
        """Forget decoded experts and device-ready factors (the active expert stays merged)."""
        self._cache.clear()

    # ------------------------------------------------------------------ loading and validation
    def _refuse_inside_inference(self) -> None:
        if self._rw.read_depth():
            raise RuntimeError("activate/deactivate inside `with manager.inference():` would deadlock; switch outside it")

    def _load(self, path: Path, *, sha256: str | None = None) -> Expert:
        try:
            st = path.stat()
            probe = path / "adapter_model.safetensors" if path.is_dir() else path
            pst = probe.stat() if probe.exists() else st
        except OSError:
            raise FileNotFoundError(f"expert {path} does not exist") from None
        key = ("expert", str(path.resolve()), pst.st_size, pst.st_mtime_ns)
        cached = self._cache.get(key)
        if cached is not None:
            return cached  # type: ignore[no-any-return]
        expert = load_expert(path, sha256=sha256)
        self._cache.put(key, expert, expert.nbytes)
        return expert

    def _module(self, path: str) -> nn.Module | None:
        module = self._modules.get(path)
        if module is None:  # the model may have changed since the manager was made
            self._modules = dict(self.model.named_modules())
            module = self._modules.get(path)
        return module

    def _missing_target_error(self, path: str, what: str) -> TargetNotFoundError:
        leaf = path.rsplit(".", 1)[-1]
        near = sorted(n for n in self._modules if n.endswith("." + leaf) or n == leaf)[:3]
        hint = f"; modules named like it: {near}" if near else ""
        if path.startswith("base_model.model."):
            hint += " (the path still has PEFT's 'base_model.model.' prefix)"
        return TargetNotFoundError(f"{what} {path!r} is not a module of this {type(self.model).__name__}{hint}", field=path)

    def _plan(self, expert: Expert) -> _Plan:
        """Validate all of ``expert`` against the model and build its device-ready factors (cached)."""
        key = ("plan", id(expert))
        plan: _Plan | None = self._cache.get(key)
        if plan is not None and plan.expert is expert and all(t.param is getattr(self._module(t.path), "weight", None) for t in plan.targets):
            return plan
        plan = self._validate(expert)
        self._cache.put(key, plan, plan.nbytes)
        return plan

    def _validate(self, expert: Expert) -> _Plan:
        meta = expert.metadata
        label = expert.label
        if self.backbone_hash and meta.backbone_hash and meta.backbone_hash != self.backbone_hash:
            raise BackboneMismatchError(
                f"expert {label!r} was trained on backbone {meta.backbone_hash[:16]}…, this model is {self.backbone_hash[:16]}…",
                field="backbone_hash",
            )
        if not expert.lora:
            raise TargetNotFoundError(f"expert {label!r} has no LoRA target, so it matches no module", field="lora")
        if meta.alpha is None:
            raise ExpertValidationError(f"expert {label!r} has no alpha, so its scale is unknown", field="alpha",
                                        fix="Give alpha in the expert's metadata (PEFT's lora_alpha).")
        ranks = {a.shape[0] for a, _ in expert.lora.values()}
        if len(ranks) != 1 or (meta.rank is not None and ranks != {meta.rank}):
            raise RankMismatchError(f"expert {label!r}: ranks {sorted(ranks)} disagree with its rank {meta.rank}", field="rank")
        saved_paths = sorted(expert.full)
        for path in expert.lora:
            inside = [s for s in saved_paths if path == s or path.startswith(s + ".")]
            if inside:
                raise ExpertValidationError(
                    f"expert {label!r}: LoRA target {path!r} lies inside saved module {inside[0]!r}", field=path,
                    fix="A module is either adapted by LoRA or saved whole, not both.",
                )
        if not any(self._module(path) is not None for path in expert.lora):
            example = sorted(expert.lora)[0]
            raise TargetNotFoundError(
                f"expert {label!r} matches no module of this {type(self.model).__name__}: none of its "
                f"{len(expert.lora)} targets exist (e.g. {example!r})",
                field="lora",
                fix="The expert was trained on another architecture; check its backbone hash and target module paths.",
            )
        storages: dict[int, int] = {}
        for p in self.model.parameters():
            ptr = p.untyped_storage().data_ptr()
            storages[ptr] = storages.get(ptr, 0) + 1
        device: torch.device | None = None
        targets: list[_Target] = []
        for path in sorted(expert.lora):
            a, b = expert.lora[path]
            module = self._module(path)
            if module is None:
                raise self._missing_target_error(path, "LoRA target")
            conv1d = _is_conv1d(module)
            if not (isinstance(module, nn.Linear) or conv1d):
                raise UnsupportedLayerError(
                    f"LoRA target {path!r} is a {type(module).__module__}.{type(module).__name__}, not an nn.Linear or Conv1D",
                    field=path,
                    fix=("The model already carries PEFT layers: pass the base model (or merge_and_unload() first)."
                         if hasattr(module, "base_layer") else None),
                )
            weight = module.weight
            if not isinstance(weight, torch.Tensor) or weight.dim() != 2 or not weight.is_floating_point():
                raise UnsupportedLayerError(f"LoRA target {path!r} has a weight of dtype {getattr(weight, 'dtype', None)}; "
                                            "merging needs a floating-point 2-D weight", field=path)
            out_f, in_f = (weight.shape[1], weight.shape[0]) if conv1d else (weight.shape[0], weight.shape[1])
            if a.dim() != 2 or b.dim() != 2 or tuple(a.shape) != (a.shape[0], in_f) or tuple(b.shape) != (out_f, a.shape[0]):
                raise ShapeMismatchError(
                    f"LoRA target {path!r}: A {list(a.shape)} and B {list(b.shape)} do not fit a layer with "
                    f"in_features={in_f}, out_features={out_f} (expected A [r, {in_f}], B [{out_f}, r])",
                    field=path,
                    fix="The expert was trained on another architecture or size: check its backbone hash.",
                )
            if not (a.is_floating_point() and b.is_floating_point()):
                raise ExpertValidationError(f"LoRA target {path!r}: factors must be floating point", field=path)
            if not (bool(torch.isfinite(a).all()) and bool(torch.isfinite(b).all())):
                raise NonFiniteError(f"LoRA target {path!r}: A or B holds NaN or Inf", field=path)
            if device is None:
                device = weight.device
            targets.append(self._factors(path, module, conv1d, a, b, storages.get(weight.untyped_storage().data_ptr(), 0) > 1))
        saved: list[_Saved] = []
        for module_path in saved_paths:
            module = self._module(module_path)
            if module is None:
                raise self._missing_target_error(module_path, "saved module")
            state: dict[str, torch.Tensor] = dict(module.named_parameters(recurse=True))
            state.update(dict(module.named_buffers(recurse=True)))
            for name, value in sorted(expert.full[module_path].items()):
                current = state.get(name)
                if current is None:
                    raise TargetNotFoundError(
                        f"saved module {module_path!r} has no parameter {name!r} (it has {sorted(state)[:8]})",
                        field=f"{module_path}.{name}",
                    )
                if tuple(current.shape) != tuple(value.shape):
                    raise ShapeMismatchError(
                        f"saved module {module_path!r}: {name!r} is {list(value.shape)} in the expert but {list(current.shape)} in the model",
                        field=f"{module_path}.{name}",
                    )
                if value.is_floating_point() and not bool(torch.isfinite(value).all()):
                    raise NonFiniteError(f"saved module {module_path!r}: {name!r} holds NaN or Inf", field=f"{module_path}.{name}")
                owner_path, _, attr = f"{module_path}.{name}".rpartition(".")
                owner = self._module(owner_path)
                assert owner is not None
                cast = value.detach().to(device=current.device, dtype=current.dtype).contiguous()
                saved.append(_Saved(module_path=module_path, name=name, owner=owner, attr=attr, value=cast))
        assert device is not None
        return _Plan(expert=expert, device=device, targets=targets, saved=saved, scale=float(expert.scale))

    def _factors(self, path: str, module: nn.Module, conv1d: bool, a: torch.Tensor, b: torch.Tensor, shared: bool) -> _Target:
        weight = module.weight
        assert isinstance(weight, nn.Parameter)
        dev = weight.device
        if conv1d:  # W [in, out] += scale * (B @ A)^T = scale * A^T @ B^T
            left, right = a.t(), b.t()
        else:
            left, right = b, a
        use_amx = (
            self._native is not None and self._native.amx and dev.type == "cpu" and weight.is_contiguous()
            and weight.dtype in _DTYPE_CODE and _bf16_exact(left) and _bf16_exact(right)
        )
        if use_amx:
            kp = _amx_rank(left.shape[1])
            L = torch.zeros(left.shape[0], kp, dtype=torch.bfloat16)
            L[:, : left.shape[1]] = left.to(torch.bfloat16)
            return _Target(path=path, param=weight, conv1d=conv1d, L=L.contiguous(), R=_vnni(right.to(dev), kp),
                           amx=True, rank=kp, shared=shared)
        L32 = left.detach().to(device=dev, dtype=torch.float32).contiguous()
        R32 = right.detach().to(device=dev, dtype=torch.float32).contiguous()
        return _Target(path=path, param=weight, conv1d=conv1d, L=L32, R=R32, amx=False, rank=left.shape[1], shared=shared)

    # ------------------------------------------------------------------ switching
    def _pristine_of(self, target: _Target) -> torch.Tensor:
        w0 = self._pristine.get(target.path)
        if w0 is None:
            w0 = target.param.detach().clone(memory_format=torch.contiguous_format)
            self._pristine[target.path] = w0
        return w0

    def _native_ok(self, w: torch.Tensor) -> bool:
        return self._native is not None and w.device.type == "cpu" and w.dtype in _DTYPE_CODE and w.is_contiguous()

    def _merge_into(self, outs: list[tuple[_Target, torch.Tensor]], scale: float) -> tuple[str, list[str]]:
        """``out = cast(W0 + scale * L @ R)`` for each (target, out); returns (kernel, non-finite targets)."""
        native_jobs: list[tuple[_Target, torch.Tensor, torch.Tensor]] = []
        bad: list[str] = []
        flags: list[tuple[str, torch.Tensor]] = []
        for target, out in outs:
            w0 = self._pristine_of(target)
            if self._native_ok(out) and self._native_ok(w0):
                native_jobs.append((target, out, w0))
            elif target.amx:  # factors packed for AMX but this tensor cannot take the native path
                raise AssertionError("unreachable: AMX factors are only built for native CPU tensors")
            else:
                flags.append((target.path, self._merge_torch(out, w0, target.L, target.R, scale)))
        used_torch = bool(flags)
        if flags:  # one device sync for all tensors (a sync per tensor costs milliseconds on a GPU)
            finite = torch.stack([f for _, f in flags]).cpu().tolist()
            bad += [path for (path, _), ok in zip(flags, finite, strict=True) if not ok]
        if native_jobs:
            bad += self._run_native(native_jobs, scale)
        kernel = "torch" if used_torch and not native_jobs else ("amx" if any(t.amx for t, _, _ in native_jobs) else "avx512")
        if used_torch and native_jobs:
            kernel += "+torch"
        return kernel, bad

    def _threads(self) -> int:
        return max(1, self.num_threads or torch.get_num_threads())

    def _run_native(self, jobs: list[tuple[_Target, torch.Tensor, torch.Tensor]], scale: float) -> list[str]:
        assert self._native is not None
        total = sum(out.numel() * out.element_size() for _, out, _ in jobs)
        nt_flag = _F_NT if total >= STREAMING_STORE_BYTES else 0
        threads = self._threads()
        # Split rows so each thread gets an equal share of bytes; AMX cuts fall on 16-row blocks.
        per_thread: list[list[_Job]] = [[] for _ in range(threads)]
        owners: list[list[str]] = [[] for _ in range(threads)]
        share = total / threads
        acc = 0.0
        for target, out, w0 in jobs:
            m, n = out.shape
            row_bytes = n * out.element_size()
            i = 0
            while i < m:
                slot = min(int(acc // share), threads - 1) if share else 0
                room = (slot + 1) * share - acc
                rows = m - i if slot == threads - 1 else max(1, min(m - i, math.ceil(room / row_bytes)))
                if target.amx and i + rows < m:
                    rows = max(16, (rows + 15) // 16 * 16)
                    rows = min(rows, m - i)
                flags = (_F_AMX if target.amx else 0) | nt_flag
                per_thread[slot].append(_Job(out.data_ptr(), w0.data_ptr(), target.L.data_ptr(), target.R.data_ptr(),
                                             i, i + rows, n, target.rank, scale, _DTYPE_CODE[out.dtype], flags, 0))
                owners[slot].append(target.path)
                i += rows
                acc += rows * row_bytes
        work = [(jobs_, names) for jobs_, names in zip(per_thread, owners, strict=True) if jobs_]
        native = self._native
        if len(work) == 1:
            results = [native.run(work[0][0])]
        else:
            if self._executor is None or self._executor._max_workers < len(work) - 1:  # type: ignore[attr-defined]
                self._executor = ThreadPoolExecutor(max(1, threads - 1), thread_name_prefix="coral-merge")
            futures = [self._executor.submit(native.run, j) for j, _ in work[1:]]
            results = [native.run(work[0][0])] + [f.result() for f in futures]
        bad: list[str] = []
        for done, (_, names) in zip(results, work, strict=True):
            bad += [name for job, name in zip(done, names, strict=True) if job.nonfinite]
        return sorted(set(bad))

    @staticmethod
    def _merge_torch(out: torch.Tensor, w0: torch.Tensor, L: torch.Tensor, R: torch.Tensor, scale: float) -> torch.Tensor:
        """The portable path (CUDA, other CPUs): blocks of rows, addmm in float32, one cast.

        Returns a 0-d bool tensor on the weight's device: whether every result is finite.
        """
        m, n = out.shape
        rows = max(1, _TORCH_BLOCK_ELEMS // max(1, n)) if out.device.type == "cpu" else max(1, (1 << 24) // max(1, n))
        finite = torch.ones((), dtype=torch.bool, device=out.device)
        scratch = torch.empty(min(rows, m), n, dtype=torch.float32, device=out.device)
        for i in range(0, m, rows):
            k = min(rows, m - i)
            blk = scratch[:k]
            blk.copy_(w0[i:i + k])
            blk.addmm_(L[i:i + k], R, alpha=scale)
            dst = out[i:i + k]
            dst.copy_(blk)
            finite &= torch.isfinite(dst).all()
        return finite

    def _switch_to(self, plan: _Plan | None) -> tuple[str, int]:
        """Restore the old expert's tensors and merge the new one's, under the write lock."""
        old = self._active_plan
        prepared = self._prepared.pop(id(plan.expert), None) if plan else None
        if prepared is not None and plan is not None:
            if prepared.plan.expert is plan.expert and all(p.param is q.param for p, q in zip(prepared.plan.targets, plan.targets, strict=True)):
                plan = prepared.plan
            else:
                prepared = None
        new_paths = {t.path for t in plan.targets} if plan else set()
        with torch.no_grad():
            if plan is not None:
                for t in plan.targets:  # every merged target already has one: new copies come from base weights
                    self._pristine_of(t)
            with self._rw.write():
                written = 0
                kernel = ""
                if old is not None:
                    for t in old.targets:
                        if t.path not in new_paths:
                            t.param.data.copy_(self._pristine[t.path])
                            written += t.nbytes
                    for s in old.saved:
                        self._set(s.owner, s.attr, self._saved_originals.pop((s.module_path, s.name)))
                    kernel = "restore"
                if plan is None:
                    self._active_plan = None
                    return kernel, written
                swapped: list[tuple[_Target, torch.Tensor]] = []
                if prepared is not None:
                    for t in plan.targets:
                        if not t.shared:
                            swapped.append((t, t.param.data))
                            t.param.data = prepared.weights[t.path]
                    kernel = "swap"
                done = {id(t) for t, _ in swapped}
                rest = [t for t in plan.targets if id(t) not in done]
                if rest:
                    kernel, bad = self._merge_into([(t, t.param.data) for t in rest], plan.scale)
                    written += sum(t.nbytes for t in rest)
                    if bad:
                        self._rollback(plan, old, swapped)
                        raise NonFiniteError(
                            f"merging expert {plan.expert.label!r} gives NaN or Inf in {bad[:5]} (a {rest[0].param.dtype} overflow?)",
                            field=bad[0],
                            fix="The expert's deltas are too large for this dtype: check its scale (alpha/r) and training.",
                        )
                for _, previous in swapped:  # the replaced buffers serve the next prepare
                    self._pool.setdefault((tuple(previous.shape), previous.dtype, previous.device), []).append(previous)
                for s in plan.saved:
                    self._saved_originals[(s.module_path, s.name)] = self._get(s.owner, s.attr)
                    self._set(s.owner, s.attr, s.value)
                self._active_plan = plan
                return kernel, written

    def _rollback(self, plan: _Plan, old: _Plan | None, swapped: list[tuple[_Target, torch.Tensor]]) -> None:
        """Undo a failed merge (still under the write lock): the model returns to the old expert, bit for bit."""
        for t, previous in swapped:
            t.param.data = previous
        old_paths = {t.path for t in old.targets} if old else set()
        for t in plan.targets:
            if t.path not in old_paths:
                t.param.data.copy_(self._pristine[t.path])
        if old is not None:
            # Every old target (restored above or overwritten by the failed merge) gets the old delta again;
            # the kernel is deterministic, so these are the bits the model held before the call.
            self._merge_into([(t, t.param.data) for t in old.targets], old.scale)
            for s in old.saved:
                self._saved_originals[(s.module_path, s.name)] = self._get(s.owner, s.attr)
                self._set(s.owner, s.attr, s.value)
        self._active_plan = old

    @staticmethod
    def _get(owner: nn.Module, attr: str) -> torch.Tensor:
        value = getattr(owner, attr)
        return value.data if isinstance(value, nn.Parameter) else value

    @staticmethod
    def _set(owner: nn.Module, attr: str, value: torch.Tensor) -> None:
        current = getattr(owner, attr)
        if isinstance(current, nn.Parameter):
            current.data = value
        else:
            owner._buffers[attr] = value

    def _prepare(self, expert: Expert | str | os.PathLike[str]) -> PreparedExpert:
        t0 = time.perf_counter()
        if isinstance(expert, Expert):
            obj = expert
        else:
            text = os.fspath(expert)
            if not isinstance(expert, os.PathLike) and not os.path.exists(text) and self.resolver is not None:
                resolution = self.resolver.resolve(text)  # the next instruction's expert, fetched ahead
                if resolution.path is None:
                    raise RoutingError(f"nothing to prepare for {text!r}: {resolution.reason or 'the resolver abstained'}",
                                       field="expert")
                obj = self._load(Path(resolution.path), sha256=resolution.sha256)
            else:
                obj = self._load(Path(text))
        plan = self._plan(obj)
        with self._switch:  # pristine copies read live weights; no switch may write them meanwhile
            active = {t.path for t in self._active_plan.targets} if self._active_plan else set()
            for t in plan.targets:
                if t.path not in self._pristine and t.path not in active:
                    self._pristine_of(t)
            outs: list[tuple[_Target, torch.Tensor]] = []
            for t in plan.targets:
                key = (tuple(t.param.shape), t.param.dtype, t.param.device)
                pool = self._pool.get(key)
                buf = pool.pop() if pool else torch.empty_like(self._pristine[t.path], memory_format=torch.contiguous_format)
                outs.append((t, buf))
        with torch.no_grad():
            _, bad = self._merge_into(outs, plan.scale)  # reads only pristine copies: no lock needed
        if bad:
            raise NonFiniteError(f"merging expert {obj.label!r} gives NaN or Inf in {bad[:5]}", field=bad[0])
        prepared = PreparedExpert(plan=plan, weights={t.path: buf for t, buf in outs}, seconds=time.perf_counter() - t0)
        with self._switch:
            self._prepared[id(obj)] = prepared
        return prepared

    def _report(self, plan: _Plan, method: str, resolution: Resolution | None, path: Path | None, kernel: str,
                written: int, timings: dict[str, float], *, already_active: bool = False) -> ActivationReport:
        e = plan.expert
        return ActivationReport(
            expert=e.label, path=path or e.source, sha256=e.sha256 or (resolution.sha256 if resolution else None), method=method,
            instruction=(resolution.instruction if resolution else None) or e.metadata.task_instruction,
            score=resolution.score if resolution else None, runner_up=resolution.runner_up if resolution else None,
            reason=resolution.reason if resolution else "", kernel=kernel, targets=len(plan.targets),
            saved_modules=len({s.module_path for s in plan.saved}), bytes_written=written,
            already_active=already_active, resolution=resolution, timings=timings,
        )

    def __del__(self) -> None:
        for ex in (getattr(self, "_executor", None), getattr(self, "_background", None)):
            if ex is not None:
                ex.shutdown(wait=False)
