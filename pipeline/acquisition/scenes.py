"""Small synthetic acquisition scenes with known truth (tests, docs, benchmarks).

Everything here is generated with numpy and Embree in the manifest's conventions
(:mod:`pipeline.conventions`), written with :mod:`pipeline.imageio`, and described by an ordinary
``svbrdf-capture/1`` manifest: the stages under test read it exactly as they read a real capture.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .. import conventions, imageio
from ..conventions import look_at  # noqa: F401  (the one camera placement of the project)


# --------------------------------------------------------------------------- geometry
def icosphere(subdivisions: int = 3, radius: float = 1.0, centre=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """A geodesic sphere: ``vertices (nv, 3) float64``, ``faces (20 * 4**s, 3) int32`` (CCW outside)."""
    t = (1.0 + 5 ** 0.5) / 2.0
    vertices = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                         [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    faces = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                      [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                      [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    vertices /= np.linalg.norm(vertices, axis=1, keepdims=True)
    for _ in range(subdivisions):
        edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
        unique, inverse = np.unique(edges, axis=0, return_inverse=True)
        mids = vertices[unique[:, 0]] + vertices[unique[:, 1]]
        mids /= np.linalg.norm(mids, axis=1, keepdims=True)
        m = len(vertices) + inverse.reshape(3, -1).T  # (nf, 3): midpoints of edges 01, 12, 20
        a, b, c = faces.T
        faces = np.concatenate([np.stack([a, m[:, 0], m[:, 2]], 1), np.stack([b, m[:, 1], m[:, 0]], 1),
                                np.stack([c, m[:, 2], m[:, 1]], 1), m])
        vertices = np.concatenate([vertices, mids])
    return vertices * radius + np.asarray(centre, float), faces.astype(np.int32)


def bumpy_grid_sphere(rings: int, segments: int, radius: float = 0.05, bump: float = 0.15,
                      centre=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """A lat-long sphere with a non-symmetric bump pattern, ``2 * segments * (rings - 1)`` faces.

    ``r(theta, phi) = radius (1 + bump sin(3 theta) cos(2 phi + 1) + bump/2 sin(5 phi) sin(theta)^2)``;
    the poles are single vertices. No symmetry: silhouettes and surface alignment are unique.

    Returns
    -------
    vertices : (nv, 3) float64; faces : (nf, 3) int32, counter-clockwise seen from outside.
    """
    theta = np.linspace(0.0, np.pi, rings + 1)[1:-1]
    phi = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    tt, pp = np.meshgrid(theta, phi, indexing="ij")
    r = radius * (1 + bump * np.sin(3 * tt) * np.cos(2 * pp + 1) + 0.5 * bump * np.sin(5 * pp) * np.sin(tt) ** 2)
    ring_points = np.stack([r * np.sin(tt) * np.cos(pp), r * np.sin(tt) * np.sin(pp), r * np.cos(tt)], -1).reshape(-1, 3)
    top, bottom = np.array([[0, 0, radius]]), np.array([[0, 0, -radius]])
    vertices = np.concatenate([top, ring_points, bottom]) + np.asarray(centre, float)
    n_rings = rings - 1
    idx = 1 + np.arange(n_rings * segments).reshape(n_rings, segments)
    nxt = np.roll(idx, -1, axis=1)
    faces = [np.stack([np.zeros(segments, int), idx[0], nxt[0]], 1)]
    a, b, c, d = idx[:-1], nxt[:-1], idx[1:], nxt[1:]
    faces += [np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)]
    last = len(vertices) - 1
    faces.append(np.stack([np.full(segments, last), nxt[-1], idx[-1]], 1))
    return vertices, np.concatenate(faces).astype(np.int32)


def write_mesh(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    """Write a triangle mesh as binary PLY (pymeshlab), without normals."""
    import pymeshlab

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meshset = pymeshlab.MeshSet()
    meshset.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(vertices, np.float64),
                                    face_matrix=np.asarray(faces, np.int32)))
    meshset.save_current_mesh(str(path), save_vertex_normal=False, save_vertex_color=False,
                              save_face_color=False, binary=True)
    return path


# --------------------------------------------------------------------------- cameras


def ring_cameras(count: int, distance: float, target=(0.0, 0.0, 0.0), elevation_deg: float = 20.0,
                 spread_deg: float = 360.0, start_deg: float = 0.0) -> list[np.ndarray]:
    """``count`` world_to_camera matrices on a circle around ``target`` (azimuths over ``spread_deg``)."""
    target = np.asarray(target, dtype=np.float64)
    end = spread_deg if spread_deg < 360.0 else 360.0 * (1 - 1 / count)
    azimuths = np.radians(start_deg + np.linspace(0.0, end, count))
    elevation = np.radians(elevation_deg)
    eyes = target + distance * np.stack([np.cos(azimuths) * np.cos(elevation),
                                         np.sin(azimuths) * np.cos(elevation),
                                         np.full(count, np.sin(elevation))], 1)
    return [look_at(eye, target) for eye in eyes]


def camera_dict(world_to_camera: np.ndarray, width: int, height: int, focal: float) -> dict:
    """The manifest's ``camera`` object of a centred pinhole."""
    return {"width": width, "height": height, "fx": focal, "fy": focal, "cx": width / 2.0,
            "cy": height / 2.0, "world_to_camera": np.asarray(world_to_camera).tolist()}


