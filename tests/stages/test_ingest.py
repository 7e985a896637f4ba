"""Ingest (capture + mesh layers) on both shared captures and on a bracketed capture."""
from __future__ import annotations

import json

import numpy as np
from pxr import Usd, UsdGeom, UsdLux

from pipeline import usdio
from pipeline.cli import main
from pipeline.imageio import convert_colour, read_linear, write_image
from pipeline.manifest import load_manifest


def test_ingest_blob_cameras_lights_and_mesh(blob_dir, tmp_path, capsys):
    assert main(["-q", "ingest", str(blob_dir / "capture.json"), "-o", str(tmp_path)]) == 0
    stage = Usd.Stage.Open(str(tmp_path / "blob" / "blob.usda"))
    capture = load_manifest(blob_dir / "capture.json")
    shots = usdio.read_shots(stage)
    assert len(shots) == 24
    for original, read in zip(capture.shots, shots):
        np.testing.assert_allclose(read.camera.world_to_camera, original.camera.world_to_camera, atol=1e-9)
        np.testing.assert_allclose([read.camera.fx, read.camera.cx], [original.camera.fx, original.camera.cx], rtol=1e-6)
        np.testing.assert_allclose(read.light.position, original.light.position, atol=1e-9)
        np.testing.assert_allclose(read.light.intensity, original.light.intensity, rtol=1e-6)
        assert read.image == original.image
    light = stage.GetPrimAtPath("/blob/Rig/shot_000/Light")
    assert light.IsA(UsdLux.SphereLight)
    assert UsdLux.SphereLight(light).GetTreatAsPointAttr().Get() and UsdLux.SphereLight(light).GetRadiusAttr().Get() == 0
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/blob/Geom/Mesh"))
    assert len(mesh.GetNormalsAttr().Get()) == 40962
    extent = np.array(mesh.GetExtentAttr().Get())
    assert extent.shape == (2, 3) and np.all(extent[1] > extent[0])
    assert main(["inspect", str(tmp_path / "blob")]) == 0
    assert "24  (512x512)" in capsys.readouterr().out


def test_ingest_ball_directional_lights(ball_dir, tmp_path, capsys):
    assert main(["-q", "ingest", str(ball_dir / "capture.json"), "-o", str(tmp_path)]) == 0
    stage = Usd.Stage.Open(str(tmp_path / "diligent_ball" / "diligent_ball.usda"))
    capture = load_manifest(ball_dir / "capture.json")
    shots = usdio.read_shots(stage)
    assert stage.GetPrimAtPath("/diligent_ball/Rig/shot_000/Light").IsA(UsdLux.DistantLight)
    for original, read in zip(capture.shots, shots):
        np.testing.assert_allclose(read.light.direction, original.light.direction, atol=1e-6)
        np.testing.assert_allclose(read.light.intensity, original.light.intensity, rtol=1e-6)
    assert main(["inspect", str(tmp_path / "diligent_ball")]) == 0
    assert "directional" in capsys.readouterr().out


def test_ingest_bracketed_capture(small_capture, tmp_path, capsys):
    """Exposure brackets as 8-bit sRGB PNGs: recorded on the camera prims with their exposures."""
    data = json.loads(small_capture.read_text())
    folder = small_capture.parent
    for index, shot in enumerate(data["shots"]):
        linear, _ = read_linear(folder / shot.pop("image"), "lin_rec709")
        brackets = []
        for k, exposure in enumerate((1.0, 16.0, 256.0)):
            encoded = np.clip(convert_colour(linear * exposure, "lin_rec709", "srgb_tx"), 0, 1)
            name = f"images/shot{index}_e{k}.png"
            write_image(folder / name, np.round(encoded * 255).astype(np.uint8), "uint8")
            brackets.append({"image": name, "exposure": exposure})
        shot["brackets"] = brackets
    data["color_space"] = "srgb_tx"
    small_capture.write_text(json.dumps(data))
    assert main(["-q", "ingest", str(small_capture), "-o", str(tmp_path / "out")]) == 0
    stage = Usd.Stage.Open(str(tmp_path / "out" / "blob" / "blob.usda"))
    shots = usdio.read_shots(stage)
    assert [b.exposure for b in shots[1].brackets] == [1.0, 16.0, 256.0]
    assert shots[1].brackets[2].image == (folder / "images" / "shot1_e2.png").resolve()
    assert usdio.capture_settings(stage)["color_space"] == "srgb_tx"
    capsys.readouterr()
    assert main(["inspect", str(tmp_path / "out" / "blob")]) == 0
    assert "3 bracketed" in capsys.readouterr().out
