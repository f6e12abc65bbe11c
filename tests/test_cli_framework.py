"""The three CLIs (``coral``, ``coral-pull``, ``coral-eval``) on one framework: help with examples, plugins by
entry point."""

from __future__ import annotations

import os
import re
import subprocess
from collections.abc import Callable, Sequence
from importlib.metadata import entry_points
from pathlib import Path

import click
import pytest

from manager.cli_support import iter_commands, spread_values
from tests.support.server import CORAL, REPO, base_env


def _clis() -> list[tuple[str, click.Group, Callable[[Sequence[str]], int]]]:
    import manager.cli
    import registry.cli
    import sim_eval.cli

    return [
        ("coral", registry.cli.build_cli(), registry.cli.main),
        ("coral-pull", manager.cli.cli, manager.cli.main),
        ("coral-eval", sim_eval.cli.cli, sim_eval.cli.main),
    ]


def _example_lines(help_text: str) -> list[str]:
    _, found, tail = help_text.partition("Examples:")
    return [line.strip() for line in tail.splitlines() if line.strip()] if found else []


@pytest.mark.parametrize("prog", ["coral", "coral-pull", "coral-eval"])
def test_every_command_shows_an_example_of_itself_in_its_help(prog: str, capsys: pytest.CaptureFixture[str]) -> None:
    _, group, main = next(c for c in _clis() if c[0] == prog)
    seen = []
    for path, command in iter_commands(group):
        full = " ".join([prog, *path])
        assert main([*path, "--help"]) == 0, full
        out = capsys.readouterr().out
        assert out.startswith(f"Usage: {full} "), out
        assert command.get_short_help_str(), f"{full} has no help text"
        # An example runs this very command: its name, then an option, an argument or the end of the line.
        itself = re.compile(rf"(^|[\s(]){re.escape(full)}(\s|$)")
        examples = _example_lines(out)
        assert any(itself.search(line) for line in examples), f"{full} --help has no example of itself:\n{out}"
        seen.append(full)
    # The walk reached the nested commands and the plugins, not just the groups.
    expected = {
        "coral": {"coral token create", "coral db upgrade", "coral import", "coral demo", "coral fsck"},
        "coral-pull": {"coral-pull expert", "coral-pull unpin"},
        "coral-eval": {"coral-eval run", "coral-eval serve-policy"},
    }[prog]
    assert expected <= set(seen), seen


def test_a_bare_group_prints_its_help_on_stdout_and_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    for prog, _, main in _clis():
        assert main([]) == 2, prog
        out, err = capsys.readouterr()
        assert out.startswith(f"Usage: {prog} ") and "Commands:" in out and not err, (prog, out, err)
    import registry.cli

    assert registry.cli.main(["token"]) == 2
    assert "create" in capsys.readouterr().out


def test_usage_errors_exit_2_with_the_cli_s_own_message(capsys: pytest.CaptureFixture[str]) -> None:
    import manager.cli
    import registry.cli
    import sim_eval.cli

    assert registry.cli.main(["push"]) == 2
    assert "Missing argument 'FILE'" in capsys.readouterr().err
    assert registry.cli.main(["token", "create", "--name", "x", "--scope", "root"]) == 2
    assert "'root' is not one of" in capsys.readouterr().err
    # coral-pull's documented error format: the first stderr line is `coral-pull: [<code>] <message>`.
    assert manager.cli.main(["expert"]) == 2
    assert capsys.readouterr().err.splitlines()[0] == "coral-pull: [usage_error] Missing argument 'QUERY'."
    assert manager.cli.main(["sync", "--backbone", "x", "--limit-rate", "fast"]) == 2
    assert capsys.readouterr().err.startswith("coral-pull: [usage_error] Invalid value for '--limit-rate'")
    assert sim_eval.cli.main(["run", "--all", "--expert", "3"]) == 2
    assert "--all and --expert exclude each other" in capsys.readouterr().err


