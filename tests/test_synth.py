"""Synthetic captures: valid manifests, pixels from the renderer core, shadows, truth, brackets."""
from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.geometry.mesh import load_mesh
from pipeline.imageio import read_linear
from pipeline.manifest import load_manifest
from pipeline.render.renderer import Geometry, render_surface
from pipeline.synth import MATERIALS, SynthConfig, icosphere, synth_scene, write_capture

SMALL = dict(width=48, height=48, shots=4, heldout=1, supersampling=1, truth_points=500)


def _renders(config, capture, shadows=True):
    """Render every training shot from what the capture folder holds (mesh.ply + manifest)."""
    mesh = load_mesh(capture.mesh)
    geometry = Geometry(mesh.vertices, mesh.faces, mesh.normals)
    brdf = synth_scene(config)[3]
    return [render_surface(geometry, s.camera, s.light, brdf, config.supersampling, shadows).image
            for s in capture.shots]


def test_capture_pixels_are_the_renderers_and_two_spheres_cast_shadows(tmp_path):
    config = SynthConfig(shape="two_spheres", noise=0.0, **SMALL)
    path = write_capture(tmp_path / "cap", config)
    capture = load_manifest(path)
    assert len(capture.shots) == 4 and len(load_manifest(tmp_path / "cap" / "heldout.json").shots) == 1
    rendered = _renders(config, capture)
    for shot, expected in zip(capture.shots, rendered):
        photo, _ = read_linear(shot.image, capture.color_space, capture.saturation)
        np.testing.assert_allclose(photo, expected, rtol=1e-6, atol=1e-7)
        assert photo.max() > 0.05
    unshadowed = _renders(config, capture, shadows=False)
    shadowed = [((u.sum(-1) > 1e-4) & (r.sum(-1) < 1e-6)).sum() for u, r in zip(unshadowed, rendered)]
    assert max(shadowed) >= 10, f"cast-shadow pixels per shot: {shadowed}"


def test_noise_is_relative_and_seeded(tmp_path):
    config = SynthConfig(shape="sphere", noise=0.01, **SMALL)
    a = load_manifest(write_capture(tmp_path / "a", config))
    b = load_manifest(write_capture(tmp_path / "b", config))
    clean = _renders(config, a)[0]
    photo_a, _ = read_linear(a.shots[0].image, a.color_space)
    photo_b, _ = read_linear(b.shots[0].image, b.color_space)
    np.testing.assert_array_equal(photo_a, photo_b)  # deterministic
    lit = clean.sum(-1) > 0.05
    assert np.std(photo_a[lit] / clean[lit] - 1.0) == pytest.approx(0.01, rel=0.15)
    assert (tmp_path / "a" / "capture.json").read_text() == (tmp_path / "b" / "capture.json").read_text()


def test_truth_has_the_shared_format(tmp_path, blob_dir):
    config = SynthConfig(shape="concave", materials=3, noise=0.0, **SMALL)
    write_capture(tmp_path / "cap", config)
    ours = np.load(tmp_path / "cap" / "truth.npz")
    shared = np.load(blob_dir / "truth.npz")
    assert set(ours.files) == set(shared.files)
    for key in shared.files:
        assert ours[key].dtype.kind == shared[key].dtype.kind and ours[key].ndim == shared[key].ndim, key
    assert ours["points"].shape == (500, 3)
    assert list(ours["material_names"]) == list(MATERIALS)[:3]
    assert set(np.unique(ours["material"])) == {0, 1, 2}  # patches of every material
    np.testing.assert_allclose(np.linalg.norm(ours["normals"], axis=1), 1.0, atol=1e-5)
    # a point's truth BRDF is its material's, modulated smoothly (rho_d within the variation)
    for m, name in enumerate(ours["material_names"]):
        rho = np.array(MATERIALS[str(name)][0])
        ratio = ours["rho_d"][ours["material"] == m] / rho
        assert np.all(np.abs(ratio - 1.0) <= config.variation + 1e-6)


def test_brackets_are_srgb_pngs_that_merge_back_to_the_radiance(tmp_path):
    from pipeline.evaluate import load_photograph

    config = SynthConfig(shape="sphere", noise=0.0, brackets=4, light="directional", **SMALL)
    capture = load_manifest(write_capture(tmp_path / "cap", config))
    assert capture.color_space == "srgb_tx"
    shot = capture.shots[0]
    assert len(shot.brackets) == 4 and all(b.image.suffix == ".png" for b in shot.brackets)
    exposures = [b.exposure for b in shot.brackets]
    assert exposures[-1] / exposures[0] == pytest.approx(2.0 ** 8)
    merged, _, _, _ = load_photograph(shot, capture)
    clean = _renders(config, capture)[0]
    lit = clean > 0.01
    assert np.median(np.abs(merged[lit] / clean[lit] - 1.0)) < 0.01  # 8-bit quantisation only


def test_icosphere_is_closed_and_outward():
    vertices, faces = icosphere(2)
    assert len(faces) == 20 * 4 ** 2 and len(vertices) == 10 * 4 ** 2 + 2
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    outward = np.einsum("ij,ij->i", np.cross(b - a, c - a), a + b + c)
    assert (outward > 0).all()


def test_config_is_validated():
    with pytest.raises(ValueError, match="shape"):
        synth_scene(SynthConfig(shape="torus"))
    with pytest.raises(ValueError, match="brackets"):
        synth_scene(SynthConfig(brackets=1))
    assert json.loads(json.dumps(SynthConfig().__dict__))["shape"] == "blob"
