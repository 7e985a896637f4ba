"""The poses stage: a textured synthetic capture with poses perturbed by 1 degree and 4 mm."""
import functools

import numpy as np
import pytest

from pipeline import conventions, imageio, runner, usdio
from pipeline.acquisition import scenes
from pipeline.geometry.mesh import vertex_normals
from pipeline.geometry.raycast import RayCaster
from pipeline.manifest import Light
from pipeline.stages import poses as poses_stage

SIZE, FOCAL, SHOTS = 384, 600.0, 10
LIGHT = Light("point", np.full(3, 0.1), position=np.array([0.25, -0.2, 0.3]))


@functools.lru_cache(maxsize=None)
def true_scene():
    """The bumpy object, its true cameras and their renders (shared by the tests)."""
    vertices, faces = scenes.bumpy_grid_sphere(121, 120, radius=0.05)
    caster, normals = RayCaster(vertices, faces), vertex_normals(vertices, faces)
    truth = [scenes.look_at(conventions.camera_centre(w) + [0, 0, 0.045 * (-1) ** k], [0, 0, 0])
             for k, w in enumerate(scenes.ring_cameras(SHOTS, 0.22, elevation_deg=25, spread_deg=135, start_deg=-67.5))]
    images = [scenes.render_textured(caster, vertices, faces, normals,
                                     scenes.camera_from_dict(scenes.camera_dict(w, SIZE, SIZE, FOCAL)), LIGHT)
              for w in truth]
    return vertices, faces, truth, images


def make_capture(tmp_path, textured=True, refine_poses=False):
    vertices, faces, truth, images = true_scene()
    scenes.write_mesh(tmp_path / "mesh.ply", vertices, faces)
    rng = np.random.default_rng(11)
    shots = []
    for index, (w2c, image) in enumerate(zip(truth, images)):
        name = f"images/shot_{index:03d}.exr"
        imageio.write_image(tmp_path / name, image if textured else np.zeros_like(image), "half")
        perturbed = scenes.perturb_pose(w2c, 1.0, 0.004, rng)
        shots.append({"camera": scenes.camera_dict(perturbed, SIZE, SIZE, FOCAL),
                      "light": {"position": LIGHT.position.tolist()}, "image": name})
    extra = {"refine_poses": True} if refine_poses else {}
    manifest = scenes.write_manifest(tmp_path, "posetest", "mesh.ply", shots, light_intensity=LIGHT.intensity, **extra)
    return scenes.ingest(manifest, tmp_path / "out"), truth


def test_refined_poses_within_0_1_degree_and_0_5_mm(tmp_path):
    folder, truth = make_capture(tmp_path, refine_poses=True)
    before = [shot.camera.world_to_camera for shot in usdio.read_shots(folder.open_stage())]
    result = runner.run_stage(folder, "poses")
    assert result["status"] == "ran"
    figures = result["figures"]
    print("poses figures", figures)
    assert figures["reprojection_after_px"] < 0.5 < figures["reprojection_before_px"]
    after = [shot.camera.world_to_camera for shot in usdio.read_shots(folder.open_stage())]
    worst_before = np.max([scenes.pose_error(b, t) for b, t in zip(before, truth)], axis=0)
    errors = np.array([scenes.pose_error(a, t) for a, t in zip(after, truth)])
    print(f"pose error before: {worst_before[0]:.3f} deg {worst_before[1] * 1e3:.2f} mm; after (max): "
          f"{errors[:, 0].max():.4f} deg {errors[:, 1].max() * 1e3:.3f} mm; mean {errors[:, 0].mean():.4f} deg "
          f"{errors[:, 1].mean() * 1e3:.3f} mm")
    assert worst_before[0] > 0.99 and worst_before[1] > 0.0039
    assert errors[:, 0].max() <= 0.1 and errors[:, 1].max() <= 0.0005
    # Intrinsics untouched (refine_focal off).
    camera = usdio.read_shots(folder.open_stage())[0].camera
    assert np.allclose([camera.fx, camera.fy, camera.cx, camera.cy], [FOCAL, FOCAL, SIZE / 2, SIZE / 2])


def test_untextured_images_are_refused(tmp_path):
    folder, _ = make_capture(tmp_path, textured=False)
    with pytest.raises(runner.StageError, match="feature matches"):
        runner.run_stage(folder, "poses", poses_stage.Config(enabled=True))
    assert not folder.layer("poses").exists()


def test_opt_in(tmp_path):
    folder, _ = make_capture(tmp_path, textured=False)
    assert runner.run_stage(folder, "poses")["status"] == "not applicable"


@pytest.mark.e2e
def test_relighting_after_refinement_close_to_true_poses(tmp_path):
    """Issue 6: the whole pipeline after pose refinement relights within 1.2x of true poses."""
    from pipeline import evaluate
    from pipeline.brdf.materials import MaterialFitConfig

    vertices, faces, truth, _ = true_scene()
    caster, normals = RayCaster(vertices, faces), vertex_normals(vertices, faces)
    # held-out: two new views under new lights, rendered with the true poses
    heldout_dir = tmp_path / "heldout"
    (heldout_dir / "images").mkdir(parents=True)
    scenes.write_mesh(heldout_dir / "mesh.ply", vertices, faces)
    shots = []
    for k, w2c in enumerate(scenes.ring_cameras(2, 0.22, elevation_deg=40, spread_deg=60, start_deg=-30)):
        light = Light("point", LIGHT.intensity, position=np.array([0.2 - 0.4 * k, -0.25, 0.25]))
        image = scenes.render_textured(caster, vertices, faces, normals,
                                       scenes.camera_from_dict(scenes.camera_dict(w2c, SIZE, SIZE, FOCAL)), light)
        imageio.write_image(heldout_dir / f"images/heldout_{k}.exr", image, "float")
        shots.append({"camera": scenes.camera_dict(w2c, SIZE, SIZE, FOCAL), "image": f"images/heldout_{k}.exr",
                      "light": {"position": light.position.tolist(), "intensity": light.intensity.tolist()}})
    heldout = scenes.write_manifest(heldout_dir, "posetest", "mesh.ply", shots, light_intensity=LIGHT.intensity,
                                    filename="heldout.json")
    fit = {"fit": MaterialFitConfig(materials=1)}

    def relight(folder):
        runner.run_pipeline(folder, fit)
        return evaluate.evaluate_asset(folder.interface, heldout, folder.path.parent / "eval",
                                       progress=False)["mean_relight_error"]

    refined_folder, _ = make_capture(tmp_path / "refined", refine_poses=True)
    refined = relight(refined_folder)
    true_folder, _ = make_capture(tmp_path / "true")
    # the same capture with the true poses: override the perturbed cameras in the manifest
    manifest = true_folder.path.parent.parent / "capture.json"
    data = __import__("json").loads(manifest.read_text())
    for shot, w2c in zip(data["shots"], truth):
        shot["camera"]["world_to_camera"] = w2c.tolist()
    manifest.write_text(__import__("json").dumps(data))
    true_folder = scenes.ingest(manifest, tmp_path / "true" / "out")
    with_true_poses = relight(true_folder)
    print(f"relighting error: true poses {with_true_poses:.4f}, refined poses {refined:.4f} "
          f"(ratio {refined / with_true_poses:.3f})")
    assert refined <= 1.2 * with_true_poses
