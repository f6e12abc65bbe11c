"""`coral import` of a library laid out exactly as the reference CORAL training code writes it.

The reference project keeps the adapters (its ``--lora-dir``) apart from the task index::

    datasets/coral_metas/task_index.json                  [{"suite", "slug", "meta_path", "task"}, ...]
    datasets/coral_metas/<suite>_<slug>.json              one meta file per task ({"datalist": [{"task": ...}], ...})
    lora_adapters/coral_libero_r16/<suite>/<slug>/lora-<suite>_<slug>-step<N>/   PEFT save_pretrained output
    lora_adapters/coral_libero_r16/<suite>/<slug>/train.log, coral_train.log, CORAL-<name>/ (tensorboard)

Its slugs are ``re.sub("[^a-z0-9]+", "_", task.lower()).strip("_")`` cut at 80 characters.
The adapters here are real PEFT saves of a small torch model with the reference's target
modules and ``modules_to_save``; two checkpoints per task, and the higher step must win.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from torch import nn

from manager.errors import MetadataError, NotSafetensorsError
from manager.format import validate_expert_file
from manager.library import find_library, import_library
from manager.loading import load_expert

REPO = Path(__file__).resolve().parents[2]
BACKBONE = "d" * 64
STEPS = (25, 50)
# LIBERO instructions: the first two give slugs over 80 characters, which the reference cuts.
TASKS = [
    ("libero_spatial", "pick up the black bowl between the plate and the ramekin and place it on the plate"),
    ("libero_10", "put the white mug on the left plate and put the yellow and white mug on the right plate"),
    ("libero_goal", "put the bowl on the plate"),
]
TARGETS = ["q_proj", "k_proj", "v_proj", "o_proj", "qkv", "proj"]  # the reference's default LoRA targets
SAVED = ["transformer.action_encoder", "transformer.action_decoder"]  # and its default modules_to_save


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def reference_slug(task: str) -> str:
    """The reference training script's slug of a task description."""
    slug = re.sub(r"[^a-z0-9]+", "_", task.lower()).strip("_")
    return slug[:80] if len(slug) > 80 else slug


