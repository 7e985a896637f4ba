"""Grey-card intensity and mirror-sphere light positions on rendered calibration images."""
import numpy as np
import pytest

from pipeline import conventions
from pipeline.acquisition import lights, scenes
from pipeline.manifest import Light

SPHERES = [(np.array([-0.12, -0.07, 0.0]), 0.03), (np.array([0.12, -0.07, 0.0]), 0.03),
           (np.array([0.0, 0.14, 0.0]), 0.03)]
VIEW = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])


def close_up(centre, size=256, focal=800.0, distance=0.25):
    """A 256 px view of one sphere from 25 cm (the sphere ~190 px across)."""
    return scenes.camera_from_dict(scenes.camera_dict(scenes.look_at(centre + distance * VIEW, centre), size, size, focal))


def sphere_rays(light_position, noise=0.0, rng=None):
    points, directions = [], []
    for centre, radius in SPHERES:
        camera = close_up(centre)
        image = scenes.render_mirror_spheres(camera, SPHERES, light_position, 0.02, supersampling=4)
        if noise:
            image = image * (1 + noise * rng.standard_normal(image.shape)).astype(np.float32)
        highlight = lights.find_highlight(image, camera, centre, radius, window=6)
        points.append(highlight.point)
        directions.append(highlight.direction)
    return np.array(points), np.array(directions)


def test_highlight_lies_at_the_specular_point():
    light = np.array([0.1, -0.05, 0.45])
    centre, radius = SPHERES[0]
    camera = close_up(centre)
    image = scenes.render_mirror_spheres(camera, SPHERES, light, 0.02, supersampling=4)
    highlight = lights.find_highlight(image, camera, centre, radius)
    # Law of reflection at the found point: the normal bisects the directions to eye and light.
    eye = conventions.camera_centre(camera.world_to_camera)
    normal = (highlight.point - centre) / radius
    to_eye = (eye - highlight.point) / np.linalg.norm(eye - highlight.point)
    to_light = (light - highlight.point) / np.linalg.norm(light - highlight.point)
    half = (to_eye + to_light) / np.linalg.norm(to_eye + to_light)
    assert np.degrees(np.arccos(min(half @ normal, 1.0))) < 0.1
    assert lights.find_highlight(np.zeros_like(image), camera, centre, radius) is None


@pytest.mark.parametrize("light", [[0.05, -0.1, 0.4], [-0.2, 0.15, 0.5]])
def test_light_position_within_2_mm(light):
    light = np.array(light)
    points, directions = sphere_rays(light, noise=0.01, rng=np.random.default_rng(3))
    fit = lights.triangulate_rays(points, directions)
    error_mm = np.linalg.norm(fit.position - light) * 1e3
    print(f"light position error {error_mm:.3f} mm, ray rms {fit.rms_distance * 1e3:.3f} mm")
    assert error_mm < 2.0 and fit.rays == 3


def test_parallel_rays_are_refused():
    with pytest.raises(lights.CalibrationError, match="parallel"):
        lights.triangulate_rays(np.array([[0, 0, 0], [0.1, 0, 0]]), np.array([[0, 0, 1.0], [0, 0, 1.0]]))
    with pytest.raises(lights.CalibrationError, match="at least two"):
        lights.triangulate_rays(np.zeros((1, 3)), np.array([[0, 0, 1.0]]))


@pytest.mark.parametrize("kind", ["point", "directional"])
def test_grey_card_intensity_within_2_percent(kind):
    truth = np.array([0.31, 0.28, 0.25]) if kind == "point" else np.array([1.1, 1.0, 0.9])
    light = (Light("point", truth, position=np.array([0.2, -0.1, 0.45])) if kind == "point"
             else Light("directional", truth, direction=np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])))
    camera = scenes.camera_from_dict(scenes.camera_dict(scenes.look_at([0.05, -0.35, 0.3], [0, 0, 0]), 192, 160, 260.0))
    centre, normal, albedo = np.zeros(3), np.array([0.0, 0.0, 1.0]), np.array([0.18, 0.19, 0.17])
    image = scenes.render_grey_card(camera, centre, normal, 0.05, albedo, light, exposure=2.0)
    image *= 1 + 0.01 * np.random.default_rng(0).standard_normal(image.shape)
    index, points = lights.card_pixels(camera, centre, normal, 0.04)
    shading = lights.card_shading(points, normal, light)
    fit = lights.fit_intensity([(image.reshape(-1, 3)[index] / 2.0, shading)], albedo)
    relative = np.abs(fit.intensity / truth - 1)
    print(f"{kind} intensity relative error {relative.max():.4%} over {fit.pixels} pixels")
    assert relative.max() < 0.02 and fit.pixels > 1000
    # The wrong albedo gives the wrong intensity: the fit depends on the card's reflectance.
    wrong = lights.fit_intensity([(image.reshape(-1, 3)[index] / 2.0, shading)], 2 * albedo)
    assert np.allclose(wrong.intensity, fit.intensity / 2, rtol=1e-6)


def test_grey_card_outside_the_view_is_refused():
    camera = scenes.camera_from_dict(scenes.camera_dict(scenes.look_at([0, -0.35, 0.3], [0, 0, 0]), 64, 64, 100.0))
    index, points = lights.card_pixels(camera, np.array([5.0, 0, 0]), np.array([0, 0, 1.0]), 0.01)
    with pytest.raises(lights.CalibrationError, match="usable pixels"):
        lights.fit_intensity([(np.zeros((len(index), 3)), np.ones(len(index)))], 0.18)
