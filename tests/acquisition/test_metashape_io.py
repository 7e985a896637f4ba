"""Metashape camera XML in and out of manifest v1: round trips through a chunk transform."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.acquisition import metashape_io as mio
from pipeline.cli import main
from pipeline.manifest import load_manifest

from test_colmap_io import assert_same_cameras, capture  # noqa: F401  (the fixture: distortion, off-centre principal points)

#: world_from_chunk of the exported chunk (Metashape's chunk transform).
CHUNK = {"scale": 0.37, "rotation": [0.7, -0.2, 0.5, 0.3], "translation": [12.0, -4.0, 1.5]}


@pytest.mark.parametrize("chunk", [None, CHUNK])
def test_metashape_round_trip_gives_the_same_cameras_and_pixels(capture, tmp_path, chunk):  # noqa: F811
    original = load_manifest(capture, allow_outside_paths=True)
    xml = mio.write_metashape(original, tmp_path / "cameras.xml", world_from_chunk=chunk)
    text = xml.read_text()
    assert "<cx>" in text and "<b1>" in text and ("<scale" in text)
    out = tmp_path / "capture.json"
    assert main(["import", "metashape", str(xml), "--images", str(original.shots[0].image.parent), "--mesh",
                 str(original.mesh), "--lights", str(capture), "-o", str(out), "--allow-outside-paths"]) == 0
    assert_same_cameras(original, load_manifest(out, allow_outside_paths=True))


def test_metashape_conventions_by_hand(tmp_path, capture):  # noqa: F811
    """One camera written by hand as Metashape writes it: cx/cy from the image centre, fx = f + b1,
    P1/P2 swapped against OpenCV, camera-to-chunk transform; disabled and unaligned cameras skipped."""
    original = load_manifest(capture, allow_outside_paths=True)
    name = original.shots[0].image.stem
    xml = tmp_path / "cameras.xml"
    xml.write_text(f"""<?xml version="1.0" encoding="UTF-8"?>
<document version="1.5.0"><chunk label="c" enabled="true">
 <sensors><sensor id="0" label="s" type="frame"><resolution width="{original.shots[0].camera.width}"
   height="{original.shots[0].camera.height}"/>
  <calibration type="frame" class="adjusted"><f>200</f><cx>3</cx><cy>-2</cy><b1>1.5</b1>
   <k1>0.1</k1><p1>0.01</p1><p2>0.02</p2></calibration></sensor></sensors>
 <cameras>
  <camera id="0" sensor_id="0" label="{name}"><transform>1 0 0 0  0 -1 0 0  0 0 -1 2  0 0 0 1</transform></camera>
  <camera id="1" sensor_id="0" label="{name}" enabled="false"><transform>1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1</transform></camera>
  <camera id="2" sensor_id="0" label="{name}"/>
 </cameras></chunk></document>""")
    imported = mio.read_metashape(xml, original.shots[0].image.parent, original.mesh, {"*": {"position": [0, 0, 3]}},
                                  tmp_path / "capture.json")
    (shot,) = imported.manifest["shots"]
    camera = shot["camera"]
    w, h = original.shots[0].camera.width, original.shots[0].camera.height
    assert (camera["fx"], camera["fy"], camera["cx"], camera["cy"]) == (201.5, 200.0, w / 2 + 3, h / 2 - 2)
    assert camera["distortion"] == [0.1, 0.0, 0.02, 0.01, 0.0]
    # camera at z = 2 looking down -z (camera-to-chunk flips y and z): world origin 2 in front
    np.testing.assert_allclose(camera["world_to_camera"], [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 2], [0, 0, 0, 1]])
    assert [reason for _, reason in imported.skipped] == ["disabled", "not aligned (no transform)"]


def test_unsupported_metashape_terms_are_refused_by_name(tmp_path, capture):  # noqa: F811
    original = load_manifest(capture, allow_outside_paths=True)
    xml = mio.write_metashape(original, tmp_path / "cameras.xml")
    xml.write_text(xml.read_text().replace("<k1>", "<k4>0.001</k4><k1>", 1))
    with pytest.raises(mio.CaptureImportError, match="k4 = 0.001 cannot be carried"):
        mio.read_metashape(xml, original.shots[0].image.parent, original.mesh, {"*": {"position": [0, 0, 3]}},
                           tmp_path / "capture.json")