class _Attention(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.q_proj, self.k_proj, self.v_proj, self.o_proj = (nn.Linear(16, 16) for _ in range(4))


class _Block(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.qkv = nn.Linear(16, 48)
        self.proj = nn.Linear(16, 16)


class _ActionTransformer(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.action_encoder = nn.Linear(7, 16)
        self.blocks = nn.ModuleList([_Block(), _Block()])
        self.action_decoder = nn.Linear(16, 7)


class TinyVLA(nn.Module):
    """The module names of the reference's SmolVLM-VLA at a few thousand parameters."""

    def __init__(self) -> None:
        super().__init__()
        self.vlm = nn.ModuleList([_Attention(), _Attention()])
        self.transformer = _ActionTransformer()


def save_checkpoint(base: nn.Module, save_dir: Path, *, lora_name: str, step: int, seed: int) -> None:
    """A checkpoint as the reference's training loop saves it (PEFT save_pretrained + training_config.json)."""
    import copy

    from peft import LoraConfig, get_peft_model

    cfg = LoraConfig(r=4, lora_alpha=8, lora_dropout=0.0, bias="none", target_modules=TARGETS, modules_to_save=SAVED)
    model = get_peft_model(copy.deepcopy(base), cfg)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():  # a trained-looking adapter: non-zero B, moved action encoder/decoder
        for name, p in model.named_parameters():
            if ".lora_A." in name or ".lora_B." in name or "modules_to_save" in name:
                p.add_(torch.randn(p.shape, generator=gen) * 0.05)
    model.save_pretrained(str(save_dir), save_embedding_layers=False, create_model_card=False)
    (save_dir / "training_config.json").write_text(
        json.dumps(
            {
                "lora_name": lora_name,
                "global_step": step,
                "base_model": "tiny",
                "action_mode": "libero_joint",
                "framework": "coral",
            },
            indent=2,
        )
    )


@dataclass
class Project:
    """A reference project folder: the adapter root, the separate index and its meta files."""

    root: Path  # lora_adapters/coral_libero_r16, the reference's --lora-dir
    index: Path  # datasets/coral_metas/task_index.json
    entries: list[dict[str, str]]
    checkpoints: dict[tuple[str, str], dict[int, Path]]

    def write_index(self, entries: object, path: Path | None = None) -> Path:
        target = path or self.index
        target.write_text(json.dumps(entries, indent=2))
        return target

    def meta_file(self, suite: str, slug: str) -> Path:
        return self.index.parent / f"{suite}_{slug}.json"


@pytest.fixture
def project(tmp_path: Path) -> Project:
    base = TinyVLA().eval()
    proj = tmp_path / "CORAL"
    metas_dir = "./datasets/coral_metas"  # the reference script's default CORAL_METAS_DIR, relative to its cwd
    (proj / metas_dir).mkdir(parents=True)
    root = proj / "lora_adapters" / "coral_libero_r16"
    entries = []
    checkpoints: dict[tuple[str, str], dict[int, Path]] = {}
    for n, (suite, task) in enumerate(TASKS):
        slug = reference_slug(task)
        item = {"subset": suite, "task": task, "path": f"./datasets/libero/{suite}/{slug}_demo.hdf5", "num_demos": 50}
        meta = {
            "dataset_name": "libero_hdf5",
            "data_dir": "./datasets/metas",
            "datalist": [item],
            "num_files": 1,
            "num_episodes": 50,
            "subsets": [suite],
            "observation_key": ["obs/agentview_rgb", "obs/eye_in_hand_rgb"],
            "action_key": "actions",
            "state_dim": 8,
            "action_dim": 7,
            "fps": 10,
        }
        meta_path = os.path.join(metas_dir, f"{suite}_{slug}.json")
        (proj / meta_path).write_text(json.dumps(meta, indent=2))
        entries.append({"suite": suite, "slug": slug, "meta_path": meta_path, "task": task})
        lora_name = f"{suite}_{slug}"
        task_dir = root / suite / slug
        for step in STEPS:
            ckpt = task_dir / f"lora-{lora_name}-step{step}"
            save_checkpoint(base, ckpt, lora_name=lora_name, step=step, seed=100 * n + step)
            checkpoints.setdefault((suite, slug), {})[step] = ckpt
        (task_dir / "train.log").write_text("[50/50] loss=0.1\n")
        (task_dir / "coral_train.log").write_text("training complete\n")
        (task_dir / f"CORAL-{lora_name}").mkdir()  # accelerate's tensorboard folder
        (task_dir / f"CORAL-{lora_name}" / "events.out.tfevents.0").write_bytes(b"\x00")
    p = Project(root=root, index=proj / metas_dir / "task_index.json", entries=entries, checkpoints=checkpoints)
    p.write_index(entries)
    return p


def assert_imported(out: Path, project: Project, instructions: dict[tuple[str, str], str]) -> None:
    """Each task's step-50 checkpoint, tensor for tensor, with its instruction; nothing else in ``out``."""
    want_files = {out / s / f"{t}.safetensors" for s, t in project.checkpoints}
    assert set(out.rglob("*.safetensors")) == want_files
    for (suite, slug), ckpts in project.checkpoints.items():
        path = out / suite / f"{slug}.safetensors"
        meta = validate_expert_file(path).metadata  # the registry's own check
        assert meta.task_instruction == instructions[(suite, slug)]
        assert meta.name == f"{suite}.{slug}" and meta.backbone_hash == BACKBONE
        assert f"step{max(STEPS)}" in meta.tags and suite in meta.tags
        expert = load_expert(path)
        best, older = (load_file(str(ckpts[s] / "adapter_model.safetensors")) for s in (max(STEPS), min(STEPS)))
        for module, (a, b) in expert.lora.items():
            assert torch.equal(a, best[f"base_model.model.{module}.lora_A.weight"])
            assert torch.equal(b, best[f"base_model.model.{module}.lora_B.weight"])
            assert not torch.equal(b, older[f"base_model.model.{module}.lora_B.weight"])
        assert set(expert.full) == set(SAVED)
        for module, params in expert.full.items():
            assert all(torch.equal(t, best[f"base_model.model.{module}.{p}"]) for p, t in params.items())


def full_instructions() -> dict[tuple[str, str], str]:
    return {(s, reference_slug(t)): t for s, t in TASKS}


def slug_instructions() -> dict[tuple[str, str], str]:
    return {(s, reference_slug(t)): reference_slug(t).replace("_", " ").strip() for s, t in TASKS}


def coral(*argv: str) -> int:
    """The `coral` CLI in-process: the registry's when it is there, else manager.tools' own parser."""
    try:
        from registry.cli import main
    except ImportError:
        from manager.tools import main
    return int(main(list(argv)))


def coral_command() -> list[str]:
    import importlib.util

    module = "registry.cli" if importlib.util.find_spec("registry.cli") is not None else "manager.tools"
    return [sys.executable, "-m", module]


def _no_index_warnings(caught: list[warnings.WarningMessage]) -> list[str]:
    return [str(w.message) for w in caught if "task index" in str(w.message)]


# ============================================================================ with the index
def test_library_function_reads_the_separate_reference_index(tmp_path: Path, project: Project) -> None:
    assert all(len(e["slug"]) == 80 for e in project.entries[:2])  # the case the index exists for
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        tasks = find_library(project.root, task_index=project.index)
        done = import_library(project.root, tmp_path / "out", backbone_hash=BACKBONE, task_index=project.index)
    assert not _no_index_warnings(caught)
    assert [(t.suite, t.slug, t.step, t.instruction_from) for t in tasks] == [
        (s, t, max(STEPS), "index") for s, t in sorted(project.checkpoints)
    ]
    assert [t.checkpoint for t in tasks] == [f"lora-{s}_{t}-step{max(STEPS)}" for s, t in sorted(project.checkpoints)]
    assert len(done) == len(TASKS)
    assert_imported(tmp_path / "out", project, full_instructions())


def test_coral_import_task_index_subprocess(tmp_path: Path, project: Project) -> None:
    """The real `coral` command, run where neither the index nor the meta paths resolve by accident."""
    out = tmp_path / "experts"
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "HF_HUB_OFFLINE": "1",
        "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])),
    }
    work = tmp_path / "elsewhere"
    work.mkdir()
    res = subprocess.run(
        [
            *coral_command(),
            "import",
            str(project.root),
            "--task-index",
            str(project.index),
            "--out",
            str(out),
            "--backbone",
            BACKBONE,
        ],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert res.returncode == 0, res.stderr
    assert_imported(out, project, full_instructions())
    for s, t in project.checkpoints:
        assert f"{s}.{t}: lora-{s}_{t}-step{max(STEPS)} -> {out / s / t}.safetensors" in res.stdout
    assert "warning" not in res.stderr


def test_reference_index_inside_the_adapter_root(tmp_path: Path, project: Project) -> None:
    """{"suite", "slug", "meta_path", "task"} entries in <root>/task_index.json, found without --task-index."""
    shutil.copy(project.index, project.root / "task_index.json")
    assert coral("import", str(project.root), "--out", str(tmp_path / "out"), "--backbone", BACKBONE) == 0
    assert_imported(tmp_path / "out", project, full_instructions())


@pytest.mark.parametrize("shape", ["datalist-task", "prompt", "language_instruction", "absolute-meta-path"])
def test_entry_without_task_reads_its_meta_file(
    tmp_path: Path, project: Project, shape: str, capsys: pytest.CaptureFixture[str]
) -> None:
    entries = [{k: v for k, v in e.items() if k != "task"} for e in project.entries]
    for entry in entries:
        meta_file = project.meta_file(entry["suite"], entry["slug"])
        meta = json.loads(meta_file.read_text())
        task = meta["datalist"][0]["task"]
        if shape in ("prompt", "language_instruction"):
            meta["datalist"][0].pop("task")
            meta[shape] = task
        if shape == "absolute-meta-path":
            meta_file = meta_file.rename(tmp_path / f"moved_{meta_file.name}")
            entry["meta_path"] = str(meta_file)
        meta_file.write_text(json.dumps(meta))
    index = project.write_index({"tasks": entries})
    assert (
        coral(
            "import",
            str(project.root),
            "--task-index",
            str(index),
            "--out",
            str(tmp_path / "out"),
            "--backbone",
            BACKBONE,
        )
        == 0
    )
    assert_imported(tmp_path / "out", project, full_instructions())
    assert capsys.readouterr().out.count("(instruction from its meta file)") == len(TASKS)
    assert {t.instruction_from for t in find_library(project.root, task_index=index)} == {"meta"}


# ============================================================================ without an index
def test_no_index_takes_the_slugs_and_warns_of_cut_ones(
    tmp_path: Path, project: Project, capsys: pytest.CaptureFixture[str]
) -> None:
    assert coral("import", str(project.root), "--out", str(tmp_path / "out"), "--backbone", BACKBONE) == 0
    assert_imported(tmp_path / "out", project, slug_instructions())
    assert slug_instructions()[("libero_goal", "put_the_bowl_on_the_plate")] == "put the bowl on the plate"
    captured = capsys.readouterr()
    warning = next(line for line in captured.err.splitlines() if line.startswith("coral: warning:"))
    assert "--task-index" in warning and "80 characters" in warning
    cut = [f"{s}/{reference_slug(t)}" for s, t in TASKS[:2]]
    assert all(name in warning for name in cut) and "libero_goal/" not in warning
    assert captured.out.count("(instruction from the folder name)") == len(TASKS)

    with pytest.warns(UserWarning, match="--task-index") as record:
        tasks = find_library(project.root)
    assert len(_no_index_warnings(list(record))) == 1
    assert [t.maybe_truncated for t in tasks] == [True, False, True]  # libero_10, libero_goal, libero_spatial


def test_no_index_short_slugs_give_no_warning(
    tmp_path: Path, project: Project, capsys: pytest.CaptureFixture[str]
) -> None:
    for suite, _ in TASKS[:2]:
        shutil.rmtree(project.root / suite)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        tasks = find_library(project.root)
    assert not _no_index_warnings(caught)
    assert [(t.slug, t.instruction) for t in tasks] == [("put_the_bowl_on_the_plate", "put the bowl on the plate")]
    assert coral("import", str(project.root), "--out", str(tmp_path / "out"), "--backbone", BACKBONE) == 0
    err = capsys.readouterr().err
    assert "coral: warning" not in err and "--task-index" in err  # the note that the folder names were used


# ============================================================================ refused imports
def _drop(entry: dict, *keys: str) -> dict:
    return {k: v for k, v in entry.items() if k not in keys}


IX = "task_index.json"
BAD_INDEXES: dict[str, tuple[Callable[[Project], object], list[str], str]] = {
    "no-suite": (
        lambda p: [p.entries[0], _drop(p.entries[1], "suite"), p.entries[2]],
        ["entry 1 needs a non-empty string 'suite' (it is missing)"],
        f"{IX}[1].suite",
    ),
    "slug-not-a-string": (
        lambda p: [p.entries[0], {**p.entries[1], "slug": 7}, p.entries[2]],
        ["entry 1 needs a non-empty string 'slug' (it is 7)"],
        f"{IX}[1].slug",
    ),
    "empty-task": (
        lambda p: [p.entries[0], {**p.entries[1], "task": "  "}, p.entries[2]],
        ["entry 1 (libero_10/put_the_white_mug", "'task' must be a non-empty string"],
        f"{IX}[1].task",
    ),
    "no-instruction-no-meta": (
        lambda p: [p.entries[0], _drop(p.entries[1], "task", "meta_path"), p.entries[2]],
        ["entry 1 (libero_10/", "has no instruction", "'task'"],
        f"{IX}[1].task",
    ),
    "meta-path-missing": (
        lambda p: [p.entries[0], {**_drop(p.entries[1], "task"), "meta_path": "./gone/missing.json"}, p.entries[2]],
        ["entry 1 (libero_10/", "meta_path './gone/missing.json' is no readable file", "missing.json"],
        "meta_path",
    ),
    "not-an-object": (lambda p: ["libero_spatial/x", *p.entries], ["entry 0 is not an object"], f"{IX}[0]"),
    "conflicting-duplicate": (
        lambda p: [*p.entries, {**p.entries[1], "task": "put the mug somewhere else"}],
        ["entries 1 and 3 both name libero_10/", "different instructions"],
        f"{IX}[3].slug",
    ),
    "task-not-in-index": (
        lambda p: [p.entries[0], p.entries[2]],
        ["gives no instruction for ['libero_10/put_the_white_mug"],
        IX,
    ),
    "not-json": (lambda p: "[{not json", ["is not JSON"], IX),
}


@pytest.mark.parametrize("case", sorted(BAD_INDEXES))
def test_bad_index_entries_are_refused_and_nothing_is_written(
    tmp_path: Path, project: Project, case: str, capsys: pytest.CaptureFixture[str]
) -> None:
    make, words, field = BAD_INDEXES[case]
    bad = make(project)
    if isinstance(bad, str):
        project.index.write_text(bad)
    else:
        project.write_index(bad)
    out = tmp_path / "out"
    assert (
        coral(
            "import", str(project.root), "--task-index", str(project.index), "--out", str(out), "--backbone", BACKBONE
        )
        == 1
    )
    err = capsys.readouterr().err
    assert all(w in err for w in words), err
    assert str(project.index) in err and "How to fix:" in err
    assert not out.exists()
    with pytest.raises(MetadataError) as info:
        import_library(project.root, out, backbone_hash=BACKBONE, task_index=project.index)
    assert info.value.field == field and info.value.fix
    assert not out.exists()


@pytest.mark.parametrize("case", ["not-json", "no-instruction"])
def test_bad_meta_file_is_refused(tmp_path: Path, project: Project, case: str) -> None:
    entries = [project.entries[0], _drop(project.entries[1], "task"), project.entries[2]]
    meta_file = project.meta_file(entries[1]["suite"], entries[1]["slug"])
    if case == "not-json":
        meta_file.write_text("{")
    else:
        meta = json.loads(meta_file.read_text())
        meta["datalist"][0].pop("task")
        meta_file.write_text(json.dumps(meta))
    project.write_index(entries)
    words = "is not JSON" if case == "not-json" else "names no instruction"
    with pytest.raises(MetadataError, match=rf"entry 1 \(libero_10/.*{words}") as info:
        import_library(project.root, tmp_path / "out", backbone_hash=BACKBONE, task_index=project.index)
    assert str(meta_file) in str(info.value) and info.value.field == "meta_path"
    assert not (tmp_path / "out").exists()


def test_one_bad_checkpoint_writes_nothing(
    tmp_path: Path, project: Project, capsys: pytest.CaptureFixture[str]
) -> None:
    """The last task (in import order) holds a pickle; the tasks before it are not written either."""
    last = project.checkpoints[max(project.checkpoints)][max(STEPS)]
    (last / "adapter_model.safetensors").rename(last / "adapter_model.bin")
    out = tmp_path / "out"
    assert (
        coral(
            "import", str(project.root), "--task-index", str(project.index), "--out", str(out), "--backbone", BACKBONE
        )
        == 1
    )
    assert "pickle" in capsys.readouterr().err and not out.exists()
    with pytest.raises(NotSafetensorsError):
        import_library(project.root, out, backbone_hash=BACKBONE, task_index=project.index)
    assert not out.exists()


def test_task_index_errors_of_the_cli(tmp_path: Path, project: Project, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nowhere" / "task_index.json"
    assert coral("import", str(project.root), "--task-index", str(missing), "--out", str(tmp_path / "out")) == 1
    assert f"task index {missing} is not a file" in capsys.readouterr().err
    one = project.checkpoints[("libero_goal", "put_the_bowl_on_the_plate")][max(STEPS)]
    assert (
        coral("import", str(one), "--task-index", str(project.index), "--out", str(tmp_path / "one.safetensors")) == 1
    )
    assert "not a library root" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert coral("import", str(empty), "--task-index", str(project.index), "--out", str(tmp_path / "out")) == 1
    assert "holds no <suite>/<task_slug>/lora-<name>-step<N>/ adapter folders" in capsys.readouterr().err
    assert not (tmp_path / "out").exists() and not (tmp_path / "one.safetensors").exists()
