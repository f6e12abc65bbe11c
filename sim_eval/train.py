"""Behaviour cloning: the base, one LoRA expert per task, and the paper's full fine-tuning baselines.

* :func:`train_base` pre-trains the whole policy on demonstrations of every task.
* :func:`train_expert` freezes the base and trains LoRA (rank 16 / alpha 32 by
  default) on q, k, v, o of every attention layer of both the encoder and the
  action head (the paper's dual-target injection) on one task's demonstrations only.
* :func:`train_independent` fine-tunes a full copy of the base on one task (the
  storage-heavy upper bound: one full checkpoint per task).
* :func:`train_joint` fine-tunes a full copy of the base on all tasks at once.
* :func:`train_sequential` fine-tunes a full copy task after task (the
  continual-learning baseline whose earlier tasks are forgotten).

The loss is the mean squared error over the whole predicted action chunk.
With ``val`` demonstrations (whole held-out episodes, see
:meth:`sim_eval.demonstrations.DemoSet.split_validation`) every run measures the
validation loss before its first step and every ``val_every`` steps, and ends
with the parameters of the best measurement: a fine-tuning run that only makes
the model worse on held-out episodes of its task returns the model it started
from (for an expert, B = 0: exactly the base).
Every run is deterministic for its seed (``torch.manual_seed`` plus a numpy
generator for batches), on one thread.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from manager.errors import ConfigError
from sim_eval.demonstrations import DemoSet
from sim_eval.lora import DEFAULT_ALPHA, DEFAULT_RANK, inject_lora, lora_parameters, lora_tensors
from sim_eval.policy import LORA_TARGETS, CoralPolicy, build_policy


@dataclass
class TrainResult:
    losses: list[float] = field(default_factory=list)
    seconds: float = 0.0
    steps: int = 0
    #: ``(step, validation loss)``; step 0 is the model before training.
    val_losses: list[tuple[int, float]] = field(default_factory=list)
    #: The step whose parameters the run returned (``steps`` without validation).
    best_step: int = 0

    @property
    def best_val_loss(self) -> float | None:
        return min((v for _, v in self.val_losses), default=None)

    @property
    def first_loss(self) -> float:
        return float(np.mean(self.losses[: max(1, len(self.losses) // 10)]))

    @property
    def last_loss(self) -> float:
        return float(np.mean(self.losses[-max(1, len(self.losses) // 10) :]))


def _tensors(demos: DemoSet, chunk: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    if demos.chunk < chunk:
        raise ConfigError(
            f"demonstrations hold chunks of {demos.chunk} actions, the policy predicts {chunk}", field="chunk"
        )
    return (
        torch.from_numpy(demos.states),
        torch.from_numpy(np.ascontiguousarray(demos.actions[:, :chunk])),
        torch.from_numpy(demos.task_ids.astype(np.int64)),
    )


@torch.no_grad()
def validation_loss(model: CoralPolicy, demos: DemoSet, *, batch_size: int = 1024) -> float:
    """Mean chunk MSE of ``model`` over every sample of ``demos``."""
    states, actions, task_ids = _tensors(demos, model.cfg.chunk)
    ids_table, pad_table = model.tokenizer.encode(demos.instructions)
    was_training = model.training
    model.eval()
    total = 0.0
    for i in range(0, len(demos), batch_size):
        t = task_ids[i : i + batch_size]
        pred = model(ids_table[t], pad_table[t], states[i : i + batch_size])
        total += float(torch.sum(torch.mean((pred - actions[i : i + batch_size]) ** 2, dim=(1, 2))))
    model.train(was_training)
    return total / max(1, len(demos))


def behavior_clone(
    model: CoralPolicy,
    demos: DemoSet,
    params: Sequence[nn.Parameter],
    *,
    steps: int,
    lr: float,
    batch_size: int = 64,
    seed: int = 0,
    weight_decay: float = 0.0,
    warmup: int = 0,
    val: DemoSet | None = None,
    val_every: int = 0,
    log: Callable[[str], None] | None = None,
) -> TrainResult:
    """Minimise chunk MSE over ``params`` for ``steps`` AdamW steps with cosine decay.

    With ``val``, the validation loss is measured at step 0, every ``val_every``
    steps (default: a fifth of the run) and at the end, and ``params`` end at
    the best of those measurements (the earliest on a tie).
    """
    _check_inputs(demos, steps, val)
    states, actions, task_ids = _tensors(demos, model.cfg.chunk)
    # Tokenize each task once; a batch gathers rows.
    ids_table, pad_table = model.tokenizer.encode(demos.instructions)
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    # foreach: one kernel per step over all tensors instead of a Python loop over them (the default
    # on CPU); the same arithmetic, measured bit-identical, ~8% less CPU per step for this model.
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, foreach=True)
    every = val_every if val_every > 0 else max(1, steps // 5)
    result = TrainResult()
    best = _BestParams(model, params, val, result)
    if val is not None:
        best.measure(0)
    model.train()
    start = time.perf_counter()
    for step in range(steps):
        idx = torch.from_numpy(rng.integers(0, len(demos), size=batch_size))
        t = task_ids[idx]
        pred = model(ids_table[t], pad_table[t], states[idx])
        loss = torch.mean((pred - actions[idx]) ** 2)
        for group in opt.param_groups:
            group["lr"] = _lr_at(step, lr=lr, warmup=warmup, steps=steps)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        result.losses.append(float(loss.detach()))
        if log and (step + 1) % max(1, steps // 5) == 0:
            log(f"  step {step + 1}/{steps} loss {np.mean(result.losses[-50:]):.4f}")
        if val is not None and ((step + 1) % every == 0 or step + 1 == steps):
            best.measure(step + 1)
    model.eval()
    result.best_step = best.restore(default=steps)
    result.seconds = time.perf_counter() - start
    result.steps = steps
    return result


def _check_inputs(demos: DemoSet, steps: int, val: DemoSet | None) -> None:
    if len(demos) == 0:
        tasks = demos.meta.get("tasks")
        raise ConfigError(
            "no demonstrations to train on" + (f" (the file holds tasks {tasks})" if tasks else ""),
            field="demos",
            fix="Record demonstrations of the tasks to train: "
            "coral-eval record-demos --tasks TASK ... --out demos.npz.",
        )
    if steps < 1:
        raise ConfigError("steps must be >= 1", field="steps")
    if val is not None and len(val) == 0:
        raise ConfigError(
            "the validation demonstrations are empty", field="val", fix="Hold out at least one episode per task."
        )


def _lr_at(step: int, *, lr: float, warmup: int, steps: int) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine decay to a tenth of ``lr``."""
    if step < warmup:
        return lr * (step + 1) / warmup
    progress = (step - warmup) / max(1, steps - warmup)
    return lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * progress)))


