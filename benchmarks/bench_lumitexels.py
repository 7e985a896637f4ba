"""Lumitexel assembly speed and memory: 24 shots at 2048 x 2048 (the blob capture, upsampled).

The shared blob's 512 x 512 images are upsampled 4x (each pixel repeated; intrinsics scaled so
the projection stays exact) into a cached capture folder, then the lumitexel stage runs in a
fresh process which reports lumitexels/s, samples/s, wall time and its peak resident memory.

Target on a 2-core machine: <= 60 s and <= 4 GB.

Usage::

    .venv/bin/python benchmarks/bench_lumitexels.py [--scale 4] [--density 1.0] [--depth-visibility] [--cache DIR]
"""
from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

BLOB = Path(__file__).resolve().parents[2] / "shared" / "captures" / "blob"


def make_capture(folder: Path, scale: int) -> Path:
    """The blob capture with images upsampled ``scale`` times; cached (returns the manifest)."""
    from pipeline.imageio import read_raw, write_image

    manifest = folder / "capture.json"
    if manifest.is_file():
        return manifest
    data = json.loads((BLOB / "capture.json").read_text())
    (folder / "images").mkdir(parents=True, exist_ok=True)
    for shot in data["shots"]:
        pixels, _ = read_raw(BLOB / shot["image"])
        big = np.repeat(np.repeat(pixels, scale, axis=0), scale, axis=1)
        write_image(folder / shot["image"], big, "half")
        camera = shot["camera"]
        # Pixel (i, j) of the original covers [i, i+1): scaled coordinates are u' = scale u.
        for key in ("width", "height"):
            camera[key] *= scale
        for key in ("fx", "fy", "cx", "cy"):
            camera[key] *= scale
    shutil.copy(BLOB / "mesh.ply", folder / "mesh.ply")
    data["name"] = "blob_big"
    manifest.write_text(json.dumps(data, indent=1))
    return manifest


def measure(manifest: Path, out: Path, density: float, depth_visibility: bool = False) -> dict:
    """Ingest and run the lumitexel stage; figures, time and peak memory of this process."""
    import pipeline  # noqa: F401
    from pipeline.runner import ObjectFolder, run_stage
    from pipeline.stages import capture, lumitexels

    folder = ObjectFolder(out / "blob_big")
    shutil.rmtree(folder.path, ignore_errors=True)
    folder.path.mkdir(parents=True)
    run_stage(folder, "capture", capture.Config(manifest=manifest), metrics=(1.0, "Z"))
    run_stage(folder, "mesh")
    start = time.perf_counter()
    result = run_stage(folder, "lumitexels", lumitexels.Config(density=density, depth_visibility=depth_visibility), force=True)
    seconds = time.perf_counter() - start
    figures = result["figures"]
    return {"seconds": round(seconds, 2), "lumitexels": figures["lumitexels"], "samples": figures["samples"],
            "lumitexels_per_s": round(figures["lumitexels"] / seconds), "samples_per_s": round(figures["samples"] / seconds),
            "texture": f"{figures['texture_width']}x{figures['texture_height']}",
            "peak_memory_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2),
            "figures": figures}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=int, default=4, help="image upsampling factor (4: 2048 x 2048)")
    parser.add_argument("--density", type=float, default=1.0, help="lumitexels Config.density")
    parser.add_argument("--cache", type=Path, default=Path("/tmp/svbrdf-bench-lumitexels"))
    parser.add_argument("--depth-visibility", action="store_true",
                        help="lumitexels Config.depth_visibility (visibility rays only where the depth buffer doubts)")
    parser.add_argument("--measure", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    capture_dir = args.cache / f"capture_x{args.scale}"
    if args.measure:
        print(json.dumps(measure(capture_dir / "capture.json", args.cache / "out", args.density, args.depth_visibility)))
        return 0
    if not BLOB.is_dir():
        print(f"{BLOB} not found", file=sys.stderr)
        return 1
    start = time.perf_counter()
    make_capture(capture_dir, args.scale)
    print(f"capture ready ({time.perf_counter() - start:.1f} s): {capture_dir}")
    # A fresh process, so the peak memory is the stage's, not the capture generation's.
    child = subprocess.run([sys.executable, __file__, "--measure", "--scale", str(args.scale),
                            "--density", str(args.density), "--cache", str(args.cache)]
                           + (["--depth-visibility"] if args.depth_visibility else []),
                           capture_output=True, text=True)
    if child.returncode:
        print(child.stderr, file=sys.stderr)
        return child.returncode
    report = json.loads(child.stdout.strip().splitlines()[-1])
    figures = report.pop("figures")
    for key, value in report.items():
        print(f"{key:>18}: {value}")
    print(f"{'targets':>18}: <= 60 s, <= 4 GB peak")
    print("figures:", json.dumps(figures, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
