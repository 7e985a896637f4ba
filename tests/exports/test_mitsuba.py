"""The Mitsuba 3 export: the ``lafortune_svbrdf`` BSDF plugin against this project's renderer,
its importance sampling (chi-square and albedo), the camera convention, and the plain USD export.

The llvm variant needs libLLVM (Debian: ``apt-get install libllvm19``, which ``.ci/run``
installs); without it these tests skip, saying so.
"""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdUtils

from pipeline import conventions, usdio
from pipeline.cli import main
from pipeline.evaluate import relight_error
from pipeline.exports import mitsuba as mitsuba_export
from pipeline.exports.packages import ExportError
from pipeline.manifest import Camera, Light, load_manifest
from pipeline.render.asset import load_asset
from pipeline.render.renderer import Geometry, render

#: The issue's bound on the relighting error between the two renderers.
RENDERER_BOUND = 0.03


@pytest.fixture(scope="module")
def mi():
    try:
        return mitsuba_export.set_variant()
    except RuntimeError as error:
        pytest.skip(str(error))


@pytest.fixture(scope="module")
def scenes(demo, tmp_path_factory, mi):
    """The demo asset exported with its held-out shots, 16 spp."""
    asset, root = demo
    out = tmp_path_factory.mktemp("mitsuba")
    assert main(["export", "mitsuba", str(asset), "-o", str(out), "--shots", str(root / "capture" / "heldout.json"),
                 "--spp", "16"]) == 0
    return out, root / "capture" / "heldout.json"


def test_the_export_is_self_contained_and_lists_its_shots(scenes):
    out, heldout = scenes
    listing = json.loads((out / "shots.json").read_text())
    assert len(listing["shots"]) == len(load_manifest(heldout, check_images=False).shots)
    for entry in listing["shots"]:
        assert (out / entry["scene"]).is_file()
    layers, assets, unresolved = UsdUtils.ComputeAllDependencies(Sdf.AssetPath(str(out / listing["asset"])))
    assert not unresolved and len(assets) >= 4
    assert all(Path(a).resolve().is_relative_to(out.resolve()) for a in assets)  # nothing points back


def test_mitsuba_renders_what_the_renderer_renders(scenes, capsys):
    """Same asset file, cameras and lights: the two renders agree within the issue's bound. A
    flipped st, a wrong frame, a half-pixel shift or a wrong 1/d^2 each breaks this."""
    out, heldout = scenes
    asset = load_asset(out / json.loads((out / "shots.json").read_text())["asset"])
    geometry = Geometry.from_asset(asset)
    errors = []
    for shot in load_manifest(heldout, check_images=False).shots:
        ours = render(asset, shot.camera, shot.light, supersampling=4, geometry=geometry)
        theirs = mitsuba_export.render_scene(out / f"{Path(shot.images[0]).stem}.xml")
        assert theirs.shape == ours.image.shape
        errors.append(relight_error(theirs, ours.image, ours.coverage))
    with capsys.disabled():
        print(f"\nMitsuba vs this renderer, demo held-out shots at 16 spp: {[round(e, 4) for e in errors]}")
    assert max(errors) <= RENDERER_BOUND


def test_the_camera_convention_matches_the_manifest(mi):
    """An off-centre principal point and a tilted camera: Mitsuba's ray through a pixel position
    is the manifest's (conventions.camera_rays) at the same position."""
    world_to_camera = conventions.look_at(np.array([0.3, -0.5, 0.2]), np.zeros(3))
    camera = Camera(64, 48, 80.0, 80.0, 27.5, 20.0, world_to_camera)
    props = mitsuba_export.sensor_properties(camera, "test camera")
    sensor = mi.load_dict({"type": "perspective", "fov_axis": "x", "fov": props["fov"],
                           "principal_point_offset_x": props["principal_point_offset_x"],
                           "principal_point_offset_y": props["principal_point_offset_y"],
                           "to_world": mi.ScalarTransform4f(props["to_world"].tolist()),
                           "film": {"type": "hdrfilm", "width": 64, "height": 48}})
    pixels = np.array([[0.5, 0.5], [27.5, 20.0], [63.2, 3.7], [10.0, 47.5]])
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(pixels[:, 0] / 64, pixels[:, 1] / 48), mi.Point2f(0.5, 0.5))
    origins, directions = conventions.camera_rays(pixels, camera.K, world_to_camera)
    np.testing.assert_allclose(np.asarray(ray.d).T, directions, atol=1e-5)
    offset = np.asarray(ray.o).T - origins  # Mitsuba starts its rays on the near clip plane
    np.testing.assert_allclose(np.cross(offset, directions), 0.0, atol=1e-6)


