"""The browser viewer against the project's renderer, in a real Chromium (WebGL2 on SwiftShader).

The bundle's arrays are checked exactly in Python; the page is then opened in headless Chromium
through Playwright and its canvas compared with :func:`pipeline.render.renderer.render` under
the same camera, light and exposure. Without Playwright or a Chromium the browser tests skip and
say why (``.ci/run`` installs both).
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from asset_writer import EMPTY, rasterise_known, sphere_asset, uv_sphere, write_asset
from pipeline.evaluate import relight_error
from pipeline.manifest import Camera, Light
from pipeline.render.asset import load_asset
from pipeline.render.renderer import Geometry, render
from pipeline.synth import look_at
from pipeline.viewer.browser import display_stops, open_viewer, unavailable_reason
from pipeline.viewer.bundle import ViewShot, packed_weights, write_bundle

#: Issue 16's bound on the page against the renderer (measured: ~0.004 on the blob).
PAGE_BOUND = 0.05


@pytest.fixture
def viewer():
    """``viewer(bundle)``: a context manager yielding a :class:`pipeline.viewer.browser.ViewerPage`;
    skips (with the reason) when Playwright or Chromium is missing."""
    def open_or_skip(bundle):
        reason = unavailable_reason()
        if reason:
            pytest.skip(f"no browser for the viewer tests: {reason}")
        return open_viewer(bundle)
    return open_or_skip


def sphere_camera(azimuth: float = 30.0, size: int = 160) -> Camera:
    eye = 3.2 * np.array([np.cos(np.radians(azimuth)), np.sin(np.radians(azimuth)), 0.35])
    return Camera(size, size, 190.0, 190.0, size / 2, size / 2, look_at(eye, [0, 0, 0]))


# --------------------------------------------------------------------------- the bundle (no browser)
def test_packed_weights_hold_each_texels_own_cluster(tmp_path):
    path, _ = sphere_asset(tmp_path / "asset")
    asset = load_asset(path)
    packed, ambiguous = packed_weights(asset)
    assert packed.shape == (1, *asset.index.shape, 4)  # 2 bases in one RGBA layer
    flat = packed[0, ..., :asset.basis_count]
    for cluster, texture in enumerate(asset.weights):
        own = asset.index == cluster
        np.testing.assert_array_equal(flat[own], texture[own])
    empty = asset.index == EMPTY
    gutter_sum = sum(texture[empty] for texture in asset.weights)
    np.testing.assert_array_equal(flat[empty], gutter_sum)
    assert ambiguous > 0  # rasterise_known dilates every cluster's weights: the gutters overlap


def test_bundle_files_are_the_assets_values(tmp_path):
    path, local = sphere_asset(tmp_path / "asset")
    page = write_bundle(path, tmp_path / "view")
    folder = page.parent
    scene = json.loads((folder / "scene.json").read_text())
    asset = load_asset(path)
    index = np.fromfile(folder / "index.bin", dtype="<u2").reshape(asset.index.shape)
    np.testing.assert_array_equal(index, rasterise_known()[0])
    params = np.array(scene["svbrdf"]["params"], dtype=np.float32).reshape(asset.params.shape)
    np.testing.assert_array_equal(params, asset.params.astype(np.float32))
    mesh = np.fromfile(folder / "mesh.bin", dtype="<f4")
    corners = 3 * scene["mesh"]["triangles"]
    positions = mesh[:corners * 3].reshape(-1, 3)
    st = mesh[corners * 6:].reshape(-1, 2)
    np.testing.assert_allclose(positions, asset.vertices[asset.faces].reshape(-1, 3), atol=1e-6)
    np.testing.assert_allclose(st, local["corner_st"].reshape(-1, 2), atol=1e-6)
    assert scene["preview"] is None and scene["shots"] == []  # the test writer authors neither
    assert not list(folder.glob(".*.tmp"))


# --------------------------------------------------------------------------- in the browser
def test_page_relights_as_the_renderer_does(tmp_path, viewer, capsys):
    """Three clusters with boundaries in view, two lobes, a moved and rotated mesh, a point
    light: the page's canvas against the renderer."""
    from asset_writer import mesh_transform

    path, _ = sphere_asset(tmp_path / "asset", transform=mesh_transform())
    centre = mesh_transform()[:3, 3]
    camera = Camera(160, 160, 190.0 / 0.05, 190.0 / 0.05, 80.0, 80.0, look_at(centre + [3.2, 1.0, 1.5], centre))
    towards = np.array([0.6, 0.3, 0.74]) / np.linalg.norm([0.6, 0.3, 0.74])
    shots = [ViewShot("point", camera, Light("point", np.array([0.9, 1.0, 1.1]), position=centre + [2.5, -1.0, 2.0])),
             ViewShot("directional", camera, Light("directional", np.ones(3), direction=towards))]
    folder = write_bundle(path, tmp_path / "view", shots).parent
    with viewer(folder) as page:
        errors = [page.error_against(render(path, shot.camera, shot.light, supersampling=1), i)
                  for i, shot in enumerate(shots)]
        page.goto("shot=0&mode=clusters")
        colours = np.unique(np.round(page.canvas_linear().reshape(-1, 3) / 0.05), axis=0)
    with capsys.disabled():
        print(f"\nviewer against the renderer (known SVBRDF sphere): {' '.join(f'{e:.4f}' for e in errors)}")
    assert max(errors) <= PAGE_BOUND
    assert len(colours) > 3  # the cluster map shows the clusters (and their shading)