def camera_from_dict(camera: dict):
    """A :class:`pipeline.manifest.Camera` from a manifest ``camera`` object."""
    from ..manifest import Camera

    return Camera(camera["width"], camera["height"], camera["fx"], camera["fy"], camera["cx"], camera["cy"],
                  np.asarray(camera["world_to_camera"], dtype=np.float64),
                  tuple(camera.get("distortion", (0.0,) * 5)))


def primary_hits(caster, camera) -> tuple[np.ndarray, object]:
    """Rays through every pixel centre of ``camera`` and their first hits.

    Returns
    -------
    directions : (h * w, 3) float64 unit ray directions; hits : :class:`Hits` of the caster.
    """
    pixels = conventions.pixel_centres(camera.width, camera.height).reshape(-1, 2)
    origins, directions = conventions.camera_rays(pixels, camera.K, camera.world_to_camera, camera.distortion)
    return directions, caster.intersect(origins, directions)


# --------------------------------------------------------------------------- manifests
def write_manifest(folder: str | Path, name: str, mesh: str, shots: list[dict], color_space: str = "lin_rec709",
                   light_intensity=(1.0, 1.0, 1.0), filename: str = "capture.json", **extra) -> Path:
    """Write an ``svbrdf-capture/1`` manifest (paths relative to ``folder``); ``extra`` keys are
    added at the top level (e.g. ``calibration``)."""
    folder = Path(folder)
    data = {"format": "svbrdf-capture/1", "name": name, "units": "meters", "mesh": mesh,
            "color_space": color_space, "light_intensity": list(map(float, light_intensity)), "shots": shots}
    data.update(extra)
    path = folder / filename
    path.write_text(json.dumps(data, indent=1))
    return path


def ingest(manifest: str | Path, out_root: str | Path):
    """Run the capture and mesh stages into ``out_root/<name>``; returns the ObjectFolder."""
    from .. import runner
    from ..manifest import load_manifest
    from ..stages import capture

    capture_data = load_manifest(manifest)
    folder = runner.ObjectFolder(Path(out_root) / capture_data.name)
    folder.path.mkdir(parents=True, exist_ok=True)
    runner.run_stage(folder, "capture", capture.Config(manifest=Path(manifest)))
    runner.run_stage(folder, "mesh")
    return folder


# --------------------------------------------------------------------------- HDR
def hdr_test_image(height: int, width: int, log2_min: float = -9.0, log2_max: float = 3.0,
                   seed: int = 0) -> np.ndarray:
    """A linear radiance image ``(h, w, 3) float32`` spanning ``2**log2_min .. 2**log2_max``.

    A horizontal log ramp (the dynamic range) times a fine multiplicative texture and a colour
    tint that varies vertically, so every channel covers the range and neighbours differ.
    """
    rng = np.random.default_rng(seed)
    x = np.linspace(0.0, 1.0, width)[None, :, None]
    y = np.linspace(0.0, 1.0, height)[:, None, None]
    ramp = log2_min + (log2_max - log2_min) * x
    texture = 0.25 * np.sin(40 * x + 7 * y) * np.cos(31 * y) + 0.1 * rng.standard_normal((height, width, 1))
    tint = np.concatenate([0.3 * np.sin(6 * y), 0.3 * np.cos(5 * y + 1), -0.3 * np.sin(4 * y + 2)], axis=2)
    return np.exp2(ramp + texture + tint).astype(np.float32)


