"""Isotropic multi-lobe Lafortune BRDF (seed eq. 2): the one source of truth for its evaluation.

Model, per colour channel c::

    f_r(u, v) = rho_d + sum_i max(0, Cxy_i (ux vx + uy vy) + Cz_i uz vz) ^ N_i

with ``u`` the light and ``v`` the view direction in the local shading frame (z = normal).
``rho_d`` is a BRDF value (diffuse albedo = pi rho_d). A lobe whose base is <= 0 contributes 0.

Parameter layout (fixed, other stages code against it)
    A BRDF is ``params`` of shape ``(3, P)``, ``P = 1 + 3 K`` for K lobes; row c (R, G, B) is
    ``[rho_d, cxy_1, cz_1, n_1, cxy_2, cz_2, n_2, ...]``. Batches are ``(..., 3, P)``.

Plausibility bounds (see :func:`lower_bounds`, :func:`upper_bounds`, :func:`lobe_energy`)
    * ``0 <= rho_d <= RHO_D_MAX`` (1.0, i.e. albedo up to pi: physically <= 1/pi, the slack
      tolerates exposure / light-calibration scale errors of real captures);
    * ``-C_MAX <= Cxy <= C_MAX`` and ``0 <= Cz <= C_MAX`` (C_MAX = 4): Cz >= 0 keeps the lobe
      in the upper hemisphere; Cxy < 0 is a forward (mirror) lobe, Cxy > 0 retro-reflection;
    * ``N_MIN <= N <= N_MAX`` (1 .. 10000);
    * energy-ish bound: the lobe's peak value ``c^N`` (c = max(|Cxy|, Cz), the largest base on
      the hemisphere) times its approximate solid angle ``2 pi / (N + 2)`` is at most
      ``LOBE_ENERGY_MAX`` (pi, same slack as rho_d). This is a non-linear constraint, the
      fitters enforce it with :func:`energy_constraint`; it also keeps ``c^N`` finite.

Evaluation is numba-compiled; params are promoted to float64 internally and the output dtype
follows ``u``. Exponentiation goes through ``exp(N log b)`` with the exponent clamped at
``_LOG_CLAMP`` so that an optimiser probing an infeasible point never produces inf/nan.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from ..jit import prange_only

RHO_D_MAX = 1.0
C_MAX = 4.0
N_MIN = 1.0
N_MAX = 10000.0
LOBE_ENERGY_MAX = math.pi
_LOG_CLAMP = 300.0  # exp(300) ~ 1e130: squares of it stay finite in float64


# --------------------------------------------------------------------------- layout helpers
def param_count(lobes: int) -> int:
    """Number of parameters per channel ``P = 1 + 3 K`` for ``lobes`` = K."""
    return 1 + 3 * int(lobes)


def lobe_count(params: np.ndarray) -> int:
    """Number of lobes K of a ``(..., 3, P)`` parameter array."""
    p = np.shape(params)[-1]
    if (p - 1) % 3 != 0 or p < 1:
        raise ValueError(f"last axis {p} is not 1 + 3K")
    return (p - 1) // 3


def split_params(params: np.ndarray):
    """Split ``(..., 3, P)`` parameters into per-attribute arrays.

    Returns
    -------
    rho_d : (..., 3)
    cxy, cz, n : (..., K, 3) each (lobe axis before the colour axis)
    """
    params = np.asarray(params)
    k = lobe_count(params)
    rho_d = params[..., 0]
    lobes = params[..., 1:].reshape(params.shape[:-1] + (k, 3))  # (..., 3, K, 3 attrs)
    lobes = np.moveaxis(lobes, -3, -2)  # (..., K, 3 channels, 3 attrs)
    return rho_d, lobes[..., 0], lobes[..., 1], lobes[..., 2]


def join_params(rho_d, cxy, cz, n) -> np.ndarray:
    """Inverse of :func:`split_params`.

    Parameters
    ----------
    rho_d : (..., 3)
    cxy, cz, n : (..., K, 3)

    Returns
    -------
    params : (..., 3, 1 + 3K), dtype of the inputs' result type
    """
    rho_d, cxy, cz, n = (np.asarray(a) for a in (rho_d, cxy, cz, n))
    lobes = np.stack([cxy, cz, n], axis=-1)  # (..., K, 3, 3)
    lobes = np.moveaxis(lobes, -3, -2)  # (..., 3, K, 3)
    lobes = lobes.reshape(lobes.shape[:-2] + (-1,))
    return np.concatenate([rho_d[..., None].astype(lobes.dtype, copy=False), lobes], axis=-1)


def without_lobes(params: np.ndarray, which=None) -> np.ndarray:
    """BRDFs ``(..., 3, P)`` with their lobes switched off (``Cxy = Cz = 0``, ``N = 1``: base 0,
    value 0), the diffuse kept; ``which`` (...) bool selects the BRDFs (None: all). float64."""
    out = np.array(params, dtype=np.float64)
    view = out if which is None else out[np.asarray(which, bool)]  # a copy when selected
    view[..., 1::3] = 0.0
    view[..., 2::3] = 0.0
    view[..., 3::3] = 1.0
    if which is not None:
        out[np.asarray(which, bool)] = view
    return out


def lower_bounds(lobes: int) -> np.ndarray:
    """Box lower bounds ``(3, P)`` float64 (see module docstring)."""
    row = [0.0] + [-C_MAX, 0.0, N_MIN] * int(lobes)
    return np.tile(np.array(row, dtype=np.float64), (3, 1))


def upper_bounds(lobes: int) -> np.ndarray:
    """Box upper bounds ``(3, P)`` float64 (see module docstring)."""
    row = [RHO_D_MAX] + [C_MAX, C_MAX, N_MAX] * int(lobes)
    return np.tile(np.array(row, dtype=np.float64), (3, 1))


def lobe_base(params: np.ndarray) -> np.ndarray:
    """``max(|Cxy|, Cz)`` per lobe, shape ``(..., 3, K)``: the lobe's largest value over
    directions is about ``lobe_base^N`` (exactly, in the mirror direction, for Cxy = -Cz)."""
    params = np.asarray(params, dtype=np.float64)
    return np.maximum(np.abs(params[..., 1::3]), params[..., 2::3])


def lobe_energy(params: np.ndarray) -> np.ndarray:
    """Approximate lobe energy ``max(|Cxy|, Cz)^N 2 pi / (N + 2)``, shape ``(..., 3, K)``."""
    params = np.asarray(params, dtype=np.float64)
    c = lobe_base(params)
    n = params[..., 3::3]
    with np.errstate(over="ignore", divide="ignore"):
        log_e = n * np.log(np.maximum(c, 1e-300)) + np.log(2.0 * np.pi / (n + 2.0))
    return np.exp(np.minimum(log_e, _LOG_CLAMP))


def energy_constraint(params: np.ndarray, log_n: bool = True):
    """Energy bound as inequality constraints ``g <= 0`` with gradients (for nlopt).

    Two constraints per lobe and channel, one for ``|Cxy|`` and one for ``Cz``::

        g = N log(c) - log(N + 2) - log(LOBE_ENERGY_MAX / (2 pi))

    Parameters
    ----------
    params : (m, 3, P) float64
    log_n : bool
        Gradient with respect to ``log N`` (the fitters' internal variable) instead of N.

    Returns
    -------
    g : (m * 3 * K * 2,) float64
    grad : (m * 3 * K * 2, m * 3 * P) float64
    """
    params = np.asarray(params, dtype=np.float64)
    m, _, p = params.shape
    k = (p - 1) // 3
    tiny = 1e-12
    cxy, cz, n = params[..., 1::3], params[..., 2::3], params[..., 3::3]  # (m, 3, K)
    const = math.log(LOBE_ENERGY_MAX / (2.0 * math.pi))
    g = np.empty((m, 3, k, 2))
    grad = np.zeros((m, 3, k, 2, m, 3, p))
    for j, (c, col) in enumerate(((np.abs(cxy), 1), (cz, 2))):
        cc = np.maximum(c, tiny)
        lc = np.log(cc)
        g[..., j] = n * lc - np.log(n + 2.0) - const
        dc = np.where(c > tiny, n / cc, 0.0) * (np.sign(cxy) if col == 1 else 1.0)
        dn = lc - 1.0 / (n + 2.0)
        if log_n:
            dn = dn * n
        mi, ci, ki = np.meshgrid(np.arange(m), np.arange(3), np.arange(k), indexing="ij")
        grad[mi, ci, ki, j, mi, ci, 1 + 3 * ki + col - 1] = dc
        grad[mi, ci, ki, j, mi, ci, 3 + 3 * ki] = dn
    return g.ravel(), grad.reshape(m * 3 * k * 2, m * 3 * p)


# --------------------------------------------------------------------------- numba kernels
# The per-sample helpers below are inlined into the kernels that call them (``inline="always"``,
# numba's own IR inlining). Called as separate njit functions they go through numba's calling
# convention (array structs, an error status) on every sample, which LLVM does not undo: the
# assignment's per-lumitexel errors ran 1.7x faster inlined, the fit objective 1.1-1.2x, with
# the same bits (the same operations in the same order) and no longer compile time.
@njit(cache=True, fastmath=False, inline="always")
def _lobe_power(b, n):
    """``b^n`` for b > 0 through exp(n log b), clamped to stay finite."""
    e = n * math.log(b)
    if e > _LOG_CLAMP:
        e = _LOG_CLAMP
    return math.exp(e)


@njit(cache=True, fastmath=False, inline="always")
def direction_terms(u, v, s):
    """What eq. 2 needs of sample ``s``'s directions ``u, v (S, 3)``: ``(ux vx + uy vy, uz vz)``,
    in float64 even for float32 data (one home for the kernels' dot products)."""
    return float(u[s, 0]) * v[s, 0] + float(u[s, 1]) * v[s, 1], float(u[s, 2]) * v[s, 2]


@njit(cache=True, fastmath=False, inline="always")
def brdf_value(p, c, dxy, dz):
    """f_r of channel ``c`` of one BRDF ``p`` (3, P) given ``dxy = ux vx + uy vy``, ``dz = uz vz``."""
    k = (p.shape[1] - 1) // 3
    val = p[c, 0]
    for i in range(k):
        b = p[c, 1 + 3 * i] * dxy + p[c, 2 + 3 * i] * dz
        if b > 0.0:
            val += _lobe_power(b, p[c, 3 + 3 * i])
    return val


@njit(cache=True, fastmath=False, inline="always")
def basis_values(basis, k, m, shared_from, log_ratio, dxy, dz, uz, vals):
    """``vals (B, 3)``: ``f_r u_z`` of cluster ``k``'s first ``m`` basis BRDFs for one sample
    (``dxy``, ``dz``, ``uz``), with one log per channel for the lobes :func:`projection.lobe_sharing` found
    sharing a shape (the same values as :func:`brdf_value` to ~1e-14)."""
    first = shared_from[k]
    if first < 0:
        for j in range(m):
            for c in range(3):
                vals[j, c] = brdf_value(basis[k, j], c, dxy, dz) * uz
        return
    for j in range(first):
        for c in range(3):
            vals[j, c] = basis[k, j, c, 0] * uz  # no lobe
    for c in range(3):
        b = basis[k, first, c, 1] * dxy + basis[k, first, c, 2] * dz
        if b > 0.0:
            log_b = math.log(b)
            for j in range(first, m):
                e = basis[k, j, c, 3] * (log_ratio[k, j, c] + log_b)
                vals[j, c] = (basis[k, j, c, 0] + math.exp(min(e, _LOG_CLAMP))) * uz
        else:
            for j in range(first, m):
                vals[j, c] = basis[k, j, c, 0] * uz


@njit(cache=True, fastmath=False, inline="always")
def radiance_jacobian_row(p, c, dxy, dz, uz, out):
    """d(f_r u_z)/d p[c, :] for one sample into ``out`` (P,); returns f_r u_z."""
    k = (p.shape[1] - 1) // 3
    val = p[c, 0]
    out[0] = uz
    for i in range(k):
        b = p[c, 1 + 3 * i] * dxy + p[c, 2 + 3 * i] * dz
        if b > 0.0:
            n = p[c, 3 + 3 * i]
            t = _lobe_power(b, n)
            val += t
            dt_db = n * t / b
            out[1 + 3 * i] = dt_db * dxy * uz
            out[2 + 3 * i] = dt_db * dz * uz
            out[3 + 3 * i] = t * math.log(b) * uz
        else:
            out[1 + 3 * i] = 0.0
            out[2 + 3 * i] = 0.0
            out[3 + 3 * i] = 0.0
    return val * uz


@njit(parallel=prange_only(), cache=True, fastmath=False)
def _eval_shared(p, u, v, times_uz, out):
    for s in prange(u.shape[0]):
        dxy, dz = direction_terms(u, v, s)
        w = u[s, 2] if times_uz else 1.0
        for c in range(3):
            out[s, c] = brdf_value(p, c, dxy, dz) * w


@njit(parallel=prange_only(), cache=True, fastmath=False)
def _eval_per_sample(p, u, v, times_uz, out):
    for s in prange(u.shape[0]):
        dxy, dz = direction_terms(u, v, s)
        w = u[s, 2] if times_uz else 1.0
        for c in range(3):
            out[s, c] = brdf_value(p[s], c, dxy, dz) * w


@njit(parallel=prange_only(), cache=True, fastmath=False)
def _jacobian_shared(p, u, v, out):
    for s in prange(u.shape[0]):
        dxy, dz = direction_terms(u, v, s)
        for c in range(3):
            radiance_jacobian_row(p, c, dxy, dz, u[s, 2], out[s, c])


# --------------------------------------------------------------------------- public evaluation
def _prepare(params, u, v):
    u = np.ascontiguousarray(u)
    v = np.ascontiguousarray(v, dtype=u.dtype)
    if u.dtype not in (np.float32, np.float64):
        u = u.astype(np.float64)
        v = v.astype(np.float64)
    p = np.ascontiguousarray(params, dtype=np.float64)
    if u.ndim != 2 or u.shape[1] != 3 or v.shape != u.shape:
        raise ValueError(f"u, v must be (n, 3), got {u.shape} and {v.shape}")
    if p.ndim == 3 and p.shape[0] != u.shape[0]:
        raise ValueError(f"per-sample params {p.shape} do not match {u.shape[0]} samples")
    if p.ndim not in (2, 3) or p.shape[-2] != 3:
        raise ValueError(f"params must be (3, P) or (n, 3, P), got {p.shape}")
    lobe_count(p)
    return p, u, v


def _evaluate(params, u, v, times_uz):
    p, u, v = _prepare(params, u, v)
    out = np.empty((u.shape[0], 3), dtype=u.dtype)
    if p.ndim == 2:
        _eval_shared(p, u, v, times_uz, out)
    else:
        _eval_per_sample(p, u, v, times_uz, out)
    return out


def evaluate(params, u, v) -> np.ndarray:
    """BRDF value f_r (seed eq. 2).

    Parameters
    ----------
    params : (3, P) one BRDF for all samples, or (n, 3, P) one per sample
    u, v : (n, 3) float32 or float64, unit light / view directions in the shading frame

    Returns
    -------
    f : (n, 3) RGB BRDF values, dtype of ``u``
    """
    return _evaluate(params, u, v, False)


def radiance(params, u, v) -> np.ndarray:
    """Reflected quantity ``r = f_r(u, v) u_z`` (what the lumitexels store), shape (n, 3)."""
    return _evaluate(params, u, v, True)


def radiance_jacobian(params, u, v) -> np.ndarray:
    """Analytic Jacobian of ``f_r u_z`` with respect to one BRDF's parameters.

    Channels are independent, so only the channel's own row matters.

    Parameters
    ----------
    params : (3, P)
    u, v : (n, 3)

    Returns
    -------
    jac : (n, 3, P) float64, ``jac[s, c, j] = d(f_c(u_s, v_s) u_z,s) / d params[c, j]``
    """
    p, u, v = _prepare(params, u, v)
    if p.ndim != 2:
        raise ValueError("radiance_jacobian takes one BRDF (3, P)")
    out = np.empty((u.shape[0], 3, p.shape[1]), dtype=np.float64)
    _jacobian_shared(p, u, v, out)
    return out


# --------------------------------------------------------------------------- energy
#: Quadrature points of the lobe integral in :func:`directional_albedo` (midpoint rule in
#: ``s = (w.v)^(N+1)``, which takes the cos^N shape out of the integrand: exact for N large).
ALBEDO_QUADRATURE = 256


def directional_albedo(params: np.ndarray, cos_incident: np.ndarray) -> np.ndarray:
    """Directional albedo ``a(u) = int f_r(u, v) v_z dv`` over the upper hemisphere.

    The model is isotropic, so ``a`` depends on the incident polar angle only. Per lobe, with
    ``w = (Cxy u_x, Cxy u_y, Cz u_z)`` the base is ``w . v``, and in a frame around ``w`` with
    ``t = w^ . v``::

        int max(0, w.v)^N v_z dv = |w|^N int_0^1 t^N [int_0^2pi max(0, v_z) dphi] dt

    The inner integral is closed-form (``v_z = A + B cos phi``); the outer one is a midpoint
    rule in ``s = t^(N+1)`` (:data:`ALBEDO_QUADRATURE` points), which is accurate for sharp and
    broad lobes alike, where a grid over the hemisphere misses the peak of a sharp one.

    Parameters
    ----------
    params : (..., 3, P) float BRDFs.
    cos_incident : (T,) float in (0, 1], cosines of the incident directions.

    Returns
    -------
    (..., 3, T) float64 albedo; energy is conserved where it is <= 1.
    """
    p = np.asarray(params, dtype=np.float64)
    cos_i = np.clip(np.asarray(cos_incident, dtype=np.float64), 0.0, 1.0)
    flat = p.reshape(-1, 3, p.shape[-1])
    # chunks of BRDFs bound the (chunk, 3, T, S) quadrature temporaries to ~50 MB each
    chunk = max(1, int(2e6 // max(len(cos_i) * ALBEDO_QUADRATURE * 3, 1)))
    out = np.empty((len(flat), 3, len(cos_i)))
    for start in range(0, len(flat), chunk):
        out[start:start + chunk] = _directional_albedo(flat[start:start + chunk], cos_i)
    return out.reshape(p.shape[:-1] + (len(cos_i),))


def _directional_albedo(p: np.ndarray, cos_i: np.ndarray) -> np.ndarray:
    """:func:`directional_albedo` of ``p`` (n, 3, P) at ``cos_i`` (T,): (n, 3, T)."""
    sin_i = np.sqrt(1.0 - cos_i ** 2)
    albedo = np.pi * p[..., 0:1] * np.ones_like(cos_i)  # (..., 3, T)
    s = (np.arange(ALBEDO_QUADRATURE) + 0.5) / ALBEDO_QUADRATURE
    for lobe in range(lobe_count(p)):
        cxy, cz, n = (p[..., 1 + 3 * lobe:4 + 3 * lobe][..., j:j + 1] for j in range(3))  # (..., 3, 1)
        wx, wz = cxy * sin_i, cz * cos_i  # (..., 3, T); w_y = 0 with u in the xz-plane
        length = np.sqrt(wx ** 2 + wz ** 2)
        nw = np.divide(wz, length, out=np.zeros_like(length), where=length > 0)  # n . w^
        t = s ** (1.0 / (n[..., None] + 1.0))  # (..., 3, 1, S) broadcast over T
        a = t * nw[..., None]
        b = np.sqrt(np.maximum(1.0 - t ** 2, 0.0)) * np.sqrt(np.maximum(1.0 - nw ** 2, 0.0))[..., None]
        ratio = np.divide(-a, b, out=np.where(a >= 0, -np.inf, np.inf), where=b > 0)
        phi = np.arccos(np.clip(ratio, -1.0, 1.0))  # the arc where v_z > 0
        inner = 2.0 * (a * phi + b * np.sin(phi))
        mean = inner.mean(axis=-1)
        with np.errstate(divide="ignore"):
            log_scale = n * np.log(np.maximum(length, 1e-300)) - np.log(n + 1.0)
        albedo = albedo + np.where(length > 0, np.exp(np.minimum(log_scale, _LOG_CLAMP)) * mean, 0.0)
    return albedo
