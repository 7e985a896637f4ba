"""Synthetic lumitexels from known Lafortune BRDFs (for tests and the benchmark).

A ``width x height`` texel atlas is tiled into patches (a Voronoi partition of random sites),
each patch one material; inside a material albedo and exponent vary smoothly (low-frequency
sines over the texture). Every lumitexel gets a number of samples with random directions: the
light ``u`` uniform on the hemisphere (cosine > 0.05), the view ``v`` either uniform too or,
for a ``highlight_fraction`` of the samples, scattered around the mirror direction of u (a real
capture with a light near the camera sees highlights on a good part of the surface). The
reflected quantity is ``r = f_r(u, v) u_z (1 + noise xi)``, xi ~ N(0, 1).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from ..jit import prange_only
from . import lafortune as lf


def _mirror_lobe(rho, c, n):
    """(3, 4) params of a one-lobe material with a mirror lobe (Cxy = -Cz = -c)."""
    rho = np.asarray(rho, dtype=np.float64)
    c = np.broadcast_to(np.asarray(c, dtype=np.float64), (3,))
    return np.stack([rho, -c, c, np.full(3, float(n))], axis=1)


#: Material library, names -> (3, 4) params. The first three follow /work/shared blob's truth.
MATERIAL_LIBRARY = {
    "red plastic": _mirror_lobe([0.145, 0.026, 0.019], 0.995, 41.0),
    "gold": _mirror_lobe([0.0096, 0.0064, 0.0032], [1.03, 1.026, 1.017], 86.0),
    "blue matte": _mirror_lobe([0.031, 0.057, 0.157], 0.555, 5.5),
    "green satin": _mirror_lobe([0.03, 0.12, 0.04], 0.8, 12.0),
    "white gloss": _mirror_lobe([0.2, 0.2, 0.19], 1.01, 200.0),
}


def default_materials(count: int) -> np.ndarray:
    """The first ``count`` (<= 5) library materials, (count, 3, 4) float64."""
    names = list(MATERIAL_LIBRARY)[:count]
    if len(names) < count:
        raise ValueError(f"library has {len(MATERIAL_LIBRARY)} materials")
    return np.stack([MATERIAL_LIBRARY[n] for n in names])


@dataclass
class SyntheticLumitexels:
    """Lumitexel arrays (the upstream layout) plus the truth."""

    offsets: np.ndarray
    """(L+1,) int64 sample ranges."""
    u: np.ndarray
    """(S, 3) float32 light directions."""
    v: np.ndarray
    """(S, 3) float32 view directions."""
    r: np.ndarray
    """(S, 3) float32 reflected quantity f_r u_z with noise."""
    texel: np.ndarray
    """(L, 2) int32 (column, row)."""
    material: np.ndarray
    """(L,) int32 true material id."""
    params: np.ndarray
    """(L, 3, P) float32 true per-lumitexel BRDF (material with its smooth variation)."""
    material_params: np.ndarray
    """(M, 3, P) float64 material BRDFs before variation."""


@njit(parallel=prange_only(), cache=True, fastmath=False)
def _render(params, offsets, u, v, out):
    """out[s] = f_r u_z of the lumitexel owning s, for per-lumitexel params (L, 3, P) f8."""
    for lum in prange(offsets.shape[0] - 1):
        p = params[lum]
        for s in range(offsets[lum], offsets[lum + 1]):
            dxy, dz = lf.direction_terms(u, v, s)
            for c in range(3):
                out[s, c] = lf.brdf_value(p, c, dxy, dz) * u[s, 2]


def render_lumitexels(params, offsets, u, v) -> np.ndarray:
    """Noise-free ``f_r u_z`` of per-lumitexel BRDFs ``params`` (L, 3, P); (S, 3) float32."""
    out = np.empty((u.shape[0], 3), dtype=np.float32)
    _render(np.ascontiguousarray(params, dtype=np.float64), offsets, np.ascontiguousarray(u),
            np.ascontiguousarray(v), out)
    return out


def _hemisphere(rng, n, min_cos=0.05):
    """Uniform directions on the hemisphere with z >= min_cos, (n, 3) float64."""
    z = rng.uniform(min_cos, 1.0, n)
    phi = rng.uniform(0.0, 2 * np.pi, n)
    s = np.sqrt(1.0 - z * z)
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=1)


def _around(rng, axis, spread, min_cos=0.05):
    """Directions scattered around ``axis`` (n, 3): Gaussian perturbation of width ``spread``."""
    d = axis + rng.normal(0.0, spread, axis.shape)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:, 2] = np.maximum(d[:, 2], min_cos)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def make_lumitexels(materials=3, width: int = 64, height: int = 64, samples=(6, 10),
                    noise: float = 0.01, variation: float = 0.1, patches_per_material: int = 3,
                    highlight_fraction: float = 0.3, empty_fraction: float = 0.0,
                    seed: int = 0, chunk: int = 1 << 20) -> SyntheticLumitexels:
    """Generate lumitexels of several materials laid out in texel-space patches.

    Parameters
    ----------
    materials : int (that many library materials) or (M, 3, P) array of BRDFs
    width, height : atlas size; L = width * height lumitexels
    samples : int or (min, max) samples per lumitexel (uniform integer)
    noise : relative Gaussian noise on r
    variation : relative amplitude of the smooth albedo / exponent variation
    highlight_fraction : fraction of samples with v near the mirror direction of u
    empty_fraction : fraction of lumitexels with no samples at all
    seed : RNG seed (same seed -> same data)

    Returns
    -------
    SyntheticLumitexels
    """
    rng = np.random.default_rng(seed)
    mats = default_materials(materials) if np.isscalar(materials) else np.asarray(materials, np.float64)
    m = mats.shape[0]
    n_lum = width * height
    col, row = np.meshgrid(np.arange(width), np.arange(height))
    texel = np.stack([col.ravel(), row.ravel()], axis=1).astype(np.int32)

    # material patches: nearest of m * patches_per_material random sites (each material owns
    # patches_per_material of them, so every material is present)
    sites = rng.uniform(0, 1, (m * patches_per_material, 2)) * [width, height]
    site_mat = np.repeat(np.arange(m), patches_per_material)
    material = np.empty(n_lum, dtype=np.int32)
    for a in range(0, n_lum, chunk):  # chunks keep the (chunk, sites) distance matrix small
        d = ((texel[a:a + chunk, None, :] - sites[None]) ** 2).sum(-1)
        material[a:a + chunk] = site_mat[np.argmin(d, axis=1)]

    # smooth variation: albedo scaled by (1 + variation * field), exponent by (1 + variation * field2)
    x, y = texel[:, 0] / max(width, 1), texel[:, 1] / max(height, 1)
    field = np.sin(2 * np.pi * (1.3 * x + 0.4 * y) + 0.5) * np.cos(2 * np.pi * 0.8 * y)
    field2 = np.cos(2 * np.pi * (0.5 * x - 1.1 * y) + 1.0)
    params = mats[material].astype(np.float32)  # (L, 3, P)
    params[:, :, 0] *= (1.0 + variation * field)[:, None].astype(np.float32)
    params[:, :, 3::3] *= (1.0 + variation * field2)[:, None, None].astype(np.float32)

    if np.isscalar(samples):
        counts = np.full(n_lum, int(samples), dtype=np.int64)
    else:
        counts = rng.integers(samples[0], samples[1] + 1, n_lum).astype(np.int64)
    if empty_fraction > 0:
        counts[rng.random(n_lum) < empty_fraction] = 0
    offsets = np.zeros(n_lum + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    n_s = int(offsets[-1])

    u = np.empty((n_s, 3), dtype=np.float32)
    v = np.empty((n_s, 3), dtype=np.float32)
    for a in range(0, n_s, chunk):
        b = min(a + chunk, n_s)
        uu = _hemisphere(rng, b - a)
        vv = _hemisphere(rng, b - a)
        hl = rng.random(b - a) < highlight_fraction
        mirror = uu[hl] * [-1.0, -1.0, 1.0]
        vv[hl] = _around(rng, mirror, 0.12)
        u[a:b], v[a:b] = uu, vv
    r = render_lumitexels(params, offsets, u, v)
    for a in range(0, n_s, chunk):
        r[a:a + chunk] *= (1.0 + noise * rng.standard_normal((min(chunk, n_s - a), 3))).astype(np.float32)
    return SyntheticLumitexels(offsets=offsets, u=u, v=v, r=r, texel=texel, material=material,
                               params=params, material_params=mats)
