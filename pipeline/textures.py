"""Texture helpers of the asset stage: chart coverage, gutters, index / weight / preview maps.

Texture arrays are ``(h, w)`` or ``(h, w, c)`` with row 0 at the top (see
:func:`pipeline.conventions.texel_to_st`: USD ``st`` (0, 0) is the lower-left of the image).

Three kinds of texels
    *surface* texels (:func:`chart_coverage`: centre inside a UV triangle, or a lumitexel);
    *gutter* texels: off the surface, at most ``gutter`` texels (Euclidean) from it;
    *empty* texels: everything else (index ``EMPTY_INDEX``, weights and preview values 0).

Gutters exist because renderers read textures with filtering: a bilinear lookup near a chart
border mixes the border texel with its neighbour beyond the border, and every mip level
averages blocks of texels. Gutter texels repeat the nearest texel carrying data *in the same
texture* (:func:`fill_nearest`), so those mixes see the chart's own values instead of black.
For the index texture, that is the nearest surface texel's id: a nearest lookup just across a
chart border then still finds the cluster of the chart. For weight texture ``c`` the data are
the texels of cluster ``c`` only: surface texels of other clusters stay exactly zero (so the
weights are never mixed across clusters), and the gutter texels whose index is ``c`` take the
weights of the nearest cluster-``c`` texel.
"""
from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from . import conventions
from .brdf.ggx import F0_GRID, f0_to_ior  # the one F0 <-> ior convention
from .geometry.atlas import rasterise_texels
from .imageio import DETERMINISTIC_METADATA, pin_tiff_dates, write_image

#: Index-texture value of texels on no surface (the largest uint16).
EMPTY_INDEX = 65535
#: Rec. 709 luminance weights (linear RGB -> Y), for achromatic preview quantities.
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


# --------------------------------------------------------------------------- coverage
def chart_coverage(corner_st: np.ndarray, width: int, height: int) -> np.ndarray:
    """Texels whose centre lies inside a UV triangle (the surface the atlas covers).

    Parameters
    ----------
    corner_st : (nf, 3, 2) float, USD ``st`` of every triangle corner.
    width, height : texture size in texels.

    Returns
    -------
    covered : (height, width) bool, row 0 at the top.
    """
    corner_st = np.asarray(corner_st, dtype=np.float64).reshape(-1, 3, 2)
    texel = conventions.st_to_texel(corner_st.reshape(-1, 2), width, height).reshape(-1, 3, 2)
    owner, _, _, _ = rasterise_texels(texel, width, height)  # the lumitexels' own rasteriser
    return owner >= 0


# --------------------------------------------------------------------------- gutters
def fill_nearest(values: np.ndarray, known: np.ndarray, target: np.ndarray,
                 max_distance: float = np.inf) -> np.ndarray:
    """Copy into ``target`` texels the value of the nearest ``known`` texel (a copy of ``values``).

    Parameters
    ----------
    values : (h, w) or (h, w, c), the texture.
    known : (h, w) bool, texels whose values are data.
    target : (h, w) bool, texels to fill (known texels are never changed).
    max_distance : only fill texels within this many texels of a known texel.

    Returns
    -------
    filled : same shape and dtype as ``values``.
    """
    return fill_from(values, nearest_known(known, target, max_distance))


def fill_from(values: np.ndarray, sources: tuple) -> np.ndarray:
    """A copy of ``values (h, w) or (h, w, c)`` with each texel of ``sources`` (from
    :func:`nearest_known`: rows, cols, source rows, source cols) set to its source's value;
    maps that share their known texels and targets share one lookup."""
    rows, cols, source_rows, source_cols = sources
    out = np.array(values, copy=True)
    out[rows, cols] = out[source_rows, source_cols]
    return out


