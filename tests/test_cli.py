"""The ``svbrdf`` front door: help of every command, the few options of ``run``, clear errors."""
from __future__ import annotations

import argparse
import ast
import subprocess
import sys
from pathlib import Path

import pytest

import pipeline
from pipeline import cli
from pipeline.presets import PRESETS
from pipeline.runner import available_stages

ROOT = Path(__file__).resolve().parents[1]


def _commands(parser: argparse.ArgumentParser, prefix=()):
    """Every command path (``()``, ``("run",)``, ...) of a parser, nested subparsers included."""
    yield prefix
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _commands(sub, prefix + (name,))


def _help(capsys, *argv) -> str:
    with pytest.raises(SystemExit) as exit_info:
        cli.main([*argv, "--help"])
    assert exit_info.value.code == 0, argv
    return capsys.readouterr().out


def test_help_of_every_command_and_subcommand(capsys):
    commands = list(_commands(cli.build_parser()))
    assert ("run",) in commands and ("lumitexels",) in commands and len(commands) > 10
    for command in commands:
        text = _help(capsys, *command)
        assert text.startswith("usage: svbrdf") and len(text) > 100, command


def _subparser(parser: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    action, = (a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return action.choices[name]


def test_run_lists_the_few_options_users_set_and_the_presets(capsys):
    run = _subparser(cli.build_parser(), "run")
    options = {option for action in run._actions for option in action.option_strings if option.startswith("--")}
    assert options == {"--help", "--output", "--force", "--allow-outside-paths", "--up-axis", "--quiet", "--verbose",
                       "--preset", "--materials", "--lobes", "--density", "--workers"}
    text = _help(capsys, "run")
    for name in PRESETS:
        assert f"  {name} " in text
    # the expert knobs stay on the stages' own commands
    fit = " ".join(_help(capsys, "fit").split())
    assert "--projection" in fit and "--surface-levels" in fit and "--projection {auto,surface,texture}" in fit
    assert "--gutter" in _help(capsys, "lumitexels")


def test_run_options_and_preset_reach_reconstruct(monkeypatch, tmp_path):
    calls = []
    monkeypatch.setattr("pipeline.api.reconstruct", lambda *args, **kwargs: calls.append((args, kwargs)) or tmp_path)
    assert cli.main(["-q", "run", "capture.json", "-o", str(tmp_path), "--materials", "3", "--lobes", "auto",
                     "--density", "0.5", "--workers", "1", "--preset", "seed", "--up-axis", "Y"]) == 0
    (args, kwargs), = calls
    assert args == (Path("capture.json"), tmp_path)
    assert kwargs["fit"] == {"materials": 3, "lobes": "auto"}
    assert kwargs["lumitexels"] == {"density": 0.5, "workers": 1}
    assert kwargs["preset"] == "seed" and kwargs["up_axis"] == "Y" and kwargs["force"] is False


@pytest.mark.parametrize("argv, message", [
    (["run", "missing.json", "-o", "OUT", "--lobes", "0"], "error: fit: lobes = 0: expected an integer >= 1 or 'auto'"),
    (["run", "missing.json", "-o", "OUT", "--density", "-1"], "error: lumitexels: density = -1.0: expected a number > 0"),
    (["fit", "OBJ", "--projection", "surfac"],
     "error: fit: projection = 'surfac': expected one of 'auto', 'surface', 'texture'"),
    (["lumitexels", "OBJ", "--footprint", "4"], "error: lumitexels: footprint = 4: expected one of 2, 3"),
])
def test_a_bad_option_is_one_error_line_and_exit_2(argv, message, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "OBJ").mkdir()
    (tmp_path / "OBJ" / "OBJ.usda").write_text("#usda 1.0\n")  # an object folder, as far as the command checks
    assert cli.main(argv) == cli.EXIT_INPUT_ERROR
    err = capsys.readouterr().err
    assert err == message + "\n"


def test_commands_do_not_import_the_cli():
    """cli.py imports commands.py (its extra commands); the demo calls pipeline.reconstruct."""
    tree = ast.parse((ROOT / "pipeline" / "commands.py").read_text())
    imported = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    imported |= {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    assert not {"cli", "pipeline.cli"} & imported


def test_import_pipeline_stays_light_and_reconstruct_is_lazy():
    code = ("import sys, pipeline\n"
            "assert 'pipeline.api' not in sys.modules and 'pipeline.runner' not in sys.modules\n"
            "from pipeline.api import reconstruct\n"
            "assert pipeline.reconstruct is reconstruct\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    assert callable(pipeline.reconstruct)


def test_every_stage_but_capture_has_a_command():
    commands = {path[0] for path in _commands(cli.build_parser()) if path}
    assert set(available_stages()) - {"capture"} <= commands
