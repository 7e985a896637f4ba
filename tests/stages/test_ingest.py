"""Ingest (capture + mesh layers) on synthetic captures: point lights, directional lights, brackets."""
from __future__ import annotations

import json

import numpy as np
from pxr import UsdGeom, UsdLux

from pipeline import usdio
from pipeline.cli import main
from pipeline.geometry.mesh import load_mesh
from pipeline.imageio import convert_colour, read_linear, write_image
from pipeline.manifest import load_manifest
from pipeline.runner import ObjectFolder
from pipeline.synth import SynthConfig

#: A small sphere under directional lights (the DiLiGenT kind of rig), written by ``synthetic``.
DIRECTIONAL = SynthConfig(shape="sphere", light="directional", shots=4, heldout=0, width=64, height=64,
                          supersampling=1, truth_points=1000)


def test_ingest_point_light_cameras_lights_and_mesh(synthetic_capture, tmp_path, capsys):
    assert main(["-q", "ingest", str(synthetic_capture), "-o", str(tmp_path)]) == 0
    capture = load_manifest(synthetic_capture)
    name = capture.name
    stage = ObjectFolder(tmp_path / name).open_stage()  # rig on
    shots = usdio.read_shots(stage)
    assert len(shots) == len(capture.shots) > 1
    for original, read in zip(capture.shots, shots):
        np.testing.assert_allclose(read.camera.world_to_camera, original.camera.world_to_camera, atol=1e-9)
        np.testing.assert_allclose([read.camera.fx, read.camera.cx], [original.camera.fx, original.camera.cx], rtol=1e-6)
        np.testing.assert_allclose(read.light.position, original.light.position, atol=1e-9)
        np.testing.assert_allclose(read.light.intensity, original.light.intensity, rtol=1e-6)
        assert read.image == original.image
    light = stage.GetPrimAtPath(f"/{name}/Rig/shot_000/Light")
    assert light.IsA(UsdLux.SphereLight)
    assert UsdLux.SphereLight(light).GetTreatAsPointAttr().Get() and UsdLux.SphereLight(light).GetRadiusAttr().Get() == 0
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(f"/{name}/Geom/Mesh"))
    assert len(mesh.GetNormalsAttr().Get()) == len(load_mesh(capture.mesh).vertices)
    extent = np.array(mesh.GetExtentAttr().Get())
    assert extent.shape == (2, 3) and np.all(extent[1] > extent[0])
    assert main(["inspect", str(tmp_path / name)]) == 0
    camera = capture.shots[0].camera
    assert f"{len(shots)}  ({camera.width}x{camera.height})" in capsys.readouterr().out


def test_ingest_directional_lights(synthetic, tmp_path, capsys):
    manifest = synthetic(DIRECTIONAL)
    assert main(["-q", "ingest", str(manifest), "-o", str(tmp_path)]) == 0
    capture = load_manifest(manifest)
    stage = ObjectFolder(tmp_path / capture.name).open_stage()
    shots = usdio.read_shots(stage)
    assert stage.GetPrimAtPath(f"/{capture.name}/Rig/shot_000/Light").IsA(UsdLux.DistantLight)
    assert len(shots) == len(capture.shots)
    for original, read in zip(capture.shots, shots):
        assert read.light.kind == "directional"
        np.testing.assert_allclose(read.light.direction, original.light.direction, atol=1e-6)
        np.testing.assert_allclose(read.light.intensity, original.light.intensity, rtol=1e-6)
    assert main(["inspect", str(tmp_path / capture.name)]) == 0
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
    name = data["name"]
    stage = ObjectFolder(tmp_path / "out" / name).open_stage()
    shots = usdio.read_shots(stage)
    assert [b.exposure for b in shots[1].brackets] == [1.0, 16.0, 256.0]
    assert shots[1].brackets[2].image == (folder / "images" / "shot1_e2.png").resolve()
    assert usdio.capture_settings(stage)["color_space"] == "srgb_tx"
    capsys.readouterr()
    assert main(["inspect", str(tmp_path / "out" / name)]) == 0
    assert "3 bracketed" in capsys.readouterr().out
