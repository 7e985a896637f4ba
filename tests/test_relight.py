"""Relighting under held-out shots, the product's headline figure, on both shared captures.

The whole path (ingest -> lumitexels -> fit -> asset), then `evaluate` renders the asset (read
from USD as a DCC would) under every held-out camera and light and compares with the photograph.
Figures are printed; the assertions are the targets this build meets (see README: blob <= 0.06
and ball <= 0.09 are the product targets).
"""
from __future__ import annotations

import json
from pathlib import Path

import pytest

import pipeline
from pipeline.cli import main

pytestmark = pytest.mark.e2e

#: Blob: a regression guard above the measured 0.078 (surface projection; 0.220 before it).
#: The product target 0.06 is not met: see README.
BLOB_BOUND = 0.10
#: Ball: the product target, with the defaults (automatic |M|: the held-out shots keep the one
#: material in one cluster; the seed's rule with |M| = 1 gives the same).
BALL_BOUND = 0.09
#: Mitsuba 3 render of the exported asset against this renderer's (issue 15): measured 0.0007
#: (blob) and 0.003 (ball) mean at 64 spp against 8 x 8 supersampling; here against evaluate's
#: 2 x 2, whose own sampling noise is most of the difference.
MITSUBA_BOUND = 0.03
#: The browser viewer against this renderer (issue 16); measured ~0.004 (blob) and ~0.002 (ball).
VIEWER_BOUND = 0.05


def _relight(manifest, heldout, out, **configs):
    asset = pipeline.reconstruct(manifest, out / "assets", **configs)
    assert main(["-q", "evaluate", str(asset), str(heldout), "-o", str(out / "eval")]) == 0
    return json.loads((out / "eval" / "evaluate.json").read_text())


def _mitsuba_against_renderer(result, heldout, out, capsys, label):
    """Issue 15's check: the asset's Mitsuba 3 export (the ``lafortune_svbrdf`` plugin) at 64 spp
    against this renderer's held-out renders (evaluate's, exposure divided out), per shot."""
    from pipeline.evaluate import relight_error
    from pipeline.exports import mitsuba
    from pipeline.imageio import read_linear, WORKING_SPACE
    from pipeline.manifest import load_manifest
    from pipeline.render.asset import load_asset
    from pipeline.render.renderer import Geometry, coverage_mask

    try:
        mitsuba.set_variant()
    except RuntimeError as error:
        pytest.skip(str(error))
    asset = result["asset"]
    assert main(["-q", "export", "mitsuba", asset, "-o", str(out / "mitsuba"), "--shots", str(heldout)]) == 0
    geometry = Geometry.from_asset(load_asset(asset))
    errors = []
    for shot, entry in zip(load_manifest(heldout).shots, result["shots"]):
        exposure = shot.exposure if shot.image is not None else 1.0  # evaluate merges brackets to 1
        ours = read_linear(out / "eval" / entry["render"], WORKING_SPACE)[0] / exposure
        theirs = mitsuba.render_scene(out / "mitsuba" / f"{Path(shot.images[0]).stem}.xml")
        errors.append(relight_error(theirs, ours, coverage_mask(geometry, shot.camera)))
    with capsys.disabled():
        print(f"{label}: Mitsuba 3 (64 spp) against this renderer, per shot {' '.join(f'{e:.4f}' for e in errors)}")
    assert max(errors) <= MITSUBA_BOUND


def _viewer_against_renderer(result, heldout, out, capsys, label, shots=(0, 1, 2)):
    """Issue 16's check: the browser viewer (headless Chromium, WebGL2 on SwiftShader) opened at
    held-out shots' cameras and lights against this renderer, same exposure, both clipped at 1;
    the fallback view against the renderer's UsdPreviewSurface GGX on the first shot. Returns the
    reason when no browser is available (the caller skips with it after its other checks)."""
    from pipeline.manifest import load_manifest
    from pipeline.render.asset import load_asset, load_preview
    from pipeline.render.renderer import Geometry, render
    from pipeline.viewer.browser import open_viewer, unavailable_reason
    from pipeline.viewer.bundle import shots_from_manifest, write_bundle

    reason = unavailable_reason()
    if reason:
        return f"no browser for the viewer check: {reason}"
    asset_path = result["asset"]
    heldout_shots = load_manifest(heldout, check_images=False).shots
    folder = write_bundle(asset_path, out / "viewer", shots_from_manifest(heldout)).parent
    first_heldout = len(json.loads((folder / "scene.json").read_text())["shots"]) - len(heldout_shots)
    asset, preview = load_asset(asset_path), load_preview(asset_path)
    geometry = Geometry.from_asset(asset)
    errors = {}
    with open_viewer(folder) as page:
        for k, mode in [(k, "svbrdf") for k in shots] + [(shots[0], "preview")]:
            shot = heldout_shots[k]
            reference = render(asset if mode == "svbrdf" else preview, shot.camera, shot.light, supersampling=1,
                               geometry=geometry)
            errors[f"{mode} {k}"] = page.error_against(reference, first_heldout + k, shot.exposure, mode)
    with capsys.disabled():
        print(f"{label}: browser viewer against this renderer: "
              + ", ".join(f"{name} {error:.4f}" for name, error in errors.items()))
    assert max(errors.values()) <= VIEWER_BOUND
    return None


def _print(label, result, capsys):
    with capsys.disabled():
        per_shot = " ".join(f"{s['relight_error']:.3f}" for s in result["shots"])
        print(f"\n{label}: mean relighting error {result['mean_relight_error']:.4f} (per shot {per_shot}), "
              f"mean PSNR {result['mean_psnr']:.1f} dB")


def test_blob_relighting(blob_dir, tmp_path, capsys):
    result = _relight(blob_dir / "capture.json", blob_dir / "heldout.json", tmp_path, fit={"materials": 3})
    _print("blob (|M|=3)", result, capsys)
    assert len(result["shots"]) == 8
    assert result["mean_relight_error"] <= BLOB_BOUND
    no_browser = _viewer_against_renderer(result, blob_dir / "heldout.json", tmp_path, capsys, "blob")
    _mitsuba_against_renderer(result, blob_dir / "heldout.json", tmp_path, capsys, "blob")
    if no_browser:
        pytest.skip(no_browser)


def test_ball_relighting(ball_dir, tmp_path, capsys):
    result = _relight(ball_dir / "capture.json", ball_dir / "heldout.json", tmp_path)
    fit = json.loads((tmp_path / "assets" / "diligent_ball" / "report.json").read_text())  # the fit stage's
    _print(f"DiLiGenT ball (automatic |M|: {fit['clusters']} cluster(s))", result, capsys)
    assert len(result["shots"]) == 16
    assert fit["clusters"] == 1  # before the held-out cap: 4 clusters, relighting 0.186
    assert result["mean_relight_error"] <= BALL_BOUND
    no_browser = _viewer_against_renderer(result, ball_dir / "heldout.json", tmp_path, capsys, "DiLiGenT ball")
    _mitsuba_against_renderer(result, ball_dir / "heldout.json", tmp_path, capsys, "DiLiGenT ball")
    if no_browser:
        pytest.skip(no_browser)
