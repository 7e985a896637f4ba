"""Lumitexel assembly (seed sections 4 and 4.1): every texel's samples of the BRDF, from every shot.

1. **Atlas.** The mesh gets a UV atlas (xatlas charts with gutters, or the UVs it already has
   when they are valid and do not overlap) whose uniform density gives about one texel per pixel
   of the shot that sees each triangle best (:mod:`pipeline.geometry.atlas`). The atlas is
   authored on the mesh as ``primvars:st`` (faceVarying, indexed; points and topology untouched).
2. **Lumitexels.** One per texel whose centre lies on the surface; its point is exact
   (barycentric in the triangle under the texel centre), because the asset textures are written
   from this map. Texels no shot sees stay in the table with no samples.
3. **Samples.** Shot by shot, every lumitexel is tested (batched Embree rays) for: facing both
   the light and the camera (``u_z, v_z > grazing_cos`` in the shading frame), projecting inside
   the image (and, when the shot has a mask, a bilinear 2x2 all inside it), visible from the camera, a pixel footprint showing that same surface (no
   silhouette or occlusion edge: a per-shot depth buffer), lit (shadow ray; directional lights
   too), a finite and unsaturated pixel footprint. The colour is the bilinear interpolation at the exact projection
   (COLMAP pixels, centres at +0.5) and is turned into the reflected quantity of the manifest's
   radiometry, ``r = pixel / (exposure * intensity / d^2) = f_r(u, v) u_z`` (d = 1 for a
   directional light).

Data (``data/lumitexels/*.npy``, float32 unless noted, memory-mappable; other stages code against
this layout): ``texel`` (L, 2) int32 (column, row; row 0 = top), ``face`` (L,) int32, ``bary``
(L, 2) (Embree: ``p = (1-b1-b2) p0 + b1 p1 + b2 p2``), ``position`` (L, 3), ``normal`` (L, 3)
unit interpolated, ``frame`` (L, 3, 3) rows (t, b, n) of :func:`pipeline.conventions.shading_frames`,
``offsets`` (L+1,) int64 (lumitexel i has samples ``offsets[i]:offsets[i+1]``, sorted by
lumitexel then shot), ``u`` (S, 3) local light direction, ``v`` (S, 3) local view direction,
``r`` (S, 3), ``shot`` (S,) int16 shot index, ``censored`` (S,) uint8: 1 for a sample whose
footprint has a clipped pixel (``Config.keep_saturated``), its ``r`` then a lower bound (the
bilinear colour of the clipped pixels, i.e. the clip level where the footprint is all clipped).
"""
from __future__ import annotations

import logging
import math
import multiprocessing
import os
import shutil
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from numba import njit, prange
from pxr import Sdf, UsdGeom, Vt

from ..jit import prange_only
from .. import conventions, usdio
from ..geometry import atlas as atlases
from ..geometry.mesh import face_normals, interpolate, load_mesh
from ..geometry.raycast import RayCaster
from ..geometry.sampling import depth_buffer, eroded, footprint_on_surface, without_silhouette_pixels
from ..imageio import read_linear, read_mask
from ..configs import NonNegativeFloat, NonNegativeInt, PositiveFloat, PositiveInt, Range, check_config
from ..errors import StageError
from ..progress import progress
from ..runner import execution_field

NAME = "lumitexels"
VERSION = 3  # 2: samples per shot recorded (svbrdf:shotIndices, svbrdf:shotSamples); 3: masks, silhouette margin

log = logging.getLogger("svbrdf")

#: Rejection reasons, in the order a sample is tested (it is counted under the first that fails).
REASONS = ("backfacing", "outside_image", "outside_mask", "not_visible", "silhouette", "shadowed", "nonfinite",
           "saturated")
#: Lookup status codes of :func:`bilinear_lookup`.
OK, OUTSIDE, NONFINITE, SATURATED, MASKED = 0, 1, 2, 3, 4
#: Lumitexels x shots below which :class:`Config` ``workers`` is ignored (sampled in-process):
#: a worker process costs ~1 s to start (imports, Embree scene), ~2 M tests take about as long.
PARALLEL_MIN_WORK = 20_000_000
#: Rows per block of the per-lumitexel numpy expressions (interpolation, shading frames). They
#: are row-wise, so blocks give the same bits as whole arrays, while ~64k-row temporaries stay in
#: cache instead of streaming a dozen 190 MB temporaries through memory (3x faster at 8 M rows).
BLOCK = 65536


class LumitexelsError(StageError):
    """The lumitexels stage cannot run: a bad option (raised when the config is built) or bad data."""


