"""The two merge engines: the native kernel (CPU) and the torch path (CUDA, CPUs without the kernel).

Both compute ``out = cast(W0 + scale * L @ R)`` from the pristine copy ``W0``, with ``L @ R``
in float32 (or better) and one rounding into the weight's dtype, and report which targets came
out non-finite. :meth:`Engine.factors` lays a target's factors out, once per plan, for the
engine that will run it.

Non-finite results are looked for only where they can occur: a target's ``delta_bound``
(``>= max |scale * L @ R|``) plus ``max |W0|`` bounds every result, and while that stays below
the dtype's largest finite value (with a margin for float32 rounding) no result can overflow,
so neither engine spends a pass on the check. Where the bound does not prove it (a float16
overflow, say, or non-finite values in ``W0``), every result is checked.

The torch path on CPU, measured on the 0.8B switch benchmark (see docs/merge.md): float32, one
``torch.addmm(W0, L, R, alpha=scale, out=W)`` per target (2.2x the copy floor; row blocks were
no faster); bf16/fp16, 1 MiB float32 scratch blocks (copy in, ``addmm_``, copy out: 4.1x; whole
tensors 5.8x). On CUDA: float32 one ``addmm``; bf16/fp16 float32 scratch blocks of 16M
elements. Where torch is set to compute float32 matrix products in lower precision (TF32,
``torch.set_float32_matmul_precision`` other than ``"highest"``), the product runs in float64
instead, so that it is never less precise than float32.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import torch
from torch import nn

from manager.merge.kernel import DTYPE_CODE, F_AMX, F_CHECK, F_NT, PANEL, Job, Native
from manager.merge.plan import Target, amx_rank, bf16_exact, vnni

__all__ = ["STREAMING_STORE_BYTES", "Engine", "pack_panels", "safe_from_overflow"]

#: Switches moving more than this many bytes use streaming stores on the AVX-512 paths (the
#: result would not fit in cache anyway). The AVX2 path never does: on Zen 3 they made the
#: merge 1.6-2x slower (write-combining buffers flushed half full between tiles).
STREAMING_STORE_BYTES = 64 << 20
_TORCH_BLOCK_ELEMS = 1 << 18  # 1 MiB of float32 scratch per block on the CPU torch path (fits in L2)
_CUDA_BLOCK_ELEMS = 1 << 24


def pack_panels(right: torch.Tensor, interleave: bool) -> torch.Tensor:
    """``R [r, N]`` -> float32 ``[ceil(N/16), r, 16]``, zero padded; ``interleave``: even columns, then odd."""
    r, n = right.shape
    panels = -(-n // PANEL)
    padded = torch.zeros(r, panels * PANEL, dtype=torch.float32)
    padded[:, :n] = right.to(torch.float32)
    p = padded.reshape(r, panels, PANEL)
    if interleave:
        p = torch.cat([p[..., 0::2], p[..., 1::2]], dim=-1)
    return p.permute(1, 0, 2).contiguous()


def _largest(dtype: torch.dtype) -> float:
    return float(torch.finfo(dtype).max)


def safe_from_overflow(w0_absmax: float, delta_bound: float, dtype: torch.dtype) -> bool:
    """Whether ``|W0 + delta|`` provably stays finite in ``dtype`` (NaN or Inf inputs: False).

    The computed value differs from the exact one by at most (r + 2) float32 roundings of
    ``|W0| + |delta|``; a relative margin of 1e-3 covers any rank below 8000.
    """
    bound = (w0_absmax + delta_bound) * (1 + 1e-3)
    return math.isfinite(bound) and bound < _largest(dtype) and delta_bound < _largest(torch.float32)


def _exact_fp32_matmul(device: torch.device) -> bool:
    """False where torch may compute float32 matrix products in TF32/bf16 (set by the application)."""
    if torch.get_float32_matmul_precision() != "highest":
        return False
    return not (device.type == "cuda" and bool(getattr(torch.backends.cuda.matmul, "allow_tf32", False)))


class Engine:
    """Runs merges for one manager: the native kernel where a tensor allows it, torch elsewhere."""

    def __init__(self, native: Native | None, num_threads: int | None) -> None:
        self.native = native
        self.num_threads = num_threads
        self._executor: ThreadPoolExecutor | None = None

    @property
    def name(self) -> str:
        return self.native.isa if self.native is not None else "torch"

    # ------------------------------------------------------------------ factor layouts
    def native_ok(self, w: torch.Tensor) -> bool:
        return self.native is not None and w.device.type == "cpu" and w.dtype in DTYPE_CODE and w.is_contiguous()

    def factors(
        self, path: str, kind: str, weight: nn.Parameter, a: torch.Tensor, b: torch.Tensor, shared: bool, scale: float
    ) -> Target:
        dev = weight.device
        if kind == "conv1d":  # W [in, out] += scale * (B @ A)^T = scale * A^T @ B^T
            left, right = a.t(), b.t()
        else:
            left, right = b, a
        left, right = left.detach(), right.detach()
        # max |scale * L @ R| <= |scale| * max_i sum_k |L_ik| * max_j |R_kj|
        bound = abs(scale) * float((left.double().abs() @ right.double().abs().amax(dim=1)).max())

        def target(L: torch.Tensor, R: torch.Tensor, layout: str, rank: int) -> Target:
            return Target(
                path=path, param=weight, kind=kind, L=L, R=R, layout=layout, rank=rank, shared=shared, delta_bound=bound
            )

        native = self.native
        if native is not None and self.native_ok(weight):
            if native.amx and bf16_exact(left) and bf16_exact(right):
                kp = amx_rank(left.shape[1])
                L = torch.zeros(left.shape[0], kp, dtype=torch.bfloat16)
                L[:, : left.shape[1]] = left.to(torch.bfloat16)
                return target(L.contiguous(), vnni(right.cpu(), kp), "vnni", kp)
            if native.panels:
                # the scale folded into L once per plan (one float32 rounding of each element)
                L = (left.to(torch.float32) * torch.tensor(scale, dtype=torch.float32)).contiguous()
                interleave = native.isa == "avx2" and weight.dtype == torch.bfloat16
                return target(L, pack_panels(right, interleave), "panels", left.shape[1])
            return target(
                left.to(torch.float32).contiguous(), right.to(torch.float32).contiguous(), "rows", left.shape[1]
            )
        acc = torch.float64 if weight.dtype == torch.float64 else torch.float32
        return target(
            left.to(device=dev, dtype=acc).contiguous(),
            right.to(device=dev, dtype=acc).contiguous(),
            "torch",
            left.shape[1],
        )

    # ------------------------------------------------------------------ merging
    def merge_into(
        self, outs: list[tuple[Target, torch.Tensor, torch.Tensor, float]], scale: float
    ) -> tuple[str, list[str]]:
        """``out = cast(W0 + scale * L @ R)`` for each (target, out, W0, max |W0|).

        Returns (kernel, non-finite targets).
        """
        native_jobs: list[tuple[Target, torch.Tensor, torch.Tensor, bool]] = []
        bad: list[str] = []
        flags: list[tuple[str, torch.Tensor]] = []
        for target, out, w0, w0max in outs:
            check = not safe_from_overflow(w0max, target.delta_bound, out.dtype)
            if target.layout != "torch":
                assert self.native_ok(out) and self.native_ok(w0), (
                    "native factors are built for native CPU tensors only"
                )
                native_jobs.append((target, out, w0, check))
            else:
                finite = self.merge_torch(out, w0, target.L, target.R, scale, check)
                if finite is not None:
                    flags.append((target.path, finite))
        if flags:  # one device sync for all tensors (a sync per tensor costs milliseconds on a GPU)
            finite_all = torch.stack([f for _, f in flags]).cpu().tolist()
            bad += [path for (path, _), ok in zip(flags, finite_all, strict=True) if not ok]
        else:
            # Still one sync per switch on a GPU: the weights are complete when the write lock is
            # released (or a prepared buffer is handed over), whatever stream a reader uses.
            for device in {out.device for _, out, _, _ in outs if out.device.type == "cuda"}:
                torch.cuda.synchronize(device)
        used_torch = len(native_jobs) < len(outs)
        if native_jobs:
            bad += self.run_native(native_jobs, scale)
        if not native_jobs:
            return "torch", bad
        assert self.native is not None
        kernel = (
            "amx" if any(t.amx for t, _, _, _ in native_jobs) else ("avx512" if self.native.amx else self.native.isa)
        )
        return kernel + ("+torch" if used_torch else ""), bad

    def threads(self) -> int:
        return max(1, self.num_threads or torch.get_num_threads())

    def run_native(self, jobs: list[tuple[Target, torch.Tensor, torch.Tensor, bool]], scale: float) -> list[str]:
        native = self.native
        assert native is not None
        total = sum(out.numel() * out.element_size() for _, out, _, _ in jobs)
        nt_flag = F_NT if total >= STREAMING_STORE_BYTES and not native.panels else 0
        threads = self.threads()
        # Split rows so each thread gets an equal share of bytes; AMX cuts fall on 16-row blocks.
        per_thread: list[list[Job]] = [[] for _ in range(threads)]
        owners: list[list[str]] = [[] for _ in range(threads)]
        share = total / threads
        acc = 0.0
        for target, out, w0, check in jobs:
            m, n = out.shape
            row_bytes = n * out.element_size()
            job_scale = 1.0 if target.layout == "panels" else scale  # the panel paths hold scale * L
            flags = (F_AMX if target.amx else 0) | nt_flag | (F_CHECK if check else 0)
            i = 0
            while i < m:
                slot = min(int(acc // share), threads - 1) if share else 0
                room = (slot + 1) * share - acc
                rows = m - i if slot == threads - 1 else max(1, min(m - i, math.ceil(room / row_bytes)))
                if target.amx and i + rows < m:
                    rows = max(16, (rows + 15) // 16 * 16)
                    rows = min(rows, m - i)
                per_thread[slot].append(
                    Job(
                        out.data_ptr(),
                        w0.data_ptr(),
                        target.L.data_ptr(),
                        target.R.data_ptr(),
                        i,
                        i + rows,
                        n,
                        target.rank,
                        job_scale,
                        DTYPE_CODE[out.dtype],
                        flags,
                        0,
                    )
                )
                owners[slot].append(target.path)
                i += rows
                acc += rows * row_bytes
        work = [(jobs_, names) for jobs_, names in zip(per_thread, owners, strict=True) if jobs_]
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
    def merge_torch(
        out: torch.Tensor, w0: torch.Tensor, L: torch.Tensor, R: torch.Tensor, scale: float, check: bool
    ) -> torch.Tensor | None:
        """The torch path: ``out = cast(W0 + scale * L @ R)``, the product in float32 or better, one cast.

        Returns a 0-d bool tensor on the weight's device (whether every result is finite) when
        ``check``, else None.
        """
        dev = out.device
        if not _exact_fp32_matmul(dev) and L.dtype == torch.float32:
            L, R = L.double(), R.double()  # never below float32 precision, whatever torch was set to
        acc = L.dtype
        if out.dtype == acc:  # one GEMM reads W0 and writes W
            torch.addmm(w0, L, R, alpha=scale, out=out)
            return torch.isfinite(out).all() if check else None
        m, n = out.shape
        block = _TORCH_BLOCK_ELEMS if dev.type == "cpu" else _CUDA_BLOCK_ELEMS
        rows = max(1, block // max(1, n))
        finite = torch.ones((), dtype=torch.bool, device=dev) if check else None
        scratch = torch.empty(min(rows, m), n, dtype=acc, device=dev)
        for i in range(0, m, rows):
            k = min(rows, m - i)
            blk = scratch[:k]
            blk.copy_(w0[i : i + k])
            blk.addmm_(L[i : i + k], R, alpha=scale)
            dst = out[i : i + k]
            dst.copy_(blk)
            if finite is not None:
                finite &= torch.isfinite(dst).all()
        return finite

    def shutdown(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=False)
