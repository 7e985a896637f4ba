"""The conventions that every radiometric number depends on: cameras, pixel centres, st, frames."""
from __future__ import annotations

import numpy as np
from pxr import Usd, UsdGeom

from pipeline import conventions, usdio
from pipeline.cli import main
from pipeline.geometry.mesh import load_mesh
from pipeline.imageio import read_linear
from pipeline.manifest import load_manifest
from pipeline.runner import ObjectFolder


def test_pixel_centres_are_at_half():
    centres = conventions.pixel_centres(4, 3)
    assert centres.shape == (3, 4, 2)
    np.testing.assert_array_equal(centres[0, 0], [0.5, 0.5])
    np.testing.assert_array_equal(centres[2, 3], [3.5, 2.5])


def test_project_and_camera_rays_are_inverse():
    rng = np.random.default_rng(0)
    K = conventions.intrinsic_matrix(800.0, 790.0, 320.3, 240.7)
    angle = 0.3
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    w2c = np.eye(4)
    w2c[:3, :3], w2c[:3, 3] = R, [0.1, -0.2, 2.0]
    for distortion in (None, [0.1, -0.05, 0.001, -0.002, 0.01]):
        pixels = rng.uniform([0, 0], [640, 480], size=(100, 2))
        origins, dirs = conventions.camera_rays(pixels, K, w2c, distortion)
        points = origins + dirs * rng.uniform(1, 3, size=(100, 1))
        back, depth = conventions.project(points, K, w2c, distortion)
        np.testing.assert_allclose(back, pixels, atol=1e-6)
        assert np.all(depth > 0)


def test_principal_point_ray_is_optical_axis():
    K = conventions.intrinsic_matrix(500.0, 500.0, 64.0, 48.0)
    _, direction = conventions.camera_rays(np.array([[64.0, 48.0]]), K, np.eye(4))
    np.testing.assert_allclose(direction[0], [0, 0, 1], atol=1e-12)
    # +y is down in the image: the pixel below the centre looks towards camera +y.
    _, below = conventions.camera_rays(np.array([[64.0, 60.0]]), K, np.eye(4))
    assert below[0, 1] > 0


def test_st_lower_left_is_last_row():
    st = conventions.texel_to_st(np.array([0, 7]), np.array([0, 3]), 8, 4)
    np.testing.assert_allclose(st[0], [0.5 / 8, 1 - 0.5 / 4])  # top-left texel: t near 1
    np.testing.assert_allclose(st[1], [7.5 / 8, 0.5 / 4])      # bottom-right texel: t near 0
    back = conventions.st_to_texel(st, 8, 4)
    np.testing.assert_allclose(back, [[0.5, 0.5], [7.5, 3.5]])


def test_shading_frames_orthonormal_right_handed():
    rng = np.random.default_rng(1)
    n = rng.normal(size=(1000, 3))
    n[:3] = [[0, 0, 1], [0, 0, -1], [1, 0, 0]]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    frames = conventions.shading_frames(n)
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", frames, frames), np.broadcast_to(np.eye(3), (1000, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(frames), 1.0, atol=1e-12)
    np.testing.assert_allclose(conventions.to_local(n, frames), np.tile([0, 0, 1.0], (1000, 1)), atol=1e-12)


def test_inverse_square_falloff_and_directional():
    points = np.array([[0.0, 0, 0], [0, 0, 1]])
    to_light, falloff, distance = conventions.incident_light(points, light_position=[0, 0, 3])
    np.testing.assert_allclose(falloff, [1 / 9, 1 / 4])
    np.testing.assert_allclose(to_light, [[0, 0, 1], [0, 0, 1]])
    to_light, falloff, distance = conventions.incident_light(points, light_direction=[0, 0, 2])
    np.testing.assert_allclose(falloff, 1.0)
    assert np.all(np.isinf(distance))


def test_usd_lens_round_trip():
    lens = conventions.usd_camera_lens(1000.0, 1010.0, 300.2, 250.7, 640, 480)
    back = conventions.pinhole_from_usd_lens(lens["focalLength"], lens["horizontalAperture"], lens["verticalAperture"],
                                             lens["horizontalApertureOffset"], lens["verticalApertureOffset"], 640, 480)
    np.testing.assert_allclose(back, [1000.0, 1010.0, 300.2, 250.7])