def test_the_lights_follow_the_manifest(mi, demo, tmp_path):
    """A point light's 1/d^2 and a directional light's irradiance, in both renderers, with a
    camera and lights that are not the capture's. The point light is ~2 units away: a falloff
    of 1/d instead of 1/d^2 (or none) would be 2x (4x) off."""
    asset_file, _ = demo
    asset = load_asset(asset_file)
    centre = asset.vertices.mean(axis=0)
    radius = float(np.linalg.norm(asset.vertices - centre, axis=1).max())
    eye = centre + radius * np.array([0.0, -6.0, 1.5])
    camera = Camera(48, 48, 60.0, 60.0, 24.0, 24.0, conventions.look_at(eye, centre))
    geometry = Geometry.from_asset(asset)
    usdc = mitsuba_export.export_mitsuba(asset_file, tmp_path, spp=16).with_suffix(".usdc")
    # without --shots: the capture's own shots, from the asset's rig, each a scene Mitsuba loads
    training = load_manifest(asset_file.parents[2] / "capture" / "capture.json", check_images=False).shots
    listing = json.loads((tmp_path / "shots.json").read_text())["shots"]
    assert len(listing) == len(training)
    assert len(mi.load_file(str(tmp_path / listing[0]["scene"])).sensors()) == 1
    for light in (Light("point", np.array([2.0, 1.5, 1.0]) * 4.0, position=centre + radius * np.array([10.0, -14.0, 12.0])),
                  Light("directional", np.array([0.7, 0.8, 0.9]), direction=np.array([0.0, -0.8, 0.6]))):
        scene = tmp_path / f"{light.kind}.xml"
        scene.write_text(mitsuba_export.shot_xml(usdc.with_suffix(".xml").name, camera, light, light.kind, 16))
        ours = render(asset, camera, light, supersampling=4, geometry=geometry)
        theirs = mitsuba_export.render_scene(scene)
        assert relight_error(theirs, ours.image, ours.coverage) <= RENDERER_BOUND, light.kind


def _lit_texels(asset, count: int, seed: int = 0):
    """``count`` random texels on the surface whose cluster has a lobe: their st centres."""
    height, width = asset.index.shape
    glossy = [c for c in range(asset.cluster_count) if np.any(asset.params[c, :, :, 1::3] != 0)]
    rows, cols = np.nonzero(np.isin(asset.index, glossy))
    picks = np.random.default_rng(seed).choice(len(rows), count, replace=False)
    return [(float((cols[k] + 0.5) / width), float(1.0 - (rows[k] + 0.5) / height)) for k in picks]


@pytest.mark.parametrize("theta", [15.0, 70.0])
def test_importance_sampling_draws_its_pdf(mi, demo, theta, tmp_path, monkeypatch):
    """Mitsuba's chi-square test: the directions ``sample()`` draws follow ``pdf()``."""
    from mitsuba.chi2 import BSDFAdapter, ChiSquareTest, SphericalDomain

    monkeypatch.chdir(tmp_path)  # a failing test dumps its tables (chi2_data.py) into the cwd

    asset_file, _ = demo
    t = math.radians(theta)
    for st in _lit_texels(load_asset(asset_file), 2):
        sample, pdf = BSDFAdapter(mitsuba_export.PLUGIN_NAME, f'<string name="filename" value="{asset_file}"/>',
                                  wi=mi.Vector3f(math.sin(t), 0.0, math.cos(t)), uv=mi.Point2f(*st))
        test = ChiSquareTest(domain=SphericalDomain(), sample_func=sample, pdf_func=pdf, sample_dim=3,
                             sample_count=300_000)
        assert test.run(), test.messages


