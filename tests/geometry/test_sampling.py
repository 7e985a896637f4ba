"""Per-shot depth buffers and the same-surface footprint test."""
from __future__ import annotations

import numpy as np

from pipeline import conventions
from pipeline.geometry.sampling import depth_buffer, footprint_on_surface
from pipeline.manifest import Camera


def _camera(size=40):
    return Camera(size, size, 50.0, 50.0, size / 2, size / 2, np.eye(4))  # at the origin, looking along +z


def _quad(z0, z1, half=0.5):
    """A square at x, y in [-half, half] tilted in depth from z0 (x = -half) to z1 (x = +half)."""
    v = np.array([[-half, -half, z0], [half, -half, z1], [half, half, z1], [-half, half, z0]])
    return v, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)


def test_depth_buffer_is_the_surface_depth_at_pixel_centres():
    camera = _camera()
    vertices, faces = _quad(1.0, 2.0)
    zbuf = depth_buffer(vertices, faces, camera)
    covered = np.isfinite(zbuf)
    assert 200 < covered.sum() < camera.width * camera.height
    # Exact depth along each covered pixel's ray: intersect with the plane z = 1.5 + x.
    rows, cols = np.nonzero(covered)
    _, dirs = conventions.camera_rays(np.stack([cols + 0.5, rows + 0.5], 1), camera.K, camera.world_to_camera)
    t = 1.5 / (dirs[:, 2] - dirs[:, 0])  # t dz = 1.5 + t dx
    np.testing.assert_allclose(zbuf[rows, cols], t * dirs[:, 2], rtol=1e-9)
    # The nearer of two overlapping surfaces wins.
    near, _ = _quad(0.9, 0.9, half=0.2)
    both = depth_buffer(np.concatenate([vertices, near]), np.concatenate([faces, faces + 4]), camera)
    assert abs(both[20, 20] - 0.9) < 1e-12 and both.max() == np.inf


def test_footprint_on_surface_rejects_silhouettes_and_occluders():
    camera = _camera()
    vertices, faces = _quad(1.0, 1.0, half=0.2)  # covers pixels 10..29 (|u - 20| <= 10)
    zbuf = depth_buffer(vertices, faces, camera)
    pixels = np.array([[20.0, 20.0], [10.6, 20.0], [10.4, 20.0], [29.4, 20.0], [29.6, 20.0]])
    ok = footprint_on_surface(zbuf, pixels, np.ones(5), 0.01)
    # Inside, and within half a pixel of the edge on the covered side (footprint 10..11); a
    # footprint reaching pixel 9 or 30 mixes in background.
    assert list(ok) == [True, True, False, True, False]
    # A sample behind the surface (occluded) does not match the footprint's depth.
    assert not footprint_on_surface(zbuf, pixels[:1], np.array([1.5]), 0.01)[0]