@dataclass(frozen=True)
class Config:
    density: PositiveFloat = 1.0
    """Texels per best-view pixel (area ratio): the atlas is scaled so that the seen triangles'
    area in texels is this times the sum of their largest projected areas in pixels."""

    max_texture_size: PositiveInt = 4096
    """Cap on the texture's width and height (texels); a denser atlas is packed at this size."""

    gutter: NonNegativeInt = 4
    """Padding in texels between xatlas charts, so the asset stage can dilate the textures."""

    chart_max_boundary: NonNegativeFloat = 0.5
    """xatlas chart boundary length limit, as a fraction of the mesh's bounding-box diagonal (0:
    unlimited). Smaller charts are much faster to parametrise at the cost of more seams."""

    reuse_uvs: bool = True
    """Keep UVs the mesh already has (an upstream ``primvars:st`` or the mesh file's) when they
    are finite, inside [0, 1] and do not overlap; otherwise build an xatlas atlas."""

    grazing_cos: Annotated[float, Range(ge=0, lt=1)] = 0.05
    """Grazing cut-off: a sample needs ``u_z`` and ``v_z`` (cosines to the shading normal) above
    this. Near-grazing pixels mix surface and background and their foreshortening is extreme."""

    edge_tolerance: NonNegativeFloat = 0.01
    """Silhouette / occlusion-edge cut: the 2x2 bilinear footprint must show the sample's own
    surface (a per-shot depth buffer within this relative depth difference); else background or
    an occluder is mixed into the colour. 0 disables the test."""

    silhouette_margin: NonNegativeInt = 0
    """Pixels beside the mesh's silhouette (within this many, in the per-shot depth buffer) count
    as not showing the surface for the ``edge_tolerance`` test: covered at their centre but not
    over their whole area, their colour mixes in the background. Needs ``edge_tolerance > 0``.
    Off by default: why, measured, in docs/stages.md ("Which pixels a sample may read")."""

    depth_visibility: bool = False
    """Trust the depth buffer for visibility where the footprint matches the sample's depth, and
    cast visibility rays only where it does not (to tell hidden from silhouette). About halves the
    ray count; an occluder closer than ``edge_tolerance`` in depth would go unseen. Needs
    ``edge_tolerance > 0``."""

    footprint: Literal[2, 3] = 2
    """Saturation neighbourhood of a lookup: 2 (the bilinear 2x2) or 3 (3x3 around the pixel)."""

    keep_saturated: bool = True
    """Keep samples whose footprint has a clipped pixel as censored observations (``censored``
    flag; their ``r`` is the bilinear colour of the clipped footprint, a lower bound of the true
    value, equal to the clip level where all four pixels are clipped). The fit then penalises
    only under-prediction of them (:mod:`pipeline.brdf.fitting`). False: reject them."""

    use_masks: bool = True
    """Respect the shots' object masks (manifest ``shots[i].mask``): a sample whose bilinear 2x2
    has a pixel outside its shot's mask is rejected (``outside_mask``). False ignores them."""

    mask_erosion: NonNegativeInt = 1
    """Pixels a mask is eroded by before use: a mask's edge pixels are partly background (a
    segmentation marks a pixel as object when its centre is), and their colour mixes it in."""

    min_samples: NonNegativeInt = 6
    """Lumitexels with fewer samples are counted in the figures (they stay in the table)."""

    chunk: int = execution_field(262_144)
    """Lumitexels per batch of ray queries (bounds memory; docs/stages.md says why this size).
    Any value gives the same table, so it is not part of the stage's digest."""

    workers: int = execution_field(min(os.cpu_count() or 1, 8))
    """Processes sampling shots in parallel (one Embree scene each: embreex casts on one core
    and holds the GIL, so threads do not help). 1 samples in-process; so does any job smaller
    than :data:`PARALLEL_MIN_WORK` lumitexel-shot tests, where starting processes costs more than
    it saves. The table is identical for any worker count, so it is not part of the stage's
    digest (a folder moved to a machine with another core count stays up to date)."""

    def __post_init__(self):
        check_config(self, LumitexelsError, NAME)


# --------------------------------------------------------------------------- image lookups
@njit(parallel=prange_only(), cache=True)
def _bilinear(image, clipped, mask, pixels, footprint, out, status):
    height, width = clipped.shape
    masked = mask.shape[0] > 0
    for i in prange(pixels.shape[0]):
        # Lattice of pixel centres: pixel (col i, row j) has its centre at (i + 0.5, j + 0.5).
        x = pixels[i, 0] - 0.5
        y = pixels[i, 1] - 0.5
        if not (x >= 0.0 and y >= 0.0 and x <= width - 1 and y <= height - 1):  # also NaN
            status[i] = OUTSIDE
            continue
        x0 = min(int(math.floor(x)), width - 2)
        y0 = min(int(math.floor(y)), height - 2)
        fx = x - x0
        fy = y - y0
        # Every pixel the colour is interpolated from must be object: one background pixel in
        # the 2x2 mixes its colour in (the mask is what a silhouette test cannot know).
        if masked and not (mask[y0, x0] and mask[y0, x0 + 1] and mask[y0 + 1, x0] and mask[y0 + 1, x0 + 1]):
            status[i] = MASKED
            continue
        finite = True
        for dy in range(2):
            for dx in range(2):
                for c in range(3):
                    if not math.isfinite(image[y0 + dy, x0 + dx, c]):
                        finite = False
        if not finite:
            status[i] = NONFINITE
            continue
        saturated = False
        if footprint == 3:
            cx, cy = int(math.floor(pixels[i, 0])), int(math.floor(pixels[i, 1]))
            for yy in range(max(cy - 1, 0), min(cy + 2, height)):
                for xx in range(max(cx - 1, 0), min(cx + 2, width)):
                    saturated = saturated or clipped[yy, xx]
        else:
            saturated = (clipped[y0, x0] or clipped[y0, x0 + 1] or clipped[y0 + 1, x0]
                         or clipped[y0 + 1, x0 + 1])
        # A saturated footprint still gets its colour: every pixel is at most its true value,
        # so the bilinear colour is a lower bound of the true one (censored samples).
        status[i] = SATURATED if saturated else OK
        for c in range(3):
            top = (1.0 - fx) * image[y0, x0, c] + fx * image[y0, x0 + 1, c]
            bottom = (1.0 - fx) * image[y0 + 1, x0, c] + fx * image[y0 + 1, x0 + 1, c]
            out[i, c] = (1.0 - fy) * top + fy * bottom


