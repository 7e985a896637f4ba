"""Camera pose refinement by silhouettes, for objects feature matching finds nothing on.

A smooth, untextured, glossy object gives SIFT nothing to match, but its outline is sharp in
every photograph. Each shot's pose is refined on its own (6 degrees of freedom, the mesh fixed:
the frame cannot drift) so that the mesh's silhouette falls on the photograph's:

1. **Target.** The shot's mask when the manifest gives one; otherwise the *lit region* of the
   photograph (pixels brighter than ``lit_fraction`` of its 99th percentile, holes filled, the
   largest connected piece), which is the silhouette where the light reaches the rim.
   Its signed distance field (pixels, negative inside; the boundary half way between the last
   object pixel centre and the first background one) is interpolated bilinearly.
2. **Model outline.** The mesh's contour generator under the current pose: points along every
   edge between a face turned to the camera and one turned away, kept when a ray from the camera
   passing :data:`OUTWARD_PX` outside the point (in the image) misses the mesh: the point is then
   on the outline of the mesh's image, not a fold inside it nor a hidden part of the zigzag a
   tessellated rim draws (those lie up to ~1.7 px inside the outline at 512², and a
   depth-buffer test at 1.5 px kept a third of them). Against a lit-region target only the
   outline points the light reaches count (a rim in attached shadow is dark in the
   photograph, so the lit region has no edge there).
3. **Fit to the distance field.** ``scipy.optimize.least_squares`` (soft-L1 loss, 1 px scale)
   moves the camera (a rotation about its centre and a translation, in the camera frame) to
   bring the projected outline points onto the target's zero level; the outline is extracted
   again at the new pose and the fit repeated until the pose stops moving (an ICP on outlines).
   This converges from several pixels off, but a binary target's distance field is a
   staircase: its error (~0.14 px RMS, correlated along the outline) leaves the pose off by
   up to 0.2 deg / 2 mm on a near-spherical object, whose orbit the outline barely constrains.
4. **Fit to the target's pixels.** What a binary target really says is, for each pixel centre
   beside its outline, that it lies inside or outside the object. The last fit therefore
   classifies those pixels: each boundary pixel centre's signed distance to the projected
   outline (through its nearest outline point and that point's edge) should have the sign its
   label gives; the loss is the probit ``-log Phi(label * distance / sigma)`` (soft-L1 beyond a
   pixel of violation), annealed from ``20 sigma`` to ``sigma`` =
   :attr:`SilhouetteOptions.label_px`. The pose then sits inside the set of poses every pixel
   agrees with, not where the staircase's bias puts it. Measured on the untextured blob at 512²
   (24 shots, 1 deg / 4 mm): worst shot 0.218 deg / 2.13 mm -> 0.022 deg / 0.21 mm.

Why by hand: no library here fits a mesh's silhouette to an image mask (pycolmap works on
features, pymeshlab and trimesh do not do image alignment); the parts (Embree, scipy's distance transform, KD-tree and least squares) are the
libraries'.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .. import conventions

log = logging.getLogger("svbrdf")

#: A rim point counts as lit (against a lit-region target) when the cosine between its normal and
#: the light exceeds this: nearer the terminator its pixel is too dark to pass ``lit_fraction``.
LIT_RIM_COS = 0.1
#: How far outside an outline point (pixels, in the image) the ray that tests it passes.
OUTWARD_PX = 0.05
#: The pixel fit's probit widths, in units of ``label_px``: annealed, so that the first rounds
#: pull a pose a fraction of a pixel off smoothly and the last one treats the labels as exact.
LABEL_ANNEALING = (20.0, 5.0, 2.0, 1.0)
#: Boundary pixels further than this (pixels) from the model outline are left out of the pixel
#: fit (a part of the target the mesh does not explain, or an unlit rim's terminator).
LABEL_REACH_PX = 3.0


@dataclass(frozen=True)
class SilhouetteOptions:
    """Parameters of :func:`refine_by_silhouettes` (the poses stage's Config documents them)."""

    lit_fraction: float = 0.02
    contour_spacing_px: float = 1.0
    max_contour_points: int = 20000
    silhouette_iterations: int = 12
    label_px: float = 0.01


@dataclass
class SilhouetteRefinement:
    """Result of :func:`refine_by_silhouettes`, one entry per camera.

    Attributes
    ----------
    world_to_camera : list of (4, 4) float64, refined poses.
    rms_before_px, rms_after_px : (n,) RMS distance of the contour points to the target outline
        (pixels), at the initial and at the refined pose.
    contour_points : (n,) points of the last contour.
    rotation_change_deg : (n,) rotation between initial and refined pose.
    centre_change : (n,) camera centre displacement (world units).
    target : list of str, "mask" or "lit region".
    rotation_sigma_deg, centre_sigma : (n,) what the outline constrains (see :func:`_uncertainty`).
    """

    world_to_camera: list
    rms_before_px: np.ndarray
    rms_after_px: np.ndarray
    contour_points: np.ndarray
    rotation_change_deg: np.ndarray
    centre_change: np.ndarray
    target: list
    rotation_sigma_deg: np.ndarray
    centre_sigma: np.ndarray


class MeshEdges:
    """The edges of a triangle mesh with the (one or two) faces beside each.

    Parameters
    ----------
    vertices : (nv, 3) float; faces : (nf, 3) int.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        from ..geometry.mesh import face_normals

        self.vertices = np.asarray(vertices, np.float64)
        self.faces = np.asarray(faces, np.int64)
        self.face_normals = face_normals(self.vertices, self.faces)
        self.face_centres = self.vertices[self.faces].mean(axis=1)
        corners = np.stack([self.faces[:, [0, 1]], self.faces[:, [1, 2]], self.faces[:, [2, 0]]], axis=1).reshape(-1, 2)
        corners.sort(axis=1)
        owner = np.repeat(np.arange(len(self.faces)), 3)
        unique, inverse, counts = np.unique(corners, axis=0, return_inverse=True, return_counts=True)
        order = np.argsort(inverse, kind="stable")
        first = np.zeros(len(unique) + 1, np.int64)
        first[1:] = np.cumsum(counts)
        self.edges = unique  # (ne, 2) vertex indices
        self.face_a = owner[order[first[:-1]]]
        # A boundary edge (one face) is its own neighbour: it is a contour when its face is front.
        second = np.minimum(first[:-1] + 1, first[1:] - 1)
        self.face_b = owner[order[second]]
        self.boundary = counts == 1

    def contour(self, eye: np.ndarray) -> np.ndarray:
        """Edges ``(m,)`` (indices) between a face turned towards ``eye (3,)`` and one turned away."""
        front = np.einsum("ij,ij->i", self.face_normals, eye[None, :] - self.face_centres) > 0
        return np.flatnonzero((front[self.face_a] != front[self.face_b]) | (self.boundary & front[self.face_a]))


def signed_distance(mask: np.ndarray) -> np.ndarray:
    """Signed distance ``(h, w)`` in pixels to the outline of ``mask (h, w) bool``: negative inside;
    the zero level lies half way between an object pixel centre and a background one."""
    from scipy.ndimage import distance_transform_edt

    inside = distance_transform_edt(mask)     # to the nearest background centre
    outside = distance_transform_edt(~mask)   # to the nearest object centre
    return np.where(mask, 0.5 - inside, outside - 0.5)


#: Upsampling of a target outline before its distance field is taken (see :func:`outline_field`).
OUTLINE_UPSAMPLING = 4
#: Blur (pixels) of a binary target before it is thresholded at the finer resolution.
OUTLINE_BLUR_PX = 1.0


def outline_field(mask: np.ndarray) -> np.ndarray:
    """The signed distance (pixels) to a binary mask's outline, at :data:`OUTLINE_UPSAMPLING` x
    the image resolution (sample it at ``pixels * OUTLINE_UPSAMPLING``). A pixel-centre mask
    draws an edge as a staircase whose distance field pulls contour points by up to half a
    pixel, the same way along a whole step: a bias, which averaging over the contour removes
    only in part, and which tilts the pose. Blurred by a pixel and thresholded at 0.5 on a finer
    grid, the staircase becomes a smooth curve: measured on slanted straight edges, RMS 0.23 ->
    0.11 px at slope 0.23, 0.19 -> 0.11 at slope 0.5; an edge along a pixel row or a diagonal
    stays quantised (~0.2 px: the mask holds no more than that).
    """
    from scipy.ndimage import gaussian_filter, zoom

    soft = gaussian_filter(np.asarray(mask, np.float32), OUTLINE_BLUR_PX)
    fine = zoom(soft, OUTLINE_UPSAMPLING, order=1, grid_mode=True, mode="nearest") > 0.5
    return signed_distance(fine) / OUTLINE_UPSAMPLING


def sample_bilinear(field: np.ndarray, pixels: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """``field (h, w)`` at ``pixels (n, 2)`` (COLMAP convention, centres at +0.5), bilinear,
    clamped at the border; beyond it the distance keeps growing by ``scale`` per pixel (the
    field's value per pixel of ``pixels``)."""
    height, width = field.shape
    x = np.clip(pixels[:, 0] - 0.5, 0.0, width - 1.0)
    y = np.clip(pixels[:, 1] - 0.5, 0.0, height - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), width - 2)
    y0 = np.minimum(np.floor(y).astype(np.int64), height - 2)
    fx, fy = x - x0, y - y0
    top = (1 - fx) * field[y0, x0] + fx * field[y0, x0 + 1]
    bottom = (1 - fx) * field[y0 + 1, x0] + fx * field[y0 + 1, x0 + 1]
    # Outside the frame the clamped value underestimates the distance: add what was cut off.
    overshoot = np.hypot(pixels[:, 0] - 0.5 - x, pixels[:, 1] - 0.5 - y) * scale
    return (1 - fy) * top + fy * bottom + overshoot


def lit_region(image: np.ndarray, fraction: float) -> np.ndarray:
    """The lit object in a photograph on a dark background, ``(h, w) bool``: pixels brighter than
    ``fraction`` of the 99th percentile of the non-zero pixels, holes filled, largest piece."""
    from scipy.ndimage import binary_fill_holes, label

    luminance = np.nan_to_num(np.asarray(image, np.float64).mean(axis=2), nan=0.0, posinf=0.0)
    positive = luminance[luminance > 0]
    if not len(positive):
        return np.zeros(luminance.shape, bool)
    lit = binary_fill_holes(luminance > fraction * np.percentile(positive, 99))
    pieces, count = label(lit)
    if count > 1:
        sizes = np.bincount(pieces.ravel())
        sizes[0] = 0
        lit = pieces == np.argmax(sizes)
    return lit


def _pose(base: np.ndarray, x: np.ndarray, distance: float) -> np.ndarray:
    """``base (4, 4)`` moved by ``x = (rotation vector (3), translation / distance (3))`` in the
    camera frame: ``R = R(w) R0``, ``t = R(w) t0 + distance * dt``."""
    from scipy.spatial.transform import Rotation

    rotation = Rotation.from_rotvec(x[:3]).as_matrix()
    pose = np.eye(4)
    pose[:3, :3] = rotation @ base[:3, :3]
    pose[:3, 3] = rotation @ base[:3, 3] + distance * x[3:]
    return pose


@dataclass
class Outline:
    """Points of a mesh's outline seen from one pose, with what the pixel fit needs of them.

    Attributes
    ----------
    points : (m, 3) float, on contour edges, on the outline of the mesh's image.
    edge_start, edge_end : (m, 3) float, the ends of each point's edge (its tangent in the image).
    outward : (m, 3) float, unit, perpendicular to the view ray, pointing away from the object.
    offset : (m,) float, world length of :data:`OUTWARD_PX` pixels at the point's distance.
    """

    points: np.ndarray
    edge_start: np.ndarray
    edge_end: np.ndarray
    outward: np.ndarray
    offset: np.ndarray

    def subset(self, rows: np.ndarray) -> "Outline":
        return Outline(self.points[rows], self.edge_start[rows], self.edge_end[rows], self.outward[rows],
                       self.offset[rows])


def boundary_pixels(target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pixels of a binary target beside its outline (a 4-neighbour has the other label).

    Returns
    -------
    centres : (n, 2) float, pixel centres (COLMAP convention, +0.5).
    outside : (n,) float, +1 for a background pixel, -1 for an object pixel.
    """
    target = np.asarray(target, bool)
    padded = np.pad(target, 1, mode="edge")
    differs = ((padded[1:-1, :-2] != target) | (padded[1:-1, 2:] != target)
               | (padded[:-2, 1:-1] != target) | (padded[2:, 1:-1] != target))
    rows, cols = np.nonzero(differs)
    return np.stack([cols + 0.5, rows + 0.5], axis=1), np.where(target[rows, cols], -1.0, 1.0)


class ShotSilhouette:
    """One shot's alignment problem: its target outline, the mesh, and how to read contours."""

    def __init__(self, camera, target: np.ndarray, edges: MeshEdges, caster, light, lit_only: bool,
                 options: SilhouetteOptions):
        self.camera, self.edges, self.caster, self.light = camera, edges, caster, light
        self.lit_only, self.options = lit_only, options
        self.field = outline_field(target)
        self.boundary, self.outside = boundary_pixels(target)

    def outline(self, world_to_camera: np.ndarray) -> Outline:
        """The mesh's outline seen from ``world_to_camera`` (module docstring, step 2)."""
        edges, camera = self.edges, self.camera
        eye = conventions.camera_centre(world_to_camera)
        contour = edges.contour(eye)
        ends = edges.vertices[edges.edges[contour]]  # (m, 2, 3)
        pixels, _ = conventions.project(ends.reshape(-1, 3), camera.K, world_to_camera, camera.distortion)
        length = np.linalg.norm(pixels[0::2] - pixels[1::2], axis=1)
        steps = np.clip(np.ceil(length / self.options.contour_spacing_px), 1, 64).astype(np.int64)
        edge_of = np.repeat(np.arange(len(contour)), steps)
        within = (np.arange(len(edge_of)) - np.repeat(np.cumsum(steps) - steps, steps) + 0.5) / steps[edge_of]
        points = ends[edge_of, 0] + within[:, None] * (ends[edge_of, 1] - ends[edge_of, 0])
        if len(points) > self.options.max_contour_points:
            chosen = np.linspace(0, len(points) - 1, self.options.max_contour_points).astype(np.int64)
            points, edge_of = points[chosen], edge_of[chosen]
        # The rim's normal is the mean of its two faces' (one turned to the camera, one away);
        # without its component along the view ray it points out of the object's image.
        edge = contour[edge_of]
        rim = edges.face_normals[edges.face_a[edge]] + edges.face_normals[edges.face_b[edge]]
        view = points - eye[None, :]
        distance = np.linalg.norm(view, axis=1)
        view /= np.maximum(distance, 1e-12)[:, None]
        outward = rim - np.einsum("ij,ij->i", rim, view)[:, None] * view
        length = np.linalg.norm(outward, axis=1)
        outward /= np.maximum(length, 1e-12)[:, None]
        offset = OUTWARD_PX * distance / camera.fx
        probe = points + offset[:, None] * outward - eye[None, :]
        probe /= np.linalg.norm(probe, axis=1, keepdims=True)
        keep = (length > 1e-9) & ~self.caster.intersect(np.repeat(eye[None, :], len(points), axis=0), probe).hit
        outline = Outline(points, ends[edge_of, 0], ends[edge_of, 1], outward, offset).subset(keep)
        edge = edge[keep]
        if self.lit_only and len(outline.points):
            normals = rim[keep] / np.maximum(np.linalg.norm(rim[keep], axis=1, keepdims=True), 1e-12)
            to_light, _, light_distance = conventions.incident_light(
                outline.points, self.light.position if self.light.kind == "point" else None,
                self.light.direction if self.light.kind != "point" else None)
            lit = np.einsum("ij,ij->i", normals, to_light) > LIT_RIM_COS
            lit[lit] = self.caster.lit_by(outline.points[lit], to_light[lit], light_distance[lit], normals[lit])
            outline = outline.subset(lit)
        return outline

    def contour_points(self, world_to_camera: np.ndarray) -> np.ndarray:
        """Points ``(m, 3)`` of the mesh's outline seen from ``world_to_camera``."""
        return self.outline(world_to_camera).points

    def pixel_distances(self, outline: Outline, world_to_camera: np.ndarray, centres: np.ndarray) -> np.ndarray:
        """Signed distances (pixels, positive outside) of ``centres (n, 2)`` to the projected
        outline, each through its own outline point (``outline`` has one row per centre) and the
        tangent of that point's edge."""
        camera = self.camera

        def image(points):
            return conventions.project(points, camera.K, world_to_camera, camera.distortion)[0]

        at = image(outline.points)
        tangent = image(outline.edge_end) - image(outline.edge_start)
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
        normal = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)
        away = image(outline.points + outline.offset[:, None] * outline.outward) - at
        normal *= np.where(np.einsum("ij,ij->i", normal, away) < 0, -1.0, 1.0)[:, None]
        return np.einsum("ij,ij->i", centres - at, normal)

    def pixel_pairs(self, world_to_camera: np.ndarray) -> tuple[Outline, np.ndarray, np.ndarray]:
        """The boundary pixels the outline at this pose explains, each with its nearest outline
        point: within :data:`LABEL_REACH_PX`, and beside the point along its tangent (not past
        the end of an outline piece). Returns (outline rows, centres (n, 2), outside (n,))."""
        from scipy.spatial import cKDTree

        outline = self.outline(world_to_camera)
        if len(outline.points) < 2 or not len(self.boundary):
            return outline.subset(np.zeros(0, np.int64)), self.boundary[:0], self.outside[:0]
        at = conventions.project(outline.points, self.camera.K, world_to_camera, self.camera.distortion)[0]
        distance, nearest = cKDTree(at).query(self.boundary)
        pairs = outline.subset(nearest)
        across = np.abs(self.pixel_distances(pairs, world_to_camera, self.boundary))
        along = np.sqrt(np.maximum(distance ** 2 - across ** 2, 0.0))
        use = (distance < LABEL_REACH_PX) & (along <= self.options.contour_spacing_px)
        return pairs.subset(use), self.boundary[use], self.outside[use]

    def residuals(self, points: np.ndarray, world_to_camera: np.ndarray) -> np.ndarray:
        """Signed distance (pixels) of ``points (m, 3)`` projected with the pose to the target outline."""
        pixels, depth = conventions.project(points, self.camera.K, world_to_camera, self.camera.distortion)
        return np.where(depth > 0, sample_bilinear(self.field, pixels * OUTLINE_UPSAMPLING, 1.0 / OUTLINE_UPSAMPLING), 1e3)


def refine_shot(problem: ShotSilhouette, world_to_camera: np.ndarray, iterations: int):
    """Refine one pose.

    Returns
    -------
    world_to_camera : (4, 4); rms_before, rms_after : float, pixels; contour_points : int;
    uncertainty : (rotation degrees, centre world units), see :func:`_uncertainty`.
    """
    from scipy.optimize import least_squares

    base = np.asarray(world_to_camera, np.float64)
    # The translation's unit: the camera's distance to the object (not to the world origin: a
    # COLMAP model often has its first camera there).
    distance = float(np.linalg.norm(conventions.camera_centre(base) - problem.edges.vertices.mean(axis=0)))
    x = np.zeros(6)
    points = problem.contour_points(base)
    rms_before = float(np.sqrt(np.mean(problem.residuals(points, base) ** 2))) if len(points) else np.inf
    for _ in range(iterations):
        if len(points) < 20:
            break
        solution = least_squares(lambda p: problem.residuals(points, _pose(base, p, distance)), x,
                                 loss="soft_l1", f_scale=1.0, x_scale=1e-3, method="trf")
        step = np.abs(solution.x - x).max()
        x = solution.x
        points = problem.contour_points(_pose(base, x, distance))
        if step < 1e-6:  # ~0.06 mdeg and a micrometre per metre of distance
            break
    if len(points) >= 20:
        x = _fit_pixels(problem, base, x, distance, iterations)
        points = problem.contour_points(_pose(base, x, distance))
    pose = _pose(base, x, distance)
    residuals = problem.residuals(points, pose)
    rms_after = float(np.sqrt(np.mean(residuals ** 2))) if len(points) else np.inf
    return pose, rms_before, rms_after, len(points), _uncertainty(problem, points, base, x, distance, rms_after)


def _fit_pixels(problem: ShotSilhouette, base: np.ndarray, x: np.ndarray, distance: float, iterations: int) -> np.ndarray:
    """Step 4 of the module docstring: the pose ``x (6,)`` (as in :func:`_pose`) whose outline
    puts every boundary pixel of the target on the side its label says, starting from ``x``."""
    from scipy.optimize import least_squares
    from scipy.special import log_ndtr

    for sigma in problem.options.label_px * np.asarray(LABEL_ANNEALING):
        for _ in range(iterations):
            outline, centres, outside = problem.pixel_pairs(_pose(base, x, distance))
            if len(centres) < 20:
                return x

            def residuals(p):
                margin = outside * problem.pixel_distances(outline, _pose(base, p, distance), centres) / sigma
                return np.sqrt(-2.0 * log_ndtr(margin))  # ~ the violation in sigmas where the label disagrees

            # soft-L1 beyond a pixel of violation: a pixel the mesh cannot explain pulls, not drags
            solution = least_squares(residuals, x, loss="soft_l1", f_scale=1.0 / sigma, x_scale=1e-3, method="trf")
            step = np.abs(solution.x - x).max()
            x = solution.x
            if step < 1e-7:
                break
    return x


def _uncertainty(problem: ShotSilhouette, points: np.ndarray, base: np.ndarray, x: np.ndarray, distance: float,
                 rms: float) -> tuple[float, float]:
    """Standard deviations of the refined pose's rotation (degrees) and camera centre (world
    units) that the outline constrains: ``rms^2 (J^T J)^-1`` of the contour residuals, with J
    by central differences, mapped to the centre by its own Jacobian. Along a direction the
    outline cannot tell (orbiting a sphere) it is large: the refinement is refused there."""
    if len(points) < 20 or not np.isfinite(rms):
        return np.inf, np.inf
    h = 1e-6
    jacobian = np.empty((len(points), 6))
    centre_jacobian = np.empty((3, 6))
    for k in range(6):
        step = np.zeros(6)
        step[k] = h
        plus, minus = _pose(base, x + step, distance), _pose(base, x - step, distance)
        jacobian[:, k] = (problem.residuals(points, plus) - problem.residuals(points, minus)) / (2 * h)
        centre_jacobian[:, k] = (conventions.camera_centre(plus) - conventions.camera_centre(minus)) / (2 * h)
    try:
        covariance = rms ** 2 * np.linalg.inv(jacobian.T @ jacobian)
    except np.linalg.LinAlgError:
        return np.inf, np.inf
    rotation = np.sqrt(np.linalg.eigvalsh(covariance[:3, :3]).max())
    centre = np.sqrt(np.linalg.eigvalsh(centre_jacobian @ covariance @ centre_jacobian.T).max())
    return float(np.degrees(rotation)), float(centre)


def refine_by_silhouettes(images: list[np.ndarray], masks: list, cameras: list, lights: list,
                          vertices: np.ndarray, faces: np.ndarray,
                          options: SilhouetteOptions = SilhouetteOptions(), progress=None) -> SilhouetteRefinement:
    """Refine every camera's pose so that the mesh's silhouette matches the photograph's.

    Parameters
    ----------
    images : per camera, (h, w, 3) float linear photograph (used when it has no mask).
    masks : per camera, an (h, w) bool object mask or None (then the lit region is the target).
    cameras : :class:`pipeline.manifest.Camera` with the initial poses.
    lights : per camera, its :class:`pipeline.manifest.Light` (which contour points are lit).
    vertices, faces : the mesh, in the frame the poses are refined in (fixed).
    progress : optional callable, called once per shot done.

    Returns
    -------
    SilhouetteRefinement
    """
    from ..geometry.raycast import RayCaster

    edges = MeshEdges(vertices, faces)
    caster = RayCaster(vertices, faces)
    poses, before, after, counts, targets, sigma = [], [], [], [], [], []
    for image, mask, camera, light in zip(images, masks, cameras, lights):
        lit_only = mask is None
        target = lit_region(image, options.lit_fraction) if lit_only else np.asarray(mask, bool)
        problem = ShotSilhouette(camera, target, edges, caster, light, lit_only, options)
        pose, rms_before, rms_after, count, uncertainty = refine_shot(problem, camera.world_to_camera,
                                                                      options.silhouette_iterations)
        sigma.append(uncertainty)
        poses.append(pose)
        before.append(rms_before)
        after.append(rms_after)
        counts.append(count)
        targets.append("lit region" if lit_only else "mask")
        if progress is not None:
            progress()
    from .poses import pose_change

    changes = np.array([pose_change(c.world_to_camera, p) for c, p in zip(cameras, poses)]).reshape(-1, 2)
    sigma = np.array(sigma).reshape(-1, 2)
    return SilhouetteRefinement(poses, np.array(before), np.array(after), np.array(counts), changes[:, 0],
                                changes[:, 1], targets, sigma[:, 0], sigma[:, 1])