def test_sample_weights_average_to_the_albedo(mi, demo):
    """``E[weight]`` of importance-sampled directions is the directional albedo, ``integral of f
    cos``, computed from ``eval`` on a fine grid: the weights are eval / pdf."""
    import drjit as dr

    asset_file, _ = demo
    bsdf = mi.load_dict({"type": "lafortune_svbrdf", "filename": str(asset_file)})
    ctx = mi.BSDFContext()
    for st in _lit_texels(load_asset(asset_file), 3, seed=1):
        wi = mi.Vector3f(math.sin(0.6), 0.0, math.cos(0.6))
        n = 1 << 20
        si = dr.zeros(mi.SurfaceInteraction3f, n)
        si.wi, si.uv = wi, mi.Point2f(*st)
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed(7, n)
        _, weight = bsdf.sample(ctx, si, sampler.next_1d(), sampler.next_2d())
        sampled = np.asarray(weight).mean(axis=1)
        # midpoint rule in (cos theta, phi): 1024 x 1024 cells, f cos per unit solid angle
        u, v = np.meshgrid((np.arange(1024) + 0.5) / 1024, (np.arange(1024) + 0.5) / 1024)
        cos_t, phi = u.ravel(), 2 * np.pi * v.ravel()
        sin_t = np.sqrt(1 - cos_t ** 2)
        wo = mi.Vector3f(sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t)
        grid = dr.zeros(mi.SurfaceInteraction3f, len(cos_t))
        grid.wi, grid.uv = wi, mi.Point2f(*st)
        quadrature = np.asarray(bsdf.eval(ctx, grid, wo)).sum(axis=1) * (2 * np.pi / len(cos_t))
        np.testing.assert_allclose(sampled, quadrature, rtol=0.03)


def test_a_camera_mitsuba_cannot_carry_is_one_error_naming_the_shot(demo, tmp_path, capsys):
    asset, root = demo
    capture = tmp_path / "capture"
    shutil.copytree(root / "capture", capture)
    manifest = json.loads((capture / "heldout.json").read_text())
    manifest["shots"][1]["camera"]["distortion"] = [0.1, 0.0, 0.0, 0.0, 0.0]
    bad = capture / "distorted.json"
    bad.write_text(json.dumps(manifest))
    code = main(["export", "mitsuba", str(asset), "-o", str(tmp_path / "out"), "--shots", str(bad)])
    err = capsys.readouterr().err
    assert code != 0 and "shot 1" in err and "distortion" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "out").exists()
    with pytest.raises(ExportError, match="fx"):
        mitsuba_export.sensor_properties(Camera(8, 8, 10.0, 11.0, 4.0, 4.0, np.eye(4)), "shot x")


def test_usd_export_is_the_published_asset_with_its_textures(demo, tmp_path):
    """``svbrdf export usd``: one layer, all three looks, no rig, every texture inside OUT, and
    the renderer reads it to the same SVBRDF as the original."""
    asset, _ = demo
    assert main(["export", "usd", str(asset), "-o", str(tmp_path)]) == 0
    usdc = next(tmp_path.glob("*.usdc"))
    layers, assets, unresolved = UsdUtils.ComputeAllDependencies(Sdf.AssetPath(str(usdc)))
    assert len(layers) == 1 and not unresolved
    assert {Path(a).parent.resolve() for a in assets} == {(tmp_path / "maps").resolve()}
    stage = Usd.Stage.Open(str(usdc))
    name = usdio.asset_name(stage)
    assert usdio.validation_errors(stage) == []
    assert not stage.GetPrimAtPath(usdio.rig_path(name)) and not stage.GetPrimAtPath(usdio.pipeline_path(name, "fit"))
    assert stage.GetPrimAtPath(usdio.material_path(name)).GetAttribute("outputs:mtlx:surface")
    original, copy = load_asset(asset), load_asset(usdc)
    np.testing.assert_array_equal(original.index, copy.index)
    np.testing.assert_array_equal(original.params, copy.params)
    np.testing.assert_allclose(original.corner_st, copy.corner_st)