def nearest_known(known: np.ndarray, target: np.ndarray, max_distance: float = np.inf):
    """The nearest ``known`` texel (Euclidean) of every ``target`` texel that is not known.

    Only the texels to fill are looked up, in a KD-tree of the known texels beside an unknown
    one (the nearest known texel of an unknown texel is always such a border texel): a
    distance transform of the whole image did the same for every texel, ~2.4 s per map of
    4000² where the gutter is a few per cent of it.

    Parameters
    ----------
    known, target : (h, w) bool.
    max_distance : targets farther than this (texels) from every known texel are left out.

    Returns
    -------
    rows, cols, source_rows, source_cols : (n,) int64, the targets found and their sources.
    """
    from scipy.spatial import cKDTree

    known = np.asarray(known, dtype=bool)
    rows, cols = np.nonzero(np.asarray(target, dtype=bool) & ~known)
    padded = np.pad(known, 1, constant_values=True)
    border = known & ~(padded[:-2, 1:-1] & padded[2:, 1:-1] & padded[1:-1, :-2] & padded[1:-1, 2:])
    border_rows, border_cols = np.nonzero(border)
    if not len(rows) or not len(border_rows):
        empty = np.zeros(0, np.int64)
        return empty, empty, empty, empty
    distance, nearest = cKDTree(np.stack([border_rows, border_cols], axis=1)).query(
        np.stack([rows, cols], axis=1), distance_upper_bound=max_distance * (1 + 1e-9) + 1e-9)  # the bound is strict
    found = np.isfinite(distance)
    nearest = nearest[found]
    return (rows[found].astype(np.int64), cols[found].astype(np.int64), border_rows[nearest].astype(np.int64),
            border_cols[nearest].astype(np.int64))


def gutter_mask(surface: np.ndarray, gutter: int) -> np.ndarray:
    """Off-surface texels within ``gutter`` texels (Euclidean distance) of the surface.

    Parameters
    ----------
    surface : (h, w) bool.
    gutter : width in texels (0: no gutter).

    Returns
    -------
    (h, w) bool
    """
    surface = np.asarray(surface, dtype=bool)
    if gutter <= 0 or not surface.any():
        return np.zeros_like(surface)
    distance = ndimage.distance_transform_edt(~surface)
    return (distance > 0) & (distance <= gutter)


