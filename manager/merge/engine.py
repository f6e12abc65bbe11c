"""The two merge engines: the native kernel (CPU) and the portable torch path (CUDA, other CPUs).

Both compute ``out = cast(W0 + scale * L @ R)`` from the pristine copy ``W0``, with ``L @ R``
in float32 and one rounding into the weight's dtype, and report which targets came out
non-finite. :meth:`Engine.factors` lays a target's factors out for the engine that will run it.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import torch
from torch import nn

from manager.merge.kernel import DTYPE_CODE, F_AMX, F_NT, Job, Native
from manager.merge.plan import Target, amx_rank, bf16_exact, vnni

__all__ = ["STREAMING_STORE_BYTES", "Engine"]

#: Switches moving more than this many bytes use streaming stores (the result would not fit in cache anyway).
STREAMING_STORE_BYTES = 64 << 20
_TORCH_BLOCK_ELEMS = 1 << 18  # 1 MiB of float32 scratch per block on the torch path (fits in L2)


class Engine:
    """Runs merges for one manager: the native kernel where a tensor allows it, torch elsewhere."""

    def __init__(self, native: Native | None, num_threads: int | None) -> None:
        self.native = native
        self.num_threads = num_threads
        self._executor: ThreadPoolExecutor | None = None

    def factors(self, path: str, module: nn.Module, conv1d: bool, a: torch.Tensor, b: torch.Tensor, shared: bool) -> Target:
        weight = module.weight
        assert isinstance(weight, nn.Parameter)
        dev = weight.device
        if conv1d:  # W [in, out] += scale * (B @ A)^T = scale * A^T @ B^T
            left, right = a.t(), b.t()
        else:
            left, right = b, a
        use_amx = (
            self.native is not None and self.native.amx and dev.type == "cpu" and weight.is_contiguous()
            and weight.dtype in DTYPE_CODE and bf16_exact(left) and bf16_exact(right)
        )
        if use_amx:
            kp = amx_rank(left.shape[1])
            L = torch.zeros(left.shape[0], kp, dtype=torch.bfloat16)
            L[:, : left.shape[1]] = left.to(torch.bfloat16)
            return Target(path=path, param=weight, conv1d=conv1d, L=L.contiguous(), R=vnni(right.to(dev), kp),
                          amx=True, rank=kp, shared=shared)
        L32 = left.detach().to(device=dev, dtype=torch.float32).contiguous()
        R32 = right.detach().to(device=dev, dtype=torch.float32).contiguous()
        return Target(path=path, param=weight, conv1d=conv1d, L=L32, R=R32, amx=False, rank=left.shape[1], shared=shared)

    def native_ok(self, w: torch.Tensor) -> bool:
        return self.native is not None and w.device.type == "cpu" and w.dtype in DTYPE_CODE and w.is_contiguous()

    def merge_into(self, outs: list[tuple[Target, torch.Tensor, torch.Tensor]], scale: float) -> tuple[str, list[str]]:
        """``out = cast(W0 + scale * L @ R)`` for each (target, out, W0); returns (kernel, non-finite targets)."""
        native_jobs: list[tuple[Target, torch.Tensor, torch.Tensor]] = []
        bad: list[str] = []
        flags: list[tuple[str, torch.Tensor]] = []
        for target, out, w0 in outs:
            if self.native_ok(out) and self.native_ok(w0):
                native_jobs.append((target, out, w0))
            elif target.amx:  # factors packed for AMX but this tensor cannot take the native path
                raise AssertionError("unreachable: AMX factors are only built for native CPU tensors")
            else:
                flags.append((target.path, self.merge_torch(out, w0, target.L, target.R, scale)))
        used_torch = bool(flags)
        if flags:  # one device sync for all tensors (a sync per tensor costs milliseconds on a GPU)
            finite = torch.stack([f for _, f in flags]).cpu().tolist()
            bad += [path for (path, _), ok in zip(flags, finite, strict=True) if not ok]
        if native_jobs:
            bad += self.run_native(native_jobs, scale)
        kernel = "torch" if used_torch and not native_jobs else ("amx" if any(t.amx for t, _, _ in native_jobs) else "avx512")
        if used_torch and native_jobs:
            kernel += "+torch"
        return kernel, bad

    def threads(self) -> int:
        return max(1, self.num_threads or torch.get_num_threads())

    def run_native(self, jobs: list[tuple[Target, torch.Tensor, torch.Tensor]], scale: float) -> list[str]:
        assert self.native is not None
        total = sum(out.numel() * out.element_size() for _, out, _ in jobs)
        nt_flag = F_NT if total >= STREAMING_STORE_BYTES else 0
        threads = self.threads()
        # Split rows so each thread gets an equal share of bytes; AMX cuts fall on 16-row blocks.
        per_thread: list[list[Job]] = [[] for _ in range(threads)]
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
                flags = (F_AMX if target.amx else 0) | nt_flag
                per_thread[slot].append(Job(out.data_ptr(), w0.data_ptr(), target.L.data_ptr(), target.R.data_ptr(),
                                            i, i + rows, n, target.rank, scale, DTYPE_CODE[out.dtype], flags, 0))
                owners[slot].append(target.path)
                i += rows
                acc += rows * row_bytes
        work = [(jobs_, names) for jobs_, names in zip(per_thread, owners, strict=True) if jobs_]
        native = self.native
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
    def merge_torch(out: torch.Tensor, w0: torch.Tensor, L: torch.Tensor, R: torch.Tensor, scale: float) -> torch.Tensor:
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

    def shutdown(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=False)
