"""Asset reader: the schema contract, texture exactness and st orientation."""
from __future__ import annotations

import numpy as np
import pytest

from asset_writer import EMPTY, mesh_transform, rasterise_known, sphere_asset, write_asset
from pipeline.manifest import Camera, Light
from pipeline.render.asset import AssetError, load_asset, lookup_bilinear, lookup_nearest, read_index_texture
from pipeline.render.renderer import render
from pipeline.synth import look_at


def test_index_texture_survives_write_and_read_exactly(tmp_path):
    from pipeline.imageio import write_image

    ids = np.random.default_rng(3).integers(0, 65536, size=(37, 53)).astype(np.uint16)
    ids[0, 0], ids[-1, -1], ids[5, 7] = 0, 65535, 300  # extremes and a value above 8 bits
    path = write_image(tmp_path / "index.png", ids, "uint16")
    back = read_index_texture(path)
    assert back.dtype == np.int32
    np.testing.assert_array_equal(back, ids.astype(np.int32))


@pytest.mark.parametrize("interpolation", ["faceVarying", "vertex"])
def test_load_asset_reads_the_contract(tmp_path, interpolation):
    transform = mesh_transform()
    path, local = sphere_asset(tmp_path, interpolation, transform)
    asset = load_asset(path)
    assert (asset.cluster_count, asset.basis_count, asset.lobe_count) == (3, 2, 2)
    assert asset.material_prim == "/Obj/Looks/SVBRDF" and asset.mesh_prims == ("/Obj/Geom/Mesh",)
    np.testing.assert_allclose(asset.params, local["params"], rtol=1e-6)  # cluster, basis, lobe order
    world = local["points"] @ transform[:3, :3].T + transform[:3, 3]
    np.testing.assert_allclose(asset.vertices, world, atol=1e-7)
    np.testing.assert_allclose(asset.corner_st, local["corner_st"], atol=1e-6)
    # normals follow the rotation (uniform scale drops out after normalisation)
    rotation = transform[:3, :3] / 0.05
    expected = local["normals"][local["faces"]] @ rotation.T
    np.testing.assert_allclose(asset.corner_normals, expected, atol=1e-6)
    index, weights = rasterise_known()
    np.testing.assert_array_equal(asset.index, index.astype(np.int32))
    assert asset.empty_index == EMPTY
    for got, want in zip(asset.weights, weights):
        np.testing.assert_array_equal(got, want)


def test_lookups_use_texel_centres_and_nearest_ids():
    texture = np.arange(12, dtype=np.float64).reshape(3, 4, 1)
    # the centre of texel (column 1, row 0) is s = 1.5/4, t = 1 - 0.5/3
    st = np.array([[1.5 / 4, 1 - 0.5 / 3], [2.0 / 4, 1 - 0.5 / 3]])
    values = lookup_bilinear(texture, st)[:, 0]
    np.testing.assert_allclose(values, [1.0, 1.5])  # exact at a centre, halfway between two
    ids = np.arange(12).reshape(3, 4)
    np.testing.assert_array_equal(lookup_nearest(ids, np.array([[0.01, 0.99], [0.99, 0.01], [0.3, 0.5]])), [0, 11, 5])


def test_st_orientation_row_zero_is_seen_at_t_one(tmp_path):
    """A quad whose st t = 1 edge is at world +y, seen by a camera with +y up: the texels of
    row 0 of the index texture must light the top of the quad in the image."""
    points = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], dtype=np.float64)
    faces = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
    normals = np.tile([0.0, 0.0, 1.0], (4, 1))
    st = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64)
    index = np.zeros((4, 4), dtype=np.uint16)
    index[0] = 1  # row 0: the bright cluster
    weights = [np.ones((4, 4, 1), np.float32), np.ones((4, 4, 1), np.float32)]
    params = np.zeros((2, 1, 3, 4))
    params[..., 0] = [[[0.01]], [[0.5]]]  # diffuse only: dark and bright
    params[..., 3] = 1.0
    path = write_asset(tmp_path, points, faces, normals, st, None, "vertex", index, 65535, weights, params)
    camera = Camera(64, 64, 60.0, 60.0, 32.0, 32.0, look_at([0, 0, 3.0], [0, 0, 0], up=(0, 1, 0)))
    light = Light("directional", np.ones(3), direction=np.array([0.0, 0.0, 1.0]))
    result = render(path, camera, light)
    covered_rows = np.flatnonzero(result.coverage.any(axis=1))
    bright_rows = np.flatnonzero((result.image[..., 0] > 0.25).any(axis=1))
    assert len(bright_rows) > 0
    assert bright_rows.min() == covered_rows.min()  # the bright band starts at the top edge
    assert len(bright_rows) == pytest.approx(len(covered_rows) / 4, abs=2)


def test_missing_texture_is_named(tmp_path):
    path, _ = sphere_asset(tmp_path)
    (tmp_path / "weights_01.exr").unlink()
    with pytest.raises(AssetError, match="weights_01.exr"):
        load_asset(path)


def test_cluster_boundaries_blend_without_a_seam(tmp_path):
    """Two clusters side by side (dark left, bright right), each weight texture zero outside its
    own cluster (the contract): across the boundary the rendering must ramp monotonically from
    one BRDF to the other within a texel, never leave [dark, bright]. Reading only the nearest
    texel's cluster texture bilinearly would halve the weights along the boundary (a dark line)."""
    points = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], dtype=np.float64)
    faces = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
    normals = np.tile([0.0, 0.0, 1.0], (4, 1))
    st = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64)
    index = np.zeros((8, 8), dtype=np.uint16)
    index[:, 4:] = 1
    weights = [(index == c)[..., None].astype(np.float32) for c in (0, 1)]
    params = np.zeros((2, 1, 3, 4))
    params[0, ..., 0], params[1, ..., 0] = 0.2, 0.6
    path = write_asset(tmp_path, points, faces, normals, st, None, "vertex", index, 65535, weights, params)
    camera = Camera(64, 64, 60.0, 60.0, 32.0, 32.0, look_at([0, 0, 3.0], [0, 0, 0], up=(0, 1, 0)))
    light = Light("directional", np.ones(3), direction=np.array([0.0, 0.0, 1.0]))
    result = render(path, camera, light, supersampling=1)
    row = result.coverage.sum(axis=1).argmax()  # a full row across the quad
    values = result.image[row, result.coverage[row], 0]
    assert len(values) > 20
    assert values.min() >= 0.2 - 1e-6 and values.max() <= 0.6 + 1e-6  # irradiance 1: f = rho_d
    assert np.all(np.diff(values) >= -1e-6)  # dark to bright, no dip at the boundary
    np.testing.assert_allclose(values[:3], 0.2, rtol=1e-5)
    np.testing.assert_allclose(values[-3:], 0.6, rtol=1e-5)
    # the ramp spans one texel: the quad is 2 / 3 * 60 = 40 px wide for 8 texels, 5 px per texel
    ramp = np.flatnonzero((values > 0.2 + 1e-4) & (values < 0.6 - 1e-4))
    assert 0 < len(ramp) <= 10
