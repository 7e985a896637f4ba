"""THE conventions of the project: one home for every frame, pixel centre and texture orientation.

Anything that builds a camera matrix, offsets a pixel by a half, turns a world direction into a
shading frame or maps a texel to USD ``st`` calls a function of this module. A second copy
elsewhere is a bug waiting to happen.

Camera (manifest v1, COLMAP/OpenCV)
    +x right, +y down, +z forward. ``world_to_camera`` is a row-major 4x4: ``x_cam = R x_world + t``.
    Pixel coordinates: the upper-left corner of the upper-left pixel is (0, 0); the centre of
    pixel (column i, row j) is (i + 0.5, j + 0.5); ``u = fx x/z + cx``, ``v = fy y/z + cy``.
Camera (USD)
    looks down -z with +y up: the USD camera frame is the COLMAP frame with y and z negated.
Textures
    A texture is an image array ``(height, width, channels)``, row 0 at the top (as OIIO reads
    it). USD ``st`` (0, 0) is the image's lower-left corner, so texel (column x, row y) has its
    centre at ``s = (x + 0.5) / width``, ``t = 1 - (y + 0.5) / height``.
Shading frame
    Right-handed orthonormal (tangent, bitangent, normal), built deterministically from the
    normal alone (Duff et al. 2017, "Building an orthonormal basis, revisited"). The Lafortune
    model used here is isotropic, so the tangent's azimuth never changes a BRDF value, but a
    deterministic frame keeps lumitexel files reproducible.
Lights
    Point light: radiant intensity I (per steradian); irradiance at distance d is ``I cos / d^2``.
    Directional light: ``direction`` points from the object towards the light; intensity is the
    irradiance on a surface facing it.
"""
from __future__ import annotations

import numpy as np

#: COLMAP camera axes -> USD camera axes (and back): negate y and z.
COLMAP_TO_USD_CAMERA = np.diag([1.0, -1.0, -1.0, 1.0])


