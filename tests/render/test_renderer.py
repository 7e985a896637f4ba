"""Renderer: round trip against a direct evaluation, supersampling, cameras and radiometry."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from asset_writer import INDEX_SIZE, S_SPLIT, T_SPLIT, known_cluster, known_weights, mesh_transform, sphere_asset
from pipeline import conventions
from pipeline.brdf import lafortune
from pipeline.geometry.mesh import face_normals, interpolate, load_mesh
from pipeline.geometry.raycast import RayCaster
from pipeline.imageio import read_linear
from pipeline.manifest import Camera, Light, load_manifest
from pipeline.render.asset import load_asset
from pipeline.render.renderer import Geometry, render, render_surface
from pipeline.synth import look_at


def _shot(kind: str, size: int = 96):
    target = np.array([0.01, -0.02, 0.03])
    eye = target + np.array([0.3, 0.1, 0.12])
    camera = Camera(size, size, 2.0 * size, 2.0 * size, size / 2, size / 2, look_at(eye, target))
    light_pos = eye + np.array([0.0, 0.12, 0.08])
    if kind == "point":
        return camera, Light("point", np.array([0.3, 0.29, 0.27]), position=light_pos)
    return camera, Light("directional", np.array([1.0, 0.9, 0.8]), direction=(light_pos - target) / np.linalg.norm(light_pos - target))


def _direct(local, transform, camera, light):
    """The known SVBRDF evaluated at the pixel-centre hits, without USD or textures."""
    world = local["points"] @ transform[:3, :3].T + transform[:3, 3]
    normals = local["normals"] @ np.linalg.inv(transform[:3, :3])
    faces = local["faces"]
    caster = RayCaster(world, faces)
    origins, dirs = conventions.camera_rays(conventions.pixel_centres(camera.width, camera.height).reshape(-1, 2),
                                            camera.K, camera.world_to_camera)
    hits = caster.intersect(origins, dirs)
    face, bary = hits.face[hits.hit], hits.bary[hits.hit]
    points = interpolate(world, faces, face, bary)
    n = interpolate(normals, faces, face, bary)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    corner_st = local["corner_st"][face]
    st = (1 - bary[:, :1] - bary[:, 1:]) * corner_st[:, 0] + bary[:, :1] * corner_st[:, 1] + bary[:, 1:] * corner_st[:, 2]
    cluster, weights = known_cluster(st), known_weights(st)
    to_light, falloff, _ = conventions.incident_light(points, light.position, light.direction)
    frames = conventions.shading_frames(n)
    u, v = conventions.to_local(to_light, frames), conventions.to_local(-dirs[hits.hit], frames)
    f = sum(weights[:, b, None] * lafortune.evaluate(local["params"][cluster, b], u, v) for b in range(2))
    # A convex closed mesh shadows a point exactly when the light is below its facet's plane
    # (the shadow ray then enters the body): the shadow terminator of coarse meshes.
    geometric = np.einsum("ij,ij->i", face_normals(world, faces)[face], to_light)
    radiance = f * light.intensity * (np.maximum(u[:, 2], 0) * falloff * (geometric > 0))[:, None]
    image = np.zeros((camera.height * camera.width, 3))
    image[hits.hit] = radiance
    near_edge = np.zeros(len(hits.hit), dtype=bool)
    # Within half a texel of a cluster boundary the renderer blends the two clusters' BRDFs
    # bilinearly (the textures resolve the boundary to a texel); the analytic one switches.
    half_s, half_t = 0.5 / INDEX_SIZE[1] + 1e-3, 0.5 / INDEX_SIZE[0] + 1e-3
    near_edge[hits.hit] = (np.abs(st[:, 0] - S_SPLIT) < half_s) | (np.abs(st[:, 1] - T_SPLIT) < half_t) \
        | (np.abs(st[:, 0] - 0.1) < 2e-3) | (np.abs(st[:, 0] - 0.9) < 2e-3) | (np.abs(geometric) < 1e-4)
    shape = (camera.height, camera.width)
    clusters = np.full(len(hits.hit), -1)
    clusters[hits.hit] = cluster
    return image.reshape(shape + (3,)), hits.hit.reshape(shape), near_edge.reshape(shape), clusters.reshape(shape)


@pytest.mark.parametrize("interpolation,kind", [("faceVarying", "point"), ("vertex", "directional")])
def test_render_round_trip_matches_direct_evaluation(tmp_path, interpolation, kind):
    transform = mesh_transform()
    path, local = sphere_asset(tmp_path, interpolation, transform)
    camera, light = _shot(kind)
    result = render(path, camera, light, supersampling=1)
    expected, hit, near_edge, clusters = _direct(local, transform, camera, light)
    np.testing.assert_array_equal(result.coverage, hit)
    compare = hit & ~near_edge
    assert compare.sum() > 2000 and set(np.unique(clusters[compare])) == {0, 1, 2}
    assert expected[compare].max() > 0.05  # lit, not a trivially black comparison
    np.testing.assert_allclose(result.image[compare], expected[compare], rtol=2e-4, atol=1e-6)
    assert result.image.dtype == np.float32 and result.image.shape == (96, 96, 3)
    assert not result.image[~hit].any()  # dark room, black background


def test_supersampling_averages_stratified_subpixel_samples(tmp_path):
    """A 2x2 render equals the mean of four 1x1 renders with the principal point moved by a
    quarter pixel: the samples sit at (i + 1/4, j + 1/4) ... (i + 3/4, j + 3/4)."""
    path, _ = sphere_asset(tmp_path, transform=mesh_transform())
    asset = load_asset(path)
    geometry = Geometry.from_asset(asset)
    camera, light = _shot("point", size=32)
    fine = render(asset, camera, light, supersampling=2, geometry=geometry).image
    shifted = [render(asset, dataclasses.replace(camera, cx=camera.cx - dx, cy=camera.cy - dy), light,
                      geometry=geometry).image for dx in (-0.25, 0.25) for dy in (-0.25, 0.25)]
    np.testing.assert_allclose(fine, np.mean(shifted, axis=0), atol=1e-6)


def test_blob_camera_lit_pixels_match_the_photograph(blob_dir):
    """Cameras, lights and shadow rays against an independent renderer (Mitsuba 3): pixels lit in
    the rendering are those lit in the photograph, and the coverage contains them."""
    capture = load_manifest(blob_dir / "heldout.json", check_images=False)
    mesh = load_mesh(capture.mesh)
    geometry = Geometry(mesh.vertices, mesh.faces, mesh.normals)
    grey = lambda surface, u, v: np.full((len(u), 3), 0.1)  # noqa: E731  (any positive BRDF)
    for shot in capture.shots[:2]:
        photo, _ = read_linear(shot.image, capture.color_space, capture.saturation)
        result = render_surface(geometry, shot.camera, shot.light, grey)
        lit_photo = photo.sum(axis=2) > 1e-4
        lit_render = result.image.sum(axis=2) > 1e-4
        iou = (lit_photo & lit_render).sum() / (lit_photo | lit_render).sum()
        assert iou > 0.95, f"{shot.name}: IoU {iou:.3f}"
        assert (lit_photo & result.coverage).sum() / lit_photo.sum() > 0.995


def test_blob_radiometry_matches_the_photograph(blob_dir):
    """With the true SVBRDF (nearest truth sample) the render reproduces the Mitsuba photograph:
    1/d^2, cos, intensity and the BRDF frame are all in the manifest's convention."""
    from scipy.spatial import cKDTree

    capture = load_manifest(blob_dir / "heldout.json", check_images=False)
    mesh = load_mesh(capture.mesh)
    truth = np.load(blob_dir / "truth.npz")
    tree = cKDTree(truth["points"])
    params = lafortune.join_params(truth["rho_d"], truth["cxy"][:, None], truth["cz"][:, None],
                                   truth["exponent"][:, None]).astype(np.float64)
    brdf = lambda surface, u, v: lafortune.evaluate(params[tree.query(surface.points)[1]], u, v)  # noqa: E731
    shot = capture.shots[1]
    result = render_surface(Geometry(mesh.vertices, mesh.faces, mesh.normals), shot.camera, shot.light, brdf)
    photo, _ = read_linear(shot.image, capture.color_space, capture.saturation)
    both = (photo.sum(axis=2) > 1e-3) & (result.image.sum(axis=2) > 1e-3)
    ratio = result.image[both].sum(axis=1) / photo[both].sum(axis=1)
    assert np.median(ratio) == pytest.approx(1.0, abs=0.005)
    assert np.mean(np.abs(ratio - 1) < 0.05) > 0.9
