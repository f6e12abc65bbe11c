"""``ExpertManager``: switch a frozen model between LoRA experts (see :mod:`manager.merge`)."""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from manager.errors import ConfigError, IntegrityError, NonFiniteError, RoutingError
from manager.expert import Expert
from manager.loading import load_expert
from manager.merge.engine import Engine
from manager.merge.kernel import load_native, native_reason
from manager.merge.locks import RWLock
from manager.merge.lru import ByteLRU
from manager.merge.originals import Originals
from manager.merge.plan import Plan, Target, layer_of, validate
from manager.types import Resolution, Resolver

__all__ = ["DEFAULT_CACHE_BYTES", "ActivationReport", "ExpertManager", "PreparedExpert"]

DEFAULT_CACHE_BYTES = 1 << 30


@dataclass(eq=False)
class PreparedExpert:
    """Merged weights of one expert, ready to be swapped in (see ``ExpertManager.prepare``)."""

    plan: Plan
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
    kernel: str = ""  # "amx", "avx512", "avx2", "neon", "torch" (or "<isa>+torch"), "swap" (prepared), "restore", ""
    targets: int = 0
    saved_modules: int = 0
    bytes_written: int = 0
    already_active: bool = False
    resolution: Resolution | None = None
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def abstained(self) -> bool:
        return self.expert is None


def _weight(module: nn.Module | None) -> torch.Tensor | None:
    layer = layer_of(module) if module is not None else None
    return layer[1] if layer else None


