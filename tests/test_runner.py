"""The stage contract: skip when up to date, --force, atomic writes, a killed stage leaves the last state."""
from __future__ import annotations

import gc
import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from pxr import Usd, UsdValidation

from pipeline.cli import main
from pipeline.geometry.mesh import load_mesh
from pipeline import runner
from pipeline.runner import ObjectFolder, config_to_dict


def _ingest(manifest, out, *extra):
    return main(["-q", "ingest", str(manifest), "-o", str(out), *extra])


def _name(manifest) -> str:
    return json.loads(manifest.read_text())["name"]


def test_ingest_writes_asset_structure(small_capture, tmp_path):
    assert _ingest(small_capture, tmp_path) == 0
    name = _name(small_capture)
    folder = ObjectFolder(tmp_path / name)
    stage = Usd.Stage.Open(str(folder.interface))
    assert stage.GetDefaultPrim().GetPath() == f"/{name}"
    assert Usd.ModelAPI(stage.GetDefaultPrim()).GetKind() == "component"
    assert stage.GetMetadata("metersPerUnit") == 1.0 and stage.GetMetadata("upAxis") == "Z"
    payload = Usd.Stage.Open(str(folder.path / "payload.usda")).GetRootLayer()
    assert payload.subLayerPaths == ["./mesh.usda", "./capture.usda"]
    assert stage.GetPrimAtPath(f"/{name}/Geom/Mesh").IsA("Mesh") or stage.GetPrimAtPath(f"/{name}/Geom/Mesh")
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    assert [e.GetMessage() for e in errors] == []


def test_rerun_skips_and_force_redoes(small_capture, tmp_path, capsys):
    assert _ingest(small_capture, tmp_path) == 0
    folder = ObjectFolder(tmp_path / _name(small_capture))
    before = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in folder.path.glob("*.usda")}
    capsys.readouterr()
    assert _ingest(small_capture, tmp_path) == 0
    assert capsys.readouterr().out.count("skipped") == 2
    after = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in folder.path.glob("*.usda")}
    assert after["capture.usda"] == before["capture.usda"] and after["mesh.usda"] == before["mesh.usda"]
    assert _ingest(small_capture, tmp_path, "--force") == 0
    out = capsys.readouterr().out
    assert out.count(" ran ") == 2
    # same input, same bytes
    assert (folder.path / "capture.usda").read_bytes() == before["capture.usda"][1]


def test_changed_input_reruns(small_capture, tmp_path, capsys):
    assert _ingest(small_capture, tmp_path) == 0
    data = json.loads(small_capture.read_text())
    data["shots"][0]["light"]["position"][0] += 0.01
    small_capture.write_text(json.dumps(data))
    capsys.readouterr()
    assert _ingest(small_capture, tmp_path) == 0
    out = capsys.readouterr().out
    assert "capture:" in out and " ran " in out.splitlines()[0]
    # mesh depends on capture's digest, so it reruns too (data flows one way)
    assert " ran " in out.splitlines()[1]


def test_killed_stage_leaves_previous_state(small_capture, tmp_path):
    assert _ingest(small_capture, tmp_path) == 0
    folder = ObjectFolder(tmp_path / _name(small_capture))
    before = {p.name: p.read_bytes() for p in folder.path.glob("*.usda")}
    # A real SIGKILL in the middle of the mesh stage, after it has written part of its output.
    script = textwrap.dedent(f"""
        import os, signal
        import numpy as np
        import pipeline
        from pipeline.runner import ObjectFolder, run_stage
        from pipeline.stages import mesh
        original = mesh.run
        def dying_run(ctx, config):
            original(ctx, config)
            np.save(ctx.output_dir() / "half.npy", np.zeros(10))
            ctx.layer.Export(str(ctx.folder.layer("mesh")) + ".partial")
            os.kill(os.getpid(), signal.SIGKILL)
        mesh.run = dying_run
        run_stage(ObjectFolder(__import__("pathlib").Path({str(folder.path)!r})), "mesh", force=True)
    """)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True)
    assert result.returncode == -9
    after = {p.name: p.read_bytes() for p in folder.path.glob("*.usda")}
    assert after == before, "the previous layers must be intact"
    assert not (folder.path / "data" / "mesh" / "half.npy").exists()
    # the next run trusts the intact previous state (up to date), and cleans the debris
    assert _ingest(small_capture, tmp_path) == 0
    assert not list(folder.path.glob(".staging-*"))
    stage = Usd.Stage.Open(str(folder.interface))
    vertices = load_mesh(small_capture.parent / "mesh.ply").vertices
    assert len(stage.GetPrimAtPath(f"/{folder.name}/Geom/Mesh").GetAttribute("points").Get()) == len(vertices)