def encode_bracket(radiance: np.ndarray, exposure: float, encoding: str = "srgb_tx", bits: int = 8,
                   curve=None) -> np.ndarray:
    """What a camera stores for ``exposure * radiance``: clip at 1, encode, quantise.

    Parameters
    ----------
    radiance : (h, w, 3) float, linear (lin_rec709).
    encoding : OCIO colour space of the stored values (ignored when ``curve`` is given).
    curve : optional callable, linear (clipped to 0..1) -> code 0..1: an "unknown" camera response.

    Returns
    -------
    (h, w, 3) uint8 or uint16 code values.
    """
    linear = np.clip(np.asarray(radiance, np.float32) * np.float32(exposure), 0.0, 1.0)
    codes = curve(linear) if curve is not None else imageio.convert_colour(linear, imageio.WORKING_SPACE, encoding)
    top = (1 << bits) - 1
    return np.clip(np.rint(np.asarray(codes) * top), 0, top).astype(np.uint8 if bits == 8 else np.uint16)


def write_brackets(folder: str | Path, stem: str, radiance: np.ndarray, exposures, encoding: str = "srgb_tx",
                   bits: int = 8, curve=None) -> list[dict]:
    """Write one PNG per exposure; returns the manifest's ``brackets`` list (paths relative to ``folder``)."""
    folder = Path(folder)
    items = []
    for k, exposure in enumerate(exposures):
        codes = encode_bracket(radiance, exposure, encoding, bits, curve)
        name = f"images/{stem}_e{k}.png"
        imageio.write_image(folder / name, codes, dtype="uint8" if bits == 8 else "uint16")
        items.append({"image": name, "exposure": float(exposure)})
    return items


# --------------------------------------------------------------------------- light calibration
def _subpixel_rays(camera, supersampling: int):
    """Rays through ``k x k`` stratified points of every pixel: origins, directions ``(h*w*k*k, 3)``."""
    k = supersampling
    offsets = (np.arange(k) + 0.5) / k
    ou, ov = np.meshgrid(offsets, offsets)
    corners = conventions.pixel_centres(camera.width, camera.height).reshape(-1, 1, 2) - 0.5
    pixels = (corners + np.stack([ou.ravel(), ov.ravel()], 1)[None]).reshape(-1, 2)
    return conventions.camera_rays(pixels, camera.K, camera.world_to_camera, camera.distortion)


def render_mirror_spheres(camera, spheres, light_position, light_radius: float, radiance: float = 50.0,
                          reflectance: float = 0.9, supersampling: int = 8) -> np.ndarray:
    """Mirror spheres in a dark room lit by a small spherical lamp: ``(h, w, 3) float32``.

    A pixel is the mean over ``k x k`` sub-pixel rays of ``reflectance * radiance`` where the ray,
    reflected by the first sphere it meets, hits the lamp (a sphere of ``light_radius`` at
    ``light_position``), and ``radiance`` where it sees the lamp directly.

    Parameters
    ----------
    spheres : list of ``(centre (3,), radius)``.
    """
    from .lights import reflect, sphere_hits

    origins, directions = _subpixel_rays(camera, supersampling)
    nearest = np.full(len(origins), np.inf)
    normal = np.zeros_like(origins)
    for centre, radius in spheres:
        hit, t = sphere_hits(origins, directions, centre, radius)
        closer = hit & (t < nearest)
        nearest[closer] = t[closer]
        normal[closer] = (origins[closer] + t[closer, None] * directions[closer] - np.asarray(centre)) / radius
    value = np.zeros(len(origins))
    lamp_hit, lamp_t = sphere_hits(origins, directions, light_position, light_radius)
    value[lamp_hit & (lamp_t < nearest)] = radiance
    on_sphere = np.isfinite(nearest)
    points = origins[on_sphere] + nearest[on_sphere, None] * directions[on_sphere]
    bounced = reflect(directions[on_sphere], normal[on_sphere])
    seen, _ = sphere_hits(points + 1e-9 * bounced, bounced, light_position, light_radius)
    value[np.nonzero(on_sphere)[0][seen]] = reflectance * radiance
    k2 = supersampling * supersampling
    image = value.reshape(camera.height, camera.width, k2).mean(axis=2)
    return np.repeat(image[..., None], 3, axis=2).astype(np.float32)


