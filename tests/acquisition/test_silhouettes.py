"""Pose refinement by silhouettes: the mesh's contour, the outline's distance field, and the
poses stage on an untextured glossy object (features find nothing) perturbed by 1 deg / 4 mm."""
from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline import conventions, runner, usdio
from pipeline.acquisition import silhouettes
from pipeline.acquisition.scenes import icosphere, perturb_pose, pose_error
from pipeline.stages import poses as poses_stage
from pipeline.synth import SynthConfig, look_at

#: One glossy material, no variation: nothing for SIFT to match. Masks from the renderer.
UNTEXTURED = SynthConfig(shape="blob", shots=6, heldout=0, width=320, height=320, materials=1, variation=0.0,
                         masks=True, supersampling=2, truth_points=1000)


def test_contour_edges_are_tangent_to_the_view():
    vertices, faces = icosphere(4, radius=0.1)
    edges = silhouettes.MeshEdges(vertices, faces)
    assert not edges.boundary.any()
    eye = np.array([0.0, 0.0, 0.5])
    contour = edges.contour(eye)
    midpoints = vertices[edges.edges[contour]].mean(axis=1)
    to_eye = eye - midpoints
    cosine = np.einsum("ij,ij->i", midpoints / 0.1, to_eye / np.linalg.norm(to_eye, axis=1, keepdims=True))
    assert len(contour) > 50 and np.abs(cosine).max() < 0.05  # the rim: normal perpendicular to the view
    # The rim of a sphere seen from distance d lies at height z = r^2 / d.
    np.testing.assert_allclose(midpoints[:, 2], 0.1 ** 2 / 0.5, atol=0.004)


def test_outline_points_lie_on_the_outline_of_the_mesh_image():
    """A tessellated blob's contour edges zigzag: some lie behind the front faces, inside the
    outline. The kept points are on the outline of the mesh's image (a depth buffer at 8x the
    resolution), to within the outward probe's 0.05 px and the buffer's own steps; boundary pixels' signed distances to
    that outline have their labels' signs."""
    from dataclasses import replace

    from pipeline.geometry.raycast import RayCaster
    from pipeline.geometry.sampling import depth_buffer
    from pipeline.manifest import Camera, Light

    from pipeline.synth import make_shape

    vertices, faces = make_shape("blob", 3)
    camera = Camera(320, 240, 600.0, 600.0, 161.3, 118.7, look_at(np.array([0.05, 0.5, 0.2]), np.zeros(3)))
    light = Light(kind="point", intensity=np.ones(3), position=np.array([0.0, 1.0, 1.0]))
    fine = replace(camera, width=320 * 8, height=240 * 8, fx=600.0 * 8, fy=600.0 * 8, cx=161.3 * 8, cy=118.7 * 8)
    exact = silhouettes.signed_distance(np.isfinite(depth_buffer(vertices, faces, fine))) / 8
    target = np.isfinite(depth_buffer(vertices, faces, camera))
    problem = silhouettes.ShotSilhouette(camera, target, silhouettes.MeshEdges(vertices, faces),
                                         RayCaster(vertices, faces), light, False, silhouettes.SilhouetteOptions())
    outline = problem.outline(camera.world_to_camera)
    pixels, _ = conventions.project(outline.points, camera.K, camera.world_to_camera)
    offset = silhouettes.sample_bilinear(exact, pixels * 8, 1.0 / 8)
    # (the 8x buffer is itself a staircase of 1/16 px)
    assert len(offset) > 300 and np.abs(offset).max() < 0.12, (len(offset), np.abs(offset).max())
    # points along every contour edge, hidden zigzag included, spread much further inside
    ends = vertices[problem.edges.edges[problem.edges.contour(conventions.camera_centre(camera.world_to_camera))]]
    along = np.linspace(0.05, 0.95, 10)[None, :, None]
    every = (ends[:, :1] + along * (ends[:, 1:] - ends[:, :1])).reshape(-1, 3)
    inside = silhouettes.sample_bilinear(exact, conventions.project(every, camera.K, camera.world_to_camera)[0] * 8, 1.0 / 8)
    assert inside.min() < -0.3, inside.min()
    pairs, centres, outside = problem.pixel_pairs(camera.world_to_camera)
    distances = problem.pixel_distances(pairs, camera.world_to_camera, centres)
    assert len(centres) > 0.9 * len(problem.boundary)
    assert np.mean(np.sign(distances) == outside) > 0.97 and np.abs(distances).max() < 1.0