# --------------------------------------------------------------------------- per-texel layout
def texel_images(texel: np.ndarray, cluster: np.ndarray, weights: np.ndarray, width: int, height: int,
                 surface: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Scatter lumitexels into images and fill surface texels that have no lumitexel.

    A surface texel without a measurement (unseen by the cameras, or the lumitexel stage kept
    too few samples) takes the cluster and weights of the nearest lumitexel: the surface is
    there, so a plausible neighbour is better than a black texel in every renderer.

    Parameters
    ----------
    texel : (L, 2) int, (column, row) of each lumitexel, row 0 at the top.
    cluster : (L,) int, cluster id of each lumitexel.
    weights : (L, B) float, basis weights of each lumitexel.
    surface : (h, w) bool or None, chart coverage (:func:`chart_coverage`); lumitexel texels
        are always surface.

    Returns
    -------
    cluster_image : (h, w) int32, ``EMPTY_INDEX`` off the surface.
    weight_image : (h, w, B) float32, 0 off the surface.
    surface : (h, w) bool, the surface actually used (coverage | lumitexels).
    filled : int, surface texels filled from a neighbour.
    """
    texel = np.asarray(texel, dtype=np.int64)
    cols, rows = texel[:, 0], texel[:, 1]
    if len(texel) and (cols.min() < 0 or rows.min() < 0 or cols.max() >= width or rows.max() >= height):
        raise ValueError(f"lumitexel texels outside the {width}x{height} texture")
    measured = np.zeros((height, width), dtype=bool)
    measured[rows, cols] = True
    cluster_image = np.full((height, width), EMPTY_INDEX, dtype=np.int32)
    cluster_image[rows, cols] = np.asarray(cluster, dtype=np.int32)
    weight_image = np.zeros((height, width, weights.shape[1]), dtype=np.float32)
    weight_image[rows, cols] = np.asarray(weights, dtype=np.float32)
    surface = measured if surface is None else (np.asarray(surface, dtype=bool) | measured)
    missing = surface & ~measured
    if missing.any():
        sources = nearest_known(measured, missing)
        cluster_image, weight_image = fill_from(cluster_image, sources), fill_from(weight_image, sources)
    return cluster_image, weight_image, surface, int(missing.sum())


def index_texture(cluster_image: np.ndarray, surface: np.ndarray, gutter: int, sources: tuple | None = None) -> np.ndarray:
    """The cluster-index texture: surface ids, gutter = id of the nearest surface texel.

    Parameters
    ----------
    cluster_image : (h, w) int, cluster id on surface texels.
    surface : (h, w) bool.
    gutter : gutter width in texels.
    sources : optional :func:`gutter_sources` of ``surface`` and ``gutter`` (the preview maps
        fill the same gutter from the same texels).

    Returns
    -------
    (h, w) uint16, ``EMPTY_INDEX`` on empty texels.
    """
    if cluster_image[surface].size and cluster_image[surface].max() >= EMPTY_INDEX:
        raise ValueError(f"cluster ids must be below {EMPTY_INDEX} (the empty index)")
    index = np.where(surface, cluster_image, EMPTY_INDEX)
    index = fill_from(index, gutter_sources(surface, gutter) if sources is None else sources)
    return index.astype(np.uint16)


def gutter_sources(surface: np.ndarray, gutter: int) -> tuple:
    """:func:`nearest_known` of the :func:`gutter_mask` texels among the ``surface`` texels."""
    return nearest_known(surface, gutter_mask(surface, gutter), gutter)


def weight_textures(index: np.ndarray, weight_image: np.ndarray, surface: np.ndarray, clusters: int, gutter: int):
    """Basis-weight texture of every cluster, one at a time: its texels' weights, zero on every
    other texel.

    Gutter texels whose index (:func:`index_texture`) is the cluster repeat the weights of the
    nearest texel of the cluster, so bilinear lookups and mip levels at the cluster's chart
    borders see its own weights. Gating the gutter by the index makes the weight textures a
    partition: every texel carries the weights of at most one cluster, the one its index names,
    so summing every cluster's filtered texture never counts a gutter texel twice.

    Parameters
    ----------
    index : (h, w) int, the index texture (gutter included); weight_image : (h, w, B) float;
    surface : (h, w) bool; clusters : int.

    Yields
    ------
    (cluster, (h, w, B) float32): **one buffer for every cluster**, cleared and refilled after
    each is handed out: use (write) each texture before asking for the next (a fresh
    0.5 GB array per map at 2048², and boolean masks over every texel, took ~0.7 s per map).
    """
    index = np.asarray(index)
    height, width = index.shape
    bases = np.shape(weight_image)[-1]
    flat_weights = np.asarray(weight_image).reshape(-1, bases)
    on_surface = np.flatnonzero(np.asarray(surface).ravel())
    surface_index = index.ravel()[on_surface]
    by_cluster = np.argsort(surface_index, kind="stable")
    bounds = np.searchsorted(surface_index[by_cluster], np.arange(clusters + 1))
    texture = np.zeros((height, width, bases), np.float32)
    flat_texture = texture.reshape(-1, bases)
    for cluster in range(clusters):
        mine = on_surface[by_cluster[bounds[cluster]:bounds[cluster + 1]]]  # flat, ascending
        flat_texture[mine] = flat_weights[mine]
        known = np.zeros(height * width, bool)
        known[mine] = True
        known = known.reshape(height, width)
        rows, cols, source_rows, source_cols = nearest_known(known, ~surface & (index == cluster), gutter)
        texture[rows, cols] = texture[source_rows, source_cols]
        yield cluster, texture
        flat_texture[mine] = 0.0
        texture[rows, cols] = 0.0


def write_index(path, index: np.ndarray):
    """Write the index texture as a one-channel uint16 image (PNG or TIFF), values unscaled."""
    index = np.asarray(index)
    if index.dtype != np.uint16:
        raise ValueError(f"index texture must be uint16, got {index.dtype}")
    return write_image(path, index, "uint16")


def write_float(path, pixels: np.ndarray, dtype: str = "float"):
    """Write a float texture (EXR: ``float`` or ``half`` channels), linear values as they are."""
    return write_image(path, np.asarray(pixels, dtype=np.float32), dtype)


def make_tiled_copy(source, destination, mipmap: bool = True) -> None:
    """Tiled (and, unless ``mipmap`` is False, mip-mapped) copy for OIIO-based renderers.

    The index texture must be copied with ``mipmap=False``: averaging ids is meaningless.

    Raises
    ------
    RuntimeError with OIIO's message when maketx fails.
    """
    import OpenImageIO as oiio

    config = oiio.ImageSpec()
    config.attribute("maketx:nomipmap", 0 if mipmap else 1)
    # Box-filtered mips: the average of a block, which is what the weight textures are built for.
    config.attribute("maketx:filtername", "box")
    config.attribute("maketx:constant_color_detect", 0)
    # Same pixels, same bytes: no wall-clock date on the top level (libtiff may leave a stale,
    # unreferenced copy of its directory that pinning could not reach), then the dates maketx
    # stamps on the further MIP levels whatever the config says are pinned.
    for name, value in DETERMINISTIC_METADATA.items():
        config.attribute(name, value)
    if not oiio.ImageBufAlgo.make_texture(oiio.MakeTxTexture, str(source), str(destination), config):
        raise RuntimeError(f"{destination}: make_texture failed: {oiio.geterror()}")
    pin_tiff_dates(destination)


# --------------------------------------------------------------------------- preview mapping
def lafortune_to_roughness(exponent: np.ndarray) -> np.ndarray:
    """UsdPreviewSurface / Principled ``roughness`` whose GGX lobe has the Lafortune lobe's width.

    The Lafortune lobe ``cos^n(a)`` is a function of the angle ``a`` between the view and the
    mirror direction of the light; a microfacet lobe is a function of the half-vector angle
    ``h``, and at normal incidence ``a = 2 h`` exactly. The half-maximum of the Lafortune lobe
    is at ``a = acos(2^(-1/n))``, so ``h = a / 2``. GGX ``D(h) / D(0) = alpha^4 /
    (cos^4 h (alpha^2 + tan^2 h)^2)`` is 1/2 where ``alpha^2 = sin^2 h / (sqrt 2 - cos^2 h)``.
    UsdPreviewSurface (and Blender's Principled BSDF) square their roughness: ``alpha =
    roughness^2``. For large n this is ``roughness ~ 0.956 n^(-1/4)`` (a Blinn-Phong exponent
    of ~4n on the half vector, not n/4).

    Parameters
    ----------
    exponent : (...) float, Lafortune exponents n >= 1 (smaller values are treated as 1).

    Returns
    -------
    roughness : (...) float64 in (0, 1].
    """
    n = np.maximum(np.asarray(exponent, dtype=np.float64), 1.0)
    half = 0.5 * np.arccos(np.power(2.0, -1.0 / n))
    alpha_sq = np.sin(half) ** 2 / (math.sqrt(2.0) - np.cos(half) ** 2)
    return np.clip(alpha_sq ** 0.25, 0.0, 1.0)


def lobe_albedo(cz: np.ndarray, exponent: np.ndarray) -> np.ndarray:
    """Directional albedo of Lafortune lobes at normal incidence: ``Cz^n 2 pi / (n + 2)``.

    With the light along the normal, ``ux = uy = 0`` and the lobe is ``(Cz vz)^n`` whatever
    ``Cxy``; integrating it times ``vz`` over the hemisphere gives the formula exactly. This is
    what a microfacet model's ``F0`` reflects at normal incidence.

    Parameters
    ----------
    cz, exponent : (...) float, same shape.

    Returns
    -------
    (...) float64, 0 where ``Cz <= 0``.
    """
    cz = np.asarray(cz, dtype=np.float64)
    n = np.asarray(exponent, dtype=np.float64)
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        log_peak = n * np.log(np.where(cz > 0, cz, 1.0))
        albedo = np.exp(np.minimum(log_peak, 300.0)) * 2.0 * np.pi / (n + 2.0)
    return np.where((cz > 0) & (n > 0), albedo, 0.0)


#: Largest dielectric F0 the preview carries (ior ~ 38), the GGX model's own ceiling.
F0_MAX = float(F0_GRID[-1])


#: Specular fraction of the normal-incidence albedo, ``lobe / (lobe + diffuse)`` (luminance),
#: over which the preview's metallic mask ramps from 0 to 1. Plastics and paints sit well below
#: (fitted clusters: the blob's red plastic 0.40-0.49, its blue matte 0.15, the DiLiGenT ball
#: 0.02); metals, whose diffuse part is a few per cent of their reflectance, above (the blob's
#: gold 0.96-0.97).
METAL_RAMP = (0.85, 0.95)


def metalness(lobe_albedo_y: np.ndarray, diffuse_albedo_y: np.ndarray,
              ramp: tuple[float, float] = METAL_RAMP) -> np.ndarray:
    """Preview ``metallic`` from how much of a texel's reflectance is its lobe.

    Parameters
    ----------
    lobe_albedo_y, diffuse_albedo_y : (...) float, normal-incidence albedos (luminance).
    ramp : specular fractions where the mask leaves 0 and reaches 1.

    Returns
    -------
    (...) float64 in [0, 1].
    """
    lobe = np.asarray(lobe_albedo_y, dtype=np.float64)
    total = lobe + np.asarray(diffuse_albedo_y, dtype=np.float64)
    fraction = np.divide(lobe, total, out=np.zeros_like(total), where=total > 0)
    return np.clip((fraction - ramp[0]) / (ramp[1] - ramp[0]), 0.0, 1.0)


def preview_values(basis_params: np.ndarray, cluster_image: np.ndarray, weight_image: np.ndarray,
                   surface: np.ndarray) -> dict[str, np.ndarray]:
    """UsdPreviewSurface (metallic workflow) inputs per surface texel.

    The texel's BRDF is ``sum_b w_b f_(c,b)``: its diffuse part is exactly
    ``sum_b w_b rho_d(c,b)``, and its lobes' albedo at normal incidence is exactly the weighted
    sum of the basis lobes' albedos (the albedo is linear in the BRDF). The lobe width is the
    albedo-weighted mean exponent (summing exponents would make the width depend on the weight
    scale).

    A dielectric texel (``metallic`` 0) carries its diffuse albedo as the colour, divided by
    ``1 - F0`` (the preview's layering takes that much off the diffuse), and its lobe strength as
    ``ior`` (``F0`` = luminance of the lobe albedo: white highlights). A texel whose
    reflectance is nearly all lobe (:func:`metalness`) is a metal: there the colour is the lobe
    albedo itself, the coloured ``F0`` of the metallic workflow (its small diffuse part is
    dropped); in the ramp between, UsdPreviewSurface blends the two as its spec says.

    Parameters
    ----------
    basis_params : (C, B, 3, P) Lafortune parameters.
    cluster_image : (h, w) int; weight_image : (h, w, B) float; surface : (h, w) bool.

    Returns
    -------
    dict of (h, w, ...) float32 arrays (zero off the surface): ``diffuse`` (h, w, 3), the
    ``diffuseColor`` (base colour), clipped to [0, 1]; ``metallic`` (h, w); ``roughness``
    (h, w); ``f0`` (h, w); ``ior`` (h, w) (1.5 off the surface); ``exponent`` (h, w), the mean
    exponent.
    """
    from .brdf import lafortune

    rho_d, _cxy, cz, n = lafortune.split_params(np.asarray(basis_params, dtype=np.float64))
    albedo = lobe_albedo(cz, n)  # (C, B, K, 3)
    energy = albedo @ LUMINANCE  # (C, B, K)
    basis_colour = albedo.sum(axis=2)  # (C, B, 3), all lobes of a basis BRDF
    height, width = cluster_image.shape
    out = {key: np.zeros((height, width)) for key in ("f0", "exponent", "metallic")}
    out["diffuse"] = np.zeros((height, width, 3))
    rows, cols = np.nonzero(surface)
    c = cluster_image[rows, cols]
    w = weight_image[rows, cols].astype(np.float64)  # (m, B)
    diffuse_albedo = np.pi * np.einsum("mb,mbk->mk", w, rho_d[c])  # (m, 3)
    lobe_energy = w[:, :, None] * energy[c]  # (m, B, K)
    total = lobe_energy.sum(axis=(1, 2))
    mean_n = (lobe_energy * n[c].mean(axis=-1)).sum(axis=(1, 2)) / np.where(total > 0, total, 1.0)
    metallic = metalness(total, diffuse_albedo @ LUMINANCE)
    # UsdPreviewSurface attenuates the diffuse by (1 - F) (Storm's Preview.Lighting; Blender's
    # Principled BSDF by its specular layer's albedo, ~9 % dimmer for the blob's plastic):
    # undo it at normal incidence, where F = F0, so the preview keeps the measured albedo.
    dielectric = diffuse_albedo / (1.0 - np.clip(total, 0.0, F0_MAX))[:, None]
    colour = (1.0 - metallic[:, None]) * dielectric + metallic[:, None] * np.einsum("mb,mbk->mk", w, basis_colour[c])
    out["f0"][rows, cols] = total
    out["exponent"][rows, cols] = np.where(total > 0, mean_n, 1.0)
    out["metallic"][rows, cols] = metallic
    out["diffuse"][rows, cols] = np.clip(colour, 0.0, 1.0)
    out["roughness"] = np.where(surface, lafortune_to_roughness(out["exponent"]), 1.0)
    out["ior"] = np.where(surface, f0_to_ior(out["f0"]), 1.5)
    return {key: value.astype(np.float32) for key, value in out.items()}


#: Texels per call of the preview's GGX fit (:func:`fitted_preview_values`).
PREVIEW_FIT_CHUNK = 1 << 20


def fitted_preview_values(basis_params: np.ndarray, cluster_image: np.ndarray, weight_image: np.ndarray,
                          surface: np.ndarray) -> dict[str, np.ndarray]:
    """UsdPreviewSurface (metallic workflow) inputs fitted to every surface texel's BRDF.

    Each texel's ``sum_b w_b f_(c,b)`` gets the GGX parameters that reproduce it best in the
    least-squares sense of :func:`pipeline.brdf.ggx.fit_blends` (radiance error over lights and
    views, dense around the mirror direction), instead of the closed-form mapping of
    :func:`preview_values`.

    Parameters
    ----------
    basis_params : (C, B, 3, P); cluster_image : (h, w) int; weight_image : (h, w, B) float;
    surface : (h, w) bool.

    Returns
    -------
    dict of (h, w, ...) float32 arrays: ``diffuse`` (h, w, 3) base colour, ``metallic``,
    ``roughness``, ``ior`` and ``residual`` (the fit's relative RMS error), each (h, w); off the
    surface: black, 0, 1, 1.5 and 0.
    """
    from .brdf import ggx

    height, width = cluster_image.shape
    rows, cols = np.nonzero(surface)
    out = {"diffuse": np.zeros((height, width, 3), np.float32), "metallic": np.zeros((height, width), np.float32),
           "roughness": np.ones((height, width), np.float32), "ior": np.full((height, width), 1.5, np.float32),
           "residual": np.zeros((height, width), np.float32)}
    # Texels are fitted independently: in chunks, the gathered weights and the fit's float64
    # scratch stay ~0.1 GB instead of ~1.2 GB at 2048² (the asset stage's peak), same values.
    for start in range(0, len(rows), PREVIEW_FIT_CHUNK):
        r, c = rows[start:start + PREVIEW_FIT_CHUNK], cols[start:start + PREVIEW_FIT_CHUNK]
        fit = ggx.fit_blends(basis_params, cluster_image[r, c], weight_image[r, c])
        for key, values in (("diffuse", fit.base), ("metallic", fit.metallic), ("roughness", fit.roughness),
                            ("ior", fit.ior), ("residual", fit.residual)):
            out[key][r, c] = values
    return out