def bilinear_lookup(image: np.ndarray, clipped: np.ndarray, pixels: np.ndarray, footprint: int = 2,
                    mask: np.ndarray | None = None):
    """Bilinear colour at exact pixel coordinates, with the footprint's validity.

    Parameters
    ----------
    image : (h, w, 3) float32, linear (from :func:`pipeline.imageio.read_linear`); h, w >= 2.
    clipped : (h, w) bool, saturated pixels.
    pixels : (n, 2) float, ``(u, v)`` in the COLMAP convention (pixel centres at +0.5; at a
        centre the lookup returns that pixel's value exactly).
    footprint : 2 (the bilinear 2x2 must be unsaturated) or 3 (the 3x3 around the pixel).
    mask : (h, w) bool object mask (:func:`pipeline.imageio.read_mask`), or None: with a mask,
        a lookup whose 2x2 has a pixel outside it is MASKED.

    Returns
    -------
    values : (n, 3) float64, valid where ``status == OK``; a lower bound of the true colour
        where ``SATURATED`` (clipped pixels read at most their true value).
    status : (n,) int8: OK, OUTSIDE (the 2x2 leaves the image, or NaN), MASKED (a pixel of the
        2x2 outside ``mask``), NONFINITE (a NaN or inf in the 2x2), SATURATED.
    """
    if footprint not in (2, 3):
        raise ValueError(f"footprint must be 2 or 3, got {footprint}")
    pixels = np.ascontiguousarray(pixels, dtype=np.float64)
    values = np.zeros((len(pixels), 3))
    status = np.zeros(len(pixels), dtype=np.int8)
    clipped = np.ascontiguousarray(clipped, dtype=np.bool_)
    if mask is None:
        mask = np.zeros((0, 0), np.bool_)
    elif np.shape(mask) != clipped.shape:
        raise ValueError(f"mask is {np.shape(mask)} but the image is {clipped.shape}")
    _bilinear(np.ascontiguousarray(image, dtype=np.float32), clipped, np.ascontiguousarray(mask, dtype=np.bool_),
              pixels, int(footprint), values, status)
    return values, status


# --------------------------------------------------------------------------- samples of one shot
@dataclass
class Surface:
    """The lumitexels' surface points, as the sampling needs them.

    Attributes
    ----------
    position : (L, 3) float64, world coordinates.
    normal : (L, 3) float64, unit interpolated (shading) normals.
    geometric : (L, 3) float64, unit face normals (ray origins are offset along these).
    frame : (L, 3, 3) float32, :func:`pipeline.conventions.shading_frames` of ``normal``, as
        stored: u and v are expressed in exactly the frames the table holds.
    """

    position: np.ndarray
    normal: np.ndarray
    geometric: np.ndarray
    frame: np.ndarray | None = None

    def __post_init__(self):
        if self.frame is None:
            self.frame = np.empty((len(self.normal), 3, 3), dtype=np.float32)
            for start in range(0, len(self.normal), BLOCK):  # elementwise: blocks give the same bits
                block = np.asarray(self.normal[start:start + BLOCK], dtype=np.float64)
                self.frame[start:start + BLOCK] = conventions.shading_frames(block)

    def __len__(self) -> int:
        return len(self.position)


@njit(parallel=prange_only(), cache=True)
def _view_facing(position, frame, eye, view):
    """Local view directions ``view (n, 3)`` (frame rows times the unit vector to the eye)."""
    for i in prange(position.shape[0]):
        dx, dy, dz = eye[0] - position[i, 0], eye[1] - position[i, 1], eye[2] - position[i, 2]
        norm = math.sqrt(dx * dx + dy * dy + dz * dz)
        dx, dy, dz = dx / norm, dy / norm, dz / norm
        for k in range(3):
            view[i, k] = frame[i, k, 0] * dx + frame[i, k, 1] * dy + frame[i, k, 2] * dz


@njit(parallel=prange_only(), cache=True)
def _to_local_indexed(frame, index, vectors, out):
    """``out[j] = frame[index[j]] @ vectors[j]``: world vectors into the frames of a subset."""
    for j in prange(index.shape[0]):
        f = frame[index[j]]
        for k in range(3):
            out[j, k] = f[k, 0] * vectors[j, 0] + f[k, 1] * vectors[j, 1] + f[k, 2] * vectors[j, 2]


@dataclass
class ShotSamples:
    """Accepted samples of one shot and the rejection counts.

    Attributes
    ----------
    lumitexel : (m,) int64, ascending.
    u, v : (m, 3) float32, local light and view directions.
    r : (m, 3) float32, ``pixel / (exposure * intensity * falloff)``.
    rejected : dict reason -> int, for :data:`REASONS`.
    censored : (m,) uint8, 1 for a kept saturated sample (``r`` is then a lower bound).
    """

    lumitexel: np.ndarray
    u: np.ndarray
    v: np.ndarray
    r: np.ndarray
    rejected: dict
    censored: np.ndarray | None = None

    def __post_init__(self):
        if self.censored is None:
            self.censored = np.zeros(len(self.lumitexel), np.uint8)


def reflected(pixel: np.ndarray, exposure: float, intensity: np.ndarray, falloff: np.ndarray) -> np.ndarray:
    """The manifest's radiometry inverted: ``r = pixel / (exposure * intensity * falloff) = f_r u_z``.

    Parameters
    ----------
    pixel : (n, 3) linear pixel values.
    exposure : the shot's exposure.
    intensity : (3,) radiant intensity (point light) or irradiance (directional light).
    falloff : (n,) ``1 / d^2`` (point light) or 1 (directional), from
        :func:`pipeline.conventions.incident_light`.

    Returns
    -------
    r : (n, 3) float64.
    """
    scale = exposure * np.asarray(intensity, dtype=np.float64)[None, :] * np.asarray(falloff)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.asarray(pixel, dtype=np.float64) / scale