def render_grey_card(camera, centre, normal, half_size: float, albedo, light, exposure: float = 1.0) -> np.ndarray:
    """A square Lambertian card (``f_r = albedo / pi``) in a dark room: ``(h, w, 3) float32``.

    The card's in-plane axes come from :func:`pipeline.conventions.shading_frames` of its normal.
    """
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    frame = conventions.shading_frames(normal[None])[0]
    pixels = conventions.pixel_centres(camera.width, camera.height).reshape(-1, 2)
    origins, directions = conventions.camera_rays(pixels, camera.K, camera.world_to_camera, camera.distortion)
    t = ((np.asarray(centre, float) - origins) @ normal) / (directions @ normal)
    points = origins + t[:, None] * directions
    local = (points - np.asarray(centre, float)) @ frame[:2].T
    on_card = (t > 0) & (np.abs(local) <= half_size).all(axis=1)
    to_light, falloff, _ = conventions.incident_light(points, light.position if light.kind == "point" else None,
                                                      light.direction if light.kind != "point" else None)
    shading = np.maximum(to_light @ normal, 0.0) * falloff
    value = exposure * shading[:, None] * np.asarray(albedo, float)[None, :] / np.pi * light.intensity[None, :]
    value[~on_card] = 0.0
    return value.reshape(camera.height, camera.width, 3).astype(np.float32)


# --------------------------------------------------------------------------- textured renders (pose refinement)
def noise_albedo(points: np.ndarray, seed: int = 0, waves: int = 64, shortest: float = 0.002,
                 longest: float = 0.012) -> np.ndarray:
    """A high-frequency procedural albedo on 3D points: ``(n,) float64`` in about [0.05, 0.95].

    A sum of ``waves`` plane waves with random directions, phases and wavelengths between
    ``shortest`` and ``longest`` (world units), squashed by tanh: blotches at many scales, no
    repetition, which SIFT finds keypoints in from every view.
    """
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(waves, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    wavelengths = np.exp(rng.uniform(np.log(shortest), np.log(longest), waves))
    frequencies = directions * (2 * np.pi / wavelengths)[:, None]
    phases = rng.uniform(0, 2 * np.pi, waves)
    total = np.zeros(len(points))
    for k in range(waves):  # a loop over waves keeps memory at (n,), not (n, waves)
        total += np.sin(points @ frequencies[k] + phases[k])
    return 0.5 + 0.45 * np.tanh(0.8 * total / np.sqrt(waves / 2))


def render_textured(caster, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, camera, light,
                    seed: int = 0, supersampling: int = 3) -> np.ndarray:
    """A Lambertian object with :func:`noise_albedo` under a point light: ``(h, w, 3) float32``.

    ``pixel = (albedo / pi) * I * max(cos, 0) / d^2`` averaged over ``k x k`` sub-pixel rays
    (the manifest's convention, no shadows: the test objects are convex or nearly so).
    """
    from ..geometry.mesh import interpolate

    origins, directions = _subpixel_rays(camera, supersampling)
    hits = caster.intersect(origins, directions)
    value = np.zeros((len(origins), 3))
    where = np.nonzero(hits.hit)[0]
    points = origins[where] + hits.distance[where, None] * directions[where]
    shading_normals = interpolate(normals, faces, hits.face[where], hits.bary[where])
    shading_normals /= np.linalg.norm(shading_normals, axis=1, keepdims=True)
    to_light, falloff, _ = conventions.incident_light(points, light.position)
    cosine = np.maximum(np.einsum("ij,ij->i", to_light, shading_normals), 0.0)
    albedo = noise_albedo(points, seed)
    value[where] = (albedo * cosine * falloff / np.pi)[:, None] * light.intensity[None, :]
    k2 = supersampling * supersampling
    return value.reshape(camera.height, camera.width, k2, 3).mean(axis=2).astype(np.float32)


def perturb_pose(world_to_camera: np.ndarray, angle_deg: float, offset: float, rng: np.random.Generator) -> np.ndarray:
    """Rotate a camera by ``angle_deg`` about a random axis through its centre and move its
    centre by ``offset`` (world units) in a random direction: a ``(4, 4)`` world_to_camera."""
    from scipy.spatial.transform import Rotation

    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    step = rng.normal(size=3)
    step *= offset / np.linalg.norm(step)
    rotation = Rotation.from_rotvec(np.radians(angle_deg) * axis).as_matrix() @ world_to_camera[:3, :3]
    centre = conventions.camera_centre(world_to_camera) + step
    matrix = np.eye(4)
    matrix[:3, :3] = rotation
    matrix[:3, 3] = -rotation @ centre
    return matrix


def pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Rotation angle (degrees) and camera-centre distance (world units) between two world_to_camera."""
    relative = estimate[:3, :3] @ truth[:3, :3].T
    angle = np.degrees(np.arccos(np.clip((np.trace(relative) - 1) / 2, -1.0, 1.0)))
    return float(angle), float(np.linalg.norm(conventions.camera_centre(estimate) - conventions.camera_centre(truth)))
