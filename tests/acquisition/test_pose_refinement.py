"""Pose-refinement pieces: Umeyama, surface anchoring, ratio matching and the refusal checks."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.acquisition import poses, scenes


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(0)
    source = rng.normal(size=(20, 3))
    rotation = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    target = 1.3 * source @ rotation.T + [0.1, 0.2, -0.3]
    scale, r, t = poses.umeyama(source, target)
    assert scale == pytest.approx(1.3) and np.allclose(r, rotation) and np.allclose(t, [0.1, 0.2, -0.3])


def test_surface_anchoring_undoes_a_small_similarity():
    vertices, faces = scenes.bumpy_grid_sphere(81, 80, radius=0.05)
    samples, normals = poses.surface_samples(vertices, faces, 100_000)
    points = poses.surface_samples(vertices, faces, 2000, seed=3)[0]
    # Points displaced by a similarity (0.5 degree, 1 mm, 0.5 %); anchoring starts from identity.
    rotation = Rotation.from_rotvec(np.radians(0.5) * np.array([0.6, 0.0, 0.8])).as_matrix()
    moved = 1.005 * points @ rotation.T + [0.001, -0.0005, 0.0]
    scale, r, t, rms = poses.anchor_to_surface(moved, 1.0, np.eye(3), np.zeros(3), samples, normals, 50)
    back = scale * moved @ r.T + t
    assert np.abs(back - points).max() < 5e-5 and rms < 1e-5


def test_mutual_matches_keep_distinct_nearest_neighbours():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(50, 128)); a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = a[::-1] + 0.01 * rng.normal(size=a.shape); b /= np.linalg.norm(b, axis=1, keepdims=True)
    matches = poses.mutual_matches(a, b, 0.8)
    assert len(matches) == 50 and (matches[:, 1] == 49 - matches[:, 0]).all()
    # A descriptor with two equally close candidates fails the ratio test.
    second = np.concatenate([a[:1], a[:1], a[1:2]])
    assert poses.mutual_matches(a[:2], second, 0.8).tolist() == [[1, 2]]


def refinement(**changes):
    values = dict(world_to_camera=[np.eye(4)] * 2, focal=[(500.0, 500.0)] * 2, reprojection_before=5.0,
                  reprojection_after=0.3, observations=np.array([200, 180]), points=300, surface_rms=1e-4,
                  footprint=5e-4, scale_vs_initial=1.001, rotation_change_deg=np.array([1.0, 0.8]),
                  centre_change=np.array([0.004, 0.003]))
    values.update(changes)
    return poses.Refinement(**values)


@pytest.mark.parametrize("changes, message", [
    ({}, None),
    ({"reprojection_after": 1.5}, "reprojection error after"),
    ({"reprojection_before": 0.2}, "worse"),
    ({"observations": np.array([200, 12])}, "shot_001: only 12 feature observations"),
    ({"surface_rms": 1e-3}, "off the mesh"),
    ({"scale_vs_initial": 1.03}, "scaled by 1.0300"),
    ({"rotation_change_deg": np.array([4.0, 0.5])}, "shot_000: rotation changes by 4.00"),
    ({"centre_change": np.array([0.004, 0.05])}, "shot_001: camera moves"),
])
def test_checks_name_what_fails(changes, message):
    problems = poses.check_refinement(refinement(**changes), ["shot_000", "shot_001"], np.array([0.3, 0.3]), poses.Limits())
    if message is None:
        assert problems == []
    else:
        assert len(problems) == 1 and message in problems[0], problems
