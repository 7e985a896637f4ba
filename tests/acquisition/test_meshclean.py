"""Mesh repair on a sphere with planted defects; decimation by count and by error."""
import numpy as np
import pytest

from pipeline.acquisition import meshclean, scenes


def edge_face_counts(faces):
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return counts


def planted_defects():
    """An icosphere (5120 faces) with every defect the cleaner handles, and the expected counts."""
    vertices, faces = scenes.icosphere(4, 0.05)
    nv = len(vertices)
    rng = np.random.default_rng(1)
    # 10 duplicated vertices; the faces of the first half of their fans use the copies.
    dup = rng.choice(nv, 10, replace=False)
    copies = nv + np.arange(10)
    vertices = np.concatenate([vertices, vertices[dup]])
    faces = faces.copy()
    for original, copy in zip(dup, copies):
        fan = np.nonzero((faces == original).any(axis=1))[0]
        rows = fan[: len(fan) // 2]
        faces[rows] = np.where(faces[rows] == original, copy, faces[rows])
    # 5 unreferenced vertices, 4 duplicate faces (rotated corners), 3 zero-area faces (a corner
    # on the midpoint of the opposite edge: distinct indices, so they survive a PLY round trip).
    vertices = np.concatenate([vertices, rng.normal(size=(5, 3)) * 0.01])
    duplicate_faces = np.roll(faces[:4], 1, axis=1)
    a, b = faces[100, 0], faces[100, 1]
    donors = faces[[200, 300, 400]]
    mids = len(vertices) + np.arange(3)
    vertices = np.concatenate([vertices, 0.5 * (vertices[donors[:, 0]] + vertices[donors[:, 1]])])
    zero_area = np.stack([donors[:, 0], donors[:, 1], mids], axis=1)
    # A fin on the edge (a, b): a third face on one edge (non-manifold).
    fin_tip = len(vertices)
    vertices = np.concatenate([vertices, [vertices[a] * 1.5]])
    fin = np.array([[a, b, fin_tip]])
    # Debris: a tiny tetrahedron floating away from the object (4 faces < 0.2 % of 5120).
    tet_v, tet_f = scenes.icosphere(0, 0.002, centre=(0.2, 0.0, 0.0))
    tet_f = tet_f[:4] + len(vertices)
    vertices = np.concatenate([vertices, tet_v])
    faces = np.concatenate([faces, duplicate_faces, zero_area, fin, tet_f]).astype(np.int32)
    return vertices, faces


def test_planted_defects_are_repaired():
    vertices, faces = planted_defects()
    assert edge_face_counts(faces).max() > 2
    clean_v, clean_f, report = meshclean.clean_mesh(vertices, faces)
    assert report["changed"]
    assert report["duplicate_vertices"] == 10
    assert report["duplicate_faces"] == 4
    assert report["zero_area_faces"] == 3
    assert report["non_manifold_faces"] >= 1
    assert report["small_piece_faces"] >= 4
    # Result: the original closed sphere. Every edge has exactly two faces (watertight, manifold).
    assert len(clean_f) == 5120 and len(clean_v) == 2562
    assert (edge_face_counts(clean_f) == 2).all()
    reference, _ = scenes.icosphere(4, 0.05)
    assert np.allclose(np.sort(np.linalg.norm(clean_v, axis=1)), np.sort(np.linalg.norm(reference, axis=1)))


def test_clean_mesh_is_returned_untouched():
    vertices, faces = scenes.icosphere(3, 0.05)
    out_v, out_f, report = meshclean.clean_mesh(vertices, faces)
    assert not report["changed"] and out_v is vertices and out_f is faces
    assert all(report[k] == 0 for k in report if k not in ("changed", "smoothing_steps"))


def test_non_finite_vertex_or_bad_index_refused_not_dropped():
    """pymeshlab would drop a NaN vertex and its faces without a word; the cleaner refuses."""
    vertices, faces = scenes.icosphere(3, 0.05)
    broken = vertices.copy()
    broken[7, 1] = np.nan
    with pytest.raises(meshclean.MeshPrepError, match=r"vertex 7 = \[.*nan"):
        meshclean.clean_mesh(broken, faces)
    with pytest.raises(meshclean.MeshPrepError, match="outside"):
        meshclean.clean_mesh(vertices, np.concatenate([faces, [[0, 1, len(vertices)]]]))


def test_taubin_smoothing_reduces_noise_without_shrinking():
    vertices, faces = scenes.icosphere(4, 0.05)
    noisy = vertices * (1 + 0.02 * np.random.default_rng(0).standard_normal((len(vertices), 1)))
    smooth, _, report = meshclean.clean_mesh(noisy, faces, meshclean.CleanOptions(taubin_steps=10))
    radius = np.linalg.norm(smooth, axis=1)
    assert report["changed"] and np.std(radius) < 0.5 * np.std(np.linalg.norm(noisy, axis=1))
    assert abs(radius.mean() / 0.05 - 1) < 0.01  # Taubin does not shrink like Laplacian smoothing


def test_decimation_by_count_and_by_error():
    vertices, faces = scenes.bumpy_grid_sphere(101, 100)
    v, f, error = meshclean.decimate(vertices, faces, target_faces=2000)
    assert abs(len(f) - 2000) <= 100 and error < 0.002
    limit = 2e-4
    v2, f2, error2 = meshclean.decimate(vertices, faces, max_error=limit)
    assert error2 <= limit and len(f2) < len(faces) / 2
    with pytest.raises(meshclean.MeshPrepError):
        meshclean.decimate(vertices, faces, target_faces=100, max_error=1e-3)
