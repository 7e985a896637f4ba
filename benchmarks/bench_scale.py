"""Paper scale: a 24-shot synthetic capture at 512², 1024² and 2048², end to end.

For each image size, writes a synthetic capture with ``svbrdf synth`` (a concave object: deep
dimples, self-shadowing; 5 materials; 24 training + 4 held-out shots), then runs ``svbrdf run
--materials 5`` in a child process and prints, per size: lumitexels, samples, every stage's
wall time, the fit's ``timings`` breakdown (``timings.json``), the whole run's wall time and
the child's peak RSS. A last table divides time and memory by the lumitexel count, relative to
the smallest size: growth no faster than linear reads as ratios <= ~1. ``--evaluate`` sizes are
also relit under their held-out shots (the accuracy that a speed-up must not lose). The fit
benchmark's naive-baseline ratio (``bench_fit.py``'s per-cluster scipy fit and per-lumitexel
NNLS against the product kernels) is printed at the end on a subset.

No assertions: it prints figures and writes them as JSON (``OUT/scale.json``), with a
reference of the machine's speed before and after (:func:`machine_reference`: shared cores).

    python benchmarks/bench_scale.py                          # 512, 1024, 2048
    python benchmarks/bench_scale.py --sizes 512 1024 --evaluate 512
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

#: One stage line of ``svbrdf run``: ``   name: status   seconds s  figures``.
STAGE_LINE = re.compile(r"^\s*(\w+): (\S+)\s+([0-9.]+) s")


def child(*args: str) -> tuple[float, float, str]:
    """``svbrdf ARGS`` in a child process: (wall seconds, the child's peak RSS in GB, stdout)."""
    start = time.perf_counter()
    process = subprocess.Popen([sys.executable, "-m", "pipeline.cli", *args], cwd=ROOT,
                               stdout=subprocess.PIPE, text=True)
    output = process.stdout.read()
    _, status, usage = os.wait4(process.pid, 0)  # the child's own rusage, not the sum
    process.returncode = os.waitstatus_to_exitcode(status)
    if process.returncode != 0:
        raise SystemExit(f"svbrdf {' '.join(args)}: exit code {process.returncode}\n{output}")
    return time.perf_counter() - start, usage.ru_maxrss / 1024 ** 2, output


def synth(folder: Path, size: int) -> float:
    """Write the capture (once); seconds taken (0 when it was already there)."""
    if (folder / "capture.json").is_file():
        return 0.0
    seconds, _, _ = child("-q", "synth", str(folder), "--shape", "concave", "--materials", "5", "--shots", "24",
                          "--heldout", "4", "--width", str(size), "--height", str(size), "--supersampling", "1")
    return seconds


def run_size(size: int, out: Path, evaluate: bool) -> dict:
    capture = out / f"capture_{size}"
    synth_seconds = synth(capture, size)
    objects = out / f"run_{size}"
    seconds, peak, output = child("run", str(capture / "capture.json"), "-o", str(objects), "--materials", "5", "--force")
    stages = {m.group(1): float(m.group(3)) for m in map(STAGE_LINE.match, output.splitlines()) if m}
    folder = next(p for p in objects.iterdir() if (p / "report.json").is_file())
    report = json.loads((folder / "report.json").read_text())
    timings = json.loads((folder / "timings.json").read_text())
    row = {"size": size, "lumitexels": report["lumitexels"],
           "samples": round(report["lumitexels"] * report["samples_per_lumitexel"]),
           "run_seconds": round(seconds, 1), "peak_rss_gb": round(peak, 2), "stages": stages,
           "fit_timings": timings.get("fit", timings), "synth_seconds": round(synth_seconds, 1),
           "clusters": report["clusters"], "projection": report.get("projection")}
    if evaluate:
        _, _, _ = child("-q", "evaluate", str(folder), str(capture / "heldout.json"), "-o", str(out / f"eval_{size}"))
        row["relight_error"] = json.loads((out / f"eval_{size}" / "evaluate.json").read_text())["mean_relight_error"]
    print(f"{size}²: {row['lumitexels']:,} lumitexels, run {row['run_seconds']} s, peak {row['peak_rss_gb']} GB, "
          f"stages {stages}", flush=True)
    return row


def print_tables(rows: list[dict]) -> None:
    stages = sorted({s for r in rows for s in r["stages"]}, key=lambda s: list(rows[0]["stages"]).index(s)
                    if s in rows[0]["stages"] else 99)
    print(f"\n{'size':>6}{'lumitexels':>12}{'samples':>12}" + "".join(f"{s[:10]:>11}" for s in stages)
          + f"{'run s':>9}{'RSS GB':>8}{'relight':>9}")
    for r in rows:
        print(f"{r['size']:>6}{r['lumitexels']:>12,}{r['samples']:>12,}"
              + "".join(f"{r['stages'].get(s, float('nan')):>11.1f}" for s in stages)
              + f"{r['run_seconds']:>9.1f}{r['peak_rss_gb']:>8.2f}"
              + (f"{r['relight_error']:>9.4f}" if "relight_error" in r else f"{'-':>9}"))
    steps = list(dict.fromkeys(step for r in rows for step in r["fit_timings"]))  # every size's steps
    print(f"\nfit timings (s)\n{'size':>6}" + "".join(f"{s[:9]:>10}" for s in steps))
    for r in rows:
        print(f"{r['size']:>6}" + "".join(f"{float(r['fit_timings'].get(s, float('nan'))):>10.1f}" for s in steps))
    base = rows[0]
    print(f"\ngrowth per lumitexel, relative to {base['size']}² (<= ~1: no faster than linear)")
    print(f"{'size':>6}{'x lumitexels':>14}{'time/lt':>9}{'RSS/lt':>9}")
    for r in rows:
        scale = r["lumitexels"] / base["lumitexels"]
        print(f"{r['size']:>6}{scale:>14.2f}{r['run_seconds'] / base['run_seconds'] / scale:>9.2f}"
              f"{r['peak_rss_gb'] / base['peak_rss_gb'] / scale:>9.2f}")


def naive_ratio() -> None:
    """``bench_fit.py``'s naive baseline on 200 k lumitexels (its figures are printed)."""
    subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_fit.py"), "--lumitexels", "200000",
                    "--naive-subset", "5000"], cwd=ROOT, check=True)