class _BestParams:
    """``params`` as they were at the lowest validation loss measured (the earliest on a tie)."""

    def __init__(
        self, model: CoralPolicy, params: Sequence[nn.Parameter], val: DemoSet | None, result: TrainResult
    ) -> None:
        self.model, self.params, self.val, self.result = model, params, val, result
        self.best: list[torch.Tensor] | None = None
        self.best_loss = math.inf
        self.best_step = 0

    def measure(self, step: int) -> None:
        assert self.val is not None
        loss = validation_loss(self.model, self.val)
        self.result.val_losses.append((step, loss))
        if loss < self.best_loss:
            self.best_loss, self.best = loss, [p.detach().clone() for p in self.params]
            self.best_step = step

    def restore(self, *, default: int) -> int:
        """Put the best parameters back; the step they are from (``default`` if none was measured)."""
        if self.best is None:
            return default
        with torch.no_grad():
            for p, b in zip(self.params, self.best, strict=True):
                p.copy_(b)
        return self.best_step


def train_base(
    demos: DemoSet,
    *,
    steps: int = 2000,
    lr: float = 1e-3,
    batch_size: int = 64,
    seed: int = 0,
    vocabulary: Sequence[str] = (),
    log: Callable[[str], None] | None = None,
    **model_overrides: Any,
) -> tuple[CoralPolicy, TrainResult]:
    """Pre-train a fresh policy on all of ``demos`` (``model_overrides``: PolicyConfig fields).

    ``vocabulary``: more instructions whose words the tokenizer must know, for tasks
    the base is later fine-tuned on but never pre-trained on (a VLA's language model
    knows the words of a new task; what it has not learnt is what they ask for).
    """
    model_overrides.setdefault("chunk", demos.chunk)
    model = build_policy([*demos.instructions, *vocabulary], seed=seed, **model_overrides)
    result = behavior_clone(
        model,
        demos,
        list(model.parameters()),
        steps=steps,
        lr=lr,
        batch_size=batch_size,
        seed=seed,
        weight_decay=1e-4,
        warmup=min(100, steps // 10),
        log=log,
    )
    return model, result


@dataclass
class TrainedExpert:
    task: str
    instruction: str
    tensors: dict[str, np.ndarray]
    targets: tuple[str, ...]
    rank: int
    alpha: float
    result: TrainResult


def train_expert(
    base: CoralPolicy,
    demos: DemoSet,
    task: str,
    *,
    steps: int = 300,
    lr: float = 2e-3,
    rank: int = DEFAULT_RANK,
    alpha: float = DEFAULT_ALPHA,
    batch_size: int = 64,
    seed: int = 0,
    targets: Sequence[str] = LORA_TARGETS,
    val: DemoSet | None = None,
    val_every: int = 0,
    log: Callable[[str], None] | None = None,
) -> TrainedExpert:
    """LoRA on a frozen copy of ``base`` with ``task``'s demonstrations; the base is not modified.

    ``val``: held-out demonstrations (only ``task``'s are used); the expert is the
    best checkpoint by validation loss, the untouched base (B = 0) included.
    """
    model = copy.deepcopy(base)
    torch.manual_seed(seed)  # A's initialisation: the same expert for the same seed, whatever ran before
    wrapped = inject_lora(model, targets, rank=rank, alpha=alpha)
    data = demos.subset([task])
    result = behavior_clone(
        model,
        data,
        list(lora_parameters(wrapped)),
        steps=steps,
        lr=lr,
        batch_size=batch_size,
        seed=seed,
        val=val.subset([task]) if val is not None else None,
        val_every=val_every,
        log=log,
    )
    return TrainedExpert(
        task=task,
        instruction=demos.instructions[demos.task_names.index(task)],
        tensors=lora_tensors(wrapped),
        targets=tuple(targets),
        rank=rank,
        alpha=alpha,
        result=result,
    )


def _full_copy(base: CoralPolicy) -> CoralPolicy:
    model = copy.deepcopy(base)
    model.requires_grad_(True)
    return model


def train_independent(
    base: CoralPolicy,
    demos: DemoSet,
    task: str,
    *,
    steps: int,
    lr: float = 5e-4,
    batch_size: int = 64,
    seed: int = 0,
    val: DemoSet | None = None,
    val_every: int = 0,
    log: Callable[[str], None] | None = None,
) -> tuple[CoralPolicy, TrainResult]:
    """Full fine-tuning of a copy of ``base`` on ``task`` alone (one full checkpoint per task)."""
    model = _full_copy(base)
    result = behavior_clone(
        model,
        demos.subset([task]),
        list(model.parameters()),
        steps=steps,
        lr=lr,
        batch_size=batch_size,
        seed=seed,
        val=val.subset([task]) if val is not None else None,
        val_every=val_every,
        log=log,
    )
    return model, result


def train_joint(
    base: CoralPolicy,
    demos: DemoSet,
    *,
    steps: int,
    lr: float = 5e-4,
    batch_size: int = 64,
    seed: int = 0,
    val: DemoSet | None = None,
    val_every: int = 0,
    log: Callable[[str], None] | None = None,
) -> tuple[CoralPolicy, TrainResult]:
    """Full fine-tuning of a copy of ``base`` on every task's demonstrations at once."""
    model = _full_copy(base)
    result = behavior_clone(
        model,
        demos,
        list(model.parameters()),
        steps=steps,
        lr=lr,
        batch_size=batch_size,
        seed=seed,
        val=val,
        val_every=val_every,
        log=log,
    )
    return model, result


def train_sequential(
    base: CoralPolicy,
    demos: DemoSet,
    tasks: Sequence[str],
    *,
    steps_per_task: int,
    lr: float = 5e-4,
    batch_size: int = 64,
    seed: int = 0,
    val: DemoSet | None = None,
    val_every: int = 0,
    on_stage: Callable[[int, str, CoralPolicy], None] | None = None,
    log: Callable[[str], None] | None = None,
) -> tuple[CoralPolicy, list[TrainResult]]:
    """Full fine-tuning of one copy of ``base`` on ``tasks`` in order; ``on_stage`` sees the model after each.

    With ``val``, each stage keeps its best checkpoint by the validation loss of its own task.
    """
    model = _full_copy(base)
    results = []
    for i, task in enumerate(tasks):
        results.append(
            behavior_clone(
                model,
                demos.subset([task]),
                list(model.parameters()),
                steps=steps_per_task,
                lr=lr,
                batch_size=batch_size,
                seed=seed + i,
                val=val.subset([task]) if val is not None else None,
                val_every=val_every,
                log=log,
            )
        )
        if on_stage is not None:
            on_stage(i, task, model)
    return model, results
