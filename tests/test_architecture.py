"""Rules of the architecture that no single feature test would notice breaking."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("registry", "manager", "sim_eval")


def _imported_after(code: str) -> set[str]:
    out = subprocess.run(
        [sys.executable, "-c", f"import sys, json\n{code}\nprint(json.dumps(sorted(sys.modules)))"],
        capture_output=True,
        text=True,
        cwd=REPO,
        check=True,
    ).stdout
    return {m.split(".")[0] for m in json.loads(out.strip().splitlines()[-1])}


@pytest.mark.parametrize(
    ("code", "forbidden"),
    [
        # The registry validates uploads with this module and must not need torch for it.
        (
            "import manager.format, manager.errors, manager.text, manager.constants",
            {"torch", "fastapi", "sqlalchemy", "httpx"},
        ),
        # Robots install little: the public package imports lazily.
        ("import manager", {"torch", "fastapi", "sqlalchemy", "sentence_transformers", "httpx"}),
    ],
)
def test_manager_import_weight(code: str, forbidden: set[str]) -> None:
    assert not (_imported_after(code) & forbidden)


def test_manager_never_imports_server_packages() -> None:
    offenders = []
    for path in (REPO / "manager").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else [node.module or ""]
                if isinstance(node, ast.ImportFrom)
                else []
            )
            offenders += [
                f"{path.relative_to(REPO)}: {n}"
                for n in names
                if n.split(".")[0] in {"fastapi", "sqlalchemy", "registry", "alembic", "starlette"}
            ]
    assert not offenders


def _python_files() -> list[Path]:
    return [p for pkg in (*PACKAGES, "tests", "benchmarks") for p in (REPO / pkg).rglob("*.py")]


def test_no_pickle_loading_anywhere() -> None:
    """Expert and model files are never unpickled: `torch.load` only with weights_only=True, no pickle."""
    offenders = []
    for path in _python_files():
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
                target = ast.unparse(node.func)
                if target == "torch.load":
                    ok = any(
                        k.arg == "weights_only" and isinstance(k.value, ast.Constant) and k.value.value is True
                        for k in node.keywords
                    )
                    if not ok:
                        offenders.append(f"{path.relative_to(REPO)}:{node.lineno} torch.load without weights_only=True")
                if target in {"pickle.load", "pickle.loads", "numpy.load", "np.load"}:
                    allow = any(
                        k.arg == "allow_pickle" and isinstance(k.value, ast.Constant) and k.value.value is True
                        for k in node.keywords
                    )
                    if target.startswith("pickle") or allow:
                        offenders.append(f"{path.relative_to(REPO)}:{node.lineno} {target}")
    assert not offenders, offenders


def test_format_module_owns_tensor_suffixes() -> None:
    """Only manager/format.py spells the LoRA tensor suffixes; everyone else imports them."""
    offenders = []
    for pkg in PACKAGES:
        for path in (REPO / pkg).rglob("*.py"):
            if path == REPO / "manager" / "format.py":
                continue
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Constant) and node.value in {".lora_A", ".lora_B"}:
                    offenders.append(f"{path.relative_to(REPO)}:{node.lineno}")
    assert not offenders, offenders


def test_nothing_reads_outside_the_repository() -> None:
    """A user's clone has nothing beside it: no code, script or build file may reach the team's folder next to it."""
    import re

    # Path arithmetic that climbs out of the repository to the team's material beside it.
    folder = "sha" + "red"  # spelled apart so this file does not match its own rule
    pattern = re.compile(rf"""\.\./{folder}|parent\s*/\s*["']{folder}["']|["']{folder}["']\s*/""")
    tracked = subprocess.run(["git", "ls-files"], capture_output=True, text=True, cwd=REPO, check=True).stdout.split()
    offenders = []
    for name in tracked:
        if name.endswith(".md"):
            continue
        path = REPO / name
        try:
            text = path.read_text(encoding="utf-8")
        except (UnicodeDecodeError, OSError):
            continue
        offenders += [f"{name}:{i}" for i, line in enumerate(text.splitlines(), 1) if pattern.search(line)]
    assert not offenders, f"these lines read the folder beside the repository, which a fresh clone lacks: {offenders}"
    # The project's own copy is what they read instead.
    from sim_eval.libero import task_list

    assert len(task_list()) == 40


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import in a file, at any depth (lazy imports count too)."""
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            found += [(node.lineno, node.module)] + [(node.lineno, f"{node.module}.{a.name}") for a in node.names]
    return found


def test_sim_eval_never_imports_the_registry() -> None:
    """Evaluation farms talk to the registry over HTTP (manager.client), never through its internals."""
    offenders = [
        f"{p.relative_to(REPO)}:{line} {mod}"
        for p in (REPO / "sim_eval").rglob("*.py")
        for line, mod in _imports(p)
        if mod.split(".")[0] == "registry"
    ]
    assert not offenders, offenders


#: Modules of the HTTP stack that are not its public interface; only the adapter may use them.
_PRIVATE_HTTP = ("uvicorn.protocols", "uvicorn.lifespan", "uvicorn.loops", "uvicorn.middleware", "h11", "httptools")
_ADAPTER = REPO / "registry" / "api" / "uvicorn_adapter.py"


def test_http_stack_internals_only_in_the_adapter() -> None:
    """uvicorn's protocols, h11 and httptools are reached through registry/api/uvicorn_adapter.py alone."""
    offenders = []
    for path in _python_files():
        if path in (_ADAPTER, Path(__file__).resolve()):
            continue
        for line, mod in _imports(path):
            if any(mod == p or mod.startswith(p + ".") for p in _PRIVATE_HTTP):
                offenders.append(f"{path.relative_to(REPO)}:{line} imports {mod}")
        for node in ast.walk(ast.parse(path.read_text())):
            # A module path written as a string (a lookup table keyed on it) is the same dependency.
            if (
                isinstance(node, ast.Constant)
                and isinstance(node.value, str)
                and node.value.startswith("uvicorn.protocols")
            ):
                offenders.append(f"{path.relative_to(REPO)}:{node.lineno} names {node.value}")
    assert not offenders, offenders


