"""The meshprep stage: clean meshes untouched, planted defects repaired, decimation keeps silhouettes."""
import sys
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf

from pipeline import conventions, imageio, runner, usdio
from pipeline.acquisition import scenes
from pipeline.geometry.raycast import RayCaster
from pipeline.stages import meshprep

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "acquisition"))
from test_meshclean import edge_face_counts, planted_defects  # noqa: E402

SIZE, FOCAL = 256, 400.0


def capture_of(tmp_path, vertices, faces, shots=6):
    """Ingest a capture of the mesh: ``shots`` cameras around it (images blank: meshprep reads none)."""
    scenes.write_mesh(tmp_path / "mesh.ply", vertices, faces)
    imageio.write_image(tmp_path / "images/blank.exr", np.zeros((SIZE, SIZE, 3), np.float32), "half")
    entries = [{"camera": scenes.camera_dict(w2c, SIZE, SIZE, FOCAL), "light": {"position": [0.3, 0.1, 0.4]},
                "image": "images/blank.exr"} for w2c in scenes.ring_cameras(shots, 0.3, elevation_deg=25)]
    return scenes.ingest(scenes.write_manifest(tmp_path, "prep", "mesh.ply", entries), tmp_path / "out")


def full_silhouette(caster, camera):
    """Coverage at the shot's full resolution (independent of the stage's reduced-size check)."""
    pixels = conventions.pixel_centres(camera.width, camera.height).reshape(-1, 2)
    origins, directions = conventions.camera_rays(pixels, camera.K, camera.world_to_camera)
    return caster.intersect(origins, directions).hit


def test_clean_mesh_stays_bit_identical(tmp_path):
    vertices, faces = scenes.icosphere(3, 0.05)
    folder = capture_of(tmp_path, vertices, faces)
    mesh_before = usdio.read_mesh(folder.open_stage())
    result = runner.run_stage(folder, "meshprep")
    assert result["status"] == "ran" and result["figures"]["changed"] is False
    layer = Sdf.Layer.FindOrOpen(str(folder.layer("meshprep")))
    assert not layer.GetPrimAtPath(usdio.mesh_path("prep"))  # nothing authored over the mesh
    mesh_after = usdio.read_mesh(folder.open_stage())
    assert np.array_equal(mesh_after.vertices, mesh_before.vertices)
    assert np.array_equal(mesh_after.faces, mesh_before.faces)
    assert np.array_equal(mesh_after.normals, mesh_before.normals)


def test_planted_defects_are_repaired_in_the_mesh_layer(tmp_path):
    vertices, faces = planted_defects()
    folder = capture_of(tmp_path, vertices, faces)
    figures = runner.run_stage(folder, "meshprep")["figures"]
    print("meshprep repair figures", figures)
    assert figures["duplicate_vertices"] == 10 and figures["duplicate_faces"] == 4
    assert figures["zero_area_faces"] == 3 and figures["non_manifold_faces"] >= 1
    assert figures["small_piece_faces"] >= 4 and figures["unreferenced_vertices"] >= 5
    mesh = usdio.read_mesh(folder.open_stage())
    assert len(mesh.faces) == 5120 and (edge_face_counts(mesh.faces) == 2).all()
    # Recomputed normals point outwards on the sphere.
    radial = mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True)
    assert np.einsum("ij,ij->i", mesh.normals, radial).min() > 0.99


def test_decimation_500k_to_50k_keeps_every_silhouette(tmp_path):
    vertices, faces = scenes.bumpy_grid_sphere(501, 500)
    assert len(faces) == 500_000
    folder = capture_of(tmp_path, vertices, faces)
    figures = runner.run_stage(folder, "meshprep", meshprep.Config(target_faces=50_000,
                                                                  silhouette_scale=0.5))["figures"]
    stage = folder.open_stage()
    mesh = usdio.read_mesh(stage)
    assert abs(len(mesh.faces) - 50_000) <= 1000 and figures["faces_before"] == 500_000
    ious = []
    original, decimated = RayCaster(vertices, faces), RayCaster(mesh.vertices, mesh.faces)
    for shot in usdio.read_shots(stage):
        before, after = full_silhouette(original, shot.camera), full_silhouette(decimated, shot.camera)
        ious.append((before & after).sum() / (before | after).sum())
    print("silhouette IoU per shot", np.round(ious, 5), "stage check", figures["min_silhouette_iou"])
    assert min(ious) >= 0.98 and figures["min_silhouette_iou"] >= 0.98


def test_decimation_that_loses_the_silhouette_is_refused(tmp_path):
    vertices, faces = scenes.bumpy_grid_sphere(101, 100)
    folder = capture_of(tmp_path, vertices, faces, shots=3)
    with pytest.raises(runner.StageError, match="silhouette IoU .* shot_00"):
        runner.run_stage(folder, "meshprep", meshprep.Config(target_faces=40, min_silhouette_iou=0.99))
    assert not folder.layer("meshprep").exists()


def test_contradictory_targets_are_refused(tmp_path):
    vertices, faces = scenes.icosphere(2, 0.05)
    folder = capture_of(tmp_path, vertices, faces, shots=1)
    with pytest.raises(runner.StageError, match="not both"):
        runner.run_stage(folder, "meshprep", meshprep.Config(target_faces=100, max_error=1e-3))
