"""UV atlas and texel rasterisation: exact texel <-> surface map, st orientation, sizing from shots."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline import conventions
from pipeline.geometry import atlas as atlases
from pipeline.geometry.mesh import interpolate, vertex_normals
from pipeline.geometry.raycast import RayCaster
from pipeline.manifest import Camera
from pipeline.synth import icosphere


def _square(width=8, height=8):
    """Two triangles covering st [0, 1]^2; the diagonal passes exactly through texel centres."""
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    return atlases.Atlas(uv, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32), width, height, "mesh")


def test_square_covers_every_texel_exactly_once():
    texels = atlases.rasterise(_square())
    assert len(texels.face) == 64 and texels.overlaps == 0
    assert len(np.unique(texels.texel, axis=0)) == 64
    # Texel centres on the shared diagonal go to exactly one of the two triangles.
    on_diagonal = texels.texel[:, 0] + texels.texel[:, 1] == 7
    assert on_diagonal.sum() == 8
    # Row-major order, row 0 first.
    assert np.all(np.diff(texels.texel[:, 1] * 8 + texels.texel[:, 0]) > 0)


def test_texel_centre_maps_back_to_itself_exactly():
    texels = atlases.rasterise(_square(16, 8))
    st = atlases.texel_st(_square(16, 8), texels.face, texels.bary)
    expected = conventions.texel_to_st(texels.texel[:, 0], texels.texel[:, 1], 16, 8)
    np.testing.assert_allclose(st, expected, atol=1e-12)


def test_st_orientation_row_zero_is_t_one():
    # One triangle in the top half of st (t >= 0.5): its texels must be in the top rows.
    uv = np.array([[0.0, 0.5], [1.0, 0.5], [0.5, 1.0]])
    atlas = atlases.Atlas(uv, np.array([[0, 1, 2]], dtype=np.int32), 8, 8, "mesh")
    texels = atlases.rasterise(atlas)
    assert len(texels.face) > 0
    assert texels.texel[:, 1].max() < 4
    # The apex (t = 1) is at the top edge: row 0 holds the narrowest run of texels.
    rows, counts = np.unique(texels.texel[:, 1], return_counts=True)
    assert rows[np.argmin(counts)] == 0


def test_overlapping_uvs_are_counted():
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    atlas = atlases.Atlas(uv, np.array([[0, 1, 2], [0, 1, 2]], dtype=np.int32), 8, 8, "mesh")
    texels = atlases.rasterise(atlas)
    assert texels.overlaps == len(texels.face) > 0


def test_uv_problems():
    corners = np.array([[0, 1, 2]])
    assert atlases.uv_problem(np.array([[0.0, 0], [1, 0], [0, 1]]), corners) is None
    assert "outside" in atlases.uv_problem(np.array([[0.0, 0], [2, 0], [0, 1]]), corners)
    assert "non-finite" in atlases.uv_problem(np.array([[0.0, 0], [np.nan, 0], [0, 1]]), corners)
    assert "zero UV area" in atlases.uv_problem(np.array([[0.0, 0], [1, 1], [0.5, 0.5]]), corners)


@pytest.fixture(scope="module")
def sphere():
    vertices, faces = icosphere(3)
    vertices = 0.1 * vertices
    return vertices, faces, vertex_normals(vertices, faces)


def test_xatlas_atlas_of_a_sphere_is_exact_and_complete(sphere):
    vertices, faces, normals = sphere
    atlas = atlases.xatlas_atlas(vertices, faces, normals, texels_per_unit=600.0, max_size=4096, padding=2)
    assert atlas.source == "xatlas" and atlas.corner_index.shape == faces.shape
    texels = atlases.rasterise(atlas)
    assert texels.overlaps == 0
    # Uniform density: texels inside triangles ~ tpu^2 * area (4 pi r^2).
    assert len(texels.face) == pytest.approx(600.0**2 * 4 * np.pi * 0.01, rel=0.08)
    # The surface point of a texel, mapped through the atlas' st, lands on the texel centre.
    st = atlases.texel_st(atlas, texels.face, texels.bary)
    expected = conventions.texel_to_st(texels.texel[:, 0], texels.texel[:, 1], atlas.width, atlas.height)
    np.testing.assert_allclose(st, expected, atol=1e-9)
    # And the point is on the sphere's surface (inside its triangle).
    points = interpolate(vertices, faces, texels.face, texels.bary)
    assert np.all(np.linalg.norm(points, axis=1) <= 0.1 + 1e-12)
    assert np.all(texels.bary >= -1e-12) and np.all(texels.bary.sum(axis=1) <= 1 + 1e-12)
    # Every triangle of some size gets texels.
    covered = np.bincount(texels.face, minlength=len(faces))
    assert (covered > 0).mean() > 0.95


def test_xatlas_respects_the_size_cap(sphere):
    vertices, faces, normals = sphere
    atlas = atlases.xatlas_atlas(vertices, faces, normals, texels_per_unit=5000.0, max_size=256, padding=2)
    assert max(atlas.width, atlas.height) <= 256
    assert atlases.rasterise(atlas).overlaps == 0


def test_gutters_separate_charts(sphere):
    vertices, faces, normals = sphere
    atlas = atlases.xatlas_atlas(vertices, faces, normals, texels_per_unit=400.0, max_size=4096, padding=3)
    texels = atlases.rasterise(atlas)
    # Chart of each face: connected components of faces sharing uv corners.
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    nf = len(faces)
    rows = np.repeat(np.arange(nf), 3)
    graph = coo_matrix((np.ones(3 * nf), (rows, atlas.corner_index.ravel())), shape=(nf, len(atlas.uv)))
    _, label = connected_components((graph @ graph.T).tocsr(), directed=False)
    chart = np.full((atlas.height, atlas.width), -1)
    chart[texels.texel[:, 1], texels.texel[:, 0]] = label[texels.face]
    # No two different charts' texels are 4-neighbours (a gutter of >= 1 texel between charts).
    for a, b in ((chart[:, :-1], chart[:, 1:]), (chart[:-1], chart[1:])):
        both = (a >= 0) & (b >= 0)
        assert np.all(a[both] == b[both])


def test_projected_area_of_a_facing_triangle():
    K = conventions.intrinsic_matrix(1000.0, 1000.0, 50.0, 50.0)
    w2c = np.eye(4)  # camera at origin looking along +z
    # A right triangle of legs 0.01 at z = 2, counter-clockwise seen from the camera (normal -z).
    vertices = np.array([[0.0, 0.0, 2.0], [0.0, 0.01, 2.0], [0.01, 0.0, 2.0]])
    area = atlases.projected_areas(vertices, np.array([[0, 1, 2]]), K, w2c, 100, 100)
    assert area[0] == pytest.approx(0.5 * (1000 * 0.01 / 2.0) ** 2)
    back = atlases.projected_areas(vertices, np.array([[0, 2, 1]]), K, w2c, 100, 100)
    assert back[0] == 0.0
    outside = atlases.projected_areas(vertices + [0.2, 0, 0], np.array([[0, 1, 2]]), K, w2c, 100, 100)
    assert outside[0] == 0.0


def test_best_view_and_density(sphere):
    vertices, faces, _ = sphere
    near, far = np.eye(4), np.eye(4)
    near[2, 3], far[2, 3] = 0.5, 1.0  # cameras on -z looking at the origin, 0.5 and 1 away
    cameras = [Camera(200, 200, 400.0, 400.0, 100.0, 100.0, far), Camera(200, 200, 400.0, 400.0, 100.0, 100.0, near)]
    best, shot = atlases.best_projected_areas(vertices, faces, cameras, RayCaster(vertices, faces))
    centroid = vertices[faces].mean(axis=1)
    central = centroid[:, 2] < -0.1 * np.cos(np.radians(30))  # facing both cameras squarely
    assert np.all(shot[central] == 1)  # the nearer camera sees them larger
    assert np.all(best[central] > 0) and np.all(best[centroid[:, 2] > 0.01] == 0)  # back half unseen
    near_area = atlases.projected_areas(vertices, faces, cameras[1].K, near, 200, 200)
    np.testing.assert_allclose(best[central], near_area[central])
    tpu1 = atlases.texels_per_unit(vertices, faces, best, 1.0)
    tpu4 = atlases.texels_per_unit(vertices, faces, best, 4.0)
    assert tpu4 == pytest.approx(2 * tpu1)


def test_existing_uvs_are_sized_for_the_target_texel_count(sphere):
    vertices, faces, normals = sphere
    given = atlases.xatlas_atlas(vertices, faces, normals, texels_per_unit=300.0, max_size=4096, padding=2)
    assert atlases.uv_problem(given.uv, given.corner_index) is None
    atlas = atlases.mesh_uv_atlas(given.uv, given.corner_index, target_texels=40000, max_size=4096)
    assert atlas.source == "mesh" and atlas.width == atlas.height
    texels = atlases.rasterise(atlas)
    assert texels.overlaps == 0
    assert len(texels.face) == pytest.approx(40000, rel=0.05)
    capped = atlases.mesh_uv_atlas(given.uv, given.corner_index, target_texels=1e9, max_size=512)
    assert capped.width == 512