# --------------------------------------------------------------------------- cameras
def intrinsic_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Pinhole matrix K ``(3, 3)`` in the COLMAP pixel convention (centres at +0.5)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def look_at(centre: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """COLMAP ``world_to_camera (4, 4)`` of a camera at ``centre`` looking at ``target``.

    Camera rows are (right, down, forward) in world coordinates (+x right, +y down, +z forward);
    ``up`` is the world direction shown at the top of the image.
    """
    centre, target = np.asarray(centre, dtype=np.float64), np.asarray(target, dtype=np.float64)
    forward = (target - centre) / np.linalg.norm(target - centre)
    up = np.asarray(up, dtype=np.float64)
    if abs(forward @ up) > 0.999 * np.linalg.norm(up):  # looking along up: any other up will do
        up = np.array([0.0, 1.0, 0.0]) if abs(forward[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    matrix = np.eye(4)
    matrix[:3, :3] = rotation
    matrix[:3, 3] = -rotation @ centre
    return matrix


def camera_centre(world_to_camera: np.ndarray) -> np.ndarray:
    """Camera centre in world coordinates ``(3,)`` from a ``(4, 4)`` world_to_camera."""
    rotation, translation = world_to_camera[:3, :3], world_to_camera[:3, 3]
    return -rotation.T @ translation


def flash_position(world_to_camera: np.ndarray, offset) -> np.ndarray:
    """World position (3,) of a light fixed to a camera at ``offset`` (3,) in the camera frame
    (+x right, +y down, +z forward): ``R^T (offset - t)``."""
    w = np.asarray(world_to_camera, dtype=np.float64)
    return camera_centre(w) + w[:3, :3].T @ np.asarray(offset, dtype=np.float64)


def usd_camera_to_world(world_to_camera: np.ndarray) -> np.ndarray:
    """The USD camera prim's local-to-world matrix, column-vector convention ``(4, 4)``.

    USD stores matrices for row vectors (``Gf.Matrix4d`` is the transpose of this one); see
    :func:`pipeline.usdio.to_gf_matrix`.
    """
    return np.linalg.inv(np.asarray(world_to_camera, dtype=np.float64)) @ COLMAP_TO_USD_CAMERA


def world_to_camera_from_usd(camera_to_world: np.ndarray) -> np.ndarray:
    """Inverse of :func:`usd_camera_to_world`: USD camera local-to-world -> COLMAP world_to_camera."""
    return COLMAP_TO_USD_CAMERA @ np.linalg.inv(np.asarray(camera_to_world, dtype=np.float64))


#: Horizontal film aperture written to USD cameras (mm, the 35 mm still frame). Only the ratios
#: focal/aperture matter; a fixed aperture makes focal lengths read like a photographer's.
USD_HORIZONTAL_APERTURE_MM = 36.0


def usd_camera_lens(fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> dict:
    """USD camera lens attributes that reproduce a COLMAP pinhole exactly.

    With ``p = horizontalAperture / width`` (film units per pixel) the USD film point of a
    camera-space point is ``x_f = focalLength X / -Z``; matching ``u = fx x/z + cx`` gives
    ``focalLength = p fx``, ``horizontalApertureOffset = p (width/2 - cx)`` and, with y up on the
    film and down in the image, ``verticalApertureOffset = p_y (cy - height/2)`` where
    ``p_y = focalLength / fy``.

    Returns
    -------
    dict with focalLength, horizontalAperture, verticalAperture, horizontalApertureOffset,
    verticalApertureOffset (all float, film units).
    """
    pitch_x = USD_HORIZONTAL_APERTURE_MM / width
    focal = pitch_x * fx
    pitch_y = focal / fy
    return {
        "focalLength": focal,
        "horizontalAperture": pitch_x * width,
        "verticalAperture": pitch_y * height,
        "horizontalApertureOffset": pitch_x * (width / 2.0 - cx),
        "verticalApertureOffset": pitch_y * (cy - height / 2.0),
    }


def pinhole_from_usd_lens(focal_length: float, horizontal_aperture: float, vertical_aperture: float,
                          horizontal_offset: float, vertical_offset: float, width: int, height: int):
    """Inverse of :func:`usd_camera_lens`: USD lens attributes -> ``(fx, fy, cx, cy)``."""
    pitch_x = horizontal_aperture / width
    pitch_y = vertical_aperture / height
    fx, fy = focal_length / pitch_x, focal_length / pitch_y
    cx = width / 2.0 - horizontal_offset / pitch_x
    cy = height / 2.0 + vertical_offset / pitch_y
    return fx, fy, cx, cy


def distort(xn: np.ndarray, yn: np.ndarray, distortion) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV ``k1 k2 p1 p2 k3`` distortion of normalised image coordinates ``x/z, y/z``."""
    k1, k2, p1, p2, k3 = (list(distortion) + [0.0] * 5)[:5]
    r2 = xn * xn + yn * yn
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = xn * radial + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
    yd = yn * radial + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn
    return xd, yd


def undistort(xd: np.ndarray, yd: np.ndarray, distortion, iterations: int = 20):
    """Invert :func:`distort` by fixed-point iteration (OpenCV's ``undistortPoints`` scheme)."""
    xn, yn = xd.copy(), yd.copy()
    if not np.any(np.asarray(distortion, dtype=float)):
        return xn, yn
    for _ in range(iterations):
        xe, ye = distort(xn, yn, distortion)
        xn = xn - (xe - xd)
        yn = yn - (ye - yd)
    return xn, yn


def project(points: np.ndarray, K: np.ndarray, world_to_camera: np.ndarray, distortion=None):
    """Project world points to pixel coordinates (COLMAP convention).

    Parameters
    ----------
    points : (n, 3) float, world coordinates.
    K : (3, 3) float, from :func:`intrinsic_matrix`.
    world_to_camera : (4, 4) float.
    distortion : optional OpenCV ``k1 k2 p1 p2 k3``.

    Returns
    -------
    pixels : (n, 2) float64, ``(u, v)``: column and row coordinates, pixel centres at +0.5.
    depth : (n,) float64, camera-space z (positive in front of the camera).
    """
    points = np.asarray(points, dtype=np.float64)
    # einsum, not @: a threaded BLAS call on (n, 3) x (3, 3) costs more than the arithmetic here.
    cam = np.einsum("ij,nj->ni", world_to_camera[:3, :3], points) + world_to_camera[:3, 3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xn, yn = cam[:, 0] / z, cam[:, 1] / z
    if distortion is not None and np.any(np.asarray(distortion, dtype=float)):
        xn, yn = distort(xn, yn, distortion)
    u = K[0, 0] * xn + K[0, 1] * yn + K[0, 2]
    v = K[1, 1] * yn + K[1, 2]
    return np.stack([u, v], axis=1), z


def pixel_centres(width: int, height: int) -> np.ndarray:
    """Pixel-centre coordinates ``(height, width, 2)`` float64 as ``(u, v)`` = (col + 0.5, row + 0.5)."""
    u = np.arange(width, dtype=np.float64) + 0.5
    v = np.arange(height, dtype=np.float64) + 0.5
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv], axis=-1)


def camera_rays(pixels: np.ndarray, K: np.ndarray, world_to_camera: np.ndarray, distortion=None):
    """World-space rays through pixel coordinates (inverse of :func:`project`).

    Parameters
    ----------
    pixels : (n, 2) float, ``(u, v)`` pixel coordinates (centres at +0.5).

    Returns
    -------
    origins : (n, 3) float64, the camera centre repeated.
    directions : (n, 3) float64, unit length.
    """
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    yn = (pixels[:, 1] - K[1, 2]) / K[1, 1]
    xn = (pixels[:, 0] - K[0, 2] - K[0, 1] * yn) / K[0, 0]
    if distortion is not None and np.any(np.asarray(distortion, dtype=float)):
        xn, yn = undistort(xn, yn, distortion)
    cam_dirs = np.stack([xn, yn, np.ones_like(xn)], axis=1)
    dirs = np.einsum("ji,nj->ni", world_to_camera[:3, :3], cam_dirs)  # R^T d
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origins = np.broadcast_to(camera_centre(world_to_camera), dirs.shape).copy()
    return origins, dirs


# --------------------------------------------------------------------------- textures
def texel_to_st(x, y, width: int, height: int):
    """Texel (column x, row y from the top) -> USD ``st`` of its centre; (0, 0) is lower-left.

    Parameters
    ----------
    x, y : (n,) int or float, column and row indices.

    Returns
    -------
    st : (n, 2) float64.
    """
    s = (np.asarray(x, dtype=np.float64) + 0.5) / width
    t = 1.0 - (np.asarray(y, dtype=np.float64) + 0.5) / height
    return np.stack([s, t], axis=-1)


def st_to_texel(st: np.ndarray, width: int, height: int) -> np.ndarray:
    """USD ``st`` -> continuous texel coordinates ``(n, 2)`` as (column, row), centres at +0.5.

    ``floor`` of the result is the texel that contains the point; subtract 0.5 for the
    bilinear lattice of texel centres.
    """
    st = np.asarray(st, dtype=np.float64)
    return np.stack([st[..., 0] * width, (1.0 - st[..., 1]) * height], axis=-1)


# --------------------------------------------------------------------------- shading frames
def shading_frames(normals: np.ndarray) -> np.ndarray:
    """Deterministic right-handed orthonormal frames from unit normals.

    Duff et al. 2017, branchless and continuous except on the ``z = 0`` half-plane sign flip.

    Parameters
    ----------
    normals : (n, 3) float, unit length.

    Returns
    -------
    frames : (n, 3, 3) same dtype: ``frames[i]`` has rows (tangent, bitangent, normal), so
    ``frames[i] @ w`` expresses a world vector in the local frame (see :func:`to_local`).
    """
    n = np.asarray(normals)
    x, y, z = n[:, 0], n[:, 1], n[:, 2]
    sign = np.where(z >= 0.0, 1.0, -1.0).astype(n.dtype)
    a = -1.0 / (sign + z)
    b = x * y * a
    tangent = np.stack([1.0 + sign * x * x * a, sign * b, -sign * x], axis=1)
    bitangent = np.stack([b, sign + y * y * a, -y], axis=1)
    return np.stack([tangent, bitangent, n], axis=1).astype(n.dtype)


def to_local(vectors: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """World vectors ``(n, 3)`` -> local shading coordinates ``(n, 3)`` with frames ``(n, 3, 3)``."""
    return np.einsum("nij,nj->ni", frames, vectors)


# --------------------------------------------------------------------------- lights
def incident_light(points: np.ndarray, light_position=None, light_direction=None):
    """Unit direction towards the light and the inverse-square factor at each point.

    Parameters
    ----------
    points : (n, 3) float, world positions.
    light_position : (3,) for a point light, or
    light_direction : (3,) for a directional light (from the object towards the light).

    Returns
    -------
    to_light : (n, 3) float64, unit vectors from the point to the light.
    falloff : (n,) float64, ``1 / d^2`` for a point light, 1 for a directional one; the
        irradiance is ``intensity * falloff * cos(theta_i)``.
    distance : (n,) float64, distance to the light (``inf`` for a directional light).
    """
    points = np.asarray(points, dtype=np.float64)
    if light_position is not None:
        delta = np.asarray(light_position, dtype=np.float64)[None, :] - points
        distance = np.linalg.norm(delta, axis=1)
        return delta / distance[:, None], 1.0 / distance**2, distance
    direction = np.asarray(light_direction, dtype=np.float64)
    direction = direction / np.linalg.norm(direction)
    n = points.shape[0]
    return np.broadcast_to(direction, (n, 3)).copy(), np.ones(n), np.full(n, np.inf)
