"""`svbrdf render` and `svbrdf synth` from the command line; `pipeline.reconstruct` / `ingest`."""
from __future__ import annotations

import json

from pxr import Sdf

import pipeline
from pipeline.api import ingest
from pipeline.cli import main
from pipeline.imageio import read_raw
from pipeline.runner import ObjectFolder


def test_synth_then_render_with_camera_file_and_light(tmp_path, capsys):
    assert main(["-q", "synth", str(tmp_path / "cap"), "--shape", "sphere", "--shots", "6", "--heldout", "0",
                 "--width", "48", "--height", "48", "--materials", "1", "--subdivisions", "2"]) == 0
    manifest = json.loads((tmp_path / "cap" / "capture.json").read_text())
    assert len(manifest["shots"]) == 6 and manifest["shots"][0]["camera"]["width"] == 48
    results = []
    interface = pipeline.reconstruct(tmp_path / "cap" / "capture.json", tmp_path / "out", preset="lightstage",
                                     fit={"materials": 1}, on_result=results.append)
    assert interface == tmp_path / "out" / manifest["name"] / f"{manifest['name']}.usda" and interface.is_file()
    assert [r["stage"] for r in results][:2] == ["capture", "mesh"] and results[-1]["stage"] == "asset"
    assert {r["status"] for r in results} <= {"ran", "not applicable"}
    fit = json.loads(ObjectFolder(interface.parent).layer_record("fit")["config"])
    assert fit["materials"] == 1 and fit["projection"] == "texture"  # the option and the preset
    camera_file = tmp_path / "camera.json"
    camera_file.write_text(json.dumps({"camera": manifest["shots"][2]["camera"]}))
    out = tmp_path / "render.exr"
    asset = tmp_path / "out" / manifest["name"]
    assert main(["-q", "render", str(asset), "--camera", str(camera_file), "--light", "point:0.3,0.2,0.4",
                 "--intensity", "0.3", "-o", str(out)]) == 0
    image, _ = read_raw(out)
    assert image.shape == (48, 48, 3) and image.max() > 0
    # a bad camera file is one clear error naming the key
    camera_file.write_text(json.dumps({"camera": {"width": 48}}))
    capsys.readouterr()
    assert main(["-q", "render", str(asset), "--camera", str(camera_file), "--light", "point:0,0,1", "-o", str(out)]) == 2
    assert "camera.height" in capsys.readouterr().err


def test_units_and_up_axis_reach_every_layer_from_the_stage_context(tmp_path, capsys):
    """The capture stage sets them from the manifest; later stages (run alone too) read them back."""
    assert main(["-q", "synth", str(tmp_path / "cap"), "--shape", "sphere", "--shots", "3", "--heldout", "0",
                 "--width", "32", "--height", "32", "--materials", "1", "--subdivisions", "1"]) == 0
    manifest = tmp_path / "cap" / "capture.json"
    data = json.loads(manifest.read_text())
    manifest.write_text(json.dumps({**data, "units": "millimeters"}))
    interface = ingest(manifest, tmp_path / "out", up_axis="Y")
    assert main(["-q", "meshprep", str(interface.parent)]) == 0
    for name in ("capture.usda", "mesh.usda", "meshprep.usda", "payload.usda", interface.name):
        layer = Sdf.Layer.OpenAsAnonymous(str(interface.parent / name))
        assert layer.pseudoRoot.GetInfo("metersPerUnit") == 0.001, name
        assert layer.pseudoRoot.GetInfo("upAxis") == "Y", name
