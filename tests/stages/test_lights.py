"""The lights stage on synthetic grey-card and mirror-sphere shots of a capture with wrong lights."""
import functools
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline import imageio, runner, usdio
from pipeline.acquisition import scenes
from pipeline.manifest import Light
from pipeline.stages import lights as lights_stage

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "acquisition"))
from test_light_calibration import SPHERES, close_up  # noqa: E402

TRUE_LIGHTS = [np.array([0.05, -0.1, 0.4]), np.array([-0.2, 0.15, 0.5])]
TRUE_INTENSITY = np.array([0.31, 0.28, 0.25])
ALBEDO = [0.18, 0.19, 0.17]


@pytest.fixture(autouse=True)
def lights_in_stage_order(monkeypatch):
    # The runner's STAGE_ORDER gets a "lights" entry after "poses" (change requested from the
    # lead); until it lands the tests run the stage in that position.
    if "lights" not in runner.STAGE_ORDER:
        order = list(runner.STAGE_ORDER)
        order.insert(order.index("poses") + 1, "lights")
        monkeypatch.setattr(runner, "STAGE_ORDER", tuple(order))


@functools.lru_cache(maxsize=None)
def sphere_image(shot: int, sphere: int) -> np.ndarray:
    """Close-up of one mirror sphere under the true light of a shot, 1 % noise (cached: the
    tests share the renders)."""
    rng = np.random.default_rng([shot, sphere])
    image = scenes.render_mirror_spheres(close_up(SPHERES[sphere][0]), SPHERES, TRUE_LIGHTS[shot], 0.02, supersampling=4)
    return image * (1 + 0.01 * rng.standard_normal(image.shape)).astype(np.float32)


def make_capture(tmp_path, radius_in_manifest=0.03, calibration=True):
    vertices, faces = scenes.icosphere(2, 0.05)
    scenes.write_mesh(tmp_path / "mesh.ply", vertices, faces)
    imageio.write_image(tmp_path / "images/blank.exr", np.zeros((96, 96, 3), np.float32), "half")
    rng = np.random.default_rng(5)
    shots, sphere_images = [], []
    for index, (w2c, light) in enumerate(zip(scenes.ring_cameras(2, 0.4), TRUE_LIGHTS)):
        # The manifest's light positions are off by ~1 cm, its intensity by 60 %.
        wrong = light + rng.normal(scale=0.006, size=3)
        shots.append({"camera": scenes.camera_dict(w2c, 96, 96, 150.0), "light": {"position": wrong.tolist()},
                      "image": "images/blank.exr"})
        for k, (centre, _) in enumerate(SPHERES if calibration else ()):
            name = f"calib/spheres_{index}_{k}.exr"
            camera = close_up(centre)
            imageio.write_image(tmp_path / name, sphere_image(index, k), "half")
            sphere_images.append({"image": name, "shot": index, "camera": scenes.camera_dict(camera.world_to_camera, 256, 256, 800.0)})
    card_w2c = scenes.look_at([0.05, -0.35, 0.3], [0, 0, 0])
    card_camera = scenes.camera_from_dict(scenes.camera_dict(card_w2c, 192, 160, 260.0))
    card = scenes.render_grey_card(card_camera, np.zeros(3), [0, 0, 1.0], 0.05, np.array(ALBEDO),
                                   Light("point", TRUE_INTENSITY, position=TRUE_LIGHTS[0]), exposure=2.0)
    imageio.write_image(tmp_path / "calib/card.exr", card * (1 + 0.01 * rng.standard_normal(card.shape)), "float")
    extra = {}
    if calibration:
        extra["calibration"] = {
            "mirror_spheres": {"spheres": [{"centre": c.tolist(), "radius": radius_in_manifest} for c, _ in SPHERES],
                               "images": sphere_images},
            "grey_card": {"albedo": ALBEDO, "centre": [0, 0, 0], "normal": [0, 0, 1], "radius": 0.04,
                          "images": [{"image": "calib/card.exr", "shot": 0, "exposure": 2.0,
                                      "camera": scenes.camera_dict(card_w2c, 192, 160, 260.0)}]}}
    manifest = scenes.write_manifest(tmp_path, "lighttest", "mesh.ply", shots, light_intensity=(0.5, 0.5, 0.5), **extra)
    return scenes.ingest(manifest, tmp_path / "out")


def test_lights_calibrated_within_2_mm_and_2_percent(tmp_path):
    folder = make_capture(tmp_path)
    before = usdio.read_shots(folder.open_stage())
    result = runner.run_stage(folder, "lights")
    assert result["status"] == "ran"
    shots = usdio.read_shots(folder.open_stage())
    for shot, old, truth in zip(shots, before, TRUE_LIGHTS):
        error_mm = np.linalg.norm(shot.light.position - truth) * 1e3
        print(f"{shot.name}: position error {np.linalg.norm(old.light.position - truth) * 1e3:.2f} mm -> {error_mm:.3f} mm")
        assert error_mm < 2.0
        relative = np.abs(shot.light.intensity / TRUE_INTENSITY - 1)
        print(f"{shot.name}: intensity relative error {relative.max():.4%}")
        assert relative.max() < 0.02
    record = json.loads((folder.path / "data/lights/calibration.json").read_text())
    assert set(record["positions"]) == {"shot_000", "shot_001"} and record["intensity"]["pixels"] > 1000
    print("lights figures", result["figures"])


def test_wrong_sphere_radius_is_refused_and_nothing_written(tmp_path):
    folder = make_capture(tmp_path, radius_in_manifest=0.027)
    with pytest.raises(runner.StageError, match="highlight rays miss"):
        runner.run_stage(folder, "lights")
    assert not folder.layer("lights").exists()


def test_not_applicable_without_calibration(tmp_path):
    folder = make_capture(tmp_path, calibration=False)
    assert runner.run_stage(folder, "lights")["status"] == "not applicable"
    assert runner.run_stage(folder, "lights", lights_stage.Config(enabled=False))["status"] == "not applicable"


def test_bad_calibration_section_names_the_keys(tmp_path):
    folder = make_capture(tmp_path)
    data, manifest = lights_stage._manifest_data(type("Ctx", (), {"stage": folder.open_stage(), "name": "lighttest"}))
    data["calibration"]["grey_card"]["radius"] = -1
    data["calibration"]["mirror_spheres"]["images"][0]["shot"] = 7
    shots = {shot.index: shot for shot in usdio.read_shots(folder.open_stage())}
    with pytest.raises(runner.StageError) as error:
        lights_stage.parse_calibration(data, manifest, shots)
    assert "calibration.grey_card.radius" in str(error.value)
    assert "calibration.mirror_spheres.images[0].shot" in str(error.value)
