"""The README's main job (`make demo` = `svbrdf demo`): synth -> run -> evaluate -> report."""
from __future__ import annotations

import json
import math

from pipeline.cli import main
from pipeline.commands import run_demo
from pipeline.synth import SynthConfig


def test_demo_end_to_end(tmp_path, capsys):
    config = SynthConfig(shape="blob", shots=12, heldout=2, width=96, height=96, materials=2, subdivisions=3)
    result = run_demo(tmp_path, synth_config=config, materials=2)
    assert result["asset"].is_file()
    evaluation = json.loads(result["evaluation"].read_text())
    assert len(evaluation["shots"]) == 2 and math.isfinite(evaluation["mean_relight_error"])
    # a reconstruction must beat the trivial one (a black render has error ~ 1)
    assert evaluation["mean_relight_error"] < 0.5
    page = result["report"].read_text()
    for text in ("1-RMS", "F-RMS", "clusters.png", "weights.png", "clusters_view.png", "_compare.png", "<svg"):
        assert text in page, text
    for picture in ("clusters.png", "weights.png", "clusters_view.png"):
        assert (result["report"].parent / "report" / picture).stat().st_size > 100
    _assert_texels_conserve_energy(result["asset"])
    # a second run is all skips (same input, same output)
    capsys.readouterr()
    run_demo(tmp_path, synth_config=config, materials=2)
    out = capsys.readouterr().out
    assert " ran " not in out and "skipped" in out
    # `svbrdf run` with the defaults re-runs only what the demo's fit options change
    assert main(["run", str(tmp_path / "capture" / "capture.json"), "-o", str(tmp_path / "assets"),
                 "--materials", "2"]) == 0
    out = capsys.readouterr().out
    assert "lumitexels: skipped" in " ".join(out.split()) and " fit: ran" in " ".join(out.split())


def _assert_texels_conserve_energy(asset_file, samples: int = 2000):
    """Random texels of the published asset (the demo fits with ``conserve_energy``), read as a
    renderer reads them: directional albedo <= 1 on a grid of incident angles, every channel."""
    import numpy as np

    from pipeline.brdf import lafortune
    from pipeline.render.asset import load_asset

    asset = load_asset(asset_file)
    rows, cols = np.nonzero(asset.index != asset.empty_index)
    pick = np.random.default_rng(0).choice(len(rows), min(samples, len(rows)), replace=False)
    rows, cols = rows[pick], cols[pick]
    clusters = asset.index[rows, cols]
    cosines = np.cos(np.radians(np.arange(0.0, 90.0, 5.0)))
    basis_albedo = lafortune.directional_albedo(asset.params, cosines)  # (C, B, 3, T)
    weights = np.zeros((len(rows), asset.basis_count))
    for c in np.unique(clusters):  # one gather per cluster's weight texture
        mine = clusters == c
        weights[mine] = asset.weights[c][rows[mine], cols[mine]]
    albedo = np.einsum("nb,nbct->nct", weights, basis_albedo[clusters])
    assert albedo.max() <= 1.0 + 1e-3, albedo.max()


# --------------------------------------------------------------------------- cold start (issue 19)
def _parallel_kernels():
    """The kernels the fit calls from Python (``parallel=True``): module, name, dispatcher.

    Helpers that other kernels call are left out: a kernel compiled while a helper is patched
    would see the patch."""
    from numba.core.registry import CPUDispatcher

    from pipeline.brdf import fitting, projection, surface_projection

    for module in (fitting, projection, surface_projection):
        for name, obj in vars(module).items():
            if isinstance(obj, CPUDispatcher) and obj.targetoptions.get("parallel"):
                yield module, name, obj


