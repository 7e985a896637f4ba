"""Lumitexel assembly speed and memory: 24 shots at 2048 x 2048 (the blob capture, upsampled).

The shared blob's 512 x 512 images are upsampled 4x (each pixel repeated; intrinsics scaled so
the projection stays exact) into a cached capture folder, then the lumitexel stage runs in a
fresh process which reports lumitexels/s, samples/s, wall time and its peak resident memory.

Target on a 2-core machine: <= 60 s and <= 4 GB.

Usage::

    .venv/bin/python benchmarks/bench_lumitexels.py [--scale 4] [--density 1.0] [--depth-visibility] [--workers N] [--cache DIR]

``seconds`` is wall time and ``cpu_seconds`` user + system time of the stage and its worker
processes; the 1-minute load average is printed with them (the machine may be shared).
``peak_memory_gb`` is the peak PSS summed over the process tree (workers included).
"""
from __future__ import annotations

import argparse
import json
import resource
import shutil
import os
import subprocess
import sys
import threading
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


class TreeMemory:
    """Peak proportional set size (PSS) of this process plus its descendants, sampled every 0.1 s.

    ``ru_maxrss`` only sees one process; with sampling workers the stage's memory is the sum over
    the tree. PSS splits pages shared between processes (the memory-mapped surface arrays, the
    libraries) so they are not counted once per worker.
    """

    def __init__(self, interval: float = 0.1):
        self.peak = 0
        self._interval = interval
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @staticmethod
    def _tree(pid: int) -> list[int]:
        pids, todo = [], [pid]
        while todo:
            current = todo.pop()
            pids.append(current)
            for task in Path(f"/proc/{current}/task").glob("*/children"):
                try:
                    todo.extend(int(child) for child in task.read_text().split())
                except OSError:
                    pass
        return pids

    @staticmethod
    def _pss(pid: int) -> int:
        try:
            for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
                if line.startswith("Pss:"):
                    return int(line.split()[1]) * 1024
        except OSError:
            pass
        return 0

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, sum(self._pss(pid) for pid in self._tree(os.getpid())))
            self._stop.wait(self._interval)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


def measure(manifest: Path, out: Path, density: float, depth_visibility: bool = False, workers: int | None = None) -> dict:
    """Ingest and run the lumitexel stage; figures, time and peak memory of this process."""
    import pipeline  # noqa: F401
    from pipeline.runner import ObjectFolder, run_stage
    from pipeline.stages import capture, lumitexels

    folder = ObjectFolder(out / "blob_big")
    shutil.rmtree(folder.path, ignore_errors=True)
    folder.path.mkdir(parents=True)
    run_stage(folder, "capture", capture.Config(manifest=manifest))
    run_stage(folder, "mesh")
    options = {"density": density, "depth_visibility": depth_visibility}
    if workers is not None:
        options["workers"] = workers
    cpu = os.times()
    start = time.perf_counter()
    with TreeMemory() as memory:
        result = run_stage(folder, "lumitexels", lumitexels.Config(**options), force=True)
    seconds = time.perf_counter() - start
    cpu_end = os.times()
    cpu_seconds = sum(cpu_end[:4]) - sum(cpu[:4])  # user + system, this process and its workers
    figures = result["figures"]
    return {"seconds": round(seconds, 2), "cpu_seconds": round(cpu_seconds, 2),
            "load_average": " ".join(f"{x:.2f}" for x in os.getloadavg()), "lumitexels": figures["lumitexels"], "samples": figures["samples"],
            "lumitexels_per_s": round(figures["lumitexels"] / seconds), "samples_per_s": round(figures["samples"] / seconds),
            "texture": f"{figures['texture_width']}x{figures['texture_height']}",
            "peak_memory_gb": round(memory.peak / 2**30, 2),
            "peak_rss_main_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2),
            "peak_rss_worker_gb": round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20, 2),
            "figures": figures}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=int, default=4, help="image upsampling factor (4: 2048 x 2048)")
    parser.add_argument("--density", type=float, default=1.0, help="lumitexels Config.density")
    parser.add_argument("--cache", type=Path, default=Path("/tmp/svbrdf-bench-lumitexels"))
    parser.add_argument("--depth-visibility", action="store_true",
                        help="lumitexels Config.depth_visibility (visibility rays only where the depth buffer doubts)")
    parser.add_argument("--workers", type=int, default=None, help="lumitexels Config.workers (default: its default)")
    parser.add_argument("--measure", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    capture_dir = args.cache / f"capture_x{args.scale}"
    if args.measure:
        print(json.dumps(measure(capture_dir / "capture.json", args.cache / "out", args.density, args.depth_visibility,
                                 args.workers)))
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
                           + (["--depth-visibility"] if args.depth_visibility else [])
                           + ([] if args.workers is None else ["--workers", str(args.workers)]),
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
