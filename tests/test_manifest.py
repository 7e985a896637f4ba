"""Capture manifest v1: every class of bad input gives one clear error naming file, shot and key,
a non-zero exit, and nothing written."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.geometry.mesh import load_mesh
from pipeline.imageio import image_info
from pipeline.manifest import ManifestError, load_manifest
from pipeline.synth import write_ply


def _edit(manifest, change):
    data = json.loads(manifest.read_text())
    change(data)
    manifest.write_text(json.dumps(data))
    return manifest


def _ingest_fails(manifest, tmp_path, capsys, *expected):
    out = tmp_path / "out"
    code = main(["-q", "ingest", str(manifest), "-o", str(out)])
    err = capsys.readouterr().err
    assert code != 0
    assert str(manifest.name) in err
    for text in expected:
        assert text in err, err
    assert not out.exists() or not any(out.rglob("*")), "nothing may be written when validation fails"
    return err


def test_valid_manifest_loads(small_capture):
    capture = load_manifest(small_capture)
    assert capture.name == "synth_blob" and len(capture.shots) == 3
    assert capture.shots[0].light.kind == "point"
    np.testing.assert_allclose(capture.shots[0].light.intensity, [0.30, 0.29, 0.27])


def test_missing_key_names_shot_and_key(small_capture, tmp_path, capsys):
    _edit(small_capture, lambda d: d["shots"][1]["camera"].pop("fx"))
    _ingest_fails(small_capture, tmp_path, capsys, "shots[1].camera.fx", "missing")


def test_missing_top_level_key(small_capture, tmp_path, capsys):
    _edit(small_capture, lambda d: d.pop("color_space"))
    _ingest_fails(small_capture, tmp_path, capsys, "color_space", "missing")


def test_wrong_type(small_capture, tmp_path, capsys):
    _edit(small_capture, lambda d: d["shots"][2]["camera"].__setitem__("width", "512"))
    _ingest_fails(small_capture, tmp_path, capsys, "shots[2].camera.width", "integer")


def test_non_finite_number(small_capture, tmp_path, capsys):
    cx = json.loads(small_capture.read_text())["shots"][0]["camera"]["cx"]
    text = small_capture.read_text().replace(f'"cx": {json.dumps(cx)}', '"cx": NaN', 1)
    assert "NaN" in text  # JSON has no NaN: only a text edit can write one
    small_capture.write_text(text)
    _ingest_fails(small_capture, tmp_path, capsys, "shots[0].camera.cx", "non-finite")


def test_rotation_not_orthonormal(small_capture, tmp_path, capsys):
    _edit(small_capture, lambda d: d["shots"][1]["camera"]["world_to_camera"][0].__setitem__(0, 0.9))
    _ingest_fails(small_capture, tmp_path, capsys, "shots[1].camera.world_to_camera", "orthonormal")


def test_image_missing(small_capture, tmp_path, capsys):
    (small_capture.parent / "images" / "train_001.exr").unlink()
    _ingest_fails(small_capture, tmp_path, capsys, "shots[1].image", "not found")


def test_image_unreadable(small_capture, tmp_path, capsys):
    (small_capture.parent / "images" / "train_002.exr").write_bytes(b"not an image at all")
    _ingest_fails(small_capture, tmp_path, capsys, "shots[2].image", "cannot read")


def _truncate(path, fraction=0.6):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])


def test_truncated_images_refused_naming_every_one(small_capture, tmp_path, capsys):
    """A truncated EXR keeps a readable header, so only decoding finds it; every bad file, a
    single image or one exposure of a bracketed shot, is named with its key in one error."""
    images = small_capture.parent / "images"
    shutil.copy(images / "train_000.exr", images / "train_000_long.exr")

    def bracket(d):
        d["shots"][0].pop("image")
        d["shots"][0]["brackets"] = [{"image": "images/train_000.exr", "exposure": 1.0},
                                     {"image": "images/train_000_long.exr", "exposure": 4.0}]
    _edit(small_capture, bracket)
    _truncate(images / "train_000_long.exr")
    _truncate(images / "train_002.exr")
    assert (image_info(images / "train_002.exr").width, image_info(images / "train_002.exr").height) == (64, 64)
    with pytest.raises(ManifestError) as info:
        load_manifest(small_capture)
    problems = info.value.problems
    assert len(problems) == 2, problems
    assert "shots[0].brackets[1].image" in problems[0] and "train_000_long.exr" in problems[0]
    assert "shots[2].image" in problems[1] and "train_002.exr" in problems[1]
    assert all("cannot decode" in p and "\n" not in p for p in problems)
    _ingest_fails(small_capture, tmp_path, capsys, "shots[0].brackets[1].image", "shots[2].image")


def test_image_size_mismatch(small_capture, tmp_path, capsys):
    height = json.loads(small_capture.read_text())["shots"][0]["camera"]["height"]
    _edit(small_capture, lambda d: d["shots"][0]["camera"].__setitem__("width", 500))
    _ingest_fails(small_capture, tmp_path, capsys, "shots[0].image", f"500x{height}")


def test_mesh_missing(small_capture, tmp_path, capsys):
    (small_capture.parent / "mesh.ply").unlink()
    _ingest_fails(small_capture, tmp_path, capsys, "mesh", "not found")


def test_mesh_without_triangles(small_capture, tmp_path, capsys):
    (small_capture.parent / "mesh.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 0\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n")
    _ingest_fails(small_capture, tmp_path, capsys, "mesh", "no triangles")


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_mesh_non_finite_vertex_refused_naming_it(small_capture, tmp_path, capsys, value):
    """pymeshlab's reader drops such a vertex and its faces silently; ingest names it."""
    path = small_capture.parent / "mesh.ply"
    mesh = load_mesh(path)
    vertices = mesh.vertices.copy()
    vertices[1234, 2] = value
    write_ply(path, vertices, mesh.faces, mesh.normals)
    _ingest_fails(small_capture, tmp_path, capsys, "mesh", "mesh.ply", "vertex 1234 = [",
                  f"{value}]", "NaN or infinite")


