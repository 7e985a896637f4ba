"""UV atlas and texel rasterisation: which surface point each texel of the SVBRDF textures stands for.

The atlas is chosen so that one texel covers about one pixel of the shot that sees that part of
the surface best (seed section 4.1: each triangle is assigned the image in which its projected
area is largest). xatlas gives charts of uniform world-space density, so the density is one
number, ``texels_per_unit``, chosen so that the seen triangles' area in texels is ``density``
times the sum of their best projected areas in pixels.

Texels are rasterised at their centres (:func:`pipeline.conventions.st_to_texel`, centres at
+0.5): a texel whose centre lies inside a triangle in UV space is a lumitexel, its surface point
given exactly by the barycentrics of that centre (Embree convention ``p = (1-b1-b2) p0 + b1 p1
+ b2 p2``). Shared edges follow a top-left fill rule so a texel is never claimed twice by two
triangles of the same chart; a texel claimed by two charts is an overlap (counted, first wins).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .. import conventions


@dataclass
class Atlas:
    """A texture atlas of a triangle mesh.

    Attributes
    ----------
    uv : (k, 2) float64, USD ``st`` values (rounded to float32, as the primvar stores them).
    corner_index : (nf, 3) int32, index into ``uv`` of each face corner (faceVarying, indexed).
    width, height : int, texture size in texels.
    source : str, ``"xatlas"`` or ``"mesh"`` (UVs the mesh already had).
    charts : int, number of charts (0 when unknown).
    """

    uv: np.ndarray
    corner_index: np.ndarray
    width: int
    height: int
    source: str
    charts: int = 0

    def corner_texels(self) -> np.ndarray:
        """Continuous texel coordinates ``(nf, 3, 2)`` (column, row; centres at +0.5) of each corner."""
        st = self.uv[self.corner_index.reshape(-1)]
        return conventions.st_to_texel(st, self.width, self.height).reshape(-1, 3, 2)


@dataclass
class TexelMap:
    """The lumitexels of an atlas: texels whose centre lies on the surface.

    Attributes
    ----------
    texel : (L, 2) int32, (column, row), row 0 = top of the texture image; row-major order.
    face : (L,) int32, the triangle under the texel centre.
    bary : (L, 2) float64, Embree barycentrics (b1, b2) of the texel centre in that triangle.
    overlaps : int, texel centres claimed by more than one triangle (0 for a valid atlas).
    """

    texel: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    overlaps: int


# --------------------------------------------------------------------------- sizing from the shots
def projected_areas(vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, world_to_camera: np.ndarray,
                    width: int, height: int, distortion=None) -> np.ndarray:
    """Projected area in pixels of every triangle in one camera, 0 where it cannot be seen.

    A triangle counts when it faces the camera and all its corners are in front of the camera
    and inside the image; occlusion is the caller's business (see :func:`best_projected_areas`).

    Parameters
    ----------
    vertices : (nv, 3) float, world coordinates.
    faces : (nf, 3) int.
    K, world_to_camera, distortion : the camera (:func:`pipeline.conventions.project`).
    width, height : image size in pixels.

    Returns
    -------
    area : (nf,) float64, pixels squared.
    """
    pixels, depth = conventions.project(vertices, K, world_to_camera, distortion)
    corners = pixels[faces]  # (nf, 3, 2)
    edge1, edge2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    signed = 0.5 * (edge1[:, 0] * edge2[:, 1] - edge1[:, 1] * edge2[:, 0])
    inside = ((corners[..., 0] >= 0) & (corners[..., 0] <= width)
              & (corners[..., 1] >= 0) & (corners[..., 1] <= height)).all(axis=1)
    in_front = (depth[faces] > 0).all(axis=1)
    # Facing is tested in 3D (normal towards the eye), not from the winding of the projection.
    eye = conventions.camera_centre(world_to_camera)
    normal = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    centroid = vertices[faces].mean(axis=1)
    facing = np.einsum("ij,ij->i", normal, eye[None, :] - centroid) > 0
    return np.where(inside & in_front & facing, np.abs(signed), 0.0)


def best_projected_areas(vertices: np.ndarray, faces: np.ndarray, cameras, caster=None):
    """Each triangle's largest projected area over the shots and the shot giving it (seed 4.1).

    Parameters
    ----------
    vertices : (nv, 3) float; faces : (nf, 3) int.
    cameras : sequence of ``pipeline.manifest.Camera`` (``.K``, ``.world_to_camera``,
        ``.distortion``, ``.width``, ``.height``, ``.centre``).
    caster : optional :class:`pipeline.geometry.raycast.RayCaster` of the mesh; when given a
        triangle only counts in shots that see its centroid unoccluded.

    Returns
    -------
    area : (nf,) float64, pixels squared, 0 for triangles no shot sees.
    shot : (nf,) int32, index into ``cameras`` of the best view, -1 when none.
    """
    nf = len(faces)
    best = np.zeros(nf)
    best_shot = np.full(nf, -1, dtype=np.int32)
    centroid = vertices[faces].mean(axis=1)
    geometric = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    geometric /= np.maximum(np.linalg.norm(geometric, axis=1, keepdims=True), 1e-300)
    for index, camera in enumerate(cameras):
        area = projected_areas(vertices, faces, camera.K, camera.world_to_camera, camera.width, camera.height,
                               camera.distortion)
        candidates = np.flatnonzero(area > best)
        if caster is not None and len(candidates):
            seen = caster.visible_from(centroid[candidates], camera.centre, geometric[candidates])
            candidates = candidates[seen]
        best[candidates] = area[candidates]
        best_shot[candidates] = index
    return best, best_shot


def texels_per_unit(vertices: np.ndarray, faces: np.ndarray, best_area: np.ndarray, density: float) -> float:
    """Uniform texel density (texels per world unit) matching the best views.

    ``tpu^2 * sum(world area of seen triangles) = density * sum(best projected pixel area)``:
    over the surface the shots see, a texel covers on average ``1 / density`` best-view pixels.

    Parameters
    ----------
    best_area : (nf,) float, from :func:`best_projected_areas`.
    density : texels per best-view pixel (area ratio).

    Raises
    ------
    ValueError when no shot sees any triangle.
    """
    seen = best_area > 0
    if not seen.any():
        raise ValueError("no shot sees any triangle of the mesh: check the camera poses")
    world = 0.5 * np.linalg.norm(np.cross(vertices[faces[seen, 1]] - vertices[faces[seen, 0]],
                                          vertices[faces[seen, 2]] - vertices[faces[seen, 0]]), axis=1)
    return math.sqrt(density * best_area[seen].sum() / world.sum())


# --------------------------------------------------------------------------- building an atlas
def _round_st(uv: np.ndarray) -> np.ndarray:
    """st values as the float32 primvar stores them (so rasterisation matches what is written)."""
    return np.asarray(uv, dtype=np.float32).astype(np.float64)


#: Fraction of an xatlas atlas covered by charts (0.55-0.65 on the shared meshes); a low guess
#: keeps a predicted-to-fit atlas inside the cap.
TYPICAL_UTILISATION = 0.52


def xatlas_atlas(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, texels_per_unit: float,
                 max_size: int, padding: int = 4, max_boundary: float = 0.5) -> Atlas:
    """Charts and packs the mesh with xatlas at a uniform texel density.

    Parameters
    ----------
    vertices : (nv, 3) float; faces : (nf, 3) int; normals : (nv, 3) float unit.
    texels_per_unit : texels per world unit (:func:`texels_per_unit`).
    max_size : cap on the texture's width and height; a denser atlas is packed into
        ``max_size`` squared at the density that fits instead.
    padding : gutter in texels between charts (room for the asset stage's dilation).
    max_boundary : chart boundary length limit as a fraction of the bounding-box diagonal (0:
        unlimited). Smaller charts make xatlas much faster (ten times on a 80k-face blob) at the
        cost of more seams.

    Returns
    -------
    Atlas with ``source == "xatlas"``.
    """
    import xatlas

    diagonal = float(np.linalg.norm(np.ptp(vertices, axis=0)))

    def generate(tpu: float, resolution: int):
        atlas = xatlas.Atlas()
        atlas.add_mesh(np.ascontiguousarray(vertices, dtype=np.float32), np.ascontiguousarray(faces, dtype=np.uint32),
                       np.ascontiguousarray(normals, dtype=np.float32))
        charts = xatlas.ChartOptions()
        charts.max_boundary_length = max_boundary * diagonal if max_boundary > 0 else 0.0
        pack = xatlas.PackOptions()
        pack.padding = int(padding)
        pack.bilinear = True
        pack.texels_per_unit = float(tpu)
        pack.resolution = int(resolution)
        atlas.generate(charts, pack)
        return atlas

    tpu = float(texels_per_unit)
    # Each generate call charts the mesh again (seconds on 80k faces): predict the packed side
    # from the surface area and a typical utilisation so that a capped atlas packs once.
    area = 0.5 * np.linalg.norm(np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                                         vertices[faces[:, 2]] - vertices[faces[:, 0]]), axis=1).sum()
    predicted = tpu * math.sqrt(area / TYPICAL_UTILISATION)
    if predicted > max_size:
        tpu *= max_size / predicted
    atlas = generate(tpu, 0)
    for _ in range(4):
        if max(atlas.width, atlas.height) <= max_size:
            break
        # The packed size scales about linearly with the density (gutters do not): shrink and
        # repack. (xatlas' own fit, tpu 0 with a resolution, undershoots by half.)
        tpu *= 0.98 * max_size / max(atlas.width, atlas.height)
        atlas = generate(tpu, 0)
    else:
        atlas = generate(0.0, max_size)
    if atlas.atlas_count != 1:
        raise ValueError(f"xatlas made {atlas.atlas_count} atlases; expected one")
    vmapping, indices, uvs = atlas[0]
    indices = np.asarray(indices, dtype=np.int64)
    if indices.shape != faces.shape or not np.array_equal(np.asarray(vmapping)[indices], faces):
        raise ValueError("xatlas changed the mesh's faces; the atlas cannot be mapped back")
    return Atlas(_round_st(uvs), indices.astype(np.int32), int(atlas.width), int(atlas.height), "xatlas",
                 int(atlas.chart_count))


def uv_problem(uv: np.ndarray, corner_index: np.ndarray) -> str | None:
    """Why existing UVs cannot serve as the atlas, or None (overlaps are found by rasterising).

    Parameters
    ----------
    uv : (k, 2) float; corner_index : (nf, 3) int.
    """
    uv = np.asarray(uv, dtype=np.float64)
    if not np.isfinite(uv).all():
        return "non-finite UVs"
    if uv.min() < 0.0 or uv.max() > 1.0:
        return "UVs outside [0, 1] (tiling textures cannot hold one lumitexel per surface point)"
    corners = uv[corner_index]
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    if (area <= 0).mean() > 0.001:
        return f"{int((area <= 0).sum())} triangles with zero UV area"
    return None


def mesh_uv_atlas(uv: np.ndarray, corner_index: np.ndarray, target_texels: float, max_size: int) -> Atlas:
    """A square atlas on UVs the mesh already has, sized for ``target_texels`` covered texels.

    Parameters
    ----------
    uv : (k, 2) float in [0, 1]; corner_index : (nf, 3) int.
    target_texels : wanted number of texels inside triangles (density * best pixel areas).
    max_size : cap on the side.
    """
    corners = np.asarray(uv, dtype=np.float64)[corner_index]
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    coverage = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
    side = int(min(max(math.ceil(math.sqrt(target_texels / max(coverage, 1e-12))), 1), max_size))
    return Atlas(_round_st(uv), np.asarray(corner_index, dtype=np.int32), side, side, "mesh")


# --------------------------------------------------------------------------- rasterisation
@njit(cache=True)
def _edge(ax, ay, bx, by, px, py):
    """Edge function of p against a -> b, computed from the lexicographically smaller endpoint so
    the two triangles sharing an edge get exactly opposite values (no cracks, no double claims)."""
    if ax < bx or (ax == bx and ay < by):
        return (bx - ax) * (py - ay) - (by - ay) * (px - ax)
    return -((ax - bx) * (py - by) - (ay - by) * (px - bx))


@njit(cache=True)
def _owns(ax, ay, bx, by):
    """Top-left rule: of the two opposite directions of an edge, exactly one owns its texel centres."""
    dy = by - ay
    return dy > 0 or (dy == 0 and bx - ax > 0)


@njit(cache=True)
def _rasterise(corners, width, height, owner, b1, b2):
    """Fill ``owner`` (h, w) with the face under each texel centre; returns the overlap count."""
    overlaps = 0
    for f in range(corners.shape[0]):
        x0, y0 = corners[f, 0, 0], corners[f, 0, 1]
        x1, y1 = corners[f, 1, 0], corners[f, 1, 1]
        x2, y2 = corners[f, 2, 0], corners[f, 2, 1]
        area = _edge(x0, y0, x1, y1, x2, y2)
        if area == 0.0 or not math.isfinite(area):
            continue
        # Orient every triangle the same way (area > 0) so the top-left rule is consistent.
        sign = 1.0 if area > 0 else -1.0
        lo_x = max(int(math.ceil(min(x0, x1, x2) - 0.5)), 0)
        hi_x = min(int(math.floor(max(x0, x1, x2) - 0.5)), width - 1)
        lo_y = max(int(math.ceil(min(y0, y1, y2) - 0.5)), 0)
        hi_y = min(int(math.floor(max(y0, y1, y2) - 0.5)), height - 1)
        if sign > 0:
            own0, own1, own2 = _owns(x1, y1, x2, y2), _owns(x2, y2, x0, y0), _owns(x0, y0, x1, y1)
        else:
            own0, own1, own2 = _owns(x2, y2, x1, y1), _owns(x0, y0, x2, y2), _owns(x1, y1, x0, y0)
        for y in range(lo_y, hi_y + 1):
            py = y + 0.5
            for x in range(lo_x, hi_x + 1):
                px = x + 0.5
                w0 = _edge(x1, y1, x2, y2, px, py) * sign  # weight of corner 0
                w1 = _edge(x2, y2, x0, y0, px, py) * sign  # weight of corner 1
                w2 = _edge(x0, y0, x1, y1, px, py) * sign  # weight of corner 2
                if w0 < 0 or w1 < 0 or w2 < 0:
                    continue
                if (w0 == 0 and not own0) or (w1 == 0 and not own1) or (w2 == 0 and not own2):
                    continue
                if owner[y, x] >= 0:
                    overlaps += 1
                    continue
                total = w0 + w1 + w2
                owner[y, x] = f
                b1[y, x] = w1 / total
                b2[y, x] = w2 / total
    return overlaps


def rasterise_texels(corners: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """The triangle under each texel centre (top-left rule: a centre on a shared edge belongs to
    exactly one of its triangles). The one texel rasteriser of the project.

    Parameters
    ----------
    corners : (nf, 3, 2) float, triangle corners in texel coordinates (x right, y down; the
        centre of texel (col, row) is (col + 0.5, row + 0.5)).
    width, height : texture size in texels.

    Returns
    -------
    owner : (height, width) int32, face index or -1.
    b1, b2 : (height, width) float64, barycentric weights of corners 1 and 2 there.
    overlaps : int, texel centres claimed by more than one triangle (the first keeps them).
    """
    corners = np.ascontiguousarray(corners, dtype=np.float64)
    owner = np.full((height, width), -1, dtype=np.int32)
    b1 = np.zeros((height, width))
    b2 = np.zeros((height, width))
    overlaps = _rasterise(corners, width, height, owner, b1, b2)
    return owner, b1, b2, int(overlaps)


def rasterise(atlas: Atlas) -> TexelMap:
    """The lumitexels of an atlas: every texel whose centre lies on a triangle in UV space.

    Returns
    -------
    TexelMap, texels in row-major order (row 0 = top of the texture image).
    """
    owner, b1, b2, overlaps = rasterise_texels(atlas.corner_texels(), atlas.width, atlas.height)
    rows, cols = np.nonzero(owner >= 0)
    return TexelMap(np.stack([cols, rows], axis=1).astype(np.int32), owner[rows, cols],
                    np.stack([b1[rows, cols], b2[rows, cols]], axis=1), overlaps)


def texel_st(atlas: Atlas, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """USD ``st`` of surface points given by face and barycentrics ``(n, 2)`` (the primvar's value there).

    Returns
    -------
    st : (n, 2) float64.
    """
    corners = atlas.uv[atlas.corner_index[face]]  # (n, 3, 2)
    w1, w2 = bary[:, 0:1], bary[:, 1:2]
    return (1.0 - w1 - w2) * corners[:, 0] + w1 * corners[:, 1] + w2 * corners[:, 2]