def test_outline_field_halves_the_staircase_of_a_slanted_edge():
    """Half-planes at slants, as pixel-centre masks, at several sub-pixel offsets: the plain
    distance field's zero level wanders along the staircase; the outline field's by about half."""
    cols, rows = np.meshgrid(np.arange(64) + 0.5, np.arange(64) + 0.5)
    for slope in (0.23, 0.5):
        plain, fine = [], []
        for offset in np.linspace(10.0, 11.0, 7):
            mask = rows > offset + slope * cols
            x = np.linspace(12, 40, 300)
            on_edge = np.stack([x, offset + slope * x], axis=1)
            plain.append(silhouettes.sample_bilinear(silhouettes.signed_distance(mask), on_edge))
            fine.append(silhouettes.sample_bilinear(silhouettes.outline_field(mask),
                                                    on_edge * silhouettes.OUTLINE_UPSAMPLING,
                                                    1.0 / silhouettes.OUTLINE_UPSAMPLING))
        rms_plain, rms_fine = (float(np.sqrt(np.mean(np.concatenate(f) ** 2))) for f in (plain, fine))
        assert rms_fine < 0.12 and rms_fine < 0.6 * rms_plain, (slope, rms_plain, rms_fine)
        assert abs(np.concatenate(fine).mean()) < 0.03
    # Away from the edge: the distance in pixels, negative inside.
    mask = rows > 20.3 + 0.23 * cols
    inside = np.array([[30.0, 20.3 + 0.23 * 30.0 + 10.0]])
    expected = -10.0 / np.hypot(1.0, 0.23)
    field = silhouettes.outline_field(mask)
    assert silhouettes.sample_bilinear(field, inside * 4, 0.25)[0] == pytest.approx(expected, abs=0.3)
    # Beyond the frame the distance keeps growing.
    assert silhouettes.sample_bilinear(field, np.array([[-10.0, 2.0]]) * 4, 0.25)[0] > 10


def _perturbed_capture(tmp_path, synthetic, masks: bool):
    manifest = synthetic(UNTEXTURED)
    data = json.loads(manifest.read_text())
    truth = [np.array(shot["camera"]["world_to_camera"]) for shot in data["shots"]]
    rng = np.random.default_rng(7)
    for shot, pose in zip(data["shots"], truth):
        shot["camera"]["world_to_camera"] = perturb_pose(pose, 1.0, 0.004, rng).tolist()
        shot["image"] = str(manifest.parent / shot["image"])
        if masks:
            shot["mask"] = str(manifest.parent / shot["mask"])
        else:
            shot.pop("mask")
    data["mesh"] = str(manifest.parent / data["mesh"])
    path = tmp_path / "capture.json"
    path.write_text(json.dumps(data))
    folder = runner.ObjectFolder(tmp_path / "out" / data["name"])
    folder.path.mkdir(parents=True)
    from pipeline.stages import capture

    runner.run_stage(folder, "capture", capture.Config(manifest=path, allow_outside_paths=True))
    runner.run_stage(folder, "mesh")
    return folder, truth


def test_untextured_object_is_refined_by_its_silhouettes(tmp_path, synthetic):
    folder, truth = _perturbed_capture(tmp_path, synthetic, masks=True)
    result = runner.run_stage(folder, "poses", poses_stage.Config(enabled=True))
    figures = result["figures"]
    print("poses figures", figures)
    assert figures["method"] == "silhouettes" and "feature matches" in figures["features"]
    assert figures["masked_shots"] == UNTEXTURED.shots
    assert figures["outline_rms_after_px"] < 0.25 < 2.0 < figures["outline_rms_before_px"]
    after = [shot.camera.world_to_camera for shot in usdio.read_shots(folder.open_stage())]
    errors = np.array([pose_error(a, t) for a, t in zip(after, truth)])
    print(f"after: max {errors[:, 0].max():.3f} deg {errors[:, 1].max() * 1e3:.2f} mm, "
          f"mean {errors[:, 0].mean():.3f} deg {errors[:, 1].mean() * 1e3:.2f} mm")
    # from 1 deg / 4 mm each; the distance-field fit alone left 0.200 deg / 1.96 mm (its
    # staircase bias along the near-sphere's orbit), the pixel fit 0.043 deg / 0.36 mm
    assert errors[:, 0].max() < 0.1 and errors[:, 1].max() < 0.001
    record = json.loads((folder.path / "data" / "poses" / "refinement.json").read_text())
    assert record["shot_000"]["target"] == "mask"


def test_silhouettes_without_masks_are_refused_when_the_lit_rim_cannot_fix_the_pose(tmp_path, synthetic):
    """Without masks the target is the lit region: the rim in attached shadow has no edge, half
    the outline is left and the pose slides along it; the stage refuses, naming the shot."""
    folder, _ = _perturbed_capture(tmp_path, synthetic, masks=False)
    with pytest.raises(runner.StageError, match=r"silhouette refinement refused(.|\n)*shot_\d{3} \(lit region\)"):
        runner.run_stage(folder, "poses", poses_stage.Config(enabled=True))
    assert not folder.layer("poses").exists()


def test_features_only_still_refuses_an_untextured_object(tmp_path, synthetic):
    folder, _ = _perturbed_capture(tmp_path, synthetic, masks=True)
    with pytest.raises(runner.StageError, match="feature matches"):
        runner.run_stage(folder, "poses", poses_stage.Config(enabled=True, method="features"))
