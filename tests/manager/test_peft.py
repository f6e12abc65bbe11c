"""PEFT adapters <-> CORAL experts: round trips PEFT loads, refused adapters, libraries, `coral import`."""

from __future__ import annotations

import json
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from manager.errors import MetadataError, NotSafetensorsError, UnpairedLoraError, UnsupportedLayerError
from manager.expert import save_expert
from manager.format import validate_expert_file
from manager.hashing import backbone_hash
from manager.library import find_library, import_library
from manager.loading import load_expert
from manager.peft import export_peft, import_peft
from tests.manager.conftest import lora_adapter


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def peft_outputs(base: nn.Module, adapter: Path, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
    from peft import PeftModel

    model = PeftModel.from_pretrained(base, str(adapter)).eval()
    with torch.no_grad():
        return model(**inputs).last_hidden_state


def bert_inputs() -> dict[str, torch.Tensor]:
    ids = torch.randint(1000, 20000, (2, 10), generator=torch.Generator().manual_seed(0))
    return {"input_ids": ids, "attention_mask": torch.ones_like(ids)}


# ============================================================================ round trips
@pytest.mark.parametrize(
    "options",
    [
        {"targets": ["query", "value"], "modules_to_save": ["pooler.dense"]},
        {"targets": ["query", "key", "value", "attention.output.dense"], "use_rslora": True, "r": 4, "alpha": 12},
    ],
    ids=["modules_to_save", "rslora"],
)
def test_peft_to_coral_to_peft_round_trip_minilm(
    tmp_path: Path, options: dict, minilm_model: Callable[..., nn.Module], minilm_adapter: Callable[..., Path]
) -> None:
    original = minilm_adapter(seed=4, **options)
    expert = import_peft(original, task_instruction="open the top drawer", backbone_hash="a" * 64)
    if options.get("use_rslora"):
        assert expert.metadata.scaling == "rslora" and expert.scale == pytest.approx(12 / 2)
    if options.get("modules_to_save"):
        assert set(expert.full) == {"pooler.dense"} and set(expert.full["pooler.dense"]) == {"weight", "bias"}
    ours = save_expert(expert, tmp_path / "expert.safetensors")
    spec = validate_expert_file(ours)  # the registry's own check, with instruction/backbone/alpha required
    assert spec.metadata.task_instruction == "open the top drawer"
    back = export_peft(load_expert(ours), tmp_path / "exported")

    want = load_file(str(original / "adapter_model.safetensors"))
    got = load_file(str(back / "adapter_model.safetensors"))
    assert want.keys() == got.keys() and all(torch.equal(want[k], got[k]) for k in want)
    inputs = bert_inputs()
    # identical factors, identical unmerged PEFT forward: bit-identical outputs
    assert torch.equal(peft_outputs(minilm_model(), back, inputs), peft_outputs(minilm_model(), original, inputs))


def test_round_trip_gpt2_conv1d_fan_in_fan_out(tmp_path: Path, tiny_gpt2: Callable[..., nn.Module]) -> None:
    from peft import PeftModel

    original = lora_adapter(
        tiny_gpt2(), tmp_path / "orig", targets=["c_attn", "c_proj"], r=4, alpha=8, fan_in_fan_out=True
    )
    assert json.loads((original / "adapter_config.json").read_text())["fan_in_fan_out"] is True
    expert = import_peft(original)
    a, b = expert.lora["h.0.attn.c_attn"]
    assert a.shape == (4, 48) and b.shape == (144, 4)  # Conv1D(nf=144, nx=48): A [r, in], B [out, r]
    back = export_peft(
        load_expert(save_expert(expert, tmp_path / "e.safetensors")), tmp_path / "back", fan_in_fan_out=True
    )
    ids = torch.randint(0, 64, (2, 16), generator=torch.Generator().manual_seed(1))
    outs = []
    for adapter in (original, back):
        model = PeftModel.from_pretrained(tiny_gpt2(), str(adapter)).eval()
        with torch.no_grad():
            outs.append(model(ids).last_hidden_state)
    assert torch.equal(outs[0], outs[1])


def test_in_memory_key_form_is_accepted(tmp_path: Path, minilm_adapter: Callable[..., Path]) -> None:
    """Older exports keep PEFT's in-memory names: ...lora_A.default.weight, ...modules_to_save.default.<param>."""
    saved = minilm_adapter(seed=2, targets=["query"], modules_to_save=["pooler.dense"])
    tensors = load_file(str(saved / "adapter_model.safetensors"))
    renamed = {}
    for k, v in tensors.items():
        if ".lora_" in k:
            k = k.replace(".weight", ".default.weight")
        elif k.startswith("base_model.model.pooler.dense."):
            k = k.replace("pooler.dense.", "pooler.dense.modules_to_save.default.")
        renamed[k] = v
    old = tmp_path / "old"
    old.mkdir()
    (old / "adapter_config.json").write_text((saved / "adapter_config.json").read_text())
    save_file(renamed, str(old / "adapter_model.safetensors"))
    new, legacy = import_peft(saved), import_peft(old)
    assert new.lora.keys() == legacy.lora.keys() and new.full.keys() == legacy.full.keys() == {"pooler.dense"}
    assert all(torch.equal(x, y) for m in new.lora for x, y in zip(new.lora[m], legacy.lora[m], strict=True))
    assert all(torch.equal(new.full["pooler.dense"][p], legacy.full["pooler.dense"][p]) for p in ("weight", "bias"))


# ============================================================================ refused adapters
def _write_adapter(d: Path, config: dict, tensors: dict[str, torch.Tensor] | None) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    base = {"peft_type": "LORA", "r": 2, "lora_alpha": 4, "target_modules": ["q"], "bias": "none"}
    (d / "adapter_config.json").write_text(json.dumps({**base, **config}))
    if tensors is not None:
        save_file(tensors, str(d / "adapter_model.safetensors"))
    return d


def _pair(module: str = "layers.0.q", r: int = 2) -> dict[str, torch.Tensor]:
    return {
        f"base_model.model.{module}.lora_A.weight": torch.randn(r, 8),
        f"base_model.model.{module}.lora_B.weight": torch.randn(8, r),
    }


BAD_ADAPTERS = [
    ("pickle-only", {}, None, NotSafetensorsError, "pickle"),
    ("no-config", None, _pair(), MetadataError, "adapter_config.json"),
    ("rank-pattern", {"rank_pattern": {"q": 8}}, _pair(), MetadataError, "one rank"),
    ("alpha-pattern", {"alpha_pattern": {"q": 64}}, _pair(), MetadataError, "one rank and one alpha"),
    ("dora", {"use_dora": True}, _pair(), MetadataError, "use_dora"),
    ("bias-all", {"bias": "all"}, _pair(), MetadataError, "bias"),
    ("not-lora", {"peft_type": "IA3"}, _pair(), MetadataError, "LORA"),
    ("unpaired", {}, {"base_model.model.layers.0.q.lora_A.weight": torch.randn(2, 8)}, UnpairedLoraError, "lora_B"),
    (
        "stray-tensor",
        {},
        {**_pair(), "base_model.model.head.weight": torch.randn(3, 3)},
        MetadataError,
        "modules_to_save",
    ),
    (
        "embedding",
        {},
        {**_pair(), "base_model.model.emb.lora_embedding_A": torch.randn(2, 8)},
        UnsupportedLayerError,
        "embedding",
    ),
]


@pytest.mark.parametrize(
    ("case", "config", "tensors", "error", "words"), BAD_ADAPTERS, ids=[c[0] for c in BAD_ADAPTERS]
)
def test_unsupported_adapters_are_refused_clearly(
    tmp_path: Path, case: str, config: dict | None, tensors: dict | None, error: type[Exception], words: str
) -> None:
    d = tmp_path / case
    if config is None:
        d.mkdir()
        save_file(tensors or {}, str(d / "adapter_model.safetensors"))
    else:
        _write_adapter(d, config, tensors)
        if tensors is None:
            (d / "adapter_model.bin").write_bytes(b"\x80\x04 a pickle that must never be loaded")
    with pytest.raises(error, match=words):
        import_peft(d)


def test_uniform_rank_pattern_is_accepted(tmp_path: Path) -> None:
    d = _write_adapter(tmp_path / "a", {"rank_pattern": {"q": 2}, "alpha_pattern": {"q": 4}}, _pair())
    assert import_peft(d).scale == 2.0


# ============================================================================ libraries
INDEX_SHAPES = {
    "list": lambda tasks: [{"suite": s, "slug": t, "instruction": i} for (s, t), i in tasks.items()],
    "tasks-key": lambda tasks: {"tasks": [{"suite": s, "task": t, "language": i} for (s, t), i in tasks.items()]},
    "flat-mapping": lambda tasks: {f"{s}/{t}": i for (s, t), i in tasks.items()},
    "nested-mapping": lambda tasks: {s: {t: i for (s2, t), i in tasks.items() if s2 == s} for s, _ in tasks},
}
TASKS = {
    (
        "libero_10",
        "put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket",
    ): "put both the alphabet soup and the tomato sauce in the basket",
    ("libero_goal", "open_the_middle_drawer_of_the_cabinet"): "open the middle drawer of the cabinet",
}
STEPS = {TASKS_KEY: steps for TASKS_KEY, steps in zip(TASKS, ([500, 3000, 1000], [200]), strict=True)}


def make_library(root: Path, shape: str) -> dict[tuple[str, str], torch.Tensor]:
    """A library of tiny adapters; returns the lora_A of the checkpoint that must win per task."""
    winners = {}
    for n, (key, steps) in enumerate(STEPS.items()):
        for step in steps:
            tensors = _pair("layers.0.q")
            tensors[next(iter(tensors))].fill_(step + n)  # tells checkpoints apart
            _write_adapter(root / key[0] / key[1] / f"lora-coral-step{step}", {}, tensors)
            if step == max(steps):
                winners[key] = tensors["base_model.model.layers.0.q.lora_A.weight"]
    (root / "task_index.json").write_text(json.dumps(INDEX_SHAPES[shape](TASKS)))
    return winners


@pytest.mark.parametrize("shape", sorted(INDEX_SHAPES))
def test_library_import_takes_the_highest_step_per_task(tmp_path: Path, shape: str) -> None:
    winners = make_library(tmp_path / "lib", shape)
    tasks = find_library(tmp_path / "lib")
    assert [(t.suite, t.slug, t.step) for t in tasks] == [(*k, max(s)) for k, s in sorted(STEPS.items())]
    done = import_library(tmp_path / "lib", tmp_path / "out", backbone_hash="b" * 64)
    for task, path in done:
        spec = validate_expert_file(path)
        assert spec.metadata.task_instruction == TASKS[(task.suite, task.slug)]
        assert spec.metadata.name == f"{task.suite}.{task.slug}" and f"step{task.step}" in spec.metadata.tags
        assert torch.equal(load_expert(path).lora["layers.0.q"][0], winners[(task.suite, task.slug)])


def test_library_task_without_instruction_is_an_error(tmp_path: Path) -> None:
    make_library(tmp_path / "lib", "list")
    (tmp_path / "lib" / "task_index.json").write_text(json.dumps(INDEX_SHAPES["list"](dict(list(TASKS.items())[:1]))))
    with pytest.raises(MetadataError, match="libero_goal/open_the_middle_drawer"):
        find_library(tmp_path / "lib")
    assert not (tmp_path / "out").exists()


# ============================================================================ `coral import`
def coral(*argv: str) -> int:
    """The `coral` CLI in-process when the registry's CLI exists, else this module's own parser."""
    try:
        from registry.cli import main
    except ImportError:
        from manager.tools import main
    return int(main(list(argv)))


def test_coral_import_one_adapter(
    tmp_path: Path, tiny_gpt2: Callable[..., nn.Module], capsys: pytest.CaptureFixture[str]
) -> None:
    model = tiny_gpt2()
    save_file(model.state_dict(), str(tmp_path / "model.safetensors"))
    adapter = lora_adapter(model, tmp_path / "adapter", targets=["c_attn"], r=4, alpha=8)
    out = tmp_path / "expert.safetensors"
    assert (
        coral(
            "import",
            str(adapter),
            "--out",
            str(out),
            "--instruction",
            "stack the blocks",
            "--backbone",
            str(tmp_path / "model.safetensors"),
            "--tag",
            "demo",
        )
        == 0
    )
    meta = validate_expert_file(out).metadata
    assert (meta.task_instruction, meta.backbone_hash, meta.alpha, meta.tags) == (
        "stack the blocks",
        backbone_hash(model),
        8.0,
        ("demo",),
    )
    assert str(out) in capsys.readouterr().out


def _registry_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("registry.cli") is not None and importlib.util.find_spec("fastapi") is not None


@pytest.mark.skipif(not _registry_available(), reason="the registry (registry.cli serve) is not in this checkout")
def test_coral_import_push_a_library_to_a_live_registry(
    tmp_path: Path, live_registry: object, admin_headers: dict[str, str], write_token: str
) -> None:
    reg = live_registry
    digest = backbone_hash({"w": torch.full((4,), float(uuid.uuid4().int % 1000))})  # a backbone of its own
    r = httpx.post(
        f"{reg.api}/backbones",
        json={"hash": digest, "name": f"import-test-{digest[:8]}"},  # type: ignore[attr-defined]
        headers=admin_headers,
        timeout=30,
    )
    assert r.status_code in (200, 201), r.text
    make_library(tmp_path / "lib", "list")
    api, url = reg.api, reg.url  # type: ignore[attr-defined]

    def push(out: str) -> int:
        lib = str(tmp_path / "lib")
        args = ["--out", str(tmp_path / out), "--backbone", digest, "--push", "--registry", url, "--token", write_token]
        return coral("import", lib, *args)

    def listed() -> dict[str, Any]:
        auth = {"Authorization": f"Bearer {write_token}"}
        return httpx.get(f"{api}/experts", params={"backbone_hash": digest}, headers=auth, timeout=30).json()

    assert push("out") == 0
    first = listed()
    assert sorted(e["task_instruction"] for e in first["data"]) == sorted(TASKS.values())
    assert {e["name"] for e in first["data"]} == {f"{s}.{t}" for s, t in TASKS}
    # pushing the same bytes again is idempotent
    assert push("out2") == 0
    assert listed()["count"] == len(TASKS)


@pytest.mark.skipif(not _registry_available(), reason="the registry (registry.cli serve) is not in this checkout")
def test_coral_import_push_without_token_is_refused(
    tmp_path: Path, live_registry: object, capsys: pytest.CaptureFixture[str]
) -> None:
    make_library(tmp_path / "lib", "list")
    rc = coral(
        "import",
        str(tmp_path / "lib"),
        "--out",
        str(tmp_path / "out"),
        "--backbone",
        "c" * 64,
        "--push",
        "--registry",
        live_registry.url,
        "--token",
        "not-a-token",
    )  # type: ignore[attr-defined]
    assert rc == 1
    assert "401" in capsys.readouterr().err