def sample_shot(surface: Surface, shot, image: np.ndarray, clipped: np.ndarray, caster: RayCaster,
                grazing_cos: float = 0.05, footprint: int = 2, chunk: int = 1_000_000,
                zbuf: np.ndarray | None = None, edge_tolerance: float = 0.01,
                depth_visibility: bool = False, keep_saturated: bool = False,
                mask: np.ndarray | None = None) -> ShotSamples:
    """The samples one shot gives every lumitexel (seed section 4).

    Parameters
    ----------
    surface : the lumitexels' points and normals.
    shot : ``pipeline.manifest.Shot`` (camera, light, exposure).
    image, clipped : from :func:`pipeline.imageio.read_linear`.
    caster : ray caster of the mesh.
    grazing_cos, footprint, chunk, edge_tolerance, depth_visibility, keep_saturated : see
        :class:`Config` (here ``keep_saturated`` defaults to False: saturated samples rejected).
    zbuf : (h, w) optional depth buffer of the shot (:func:`pipeline.geometry.sampling.depth_buffer`);
        without it the silhouette test is skipped.
    mask : (h, w) bool, the shot's object mask, or None (every pixel may be object).

    Returns
    -------
    ShotSamples
    """
    camera, light = shot.camera, shot.light
    eye = camera.centre
    K = camera.K
    rejected = dict.fromkeys(REASONS, 0)
    kept = []
    for start in range(0, len(surface), chunk):
        stop = min(start + chunk, len(surface))
        points = surface.position[start:stop]
        # Cheapest test first, on everything: facing the camera.
        view = np.empty((stop - start, 3))
        _view_facing(points, surface.frame[start:stop], np.asarray(eye, dtype=np.float64), view)
        index = np.flatnonzero(view[:, 2] > grazing_cos)
        if light.kind == "point":
            to_light, falloff, distance = conventions.incident_light(points[index], light_position=light.position)
        else:
            to_light, falloff, distance = conventions.incident_light(points[index], light_direction=light.direction)
        incoming = np.empty((len(index), 3))
        _to_local_indexed(surface.frame[start:stop], index, to_light, incoming)
        keep = incoming[:, 2] > grazing_cos
        rejected["backfacing"] += (stop - start) - int(keep.sum())
        # From here on every array is aligned with ``index`` (positions within the chunk).
        index, to_light, falloff, distance, incoming = (a[keep] for a in (index, to_light, falloff, distance, incoming))

        pixels, depth = conventions.project(points[index], K, camera.world_to_camera, camera.distortion)
        pixels[depth <= 0] = np.nan
        values, status = bilinear_lookup(image, clipped, pixels, footprint, mask)
        rejected["outside_mask"] += int((status == MASKED).sum())
        keep = (status != OUTSIDE) & (status != MASKED)
        rejected["outside_image"] += int((status == OUTSIDE).sum())
        if not keep.all():  # usually all inside (object-centric shots): skip nine no-op copies
            index, to_light, falloff, distance, incoming, values, status, pixels, depth = (
                a[keep] for a in (index, to_light, falloff, distance, incoming, values, status, pixels, depth))

        geometric = surface.geometric[start:stop]
        if zbuf is not None and edge_tolerance > 0:
            on_surface = footprint_on_surface(zbuf, pixels, depth, edge_tolerance)
            if depth_visibility:
                # Rays only where the depth buffer is in doubt (to tell hidden from silhouette).
                visible = on_surface.copy()
                doubt = np.flatnonzero(~on_surface)
                visible[doubt] = caster.visible_from(points[index[doubt]], eye, geometric[index[doubt]])
            else:
                visible = caster.visible_from(points[index], eye, geometric[index])
            rejected["not_visible"] += int((~visible).sum())
            rejected["silhouette"] += int((visible & ~on_surface).sum())
            keep = visible & on_surface
        else:
            keep = caster.visible_from(points[index], eye, geometric[index])
            rejected["not_visible"] += int((~keep).sum())
        index, to_light, falloff, distance, incoming, values, status = (
            a[keep] for a in (index, to_light, falloff, distance, incoming, values, status))

        keep = caster.lit_by(points[index], to_light, distance, geometric[index])
        rejected["shadowed"] += int((~keep).sum())
        index, falloff, incoming, values, status = (a[keep] for a in (index, falloff, incoming, values, status))

        rejected["nonfinite"] += int((status == NONFINITE).sum())
        if keep_saturated:  # kept as censored samples (the colour a lower bound)
            keep = (status == OK) | (status == SATURATED)
        else:
            rejected["saturated"] += int((status == SATURATED).sum())
            keep = status == OK
        index, falloff, incoming, values, status = (a[keep] for a in (index, falloff, incoming, values, status))
        r = reflected(values, shot.exposure, light.intensity, falloff)
        keep = np.isfinite(r).all(axis=1)  # e.g. a zero-intensity channel
        rejected["nonfinite"] += int((~keep).sum())
        index, incoming, r, status = index[keep], incoming[keep], r[keep], status[keep]
        kept.append((start + index, incoming.astype(np.float32), view[index].astype(np.float32),
                     r.astype(np.float32), (status == SATURATED).astype(np.uint8)))
    lumitexel, u, v, r, censored = (np.concatenate(parts) for parts in zip(*kept)) if kept else (
        np.zeros(0, np.int64), np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32),
        np.zeros(0, np.uint8))
    return ShotSamples(lumitexel.astype(np.int64), u, v, r, rejected, censored)


