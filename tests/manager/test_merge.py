"""ExpertManager against PEFT on the real all-MiniLM-L6-v2 weights, exact restore, bad input, threads.

Tolerances (each named where used):

``ulp(x)`` below is ``max(eps_d * |x|, smallest subnormal)``, the spacing of the weight dtype.

* ``merge_bound``: ours and PEFT's ``merge_and_unload`` compute the same real number
  ``x = W0 + s * B @ A`` with different rounding: PEFT rounds ``B @ A``, then the product
  with ``s`` and then the sum (and in bf16/fp16 possibly the delta to that dtype first);
  we round a float32 dot product once into ``W``'s dtype. Each result is within one
  ulp of ``x`` plus the float32 dot-product error, so the two differ by at most
  ``ulp(x) + ulp(D) + (r + 2) * eps_32 * (|W0| + s * |B| @ |A|)`` (``D = s * B @ A``).
* ``single_rounding_bound``: ours is within half an ulp of the exact value plus the
  float32 dot-product error: ``ulp(x) / 2 + (r + 1) * eps_32 * (|W0| + s |B| @ |A|)``.
* outputs in float32: weights agree to a few float32 ulps; six LayerNorm-ed layers keep
  activations O(1), so ``atol = rtol = 1e-5`` leaves two orders of magnitude of margin.
* outputs in bf16/fp16: the gap between our merged model and PEFT's must not exceed the
  gap between PEFT's and the float32 truth (the dtype's own error), i.e. the two merges are
  indistinguishable at the dtype's precision.
"""

from __future__ import annotations

import copy
import threading
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from torch import nn

from manager.errors import (
    BackboneMismatchError,
    CoralError,
    ExpertValidationError,
    NonFiniteError,
    RankMismatchError,
    RoutingError,
    ShapeMismatchError,
    TargetNotFoundError,
    UnsupportedLayerError,
)
from manager.expert import Expert, save_expert
from manager.format import ExpertMetadata
from manager.loading import load_expert
from manager.merge import ExpertManager, kernel_info
from manager.merge.plan import bf16_exact
from manager.peft import import_peft
from manager.types import Resolution
from tests.support.factories import fake_backbone_hash


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)  # the shared 2-core machine stalls default thread pools; the kernel splits by this


INFO = kernel_info()
NATIVE = INFO["native"]
NATIVE_ISAS = INFO["available"]  # every native path this CPU runs (an AVX-512 CPU runs avx2 too)
PATHS = ["torch", *NATIVE_ISAS]
ATTN = [
    f"encoder.layer.{i}.attention.{m}"
    for i in range(6)
    for m in ("self.query", "self.key", "self.value", "output.dense")
]


