"""Mitsuba 3 (the ``lafortune_svbrdf`` plugin) against this project's renderer, shot by shot.

For each capture (default: the shared ``blob`` and ``diligent_ball``), reconstructs the asset
with the defaults (or takes ``--asset NAME=FILE``), exports it with ``svbrdf export mitsuba
--shots heldout.json``, renders every held-out shot in both renderers from the same asset file
(Mitsuba at ``--spp``, this renderer at ``--supersampling`` squared samples per pixel) and
prints the relighting error between the two renders (``pipeline.evaluate.relight_error`` with
this renderer's image in the photograph's place), per shot, with both render times. Issue 15's
bound is 0.03 at 64 spp. No assertions: it prints figures and writes them as JSON.

    python benchmarks/bench_mitsuba.py                                  # blob + ball, 64 spp
    python benchmarks/bench_mitsuba.py --asset blob=out/blob/blob.usda  # an existing asset
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SHARED_CAPTURES = ROOT.parent / "shared" / "captures"


def compare(asset_file: Path, heldout: Path, work: Path, spp: int, supersampling: int) -> list[dict]:
    """Per held-out shot: error between the two renders and their times."""
    from pipeline.evaluate import relight_error
    from pipeline.exports import mitsuba
    from pipeline.manifest import load_manifest
    from pipeline.render.asset import load_asset
    from pipeline.render.renderer import Geometry, render

    mitsuba.export_mitsuba(asset_file, work, shots=heldout, spp=spp)
    asset = load_asset(asset_file)
    geometry = Geometry.from_asset(asset)
    rows = []
    for shot in load_manifest(heldout, check_images=False).shots:
        stem = Path(shot.images[0]).stem
        start = time.perf_counter()
        theirs = mitsuba.render_scene(work / f"{stem}.xml")
        mitsuba_seconds = time.perf_counter() - start
        ours = render(asset, shot.camera, shot.light, supersampling, geometry=geometry)
        rows.append({"shot": stem, "error": relight_error(theirs, ours.image, ours.coverage),
                     "mean_ratio": float(theirs[ours.coverage].mean() / max(ours.image[ours.coverage].mean(), 1e-30)),
                     "mitsuba_seconds": round(mitsuba_seconds, 2), "renderer_seconds": round(ours.seconds, 2)})
        print(f"  {stem:<16} error {rows[-1]['error']:.4f}  mean ratio {rows[-1]['mean_ratio']:.4f}  "
              f"mitsuba {mitsuba_seconds:5.1f} s  renderer {ours.seconds:5.1f} s", flush=True)
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--captures", nargs="+", default=["blob", "diligent_ball"])
    parser.add_argument("--shared-captures", type=Path, default=SHARED_CAPTURES)
    parser.add_argument("--asset", action="append", default=[], metavar="NAME=FILE",
                        help="use this asset for capture NAME instead of reconstructing it")
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--supersampling", type=int, default=8)
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "bench_mitsuba")
    args = parser.parse_args()

    import pipeline
    from pipeline.exports import mitsuba

    mitsuba.set_variant()
    given = dict(item.split("=", 1) for item in args.asset)
    results = {}
    for name in args.captures:
        capture = args.shared_captures / name
        asset = Path(given[name]) if name in given else pipeline.reconstruct(capture / "capture.json", args.out / name / "assets")
        print(f"{name}: {asset}", flush=True)
        rows = compare(asset, capture / "heldout.json", args.out / name / "mitsuba", args.spp, args.supersampling)
        errors = [r["error"] for r in rows]
        results[name] = {"asset": str(asset), "spp": args.spp, "supersampling": args.supersampling,
                         "mean_error": float(np.mean(errors)), "worst_error": float(np.max(errors)), "shots": rows}
    print(f"\n{'capture':<15} {'shots':>5} {'mean':>8} {'worst':>8} {'mitsuba s/shot':>15} {'renderer s/shot':>16}")
    for name, result in results.items():
        rows = result["shots"]
        print(f"{name:<15} {len(rows):>5} {result['mean_error']:>8.4f} {result['worst_error']:>8.4f} "
              f"{np.mean([r['mitsuba_seconds'] for r in rows]):>15.1f} {np.mean([r['renderer_seconds'] for r in rows]):>16.1f}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "mitsuba.json").write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