# --------------------------------------------------------------------------- the atlas of the stage
def existing_uvs(ctx, faces: np.ndarray):
    """UVs the object already has: an upstream ``primvars:st``, else the mesh file's per-vertex UVs.

    Returns
    -------
    (uv (k, 2), corner_index (nf, 3)) or None.
    """
    st = usdio.read_st(ctx.stage)
    if st is not None:
        return st
    capture = ctx.stage.GetPrimAtPath(usdio.pipeline_path(ctx.name, "capture"))
    attr = capture.GetAttribute("svbrdf:meshFile") if capture else None
    if not attr or not attr.Get():
        return None
    path = Path(attr.Get().path)
    if not path.is_file():
        return None
    original = load_mesh(path)
    # Only when the stage's mesh is still the file's (a mesh-prep stage may have remeshed it).
    if original.uvs is None or not np.array_equal(original.faces, faces):
        return None
    return original.uvs, original.faces


def choose_atlas(ctx, config: Config, mesh, best_area: np.ndarray):
    """The atlas and its lumitexels: reused UVs when valid and non-overlapping, else xatlas.

    Returns
    -------
    atlas : :class:`pipeline.geometry.atlas.Atlas`
    texels : :class:`pipeline.geometry.atlas.TexelMap`
    tpu : float, the wanted texels per world unit.
    """
    tpu = atlases.texels_per_unit(mesh.vertices, mesh.faces, best_area, config.density)
    if config.reuse_uvs:
        found = existing_uvs(ctx, mesh.faces)
        if found is not None:
            uv, corners = found
            problem = atlases.uv_problem(uv, corners)
            if problem is None:
                atlas = atlases.mesh_uv_atlas(uv, corners, config.density * best_area.sum(), config.max_texture_size)
                texels = atlases.rasterise(atlas)
                if texels.overlaps == 0:
                    return atlas, texels, tpu
                problem = f"{texels.overlaps} texels covered twice (overlapping UVs)"
            log.info("lumitexels: the mesh's UVs are not usable (%s); building an xatlas atlas", problem)
    atlas = atlases.xatlas_atlas(mesh.vertices, mesh.faces, mesh.normals, tpu, config.max_texture_size,
                                 config.gutter, config.chart_max_boundary)
    return atlas, atlases.rasterise(atlas), tpu


def author_st(stage, name: str, atlas) -> None:
    """``primvars:st`` (texCoord2f[], faceVarying, indexed) on the mesh, in the edit target layer."""
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(usdio.mesh_path(name)))
    primvar = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                       UsdGeom.Tokens.faceVarying)
    primvar.Set(Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(atlas.uv, dtype=np.float32)))
    primvar.SetIndices(Vt.IntArray.FromNumpy(np.ascontiguousarray(atlas.corner_index, dtype=np.int32).ravel()))


# --------------------------------------------------------------------------- writing the table
def _save(folder: Path, name: str, array: np.ndarray) -> Path:
    path = folder / f"{name}.npy"
    np.save(path, np.ascontiguousarray(array))
    return path


#: Samples per output block of :func:`assemble_samples` (~80 MB of buffers).
SAMPLE_BLOCK = 2_000_000


class _RowReader:
    """Row ranges of a 2-D ``.npy`` file read with plain file reads.

    Not a memory map on purpose: mapped pages of the ~2 GB of per-shot samples would stay
    resident in the process (and count against its memory) until the map is closed.
    """

    def __init__(self, path: Path):
        self._file = open(path, "rb")
        version = np.lib.format.read_magic(self._file)
        header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, fortran, self.dtype = header(self._file)
        if fortran or len(shape) != 2:
            raise ValueError(f"{path}: expected a C-ordered 2-D array, got shape {shape}")
        self.columns = shape[1]
        self._data = self._file.tell()

    def read(self, lo: int, hi: int) -> np.ndarray:
        """Rows ``lo:hi`` as an array ``(hi - lo, columns)``."""
        self._file.seek(self._data + lo * self.columns * self.dtype.itemsize)
        rows = np.empty((hi - lo, self.columns), dtype=self.dtype)
        if self._file.readinto(memoryview(rows).cast("B")) != rows.nbytes:  # the GIL released while it reads
            raise EOFError(f"{self._file.name}: rows {lo}:{hi} beyond the end of the file")
        return rows

    def close(self) -> None:
        self._file.close()


@njit(cache=True)
def _claim_rows(lumitexel, offsets, filled):
    """Rows ``(m,)`` int64 ``offsets[i] + filled[i]`` for ``i = lumitexel[j]``, then ``filled[i] += 1``.

    ``lumitexel`` (m,) int (unique), ``offsets`` (n+1,) int64 and ``filled`` (n,) int64 are
    relative to the block being filled.
    """
    rows = np.empty(lumitexel.shape[0], dtype=np.int64)
    for j in range(lumitexel.shape[0]):
        i = lumitexel[j]
        rows[j] = offsets[i] + filled[i]
        filled[i] += 1
    return rows


@njit(cache=True, nogil=True)
def _scatter_rows(rows, values, out):
    """``out[rows[j]] = values[j]``: ``rows`` (m,) int64, ``values`` (m, c), ``out`` (k, c).

    One pass; numpy's fancy-index assignment of the same rows costs several times more on the
    ~50 M samples of a 2k capture.
    """
    for j in range(rows.shape[0]):
        for c in range(values.shape[1]):
            out[rows[j], c] = values[j, c]