def machine_reference(repeats: int = 50) -> dict:
    """Milliseconds of one fixed kernel (the fit objective with its gradient on 20 k synthetic
    lumitexels, ~180 k samples) on 1 and on 2 threads, printed beside the timings.

    This VM's cores are shared: the same code took 1.7x longer on some hours than on others, on
    every stage at once. The reference, taken just before the sizes run, says how fast the
    machine was then (idle here: ~12 ms on one thread, ~6 ms on two), so timings taken at
    different hours can be compared. The kernel is a frozen copy (:mod:`reference_kernel`), so
    the figure means the same however the product's kernels change; its result is checked
    against the product's objective."""
    import numba
    import numpy as np

    sys.path.insert(0, str(ROOT))
    from pipeline.brdf import fitting as ft
    from pipeline.brdf import synthetic

    import reference_kernel

    data = synthetic.make_lumitexels(3, 160, 125, samples=(7, 11), seed=0)
    offsets = ft._offsets(data.offsets)
    u, v, r = ft._arrays(data.u, data.v, ft.with_censored(data.r, np.zeros(len(data.r), bool)))
    sel = np.arange(len(offsets) - 1, dtype=np.int64)
    params = np.array([[[0.2, -0.9, 0.9, 30.0]] * 3])
    weights = np.ones((len(sel), 1))
    mat = ft.error_matrix(ft.DEFAULT_INTENSITY_WEIGHT)
    out = {"samples": int(offsets[-1])}
    threads = numba.get_num_threads()
    for count in sorted({1, min(2, threads), threads}):
        numba.set_num_threads(count)
        frozen = reference_kernel.objective_and_gradient(params, weights, sel, offsets, u, v, r, mat)  # compiled
        start = time.perf_counter()
        for _ in range(repeats):
            reference_kernel.objective_and_gradient(params, weights, sel, offsets, u, v, r, mat)
        out[f"ms_{count}_threads"] = round((time.perf_counter() - start) / repeats * 1e3, 2)
    numba.set_num_threads(threads)
    product = ft._combo_kernel(params, weights, sel, offsets, u, v, r, mat, True)
    if not (np.isclose(frozen[0], product[0], rtol=1e-12) and np.allclose(frozen[1], product[1], rtol=1e-10)):
        raise RuntimeError("the frozen reference kernel no longer computes the fit objective")
    print("machine reference (fit objective + gradient, " + f"{out['samples']:,} samples): "
          + ", ".join(f"{k.split('_')[1]} thread(s) {v} ms" for k, v in out.items() if k.startswith("ms_")), flush=True)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[512, 1024, 2048])
    parser.add_argument("--evaluate", type=int, nargs="*", default=[512, 2048], help="sizes to relight")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "bench_scale")
    parser.add_argument("--no-naive", action="store_true", help="skip the naive-baseline ratio")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    before = machine_reference()
    rows = [run_size(size, args.out, size in args.evaluate) for size in sorted(args.sizes)]
    print_tables(rows)
    after = machine_reference()
    for row in rows:
        row["machine_reference"] = {"before": before, "after": after}
    (args.out / "scale.json").write_text(json.dumps(rows, indent=1))
    if not args.no_naive:
        naive_ratio()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