def test_fit_calls_each_kernel_with_one_type(tmp_path, monkeypatch):
    """numba compiles a kernel once per argument types, and an array's writeable flag is one
    of them: the fit stage's memory-mapped (read-only) lumitexels and the in-memory arrays
    split off them (shot folds, held-out samples) compiled every kernel twice, half the fit's
    time on a fresh clone. The fit, on read-only inputs as the stage loads them, must call
    each kernel with a single type."""
    import numba
    import numpy as np

    from pipeline.brdf import materials as mt
    from pipeline.brdf import synthetic as sy

    data = sy.make_lumitexels(2, width=40, height=40, seed=1)
    arrays = {}
    for key in ("offsets", "u", "v", "r"):  # as the fit stage reads them: np.load(mmap_mode="r")
        np.save(tmp_path / f"{key}.npy", getattr(data, key))
        arrays[key] = np.load(tmp_path / f"{key}.npy", mmap_mode="r")
    texel = np.asarray(data.texel)
    position = np.column_stack([texel * 0.01, np.zeros(len(texel))])  # a flat patch
    shot = np.arange(int(data.offsets[-1])) % 6
    seen = {}

    for module, name, kernel in _parallel_kernels():
        def record(*args, _kernel=kernel, _name=name):
            seen.setdefault(_name, set()).add(tuple(numba.typeof(a) for a in args))
            return _kernel(*args)
        monkeypatch.setattr(module, name, record)
    cfg = mt.MaterialFitConfig(subset_size=600, refit_size=800, projection="surface",
                               surface_coarse_ridge=(0.01, 1.0), validation_folds=2, refit_evals=5,
                               final_evals=10)
    mt.fit_materials(arrays["offsets"], arrays["u"], arrays["v"], arrays["r"], texel, cfg,
                     position=position, sample_shot=shot)
    assert {"_combo_kernel", "_normal_equations_kernel", "_prior_solve_kernel"} <= set(seen)
    several = {name: types for name, types in seen.items() if len(types) > 1}
    assert not several, f"kernels called with several types (one compilation each): {several}"


def _numba_cache_path(env: dict) -> str:
    """Where a fresh interpreter with ``env`` caches a kernel of the package."""
    import os
    import subprocess
    import sys

    code = ("import pipeline\nfrom pipeline.brdf import lafortune\n"
            "print(lafortune._lobe_power.stats.cache_path)")
    full = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_CACHE")} | env
    done = subprocess.run([sys.executable, "-c", code], env=full, capture_output=True, text=True, check=True)
    return done.stdout.strip().splitlines()[-1]


def test_numba_cache_in_the_user_cache_unless_chosen(tmp_path):
    """Compiled kernels go to the user's cache folder (a fresh clone finds them there); a
    user's own NUMBA_CACHE_DIR wins."""
    from pathlib import Path

    xdg = tmp_path / "xdg"
    path = Path(_numba_cache_path({"XDG_CACHE_HOME": str(xdg)}))
    assert path.is_relative_to(xdg / "svbrdf-pipeline" / "numba") and path.parts[-2:] == ("pipeline", "brdf")
    mine = tmp_path / "mine"
    assert Path(_numba_cache_path({"XDG_CACHE_HOME": str(xdg), "NUMBA_CACHE_DIR": str(mine)})).is_relative_to(mine)


def test_numba_cache_stamp_is_the_kernel_sources(tmp_path):
    """The cache's source stamp: the contents of the kernel modules, not where the package is
    nor file times (a fresh clone reuses the cache), and any kernel module's edit changes it
    (a kernel inlines the kernels it calls from other modules)."""
    import os
    import shutil

    from pipeline import _numba_cache as nc

    digest = nc.kernel_sources_digest.__wrapped__
    copy = tmp_path / "elsewhere" / "pipeline"
    shutil.copytree(nc.PACKAGE_DIR, copy, ignore=shutil.ignore_patterns("__pycache__"))
    assert digest(copy) == digest(nc.PACKAGE_DIR)
    os.utime(copy / "brdf" / "lafortune.py", (1, 1))  # a fresh clone's file times
    (copy / "cli.py").write_text((copy / "cli.py").read_text() + "\n# no kernel here\n")
    assert digest(copy) == digest(nc.PACKAGE_DIR)
    (copy / "brdf" / "lafortune.py").write_text((copy / "brdf" / "lafortune.py").read_text() + "\n# edited\n")
    assert digest(copy) != digest(nc.PACKAGE_DIR)