def glossy_sphere(folder):
    """One cluster, one basis: a dark diffuse and a sharp mirror lobe (N = 400)."""
    points, faces, grid_st, corners = uv_sphere(48, 96)
    normals = points / np.linalg.norm(points, axis=1, keepdims=True)
    index = np.zeros((32, 32), dtype=np.uint16)
    weights = [np.ones((32, 32, 1), np.float32)]
    params = np.zeros((1, 1, 3, 4))
    params[..., 0], params[..., 1], params[..., 2], params[..., 3] = 0.02, -1.0, 1.0, 400.0
    return write_asset(folder, points, faces, normals, grid_st.reshape(-1, 2), corners.ravel(), "faceVarying",
                       index, EMPTY, weights, params)


def highlight(image: np.ndarray) -> np.ndarray:
    """Centroid ``(x, y)`` in pixels of the pixels above half the brightest."""
    luminance = image.sum(axis=2)
    rows, cols = np.nonzero(luminance >= 0.5 * luminance.max())
    return np.array([cols.mean(), rows.mean()])


def test_moving_the_light_moves_the_highlight_as_the_renderer_says(tmp_path, viewer, capsys):
    """Move the light with the page's slider, then by shift-dragging on the canvas; after each
    move, render the light the page reports with the project's renderer: the highlight must be
    where the renderer puts it, and it must have moved."""
    path = glossy_sphere(tmp_path / "asset")
    camera = sphere_camera(30.0)
    start = Light("point", np.full(3, 8.0), position=np.array([3.0, 0.5, 1.5]))
    folder = write_bundle(path, tmp_path / "view", [ViewShot("start", camera, start)]).parent
    geometry = Geometry.from_asset(load_asset(path))

    def compare(page) -> tuple[np.ndarray, np.ndarray]:
        light = page.state()["light"]
        moved = Light("point", np.array(light["intensity"]) * 2.0 ** light["powerStops"], position=np.array(light["position"]))
        reference = render(path, camera, moved, supersampling=1, geometry=geometry)
        return highlight(page.canvas_linear()), highlight(np.clip(reference.image, 0, 1))

    with viewer(folder) as page:
        page.goto("shot=0")
        seen = [compare(page)]
        frames = page.frames
        page.page.locator("#light-azimuth").fill(str(float(page.page.locator("#light-azimuth").input_value()) + 25.0))
        page.wait_for_frame_after(frames)
        seen.append(compare(page))
        box = page.page.locator("#view").bounding_box()
        x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        frames = page.frames
        page.page.keyboard.down("Shift")
        page.page.mouse.move(x, y)
        page.page.mouse.down()
        page.page.mouse.move(x + 10, y - 40, steps=4)
        page.page.mouse.up()
        page.page.keyboard.up("Shift")
        page.wait_for_frame_after(frames)
        seen.append(compare(page))
    with capsys.disabled():
        print("\nhighlight (page, renderer) px: " + "; ".join(f"({p[0]:.1f}, {p[1]:.1f}) ({r[0]:.1f}, {r[1]:.1f})" for p, r in seen))
    for (page_at, renderer_at) in seen:
        assert np.linalg.norm(page_at - renderer_at) <= 1.5
    for before, after in zip(seen, seen[1:]):
        assert np.linalg.norm(after[1] - before[1]) >= 5.0  # each move moved it


