"""``svbrdf batch``: five objects on a two-worker LocalCluster, end to end: a first batch
killed (SIGKILL to its process group) half-way, a second one that finishes without re-running a
committed stage, the good objects as ``svbrdf run`` makes them (byte for byte), broken captures
reported by name with ingest's own messages, a third run that redoes nothing, the summary
files; and a stage process over its worker's memory limit killed and reported."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.imageio import write_image
from pipeline.runner import ObjectFolder
from pipeline.synth import SynthConfig

pytest.importorskip("distributed")

#: Small objects: the batch's machinery is under test, not the fit.
OBJECT = SynthConfig(shape="blob", shots=6, heldout=1, width=48, height=48, supersampling=1, truth_points=500)


def _object(synthetic, folder: Path, name: str, seed: int) -> Path:
    source = synthetic(SynthConfig(**{**OBJECT.__dict__, "seed": seed})).parent
    shutil.copytree(source, folder / name)
    for manifest in ("capture.json", "heldout.json"):
        data = json.loads((folder / name / manifest).read_text())
        data["name"] = name
        (folder / name / manifest).write_text(json.dumps(data))
    return folder / name / "capture.json"


def _ingest_error(manifest: Path, out: Path, capsys) -> str:
    capsys.readouterr()
    assert main(["-q", "ingest", str(manifest), "-o", str(out)]) == 2
    return capsys.readouterr().err.strip().removeprefix("error: ")


@pytest.mark.e2e
def test_batch_runs_objects_isolates_failures_and_resumes(tmp_path, synthetic, capsys):
    captures = tmp_path / "captures"
    good = [_object(synthetic, captures, f"object_{k}", seed) for k, seed in enumerate((0, 1))]
    no_mesh = _object(synthetic, captures, "no_mesh", 0)
    data = json.loads(no_mesh.read_text())
    data["mesh"] = "gone.ply"
    no_mesh.write_text(json.dumps(data))
    truncated = _object(synthetic, captures, "truncated", 1)
    image = truncated.parent / json.loads(truncated.read_text())["shots"][2]["image"]
    image.write_bytes(image.read_bytes()[: image.stat().st_size // 2])
    wrong_size = _object(synthetic, captures, "wrong_size", 0)
    image = wrong_size.parent / json.loads(wrong_size.read_text())["shots"][1]["image"]
    write_image(image, np.ones((40, 48, 3), np.float32), "float")
    expected = {m.parent.name: _ingest_error(m, tmp_path / "ingest", capsys) for m in (no_mesh, truncated, wrong_size)}

    out = tmp_path / "out"
    committed = _kill_half_way(captures, out, [m.parent.name for m in good])
    assert committed, "the batch was killed before it committed a stage"
    assert main(["batch", str(captures), "-o", str(out), "--workers", "2"]) == 1
    err = capsys.readouterr().err
    summary = json.loads((out / "batch.json").read_text())
    status = {Path(o["manifest"]).parent.name: o for o in summary["objects"]}
    assert summary["failed"] == 3 and len(status) == 5
    for name, message in expected.items():
        assert status[name]["status"] == "failed" and status[name]["error"] == message
        assert f"failed: {name}: {message.splitlines()[0]}" in err
    for manifest in good:
        item = status[manifest.parent.name]
        assert item["status"] == "ok", item["error"]
        assert item["stages"]["fit"] == "ran" and item["relight_error"] < 1.0
        assert item["seconds"] > 0 and {"ingest", "fit", "finish"} <= set(item["timings"])
        assert (out / manifest.parent.name / "report.html").is_file()
    index = (out / "index.html").read_text()
    assert "object_0" in index and "no_mesh" in index and "report.html" in index

    # What the killed batch had committed was not run again (nor its layer rewritten).
    for (name, stage), mtime in committed.items():
        assert status[name]["stages"][stage] == "skipped", (name, stage)
        assert (out / name / f"{stage}.usda").stat().st_mtime_ns == mtime, (name, stage)
    assert any(s == "ran" for o in good for s in status[o.parent.name]["stages"].values())

    # The same objects alone through `svbrdf run`: the same bytes.
    assert main(["-q", "run", str(good[0]), "-o", str(tmp_path / "alone")]) == 0
    assert not ObjectFolder(tmp_path / "alone" / "object_0").differing_outputs(ObjectFolder(out / "object_0"))

    # Again: every stage of the good objects is up to date.
    assert main(["-q", "batch", str(captures), "-o", str(out), "--workers", "2"]) == 1
    again = {Path(o["manifest"]).parent.name: o for o in json.loads((out / "batch.json").read_text())["objects"]}
    for manifest in good:
        ran = [stage for stage, s in again[manifest.parent.name]["stages"].items() if s == "ran"]
        assert ran == [], ran


def _committed(out: Path, names: list[str]) -> dict:
    """{(object, stage): mtime_ns} of the committed stage layers of objects ``names``."""
    folders = [ObjectFolder(out / name) for name in names if (out / name).is_dir()]
    return {(f.name, stage): mtime for f in folders for stage, mtime in f.committed_layers().items()}


def _kill_half_way(captures: Path, out: Path, names: list[str]) -> dict:
    """Start ``svbrdf batch`` in a process group of its own, SIGKILL the group (client,
    scheduler, nannies, workers, stage children) once the good objects have committed about
    half their stages, and return what was committed then."""
    batch = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "-q", "batch", str(captures), "-o", str(out),
                              "--workers", "2"], start_new_session=True,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while batch.poll() is None and len(_committed(out, names)) < 3 * len(names) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert batch.poll() is None, "the batch ended before it could be killed half-way"
    os.killpg(batch.pid, signal.SIGKILL)
    batch.wait()
    return _committed(out, names)


def test_find_captures_takes_manifests_object_folders_and_folders_of_them(tmp_path):
    from pipeline.batch import BatchError, find_captures

    for name in ("a", "b"):
        (tmp_path / "many" / name).mkdir(parents=True)
        (tmp_path / "many" / name / "capture.json").write_text("{}")
    (tmp_path / "one").mkdir()
    (tmp_path / "one" / "capture.json").write_text("{}")
    (tmp_path / "x.json").write_text("{}")
    found = find_captures([tmp_path / "many", tmp_path / "one", tmp_path / "x.json", tmp_path / "one"])
    assert [p.relative_to(tmp_path).as_posix() for p in found] == [
        "many/a/capture.json", "many/b/capture.json", "one/capture.json", "x.json"]
    with pytest.raises(BatchError, match="empty"):
        (tmp_path / "empty").mkdir()
        find_captures([tmp_path / "empty"])


def test_two_captures_of_one_name_cannot_share_its_folder(tmp_path):
    from pipeline.batch import _duplicate_names

    paths = []
    for folder, name in (("a", "pot"), ("b", "vase"), ("c", "pot")):
        (tmp_path / folder).mkdir()
        paths.append(tmp_path / folder / "capture.json")
        paths[-1].write_text(json.dumps({"name": name}))
    (tmp_path / "d").mkdir()
    paths.append(tmp_path / "d" / "capture.json")
    paths[-1].write_text("not json")  # left to ingest, which names the problem
    duplicates = _duplicate_names(paths)
    assert list(duplicates) == [paths[2]] and "'pot'" in duplicates[paths[2]] and str(paths[0]) in duplicates[paths[2]]


def test_a_stage_child_over_the_memory_limit_is_killed_and_the_next_task_gets_a_new_one():
    import dask
    import psutil

    from pipeline.batch import MainThreadExecutor, MemoryLimitExceeded

    # The limit is the worker's (here: this process's memory counts): room for ~400 MB more.
    fraction = float(dask.config.get("distributed.worker.memory.terminate"))
    executor = MainThreadExecutor(int((psutil.Process().memory_info().rss + 400e6) / fraction))
    try:
        with pytest.raises(MemoryLimitExceeded, match="killed at the memory limit"):
            executor.submit(np.ones, 250_000_000).result(timeout=120)  # 2 GB
        assert executor.submit(sum, [1, 2]).result(timeout=120) == 3
        small = executor.submit(np.ones, 1000).result(timeout=120)  # under the limit: untouched
        assert small.shape == (1000,)
    finally:
        executor.shutdown()


@pytest.mark.parametrize("preset", [None, "seed", "sparse", "lightstage"])
def test_every_preset_becomes_stage_flags_that_read_back_the_same(preset):
    from pipeline.api import stage_configs
    from pipeline.openjd import job_template
    from pipeline.runner import available_stages

    openjd = pytest.importorskip("openjd.model")
    configs = stage_configs(preset, fit={"materials": 3}, lumitexels={"density": 0.5})
    template = job_template(configs, available_stages())  # stage_flags raises on a value it cannot carry
    openjd.decode_job_template(template=template)
    steps = {step["name"]: step for step in template["steps"]}
    assert list(steps)[0] == "ingest" and list(steps)[-1] == "report"
    assert steps["fit"]["dependencies"] == [{"dependsOn": "lumitexels"}]
    args = steps["fit"]["script"]["actions"]["onRun"]["args"]
    assert args[args.index("--materials") + 1] == "3"


@pytest.mark.e2e
def test_an_openjd_bundle_run_by_openjd_makes_what_svbrdf_run_makes(tmp_path, synthetic, capsys):
    openjd = Path(sys.executable).with_name("openjd")
    if not openjd.is_file():
        pytest.skip("openjd-cli is not installed (the dev extra)")
    manifest = _object(synthetic, tmp_path / "captures", "farmed", 3)
    options = ["--materials", "2", "--preset", "sparse"]
    assert main(["batch", str(manifest), "-o", str(tmp_path / "out"), "--emit-openjd", str(tmp_path / "jobs"),
                 "--openjd-svbrdf", str(Path(sys.executable).with_name("svbrdf")), *options]) == 0
    bundle = tmp_path / "jobs" / "farmed"
    assert {p.name for p in bundle.iterdir()} == {"template.json", "parameter_values.json", "parameters.json"}
    assert not (tmp_path / "out").exists()  # nothing ran
    subprocess.run([str(openjd), "run", str(bundle / "template.json"), "-p", f"file://{bundle / 'parameters.json'}",
                    "--step", "report", "--run-dependencies"], check=True, capture_output=True)
    assert (tmp_path / "out" / "farmed" / "report.html").is_file()
    assert main(["-q", "run", str(manifest), "-o", str(tmp_path / "alone"), *options]) == 0
    alone = ObjectFolder(tmp_path / "alone" / "farmed")
    assert (alone.path / "maps").is_dir() and (alone.path / "data").is_dir()
    assert not alone.differing_outputs(ObjectFolder(tmp_path / "out" / "farmed"))
