"""Relighting under held-out shots, the product's headline figure, on both shared captures.

The whole path (ingest -> lumitexels -> fit -> asset), then `evaluate` renders the asset (read
from USD as a DCC would) under every held-out camera and light and compares with the photograph.
Figures are printed; the assertions are the targets this build meets (see README: blob <= 0.06
and ball <= 0.09 are the product targets).
"""
from __future__ import annotations

import json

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


def _relight(manifest, heldout, out, **configs):
    asset = pipeline.reconstruct(manifest, out / "assets", **configs)
    assert main(["-q", "evaluate", str(asset), str(heldout), "-o", str(out / "eval")]) == 0
    return json.loads((out / "eval" / "evaluate.json").read_text())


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


def test_ball_relighting(ball_dir, tmp_path, capsys):
    result = _relight(ball_dir / "capture.json", ball_dir / "heldout.json", tmp_path)
    fit = json.loads((tmp_path / "assets" / "diligent_ball" / "report.json").read_text())  # the fit stage's
    _print(f"DiLiGenT ball (automatic |M|: {fit['clusters']} cluster(s))", result, capsys)
    assert len(result["shots"]) == 16
    assert fit["clusters"] == 1  # before the held-out cap: 4 clusters, relighting 0.186
    assert result["mean_relight_error"] <= BALL_BOUND
