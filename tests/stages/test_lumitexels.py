"""Lumitexel assembly: radiometry against the blob's truth (rendered by Mitsuba), saturation on
the DiLiGenT ball, the table's layout, cast shadows on synthetic captures, and the conventions the
table depends on (pixel centres, 1/d^2, st orientation, the exact texel <-> surface map)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pxr import Usd
from scipy.spatial import cKDTree

from pipeline import conventions, usdio
from pipeline.brdf import lafortune
from pipeline.geometry.mesh import interpolate, load_mesh
from pipeline.geometry.raycast import RayCaster
from pipeline.imageio import read_linear
from pipeline.manifest import Camera, Light, Shot
from pipeline.runner import ObjectFolder, run_stage
from pipeline.stages import capture, lumitexels

LAYOUT = {"texel": (np.int32, 2), "face": (np.int32, 1), "bary": (np.float32, 2), "position": (np.float32, 2),
          "normal": (np.float32, 2), "frame": (np.float32, 3), "offsets": (np.int64, 1), "u": (np.float32, 2),
          "v": (np.float32, 2), "r": (np.float32, 2), "shot": (np.int16, 1)}


def assemble(manifest: Path, out: Path, config: lumitexels.Config):
    """Ingest a capture and run the lumitexel stage; returns (figures, arrays, composed stage)."""
    name = json.loads(Path(manifest).read_text())["name"]
    folder = ObjectFolder(out / name)
    folder.path.mkdir(parents=True)
    run_stage(folder, "capture", capture.Config(manifest=Path(manifest)))
    run_stage(folder, "mesh")
    result = run_stage(folder, "lumitexels", config)
    assert result["status"] == "ran"
    stage = folder.open_stage()
    arrays = usdio.read_arrays(stage, usdio.pipeline_path(name, "lumitexels"))
    return result["figures"], arrays, stage


def samples_of(arrays):
    """Lumitexel index of every sample row ``(S,)``."""
    counts = np.diff(arrays["offsets"])
    return np.repeat(np.arange(len(counts)), counts)


def truth_ratio(arrays, truth, radius=0.002, boundary=0.005):
    """``r / (f_true(u, v) u_z)`` of samples of lumitexels near a truth point, away from material boundaries."""
    tree = cKDTree(truth["points"])
    distance, nearest = tree.query(arrays["position"])
    candidates = np.flatnonzero(distance < radius)
    material = truth["material"]
    neighbours = tree.query_ball_point(np.asarray(arrays["position"])[candidates], boundary)
    uniform = np.array([len(n) > 0 and np.all(material[n] == material[n[0]]) for n in neighbours])
    chosen = np.zeros(len(arrays["position"]), dtype=bool)
    chosen[candidates[uniform]] = True
    rows = samples_of(arrays)
    keep = chosen[rows]
    t = nearest[rows[keep]]
    params = np.stack([truth["rho_d"][t], truth["cxy"][t], truth["cz"][t], truth["exponent"][t]], axis=-1)
    u, v = np.asarray(arrays["u"])[keep].astype(np.float64), np.asarray(arrays["v"])[keep].astype(np.float64)
    expected = lafortune.evaluate(params, u, v) * u[:, 2:3]
    return np.asarray(arrays["r"])[keep] / expected, int(uniform.sum()), keep


def robust_spread(x):
    return 1.4826 * np.median(np.abs(x - np.median(x)))


# --------------------------------------------------------------------------- the table: layout, st, visibility
@pytest.fixture(scope="module")
def synth(tmp_path_factory, synthetic_capture):
    # density 1: ~19k lumitexels, ~4k samples per shot, in about a second (numba compiled).
    return assemble(synthetic_capture, tmp_path_factory.mktemp("synth"), lumitexels.Config(density=1.0))


# --------------------------------------------------------------------------- the blob: radiometry
@pytest.fixture(scope="module")
def blob(tmp_path_factory, blob_dir):
    # density 0.1: ~57k lumitexels, enough statistics, a few seconds.
    return assemble(blob_dir / "capture.json", tmp_path_factory.mktemp("blob"), lumitexels.Config(density=0.1))


def test_blob_samples_match_the_true_brdf(blob, blob_dir):
    _, arrays, _ = blob
    ratio, used, keep = truth_ratio(arrays, np.load(blob_dir / "truth.npz"))
    assert used > 20000 and len(ratio) > 100000
    for c in range(3):
        assert np.median(ratio[:, c]) == pytest.approx(1.0, abs=0.02), f"channel {c}"
        # 1 % sensor noise plus bilinear interpolation and in-material texture variation.
        assert robust_spread(ratio[:, c]) < 0.03, f"channel {c}"
    # Frontal samples (no grazing foreshortening, no silhouettes) sit near the 1 % noise level.
    frontal = ((np.asarray(arrays["u"])[:, 2] > 0.5) & (np.asarray(arrays["v"])[:, 2] > 0.5))[keep]
    assert frontal.sum() > 50000
    assert robust_spread(ratio[frontal].mean(axis=1)) < 0.015


def test_table_layout_and_consistency(synth):
    figures, arrays, _ = synth
    assert set(LAYOUT) <= set(arrays)
    count = len(arrays["face"])
    total = int(arrays["offsets"][-1])
    for name, (dtype, ndim) in LAYOUT.items():
        assert arrays[name].dtype == dtype, name
        assert arrays[name].ndim == ndim, name
        assert isinstance(arrays[name], np.memmap), name
        per = total if name in ("u", "v", "r", "shot") else count + (name == "offsets")
        assert arrays[name].shape[0] == per, name
    assert arrays["offsets"][0] == 0 and np.all(np.diff(arrays["offsets"]) >= 0)
    assert figures["lumitexels"] == count and figures["samples"] == total
    # Sorted by lumitexel, then shot.
    rows = samples_of(arrays)
    shot = np.asarray(arrays["shot"]).astype(np.int64)
    assert np.all(np.diff(rows * 1000 + shot) > 0)
    # Every (lumitexel, shot) pair is either a sample or counted under one rejection reason.
    rejected = sum(figures[f"rejected_{reason}"] for reason in lumitexels.REASONS)
    assert rejected + total == count * figures["shots"]
    counts = np.diff(arrays["offsets"])
    assert figures["texels_without_samples"] == int((counts == 0).sum())
    assert figures["texels_below_min_samples"] == int((counts < lumitexels.Config().min_samples).sum())
    assert figures["samples_per_lumitexel_max"] == counts.max()
    # Local directions are unit and in the upper hemisphere; frames are the conventions'.
    for name in ("u", "v"):
        d = np.asarray(arrays[name])
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)
        assert d[:, 2].min() > lumitexels.Config().grazing_cos
    normal = np.asarray(arrays["normal"])
    np.testing.assert_allclose(np.linalg.norm(normal, axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(arrays["frame"], conventions.shading_frames(normal), atol=1e-6)
    assert np.isfinite(np.asarray(arrays["r"])).all() and (np.asarray(arrays["r"]) > -0.1).all()


def test_texel_to_surface_map_is_exact_through_the_st_primvar(synth, synthetic_capture):
    figures, arrays, stage = synth
    width, height = figures["texture_width"], figures["texture_height"]
    name = stage.GetDefaultPrim().GetName()
    prim = stage.GetPrimAtPath(usdio.pipeline_path(name, "lumitexels"))
    assert prim.GetAttribute("svbrdf:textureWidth").Get() == width
    assert prim.GetAttribute("svbrdf:textureHeight").Get() == height
    mesh = usdio.read_mesh(stage)
    face, bary = np.asarray(arrays["face"]), np.asarray(arrays["bary"]).astype(np.float64)
    # position = barycentric interpolation of the (untouched) mesh.
    np.testing.assert_allclose(arrays["position"], interpolate(mesh.vertices, mesh.faces, face, bary), atol=1e-6)
    source = load_mesh(synthetic_capture.parent / "mesh.ply")
    assert len(mesh.faces) == len(source.faces) and len(mesh.vertices) == len(source.vertices)
    # The lumitexel's point, mapped to UV through primvars:st (as a renderer reads it), lands at
    # the centre of its texel: st (0, 0) lower-left, texel row 0 at the top.
    uv, corners = usdio.read_st(stage)
    corner_uv = uv[corners[face]]  # (L, 3, 2)
    b1, b2 = bary[:, 0:1], bary[:, 1:2]
    st = (1 - b1 - b2) * corner_uv[:, 0] + b1 * corner_uv[:, 1] + b2 * corner_uv[:, 2]
    texel = np.asarray(arrays["texel"])
    expected = conventions.texel_to_st(texel[:, 0], texel[:, 1], width, height)
    # float32 barycentrics: well under a thousandth of a texel.
    np.testing.assert_allclose(st * [width, height], expected * [width, height], atol=2e-3)
    assert np.array_equal(np.floor(conventions.st_to_texel(st, width, height)).astype(int), texel)


def test_st_primvar_is_facevarying_and_indexed(synth):
    _, _, stage = synth
    from pxr import UsdGeom
    name = stage.GetDefaultPrim().GetName()
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(f"/{name}/Geom/Mesh"))
    primvar = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    assert primvar.GetInterpolation() == UsdGeom.Tokens.faceVarying and primvar.IsIndexed()
    assert primvar.GetTypeName() == "texCoord2f[]"
    assert len(primvar.GetIndices()) == 3 * len(mesh.GetFaceVertexCountsAttr().Get())
    # The lumitexel layer authors st only: points and topology come from the mesh layer.
    layer = Usd.Stage.Open(str(Path(stage.GetRootLayer().realPath).parent / "lumitexels.usda")).GetRootLayer()
    spec = layer.GetPrimAtPath(f"/{name}/Geom/Mesh")
    assert set(spec.attributes.keys()) == {"primvars:st", "primvars:st:indices"}


def test_depth_visibility_agrees_with_rays(synth):
    from pipeline.geometry.mesh import face_normals
    from pipeline.geometry.sampling import depth_buffer

    _, arrays, stage = synth
    mesh = usdio.read_mesh(stage)
    shot = usdio.read_shots(stage)[3]
    face = np.asarray(arrays["face"])
    surface = lumitexels.Surface(np.asarray(arrays["position"]).astype(np.float64),
                                 np.asarray(arrays["normal"]).astype(np.float64),
                                 face_normals(mesh.vertices, mesh.faces)[face], np.asarray(arrays["frame"]))
    image, clipped = read_linear(shot.image, "lin_rec709")
    caster = RayCaster(mesh.vertices, mesh.faces)
    zbuf = depth_buffer(mesh.vertices, mesh.faces, shot.camera)
    rays = lumitexels.sample_shot(surface, shot, image, clipped, caster, zbuf=zbuf)
    depth = lumitexels.sample_shot(surface, shot, image, clipped, caster, zbuf=zbuf, depth_visibility=True)
    # The table written by the stage holds exactly the ray-mode samples of this shot.
    rows = samples_of(arrays)[np.asarray(arrays["shot"]) == shot.index]
    assert np.array_equal(rows, rays.lumitexel)
    same = np.intersect1d(rays.lumitexel, depth.lumitexel)
    assert len(same) >= 0.999 * max(len(rays.lumitexel), len(depth.lumitexel)) > 2000
    assert sum(rays.rejected.values()) == sum(depth.rejected.values())


# --------------------------------------------------------------------------- the ball: saturation
@pytest.fixture(scope="module")
def ball(tmp_path_factory, ball_dir):
    return assemble(ball_dir / "capture.json", tmp_path_factory.mktemp("ball"), lumitexels.Config())


def test_ball_censors_saturated_samples_and_keeps_the_rest(ball, ball_dir):
    figures, arrays, stage = ball
    cut = lumitexels.Config().grazing_cos
    shots = usdio.read_shots(stage)
    # keep_saturated (the default): clipped highlights stay, flagged, none is rejected.
    assert len(shots) == 80 and figures["censored_saturated"] > 0 and figures["rejected_saturated"] == 0
    censored = np.asarray(arrays["censored"])
    assert censored.shape == (figures["samples"],) and int(censored.sum()) == figures["censored_saturated"]
    frames = np.asarray(arrays["frame"]).astype(np.float64)
    position = np.asarray(arrays["position"]).astype(np.float64)
    camera = shots[0].camera
    view = camera.centre[None, :] - position
    vz = np.einsum("nj,nj->n", frames[:, 2], view / np.linalg.norm(view, axis=1, keepdims=True))
    lights = np.stack([shot.light.direction for shot in shots])  # (80, 3)
    uz = frames[:, 2] @ lights.T  # (L, 80)
    expected = ((uz > cut) & (vz[:, None] > cut)).sum(axis=1)
    counts = np.diff(arrays["offsets"])
    visible = vz > 0.2
    assert visible.sum() > 5000
    deficit = expected - counts
    # Every visible texel has its facing lights as samples, minus the rejected ones.
    assert np.all(deficit[visible] >= 0)
    assert np.median(deficit[visible]) == 0 and np.percentile(deficit[visible], 99) < 10
    lost = (figures["rejected_saturated"] + figures["rejected_shadowed"] + figures["rejected_nonfinite"] + figures["rejected_silhouette"]
            + figures["rejected_outside_image"] + figures["rejected_not_visible"])
    assert deficit.sum() == lost
    # The back half of the ball has no samples and stays in the table.
    assert figures["texels_without_samples"] >= int((vz <= cut).sum()) > 0.3 * len(counts)


def test_ball_uncensored_samples_have_no_clipped_pixel_in_their_footprint(ball, ball_dir):
    _, arrays, stage = ball
    shots = usdio.read_shots(stage)
    settings = usdio.capture_settings(stage)
    rows = samples_of(arrays)
    shot_of = np.asarray(arrays["shot"])
    censored = np.asarray(arrays["censored"]).astype(bool)
    position = np.asarray(arrays["position"]).astype(np.float64)
    clipped_seen = censored_seen = 0
    for shot in shots:
        _, clipped = read_linear(shot.image, settings["color_space"], settings["saturation"])
        clipped_seen += clipped.sum()
        mine = shot_of == shot.index
        pixels, _ = conventions.project(position[rows[mine]], shot.camera.K, shot.camera.world_to_camera)
        x0 = np.floor(pixels[:, 0] - 0.5).astype(int)
        y0 = np.floor(pixels[:, 1] - 0.5).astype(int)
        hit = np.zeros(len(x0), bool)
        for dy in (0, 1):
            for dx in (0, 1):
                hit |= clipped[y0 + dy, x0 + dx]
        # Uncensored samples have no clipped pixel in the bilinear footprint; censored ones do
        # (up to the float32 positions moving a footprint by a pixel).
        assert not hit[~censored[mine]].any()
        censored_seen += int(hit[censored[mine]].sum())
    assert clipped_seen > 0 and censored_seen >= 0.98 * int(censored.sum()) > 0


def test_ball_censored_samples_are_the_rejected_ones_with_a_lower_bound(ball, ball_dir):
    from pipeline.geometry.mesh import face_normals
    from pipeline.geometry.sampling import depth_buffer

    _, arrays, stage = ball
    shots = usdio.read_shots(stage)
    settings = usdio.capture_settings(stage)
    shot_of = np.asarray(arrays["shot"])
    censored = np.asarray(arrays["censored"]).astype(bool)
    shot = shots[int(np.bincount(shot_of[censored], minlength=len(shots)).argmax())]  # most clipped
    mesh = usdio.read_mesh(stage)
    face = np.asarray(arrays["face"])
    surface = lumitexels.Surface(np.asarray(arrays["position"]).astype(np.float64),
                                 np.asarray(arrays["normal"]).astype(np.float64),
                                 face_normals(mesh.vertices, mesh.faces)[face], np.asarray(arrays["frame"]))
    image, clipped = read_linear(shot.image, settings["color_space"], settings["saturation"])
    caster = RayCaster(mesh.vertices, mesh.faces)
    zbuf = depth_buffer(mesh.vertices, mesh.faces, shot.camera)
    kept = lumitexels.sample_shot(surface, shot, image, clipped, caster, zbuf=zbuf, keep_saturated=True)
    old = lumitexels.sample_shot(surface, shot, image, clipped, caster, zbuf=zbuf)  # keep_saturated=False
    flag = kept.censored.astype(bool)
    assert flag.sum() == old.rejected["saturated"] > 0 and kept.rejected["saturated"] == 0
    assert np.array_equal(kept.lumitexel[~flag], old.lumitexel)
    assert np.array_equal(kept.r[~flag], old.r) and not old.censored.any()
    # A fully clipped footprint reads the clip level: in reflected units, at or above every
    # uncensored sample of the same shot (same light, same exposure) that is that bright.
    assert np.all(np.isfinite(kept.r[flag])) and kept.r[flag].max() >= old.r.max()


# --------------------------------------------------------------------------- cast shadows
def _components(faces, count):
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(count, count))
    return connected_components(graph, directed=False)[1]


def test_cast_shadows_are_rejected(tmp_path):
    from pipeline.synth import SynthConfig, write_capture

    config = SynthConfig(shape="two_spheres", shots=8, heldout=0, width=96, height=96, noise=0.0,
                         supersampling=1, truth_points=4000)
    manifest = write_capture(tmp_path / "capture", config)
    figures, arrays, stage = assemble(manifest, tmp_path / "out", lumitexels.Config(density=0.5))
    assert figures["rejected_shadowed"] > 50
    # The small sphere, analytically (centre and radius of its vertices), shrunk below its
    # inscribed polygon so any segment through it is surely blocked by the mesh too.
    mesh = usdio.read_mesh(stage)
    label = _components(mesh.faces, len(mesh.vertices))
    assert label.max() == 1

    def sphere_of(k):
        verts = mesh.vertices[label == k]
        return verts.mean(axis=0), np.linalg.norm(verts - verts.mean(axis=0), axis=1).min()

    small = int(np.argmin([sphere_of(k)[1] for k in (0, 1)]))
    centre, radius = sphere_of(small)
    radius *= 0.97
    on_big = label[mesh.faces[np.asarray(arrays["face"])][:, 0]] != small
    position = np.asarray(arrays["position"]).astype(np.float64)
    rows = samples_of(arrays)
    shot_of = np.asarray(arrays["shot"])
    normal = np.asarray(arrays["normal"]).astype(np.float64)
    checked = 0
    for shot in usdio.read_shots(stage):
        to_light = shot.light.position[None, :] - position
        length = np.linalg.norm(to_light, axis=1)
        direction = to_light / length[:, None]
        # Segment point -> light against the sphere: closest approach within the segment.
        t = np.clip(np.einsum("nj,nj->n", centre[None, :] - position, direction), 0, length)
        closest = position + t[:, None] * direction
        in_shadow = on_big & (np.linalg.norm(closest - centre, axis=1) < radius)
        view = shot.camera.centre[None, :] - position
        facing = (np.einsum("nj,nj->n", normal, direction) > 0.2) & (np.einsum("nj,nj->n", normal, view) > 0)
        accepted = np.zeros(len(position), dtype=bool)
        accepted[rows[shot_of == shot.index]] = True
        assert not np.any(accepted & in_shadow), shot.name
        checked += int((in_shadow & facing).sum())
    assert checked > 50  # the check is not vacuous: facing lumitexels do lie in cast shadows
    # What is kept is the true BRDF (no darkened samples slipped through), away from silhouettes
    # where a bilinear footprint mixes in background pixels.
    ratio, _, keep = truth_ratio(arrays, np.load(tmp_path / "capture" / "truth.npz"), radius=0.003, boundary=0.004)
    inner = ((np.asarray(arrays["u"])[:, 2] > 0.3) & (np.asarray(arrays["v"])[:, 2] > 0.3))[keep]
    assert inner.sum() > 3000
    assert np.median(ratio[inner]) == pytest.approx(1.0, abs=0.02)
    assert np.mean(ratio[inner].mean(axis=1) < 0.5) < 0.005


# --------------------------------------------------------------------------- conventions
def test_bilinear_lookup_at_pixel_centres_is_exact():
    rng = np.random.default_rng(1)
    image = rng.random((5, 7, 3)).astype(np.float32)
    clipped = np.zeros((5, 7), dtype=bool)
    cols, rows = np.meshgrid(np.arange(7), np.arange(5))
    pixels = np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5], axis=1)
    values, status = lumitexels.bilinear_lookup(image, clipped, pixels)
    assert np.all(status == lumitexels.OK)
    np.testing.assert_array_equal(values, image[rows.ravel(), cols.ravel()].astype(np.float64))
    # Half-way between four centres: their mean.
    values, _ = lumitexels.bilinear_lookup(image, clipped, np.array([[2.0, 3.0]]))
    np.testing.assert_allclose(values[0], image[2:4, 1:3].reshape(-1, 3).mean(axis=0), rtol=1e-6)
    # Less than half a pixel from the border: the footprint leaves the image.
    _, status = lumitexels.bilinear_lookup(image, clipped, np.array([[0.4, 2.5], [3.5, 4.6], [np.nan, 1.0]]))
    assert np.all(status == lumitexels.OUTSIDE)


def test_bilinear_lookup_rejects_saturated_and_nonfinite_footprints():
    image = np.ones((6, 6, 3), dtype=np.float32)
    clipped = np.zeros((6, 6), dtype=bool)
    clipped[2, 2] = True
    image[4, 0, 1] = np.inf
    # 2x2 lattice footprints: cols/rows 2-3 (holds the clipped pixel), 3-4, cols 0-1 rows 4-5
    # (holds the inf), 4-5; the 3x3 around pixel (3, 3) reaches the clipped (2, 2) too.
    points = np.array([[2.9, 2.9], [3.6, 3.6], [0.9, 4.5], [4.6, 4.6]])
    _, two = lumitexels.bilinear_lookup(image, clipped, points, footprint=2)
    assert list(two) == [lumitexels.SATURATED, lumitexels.OK, lumitexels.NONFINITE, lumitexels.OK]
    _, three = lumitexels.bilinear_lookup(image, clipped, points, footprint=3)
    assert list(three) == [lumitexels.SATURATED, lumitexels.SATURATED, lumitexels.NONFINITE, lumitexels.OK]


def _plane_scene(light_height: float, exposure: float = 2.0, rho: float = 0.3, size: int = 32):
    """A Lambertian square in z = 0 seen from above, rendered analytically at pixel centres."""
    vertices = np.array([[-0.1, -0.1, 0.0], [0.1, -0.1, 0.0], [0.1, 0.1, 0.0], [-0.1, 0.1, 0.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
    w2c = np.diag([1.0, -1.0, -1.0, 1.0])  # looking down -z from z = 0.5
    w2c[2, 3] = 0.5
    camera = Camera(size, size, 120.0, 120.0, size / 2, size / 2, w2c)
    light = Light("point", np.array([0.5, 0.4, 0.3]), position=np.array([0.02, -0.01, light_height]))
    origins, dirs = conventions.camera_rays(conventions.pixel_centres(size, size).reshape(-1, 2), camera.K, w2c)
    points = origins - dirs * (origins[:, 2:3] / dirs[:, 2:3])
    to_light, falloff, _ = conventions.incident_light(points, light_position=light.position)
    image = exposure * rho * light.intensity[None, :] * to_light[:, 2:3] * falloff[:, None]
    shot = Shot(0, camera, light, None, exposure)
    return vertices, faces, shot, image.reshape(size, size, 3).astype(np.float32)


def test_doubling_the_light_distance_quarters_the_pixel_but_not_r():
    results = []
    for height in (0.4, 0.8):
        vertices, faces, shot, image = _plane_scene(height)
        # Surface points under pixel centres near the middle of the image.
        grid = np.stack(np.meshgrid(np.linspace(-0.04, 0.04, 9), np.linspace(-0.04, 0.04, 9)), -1).reshape(-1, 2)
        points = np.concatenate([grid, np.zeros((len(grid), 1))], axis=1)
        normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
        surface = lumitexels.Surface(points, normals, normals)
        samples = lumitexels.sample_shot(surface, shot, image, np.zeros(image.shape[:2], bool), RayCaster(vertices, faces))
        assert len(samples.lumitexel) == len(points)
        results.append((image, samples))
    (near_image, near), (far_image, far) = results
    # At the light's foot the cosine is 1 both times: pure 1/d^2.
    centre = (16, 16)
    ratio = near_image[centre] / far_image[centre]
    assert ratio.mean() == pytest.approx(4.0, rel=0.02)
    # r = f_r u_z = rho u_z, whatever the distance.
    for samples in (near, far):
        np.testing.assert_allclose(samples.r, 0.3 * samples.u[:, 2:3].repeat(3, axis=1), rtol=2e-3)
    np.testing.assert_allclose(near.v, far.v, atol=1e-6)


def test_reflected_inverts_the_manifest_radiometry():
    pixel = np.array([[0.2, 0.4, 0.6]])
    r = lumitexels.reflected(pixel, 2.0, np.array([1.0, 2.0, 4.0]), np.array([0.25]))
    np.testing.assert_allclose(r, [[0.4, 0.4, 0.3]])


def test_worker_processes_give_the_identical_table(tmp_path, monkeypatch):
    """Sampling in a 2-process spawn pool (forced on a small capture) changes no bit and no order."""
    from pipeline.synth import SynthConfig, write_capture

    config = SynthConfig(shape="two_spheres", shots=6, heldout=0, width=64, height=64, noise=0.0,
                         supersampling=1, truth_points=1000)
    manifest = write_capture(tmp_path / "capture", config)
    serial = assemble(manifest, tmp_path / "serial", lumitexels.Config(density=0.5, workers=1))
    monkeypatch.setattr(lumitexels, "PARALLEL_MIN_WORK", 0)
    assert lumitexels.worker_count(lumitexels.Config(workers=2), 10, 6) == 2
    pooled = assemble(manifest, tmp_path / "pooled", lumitexels.Config(density=0.5, workers=2, chunk=777))
    assert pooled[0] == serial[0]  # figures, rejection counts included
    assert set(pooled[1]) == set(serial[1])
    for name, array in serial[1].items():
        assert np.array_equal(np.asarray(pooled[1][name]), np.asarray(array)), name
    assert not list((tmp_path / "pooled").rglob(".samples"))  # spill (inputs, per-shot files) removed


def test_worker_count_keeps_small_jobs_in_process():
    assert lumitexels.worker_count(lumitexels.Config(workers=4), 1000, 24) == 1
    big = lumitexels.PARALLEL_MIN_WORK
    assert lumitexels.worker_count(lumitexels.Config(workers=4), big, 3) == 3  # capped by the shots
    assert lumitexels.worker_count(lumitexels.Config(workers=1), big, 24) == 1


def test_assemble_samples_sorts_by_lumitexel_then_shot_across_blocks(tmp_path, monkeypatch):
    """The block-wise merge equals a stable sort of all shots' samples by lumitexel, whatever the block."""
    import shutil

    rng = np.random.default_rng(3)
    count, shot_ids = 500, [4, 0, 7]
    spill = tmp_path / "spill"
    spill.mkdir()
    shot_files, rows = [], []
    for k, shot_id in enumerate(shot_ids):
        lumitexel = np.sort(rng.choice(count, size=int(rng.integers(0, 400)), replace=False)).astype(np.int64)
        data = {"lumitexel": lumitexel, "u": rng.random((len(lumitexel), 3), dtype=np.float32),
                "v": rng.random((len(lumitexel), 3), dtype=np.float32),
                "r": rng.random((len(lumitexel), 3), dtype=np.float32),
                "censored": rng.integers(0, 2, (len(lumitexel), 1)).astype(np.uint8)}
        shot_files.append({name: lumitexels._save(spill, f"s{k}_{name}", a) for name, a in data.items()})
        rows.append((lumitexel, np.full(len(lumitexel), k), data))
    lumitexel = np.concatenate([r[0] for r in rows])
    order = np.lexsort((np.concatenate([r[1] for r in rows]), lumitexel))  # by lumitexel, then shot order
    for block in (1, 7, 10_000):
        monkeypatch.setattr(lumitexels, "SAMPLE_BLOCK", block)
        out = tmp_path / f"out{block}"
        out.mkdir()
        copy = tmp_path / f"spill{block}"
        shutil.copytree(spill, copy)  # assemble_samples removes its spill folder
        files = [{name: copy / path.name for name, path in f.items()} for f in shot_files]
        paths, counts = lumitexels.assemble_samples(out, copy, count, files, shot_ids)
        assert np.array_equal(counts, np.bincount(lumitexel, minlength=count))
        assert np.array_equal(np.load(paths["offsets"]), np.concatenate([[0], np.cumsum(counts)]))
        for name in ("u", "v", "r", "censored"):
            expected = np.concatenate([r[2][name] for r in rows])[order]
            assert np.array_equal(np.load(paths[name]).reshape(expected.shape[0], -1), expected.reshape(len(order), -1))
        shots = np.concatenate([np.full(len(r[0]), shot_ids[k]) for k, r in enumerate(rows)])[order]
        assert np.array_equal(np.load(paths["shot"]), shots.astype(np.int16))
        assert not copy.exists()