def sphere_over_ground(folder):
    """A matte sphere (radius 0.5, centre 0.8 above) over a 4 x 4 ground square, one cluster."""
    points, faces, grid_st, corners = uv_sphere(32, 64)
    points = points * 0.5 + [0.0, 0.0, 0.8]
    normals = (points - [0.0, 0.0, 0.8]) / 0.5
    ground = np.array([[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0]], dtype=np.float64)
    ground_st = np.array([[0.1, 0.1], [0.9, 0.1], [0.9, 0.9], [0.1, 0.9]])
    n = len(points)
    all_points = np.vstack([points, ground])
    all_normals = np.vstack([normals, np.tile([0.0, 0.0, 1.0], (4, 1))])
    all_faces = np.vstack([faces, np.array([[0, 1, 2], [0, 2, 3]]) + n]).astype(np.int32)
    st_values = np.vstack([grid_st.reshape(-1, 2), ground_st])
    st_indices = np.concatenate([corners.ravel(), np.array([0, 1, 2, 0, 2, 3]) + len(grid_st.reshape(-1, 2))])
    params = np.zeros((1, 1, 3, 4))
    params[..., 0], params[..., 3] = 0.3, 1.0
    return write_asset(folder, all_points, all_faces, all_normals, st_values, st_indices, "faceVarying",
                       np.zeros((16, 16), np.uint16), EMPTY, [np.ones((16, 16, 1), np.float32)], params)


@pytest.mark.parametrize("kind", ["point", "directional"])
def test_shadows_fall_where_the_renderer_casts_them(tmp_path, viewer, capsys, kind):
    """A sphere shadows the ground under it; the page's shadow map against the renderer's
    shadow rays. Without shadows the page must be clearly wrong (the check can fail)."""
    path = sphere_over_ground(tmp_path / "asset")
    camera = Camera(200, 200, 260.0, 260.0, 100.0, 100.0, look_at([4.0, -3.0, 4.5], [0.0, 0.0, 0.3]))
    towards = np.array([-1.0, 0.6, 2.2]) / np.linalg.norm([-1.0, 0.6, 2.2])
    light = (Light("point", np.full(3, 40.0), position=6.0 * towards) if kind == "point"
             else Light("directional", np.ones(3), direction=towards))
    shot = ViewShot(kind, camera, light)
    folder = write_bundle(path, tmp_path / "view", [shot]).parent
    reference = render(path, camera, light, supersampling=1)
    stops = display_stops(reference.image, reference.coverage)
    expected = np.clip(reference.image * 2.0 ** stops, 0.0, 1.0)
    with viewer(folder) as page:
        page.goto(f"shot=0&exposure={stops}")
        shadowed = page.canvas_linear()
        page.goto(f"shot=0&exposure={stops}&shadows=0")
        unshadowed = page.canvas_linear()
    error = relight_error(shadowed, expected, reference.coverage)  # counts lit pixels only
    ground_dark = lambda image: reference.coverage & (image.max(axis=2) < 0.02)  # noqa: E731
    want = ground_dark(expected)
    iou = lambda got: (want & got).sum() / max((want | got).sum(), 1)  # noqa: E731
    overlap, without = iou(ground_dark(shadowed)), iou(ground_dark(unshadowed))
    with capsys.disabled():
        print(f"\nshadows ({kind}): page {error:.4f}, dark-pixel IoU {overlap:.3f} "
              f"({want.sum()} px dark; without shadows IoU {without:.3f})")
    assert want.sum() > 500  # the scene does cast a shadow in view
    assert error <= PAGE_BOUND and overlap >= 0.9
    assert without < 0.7  # the check can fail: a page without shadows misses most of them


# --------------------------------------------------------------------------- the command
def test_view_static_writes_the_page_and_refuses_a_missing_asset(tmp_path, capsys):
    from pipeline.cli import main

    path, _ = sphere_asset(tmp_path / "asset")
    assert main(["-q", "view", str(path), "--static", str(tmp_path / "site")]) == 0
    assert {p.name for p in (tmp_path / "site").iterdir()} == {"index.html", "viewer.js", "scene.json", "mesh.bin",
                                                               "index.bin", "weights.bin"}
    capsys.readouterr()
    assert main(["-q", "view", str(tmp_path / "nothing.usda"), "--static", str(tmp_path / "other")]) != 0
    error = capsys.readouterr().err
    assert "nothing.usda" in error and error.count("\n") == 1
    assert not (tmp_path / "other").exists()  # nothing half-written


def test_view_serves_the_bundle_on_a_local_port(tmp_path):
    """``svbrdf view ASSET --port 0`` in a child process: it prints its URL and serves the page."""
    import subprocess
    import sys
    import urllib.request

    path, _ = sphere_asset(tmp_path / "asset")
    child = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "view", str(path), "--port", "0"],
                             stdout=subprocess.PIPE, text=True)
    try:
        line = child.stdout.readline()
        url = line.split(" at ")[1].split()[0]
        with urllib.request.urlopen(url + "scene.json", timeout=30) as response:
            scene = json.loads(response.read())
        with urllib.request.urlopen(url, timeout=30) as response:
            assert b"viewer.js" in response.read()  # the folder's index.html
    finally:
        child.terminate()
        child.wait(timeout=30)
    assert scene["format"] == "svbrdf-viewer/1" and scene["svbrdf"]["clusters"] == 3
