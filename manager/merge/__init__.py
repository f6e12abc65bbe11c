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
  (when both sides know one), every target exists and is an ``nn.Linear``, transformers'
  ``Conv1D`` (whose weight is ``[in, out]``: the delta is added transposed) or an
  ``nn.MultiheadAttention`` (as PEFT adapts it: the pair at the module's path goes to its
  packed ``in_proj_weight``, ``<path>.out_proj`` is a Linear target of its own), the factor
  shapes fit the layer, one rank, finite values, saved modules exist with the right shapes,
  no target inside a saved module. Any failure raises a :mod:`manager.errors` class and
  the model is bit-identical to before the call. An expert that matches no module is an
  error, not a silent base model. ``import_peft`` (and ``coral import``) run the checks that
  need no model, so an adapter refused for its own content is refused before a file is written.
* **Non-finite results are refused too.** Where a bound on ``|W0| + |scale B A|`` does not
  prove every result finite (a float16 overflow, say, or a weight holding Inf), each engine
  checks every result after the cast; a non-finite one rolls the switch back (targets
  re-merged from the pristine copies for the previous expert, or restored) and raises
  :class:`NonFiniteError`.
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
A small C library (``kernel/coral_merge.c``) fuses restore and merge per tile of rows: a block
of ``B @ A`` is computed in float32 in registers, added to the pristine block and cast once,
so memory traffic is that of one read of ``W0`` and one write of ``W``. It is built once per
user for the machine's architecture, without ``-march``, into a private folder (see
:mod:`manager.merge.kernel`), and picks its path at run time: AVX-512 (AMX tiles for
bf16-exact factors where the CPU has them), AVX2+FMA on every other x86-64 CPU since 2013,
NEON on aarch64. ``CORAL_MERGE_ISA`` or ``ExpertManager(isa=...)`` forces one. Rows are split
over ``num_threads`` threads (default: ``torch.get_num_threads()``). Elsewhere (CUDA, no
compiler, ``kernel="torch"``) the torch path computes the same formula: one ``addmm`` per
target where the weight is float32, float32 scratch blocks and one cast otherwise.

Layout: :mod:`~manager.merge.plan` (validation), :mod:`~manager.merge.engine` (the native and
torch engines), :mod:`~manager.merge.kernel` (the C source and its loader),
:mod:`~manager.merge.locks` and :mod:`~manager.merge.lru`, :mod:`~manager.merge.manager`
(:class:`ExpertManager`).
"""

from __future__ import annotations

from manager.merge.engine import STREAMING_STORE_BYTES
from manager.merge.kernel import kernel_info
from manager.merge.manager import DEFAULT_CACHE_BYTES, ActivationReport, ExpertManager, PreparedExpert

__all__ = [
    "DEFAULT_CACHE_BYTES",
    "STREAMING_STORE_BYTES",
    "ActivationReport",
    "ExpertManager",
    "PreparedExpert",
    "kernel_info",
]
