"""Relighting under held-out shots, the product's headline figure, on both shared captures.

The whole path (ingest -> lumitexels -> fit -> asset), then `evaluate` renders the asset (read
from USD as a DCC would) under every held-out camera and light and compares with the photograph.
Figures are printed; the assertions are the targets this build meets (see README: blob <= 0.06
and ball <= 0.09 are the product targets).
"""
from __future__ import annotations

import json

import pytest

from pipeline.cli import main

pytestmark = pytest.mark.e2e

#: Blob: a regression guard at the measured 0.085 (surface projection; 0.220 before it). The
#: product target 0.06 is not met yet: see README.
BLOB_BOUND = 0.10
#: Ball: the product target, with |M| = 1 given as the seed requires (one material).
BALL_BOUND = 0.09


def _relight(manifest, heldout, out, *options):
    assert main(["-q", "run", str(manifest), "-o", str(out / "assets"), *options]) == 0
    name = json.loads(manifest.read_text())["name"]
    assert main(["-q", "evaluate", str(out / "assets" / name), str(heldout), "-o", str(out / "eval")]) == 0
    return json.loads((out / "eval" / "evaluate.json").read_text())


def _print(label, result, capsys):
    with capsys.disabled():
        per_shot = " ".join(f"{s['relight_error']:.3f}" for s in result["shots"])
        print(f"\n{label}: mean relighting error {result['mean_relight_error']:.4f} (per shot {per_shot}), "
              f"mean PSNR {result['mean_psnr']:.1f} dB")


def test_blob_relighting(blob_dir, tmp_path, capsys):
    result = _relight(blob_dir / "capture.json", blob_dir / "heldout.json", tmp_path, "--fit-materials", "3")
    _print("blob (|M|=3)", result, capsys)
    assert len(result["shots"]) == 8
    assert result["mean_relight_error"] <= BLOB_BOUND


def test_ball_relighting(ball_dir, tmp_path, capsys):
    result = _relight(ball_dir / "capture.json", ball_dir / "heldout.json", tmp_path, "--fit-materials", "1")
    _print("DiLiGenT ball (|M|=1)", result, capsys)
    assert len(result["shots"]) == 16
    assert result["mean_relight_error"] <= BALL_BOUND
