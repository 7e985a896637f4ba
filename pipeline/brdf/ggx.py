"""Metallic-roughness GGX, the model downstream renderers carry, and its fit to Lafortune BRDFs.

Model (glTF 2.0 core BRDF, Appendix B; OpenPBR Surface's base + specular layers with
``specular_weight`` 1 and white ``specular_color``; Blender's Principled BSDF up to its
multiple-scattering GGX), per colour channel c::

    f_c = (1 - m) [ (1 - F_d) base_c / pi + F_d D V ] + m F_m,c D V

    alpha = roughness^2,  D = alpha^2 / (pi ((n.h)^2 (alpha^2 - 1) + 1)^2)
    V = 0.5 / (n.l sqrt((n.v)^2 (1 - alpha^2) + alpha^2) + n.v sqrt((n.l)^2 (1 - alpha^2) + alpha^2))
    S = (1 - v.h)^5,  F_d = f0 + (1 - f0) S,  F_m,c = base_c + (1 - base_c) S

with ``m`` the metalness and ``f0`` the dielectric reflectance at normal incidence (``ior =
(1 + sqrt f0) / (1 - sqrt f0)``). ``D V`` already holds the ``1 / (4 n.l n.v)`` of the microfacet
BRDF (V is the height-correlated Smith visibility). Light ``u`` and view ``v`` are in the local
shading frame (z = normal), as for :mod:`pipeline.brdf.lafortune`.

For fixed (roughness, metalness, f0) the model is affine in the base colour, channel by channel:
``f_c = base_c a + b`` (:func:`affine_terms`). That makes the fit of :func:`fit_blends` exact in
the colour and leaves three scalars, which it searches on one fixed grid (coarse, then the fine
grid's neighbours of the coarse optimum) for every texel at once. The terms are bilinear in
metalness and ``f0`` over three functions of the roughness (:func:`lobe_terms`), so a texel's
BRDF is projected on 3 functions per roughness, and each grid point's error is a few products
of those projections (issue 19: 2.6x faster than projecting on every grid point's own terms,
the same grid points chosen on 1 M texels of the 2048² object and the same maps).

Why a grid and not nlopt per texel: the residual is multi-modal in the roughness for a blend of
lobes of different widths (a sharp and a broad basis: two local optima), a per-texel local
optimiser would need a Python loop over ~10^5 texels, and the grid is deterministic, batched
(one numba kernel) and exact at every grid point.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from ..jit import prange_only
from . import lafortune

#: Roughness grid (UsdPreviewSurface / glTF / Principled ``roughness``, alpha = r^2),
#: log-spaced: a Lafortune exponent of 10000 maps to ~0.1, of 1 to ~1.
ROUGHNESS_GRID = np.geomspace(0.02, 1.0, 49)
#: Metalness grid.
METALNESS_GRID = np.linspace(0.0, 1.0, 11)
#: Dielectric normal-incidence reflectance grid (ior 1 to ~18.9; 0.04 is ior 1.5).
F0_GRID = np.array([0.0, 0.005, 0.01, 0.015, 0.02, 0.03, 0.04, 0.05, 0.065, 0.08, 0.1, 0.13, 0.16,
                    0.2, 0.25, 0.32, 0.4, 0.5, 0.65, 0.9])
#: Coarse pass: every n-th value of each grid (roughness, metalness, f0).
COARSE_STEP = (4, 2, 3)
#: Largest base colour (the metallic workflow's reflectance at normal incidence is <= 1).
BASE_MAX = 1.0
#: Directions of the least-squares fit: incident strata, rings and azimuths around the mirror.
QUADRATURE = (8, 28, 12)
#: Largest incident angle of the fit (degrees). Measured on the blob's held-out shots (fallback
#: rendered as GGX): 90 -> 1.75, 60 -> 1.45, 40 -> 1.56; a GGX lobe rises towards grazing
#: angles where a Lafortune lobe stays flat, so fitting grazing lights costs the front-lit ones.
MAX_INCIDENT = 60.0


# --------------------------------------------------------------------------- the model
def direction_terms(u, v):
    """Cosines the model needs: ``n.l, n.v, n.h, v.h``, each ``(n,)``.

    Parameters
    ----------
    u, v : (n, 3) float, unit light / view directions in the shading frame.
    """
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    half = u + v
    half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-12)
    return u[:, 2], v[:, 2], half[:, 2], np.clip((v * half).sum(axis=1), 0.0, 1.0)


def lobe_terms(roughness, nl, nv, nh, vh):
    """The three functions the model is built from, for a given roughness: ``p = (1 - S) / pi``
    (the diffuse), ``q = (1 - S) D V`` and ``s = S D V`` (the specular lobe, without and with
    Schlick's ``S``). Everything else is a bilinear form in metalness and ``f0``::

        a = (1 - m)(1 - f0) p + m q,    b = (1 - m) f0 q + s

    (from ``1 - F_d = (1 - f0)(1 - S)``), which :func:`fit_blends` uses to project a BRDF on three
    functions per roughness instead of on every grid point.

    Parameters
    ----------
    roughness : float array; nl, nv, nh, vh : the :func:`direction_terms`, of any shape that
        broadcasts against the roughness's (``(R, 1)`` against ``(D,)`` for a grid).

    Returns
    -------
    p, q, s : broadcast shape, float64; 0 where the light or the view is below the horizon.
    """
    above = (nl > 0) & (nv > 0)
    nl = np.maximum(nl, 1e-9)
    nv = np.maximum(nv, 1e-9)
    alpha2 = np.asarray(roughness, dtype=np.float64) ** 4
    d = alpha2 / (math.pi * (nh ** 2 * (alpha2 - 1.0) + 1.0) ** 2)
    vis = 0.5 / (nl * np.sqrt(nv ** 2 * (1.0 - alpha2) + alpha2) + nv * np.sqrt(nl ** 2 * (1.0 - alpha2) + alpha2))
    dv = d * vis
    schlick = (1.0 - vh) ** 5
    zero = np.zeros(())
    return (np.where(above, (1.0 - schlick) / math.pi, zero), np.where(above, (1.0 - schlick) * dv, zero),
            np.where(above, schlick * dv, zero))


def affine_terms(roughness, metallic, f0, nl, nv, nh, vh):
    """``a, b`` with ``f_c = base_c a + b`` in every channel (numpy broadcasting throughout).

    Parameters
    ----------
    roughness, metallic, f0 : float arrays; nl, nv, nh, vh : the :func:`direction_terms`, of
        any shape that broadcasts against the parameters' (``(G, 1)`` against ``(D,)`` for a
        grid, ``(n,)`` against ``(n,)`` pointwise).

    Returns
    -------
    a, b : broadcast shape, float64; 0 where the light or the view is below the horizon.
    """
    p, q, s = lobe_terms(roughness, nl, nv, nh, vh)
    m = np.asarray(metallic, dtype=np.float64)
    f0 = np.asarray(f0, dtype=np.float64)
    return (1.0 - m) * (1.0 - f0) * p + m * q, (1.0 - m) * f0 * q + s


def evaluate(base, metallic, f0, roughness, u, v) -> np.ndarray:
    """BRDF values of per-point GGX parameters.

    Parameters
    ----------
    base : (n, 3) float base colour; metallic, f0, roughness : (n,) float.
    u, v : (n, 3) float, unit light / view directions in the shading frame.

    Returns
    -------
    f : (n, 3) float64
    """
    a, b = affine_terms(roughness, metallic, f0, *direction_terms(u, v))
    return np.asarray(base, dtype=np.float64) * a[:, None] + b[:, None]


def f0_to_ior(f0: np.ndarray) -> np.ndarray:
    """Dielectric IOR whose normal-incidence Fresnel ``((ior - 1) / (ior + 1))^2`` is ``f0``."""
    root = np.sqrt(np.clip(np.asarray(f0, dtype=np.float64), 0.0, F0_GRID[-1]))
    return (1.0 + root) / (1.0 - root)


def ior_to_f0(ior: np.ndarray) -> np.ndarray:
    """Inverse of :func:`f0_to_ior`."""
    ior = np.asarray(ior, dtype=np.float64)
    return ((ior - 1.0) / (ior + 1.0)) ** 2


# --------------------------------------------------------------------------- the fit
def quadrature(incident: int = QUADRATURE[0], rings: int = QUADRATURE[1], azimuths: int = QUADRATURE[2]):
    """Direction pairs and weights of the fit: ``sum w (f - g)^2`` ~ the squared error of the
    *radiance* ``f cos theta_i`` integrated over lights (times ``cos theta_i``) and over views
    (times ``cos theta_o``, the share of an image a surface orientation covers), i.e. the
    error a photograph sees, up to the distribution of lights and views.

    Lights: ``incident`` strata of equal ``cos theta_i`` measure (centres of equal ``sin^2``
    intervals; the BRDF is isotropic, so azimuth 0). Views: a polar grid around the light's
    mirror direction, with rings at ``pi (j / rings)^2``: dense where lobes peak (the first ring
    is ~0.2 degrees wide, a Lafortune lobe of N = 10^4 is 1.3 degrees at half maximum), coarse
    far from it; views below the horizon are dropped.

    Returns
    -------
    u, v : (D, 3) float64 unit directions; weight : (D,) float64.
    """
    sin2 = (np.arange(incident) + 0.5) / incident * math.sin(math.radians(MAX_INCIDENT)) ** 2
    theta_i = np.arcsin(np.sqrt(sin2))
    edges = math.pi * (np.arange(rings + 1) / rings) ** 2
    ring_solid_angle = 2.0 * math.pi * (np.cos(edges[:-1]) - np.cos(edges[1:])) / azimuths
    rho = 0.5 * (edges[:-1] + edges[1:])
    phi = 2.0 * math.pi * (np.arange(azimuths) + 0.5) / azimuths
    rho_g, phi_g = np.meshgrid(rho, phi, indexing="ij")
    cell = np.broadcast_to(ring_solid_angle[:, None], rho_g.shape)
    local = np.stack([np.sin(rho_g) * np.cos(phi_g), np.sin(rho_g) * np.sin(phi_g), np.cos(rho_g)], -1).reshape(-1, 3)
    us, vs, ws = [], [], []
    for t in theta_i:
        light = np.array([math.sin(t), 0.0, math.cos(t)])
        mirror = np.array([-math.sin(t), 0.0, math.cos(t)])
        # frame with z = mirror: x in the plane of incidence, y = the plane's normal
        x_axis = np.array([math.cos(t), 0.0, math.sin(t)])
        views = local @ np.stack([x_axis, [0.0, 1.0, 0.0], mirror])
        keep = views[:, 2] > 1e-6
        us.append(np.broadcast_to(light, (int(keep.sum()), 3)))
        vs.append(views[keep])
        ws.append(cell.ravel()[keep] * views[keep, 2] * math.cos(t) / incident)
    return np.concatenate(us), np.concatenate(vs), np.concatenate(ws)


@dataclass
class FallbackFit:
    """GGX parameters fitted to texel BRDFs.

    Attributes
    ----------
    base : (n, 3) float32 base colour in [0, 1]; metallic, f0, roughness : (n,) float32.
    residual : (n,) float32, relative RMS of the fit, ``sqrt(sum w (f - g)^2 / sum w f^2)``
        over the :func:`quadrature` (0 where the texel's BRDF is 0).
    """

    base: np.ndarray
    metallic: np.ndarray
    f0: np.ndarray
    roughness: np.ndarray
    residual: np.ndarray

    @property
    def ior(self) -> np.ndarray:
        return f0_to_ior(self.f0).astype(np.float32)


def _grid():
    """The fine grid as flat arrays (roughness, metalness, f0), index ``(ir * M + im) * F + jf``."""
    r, m, f = np.meshgrid(ROUGHNESS_GRID, METALNESS_GRID, F0_GRID, indexing="ij")
    return r.ravel(), m.ravel(), f.ravel()


def _bilinear_factors():
    """``alpha = (1 - m)(1 - f0)``, ``beta = (1 - m) f0`` and ``m`` of every (metalness, f0) pair,
    each ``(M F,)`` float64, index ``im * F + jf`` (:func:`lobe_terms`)."""
    m, f = np.meshgrid(METALNESS_GRID, F0_GRID, indexing="ij")
    m, f = m.ravel(), f.ravel()
    return (1.0 - m) * (1.0 - f), (1.0 - m) * f, m


def basis_projections(basis_params: np.ndarray):
    """Inner products (over the :func:`quadrature`) of every basis BRDF with the three
    :func:`lobe_terms` of every roughness, and of the model's terms among themselves.

    Parameters
    ----------
    basis_params : (C, B, 3, P) Lafortune parameters.

    Returns
    -------
    proj : (C, 3, B, R, 3) float64, ``sum_d w_d f_(c,b,ch)(d) t_(r,j)(d)`` for t = p, q, s;
    gram : (C, 3, B, B) float64, ``sum_d w_d f_b f_b'`` per channel;
    aa, ab, bb : (G,) float64, ``sum_d w_d a_g a_g`` etc. of every fine grid point (:func:`_grid` order).
    """
    u, v, quadrature_weight = quadrature()
    clusters, bases = basis_params.shape[:2]
    params = np.asarray(basis_params, dtype=np.float64)
    values = np.stack([[lafortune.evaluate(params[c, b], u, v) for b in range(bases)]
                       for c in range(clusters)])  # (C, B, D, 3)
    values = np.moveaxis(values, 3, 2) * np.sqrt(quadrature_weight)  # (C, B, 3, D), weighted
    terms = np.stack(np.broadcast_arrays(*lobe_terms(ROUGHNESS_GRID[:, None], *direction_terms(u, v))), axis=1)  # (R, 3, D)
    terms = terms * np.sqrt(quadrature_weight)
    proj = np.ascontiguousarray(np.einsum("kbcd,rtd->kcbrt", values, terms))
    gram = np.einsum("kbcd,kecd->kcbe", values, values)
    tt = np.einsum("rtd,rsd->rts", terms, terms)  # (R, 3, 3) Gram of p, q, s per roughness
    pp, pq, ps, qq, qs, ss = (tt[:, i, j, None] for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)))
    alpha, beta, m = _bilinear_factors()
    aa = alpha ** 2 * pp + 2.0 * alpha * m * pq + m ** 2 * qq
    ab = alpha * beta * pq + alpha * ps + m * beta * qq + m * qs
    bb = beta ** 2 * qq + 2.0 * beta * qs + ss
    return proj, gram, aa.ravel(), ab.ravel(), bb.ravel()


def fit_blends(basis_params: np.ndarray, cluster: np.ndarray, weights: np.ndarray) -> FallbackFit:
    """Fit GGX to every texel's blend ``f = sum_b w_b f_(c,b)`` (weighted least squares).

    Parameters
    ----------
    basis_params : (C, B, 3, P) Lafortune parameters.
    cluster : (n,) int cluster per texel; weights : (n, B) float basis weights.

    Returns
    -------
    FallbackFit of n texels.
    """
    cluster = np.ascontiguousarray(cluster, dtype=np.int64)
    weights = np.ascontiguousarray(weights, dtype=np.float64)
    n = len(cluster)
    clusters, bases = basis_params.shape[:2]
    out_g = np.zeros(n, dtype=np.int64)
    base = np.zeros((n, 3))
    sse = np.zeros(n)
    total = np.zeros(n)
    if n and clusters:
        proj, gram, aa, ab, bb = basis_projections(basis_params)
        shape = (len(ROUGHNESS_GRID), len(METALNESS_GRID), len(F0_GRID))
        # the coarse grid as (roughness row, (metalness, f0) pair) tables: its inner loop runs
        # over contiguous pairs and vectorises (the fine pass reads a few points per texel)
        rows = np.arange(0, shape[0], COARSE_STEP[0])
        pair = _coarse_points((1,) + shape[1:], (1,) + COARSE_STEP[1:])  # (im * F + jf) of the coarse pairs
        flat = rows[:, None] * (shape[1] * shape[2]) + pair
        factors = _bilinear_factors()
        _fit_kernel(proj, gram, aa, ab, bb, *factors, rows, pair, aa[flat], ab[flat], bb[flat],
                    *(x[pair] for x in factors), cluster, weights, np.array(shape), np.array(COARSE_STEP),
                    out_g, base, sse, total)
    r, m, f = _grid()
    residual = np.sqrt(np.divide(np.maximum(sse, 0.0), total, out=np.zeros(n), where=total > 0))
    return FallbackFit(base.astype(np.float32), m[out_g].astype(np.float32), f[out_g].astype(np.float32),
                       r[out_g].astype(np.float32), residual.astype(np.float32))


@njit(cache=True, inline="always")
def _grid_error(y, yy, aa, ab, bb, alpha, beta, metal, g, pairs, base_out):
    """Weighted SSE of fine grid point ``g`` for one texel whose projections on the roughness
    terms are ``y (3, R, 3)`` and whose squared norms are ``yy (3,)``; its best base colour
    into ``base_out``. ``pairs`` = M F (the grid's (metalness, f0) pairs per roughness)."""
    ir = g // pairs
    mf = g - ir * pairs
    total = 0.0
    for ch in range(3):
        ya = alpha[mf] * y[ch, ir, 0] + metal[mf] * y[ch, ir, 1]
        yb = beta[mf] * y[ch, ir, 1] + y[ch, ir, 2]
        a = ya - ab[g]
        colour = a / aa[g] if aa[g] > 0 else 0.0
        colour = min(max(colour, 0.0), BASE_MAX)
        base_out[ch] = colour
        total += yy[ch] - 2.0 * yb + bb[g] - 2.0 * colour * a + colour * colour * aa[g]
    return total


def _coarse_points(shape, step) -> np.ndarray:
    """Flat indices ``(G_coarse,)`` of the coarse grid, in the order (roughness, metalness, f0)."""
    i, j, k = np.meshgrid(np.arange(0, shape[0], step[0]), np.arange(0, shape[1], step[1]),
                          np.arange(0, shape[2], step[2]), indexing="ij")
    return ((i * shape[1] + j) * shape[2] + k).ravel().astype(np.int64)


#: Texels per task of :func:`_fit_kernel` (its scratch arrays are allocated once per task).
FIT_BLOCK = 256


@njit(parallel=prange_only(), cache=True)
def _fit_kernel(proj, gram, aa, ab, bb, alpha, beta, metal, rows, pair, c_aa, c_ab, c_bb, c_alpha, c_beta, c_metal,
                cluster, weights, shape, step, out_g, base, sse, total):
    """Coarse grid, then the fine grid's neighbours of the coarse optimum, per texel. The coarse
    grid is ``rows (Rc,)`` of roughness by ``pair (Pc,)`` (metalness, f0) pairs, with its
    ``c_aa, c_ab, c_bb (Rc, Pc)`` and ``c_alpha, c_beta, c_metal (Pc,)``."""
    n = cluster.shape[0]
    for block in prange((n + FIT_BLOCK - 1) // FIT_BLOCK):
        y = np.empty((3, proj.shape[3], 3))
        have = np.zeros(proj.shape[3], np.bool_)
        colour = np.empty(3)
        errors = np.empty(pair.shape[0])
        for t in range(block * FIT_BLOCK, min(n, (block + 1) * FIT_BLOCK)):
            _fit_one(proj, gram, aa, ab, bb, alpha, beta, metal, rows, pair, c_aa, c_ab, c_bb, c_alpha, c_beta,
                     c_metal, cluster[t], weights[t], shape, step, y, have, colour, errors, t, out_g, base, sse, total)


@njit(cache=True, inline="always")
def _project_row(proj, c, w, ir, y, have):
    """``y[:, ir, :]``: texel weights ``w (B,)`` times roughness row ``ir`` of cluster ``c``'s
    projections (summed over the bases in order: the same bits as all rows at once); once per row."""
    if have[ir]:
        return
    for ch in range(3):
        for term in range(3):
            acc = 0.0
            for k in range(w.shape[0]):
                acc += w[k] * proj[c, ch, k, ir, term]
            y[ch, ir, term] = acc
    have[ir] = True


@njit(cache=True)
def _fit_one(proj, gram, aa, ab, bb, alpha, beta, metal, rows, pair, c_aa, c_ab, c_bb, c_alpha, c_beta, c_metal,
             c, w, shape, step, y, have, colour, errors, t, out_g, base, sse, total):
    """:func:`_fit_kernel` for texel ``t`` of cluster ``c`` and weights ``w (B,)``. The coarse
    errors are the sums of :func:`_grid_error`, in the same order (same bits)."""
    nr, nm, nf = shape[0], shape[1], shape[2]
    pairs = nm * nf
    yy = np.zeros(3)
    for ch in range(3):
        for i in range(w.shape[0]):
            for j in range(w.shape[0]):
                yy[ch] += w[i] * w[j] * gram[c, ch, i, j]
    total[t] = yy[0] + yy[1] + yy[2]
    # the projections ``y`` of the roughness rows the search reads only: the coarse rows, then
    # the few around the coarse optimum (at most 20 of the 49 rows)
    for ir in range(nr):
        have[ir] = False
    for row in range(rows.shape[0]):
        _project_row(proj, c, w, rows[row], y, have)
    best = np.inf
    best_g = 0
    for row in range(rows.shape[0]):
        ir = rows[row]
        for q in range(pair.shape[0]):
            errors[q] = 0.0
        for ch in range(3):
            y_p, y_q, y_s, yy_ch = y[ch, ir, 0], y[ch, ir, 1], y[ch, ir, 2], yy[ch]
            for q in range(pair.shape[0]):
                ya = c_alpha[q] * y_p + c_metal[q] * y_q
                yb = c_beta[q] * y_q + y_s
                a = ya - c_ab[row, q]
                norm = c_aa[row, q]
                value = a / norm if norm > 0 else 0.0
                value = min(max(value, 0.0), BASE_MAX)
                errors[q] += yy_ch - 2.0 * yb + c_bb[row, q] - 2.0 * value * a + value * value * norm
        for q in range(pair.shape[0]):
            if errors[q] < best:
                best, best_g = errors[q], ir * pairs + pair[q]
    i0 = best_g // pairs
    j0 = (best_g // nf) % nm
    k0 = best_g % nf
    for i in range(max(0, i0 - step[0] + 1), min(nr, i0 + step[0])):
        _project_row(proj, c, w, i, y, have)
        for j in range(max(0, j0 - step[1] + 1), min(nm, j0 + step[1])):
            for k in range(max(0, k0 - step[2] + 1), min(nf, k0 + step[2])):
                g = (i * nm + j) * nf + k
                e = _grid_error(y, yy, aa, ab, bb, alpha, beta, metal, g, pairs, colour)
                if e < best:
                    best, best_g = e, g
    out_g[t] = best_g
    sse[t] = _grid_error(y, yy, aa, ab, bb, alpha, beta, metal, best_g, pairs, base[t])
