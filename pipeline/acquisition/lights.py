"""Light calibration (seed section 3): intensity from a grey card, position from mirror spheres.

Grey card
    A flat Lambertian card of known albedo ``a`` (per channel; ``f_r = a / pi``) on a known plane.
    Each pixel whose ray meets the card inside the calibration disc gives, in the manifest's
    radiometric convention::

        pixel = exposure * (a / pi) * I * cos(theta_i) * falloff          (falloff = 1/d^2 or 1)

    so ``I`` per channel is a linear least-squares fit over the disc's pixels (after dropping
    clipped pixels and outliers beyond 5 median absolute deviations of the ratio).

Mirror spheres
    A point light seen in a mirror sphere of known centre ``c`` and radius ``r`` makes a
    highlight; the ray through the highlight's centroid meets the sphere at ``P`` with normal
    ``n = (P - c) / r``, and the light lies on the reflected ray ``P + t (d - 2 (d.n) n)``.
    Two or more such rays (several spheres, several views) are intersected in the least-squares
    sense (the point nearest to all rays).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import conventions


class CalibrationError(ValueError):
    """A calibration that cannot be made (no card pixels, no highlight, parallel rays)."""


# --------------------------------------------------------------------------- grey card
def card_pixels(camera, centre, normal, radius: float):
    """Pixels whose centre ray meets the card plane inside the disc ``|p - centre| < radius``.

    Parameters
    ----------
    camera : :class:`pipeline.manifest.Camera`.
    centre : (3,) a point of the card (the disc's centre), world units.
    normal : (3,) the card's normal, towards the camera side.
    radius : the calibration disc radius (choose it inside the card's edges).

    Returns
    -------
    index : (m,) int64 flat pixel indices (row-major); points : (m, 3) float64 on the card.
    """
    centre, normal = np.asarray(centre, float), np.asarray(normal, float) / np.linalg.norm(normal)
    pixels = conventions.pixel_centres(camera.width, camera.height).reshape(-1, 2)
    origins, directions = conventions.camera_rays(pixels, camera.K, camera.world_to_camera, camera.distortion)
    denominator = directions @ normal
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((centre - origins) @ normal) / denominator
    points = origins + t[:, None] * directions
    inside = (t > 0) & (np.linalg.norm(points - centre, axis=1) < radius) & (denominator < 0)
    index = np.nonzero(inside)[0]
    return index, points[index]


def card_shading(points: np.ndarray, normal, light) -> np.ndarray:
    """``cos(theta_i) * falloff`` at card points ``(m, 3)`` for a :class:`pipeline.manifest.Light`."""
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    to_light, falloff, _ = conventions.incident_light(points, light.position if light.kind == "point" else None,
                                                      light.direction if light.kind != "point" else None)
    return np.maximum(to_light @ normal, 0.0) * falloff


@dataclass
class IntensityFit:
    """Result of :func:`fit_intensity`.

    Attributes
    ----------
    intensity : (3,) float64, radiant intensity (point light, W/sr in image units) or
        irradiance (directional light).
    pixels : number of card pixels used.
    residual : relative RMS residual of the fit (noise and model error).
    """

    intensity: np.ndarray
    pixels: int
    residual: float


def fit_intensity(observations: list[tuple[np.ndarray, np.ndarray]], albedo) -> IntensityFit:
    """Least-squares light intensity from grey-card pixels.

    Parameters
    ----------
    observations : list of ``(pixels (m, 3) linear values / exposure, shading (m,) cos * falloff)``,
        one per grey-card image (clipped pixels already removed).
    albedo : (3,) or float, the card's diffuse reflectance (``f_r = albedo / pi``).

    Returns
    -------
    IntensityFit

    Raises
    ------
    CalibrationError when fewer than 10 usable pixels remain.
    """
    values = np.concatenate([p for p, _ in observations]) if observations else np.zeros((0, 3))
    shading = np.concatenate([s for _, s in observations]) if observations else np.zeros(0)
    model = shading[:, None] * np.broadcast_to(np.asarray(albedo, float), (3,))[None, :] / np.pi
    keep = (model > 0).all(axis=1)
    values, model = values[keep], model[keep]
    if len(values) < 10:
        raise CalibrationError(f"grey card: only {len(values)} usable pixels (need 10); check the card's "
                               "centre, normal, radius and the light")
    # Outliers (dust, a speck of glare, an edge pixel): beyond 5 MAD of the per-pixel ratio.
    ratio = values / model
    median = np.median(ratio, axis=0)
    mad = np.median(np.abs(ratio - median), axis=0) + 1e-12
    inlier = (np.abs(ratio - median) <= 5 * 1.4826 * mad).all(axis=1)
    values, model = values[inlier], model[inlier]
    intensity = (values * model).sum(axis=0) / (model * model).sum(axis=0)
    residual = float(np.sqrt(np.mean((values - model * intensity) ** 2)) / np.mean(values))
    return IntensityFit(intensity, int(len(values)), residual)


# --------------------------------------------------------------------------- mirror spheres
def sphere_hits(origins: np.ndarray, directions: np.ndarray, centre, radius: float):
    """First intersections of rays with a sphere.

    Returns
    -------
    hit : (n,) bool; t : (n,) float64 ray parameter (inf on a miss).
    """
    oc = origins - np.asarray(centre, float)
    b = np.einsum("ij,ij->i", directions, oc)
    c = np.einsum("ij,ij->i", oc, oc) - radius * radius
    disc = b * b - c
    hit = disc > 0
    t = np.full(len(origins), np.inf)
    t[hit] = -b[hit] - np.sqrt(disc[hit])
    hit &= t > 0
    t[~hit] = np.inf
    return hit, t


def reflect(directions: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Mirror reflection of ray directions ``(n, 3)`` about unit normals ``(n, 3)``."""
    return directions - 2.0 * np.einsum("ij,ij->i", directions, normals)[:, None] * normals


@dataclass
class Highlight:
    """A highlight on a mirror sphere and the ray towards the light it implies.

    Attributes
    ----------
    pixel : (2,) float64, intensity-weighted centroid (u, v), pixel centres at +0.5.
    point : (3,) the sphere point seen there; direction : (3,) unit reflected ray towards the light.
    peak : float, the highlight's peak luminance.
    """

    pixel: np.ndarray
    point: np.ndarray
    direction: np.ndarray
    peak: float


def find_highlight(image: np.ndarray, camera, centre, radius: float, window: int = 4,
                   min_peak: float = 1e-3, max_view_angle_deg: float = 80.0) -> Highlight | None:
    """The brightest spot on a mirror sphere in a linear image, or None.

    Parameters
    ----------
    image : (h, w, 3) float, linear values (clipped highlights are fine: their centroid counts).
    camera : the view's :class:`pipeline.manifest.Camera`.
    centre, radius : the sphere, world units.
    window : half size in pixels of the square around the peak whose pixels above half the peak
        form the highlight (its centroid is the sub-pixel position).
    min_peak : below this peak luminance there is no highlight.
    max_view_angle_deg : pixels seen at grazing angles (near the sphere's rim) are ignored:
        there a tenth of a pixel turns the normal by degrees.

    Returns
    -------
    Highlight or None when the sphere is not in view or shows no highlight.
    """
    height, width = image.shape[:2]
    box = _sphere_box(camera, centre, radius, width, height)
    if box is None:
        return None
    (c0, c1), (r0, r1) = box
    uu, vv = np.meshgrid(np.arange(c0, c1) + 0.5, np.arange(r0, r1) + 0.5)
    origins, directions = conventions.camera_rays(np.stack([uu.ravel(), vv.ravel()], 1), camera.K,
                                                  camera.world_to_camera, camera.distortion)
    hit, t = sphere_hits(origins, directions, centre, radius)
    points = origins + np.where(hit, t, 0.0)[:, None] * directions
    normals = (points - np.asarray(centre, float)) / radius
    facing = -np.einsum("ij,ij->i", directions, normals) > np.cos(np.radians(max_view_angle_deg))
    usable = np.zeros((height, width), dtype=bool)
    usable[r0:r1, c0:c1] = (hit & facing).reshape(r1 - r0, c1 - c0)
    finite = np.isfinite(image)
    # An HDR merge marks pixels clipped in every bracket as inf: count them at the brightest value.
    image = np.where(finite, image, np.max(image[finite], initial=0.0))
    luminance = np.where(usable, image.mean(axis=2), 0.0)
    peak_index = int(np.argmax(luminance))
    peak = float(luminance.flat[peak_index])
    if peak < min_peak:
        return None
    row, col = divmod(peak_index, width)
    r0, r1 = max(row - window, 0), min(row + window + 1, height)
    c0, c1 = max(col - window, 0), min(col + window + 1, width)
    patch = luminance[r0:r1, c0:c1]
    # The highlight: pixels above half the peak plus a one-pixel fringe (partly covered pixels).
    # A pixel's value is the highlight's coverage of it, so the value-weighted mean of pixel
    # centres is the highlight's centre to a small fraction of a pixel.
    weights = patch * _grow(patch >= 0.5 * peak)
    vv, uu = np.meshgrid(np.arange(r0, r1) + 0.5, np.arange(c0, c1) + 0.5, indexing="ij")
    u, v = (weights * uu).sum() / weights.sum(), (weights * vv).sum() / weights.sum()
    origin, direction = conventions.camera_rays(np.array([[u, v]]), camera.K, camera.world_to_camera, camera.distortion)
    hit, t = sphere_hits(origin, direction, centre, radius)
    if not hit[0]:
        return None
    point = origin[0] + t[0] * direction[0]
    normal = (point - np.asarray(centre, float)) / radius
    ray = reflect(direction, normal[None, :])[0]
    return Highlight(np.array([u, v]), point, ray / np.linalg.norm(ray), peak)


def _sphere_box(camera, centre, radius: float, width: int, height: int):
    """Pixel bounds ``((col0, col1), (row0, row1))`` of a sphere's image (with margin), or None.

    From the projections of points on the sphere's outline as seen from the camera (a circle
    of the sphere perpendicular to the viewing direction, slightly enlarged).
    """
    centre = np.asarray(centre, float)
    eye = conventions.camera_centre(camera.world_to_camera)
    axis = centre - eye
    distance = np.linalg.norm(axis)
    if distance <= radius:
        return None
    frame = conventions.shading_frames((axis / distance)[None])[0]
    angles = np.linspace(0.0, 2 * np.pi, 64, endpoint=False)
    # The outline circle is nearer than the centre; 1.2 x radius covers it from any distance.
    ring = centre + 1.2 * radius * (np.cos(angles)[:, None] * frame[0] + np.sin(angles)[:, None] * frame[1])
    pixels, depth = conventions.project(ring, camera.K, camera.world_to_camera, camera.distortion)
    if (depth <= 0).any():
        return None
    c0, r0 = np.floor(pixels.min(axis=0)).astype(int) - 2
    c1, r1 = np.ceil(pixels.max(axis=0)).astype(int) + 2
    c0, c1, r0, r1 = max(c0, 0), min(c1, width), max(r0, 0), min(r1, height)
    if c0 >= c1 or r0 >= r1:
        return None
    return (c0, c1), (r0, r1)


def _grow(mask: np.ndarray) -> np.ndarray:
    """``mask`` plus its 8-neighbours."""
    from scipy.ndimage import binary_dilation

    return binary_dilation(mask, structure=np.ones((3, 3), dtype=bool))


@dataclass
class PositionFit:
    """Result of :func:`triangulate_rays`.

    Attributes
    ----------
    position : (3,) float64, world units.
    rms_distance : RMS distance from the position to the rays (world units).
    max_distance : largest distance to a ray.
    rays : number of rays used.
    condition : ratio of the largest to the smallest eigenvalue of the normal matrix (how
        well the rays' directions pin the point down; parallel rays give inf).
    """

    position: np.ndarray
    rms_distance: float
    max_distance: float
    rays: int
    condition: float


def triangulate_rays(points: np.ndarray, directions: np.ndarray) -> PositionFit:
    """The point nearest (least squares) to rays ``points (n, 3) + t directions (n, 3)``.

    Raises
    ------
    CalibrationError with fewer than two rays or (nearly) parallel rays.
    """
    points, directions = np.asarray(points, float), np.asarray(directions, float)
    if len(points) < 2:
        raise CalibrationError(f"light position needs at least two highlight rays, got {len(points)}")
    directions = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    projectors = np.eye(3)[None] - directions[:, :, None] * directions[:, None, :]
    normal_matrix = projectors.sum(axis=0)
    eigen = np.linalg.eigvalsh(normal_matrix)
    condition = float(eigen[-1] / eigen[0]) if eigen[0] > 1e-12 else np.inf
    if not np.isfinite(condition) or condition > 1e6:
        raise CalibrationError("the highlight rays are (nearly) parallel: use spheres further apart or more views")
    position = np.linalg.solve(normal_matrix, np.einsum("nij,nj->i", projectors, points))
    offsets = position - points
    distances = np.linalg.norm(offsets - np.einsum("ij,ij->i", offsets, directions)[:, None] * directions, axis=1)
    return PositionFit(position, float(np.sqrt(np.mean(distances**2))), float(distances.max()), len(points), condition)
