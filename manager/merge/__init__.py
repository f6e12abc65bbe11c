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
On x86-64 CPUs with AVX-512 a small C kernel (``kernel/coral_merge.c``, compiled once per machine
with ``cc -O3 -march=native`` into ``$CORAL_CACHE_DIR/kernels``) fuses restore and merge
per row block: a block of ``B @ A`` is computed in float32 (AMX bf16 tiles when both
factors are exactly bf16 and the CPU has AMX: their products are exact in float32; AVX-512
FMA otherwise), added to the pristine block and cast once while the block is in L1, then
stored with streaming stores for large switches, so memory traffic is that of one read of
``W0`` and one write of ``W``. Rows are split over ``num_threads`` threads (default:
``torch.get_num_threads()``). Elsewhere (CUDA, other CPUs, no compiler, ``kernel="torch"``)
the same formula runs blocked in torch: ``addmm`` on a float32 copy of a block of ``W0``,
one cast into ``W``.

Layout: :mod:`~manager.merge.plan` (validation), :mod:`~manager.merge.engine` (the native and
torch engines), :mod:`~manager.merge.kernel` (the C source and its loader),
:mod:`~manager.merge.locks` and :mod:`~manager.merge.lru`, :mod:`~manager.merge.manager`
(:class:`ExpertManager`).
"""

from __future__ import annotations

from manager.merge.engine import STREAMING_STORE_BYTES
from manager.merge.kernel import kernel_info
from manager.merge.manager import DEFAULT_CACHE_BYTES, ActivationReport, ExpertManager, PreparedExpert

__all__ = ["DEFAULT_CACHE_BYTES", "STREAMING_STORE_BYTES", "ActivationReport", "ExpertManager", "PreparedExpert", "kernel_info"]