def assemble_samples(folder: Path, spill: Path, count: int, shot_files: list, shot_ids: list) -> tuple[dict, np.ndarray]:
    """Merge per-shot sample files into the sorted table, in blocks of lumitexels.

    Each shot's lumitexel indices are unique and ascending and shots come in order, so scattering
    shot by shot at ``offsets[i] + filled[i]`` sorts by lumitexel then shot without an argsort.
    Only one block of each output (:data:`SAMPLE_BLOCK` rows) and the shots' lumitexel indices
    are resident; the samples are read and the outputs written sequentially.

    Parameters
    ----------
    folder : where ``offsets``, ``u``, ``v``, ``r``, ``shot`` ``.npy`` go.
    spill : the per-shot files' folder (removed at the end).
    count : L, the number of lumitexels.
    shot_files : per shot, dict ``lumitexel`` (m,) int64, ``u``, ``v``, ``r`` (m, 3) float32,
        ``censored`` (m, 1) uint8 -> Path.
    shot_ids : per shot, the index stored in ``shot``.

    Returns
    -------
    files : dict name -> Path of ``offsets``, ``u``, ``v``, ``r``, ``shot``, ``censored``.
    counts : (L,) int64 samples per lumitexel.
    """
    counts = np.zeros(count, dtype=np.int64)
    lumitexels = [np.load(files["lumitexel"]) for files in shot_files]  # (m_s,) ascending, unique
    for lumitexel in lumitexels:
        counts[lumitexel] += 1
    offsets = np.zeros(count + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    total = int(offsets[-1])
    paths = {"offsets": _save(folder, "offsets", offsets)}
    columns = {"u": 3, "v": 3, "r": 3, "shot": 1, "censored": 1}
    dtypes = {"u": np.float32, "v": np.float32, "r": np.float32, "shot": np.int16, "censored": np.uint8}
    outputs = {}
    for name in columns:
        paths[name] = folder / f"{name}.npy"
        outputs[name] = open(paths[name], "wb")
        shape = (total, 3) if columns[name] == 3 else (total,)
        np.lib.format.write_array_header_1_0(outputs[name], {
            "descr": np.lib.format.dtype_to_descr(np.dtype(dtypes[name])), "fortran_order": False, "shape": shape})
    readers = [{name: _RowReader(files[name]) for name in ("u", "v", "r", "censored")} for files in shot_files]
    cursor = np.zeros(len(shot_files), dtype=np.int64)
    # one column per task, in threads (the reads, scatters and writes release the GIL): each
    # file is still written block after block, so the table is the same bytes
    pool = ThreadPoolExecutor(max_workers=max(1, min(len(columns), os.cpu_count() or 1)))
    try:
        # Block by block of lumitexels (~SAMPLE_BLOCK samples): every shot contributes one
        # contiguous run of its (sorted) rows, scattered into in-cache buffers that are then
        # appended to the files. Sequential reads and writes, memory bounded by the block.
        start = 0
        while start < count:
            stop = int(np.searchsorted(offsets, offsets[start] + SAMPLE_BLOCK, side="right")) - 1
            stop = min(max(stop, start + 1), count)
            base, rows = int(offsets[start]), int(offsets[stop] - offsets[start])
            local = offsets[start:stop + 1] - base
            filled = np.zeros(stop - start, dtype=np.int64)
            claims = []  # (shot, its rows lo:hi, their rows in the block)
            for s in range(len(shot_files)):
                lo = int(cursor[s])
                hi = lo + int(np.searchsorted(lumitexels[s][lo:], stop))
                cursor[s] = hi
                if hi > lo:
                    claims.append((s, lo, hi, _claim_rows(lumitexels[s][lo:hi] - start, local, filled)))

            def fill(name, rows=rows, claims=claims):
                block = np.empty((rows, columns[name]), dtype=dtypes[name])
                for s, lo, hi, rows_of in claims:
                    if name == "shot":
                        block[rows_of] = shot_ids[s]
                    else:
                        _scatter_rows(rows_of, readers[s][name].read(lo, hi), block)
                outputs[name].write(block.data)

            list(pool.map(fill, columns))  # every column of this block written before the next
            start = stop
    finally:
        pool.shutdown()
        for name in columns:
            outputs[name].close()
        for reader in readers:
            for r in reader.values():
                r.close()
    shutil.rmtree(spill, ignore_errors=True)
    return paths, counts


def figures_of(counts: np.ndarray, rejected: dict, min_samples: int) -> dict:
    """Key figures of the lumitexel table."""
    figures = {"lumitexels": int(len(counts)), "samples": int(counts.sum()),
               "samples_per_lumitexel_mean": float(counts.mean()) if len(counts) else 0.0,
               "samples_per_lumitexel_min": int(counts.min()) if len(counts) else 0,
               "samples_per_lumitexel_max": int(counts.max()) if len(counts) else 0,
               "texels_without_samples": int((counts == 0).sum()),
               "texels_below_min_samples": int((counts < min_samples).sum())}
    seen = counts[counts > 0]
    figures["samples_per_seen_lumitexel_mean"] = float(seen.mean()) if len(seen) else 0.0
    figures.update({f"rejected_{reason}": int(rejected[reason]) for reason in REASONS})
    # Saturated samples kept as censored observations (Config.keep_saturated); 0 when rejected.
    figures["censored_saturated"] = int(rejected.get("censored_saturated", 0))
    return figures


# --------------------------------------------------------------------------- sampling every shot
def surface_points(mesh, face: np.ndarray, bary: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The lumitexels' points and unit interpolated normals, in blocks of :data:`BLOCK` rows.

    Parameters
    ----------
    mesh : ``vertices (nv, 3)``, ``normals (nv, 3)``, ``faces (nf, 3)``.
    face : (L,) int; bary : (L, 2) float, Embree barycentrics.

    Returns
    -------
    position, normal : (L, 3) float64.
    """
    position = np.empty((len(face), 3))
    normal = np.empty((len(face), 3))
    for start in range(0, len(face), BLOCK):
        rows = slice(start, start + BLOCK)
        position[rows] = interpolate(mesh.vertices, mesh.faces, face[rows], bary[rows])
        block = interpolate(mesh.normals, mesh.faces, face[rows], bary[rows])
        normal[rows] = block / np.linalg.norm(block, axis=1, keepdims=True)
    return position, normal


@dataclass
class ShotJob:
    """What sampling a shot needs besides the shot itself (the same for every shot).

    Attributes
    ----------
    surface : the lumitexels' points (memory-mapped in worker processes).
    vertices : (nv, 3) float64; faces : (nf, 3) int, the mesh (for the depth buffers).
    caster : ray caster of the mesh (one per process: Embree scenes do not cross processes).
    settings : :func:`pipeline.usdio.capture_settings` (``color_space``, ``saturation``).
    config : the stage's :class:`Config`.
    spill : folder the per-shot sample files go to.
    """

    surface: Surface
    vertices: np.ndarray
    faces: np.ndarray
    caster: RayCaster
    settings: dict
    config: Config
    spill: Path


def sample_and_spill(job: ShotJob, shot) -> tuple[dict, dict]:
    """Samples of one shot (decode, depth buffer, :func:`sample_shot`) written to ``job.spill``.

    Returns
    -------
    rejected : dict reason -> int.
    files : dict ``lumitexel``, ``u``, ``v``, ``r`` -> Path of the shot's ``.npy`` (rows ascending
        by lumitexel), so a worker hands back a few paths instead of ~100 MB of samples.
    """
    config = job.config
    image, clipped = read_linear(shot.image, job.settings["color_space"], job.settings["saturation"])
    mask = None
    if config.use_masks and shot.mask is not None:
        mask = eroded(read_mask(shot.mask), config.mask_erosion)
    zbuf = None
    if config.edge_tolerance > 0:
        zbuf = without_silhouette_pixels(depth_buffer(job.vertices, job.faces, shot.camera), config.silhouette_margin)
    samples = sample_shot(job.surface, shot, image, clipped, job.caster, config.grazing_cos, config.footprint,
                          config.chunk, zbuf, config.edge_tolerance, config.depth_visibility,
                          config.keep_saturated, mask)
    del image, clipped, zbuf, mask
    files = {name: _save(job.spill, f"{shot.name}_{name}", getattr(samples, name))
             for name in ("lumitexel", "u", "v", "r")}
    files["censored"] = _save(job.spill, f"{shot.name}_censored", samples.censored.reshape(-1, 1))  # 2-D: _RowReader
    return samples.rejected, files


#: The worker process's job, set once by :func:`_worker_init` (tasks then only carry a shot).
_WORKER_JOB: ShotJob | None = None


def _worker_init(inputs: dict, vertices: np.ndarray, faces: np.ndarray, settings: dict, config: Config,
                 spill: Path, threads: int) -> None:
    """Worker set-up: memory-map the shared surface arrays, build this process's Embree scene."""
    global _WORKER_JOB
    import numba

    # The workers already fill the cores; numba's own threads on top would only contend.
    numba.set_num_threads(max(1, threads))
    arrays = {name: np.asarray(np.load(path, mmap_mode="r")) for name, path in inputs.items()}
    # Sampling reads position, geometric and frame; the frame's n row stands in for the normal.
    surface = Surface(arrays["position"], arrays["frame"][:, 2], arrays["geometric"], arrays["frame"])
    _WORKER_JOB = ShotJob(surface, vertices, faces, RayCaster(vertices, faces), settings, config, spill)


def _worker_sample(shot) -> tuple[dict, dict]:
    return sample_and_spill(_WORKER_JOB, shot)


def worker_count(config: Config, lumitexels: int, shots: int) -> int:
    """Processes to sample with: ``config.workers`` capped by the shots, 1 for small jobs."""
    if lumitexels * shots < PARALLEL_MIN_WORK:
        return 1
    return max(1, min(int(config.workers), shots))


def sample_all_shots(job: ShotJob, shots: list, workers: int = 1) -> list[tuple[dict, dict]]:
    """:func:`sample_and_spill` of every shot, in shot order whatever the worker count.

    With ``workers > 1`` a ``spawn`` pool samples shots in parallel. The surface arrays are
    written once to ``job.spill`` and memory-mapped by every worker (shared page cache, no
    per-task copies); a task carries one shot and returns its rejection counts and file paths.
    ``spawn``, not ``fork``: a parent that has run a numba ``prange`` has started GNU OpenMP
    threads, and a forked child using OpenMP then aborts. As with any spawn pool, a script that
    runs the stage must guard its top level with ``if __name__ == "__main__":``.

    Returns
    -------
    list, per shot in the order given: (rejected, files) of :func:`sample_and_spill`.
    """
    if workers <= 1:
        results = []
        with progress(len(shots), "lumitexels: shots") as bar:
            for shot in shots:
                results.append(sample_and_spill(job, shot))
                bar.update()
        return results
    surface = job.surface
    inputs = {name: _save(job.spill, f"_input_{name}", array) for name, array in
              (("position", surface.position), ("geometric", surface.geometric), ("frame", surface.frame))}
    threads = max(1, (os.cpu_count() or 1) // workers)
    results = []
    # An executor, not multiprocessing.Pool: a worker that dies (e.g. a script without the
    # ``if __name__ == "__main__"`` guard spawn needs) raises BrokenProcessPool instead of
    # being respawned forever.
    with progress(len(shots), "lumitexels: shots") as bar, ProcessPoolExecutor(
            workers, multiprocessing.get_context("spawn"), _worker_init,
            (inputs, job.vertices, job.faces, job.settings, job.config, job.spill, threads)) as pool:
        # map yields in submission order (the table's sort relies on the shot order), one shot
        # per task so the two workers stay balanced.
        for result in pool.map(_worker_sample, shots):
            results.append(result)
            bar.update()
    for path in inputs.values():
        path.unlink()
    return results


# --------------------------------------------------------------------------- the stage
def shots_without_samples(stage, name: str) -> list[dict]:
    """The shots that gave no lumitexel a sample, as the stage recorded them.

    A shot with no sample is one whose camera sees none of the object, or whose light reaches
    none of what it sees (a pose or light error, or the wrong object): the stage warns about
    each, the fit stage lists them in ``report.json``.

    Returns
    -------
    list of ``{"shot": index, "image": file}``, the image relative to the manifest's folder
    when inside it (the working image: the merged HDR of a bracketed shot); empty for a layer
    written before the counts were recorded.
    """
    prim = stage.GetPrimAtPath(usdio.pipeline_path(name, NAME))
    indices, counts = (prim.GetAttribute(key) if prim else None for key in ("svbrdf:shotIndices", "svbrdf:shotSamples"))
    if not indices or not counts:
        return []
    empty = {int(i) for i, n in zip(indices.Get(), counts.Get()) if n == 0}
    if not empty:
        return []
    manifest = stage.GetPrimAtPath(usdio.pipeline_path(name, "capture")).GetAttribute("svbrdf:manifest").Get()
    folder = Path(manifest.path).parent if manifest else None

    def label(shot) -> str:
        image = Path(shot.image if shot.image is not None else shot.brackets[0].image)
        inside = folder is not None and image.is_relative_to(folder)
        return (image.relative_to(folder) if inside else image).as_posix()

    return [{"shot": shot.index, "image": label(shot)} for shot in usdio.read_shots(stage) if shot.index in empty]


def run(ctx, config: Config) -> dict:
    stage = ctx.stage  # the config's own values were checked when it was built (Config.__post_init__)
    mesh = usdio.read_mesh(stage)
    shots = usdio.read_shots(stage)
    settings = usdio.capture_settings(stage)
    caster = RayCaster(mesh.vertices, mesh.faces)

    best_area, _ = atlases.best_projected_areas(mesh.vertices, mesh.faces, [s.camera for s in shots], caster)
    atlas, texels, tpu = choose_atlas(ctx, config, mesh, best_area)
    author_st(stage, ctx.name, atlas)
    log.info("lumitexels: %dx%d atlas (%s), %d lumitexels", atlas.width, atlas.height, atlas.source, len(texels.face))

    position, normal = surface_points(mesh, texels.face, texels.bary)
    surface = Surface(position, normal, face_normals(mesh.vertices, mesh.faces)[texels.face])

    folder = ctx.output_dir()
    files = {"texel": _save(folder, "texel", texels.texel.astype(np.int32)),
             "face": _save(folder, "face", texels.face.astype(np.int32)),
             "bary": _save(folder, "bary", texels.bary.astype(np.float32)),
             "position": _save(folder, "position", position.astype(np.float32)),
             "normal": _save(folder, "normal", normal.astype(np.float32)),
             "frame": _save(folder, "frame", surface.frame)}

    spill = folder / ".samples"
    spill.mkdir()
    rejected = dict.fromkeys(REASONS, 0)
    job = ShotJob(surface, mesh.vertices, mesh.faces, caster, settings, config, spill)
    workers = worker_count(config, len(surface), len(shots))
    log.info("lumitexels: sampling %d shots with %d process(es)", len(shots), workers)
    shot_files = []
    for shot_rejected, shot_paths in sample_all_shots(job, shots, workers):
        for reason, n in shot_rejected.items():
            rejected[reason] += n
        shot_files.append(shot_paths)
    del job, surface, position, normal  # ~0.7 GB at 8 M lumitexels, not needed by the merge
    per_shot = [int(np.load(paths["lumitexel"], mmap_mode="r").shape[0]) for paths in shot_files]
    sample_paths, counts = assemble_samples(folder, spill, len(texels.face), shot_files, [s.index for s in shots])
    files.update(sample_paths)
    rejected["censored_saturated"] = int(np.load(sample_paths["censored"], mmap_mode="r").sum(dtype=np.int64))

    prim = ctx.pipeline_prim()
    usdio.set_data_paths(prim, {name: ctx.asset_path(path) for name, path in files.items()})
    prim.CreateAttribute("svbrdf:textureWidth", Sdf.ValueTypeNames.Int).Set(int(atlas.width))
    prim.CreateAttribute("svbrdf:textureHeight", Sdf.ValueTypeNames.Int).Set(int(atlas.height))
    prim.CreateAttribute("svbrdf:shotIndices", Sdf.ValueTypeNames.IntArray).Set(Vt.IntArray([s.index for s in shots]))
    prim.CreateAttribute("svbrdf:shotSamples", Sdf.ValueTypeNames.Int64Array).Set(Vt.Int64Array(per_shot))
    empty = shots_without_samples(stage, ctx.name)
    for item in empty:
        log.warning("lumitexels: shot %d (%s) gives no sample: its camera sees none of the object, "
                    "or its light reaches none of what the camera sees", item["shot"], item["image"])
    figures = figures_of(counts, rejected, config.min_samples)
    figures.update({"shots": len(shots), "shots_without_samples": len(empty), "texture_width": int(atlas.width), "texture_height": int(atlas.height),
                    "uv_source": atlas.source, "charts": int(atlas.charts), "uv_overlaps": int(texels.overlaps),
                    "texels_per_unit": float(tpu),
                    "atlas_coverage": float(len(texels.face) / (atlas.width * atlas.height))})
    usdio.set_figures(prim, figures)
    return figures
