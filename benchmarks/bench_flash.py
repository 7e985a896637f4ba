"""Flash on the camera against point lights beside it (issue 17): the same synthetic object,
reconstructed from each and relit under its own held-out shots.

A flash fixed to the lens sees every highlight at its mirror-normal (half vector ~ view
direction), so a lumitexel's samples cover fewer half-vector angles than with lights ~20
degrees off the camera; this prints how much that costs the asset. Issue 17 asks for the flash
capture within 1.2x of the point-light one. No assertions: it prints the figures and the ratio.

    python benchmarks/bench_flash.py [--out DIR] [--shots 24] [--size 256]
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pipeline  # noqa: E402
from pipeline.cli import main  # noqa: E402
from pipeline.synth import SynthConfig, write_capture  # noqa: E402


def relight(light: str, out: Path, shots: int, size: int) -> dict:
    config = SynthConfig(shape="blob", shots=shots, heldout=8, width=size, height=size, materials=3, light=light)
    manifest = write_capture(out / f"capture_{light}", config)
    start = time.perf_counter()
    asset = pipeline.reconstruct(manifest, out / f"assets_{light}")
    seconds = time.perf_counter() - start
    assert main(["-q", "evaluate", str(asset), str(manifest.parent / "heldout.json"), "-o", str(out / f"eval_{light}")]) == 0
    result = json.loads((out / f"eval_{light}" / "evaluate.json").read_text())
    return {"light": light, "relight_error": result["mean_relight_error"], "seconds": seconds,
            "max_ratio": result["worst_brightness_ratio_max"], "p999_ratio": result["worst_brightness_ratio_p999"]}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--shots", type=int, default=24)
    parser.add_argument("--size", type=int, default=256)
    args = parser.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_flash_"))
    rows = [relight(light, out, args.shots, args.size) for light in ("point", "flash")]
    print(f"{'light':<7} {'relight':>8} {'max x':>6} {'p99.9 x':>8} {'run s':>6}")
    for row in rows:
        print(f"{row['light']:<7} {row['relight_error']:>8.4f} {row['max_ratio']:>6.2f} {row['p999_ratio']:>8.2f} "
              f"{row['seconds']:>6.1f}")
    print(f"flash / point relighting: {rows[1]['relight_error'] / rows[0]['relight_error']:.2f} (issue 17: <= 1.2)")
    (out / "flash.json").write_text(json.dumps(rows, indent=1))
