"""The capture rig: provenance of the asset, off in the published interface, reachable with ``rig = on``.

A user who imports ``<name>.usda`` (Blender, usdview, a layout) must get geometry and looks only:
the rig's cameras and lights would light their scene (Blender renders came out 5-24x too
bright). The pipeline itself (stages, ``svbrdf inspect``) still reads the shots.
"""
from __future__ import annotations

import numpy as np
import pytest
from pxr import Usd, UsdGeom, UsdLux

from pipeline import usdio
from pipeline.cli import main
from pipeline.manifest import load_manifest
from pipeline.runner import ObjectFolder, run_stage
from pipeline.synth import SynthConfig, write_capture

SHOTS = 5


@pytest.fixture(scope="module")
def ingested(tmp_path_factory):
    """A small synthetic capture, ingested (capture + mesh layers, interface, payload)."""
    root = tmp_path_factory.mktemp("rig")
    config = SynthConfig(shape="sphere", width=32, height=32, shots=SHOTS, heldout=1, supersampling=1,
                         truth_points=100, noise=0.0)
    manifest = write_capture(root / "capture", config)
    assert main(["-q", "ingest", str(manifest), "-o", str(root / "out")]) == 0
    capture = load_manifest(manifest)
    return ObjectFolder(root / "out" / capture.name), capture


def _cameras_and_lights(stage: Usd.Stage) -> tuple[int, int]:
    """Cameras and lights on the stage: every prim (inactive, abstract, instance proxies too)."""
    prims = list(Usd.PrimRange.Stage(stage, Usd.TraverseInstanceProxies(Usd.PrimAllPrimsPredicate)))
    assert prims, "empty stage"
    return (sum(p.IsA(UsdGeom.Camera) for p in prims),
            sum(p.HasAPI(UsdLux.LightAPI) or p.IsA(UsdLux.BoundableLightBase) or p.IsA(UsdLux.NonboundableLightBase)
                for p in prims))


def _assert_shots_equal_manifest(shots, capture) -> None:
    assert [s.index for s in shots] == [s.index for s in capture.shots]
    for read, original in zip(shots, capture.shots):
        np.testing.assert_allclose(read.camera.world_to_camera, original.camera.world_to_camera, atol=1e-9)
        np.testing.assert_allclose([read.camera.fx, read.camera.fy, read.camera.cx, read.camera.cy],
                                   [original.camera.fx, original.camera.fy, original.camera.cx, original.camera.cy],
                                   rtol=1e-6)
        assert (read.camera.width, read.camera.height) == (original.camera.width, original.camera.height)
        assert read.light.kind == original.light.kind
        np.testing.assert_allclose(read.light.position, original.light.position, atol=1e-9)
        np.testing.assert_allclose(read.light.intensity, original.light.intensity, rtol=1e-6)
        assert read.image == original.image


def test_published_interface_carries_no_cameras_or_lights(ingested):
    folder, _ = ingested
    stage = Usd.Stage.Open(str(folder.interface))  # what an importer opens
    assert _cameras_and_lights(stage) == (0, 0)
    assert stage.GetPrimAtPath(usdio.mesh_path(folder.name)).IsA(UsdGeom.Mesh)
    variants = stage.GetDefaultPrim().GetVariantSets()
    assert variants.GetNames() == [usdio.RIG_VARIANT_SET]
    assert variants.GetVariantSet(usdio.RIG_VARIANT_SET).GetVariantNames() == [usdio.RIG_OFF, usdio.RIG_ON]
    assert variants.GetVariantSelection(usdio.RIG_VARIANT_SET) == usdio.RIG_OFF
    with pytest.raises(FileNotFoundError, match="switched off.*rig"):
        usdio.read_shots(stage)
    assert _cameras_and_lights(folder.open_stage(rig=False)) == (0, 0)


def test_rig_variant_on_brings_back_every_shot(ingested):
    folder, capture = ingested
    # As a user does it (usdview's variant menu, or Python): select rig = on.
    stage = Usd.Stage.Open(str(folder.interface))
    stage.GetDefaultPrim().GetVariantSet(usdio.RIG_VARIANT_SET).SetVariantSelection(usdio.RIG_ON)
    assert _cameras_and_lights(stage) == (SHOTS, SHOTS)
    _assert_shots_equal_manifest(usdio.read_shots(stage), capture)
    # The pipeline's own way, which leaves the files unchanged (session layer).
    before = folder.interface.read_bytes()
    stage = folder.open_stage()
    assert _cameras_and_lights(stage) == (SHOTS, SHOTS)
    _assert_shots_equal_manifest(usdio.read_shots(stage), capture)
    assert usdio.capture_settings(stage)["color_space"] == capture.color_space
    assert folder.interface.read_bytes() == before


def test_stages_and_inspect_still_read_the_rig(ingested, capsys):
    folder, capture = ingested
    # A stage's input composes the stage layers directly, without the interface's variant: the
    # hdr stage reads every shot to decide whether it applies (it would raise without the rig).
    assert run_stage(folder, "hdr")["status"] == "not applicable"
    capsys.readouterr()
    assert main(["inspect", str(folder.path)]) == 0
    assert f"shots      {SHOTS}  (32x32)" in capsys.readouterr().out
