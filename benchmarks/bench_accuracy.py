"""Accuracy across captures: does the asset look right under light nobody photographed?

For every capture under ``../shared/captures/`` that has a ``heldout.json``, runs ``svbrdf run``
(in a child process, so its time and peak memory are its own) and ``svbrdf evaluate`` with the
defaults and, where ``truth.npz`` names the materials, with the true |M|. Prints one table:

    capture, setting, clusters, purity per true material (fraction of its surface in clusters it
    dominates), relighting error, PSNR, worst brightness ratios (max / 99.9th percentile of the
    render against the photograph: fireflies and blotches), the capture's noise floor and
    oracle (``oracles.json``), run time and peak RSS.

and writes the same as JSON (``--json``, default ``out/bench_accuracy/accuracy.json``). No
assertions: it prints figures. A change of a default must not make any row worse.

    python benchmarks/bench_accuracy.py                       # every shared capture, both settings
    python benchmarks/bench_accuracy.py --captures gourd blob --settings auto
    python benchmarks/bench_accuracy.py --run-option=--lobes=auto   # extra options to `run` (--preset seed, ...)
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SHARED_CAPTURES = ROOT.parent / "shared" / "captures"


def svbrdf(*args: str) -> tuple[float, float]:
    """Run ``svbrdf ARGS`` in a child process; (wall seconds, peak RSS of the child in GB)."""
    start = time.perf_counter()
    child = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "-q", *args], cwd=ROOT)
    _, status, usage = os.wait4(child.pid, 0)  # the child's own rusage (peak RSS), not the sum
    code = os.waitstatus_to_exitcode(status)
    child.returncode = code  # reaped here: tell Popen so it does not wait again
    if code != 0:
        raise SystemExit(f"svbrdf {' '.join(args)}: exit code {code}")
    return time.perf_counter() - start, usage.ru_maxrss / 1024 ** 2


def true_material_count(capture: Path) -> int | None:
    truth = capture / "truth.npz"
    if not truth.is_file():
        return None
    return int(len(np.load(truth)["material_names"]))


def purity(folder: Path, truth_file: Path) -> dict[str, float]:
    """Per true material, the fraction of its surface in clusters it dominates
    (:func:`pipeline.evaluate.material_purity`)."""
    from pipeline.evaluate import material_purity

    return material_purity(folder, truth_file)


def oracle_figures(capture: Path) -> tuple[float | None, str | None, float | None]:
    """(floor, oracle name, oracle) from ``oracles.json``; the oracle is the first non-exact entry."""
    path = capture / "oracles.json"
    if not path.is_file():
        return None, None, None
    data = json.loads(path.read_text())
    floor = data.get("exact", {}).get("mean")
    for key, value in data.items():
        if key not in ("exact", "metric") and isinstance(value, dict) and "mean" in value:
            return floor, key, value["mean"]
    return floor, None, None


def run_case(capture: Path, setting: str, materials: int | None, out: Path, extra: list[str]) -> dict:
    manifest = json.loads((capture / "capture.json").read_text())
    name = manifest["name"]
    case_out = out / f"{capture.name}-{setting}"
    options = ["--materials", str(materials)] if materials else []
    seconds, peak = svbrdf("run", str(capture / "capture.json"), "-o", str(case_out / "assets"), *options, *extra)
    folder = case_out / "assets" / name
    svbrdf("evaluate", str(folder), str(capture / "heldout.json"), "-o", str(case_out / "eval"))
    evaluation = json.loads((case_out / "eval" / "evaluate.json").read_text())
    report = json.loads((folder / "report.json").read_text())
    floor, oracle_name, oracle = oracle_figures(capture)
    return {
        "capture": capture.name, "setting": setting, "materials": materials,
        "clusters": report["clusters"], "lobes": report.get("lobes"), "projection": report.get("projection"),
        "purity": purity(folder, capture / "truth.npz") if (capture / "truth.npz").is_file() else {},
        "relight_error": evaluation["mean_relight_error"], "psnr": evaluation["mean_psnr"],
        "per_shot": [s["relight_error"] for s in evaluation["shots"]],
        "brightness_ratio_max": max(s["brightness_ratio_max"] for s in evaluation["shots"]),
        "brightness_ratio_p999": max(s["brightness_ratio_p999"] for s in evaluation["shots"]),
        "floor": floor, "oracle_name": oracle_name, "oracle": oracle,
        "run_seconds": round(seconds, 1), "peak_rss_gb": round(peak, 2),
        "fit_seconds": _fit_seconds(folder),
    }


def _fit_seconds(folder: Path) -> float | None:
    """The fit stage's total from ``timings.json`` (timings stay out of report.json: same bytes)."""
    path = folder / "timings.json"
    if not path.is_file():
        return None
    timings = json.loads(path.read_text())
    timings = timings.get("fit", timings)
    return round(float(timings.get("total", sum(v for v in timings.values() if isinstance(v, (int, float))))), 1)


def _fmt(value, digits=3) -> str:
    return "-" if value is None else f"{value:.{digits}f}" if isinstance(value, float) else str(value)


def print_table(rows: list[dict]) -> None:
    print(f"\n{'capture':<14}{'setting':<9}{'clus':>5} {'purity (min: per material)':<40}{'relight':>8}"
          f"{'PSNR':>6}{'max×':>9}{'p99.9×':>7}{'floor':>7}{'oracle':>7}{'run s':>7}{'RSS GB':>7}")
    for row in rows:
        values = list(row["purity"].values())
        text = (f"{min(values):.3f}: " + " ".join(f"{v:.2f}" for v in values)) if values else "-"
        print(f"{row['capture']:<14}{row['setting']:<9}{row['clusters']:>5} {text:<40}{row['relight_error']:>8.3f}"
              f"{row['psnr']:>6.1f}{row['brightness_ratio_max']:>9.2f}{row['brightness_ratio_p999']:>7.2f}"
              f"{_fmt(row['floor']):>7}{_fmt(row['oracle']):>7}{row['run_seconds']:>7.0f}{row['peak_rss_gb']:>7.2f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--captures", nargs="*", help="capture folder names (default: every one with heldout.json)")
    parser.add_argument("--settings", nargs="*", default=["auto", "true"], choices=["auto", "true"],
                        help="auto: the defaults (automatic |M|); true: |M| from truth.npz")
    parser.add_argument("--shared-captures", type=Path, default=SHARED_CAPTURES, help="folder of captures")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "bench_accuracy")
    parser.add_argument("--json", type=Path, help="where to write the table (default OUT/accuracy.json)")
    parser.add_argument("--run-option", action="append", default=[], help="extra option for `svbrdf run`")
    args = parser.parse_args(argv)
    captures = sorted(p for p in args.shared_captures.iterdir() if (p / "heldout.json").is_file()) \
        if args.shared_captures.is_dir() else []
    if args.captures:
        captures = [p for p in captures if p.name in args.captures]
    if not captures:
        raise SystemExit(f"no captures with heldout.json under {args.shared_captures}")
    rows = []
    for capture in captures:
        for setting in args.settings:
            materials = true_material_count(capture) if setting == "true" else None
            if setting == "true" and materials is None:
                continue
            print(f"{capture.name} ({setting}) ...", flush=True)
            rows.append(run_case(capture, setting, materials, args.out, args.run_option))
            print_table(rows[-1:])
    print_table(rows)
    path = args.json or args.out / "accuracy.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(rows, indent=1))
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
