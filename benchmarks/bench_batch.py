"""``svbrdf batch`` on a LocalCluster: speed, resuming after a kill, and the memory limit (issue 18).

Writes ``--objects`` small synthetic captures (``svbrdf synth`` at reduced resolution and
views, each with its own seed and name) and runs one ``svbrdf run`` process per capture, one
after the other, as a studio script would: the reference. Then, as ``--checks`` asks:

- ``speed``: one ``svbrdf batch`` over all of them, timed against the loop (issue 18: faster on
  the 2-core machine), and the outputs compared byte for byte.
- ``kill``: for each fraction of ``--kill-at`` (default 30 % and 70 % of the stages committed),
  a batch into a fresh folder is killed (SIGKILL to its whole process group: client, scheduler,
  nannies, workers, stage children) and run again. Prints how many stages had been committed
  at the kill, how many the second run ran, how many committed stages it re-ran (their layers
  rewritten or reported "ran": must be 0), and whether ``maps/`` and ``data/`` equal the loop's.
- ``memory``: the objects plus one larger capture under ``--memory-limit`` per worker, too
  little for the larger one only: it must be killed, retried once and reported, and every other
  object must finish.

Prints figures, no assertions::

    python benchmarks/bench_batch.py [--objects 100] [--out DIR] [--workers N]
        [--checks speed kill memory] [--kill-at 0.3 0.7] [--memory-limit 1.2GB]
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.synth import SynthConfig, write_capture  # noqa: E402

SMALL = dict(shape="blob", shots=8, heldout=1, width=64, height=64, supersampling=1, truth_points=500)
#: The capture the memory check gives too little memory (~1.9 GB peak alone, the small ones ~0.5 GB).
LARGE = dict(SMALL, shots=16, width=384, height=384)
SVBRDF = [sys.executable, "-m", "pipeline.cli", "-q"]


def make_capture(folder: Path, name: str, seed: int, **settings) -> Path:
    manifest = write_capture(folder / name, SynthConfig(**settings, seed=seed))
    for file in ("capture.json", "heldout.json"):
        data = json.loads((manifest.parent / file).read_text())
        data["name"] = name
        (manifest.parent / file).write_text(json.dumps(data))
    return manifest


def same_bytes(a: Path, b: Path) -> bool:
    from pipeline.runner import ObjectFolder

    return not ObjectFolder(a).differing_outputs(ObjectFolder(b))


def committed_layers(out: Path) -> dict:
    """{(object, stage): the layer's mtime_ns} of every committed stage layer under ``out``."""
    from pipeline.runner import ObjectFolder

    folders = sorted(p for p in out.iterdir() if p.is_dir()) if out.is_dir() else []
    return {(folder.name, stage): mtime for folder in folders
            for stage, mtime in ObjectFolder(folder).committed_layers().items()}


def batch_command(captures: Path, out: Path, workers: int | None, *extra: str) -> list[str]:
    return SVBRDF + ["batch", str(captures), "-o", str(out)] + (["--workers", str(workers)] if workers else []) + list(extra)


def check_speed(args, captures: Path, manifests: list[Path], sequential: float) -> None:
    start = time.perf_counter()
    code = subprocess.run(batch_command(captures, args.out / "batch", args.workers)).returncode
    batch = time.perf_counter() - start
    identical = all(same_bytes(args.out / "sequential" / m.parent.name, args.out / "batch" / m.parent.name)
                    for m in manifests)
    print(f"speed: {len(manifests)} objects: sequential svbrdf run {sequential:.1f} s "
          f"({sequential / len(manifests):.1f} s each), batch {batch:.1f} s (exit {code}); "
          f"batch / sequential {batch / sequential:.2f}; outputs byte-identical: {identical}")
    print("       (the batch also evaluates every object on its heldout.json and writes report.html; the loop does not)")


def _survivors(group: int, wait: float = 10.0) -> list[int]:
    """Processes of the killed group still alive (not zombies) after up to ``wait`` seconds."""
    import psutil

    deadline = time.monotonic() + wait
    while True:
        alive = []
        for process in psutil.process_iter(["pid", "status"]):
            try:
                if os.getpgid(process.pid) == group and process.info["status"] != psutil.STATUS_ZOMBIE:
                    alive.append(process.pid)
            except (ProcessLookupError, PermissionError):
                pass
        if not alive or time.monotonic() > deadline:
            return alive
        time.sleep(0.2)


def check_kill(args, captures: Path, manifests: list[Path], fraction: float) -> None:
    out = args.out / f"killed_{round(fraction * 100)}"
    total = len(committed_layers(args.out / "sequential"))
    batch = subprocess.Popen(batch_command(captures, out, args.workers), start_new_session=True,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while batch.poll() is None and len(committed_layers(out)) < fraction * total:
        time.sleep(0.05)
    os.killpg(batch.pid, signal.SIGKILL)
    batch.wait()
    survivors = _survivors(batch.pid)
    before = committed_layers(out)
    code = subprocess.run(batch_command(captures, out, args.workers), capture_output=True).returncode
    after = committed_layers(out)
    statuses = {(Path(o["manifest"]).parent.name, stage): status
                for o in json.loads((out / "batch.json").read_text())["objects"] for stage, status in o["stages"].items()}
    ran = sum(status == "ran" for status in statuses.values())
    rerun = sum(statuses.get(key) == "ran" or after.get(key) != mtime for key, mtime in before.items())
    identical = all(same_bytes(args.out / "sequential" / m.parent.name, out / m.parent.name) for m in manifests)
    print(f"kill at {fraction:.0%}: {len(before)} of {total} stages committed when killed "
          f"(processes left: {len(survivors)}); the second run (exit {code}) ran {ran}, "
          f"finished {len(after)} of {total}; committed stages re-run: {rerun}; "
          f"maps/ and data/ byte-identical to the loop's: {identical}")


def check_memory(args, captures: Path, manifests: list[Path]) -> None:
    large = make_capture(captures, "large_object", 1000, **LARGE)
    out = args.out / "memory"
    start = time.perf_counter()
    run = subprocess.run(batch_command(captures, out, args.workers, "--memory-limit", args.memory_limit),
                         capture_output=True, text=True)
    seconds = time.perf_counter() - start
    objects = {Path(o["manifest"]).parent.name: o for o in json.loads((out / "batch.json").read_text())["objects"]}
    others = [objects[m.parent.name]["status"] for m in manifests]
    large.parent.rename(large.parent.with_name(".large_object"))  # out of the other checks' way
    print(f"memory: {len(manifests)} objects + 1 larger under --memory-limit {args.memory_limit} per worker: "
          f"exit {run.returncode} in {seconds:.1f} s; the larger: {objects['large_object']['status']} "
          f"({objects['large_object']['error']}); the others: {others.count('ok')} ok, "
          f"{len(others) - others.count('ok')} failed")
    (out / "batch.log").write_text(run.stderr)
    kills = sum("batch: killed at the memory limit" in line for line in run.stderr.splitlines())
    print(f"        stage processes killed at the limit: {kills} (the task and its one retry); log: {out / 'batch.log'}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", type=int, default=100)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--checks", nargs="+", default=["speed", "kill", "memory"], choices=["speed", "kill", "memory"])
    parser.add_argument("--kill-at", type=float, nargs="+", default=[0.3, 0.7])
    parser.add_argument("--memory-limit", default="1.2GB")
    args = parser.parse_args()
    args.out = (args.out or Path(tempfile.mkdtemp(prefix="bench_batch_"))).resolve()
    captures = args.out / "captures"
    manifests = [make_capture(captures, f"object_{k:03d}", k, **SMALL) for k in range(args.objects)]
    start = time.perf_counter()
    for manifest in manifests:
        subprocess.run(SVBRDF + ["run", str(manifest), "-o", str(args.out / "sequential")], check=True,
                       stdout=subprocess.DEVNULL)
    sequential = time.perf_counter() - start
    if "speed" in args.checks:
        check_speed(args, captures, manifests, sequential)
    if "kill" in args.checks:
        for fraction in args.kill_at:
            check_kill(args, captures, manifests, fraction)
    if "memory" in args.checks:
        check_memory(args, captures, manifests)
