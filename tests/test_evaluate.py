"""Relighting error: the definition, the shared tool, and evaluate_asset end to end."""
from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.evaluate import clip_like_photo, evaluate_asset, interior_mask, relight_error
from pipeline.geometry.mesh import vertex_normals
from pipeline.imageio import read_raw, write_image
from pipeline.manifest import Camera, Light, load_manifest
from pipeline.render.renderer import Geometry, coverage_mask, render
from pipeline.render.asset import load_asset
from pipeline.synth import SynthConfig, look_at, synth_scene, write_ply

sys.path.insert(0, str(Path(__file__).resolve().parent / "render"))
from asset_writer import mesh_transform, sphere_asset  # noqa: E402

#: The shared tool the issues quote, beside the checkout (CI puts ../shared there).
TOOL = Path(__file__).resolve().parents[2] / "shared" / "tools" / "relight_error.py"


@pytest.fixture(scope="module")
def tool():
    if not TOOL.is_file():
        pytest.skip(f"{TOOL} not available")
    spec = importlib.util.spec_from_file_location("shared_relight_error", TOOL)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def photo_and_coverage():
    """A noiseless synthetic photograph (object inside a background border) and its coverage."""
    config = SynthConfig(shape="two_spheres", shots=1, heldout=0, width=96, height=96, supersampling=1)
    vertices, faces, normals, brdf, train, _ = synth_scene(config)
    geometry = Geometry(vertices, faces, normals)
    camera, light = train[0]
    from pipeline.render.renderer import render_surface

    result = render_surface(geometry, camera, light, brdf)
    return result.image.astype(np.float64), result.coverage


def test_interior_needs_all_eight_neighbours():
    photo = np.zeros((8, 8, 3))
    photo[1:7, 1:7] = 1.0
    mask = interior_mask(photo, np.ones((8, 8), bool))
    assert mask.sum() == 16 and mask[2:6, 2:6].all()
    # a full image: the border has missing neighbours and is never interior (no wrap-around)
    assert interior_mask(np.ones((8, 8, 3)), np.ones((8, 8), bool)).sum() == 36


def test_relight_error_matches_the_shared_tool(tool, photo_and_coverage):
    photo, coverage = photo_and_coverage
    assert not coverage[0].any() and not coverage[:, 0].any()  # background border: no wrap effects
    rng = np.random.default_rng(5)
    render = photo * (1.0 + 0.05 * rng.standard_normal(photo.shape)) + 0.002
    mine = relight_error(render, photo, coverage)
    theirs = tool.relight_error(render, photo, coverage=coverage)
    assert mine > 0.01
    assert mine == pytest.approx(theirs, rel=1e-12)
    # and with the photograph's clip applied to the render (linear file units: a plain minimum)
    level = float(np.percentile(photo[coverage], 95))
    clipped_photo = np.minimum(photo, level)
    clipped = clip_like_photo(render.astype(np.float32), level, "lin_rec709")
    np.testing.assert_allclose(clipped, np.minimum(render, level), rtol=1e-6)
    assert relight_error(clipped, clipped_photo, coverage) == pytest.approx(
        tool.relight_error(np.minimum(render, level), clipped_photo, coverage=coverage), rel=1e-5)


def _rig(size=64):
    target = np.array([0.01, -0.02, 0.03])
    rig = []
    for eye, offset in (([0.3, 0.1, 0.12], [0.0, 0.12, 0.08]), ([-0.2, 0.25, 0.05], [0.1, 0.0, 0.1])):
        eye = target + np.array(eye)
        camera = Camera(size, size, 2.0 * size, 2.0 * size, size / 2, size / 2, look_at(eye, target))
        rig.append((camera, Light("point", np.array([0.3, 0.29, 0.27]), position=eye + np.array(offset))))
    return rig


def _camera_json(camera):
    return {"width": camera.width, "height": camera.height, "fx": camera.fx, "fy": camera.fy,
            "cx": camera.cx, "cy": camera.cy, "world_to_camera": camera.world_to_camera.tolist()}


