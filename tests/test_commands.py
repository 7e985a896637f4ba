"""`svbrdf render` and `svbrdf synth` from the command line."""
from __future__ import annotations

import json

import numpy as np

from pipeline.cli import main
from pipeline.imageio import read_raw


def test_synth_then_render_with_camera_file_and_light(tmp_path, capsys):
    assert main(["-q", "synth", str(tmp_path / "cap"), "--shape", "sphere", "--shots", "6", "--heldout", "0",
                 "--width", "48", "--height", "48", "--materials", "1", "--subdivisions", "2"]) == 0
    manifest = json.loads((tmp_path / "cap" / "capture.json").read_text())
    assert len(manifest["shots"]) == 6 and manifest["shots"][0]["camera"]["width"] == 48
    assert main(["-q", "run", str(tmp_path / "cap" / "capture.json"), "-o", str(tmp_path / "out"),
                 "--fit-materials", "1"]) == 0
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