class ExpertManager:
    """Switch ``model`` between experts: ``activate(expert | path | instruction)``, ``deactivate()``.

    ``backbone_hash``: the model's :func:`manager.backbone_hash`; experts declaring another
    are refused. ``resolver``: turns instructions into expert files (``RegistryResolver``).
    ``cache_bytes``: bound of the LRU of decoded experts and device-ready factors.
    ``num_threads``: threads of the CPU kernel (default ``torch.get_num_threads()`` at each
    switch). ``kernel``: ``"auto"`` (native where possible), ``"native"`` (required) or
    ``"torch"``. ``isa``: the native path (``"amx"``, ``"avx512"``, ``"avx2"``, ``"neon"``;
    default ``$CORAL_MERGE_ISA``, else the best this CPU has); naming one it lacks raises.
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
        isa: str | None = None,
    ) -> None:
        if kernel not in ("auto", "native", "torch"):
            raise ConfigError(f"kernel={kernel!r} is not one of 'auto', 'native', 'torch'", field="kernel")
        self.model = model
        self.backbone_hash = backbone_hash.strip().lower() if backbone_hash else None
        self.resolver = resolver
        self.num_threads = num_threads
        native = load_native(isa) if kernel != "torch" else None
        if kernel == "native" and native is None:
            raise ConfigError(
                f"the native merge kernel is not available here: {native_reason()}",
                field="kernel",
                fix="Use kernel='auto' (falls back to torch) or install a C compiler.",
            )
        self._cache = ByteLRU(cache_bytes)
        self._rw = RWLock()
        self._switch = threading.RLock()  # one switch (or prepare's pristine copies) at a time
        self._originals = Originals()  # pristine copies and replaced saved tensors, to restore the base exactly
        self._active_plan: Plan | None = None
        self._prepared: dict[int, PreparedExpert] = {}
        self._pool: dict[tuple[tuple[int, ...], torch.dtype, torch.device], list[torch.Tensor]] = {}
        self._engine = Engine(native, num_threads)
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
        return self._originals.nbytes

    @property
    def _pristine(self) -> dict[str, torch.Tensor]:
        # benchmarks/switch_bench.py times its copy floor against these pristine copies (target path -> W0).
        return self._originals.pristine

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
                try:
                    resolution = self.resolver.resolve(text)
                except IntegrityError:
                    # The task's expert was refused (no trusted signature, or bytes that do not match it)
                    # before any of its tensors was read: the base model runs, not the previous task's expert.
                    self.deactivate()
                    raise
                timings["resolve"] = time.perf_counter() - t
                for step, seconds in resolution.timings.items():
                    timings[f"resolve.{step}"] = seconds
                method = resolution.method
                if resolution.path is None:
                    report = self.deactivate()
                    timings.update({k: v for k, v in report.timings.items() if k != "total"})
                    timings["total"] = time.perf_counter() - t_start
                    return ActivationReport(
                        expert=None,
                        path=None,
                        sha256=None,
                        method=resolution.method,
                        instruction=resolution.instruction,
                        score=resolution.score,
                        runner_up=resolution.runner_up,
                        reason=resolution.reason or "the resolver abstained: the base model runs",
                        kernel=report.kernel,
                        bytes_written=report.bytes_written,
                        resolution=resolution,
                        timings=timings,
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
        return ActivationReport(
            expert=None,
            path=None,
            sha256=None,
            method="deactivate",
            kernel=kernel,
            bytes_written=written,
            timings={"merge": dt, "total": dt},
        )

    def prepare(
        self, expert: Expert | str | os.PathLike[str], *, background: bool = False
    ) -> PreparedExpert | Future[PreparedExpert]:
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
            raise RuntimeError(
                "activate/deactivate inside `with manager.inference():` would deadlock; switch outside it"
            )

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

    def _plan(self, expert: Expert) -> Plan:
        """Validate all of ``expert`` against the model and build its device-ready factors (cached)."""
        key = ("plan", id(expert))
        plan: Plan | None = self._cache.get(key)
        if (
            plan is not None
            and plan.expert is expert
            and all(t.param is _weight(self._module(t.path)) for t in plan.targets)
        ):
            return plan
        plan = validate(
            expert,
            model=self.model,
            module_of=self._module,
            backbone_hash=self.backbone_hash,
            factors=self._engine.factors,
        )
        self._cache.put(key, plan, plan.nbytes)
        return plan

    # ------------------------------------------------------------------ switching
    def _merge_into(self, outs: list[tuple[Target, torch.Tensor]], scale: float) -> tuple[str, list[str]]:
        """``out = cast(W0 + scale * L @ R)`` for each (target, out); returns (kernel, non-finite targets)."""
        originals = self._originals
        return self._engine.merge_into(
            [(t, out, originals.pristine_of(t), originals.absmax(t)) for t, out in outs], scale
        )

    def _switch_to(self, plan: Plan | None) -> tuple[str, int]:
        """Restore the old expert's tensors and merge the new one's, under the write lock."""
        old = self._active_plan
        plan, prepared = self._take_prepared(plan)
        with torch.no_grad():
            if plan is not None:
                for t in plan.targets:  # every merged target already has one: new copies come from base weights
                    self._originals.pristine_of(t)
            with self._rw.write():
                written = self._restore(old, keep={t.path for t in plan.targets} if plan else set())
                kernel = "restore" if old is not None else ""
                if plan is None:
                    self._active_plan = None
                    return kernel, written
                swapped: list[tuple[Target, torch.Tensor]] = []
                if prepared is not None:
                    swapped = self._swap_in(plan, prepared)
                    kernel = "swap"
                done = {id(t) for t, _ in swapped}
                rest = [t for t in plan.targets if id(t) not in done]
                if rest:
                    kernel = self._merge_or_roll_back(plan, old, rest, swapped)
                    written += sum(t.nbytes for t in rest)
                for _, previous in swapped:  # the replaced buffers serve the next prepare
                    self._pool.setdefault((tuple(previous.shape), previous.dtype, previous.device), []).append(previous)
                self._originals.put_saved(plan)
                self._active_plan = plan
                return kernel, written

    def _take_prepared(self, plan: Plan | None) -> tuple[Plan | None, PreparedExpert | None]:
        """(the plan to apply, the expert's prepared weights if they still fit the model); each is used once."""
        prepared = self._prepared.pop(id(plan.expert), None) if plan else None
        if prepared is None or plan is None:
            return plan, None
        if prepared.plan.expert is plan.expert and all(
            p.param is q.param for p, q in zip(prepared.plan.targets, plan.targets, strict=True)
        ):
            return prepared.plan, prepared
        return plan, None

    def _restore(self, old: Plan | None, *, keep: set[str]) -> int:
        """Put W0 back into the old expert's targets outside ``keep``, and the originals into its saved modules.

        Returns the bytes written.
        """
        if old is None:
            return 0
        written = 0
        for t in old.targets:
            if t.path not in keep:
                t.param.data.copy_(self._originals.pristine[t.path])
                written += t.nbytes
        self._originals.restore_saved(old)
        return written

    @staticmethod
    def _swap_in(plan: Plan, prepared: PreparedExpert) -> list[tuple[Target, torch.Tensor]]:
        """Point each unshared target at its prepared weight; returns (target, the buffer it held) for each one."""
        swapped: list[tuple[Target, torch.Tensor]] = []
        for t in plan.targets:
            if not t.shared:
                swapped.append((t, t.param.data))
                t.param.data = prepared.weights[t.path]
        return swapped

    def _merge_or_roll_back(
        self, plan: Plan, old: Plan | None, rest: list[Target], swapped: list[tuple[Target, torch.Tensor]]
    ) -> str:
        """Merge ``rest`` in place; where a result is not finite, the model goes back to ``old`` and this raises."""
        kernel, bad = self._merge_into([(t, t.param.data) for t in rest], plan.scale)
        if bad:
            self._rollback(plan, old, swapped)
            raise NonFiniteError(
                f"merging expert {plan.expert.label!r} gives NaN or Inf in {bad[:5]}"
                f" (a {rest[0].param.dtype} overflow?)",
                field=bad[0],
                fix="The expert's deltas are too large for this dtype: check its scale (alpha/r) and training.",
            )
        return kernel

    def _rollback(self, plan: Plan, old: Plan | None, swapped: list[tuple[Target, torch.Tensor]]) -> None:
        """Undo a failed merge (still under the write lock): the model returns to the old expert, bit for bit."""
        for t, previous in swapped:
            t.param.data = previous
        old_paths = {t.path for t in old.targets} if old else set()
        for t in plan.targets:
            if t.path not in old_paths:
                t.param.data.copy_(self._originals.pristine[t.path])
        if old is not None:
            # Every old target (restored above or overwritten by the failed merge) gets the old delta again;
            # the kernel is deterministic, so these are the bits the model held before the call.
            self._merge_into([(t, t.param.data) for t in old.targets], old.scale)
            self._originals.put_saved(old)
        self._active_plan = old

    def _prepare(self, expert: Expert | str | os.PathLike[str]) -> PreparedExpert:
        t0 = time.perf_counter()
        if isinstance(expert, Expert):
            obj = expert
        else:
            text = os.fspath(expert)
            if not isinstance(expert, os.PathLike) and not os.path.exists(text) and self.resolver is not None:
                resolution = self.resolver.resolve(text)  # the next instruction's expert, fetched ahead
                if resolution.path is None:
                    raise RoutingError(
                        f"nothing to prepare for {text!r}: {resolution.reason or 'the resolver abstained'}",
                        field="expert",
                    )
                obj = self._load(Path(resolution.path), sha256=resolution.sha256)
            else:
                obj = self._load(Path(text))
        plan = self._plan(obj)
        with self._switch:  # pristine copies read live weights; no switch may write them meanwhile
            active = {t.path for t in self._active_plan.targets} if self._active_plan else set()
            for t in plan.targets:
                if t.path not in self._originals.pristine and t.path not in active:
                    self._originals.pristine_of(t)
            outs: list[tuple[Target, torch.Tensor]] = []
            for t in plan.targets:
                key = (tuple(t.param.shape), t.param.dtype, t.param.device)
                pool = self._pool.get(key)
                buf = (
                    pool.pop()
                    if pool
                    else torch.empty_like(self._originals.pristine[t.path], memory_format=torch.contiguous_format)
                )
                outs.append((t, buf))
        with torch.no_grad():
            _, bad = self._merge_into(outs, plan.scale)  # reads only pristine copies: no lock needed
        if bad:
            raise NonFiniteError(f"merging expert {obj.label!r} gives NaN or Inf in {bad[:5]}", field=bad[0])
        prepared = PreparedExpert(plan=plan, weights={t.path: buf for t, buf in outs}, seconds=time.perf_counter() - t0)
        with self._switch:
            self._prepared[id(obj)] = prepared
        return prepared

    def _report(
        self,
        plan: Plan,
        method: str,
        resolution: Resolution | None,
        path: Path | None,
        kernel: str,
        written: int,
        timings: dict[str, float],
        *,
        already_active: bool = False,
    ) -> ActivationReport:
        e = plan.expert
        return ActivationReport(
            expert=e.label,
            path=path or e.source,
            sha256=e.sha256 or (resolution.sha256 if resolution else None),
            method=method,
            instruction=(resolution.instruction if resolution else None) or e.metadata.task_instruction,
            score=resolution.score if resolution else None,
            runner_up=resolution.runner_up if resolution else None,
            reason=resolution.reason if resolution else "",
            kernel=kernel,
            targets=len(plan.targets),
            saved_modules=len({s.module_path for s in plan.saved}),
            bytes_written=written,
            already_active=already_active,
            resolution=resolution,
            timings=timings,
        )

    def __del__(self) -> None:
        engine = getattr(self, "_engine", None)
        if engine is not None:
            engine.shutdown()
        background = getattr(self, "_background", None)
        if background is not None:
            background.shutdown(wait=False)