def test_adapter_libraries_are_bounded_above() -> None:
    """What the adapter relies on can change in any release: pyproject allows only the tested ones."""
    import re

    text = (REPO / "pyproject.toml").read_text()
    for name in ("uvicorn", "h11", "httptools"):
        spec = re.search(rf'"{name}(\[[a-z]+\])?([^"]*)"', text)
        assert spec and "<" in spec.group(2), f"{name} needs an upper bound in pyproject.toml"


def _module_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports, at any depth of the file (lazy imports count too)."""

    def name_of(path: Path) -> str:
        parts = list(path.relative_to(REPO).with_suffix("").parts)
        return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)

    modules = {name_of(p): p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py")}

    def resolve(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {}
    for me, path in modules.items():
        package = me if path.name == "__init__.py" else me.rpartition(".")[0]
        targets: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets |= {t for a in node.names if (t := resolve(a.name))}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(up + ([node.module] if node.module else []))
                targets |= {t for a in node.names if (t := resolve(f"{base}.{a.name}") or resolve(base))}
        graph[me] = targets - {me}
    return graph


def test_no_import_cycles() -> None:
    """Data flows one way between modules: no two import each other, directly or around a loop."""
    graph = _module_graph()
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not cycles, f"import cycles: {cycles}"


def _layout_rows() -> dict[str, str]:
    """The README's Layout table: room (its first cell) -> the rest of its row."""
    text = (REPO / "README.md").read_text()
    section = text.split("\n## Layout\n", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 2 and cells[0].startswith("`") and cells[0].endswith("/`"):
            rows[cells[0].strip("`")] = " ".join(cells[1:])
    return rows


def test_readme_layout_matches_the_tree() -> None:
    """One row per room (every package folder), and each row names every module its room holds."""
    rows = _layout_rows()
    rooms = {str(p.parent.relative_to(REPO)) + "/" for pkg in PACKAGES for p in (REPO / pkg).rglob("__init__.py")}
    assert rooms <= set(rows), f"rooms missing from the README's Layout table: {sorted(rooms - set(rows))}"
    stale = [r for r in rows if not (REPO / r).is_dir()]
    assert not stale, f"the Layout table names folders that do not exist: {stale}"
    missing = []
    for room in sorted(rooms):
        for module in sorted((REPO / room).glob("*.py")):
            if module.name != "__init__.py" and f"`{module.name}`" not in rows[room]:
                missing.append(f"{room}{module.name}")
    assert not missing, f"modules the Layout table does not name in their room's row: {missing}"