def test_evaluate_asset_end_to_end(tmp_path, tool):
    """Shot 0: an EXR photograph under a light 10% weaker than the manifest says, so the render
    is 1.1 x the photo and the error is known from the shared tool. Shot 1: a 16-bit PNG with
    exposure 4 whose highlights clip at 1.0: only a render clipped the same way matches it."""
    path, _ = sphere_asset(tmp_path / "asset", transform=mesh_transform())
    asset = load_asset(path)
    capture = tmp_path / "capture"
    (capture / "images").mkdir(parents=True)
    write_ply(capture / "mesh.ply", asset.vertices, asset.faces, vertex_normals(asset.vertices, asset.faces))
    shots, photos = [], []
    for i, (camera, light) in enumerate(_rig()):
        radiance = render(asset, camera, light, supersampling=2).image
        entry = {"camera": _camera_json(camera), "light": {"position": light.position.tolist()}}
        if i == 0:
            write_image(capture / "images/a.exr", radiance, "float")
            entry.update(image="images/a.exr", light={"position": light.position.tolist(),
                                                      "intensity": (1.1 * light.intensity).tolist()})
        else:
            code = np.round(np.clip(4.0 * radiance, 0.0, 1.0) * 65535).astype(np.uint16)
            write_image(capture / "images/b.png", code, "uint16")
            entry.update(image="images/b.png", exposure=4.0, light={"position": light.position.tolist(),
                                                                    "intensity": light.intensity.tolist()})
        shots.append(entry)
        photos.append(radiance)
    manifest = {"format": "svbrdf-capture/1", "name": "sphere", "mesh": "mesh.ply",
                "color_space": "lin_rec709", "shots": shots}
    (capture / "heldout.json").write_text(json.dumps(manifest))

    out = tmp_path / "eval"
    report = evaluate_asset(path, capture / "heldout.json", out, supersampling=2, progress=False)

    loaded = load_manifest(capture / "heldout.json")
    coverage0 = coverage_mask(Geometry.from_asset(asset), loaded.shots[0].camera)
    expected = tool.relight_error(1.1 * photos[0].astype(np.float64), photos[0].astype(np.float64), coverage=coverage0)
    assert report["shots"][0]["relight_error"] == pytest.approx(expected, rel=1e-4)
    assert report["shots"][0]["relight_error"] == pytest.approx(0.1, rel=0.1)

    photo1 = read_raw(capture / "images/b.png")[0].astype(np.float64)
    assert (photo1 >= 1.0).any(), "the fixture must clip"
    coverage1 = coverage_mask(Geometry.from_asset(asset), loaded.shots[1].camera)
    assert tool.relight_error(4.0 * photos[1], photo1, coverage=coverage1) > 0.05  # unclipped: wrong
    assert report["shots"][1]["relight_error"] < 1e-3  # clipped like the photo: right

    assert report["mean_relight_error"] == pytest.approx(np.mean([s["relight_error"] for s in report["shots"]]))
    on_disk = json.loads((out / "evaluate.json").read_text())
    assert on_disk["shots"][1]["psnr"] > 50
    for stem in ("a", "b"):
        image, info = read_raw(out / f"{stem}.exr")
        assert (info.width, info.height) == (64, 64)
        coverage, _ = read_raw(out / f"{stem}_coverage.png")
        compare, info = read_raw(out / f"{stem}_compare.png")
        assert (info.width, info.height) == (3 * 64, 64)
        assert coverage[..., 0].any()
    written, _ = read_raw(out / "b.exr")
    np.testing.assert_allclose(written, 4.0 * photos[1], rtol=1e-5)  # render x exposure, unclipped


def test_evaluate_scores_another_renderers_images(tmp_path):
    """``renders=``: images of the shots made elsewhere (linear radiance at exposure 1, named like
    the photographs) are scored on the same blocks, exposed and clipped like the photographs: the
    asset's own renders give the same figures, a 10 % brighter one an error, a missing one a clear
    error."""
    path, _ = sphere_asset(tmp_path / "asset", transform=mesh_transform())
    asset = load_asset(path)
    capture = tmp_path / "capture"
    (capture / "images").mkdir(parents=True)
    write_ply(capture / "mesh.ply", asset.vertices, asset.faces, vertex_normals(asset.vertices, asset.faces))
    renders = tmp_path / "renders"
    renders.mkdir()
    shots = []
    for i, (camera, light) in enumerate(_rig()):
        radiance = render(asset, camera, light, supersampling=2).image
        code = np.round(np.clip(2.0 * radiance, 0.0, 1.0) * 65535).astype(np.uint16)  # clips
        write_image(capture / f"images/p{i}.png", code, "uint16")
        write_image(renders / f"p{i}.exr", (1.1 if i == 0 else 1.0) * radiance, "float")
        shots.append({"camera": _camera_json(camera), "image": f"images/p{i}.png", "exposure": 2.0,
                      "light": {"position": light.position.tolist(), "intensity": light.intensity.tolist()}})
    manifest = {"format": "svbrdf-capture/1", "name": "sphere", "mesh": "mesh.ply",
                "color_space": "lin_rec709", "shots": shots}
    (capture / "heldout.json").write_text(json.dumps(manifest))

    own = evaluate_asset(path, capture / "heldout.json", tmp_path / "own", supersampling=2, progress=False)
    other = evaluate_asset(path, capture / "heldout.json", tmp_path / "other", progress=False, renders=renders)
    assert other["renders"] == str(renders.resolve())
    assert other["shots"][1]["relight_error"] == pytest.approx(own["shots"][1]["relight_error"], abs=1e-6)
    assert own["shots"][0]["relight_error"] < 1e-3 < other["shots"][0]["relight_error"]
    assert not (tmp_path / "other" / "p0.exr").exists()  # the other renderer's image is not rewritten
    assert (tmp_path / "other" / "p0_compare.png").is_file()

    (renders / "p1.exr").unlink()
    with pytest.raises(FileNotFoundError, match="p1.exr.*shot_001"):
        evaluate_asset(path, capture / "heldout.json", tmp_path / "again", progress=False, renders=renders)
