"""The suite stands alone: only allow-listed modules may need the shared captures in ../shared,
every other test builds its capture with the synthetic fixtures of tests/conftest.py."""
from __future__ import annotations

import ast
import json
from pathlib import Path
from types import SimpleNamespace

import pytest

TESTS = Path(__file__).resolve().parent


@pytest.fixture(scope="module")
def policy(pytestconfig):
    """tests/conftest.py as pytest loaded it (``import conftest`` would find whichever of the
    folder's conftest.py files pytest imported last)."""
    for plugin in pytestconfig.pluginmanager.get_plugins():
        if Path(getattr(plugin, "__file__", None) or "/").resolve() == TESTS / "conftest.py":
            return plugin
    raise AssertionError("tests/conftest.py is not loaded")


def _item(module: str, *fixtures: str):
    return SimpleNamespace(path=TESTS / module, nodeid=f"tests/{module}::test_x", fixturenames=list(fixtures))


def test_misuse_names_the_tests_outside_the_allow_list(policy):
    allowed = sorted(policy.SHARED_MODULES)[0]
    on_ball, on_blob = sorted(policy.SHARED_FIXTURES)[:2]  # by name: this module must not spell them out
    items = [_item(allowed, on_blob, "tmp_path"),
             _item("test_runner.py", "small_capture", "tmp_path"),
             # the closure of a module fixture built on the ball counts too
             _item("stages/test_new.py", "ball", on_ball),
             _item("test_relight.py.orig", on_blob)]
    assert policy.shared_capture_misuse(items) == ["tests/stages/test_new.py::test_x",
                                                   "tests/test_relight.py.orig::test_x"]


def _requested(path: Path) -> set[str]:
    """The fixtures a module may request: its functions' argument names, and its strings (for
    ``usefixtures("...")`` and ``request.getfixturevalue("...")``)."""
    tree = ast.parse(path.read_text())
    names = {a.arg for node in ast.walk(tree) if isinstance(node, ast.FunctionDef) for a in node.args.args}
    return names | {node.value for node in ast.walk(tree) if isinstance(node, ast.Constant) and isinstance(node.value, str)}


def test_every_test_module_outside_the_allow_list_stands_alone(policy):
    """Statically, so that it holds for the whole folder whichever tests this run collected."""
    offenders = sorted(path.relative_to(TESTS).as_posix() for path in TESTS.rglob("test_*.py")
                       if path.relative_to(TESTS).as_posix() not in policy.SHARED_MODULES
                       and _requested(path) & policy.SHARED_FIXTURES)
    assert offenders == [], f"{offenders} request {sorted(policy.SHARED_FIXTURES)}: use the synthetic fixtures"


def test_allow_list_is_current(policy):
    """Every allow-listed module exists and still needs the shared captures: a stale entry would
    let a new test there skip on a fresh clone unnoticed."""
    for module in policy.SHARED_MODULES:
        path = TESTS / module
        assert path.exists(), module
        assert _requested(path) & policy.SHARED_FIXTURES, f"{module} no longer needs ../shared: drop it from SHARED_MODULES"


@pytest.mark.parametrize("fixture,config", [("synthetic_capture", "SYNTH"), ("small_capture", "SMALL")])
def test_synthetic_captures_are_small_and_complete(request, policy, fixture, config):
    config = getattr(policy, config)
    manifest = request.getfixturevalue(fixture)
    data = json.loads(manifest.read_text())
    assert len(data["shots"]) == config.shots
    assert {data["shots"][0]["camera"]["width"], data["shots"][0]["camera"]["height"]} == {config.width}
    for shot in data["shots"]:
        assert (manifest.parent / shot["image"]).exists()
    assert (manifest.parent / "mesh.ply").exists() and (manifest.parent / "truth.npz").exists()


def test_small_capture_is_a_private_copy(small_capture, synthetic, policy):
    """Bad-input tests break their small_capture; the session's original stays intact."""
    small_capture.write_text("{ broken")
    (small_capture.parent / "mesh.ply").unlink()
    original = synthetic(policy.SMALL)
    assert original != small_capture
    assert json.loads(original.read_text())["shots"] and (original.parent / "mesh.ply").exists()
