"""Shared fixtures: synthetic captures made here (every contract test runs on them), the shared
captures beside the checkout (only for tests about those captures' own figures), and the guard
that keeps it so."""
from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest

import pipeline  # noqa: F401  (registers the USD schema before any stage is opened)
from pipeline.synth import SynthConfig, write_capture

TESTS = Path(__file__).resolve().parent
SHARED = TESTS.parent.parent / "shared"
BLOB = SHARED / "captures" / "blob"
BALL = SHARED / "captures" / "diligent_ball"
GOURD = SHARED / "captures" / "gourd"
MERL_GOURD = SHARED / "captures" / "merl_gourd"

#: Fixtures that need the shared captures (they skip without ``../shared``).
SHARED_FIXTURES = frozenset({"blob_dir", "ball_dir", "gourd_dir", "merl_gourd_dir"})
#: The only test modules allowed to request them: their assertions are about those captures'
#: own figures (Mitsuba radiometry, the real DiLiGenT photographs, the reference relighting
#: errors, the truth file format). Everything else builds a synthetic capture below.
SHARED_MODULES = frozenset({
    "render/test_renderer.py",     # our renderer against Mitsuba's photographs of the blob
    "stages/test_fit.py",          # materials and albedo recovered on the blob; the real ball
    "stages/test_lumitexels.py",   # samples against the blob's truth; the ball's clipped highlights
    "test_conventions.py",         # the USD camera against the real ball's silhouette
    "test_relight.py",             # the headline relighting figures on blob and ball
    "test_synth.py",               # synth's truth.npz has the shared format
    "test_unseen_materials.py",    # gourd and merl_gourd: materials on captures nothing was tuned on
})

#: The synthetic blob most contract tests read (3 materials, point lights): built in about a second.
SYNTH = SynthConfig(shape="blob", shots=8, heldout=0, width=96, height=96, supersampling=1, truth_points=20000)
#: The 3-shot capture that bad-input tests copy and break.
SMALL = SynthConfig(shape="blob", shots=3, heldout=0, width=64, height=64, supersampling=1, truth_points=1000)


def require(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} is not beside the checkout")
    return path


def shared_capture_misuse(items) -> list[str]:
    """Node ids of the tests that need the shared captures outside :data:`SHARED_MODULES`.

    Parameters
    ----------
    items : collected test items (anything with ``path`` and ``fixturenames``, the closure of
        the fixtures the test requests, so a module fixture built on ``blob_dir`` counts too).
    """
    misuse = []
    for item in items:
        if SHARED_FIXTURES.isdisjoint(getattr(item, "fixturenames", ())):
            continue
        try:
            module = Path(item.path).resolve().relative_to(TESTS).as_posix()
        except ValueError:  # a test outside this folder: not ours to police
            continue
        if module not in SHARED_MODULES:
            misuse.append(item.nodeid)
    return misuse


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    """Fail (before the shared fixtures could skip it) a test that needs ``../shared`` without
    being allow-listed: it would silently skip on a fresh clone."""
    if shared_capture_misuse([item]):
        wanted = sorted(SHARED_FIXTURES.intersection(item.fixturenames))
        pytest.fail(f"{item.nodeid} requests {', '.join(wanted)} (the captures in ../shared, absent on a "
                    f"fresh clone) but its module is not in SHARED_MODULES (tests/conftest.py): build its "
                    f"capture with the `synthetic` / `synthetic_capture` / `small_capture` fixtures, or "
                    f"allow-list the module if its assertions are about the shared capture itself",
                    pytrace=False)


@pytest.fixture(scope="session")
def blob_dir() -> Path:
    return require(BLOB)


@pytest.fixture(scope="session")
def ball_dir() -> Path:
    return require(BALL)


@pytest.fixture(scope="session")
def gourd_dir() -> Path:
    return require(GOURD)


@pytest.fixture(scope="session")
def merl_gourd_dir() -> Path:
    return require(MERL_GOURD)


@pytest.fixture(scope="session")
def synthetic(tmp_path_factory):
    """Factory ``synthetic(config=SYNTH) -> capture.json``: a synthetic capture written once per
    session and config. Shared by every test that asks for the same config, so read-only: copy
    the folder (as :func:`small_capture` does) before changing anything in it. At the end of the
    session a changed file is an error naming it (later tests would have read the change)."""
    cache: dict[SynthConfig, Path] = {}
    written: dict[Path, bytes] = {}

    def make(config: SynthConfig = SYNTH) -> Path:
        if config not in cache:
            cache[config] = write_capture(tmp_path_factory.mktemp(f"synth_{config.shape}_{config.light}"), config)
            written.update(_digests(cache[config].parent))
        return cache[config]

    yield make
    now = {}
    for manifest in cache.values():
        now.update(_digests(manifest.parent))
    changed = sorted(str(path) for path in written.keys() | now.keys() if written.get(path) != now.get(path))
    assert not changed, f"a test changed the session's read-only synthetic captures: {changed}"


def _digests(folder: Path) -> dict[Path, bytes]:
    return {path: hashlib.sha256(path.read_bytes()).digest() for path in folder.rglob("*") if path.is_file()}


@pytest.fixture(scope="session")
def synthetic_capture(synthetic) -> Path:
    """capture.json of the :data:`SYNTH` blob (read-only)."""
    return synthetic(SYNTH)


@pytest.fixture
def small_capture(tmp_path, synthetic) -> Path:
    """capture.json of a writable copy of the 3-shot :data:`SMALL` blob (for bad-input tests)."""
    folder = shutil.copytree(synthetic(SMALL).parent, tmp_path / "capture")
    return folder / "capture.json"


def write_json(path: Path, data) -> Path:
    path.write_text(json.dumps(data, indent=1))
    return path


@pytest.fixture(scope="session")
def prepared_object():
    """``prepared_object(manifest, out, density)``: ``manifest`` ingested into ``out`` and its
    lumitexels assembled at ``density``; returns the ``ObjectFolder`` a fit starts from."""
    from pipeline.cli import main
    from pipeline.runner import ObjectFolder, run_stage
    from pipeline.stages import lumitexels

    def prepare(manifest: Path, out: Path, density: float):
        assert main(["-q", "ingest", str(manifest), "-o", str(out)]) == 0
        folder = ObjectFolder(next(p for p in out.iterdir() if p.is_dir()))
        run_stage(folder, "lumitexels", lumitexels.Config(density=density))
        return folder
    return prepare


@pytest.fixture
def resident_mb():
    """``resident_mb(field)``: this process's ``/proc/self/status`` figure ``field`` (e.g.
    ``"RssFile"``, ``"RssAnon"``) in MB; skips the test where there is none (not Linux)."""
    def read(field: str) -> float:
        try:
            lines = open("/proc/self/status").read().splitlines()
        except OSError:
            pytest.skip("no /proc/self/status here")
        for line in lines:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
        pytest.skip(f"no {field} in /proc/self/status")
    return read