def test_mesh_non_finite_normal_refused(small_capture, tmp_path, capsys):
    path = small_capture.parent / "mesh.ply"
    mesh = load_mesh(path)
    normals = mesh.normals.copy()
    normals[42] = np.nan
    write_ply(path, mesh.vertices, mesh.faces, normals)
    _ingest_fails(small_capture, tmp_path, capsys, "mesh", "normal 42 = [nan, nan, nan]")


def test_obj_mesh_face_out_of_range_refused(small_capture, tmp_path, capsys):
    """pymeshlab drops an OBJ face whose index points past the vertices; ingest names it."""
    mesh = load_mesh(small_capture.parent / "mesh.ply")
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in mesh.vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in mesh.faces]
    lines[len(mesh.vertices) + 5] = f"f 1 2 {len(mesh.vertices) + 7}"
    (small_capture.parent / "mesh.obj").write_text("\n".join(lines) + "\n")
    _edit(small_capture, lambda d: d.__setitem__("mesh", "mesh.obj"))
    _ingest_fails(small_capture, tmp_path, capsys, "mesh", "mesh.obj", "face 5 (line",
                  f"vertex {len(mesh.vertices) + 7} of {len(mesh.vertices)}")


def test_path_leaving_folder_refused_unless_allowed(small_capture, tmp_path, capsys):
    outside = tmp_path / "elsewhere.exr"
    shutil.copy(small_capture.parent / "images" / "train_000.exr", outside)
    _edit(small_capture, lambda d: d["shots"][0].__setitem__("image", "../elsewhere.exr"))
    _ingest_fails(small_capture, tmp_path, capsys, "shots[0].image", "leaves the manifest's folder")
    assert load_manifest(small_capture, allow_outside_paths=True).shots[0].image == outside.resolve()


def test_every_problem_reported_at_once(small_capture):
    def change(d):
        d["shots"][0]["camera"].pop("fy")
        d["shots"][2]["light"]["position"] = [0, 0, "x"]
    _edit(small_capture, change)
    with pytest.raises(ManifestError) as info:
        load_manifest(small_capture)
    assert len(info.value.problems) == 2
    assert any("shots[0].camera.fy" in p for p in info.value.problems)
    assert any("shots[2].light.position[2]" in p for p in info.value.problems)


def test_not_json(small_capture, tmp_path, capsys):
    small_capture.write_text("{ this is not json")
    _ingest_fails(small_capture, tmp_path, capsys, "not valid JSON")


def test_light_intensity_override_and_default(small_capture):
    def change(d):
        d["light_intensity"] = [0.30, 0.29, 0.27]  # the manifest's default ...
        for shot in d["shots"]:
            shot["light"].pop("intensity")
        d["shots"][1]["light"]["intensity"] = [1, 2, 3]  # ... and one shot's override
    _edit(small_capture, change)
    capture = load_manifest(small_capture)
    np.testing.assert_allclose(capture.shots[1].light.intensity, [1, 2, 3])
    np.testing.assert_allclose(capture.shots[0].light.intensity, [0.30, 0.29, 0.27])


def test_flash_is_a_point_light_at_its_offset_in_the_camera_frame(small_capture, tmp_path, capsys):
    """A flash 5 cm right of and 2 cm above the lens: world position = camera centre + 0.05 x the
    camera's right axis - 0.02 x its down axis (a wrong frame, R instead of R^T or a missing t,
    lands elsewhere)."""
    _edit(small_capture, lambda d: [shot.__setitem__("light", {"flash": [0.05, -0.02, 0.0], "intensity": [1, 1, 1]})
                                    for shot in d["shots"]])
    capture = load_manifest(small_capture)
    for shot in capture.shots:
        rotation = shot.camera.world_to_camera[:3, :3]  # rows: the camera's right, down, forward axes in world
        expected = shot.camera.centre + 0.05 * rotation[0] - 0.02 * rotation[1]
        assert shot.light.kind == "point"
        np.testing.assert_allclose(shot.light.position, expected, atol=1e-12)
        np.testing.assert_allclose(shot.light.flash, [0.05, -0.02, 0.0])
    _edit(small_capture, lambda d: d["shots"][1].__setitem__("light", {"flash": [0.05, 0.0], "position": [0, 0, 1]}))
    _ingest_fails(small_capture, tmp_path, capsys, "shots[1].light", "'flash'")


def test_synthetic_flash_capture_round_trips_its_flash(synthetic, tmp_path):
    from pipeline.synth import CAMERA_DISTANCE, FLASH_OFFSET, SynthConfig

    manifest = synthetic(SynthConfig(shots=3, heldout=1, width=32, height=32, light="flash", subdivisions=2))
    assert all("flash" in shot["light"] for shot in json.loads(manifest.read_text())["shots"])
    for shot in load_manifest(manifest).shots:
        distance = np.linalg.norm(shot.light.position - shot.camera.centre)
        assert distance == pytest.approx(np.linalg.norm(FLASH_OFFSET) * CAMERA_DISTANCE)
        above = shot.camera.world_to_camera[:3, :3] @ (shot.light.position - shot.camera.centre)
        np.testing.assert_allclose(above, np.asarray(FLASH_OFFSET) * CAMERA_DISTANCE, atol=1e-12)