# --------------------------------------------------------------------------- through the USD camera prims
def _project_with_gf_camera(prim, points):
    """Project world points with USD's own camera model (Gf.Frustum), not with conventions.py."""
    camera = UsdGeom.Camera(prim).GetCamera(Usd.TimeCode.Default())
    frustum = camera.frustum
    matrix = frustum.ComputeViewMatrix() * frustum.ComputeProjectionMatrix()
    m = np.array(matrix, dtype=np.float64)
    homogeneous = np.c_[points, np.ones(len(points))] @ m
    ndc = homogeneous[:, :3] / homogeneous[:, 3:4]
    width, height = prim.GetAttribute("svbrdf:width").Get(), prim.GetAttribute("svbrdf:height").Get()
    # NDC x, y in [-1, 1] over the aperture window; image rows go down.
    u = (ndc[:, 0] + 1) / 2 * width
    v = (1 - ndc[:, 1]) / 2 * height
    return np.stack([u, v], axis=1)


def _ingested(capture_json, tmp_path):
    assert main(["-q", "ingest", str(capture_json), "-o", str(tmp_path)]) == 0
    capture = load_manifest(capture_json)
    stage = ObjectFolder(tmp_path / capture.name).open_stage()  # the interface with the rig on
    return capture, stage


def _front_lit_vertices(mesh, camera, light):
    centre = camera.centre
    to_eye = centre - mesh.vertices
    to_eye /= np.linalg.norm(to_eye, axis=1, keepdims=True)
    to_light, _, _ = conventions.incident_light(mesh.vertices, light.position, light.direction)
    cos_v = np.einsum("ij,ij->i", mesh.normals, to_eye)
    cos_l = np.einsum("ij,ij->i", mesh.normals, to_light)
    return (cos_v > 0.3) & (cos_l > 0.3)


def test_usd_cameras_project_vertices_onto_lit_pixels(synthetic_capture, tmp_path):
    capture, stage = _ingested(synthetic_capture, tmp_path)
    mesh = load_mesh(capture.mesh)
    rig = stage.GetPrimAtPath(usdio.rig_path(capture.name))
    for shot in capture.shots:
        prim = rig.GetChild(shot.name)
        pixels = _project_with_gf_camera(prim, mesh.vertices)
        expected, _ = conventions.project(mesh.vertices, shot.camera.K, shot.camera.world_to_camera)
        # USD's frustum agrees with the COLMAP pinhole to a tiny fraction of a pixel
        np.testing.assert_allclose(pixels, expected, atol=2e-3)
        image, _ = read_linear(shot.image, capture.color_space)
        lit = image.sum(axis=2) > 1e-3
        keep = _front_lit_vertices(mesh, shot.camera, shot.light)
        cols, rows = np.floor(pixels[keep]).astype(int).T
        inside = (cols >= 0) & (cols < shot.camera.width) & (rows >= 0) & (rows < shot.camera.height)
        assert inside.mean() > 0.999
        hit = lit[rows[inside], cols[inside]]
        # a few front-lit vertices sit in cast shadows of the blob's bumps
        assert hit.mean() > 0.98, f"{shot.name}: only {hit.mean():.3f} of front-lit vertices land on lit pixels"


def test_usd_cameras_project_vertices_inside_ball_mask(ball_dir, tmp_path):
    capture, stage = _ingested(ball_dir / "capture.json", tmp_path)
    mesh = load_mesh(capture.mesh)
    shot = capture.shots[0]
    mask = np.zeros((shot.camera.height, shot.camera.width), bool)
    for other in capture.shots[::4]:
        image, _ = read_linear(other.image, capture.color_space)
        mask |= image.sum(axis=2) > 1e-3
    prim = stage.GetPrimAtPath(usdio.rig_path(capture.name)).GetChild(shot.name)
    pixels = _project_with_gf_camera(prim, mesh.vertices)
    to_eye = shot.camera.centre - mesh.vertices
    facing = np.einsum("ij,ij->i", mesh.normals, to_eye / np.linalg.norm(to_eye, axis=1, keepdims=True)) > 0.2
    cols, rows = np.floor(pixels[facing]).astype(int).T
    assert mask[rows, cols].mean() > 0.995
    # and the mask's centroid matches the projected sphere centre to a fraction of a pixel
    rows_m, cols_m = np.nonzero(mask)
    centre = _project_with_gf_camera(prim, mesh.vertices.mean(axis=0, keepdims=True))[0]
    assert abs(cols_m.mean() + 0.5 - centre[0]) < 0.75 and abs(rows_m.mean() + 0.5 - centre[1]) < 0.75