def snapshot(model: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def assert_bit_identical(model: nn.Module, snap: dict[str, torch.Tensor]) -> None:
    state = model.state_dict()
    assert state.keys() == snap.keys()
    changed = [k for k in snap if not torch.equal(state[k], snap[k])]
    assert not changed, f"tensors changed: {changed[:5]}"


def tokens(n: int = 12, seed: int = 0) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    ids = torch.randint(1000, 20000, (2, n), generator=gen)
    return {"input_ids": ids, "attention_mask": torch.ones_like(ids)}


def forward(model: nn.Module, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
    with torch.no_grad():
        return model(**inputs).last_hidden_state.float()


def ulp(x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """An upper bound on the spacing of ``dtype`` at ``x`` (subnormals have a fixed spacing)."""
    fi = torch.finfo(dtype)
    return torch.clamp(fi.eps * x.abs(), min=fi.smallest_normal * fi.eps)


def exact_parts(
    w0: torch.Tensor, a: torch.Tensor, b: torch.Tensor, s: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(x = W0 + D exactly in float64, D, s*|B|@|A|) for a Linear weight."""
    d = s * (b.double() @ a.double())
    return w0.double() + d, d, s * (b.double().abs() @ a.double().abs())


# ============================================================================ correctness vs PEFT
def manager_on(model: nn.Module, path: str, **kwargs: object) -> ExpertManager:
    """An ExpertManager on one merge path: "torch", or a native ISA forced (CORAL_MERGE_ISA does the same)."""
    if path == "torch":
        return ExpertManager(model, kernel="torch", **kwargs)  # type: ignore[arg-type]
    return ExpertManager(model, kernel="native", isa=path, **kwargs)  # type: ignore[arg-type]


def expected_kernel(path: str, bf16_factors: bool) -> str:
    return "avx512" if path == "amx" and not bf16_factors else path


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("bf16_factors", [False, True], ids=["fp32-factors", "bf16-exact-factors"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_merge_matches_peft_merge_and_unload(
    dtype: torch.dtype,
    bf16_factors: bool,
    path: str,
    minilm_model: Callable[..., nn.Module],
    minilm_adapter: Callable[..., Path],
) -> None:
    from peft import PeftModel

    adapter = minilm_adapter(seed=1, bf16_factors=bf16_factors)
    base = minilm_model(dtype)
    pristine = snapshot(base)
    peft_merged = PeftModel.from_pretrained(copy.deepcopy(base), str(adapter)).merge_and_unload()
    truth32 = PeftModel.from_pretrained(minilm_model(torch.float32), str(adapter)).merge_and_unload()

    expert = import_peft(adapter)
    manager = manager_on(base, path)
    report = manager.activate(expert)
    assert report.targets == len(ATTN) and manager.active is expert
    assert report.kernel == expected_kernel(path, bf16_factors)

    eps32, r, s = torch.finfo(torch.float32).eps, expert.rank, expert.scale
    ours, theirs = base.state_dict(), peft_merged.state_dict()
    for path in ATTN:
        a, b = expert.lora[path]
        x, d, mag = exact_parts(pristine[f"{path}.weight"], a, b, s)
        w0 = pristine[f"{path}.weight"].double().abs()
        merge_bound = ulp(x, dtype) + ulp(d, dtype) + (r + 2) * eps32 * (w0 + mag)
        got = ours[f"{path}.weight"].double()
        assert ((got - theirs[f"{path}.weight"].double()).abs() <= merge_bound).all(), path
        single_rounding_bound = ulp(x, dtype) / 2 + (r + 1) * eps32 * (w0 + mag)
        assert ((got - x).abs() <= single_rounding_bound).all(), path
    untouched = [k for k in ours if not any(k.startswith(p + ".") for p in ATTN)]
    assert all(torch.equal(ours[k], theirs[k]) for k in untouched)

    inputs = tokens()
    y_ours, y_peft, y_truth = forward(base, inputs), forward(peft_merged, inputs), forward(truth32, inputs)
    if dtype == torch.float32:
        torch.testing.assert_close(y_ours, y_peft, atol=1e-5, rtol=1e-5)  # see module docstring
    else:
        assert (y_ours - y_peft).abs().max() <= (y_peft - y_truth).abs().max()  # within the dtype's own error

    manager.deactivate()
    assert_bit_identical(base, pristine)


# ============================================================================ exact restore
SWITCH_CASES = (
    [
        (torch.float32, "auto", False, 1000),
        (torch.bfloat16, "auto", True, 1000),  # bf16-exact factors: AMX tiles where the CPU has them
        (torch.bfloat16, "auto", False, 1000),
        (torch.float16, "auto", False, 1000),
        # the torch path restores with the same copy; 200 switches keep the test within its time budget
        (torch.bfloat16, "torch", False, 200),
    ]
    + [(torch.bfloat16, isa, False, 200) for isa in NATIVE_ISAS[1:]]
)  # the paths "auto" does not pick here (avx2 on AVX-512)


@pytest.mark.parametrize(
    ("dtype", "kernel", "bf16_factors", "switches"),
    SWITCH_CASES,
    ids=["fp32", "bf16-exact-factors", "bf16", "fp16", "bf16-torch"] + [f"bf16-{i}" for i in NATIVE_ISAS[1:]],
)
def test_thousand_switches_restore_bit_exact(
    dtype: torch.dtype,
    kernel: str,
    bf16_factors: bool,
    switches: int,
    minilm_model: Callable[..., nn.Module],
    synthetic_expert: Callable[..., Expert],
) -> None:
    model = minilm_model(dtype)
    pristine = snapshot(model)
    factor = torch.bfloat16 if bf16_factors else torch.float32
    # two layers' attention (8 targets, 1.2M weights): overlapping, not equal, target sets
    one = synthetic_expert(model, ATTN[:8], r=8, seed=1, dtype=factor)
    two = synthetic_expert(model, ATTN[2:8] + ATTN[12:14], r=8, seed=2, dtype=factor)
    manager = ExpertManager(model) if kernel == "auto" else manager_on(model, kernel)
    manager.activate(one)
    first_one = snapshot(model)
    for _ in range(switches // 2):
        manager.activate(two)
        manager.activate(one)
    assert_bit_identical(model, first_one)  # merging is deterministic: the same bits every time
    manager.deactivate()
    assert_bit_identical(model, pristine)
    touched = ATTN[:8] + ATTN[12:14]
    assert manager.pristine_bytes == sum(
        pristine[f"{p}.weight"].numel() * pristine[f"{p}.weight"].element_size() for p in touched
    )


@pytest.mark.parametrize(
    "isa", NATIVE_ISAS or [pytest.param("none", marks=pytest.mark.skip(reason=f"no native path: {INFO['detail']}"))]
)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=["fp32", "bf16", "fp16"])
@pytest.mark.parametrize("r", [1, 3, 16, 40], ids=lambda r: f"r{r}")
@pytest.mark.parametrize("bf16_factors", [False, True], ids=["fp32-factors", "bf16-factors"])
def test_native_kernel_agrees_with_torch_on_odd_shapes(
    isa: str, dtype: torch.dtype, r: int, bf16_factors: bool
) -> None:
    """Row/column tails, ranks that AMX pads (odd) or chunks (> 32), Conv1D orientation."""
    from transformers.pytorch_utils import Conv1D

    torch.manual_seed(r)
    model = nn.Sequential(nn.Linear(37, 100), nn.Linear(100, 17), nn.Linear(200, 129), Conv1D(70, 33)).to(dtype)
    targets = ["0", "1", "2", "3"]
    expert = synthetic_expert_of(model, targets, r, torch.bfloat16 if bf16_factors else torch.float32)
    native, reference = model, copy.deepcopy(model)
    pristine = snapshot(model)
    manager_on(native, isa).activate(expert)
    ExpertManager(reference, kernel="torch").activate(expert)
    eps32 = torch.finfo(torch.float32).eps
    for name in ("0.weight", "1.weight", "2.weight", "3.weight"):
        got, want = native.state_dict()[name].double(), reference.state_dict()[name].double()
        a, b = expert.lora[name[:-7]]
        w0 = pristine[name].double()
        d = expert.scale * (b.double() @ a.double())
        mag = expert.scale * (b.double().abs() @ a.double().abs())
        if name == "3.weight":  # Conv1D: weight [in, out], delta transposed
            d, mag = d.t(), mag.t()
        x = w0 + d
        # each is within half an ulp of x plus its float32 error (up to r + 2 roundings):
        # within twice that of each other
        bound = ulp(x, dtype) + (r + 2) * eps32 * (w0.abs() + mag)
        assert ((got - want).abs() <= bound).all(), name
        assert ((got - x).abs() <= ulp(x, dtype) / 2 + (r + 1) * eps32 * (w0.abs() + mag)).all(), name


def synthetic_expert_of(model: nn.Module, targets: list[str], r: int, dtype: torch.dtype) -> Expert:
    from tests.manager.conftest import synthetic_expert_for

    return synthetic_expert_for(model, targets, r=r, seed=r, dtype=dtype, b_std=0.05)  # type: ignore[return-value]


# ============================================================================ bad input leaves the model bit-identical
def _case_wrong_backbone(model: nn.Module, mk: Callable[..., Expert]) -> Expert:
    return mk(model, ATTN[:2], backbone_hash=fake_backbone_hash("another backbone"))


def _case_missing_target(model: nn.Module, mk: Callable[..., Expert]) -> Expert:
    e = mk(model, ATTN[:2])
    e.lora["encoder.layer.9.attention.self.query"] = e.lora[ATTN[0]]
    return e


def _case_no_module_matches(model: nn.Module, mk: Callable[..., Expert]) -> Expert:
    a, b = torch.randn(4, 384), torch.randn(384, 4)
    return Expert(metadata=ExpertMetadata(alpha=8.0), lora={"transformer.h.0.attn.c_attn": (a, b), "lm_head": (a, b)})


def _case_unsupported_layer(model: nn.Module, mk: Callable[..., Expert]) -> Expert:
    e = mk(model, ATTN[:1])
    e.lora["embeddings.LayerNorm"] = (torch.randn(4, 384), torch.randn(384, 4))
    return e


def _case_wrong_shape(model: nn.Module, mk: Callable[..., Expert]) -> Expert:
    e = mk(model, ATTN[:2])
    a, b = e.lora[ATTN[1]]
    e.lora[ATTN[1]] = (torch.randn(a.shape[0], 385), b)  # in_features 385 != 384
    return e


def _case_wrong_rank(model: nn.Module, mk: Callable[..., Expert]) -> Expert:
    e = mk(model, ATTN[:2], r=4)
    e.lora[ATTN[1]] = (torch.randn(8, 384), torch.randn(384, 8))  # bypasses the constructor's check
    return e


def _case_nan_factor(model: nn.Module, mk: Callable[..., Expert]) -> Expert:
    e = mk(model, ATTN[:3])
    e.lora[ATTN[2]][1][5, 1] = float("nan")
    return e


def _case_inf_saved(model: nn.Module, mk: Callable[..., Expert]) -> Expert:
    e = mk(model, ATTN[:1], saved=["pooler.dense"])
    e.full["pooler.dense"]["bias"][0] = float("inf")
    return e


def _case_saved_shape(model: nn.Module, mk: Callable[..., Expert]) -> Expert:
    e = mk(model, ATTN[:1], saved=["pooler.dense"])
    e.full["pooler.dense"]["weight"] = torch.randn(384, 100)
    return e


def _case_saved_missing_param(model: nn.Module, mk: Callable[..., Expert]) -> Expert:
    e = mk(model, ATTN[:1], saved=["pooler.dense"])
    e.full["pooler.dense"]["gamma"] = torch.randn(384)
    return e


def _case_target_inside_saved(model: nn.Module, mk: Callable[..., Expert]) -> Expert:
    return mk(model, ["encoder.layer.5.attention.self.query"], saved=["encoder.layer.5"])


def _case_overflow_result(model: nn.Module, mk: Callable[..., Expert]) -> Expert:
    # finite factors whose product overflows float16 (65504) in the merged weight
    e = mk(model, ATTN[:4])
    a, b = e.lora[ATTN[3]]
    e.lora[ATTN[3]] = (a, b * 1e8)
    return e


BAD_CASES = [
    # validation happens before any kernel runs: one kernel is enough for those cases
    ("wrong-backbone", _case_wrong_backbone, BackboneMismatchError, "auto"),
    ("missing-target", _case_missing_target, TargetNotFoundError, "auto"),
    ("matches-no-module", _case_no_module_matches, TargetNotFoundError, "auto"),
    ("unsupported-layer", _case_unsupported_layer, UnsupportedLayerError, "auto"),
    ("wrong-shape", _case_wrong_shape, ShapeMismatchError, "auto"),
    ("wrong-rank", _case_wrong_rank, RankMismatchError, "auto"),
    ("nan-factor", _case_nan_factor, NonFiniteError, "auto"),
    ("inf-saved-module", _case_inf_saved, NonFiniteError, "auto"),
    ("saved-module-shape", _case_saved_shape, ShapeMismatchError, "auto"),
    ("saved-module-missing-param", _case_saved_missing_param, TargetNotFoundError, "auto"),
    ("target-inside-saved-module", _case_target_inside_saved, ExpertValidationError, "auto"),
    # the overflow is found while merging and rolled back: each kernel detects it its own way
    ("fp16-overflow-after-merge", _case_overflow_result, NonFiniteError, "auto"),
    ("fp16-overflow-after-merge", _case_overflow_result, NonFiniteError, "torch"),
]


@pytest.mark.parametrize("with_active", [False, True], ids=["from-base", "over-active-expert"])
@pytest.mark.parametrize(("case", "make", "error", "kernel"), BAD_CASES, ids=[f"{c[0]}-{c[3]}" for c in BAD_CASES])
def test_bad_expert_raises_and_leaves_model_bit_identical(
    case: str,
    make: Callable[..., Expert],
    error: type[CoralError],
    kernel: str,
    with_active: bool,
    minilm_model: Callable[..., nn.Module],
    synthetic_expert: Callable[..., Expert],
) -> None:
    model = minilm_model(torch.float16)
    manager = ExpertManager(model, backbone_hash=fake_backbone_hash("minilm"), kernel=kernel)
    previous = synthetic_expert(model, ATTN[2:6], seed=7, saved=["pooler.dense"]) if with_active else None
    if previous is not None:
        manager.activate(previous)
    before = snapshot(model)
    bad = make(model, synthetic_expert)
    with pytest.raises(error) as info:
        manager.activate(bad)
    assert isinstance(info.value, CoralError) and info.value.message
    assert_bit_identical(model, before)
    assert manager.active is previous
    manager.deactivate()  # and the manager still restores the base model exactly
    manager.activate(synthetic_expert(model, ATTN[:2], seed=9))
    manager.deactivate()


def test_peft_wrapped_model_is_refused_with_a_fix(
    minilm_model: Callable[..., nn.Module], minilm_adapter: Callable[..., Path]
) -> None:
    from peft import PeftModel

    wrapped = PeftModel.from_pretrained(minilm_model(), str(minilm_adapter())).base_model.model
    before = snapshot(wrapped)
    with pytest.raises(UnsupportedLayerError, match="base model"):
        ExpertManager(wrapped).activate(import_peft(minilm_adapter(seed=3)))
    assert_bit_identical(wrapped, before)


def test_bad_files_are_refused_before_loading(
    tmp_path: Path, minilm_model: Callable[..., nn.Module], synthetic_expert: Callable[..., Expert]
) -> None:
    from manager.errors import NotSafetensorsError, TruncatedFileError

    model = minilm_model()
    before = snapshot(model)
    good = save_expert(synthetic_expert(model, ATTN[:2]), tmp_path / "good.safetensors")
    data = good.read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(data[:-10])
    (tmp_path / "junk.safetensors").write_bytes(b"not an expert at all")
    manager = ExpertManager(model)
    with pytest.raises(TruncatedFileError):
        manager.activate(tmp_path / "cut.safetensors")
    with pytest.raises(NotSafetensorsError):
        manager.activate(str(tmp_path / "junk.safetensors"))
    with pytest.raises(RoutingError, match="no resolver"):
        manager.activate("put the bowl on the plate")
    assert_bit_identical(model, before)


# ============================================================================ saved modules, Conv1D, prepared switching
def test_saved_modules_swap_in_and_restore(
    minilm_model: Callable[..., nn.Module], synthetic_expert: Callable[..., Expert]
) -> None:
    model = minilm_model()
    pristine = snapshot(model)
    expert = synthetic_expert(model, ATTN[:4], saved=["pooler.dense"])
    manager = ExpertManager(model)
    report = manager.activate(expert)
    assert report.saved_modules == 1
    assert torch.equal(model.pooler.dense.weight, expert.full["pooler.dense"]["weight"])
    assert torch.equal(model.pooler.dense.bias, expert.full["pooler.dense"]["bias"])
    manager.activate(synthetic_expert(model, ATTN[4:8], seed=5))  # no saved module: the original comes back
    assert torch.equal(model.pooler.dense.weight, pristine["pooler.dense.weight"])
    manager.deactivate()
    assert_bit_identical(model, pristine)


def test_conv1d_fan_in_fan_out_matches_peft(tmp_path: Path, tiny_gpt2: Callable[..., nn.Module]) -> None:
    from peft import PeftModel

    from tests.manager.conftest import lora_adapter

    model = tiny_gpt2()
    adapter = lora_adapter(
        model, tmp_path / "gpt2", targets=["c_attn", "c_proj"], r=4, alpha=8, fan_in_fan_out=True, b_std=0.1
    )
    theirs = PeftModel.from_pretrained(copy.deepcopy(model), str(adapter)).merge_and_unload()
    pristine = snapshot(model)
    manager = ExpertManager(model)
    manager.activate(adapter)  # a PEFT folder activates directly
    ids = torch.randint(0, 64, (2, 16), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        # weights agree to float32 rounding (see merge_bound); tiny activations: a float32-level tolerance
        torch.testing.assert_close(model(ids).last_hidden_state, theirs(ids).last_hidden_state, atol=1e-5, rtol=1e-5)
    for k, v in theirs.state_dict().items():
        torch.testing.assert_close(model.state_dict()[k], v, atol=1e-6, rtol=1e-6)  # |W| < 1: a few float32 ulps
    manager.deactivate()
    assert_bit_identical(model, pristine)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_prepared_switch_is_a_swap_with_the_same_bits(
    dtype: torch.dtype, minilm_model: Callable[..., nn.Module], synthetic_expert: Callable[..., Expert]
) -> None:
    model = minilm_model(dtype)
    pristine = snapshot(model)
    one = synthetic_expert(model, ATTN, seed=1, saved=["pooler.dense"])
    two = synthetic_expert(model, ATTN[:12], seed=2)
    reference = minilm_model(dtype)
    ref_manager = ExpertManager(reference)
    ref_manager.activate(one)
    want_one = snapshot(reference)
    ref_manager.activate(two)
    want_two = snapshot(reference)

    manager = ExpertManager(model)
    prepared = manager.prepare(one)
    assert prepared.nbytes == sum(
        pristine[f"{p}.weight"].numel() * pristine[f"{p}.weight"].element_size() for p in ATTN
    )
    assert_bit_identical(model, pristine)  # preparing touches nothing
    report = manager.activate(one)
    assert report.kernel == "swap"
    assert_bit_identical(model, want_one)
    future = manager.prepare(two, background=True)
    future.result(timeout=60)
    assert manager.activate(two).kernel == "swap"
    assert_bit_identical(model, want_two)
    assert manager.activate(one).kernel != "swap"  # consumed: merged by the kernel again
    assert_bit_identical(model, want_one)
    manager.deactivate()
    assert_bit_identical(model, pristine)
    manager.release_prepared()


# ============================================================================ resolver, cache
class DictResolver:
    """A minimal resolver (the manager.types.Resolver protocol): instruction -> file, else abstain."""

    def __init__(self, table: dict[str, Path]) -> None:
        self.table = table

    def resolve(self, instruction: str) -> Resolution:
        path = self.table.get(instruction)
        if path is None:
            return Resolution(path=None, method="none", reason="no expert is close enough", score=0.31, runner_up="x")
        return Resolution(path=path, method="exact", instruction=instruction, score=1.0, timings={"route": 0.001})


def test_activate_by_instruction_and_abstain(
    tmp_path: Path, minilm_model: Callable[..., nn.Module], synthetic_expert: Callable[..., Expert]
) -> None:
    model = minilm_model()
    pristine = snapshot(model)
    path = save_expert(
        synthetic_expert(model, ATTN[:6], instruction="put the bowl on the plate"), tmp_path / "bowl.safetensors"
    )
    manager = ExpertManager(model, resolver=DictResolver({"put the bowl on the plate": path}))
    report = manager.activate("put the bowl on the plate")
    assert (report.method, report.score, report.expert, report.path) == (
        "exact",
        1.0,
        "put the bowl on the plate",
        path,
    )
    assert {"resolve", "resolve.route", "load", "validate", "merge", "total"} <= report.timings.keys()
    assert all(v >= 0 for v in report.timings.values())
    assert manager.active is not None
    report = manager.activate("dance the tango")
    assert report.abstained and report.method == "none" and "close enough" in report.reason
    assert manager.active is None
    assert_bit_identical(model, pristine)
    manager.prepare("put the bowl on the plate")  # resolved and merged ahead: the switch is a swap
    assert manager.activate("put the bowl on the plate").kernel == "swap"
    with pytest.raises(RoutingError, match="close enough"):
        manager.prepare("dance the tango")
    manager.deactivate()
    assert_bit_identical(model, pristine)


def test_lru_of_decoded_experts_is_bounded_in_bytes(
    tmp_path: Path, minilm_model: Callable[..., nn.Module], synthetic_expert: Callable[..., Expert]
) -> None:
    model = minilm_model()
    paths = [save_expert(synthetic_expert(model, ATTN[:8], seed=i), tmp_path / f"e{i}.safetensors") for i in range(4)]
    one = load_expert(paths[0])
    budget = int(one.nbytes * 4.5)  # room for two experts and their float32 factors, not three
    manager = ExpertManager(model, cache_bytes=budget)
    manager.activate(paths[0])
    first = manager.active
    manager.activate(paths[1])
    manager.activate(paths[0])
    assert manager.active is first  # a cache hit: decoded once
    for p in paths:
        manager.activate(p)
        assert manager._cache.nbytes <= budget
    manager.activate(paths[0])
    assert manager.active is not first  # evicted meanwhile, decoded again


# ============================================================================ thread safety
def test_forward_in_another_thread_never_sees_a_half_switched_model(
    minilm_model: Callable[..., nn.Module], synthetic_expert: Callable[..., Expert]
) -> None:
    model = minilm_model()
    one = synthetic_expert(model, ATTN, seed=1, b_std=0.05)
    two = synthetic_expert(model, ATTN, seed=2, b_std=0.05)
    inputs = tokens(8)
    manager = ExpertManager(model)
    expected = [forward(model, inputs)]
    for e in (one, two):
        manager.activate(e)
        expected.append(forward(model, inputs))
    manager.deactivate()
    assert not torch.equal(expected[1], expected[2])

    seen: list[int] = []
    torn: list[float] = []
    stop = threading.Event()

    def loop() -> None:
        torch.set_num_threads(1)  # the same thread count as the expected outputs
        while not stop.is_set():
            with manager.inference() as m:
                y = forward(m, inputs)
            match = [i for i, e in enumerate(expected) if torch.equal(y, e)]
            if match:
                seen.append(match[0])
            else:
                torn.append(min(float((y - e).abs().max()) for e in expected))

    worker = threading.Thread(target=loop)
    worker.start()
    try:
        for i in range(90):
            if i % 3 == 2:
                manager.deactivate()
            else:
                manager.activate(one if i % 3 == 0 else two)
    finally:
        stop.set()
        worker.join(60)
    assert not torn, f"{len(torn)} forward passes saw a mixed model (distance {torn[:3]})"
    assert len(seen) >= 10


def test_activate_inside_inference_refuses_instead_of_deadlocking(
    minilm_model: Callable[..., nn.Module], synthetic_expert: Callable[..., Expert]
) -> None:
    model = minilm_model()
    manager = ExpertManager(model)
    with (
        manager.inference(),
        manager.inference(),
        pytest.raises(RuntimeError, match="deadlock"),
    ):  # nested reads are fine
        manager.activate(synthetic_expert(model, ATTN[:1]))


# =========================================================================== nn.MultiheadAttention (ACT-style policies)
class ActStyle(nn.Module):
    """An ACT-like transformer: encoder self-attention, decoder self- and cross-attention, feed-forward, a head."""

    def __init__(self) -> None:
        super().__init__()
        layer = nn.TransformerEncoderLayer(32, 4, 64, dropout=0.0, batch_first=True)
        self.encoder = nn.TransformerEncoder(layer, 2, enable_nested_tensor=False)
        self.decoder = nn.TransformerDecoderLayer(32, 4, 64, dropout=0.0, batch_first=True)
        self.action_head = nn.Linear(32, 6)

    def forward(self, obs: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        return self.action_head(self.decoder(queries, self.encoder(obs)))


MHA_TARGETS = ["self_attn", "multihead_attn", "linear1", "action_head"]


def mha_adapter(model: nn.Module, out: Path, seed: int = 0) -> Path:
    """A PEFT LoRA adapter on the attention modules themselves (PEFT's lora.MultiheadAttention), B non-zero."""
    from peft import LoraConfig, get_peft_model

    peft_model = get_peft_model(copy.deepcopy(model), LoraConfig(r=4, lora_alpha=8, target_modules=MHA_TARGETS))
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in peft_model.named_parameters():
            if ".lora_A." in name or ".lora_B." in name:
                p.copy_(torch.randn(p.shape, generator=gen) * (0.05 if ".lora_B." in name else 0.1))
    peft_model.save_pretrained(str(out))
    return out


def act_inputs() -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(1)
    return torch.randn(2, 10, 32, generator=gen), torch.randn(2, 5, 32, generator=gen)


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_multihead_attention_targets_match_peft(dtype: torch.dtype, path: str, tmp_path: Path) -> None:
    from peft import PeftModel

    torch.manual_seed(0)
    model = ActStyle().eval().to(dtype)
    base = copy.deepcopy(model)
    adapter = mha_adapter(model, tmp_path / "adapter")
    expert = import_peft(adapter)
    # PEFT saves the out_proj pair of a MultiheadAttention under "<mha>.base_layer.out_proj":
    # the module is "<mha>.out_proj"
    assert "decoder.multihead_attn" in expert.lora and "decoder.multihead_attn.out_proj" in expert.lora
    assert "encoder.layers.0.self_attn.out_proj" in expert.lora and not any("base_layer" in k for k in expert.lora)
    theirs = PeftModel.from_pretrained(copy.deepcopy(base), str(adapter)).merge_and_unload().eval()
    truth32 = PeftModel.from_pretrained(copy.deepcopy(base).float(), str(adapter)).merge_and_unload().eval()
    pristine = snapshot(model)
    manager = manager_on(model, path)
    report = manager.activate(expert)
    # 2 encoder layers x (self_attn, its out_proj, linear1)
    # + the decoder's self_attn, multihead_attn, their out_projs, linear1 + head
    assert report.targets == len(expert.lora) == 2 * 3 + 5 + 1
    # PEFT keeps adapter weights in float32 whatever the model's dtype, and random factors are not all exact in
    # bfloat16: a forced AMX path merges such pairs on AVX-512 and reports AMX only if some pair took it.
    exact = any(bf16_exact(a) and bf16_exact(b) for a, b in expert.lora.values())
    assert report.kernel == expected_kernel(path, exact)
    eps32, s = torch.finfo(torch.float32).eps, expert.scale
    ours, peft_state = snapshot(model), theirs.state_dict()
    for target, (a, b) in expert.lora.items():
        name = f"{target}.in_proj_weight" if target.endswith("attn") else f"{target}.weight"
        x, d, mag = exact_parts(pristine[name], a, b, s)
        w0 = pristine[name].double().abs()
        merge_bound = ulp(x, dtype) + ulp(d, dtype) + (a.shape[0] + 2) * eps32 * (w0 + mag)  # see the module docstring
        assert ((ours[name].double() - peft_state[name].double()).abs() <= merge_bound).all(), name
    obs, queries = (t.to(dtype) for t in act_inputs())
    with torch.no_grad():
        with manager.inference():
            y_ours = model(obs, queries).float()
        y_peft, y_truth = theirs(obs, queries).float(), truth32(obs.float(), queries.float())
    if dtype == torch.float32:
        torch.testing.assert_close(y_ours, y_peft, atol=1e-5, rtol=1e-5)  # weights agree to float32 rounding
    else:
        assert (y_ours - y_peft).abs().max() <= (y_peft - y_truth).abs().max()  # within the dtype's own error
    manager.deactivate()
    assert_bit_identical(model, pristine)
    manager.prepare(expert)  # prepared switching swaps in_proj_weight pointers like any weight
    assert manager.activate(expert).kernel == "swap"
    assert_bit_identical(model, ours)  # the same bits as the merge
    manager.deactivate()
    assert_bit_identical(model, pristine)


def test_multihead_attention_through_coral_import(tmp_path: Path) -> None:
    """``coral import`` of an adapter on nn.MultiheadAttention writes an expert that activates."""
    import subprocess
    import sys

    model = ActStyle().eval()
    adapter = mha_adapter(model, tmp_path / "adapter", seed=4)
    out = tmp_path / "mha.safetensors"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "manager.tools",
            "import",
            str(adapter),
            "--out",
            str(out),
            "--instruction",
            "stack the cubes",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    pristine = snapshot(model)
    manager = ExpertManager(model)
    report = manager.activate(out)
    assert report.targets == 12 and not bit_identical_model(model, pristine)
    manager.deactivate()
    assert_bit_identical(model, pristine)


def bit_identical_model(model: nn.Module, snap: dict[str, torch.Tensor]) -> bool:
    return all(torch.equal(v, snap[k]) for k, v in model.state_dict().items())


def test_multihead_attention_with_kdim_is_refused_before_anything_is_written() -> None:
    model = nn.Module()
    model.attn = nn.MultiheadAttention(16, 2, kdim=8, vdim=8)  # separate q/k/v weights: no in_proj_weight
    before = snapshot(model)
    expert = Expert(metadata=ExpertMetadata(alpha=4.0), lora={"attn": (torch.randn(2, 16), torch.randn(48, 2))})
    with pytest.raises(UnsupportedLayerError, match="kdim/vdim"):
        ExpertManager(model).activate(expert)
    assert_bit_identical(model, before)


def conv_adapter(out: Path) -> Path:
    """A PEFT LoRA adapter on a Conv2d (PEFT's lora.Conv2d): factors with 4-D weights."""
    from peft import LoraConfig, get_peft_model

    model = nn.Sequential(nn.Conv2d(3, 8, 3), nn.Flatten(), nn.Linear(8 * 6 * 6, 4))
    peft_model = get_peft_model(model, LoraConfig(r=2, lora_alpha=4, target_modules=["0", "2"]))
    peft_model.save_pretrained(str(out))
    return out


def test_import_refuses_what_activate_would_refuse(tmp_path: Path) -> None:
    """A convolution's adapter: import_peft and ``coral import`` refuse it with the same error, and write nothing."""
    import subprocess
    import sys

    adapter = conv_adapter(tmp_path / "conv")
    with pytest.raises(UnsupportedLayerError, match=r"CORAL merges nn\.Linear") as info:
        import_peft(adapter)
    assert "convolution" in info.value.message and info.value.fix
    out = tmp_path / "conv.safetensors"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "manager.tools",
            "import",
            str(adapter),
            "--out",
            str(out),
            "--instruction",
            "push the button",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode != 0 and "CORAL merges nn.Linear" in done.stderr
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["conv"]
    # activate refuses a 2-D pair on the same Conv2d with the same class and wording
    model = nn.Sequential(nn.Conv2d(3, 8, 3))
    with pytest.raises(UnsupportedLayerError, match=r"CORAL merges nn\.Linear"):
        ExpertManager(model).activate(
            Expert(metadata=ExpertMetadata(alpha=4.0), lora={"0": (torch.randn(2, 27), torch.randn(8, 2))})
        )


# ============================================================================ CUDA (runs only where a GPU is)
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16], ids=["fp32", "bf16", "fp16"])
def test_cuda_merge_one_cast_and_exact_restore(
    dtype: torch.dtype, minilm_model: Callable[..., nn.Module], synthetic_expert: Callable[..., Expert]
) -> None:
    model = minilm_model(dtype).cuda()
    pristine = snapshot(model)
    one, two = synthetic_expert(model, ATTN, seed=1), synthetic_expert(model, ATTN, seed=2)
    manager = ExpertManager(model)
    report = manager.activate(one)
    assert report.kernel == "torch"
    eps32 = torch.finfo(torch.float32).eps
    for path in ATTN:  # the product in float32 (TF32 off or not), one cast: half an ulp plus float32 error
        a, b = one.lora[path]
        x, _, mag = exact_parts(pristine[f"{path}.weight"].cpu(), a, b, one.scale)
        got = model.state_dict()[f"{path}.weight"].double().cpu()
        bound = ulp(x, dtype) / 2 + (a.shape[0] + 2) * eps32 * (pristine[f"{path}.weight"].double().abs().cpu() + mag)
        assert ((got - x).abs() <= bound).all(), path
    bad = synthetic_expert(model, ATTN[:2], seed=3)
    bad.lora[ATTN[0]][0][0, 0] = float("nan")
    before = snapshot(model)
    with pytest.raises(NonFiniteError):
        manager.activate(bad)  # validated before any tensor is touched
    assert_bit_identical(model, before)
    for _ in range(10):
        manager.activate(two)
        manager.activate(one)
    manager.deactivate()
    assert_bit_identical(model, pristine)