def test_data_folder_with_wrong_digest_is_not_trusted(small_capture, tmp_path, capsys):
    assert _ingest(small_capture, tmp_path) == 0
    folder = ObjectFolder(tmp_path / _name(small_capture))
    marker = folder.path / "data" / "mesh" / ".digest"
    marker.write_text("something else\n")
    capsys.readouterr()
    assert _ingest(small_capture, tmp_path) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "skipped" in lines[0] and " ran " in lines[1]


def test_inspect_summarises(small_capture, tmp_path, capsys):
    assert _ingest(small_capture, tmp_path) == 0
    capsys.readouterr()
    assert main(["inspect", str(tmp_path / _name(small_capture))]) == 0
    out = capsys.readouterr().out
    triangles = len(load_mesh(small_capture.parent / "mesh.ply").faces)
    assert "shots      3" in out and "point" in out and f"{triangles} triangles" in out
    assert "capture     done" in out and "lumitexels  -" in out


def test_stage_on_missing_object_folder_fails_clearly(tmp_path, capsys):
    assert main(["mesh", str(tmp_path / "nothing")]) == 2
    assert "run `svbrdf ingest` first" in capsys.readouterr().err


def test_execution_fields_stay_out_of_the_digest_and_the_record():
    """Fields that cannot change a result (workers, batch sizes) must not re-run a moved folder."""
    import dataclasses

    from pipeline.runner import compute_digest, config_to_dict, execution_field, is_execution_field
    from pipeline.stages import lumitexels

    base = lumitexels.Config()
    digest = compute_digest(lumitexels, base, [{"digest": "upstream"}], "")
    for change in ({"workers": base.workers + 3}, {"chunk": 1234}):
        assert compute_digest(lumitexels, dataclasses.replace(base, **change), [{"digest": "upstream"}], "") == digest
    assert compute_digest(lumitexels, dataclasses.replace(base, grazing_cos=0.1), [{"digest": "upstream"}], "") != digest
    marked = {f.name for f in dataclasses.fields(lumitexels.Config) if is_execution_field(f)}
    assert marked == {"workers", "chunk"}

    @dataclasses.dataclass(frozen=True)
    class Toy:
        size: int = 1
        """Changes the result."""
        threads: int = execution_field(4)
        """Does not."""

    assert config_to_dict(Toy()) == {"size": 1, "threads": 4}
    assert config_to_dict(Toy(), execution=False) == {"size": 1}


def test_numpy_scalars_in_a_config_are_plain_numbers_in_record_and_digest():
    """A config built from numpy numbers (they pass validation) must be recorded as JSON and
    digest like the same config built from Python numbers."""
    from pipeline.brdf.materials import MaterialFitConfig

    numpy_config = MaterialFitConfig(materials=np.int64(3), tau=np.float32(0.25))
    plain_config = MaterialFitConfig(materials=3, tau=0.25)
    assert json.dumps(config_to_dict(numpy_config)) == json.dumps(config_to_dict(plain_config))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc_trim")
def test_release_freed_memory_returns_a_freed_heap_to_the_system(resident_mb):
    before = resident_mb("RssAnon")
    blocks = [bytes(2000) + bytes([i % 256]) for i in range(100_000)]  # ~200 MB of malloc'ed blocks
    held = blocks[::1000]  # a few survivors, as a stage's results are
    del blocks
    gc.collect()
    freed_but_resident = resident_mb("RssAnon")
    assert runner.release_freed_memory()
    after = resident_mb("RssAnon")
    assert after < before + 50, (before, freed_but_resident, after)  # glibc held ~200 MB freed: released
    assert len(held) == 100