def test_multi_value_options_take_every_value_up_to_the_next_option() -> None:
    names = {"--tasks"}
    assert spread_values(["--tasks", "a", "b", "--episodes", "2", "--tasks", "c"], names) == [
        "--tasks",
        "a",
        "--tasks",
        "b",
        "--episodes",
        "2",
        "--tasks",
        "c",
    ]
    assert spread_values(["--tasks=a", "b"], names) == ["--tasks=a", "b"]  # one value with '='; b stays positional
    assert spread_values(["--tasks", "a", "--", "--tasks", "b"], names) == ["--tasks", "a", "--", "--tasks", "b"]
    assert spread_values(["--other", "a", "b"], names) == ["--other", "a", "b"]
    # and click receives them as one tuple, in order, however they were written
    import sim_eval.cli

    ctx = sim_eval.cli.evaluate_command.make_context(
        "evaluate", ["--model", "m", "--tasks", "a", "b", "--episodes", "1", "--tasks", "c"]
    )
    assert ctx.params["tasks"] == ("a", "b", "c") and ctx.params["episodes"] == 1


def test_coral_plugin_commands_are_the_entry_point_group() -> None:
    """What `coral` adds beyond its own commands is exactly what the installed ``coral.commands`` group names."""
    import registry.cli

    group = registry.cli.build_cli()
    declared = {ep.name: ep.value for ep in entry_points(group=registry.cli.PLUGIN_GROUP)}
    assert {
        "import": "manager.tools:import_command",
        "backbone-hash": "manager.tools:backbone_hash_command",
        "demo": "sim_eval.demo:demo_command",
    }.items() <= declared.items(), (
        "the project's entry points are missing: "
        "run `.venv/bin/pip install -e . --no-deps` after editing pyproject.toml"
    )
    builtin = {c.name for c in registry.cli.BUILTIN_COMMANDS}
    assert set(group.commands) - builtin == set(declared)
    assert group.commands["import"].name == "import" and group.commands["demo"].callback is not None


def _fake_distribution(root: Path) -> Path:
    """A distribution installed the way pip leaves one (a module and its .dist-info), adding three `coral` commands."""
    root.mkdir()
    (root / "coral_hello_plugin.py").write_text(
        "import click\n\n"
        "@click.command(help='Say hello.', epilog='\\b\\nExamples:\\n  coral hello --name robot')\n"
        "@click.option('--name', default='world')\n"
        "def hello(name):\n"
        "    print(f'hello, {name}, from a plugin')\n"
        "    return 0\n\n"
        "not_a_command = 42\n"
    )
    (root / "coral_broken_plugin.py").write_text("raise RuntimeError('this plugin is broken on purpose')\n")
    info = root / "coral_hello_plugin-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: coral-hello-plugin\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(
        "[coral.commands]\n"
        "hello = coral_hello_plugin:hello\n"
        "broken = coral_broken_plugin:command\n"
        "missing = coral_no_such_module:command\n"
        "number = coral_hello_plugin:not_a_command\n"
        "serve = coral_hello_plugin:hello\n"
    )
    return root


def test_a_plugin_registered_under_the_group_appears_and_a_broken_one_only_warns(tmp_path: Path) -> None:
    site = _fake_distribution(tmp_path / "site")
    env = base_env(PYTHONPATH=os.pathsep.join([str(REPO), str(site)]))

    def coral(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([*CORAL, *args], env=env, cwd=REPO, capture_output=True, text=True, timeout=120)

    listing = coral("--help")
    assert listing.returncode == 0, listing.stderr
    assert re.search(r"^\s+hello\s+Say hello\.", listing.stdout, re.M), listing.stdout
    assert re.search(r"^\s+import\s", listing.stdout, re.M)  # the project's own plugins are still there
    for name in ("broken", "missing", "number"):
        assert not re.search(rf"^\s+{name}\s", listing.stdout, re.M), listing.stdout

    hello = coral("hello", "--name", "robot")
    assert (hello.returncode, hello.stdout) == (0, "hello, robot, from a plugin\n"), hello.stderr

    serve = coral("serve", "--help")
    assert serve.returncode == 0 and "--port" in serve.stdout and "Traceback" not in serve.stderr
    warnings = serve.stderr.splitlines()
    assert any("'broken'" in w and "RuntimeError: this plugin is broken on purpose" in w for w in warnings), (
        serve.stderr
    )
    assert any("'missing'" in w and "ModuleNotFoundError" in w for w in warnings), serve.stderr
    assert any("'number'" in w and "not a click command" in w for w in warnings), serve.stderr
    # A plugin cannot take over a built-in command: `coral serve` is still the registry.
    assert any("'serve'" in w and "already exists" in w for w in warnings), serve.stderr
    assert all(w.startswith("coral: skipping the command ") for w in warnings), serve.stderr
