"""Fitting Lafortune BRDFs to lumitexels (seed sections 5.2 and 6.1).

We fit radiance, not BRDF values: the residual of a sample is ``Delta = f_r(u, v) u_z - r``
(RGB), which weights every sample by its irradiance cosine as the measurement does.

Error (seed eq. 1), per lumitexel L::

    E_f(L) = 1/|L| sum_samples  s I(Delta)^2 + D(Delta)^2

* intensity term ``I(Delta) = sqrt(3) mean_c(Delta_c)`` - the component of Delta along the grey
  axis (1, 1, 1)/sqrt(3), i.e. a brightness error;
* colour term ``D(Delta) = |Delta - I(Delta) (1,1,1)/sqrt(3)|`` - the component orthogonal
  to the grey axis, i.e. a chromaticity error;
* weight ``s`` (``intensity_weight``, default 2): brightness errors count double, chromaticity
  is the noisier signal on real cameras (demosaicing, white balance).

Because the two terms are orthogonal projections, ``E = Delta^T M Delta`` with the 3x3 matrix
``M = s G + (Id - G)``, ``G = 11^T / 3`` (:func:`error_matrix`): the error stays a quadratic
form, so everything is a weighted least-squares problem; ``s = 1`` is plain RGB least squares.

Optimisation: nlopt LD_SLSQP with the analytic gradient (from the analytic Jacobian of
:mod:`pipeline.brdf.lafortune`), the box bounds of that module and its non-linear lobe energy
bound. Internally the exponent is optimised as ``log N`` (N spans 1..10000; in log space a step
means the same relative lobe-width change everywhere), and the variables are whitened with the
Gauss-Newton Hessian at the start (:func:`minimize_brdfs`): SLSQP then converges in ~10-30
evaluations instead of ~60-130 (measured on the library materials). Starts: the given initial BRDF (e.g. the
average BRDF, as the seed does) or, without one, a data-driven rho_d plus a few exponent starts
(``N`` = 3, 12, 50, 200, 1000 with a lobe height matched to the observed highlights), each run
briefly; the best continues. Covariance after the fit: Gauss-Newton ``(J^T M J)^-1 sigma^2``.

All kernels work on the full sample arrays plus ``sel`` (indices of the lumitexels to use), so
subsets never copy samples.

Censored samples (a saturated pixel: the true value is at least the clip level). ``r`` may
carry a fourth column, non-zero for a censored sample whose ``r[:, :3]`` is then a lower bound
(:func:`with_censored` builds it). Such a sample's residual is one-sided, ``min(0, pred - r)``
per channel: only under-prediction costs, and a channel that over-predicts contributes neither
error nor gradient / Gauss-Newton terms. With three columns (or no censored rows) every kernel
gives exactly what it gave before. The plain-RMS kernel (:func:`assigned_sse`) skips censored
samples: the RMS figures are over uncensored samples (:func:`uncensored_count`).
"""
from __future__ import annotations

import math
import mmap
from contextlib import contextmanager
from dataclasses import dataclass

import nlopt
import numba
import numpy as np
from numba import njit, prange

from ..jit import prange_only
from . import lafortune as lf

DEFAULT_INTENSITY_WEIGHT = 2.0
EXPONENT_STARTS = (3.0, 12.0, 50.0, 200.0, 1000.0)
_BLOCKS = 64  # reduction blocks of the parallel kernels (>> cores, keeps the result deterministic)
_WORK_BLOCKS = 1024  # blocks of the per-lumitexel kernels that share work arrays (>> cores: balance)


#: below this many sample x BRDF evaluations a kernel runs on one thread: waking the worker
#: threads costs more than such work. Measured (issue 19) on the fit's objective with its
#: gradient, 2 cores, OpenMP layer: idle, 2 threads take 0.76x the time of one at 1.7 k samples
#: and 0.53x at 180 k; with both cores busy (two ``yes`` loops) 1.4x at 1.7 k, 1.0x at 27 k and
#: 0.63-0.79x above 90 k. (It was 200 k: the demo's refits of 80-180 k samples then ran on one
#: thread, 12.7 s against 6.9 s.) The thread count never changes a result: the parallel
#: kernels sum fixed blocks in block order.
PARALLEL_MIN_WORK = 20_000


@contextmanager
def threads_for(work: float):
    """Run the numba kernels inside single-threaded when ``work`` is small (see above)."""
    n = numba.get_num_threads()
    if work >= PARALLEL_MIN_WORK or n == 1:
        yield
        return
    numba.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(n)


def sample_count(offsets, sel) -> int:
    """Number of samples of the lumitexels ``sel`` (None = all)."""
    if sel is None:
        return int(offsets[-1])
    sel = np.asarray(sel, dtype=np.int64)
    return int((offsets[sel + 1] - offsets[sel]).sum()) if len(sel) else 0


def error_matrix(intensity_weight: float = DEFAULT_INTENSITY_WEIGHT) -> np.ndarray:
    """``M = s G + (Id - G)`` with ``G = 11^T/3``: eq. 1 as ``Delta^T M Delta``; (3, 3) float64."""
    g = np.full((3, 3), 1.0 / 3.0)
    return intensity_weight * g + (np.eye(3) - g)


def _sel(offsets, sel):
    if sel is None:
        return np.arange(len(offsets) - 1, dtype=np.int64)
    return np.ascontiguousarray(sel, dtype=np.int64)


def sample_rows(offsets: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """Row indices of all samples of the lumitexels ``sel`` (in order), (n_rows,) int64."""
    sel = np.asarray(sel, dtype=np.int64)
    start = offsets[sel]
    length = offsets[sel + 1] - start
    total = int(length.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    base = np.repeat(start - np.concatenate([[0], np.cumsum(length)[:-1]]), length)
    return base + np.arange(total, dtype=np.int64)


# --------------------------------------------------------------------------- numba kernels
# Explicit element loops instead of slice assignment (``acc[b] = g``, ``h += acc[b]``,
# ``row[:, :] = 0``) in the kernels: numba compiles each array-expression or fancy-setslice
# site through its generic broadcasting machinery, which cost ~8 of the 9 s of compiling
# ``_combo_kernel`` (issue 19, cold start); the loops compile in milliseconds and run as fast.
@njit(cache=True, fastmath=False)
def _sum_blocks(acc):
    """acc (nb, n) summed over blocks in block order (deterministic), (n,) float64. The
    kernels pass their per-block partial sums as a 2-D view: ``acc.reshape((nb, -1))``."""
    out = np.zeros(acc.shape[1])
    for b in range(acc.shape[0]):
        for i in range(acc.shape[1]):
            out[i] += acc[b, i]
    return out


@njit(cache=True, fastmath=False, inline="always")
def _censored(r, s):
    """Sample ``s`` is censored (``r`` has a fourth, flag column and it is non-zero)."""
    return r.shape[1] > 3 and r[s, 3] != 0.0


@njit(cache=True, fastmath=False, inline="always")
def _jac_into(params, j, c, dxy, dz, uz, jac):
    """jac[j, c, :] = d(f_c u_z)/d params[j, c, :] (explicit indexing, no views); returns f_c u_z."""
    k = (params.shape[2] - 1) // 3
    val = params[j, c, 0]
    jac[j, c, 0] = uz
    for i in range(k):
        b = params[j, c, 1 + 3 * i] * dxy + params[j, c, 2 + 3 * i] * dz
        if b > 0.0:
            n = params[j, c, 3 + 3 * i]
            lb = math.log(b)
            e = n * lb
            if e > lf._LOG_CLAMP:
                e = lf._LOG_CLAMP
            t = math.exp(e)
            val += t
            dt_db = n * t / b * uz
            jac[j, c, 1 + 3 * i] = dt_db * dxy
            jac[j, c, 2 + 3 * i] = dt_db * dz
            jac[j, c, 3 + 3 * i] = t * lb * uz
        else:
            jac[j, c, 1 + 3 * i] = 0.0
            jac[j, c, 2 + 3 * i] = 0.0
            jac[j, c, 3 + 3 * i] = 0.0
    return val * uz


@njit(cache=True, fastmath=False)
def _combo_block(params, t, sel, offsets, u, v, r, mat, want_grad, lo, hi, g):
    """The work of :func:`_combo_kernel` for the selected lumitexels ``lo:hi``: adds their
    gradient into ``g`` (m, 3, P) and returns (sse, sample count). Serial on purpose: the
    parallel kernel only hands out blocks, so numba outlines a tiny loop body (its parfor
    lowering of the whole body took seconds to compile)."""
    m, _, p = params.shape
    jac = np.zeros((m, 3, p))
    res = np.zeros(3)
    e = 0.0
    cnt = 0.0
    for li in range(lo, hi):
        lum = sel[li]
        for s in range(offsets[lum], offsets[lum + 1]):
            dxy, dz = lf.direction_terms(u, v, s)
            uz = u[s, 2]
            res[0] = -r[s, 0]
            res[1] = -r[s, 1]
            res[2] = -r[s, 2]
            for j in range(m):
                tj = t[li, j]
                if tj == 0.0:
                    continue
                for c in range(3):
                    if want_grad:
                        res[c] += tj * _jac_into(params, j, c, dxy, dz, uz, jac)
                    else:
                        res[c] += tj * lf.brdf_value(params[j], c, dxy, dz) * uz
            cens = _censored(r, s)
            if cens:  # one-sided: over-predicting a lower bound costs nothing
                for c in range(3):
                    if res[c] > 0.0:
                        res[c] = 0.0
            for c in range(3):
                w = mat[c, 0] * res[0] + mat[c, 1] * res[1] + mat[c, 2] * res[2]
                e += res[c] * w
                if want_grad and not (cens and res[c] == 0.0):
                    for j in range(m):
                        tw = 2.0 * t[li, j] * w
                        if tw == 0.0:
                            continue
                        for q in range(p):
                            g[j, c, q] += tw * jac[j, c, q]
            cnt += 1.0
    return e, cnt


@njit(parallel=prange_only(), cache=True, fastmath=False)
def _combo_kernel(params, t, sel, offsets, u, v, r, mat, want_grad):
    """Weighted SSE of ``pred_L = sum_j t[L, j] f_j u_z`` and its gradient wrt ``params``.

    params (m, 3, P) f8; t (n_sel, m) f8; returns (sse, grad (m, 3, P), sample count).
    """
    m, _, p = params.shape
    n_sel = sel.shape[0]
    nb = min(_BLOCKS, max(n_sel, 1))
    acc_e = np.zeros(nb)
    acc_n = np.zeros(nb)
    acc_g = np.zeros((nb, m, 3, p))
    for b in prange(nb):
        acc_e[b], acc_n[b] = _combo_block(params, t, sel, offsets, u, v, r, mat, want_grad,
                                          b * n_sel // nb, (b + 1) * n_sel // nb, acc_g[b])
    return acc_e.sum(), _sum_blocks(acc_g.reshape((nb, -1))).reshape((m, 3, p)), acc_n.sum()


@njit(cache=True, fastmath=False, inline="always")
def _sample_error(brdf, u, v, r, s, mat):
    """Seed eq. 1's ``Delta^T M Delta`` of sample ``s`` under one BRDF ``(3, P)`` (censored:
    one-sided), the term every per-lumitexel error kernel sums."""
    dxy, dz = lf.direction_terms(u, v, s)
    d0 = lf.brdf_value(brdf, 0, dxy, dz) * u[s, 2] - r[s, 0]
    d1 = lf.brdf_value(brdf, 1, dxy, dz) * u[s, 2] - r[s, 1]
    d2 = lf.brdf_value(brdf, 2, dxy, dz) * u[s, 2] - r[s, 2]
    if _censored(r, s):
        d0, d1, d2 = min(d0, 0.0), min(d1, 0.0), min(d2, 0.0)
    return (d0 * (mat[0, 0] * d0 + mat[0, 1] * d1 + mat[0, 2] * d2)
            + d1 * (mat[1, 0] * d0 + mat[1, 1] * d1 + mat[1, 2] * d2)
            + d2 * (mat[2, 0] * d0 + mat[2, 1] * d1 + mat[2, 2] * d2))


@njit(parallel=prange_only(), cache=True, fastmath=False)
def _lumitexel_error_kernel(params, sel, offsets, u, v, r, mat, out):
    """out[li, k] = mean over the samples of lumitexel sel[li] of Delta^T M Delta for BRDF k."""
    nk = params.shape[0]
    for li in prange(sel.shape[0]):
        lum = sel[li]
        a, b = offsets[lum], offsets[lum + 1]
        for k in range(nk):
            e = 0.0
            for s in range(a, b):
                e += _sample_error(params[k], u, v, r, s, mat)
            out[li, k] = e / (b - a) if b > a else 0.0


@njit(cache=True, fastmath=False)
def _best_brdf_one(params, lum, offsets, u, v, r, mat, first):
    """:func:`_best_brdf_kernel` for lumitexel ``lum``, BRDFs tried from ``first`` on;
    returns (BRDF, float32 mean error)."""
    nk = params.shape[0]
    a, b = offsets[lum], offsets[lum + 1]
    best, best_k = np.float32(np.inf), 0
    if b <= a:
        return 0, np.float32(0.0)
    for j in range(nk):
        k = (first + j) % nk
        e = 0.0
        beaten = False
        for s in range(a, b):
            e += _sample_error(params[k], u, v, r, s, mat)
            if np.float32(e / (b - a)) > best:  # the sum only grows: k cannot win
                beaten = True
                break
        if beaten:
            continue
        mean = np.float32(e / (b - a))
        if mean < best or (mean == best and k < best_k):
            best, best_k = mean, k
    return best_k, best


@njit(parallel=prange_only(), cache=True, fastmath=False)
def _best_brdf_kernel(params, sel, offsets, u, v, r, mat, out_k, out_e):
    """out_k[li], out_e[li]: the argmin over BRDFs (the first of equal values) and the min of
    :func:`_lumitexel_error_kernel`'s row ``li``, bit for bit, without its whole row.

    Every sample's ``Delta^T M Delta`` is >= 0 (M positive definite, checked by the caller), so
    a BRDF's running sum that already exceeds the best mean so far cannot win, and its other
    samples are skipped. Each block tries its previous lumitexel's winner first (neighbours in
    texel order mostly share a material), which makes most rivals lose within a sample or two;
    the order changes no result (ties go to the lower index)."""
    n_sel = sel.shape[0]
    nb = min(_WORK_BLOCKS, max(n_sel, 1))
    for blk in prange(nb):
        previous = 0
        for li in range(blk * n_sel // nb, (blk + 1) * n_sel // nb):
            k, e = _best_brdf_one(params, sel[li], offsets, u, v, r, mat, previous)
            out_k[li], out_e[li] = k, e
            if offsets[sel[li] + 1] > offsets[sel[li]]:
                previous = k


@njit(cache=True, fastmath=False)
def _width_terms_one(params, scaled, exponents, negligible, sel, offsets, u, v, r, mat, factor_lo, factor_hi, li,
                     out, probed, bb, gg, fixed, q):
    """:func:`_width_terms_kernel` for the one lumitexel ``sel[li]``; ``bb, gg, fixed (W,)`` and
    ``q (W, 3)`` are work arrays (overwritten)."""
    n_cand = params.shape[0]
    n_widths = exponents.shape[1]
    k_lobes = (params.shape[2] - 1) // 3
    lum = sel[li]
    a, b = offsets[lum], offsets[lum + 1]
    for k in range(n_cand):
        widths = n_widths if scaled[k] else 1
        diffuse = max(params[k, 0, 0], 0.0) + max(params[k, 1, 0], 0.0) + max(params[k, 2, 0], 0.0)
        threshold = max(diffuse, 1e-12)
        hit = False
        aa = 0.0
        for w in range(widths):
            bb[w] = 0.0
            gg[w] = 0.0
            fixed[w] = 0.0
        for s in range(a, b):
            dxy, dz = lf.direction_terms(u, v, s)
            uz = float(u[s, 2])
            x0, x1, x2 = params[k, 0, 0] * uz, params[k, 1, 0] * uz, params[k, 2, 0] * uz
            lobe_sum = 0.0  # sum over channels and lobes at the candidate's own widths
            for w in range(widths):
                q[w, 0] = -r[s, 0]
                q[w, 1] = -r[s, 1]
                q[w, 2] = -r[s, 2]
            for c in range(3):
                for i in range(k_lobes):
                    base = params[k, c, 1 + 3 * i] * dxy + params[k, c, 2 + 3 * i] * dz
                    if base <= negligible[k, c, i]:  # every width's lobe value below e^-60 here
                        continue
                    log_base = math.log(base)  # one log for every width
                    for w in range(widths):
                        e = exponents[k, w, c, i] * log_base
                        t = math.exp(min(e, lf._LOG_CLAMP))
                        q[w, c] += t * uz
                        if w == 0:
                            lobe_sum += t
            if lobe_sum >= threshold:
                hit = True
            cens = _censored(r, s)
            if not cens:
                mx0 = mat[0, 0] * x0 + mat[0, 1] * x1 + mat[0, 2] * x2
                mx1 = mat[1, 0] * x0 + mat[1, 1] * x1 + mat[1, 2] * x2
                mx2 = mat[2, 0] * x0 + mat[2, 1] * x1 + mat[2, 2] * x2
                aa += x0 * mx0 + x1 * mx1 + x2 * mx2
            for w in range(widths):
                q0, q1, q2 = q[w, 0], q[w, 1], q[w, 2]
                if cens:  # one-sided, at the fitted diffuse (factor 1)
                    d0, d1, d2 = min(x0 + q0, 0.0), min(x1 + q1, 0.0), min(x2 + q2, 0.0)
                    fixed[w] += (d0 * (mat[0, 0] * d0 + mat[0, 1] * d1 + mat[0, 2] * d2)
                                 + d1 * (mat[1, 0] * d0 + mat[1, 1] * d1 + mat[1, 2] * d2)
                                 + d2 * (mat[2, 0] * d0 + mat[2, 1] * d1 + mat[2, 2] * d2))
                    continue
                bb[w] += q0 * mx0 + q1 * mx1 + q2 * mx2  # M symmetric: x^T M q = q^T (M x)
                gg[w] += (q0 * (mat[0, 0] * q0 + mat[0, 1] * q1 + mat[0, 2] * q2)
                          + q1 * (mat[1, 0] * q0 + mat[1, 1] * q1 + mat[1, 2] * q2)
                          + q2 * (mat[2, 0] * q0 + mat[2, 1] * q1 + mat[2, 2] * q2))
        best = np.inf
        for w in range(widths):
            factor = -bb[w] / aa if aa > 0.0 else 1.0
            factor = min(max(factor, factor_lo), factor_hi)
            e = factor * factor * aa + 2.0 * factor * bb[w] + gg[w] + fixed[w]
            best = min(best, max(e, 0.0))
        out[li, k] = best
        probed[li, k] = hit


@njit(parallel=prange_only(), cache=True, fastmath=False)
def _width_terms_kernel(params, scaled, exponents, negligible, sel, offsets, u, v, r, mat, factor_lo, factor_hi, out,
                        probed):
    """Free-diffuse errors and lobe evidence of every (lumitexel, BRDF) in one pass over the samples.

    out[li, k]: the summed Delta^T M Delta of lumitexel sel[li] under BRDF k with its diffuse
    term times the best factor in [factor_lo, factor_hi] (exact: the error is quadratic in the
    factor) and its lobe exponents the best of ``exponents[k, w]`` (C, W, 3, K), width 0 the
    BRDF's own (only width 0 where ``scaled[k]`` is false); censored samples count one-sided at
    factor 1. probed[li, k]: some sample's lobe value (summed over channels and lobes, own
    widths) is at least k's diffuse value. The lobe base's log is shared by the widths (one
    log and W exps per lobe, where a pass per width took W of each); a base at or below
    ``negligible[k, c, i]`` (:func:`negligible_bases`) skips both."""
    n_sel, n_widths = sel.shape[0], exponents.shape[1]
    nb = min(_WORK_BLOCKS, max(n_sel, 1))
    for blk in prange(nb):  # work arrays per block, not per lumitexel
        bb, gg, fixed, q = np.zeros(n_widths), np.zeros(n_widths), np.zeros(n_widths), np.zeros((n_widths, 3))
        for li in range(blk * n_sel // nb, (blk + 1) * n_sel // nb):
            _width_terms_one(params, scaled, exponents, negligible, sel, offsets, u, v, r, mat, factor_lo, factor_hi,
                             li, out, probed, bb, gg, fixed, q)


@njit(cache=True, fastmath=False)
def _gn_block(params, sel, offsets, u, v, r, mat, lo, hi, h, grads):
    """The work of :func:`_gn_kernel` for the selected lumitexels ``lo:hi``: adds J^T M J into
    ``h`` (3P, 3P) and the SSE gradients into ``grads`` (rows lo:hi); returns (sse, count)."""
    p = params.shape[1]
    jac = np.zeros((3, p))
    res = np.zeros(3)
    e = 0.0
    cnt = 0.0
    for li in range(lo, hi):
        lum = sel[li]
        for s in range(offsets[lum], offsets[lum + 1]):
            dxy, dz = lf.direction_terms(u, v, s)
            for c in range(3):
                res[c] = lf.radiance_jacobian_row(params, c, dxy, dz, u[s, 2], jac[c]) - r[s, c]
            if _censored(r, s):
                for c in range(3):
                    if res[c] >= 0.0:  # inactive one-sided residual: no error, no Jacobian
                        res[c] = 0.0
                        for i in range(p):
                            jac[c, i] = 0.0
            for c in range(3):
                w = mat[c, 0] * res[0] + mat[c, 1] * res[1] + mat[c, 2] * res[2]
                e += res[c] * w
                for i in range(p):
                    grads[li, c * p + i] += 2.0 * w * jac[c, i]
                for c2 in range(3):
                    mc = mat[c, c2]
                    for i in range(p):
                        ji = jac[c, i] * mc
                        for k in range(p):
                            h[c * p + i, c2 * p + k] += ji * jac[c2, k]
            cnt += 1.0
    return e, cnt


@njit(parallel=prange_only(), cache=True, fastmath=False)
def _gn_kernel(params, sel, offsets, u, v, r, mat):
    """Gauss-Newton matrix J^T M J (3P, 3P), per-lumitexel SSE gradients (n_sel, 3P), SSE, count."""
    q = 3 * params.shape[1]
    n_sel = sel.shape[0]
    nb = min(_BLOCKS, max(n_sel, 1))
    acc_h = np.zeros((nb, q, q))
    acc_e = np.zeros(nb)
    acc_n = np.zeros(nb)
    grads = np.zeros((n_sel, q))
    for b in prange(nb):
        acc_e[b], acc_n[b] = _gn_block(params, sel, offsets, u, v, r, mat, b * n_sel // nb,
                                       (b + 1) * n_sel // nb, acc_h[b], grads)
    return _sum_blocks(acc_h.reshape((nb, -1))).reshape((q, q)), grads, acc_e.sum(), acc_n.sum()


# --------------------------------------------------------------------------- python wrappers
def _mapping(a):
    """``(mmap, byte offset of a's first element in it)`` of a read-only memory-mapped ``a``
    (``np.load(..., mmap_mode="r")``, or a view of one); None for an array in memory or a map
    that may hold writes (``mmap_mode="c"``: dropping its pages would drop them)."""
    base = a
    while isinstance(base, np.ndarray) and not isinstance(base, np.memmap):
        base = base.base
    if not isinstance(base, np.memmap) or getattr(base, "mode", None) != "r":
        return None
    handle = getattr(base, "_mmap", None)
    if handle is None or not hasattr(handle, "madvise") or handle.closed:
        return None
    return handle, a.__array_interface__["data"][0] - np.frombuffer(handle, np.uint8).ctypes.data


def release_pages(a, rows=None) -> bool:
    """Drop the pages of a memory-mapped ``a`` (``np.load(..., mmap_mode="r")``, or a view of
    one) from this process's resident memory, all of them or those of ``rows = (start, stop)``
    (whole pages: a row sharing one with them is mapped back in when read). They stay in the page
    cache, and reading ``a`` again maps them back in (a minor fault, no disk). For an input the
    fit no longer reads (the lumitexels' ``r`` once copied with its censoring column: 0.7 GB at
    2048^2) and for the sample rows a pass has read (:func:`release_samples`). Returns whether
    there was a mapping to release (an in-memory array: nothing done)."""
    found = _mapping(a)
    if found is None:
        return False
    handle, offset = found
    try:
        if rows is None:
            handle.madvise(mmap.MADV_DONTNEED)
        else:
            row_bytes = a.strides[0]
            lo = (offset + int(rows[0]) * row_bytes) // mmap.PAGESIZE * mmap.PAGESIZE
            hi = min(-(-(offset + int(rows[1]) * row_bytes) // mmap.PAGESIZE) * mmap.PAGESIZE, len(handle))
            if hi > lo:
                handle.madvise(mmap.MADV_DONTNEED, lo, hi - lo)
    except (OSError, ValueError):  # a platform without it: keep the pages
        return False
    return True


def release_samples(offsets, sel, *arrays) -> None:
    """After a pass that read the samples of the lumitexels ``sel`` (None = all) once:
    drop those sample rows of every memory-mapped array in ``arrays`` from the resident set
    (:func:`release_pages`). The fit's passes over every sample then hold one chunk of the mapped
    lumitexel arrays in memory, not all of them (issue 19: 2.4 GB of the 2048^2 fit's peak
    were mapped sample pages that no step read again before the next pass)."""
    if sel is not None and len(sel) == 0:
        return
    first, last = (0, len(offsets) - 2) if sel is None else (int(np.min(sel)), int(np.max(sel)))
    rows = (int(offsets[first]), int(offsets[last + 1]))
    for a in arrays:
        release_pages(a, rows)


#: Lumitexels of one piece of a pass over the samples (:func:`sample_passes`): ~2 M samples, so
#: ~80 MB of mapped sample pages resident at a time.
PASS_CHUNK = 1 << 18


def sample_passes(offsets, sel, *arrays, size: int = PASS_CHUNK):
    """Consecutive slices of ``sel (n,)`` of at most ``size``, for a kernel whose output is per
    lumitexel and that reads each one's samples once: after each slice has been used, the
    mapped sample rows of ``arrays`` it read are released (:func:`release_samples`), so the pass
    holds one slice of them resident, not the whole object. Nothing for ``n = 0``."""
    for lo in range(0, len(sel), size):
        piece = slice(lo, min(lo + size, len(sel)))
        yield piece
        release_samples(offsets, sel[piece], *arrays)


def gather_samples(offsets, u, v, r, rows, chunk: int | None = None):
    """The samples of lumitexels ``rows`` (sorted) as arrays of their own: (offsets, u, v, r).

    Gathered one :func:`sample_passes` slice at a time, whose mapped sample pages are
    released after it: a thinned copy's rows are spread over the whole object, so one gather
    made every mapped sample page resident at once (+2.1 GB at 2048², the fit stage's peak).
    ``chunk``: lumitexels per slice (default :data:`PASS_CHUNK`).
    """
    counts = offsets[rows + 1] - offsets[rows]
    sub_offsets = _offsets(np.concatenate([[0], np.cumsum(counts)]))
    dtype = u.dtype if u.dtype in (np.float32, np.float64) else np.float32
    copies = [np.empty((int(sub_offsets[-1]),) + a.shape[1:], dtype) for a in (u, v, r)]
    for piece in sample_passes(offsets, rows, u, v, r, size=chunk or PASS_CHUNK):
        take = sample_rows(offsets, rows[piece])
        lo, hi = int(sub_offsets[piece.start]), int(sub_offsets[piece.stop])
        for copy, source in zip(copies, (u, v, r)):
            copy[lo:hi] = source[take]
    return (sub_offsets, *_arrays(*copies))


def compact_selection(offsets, u, v, r, sel):
    """The samples of the lumitexels ``sel`` as a table of their own, for a fit that reads them
    tens of times: ``(offsets, u, v, r, arange(n))`` (:func:`gather_samples`), or the inputs as
    they are when ``sel`` is not a strictly increasing subset holding at most half the samples.

    A cluster's members are spread over the whole table: read in place, each of a fit's
    evaluations walked a 2 GB mapped table at 2048² (and left all of it resident, 2.2 GB of
    the fit stage's peak); the copy is a few MB. The samples keep their order, so every sum,
    and the fit, is the same.
    """
    sel = np.asarray(sel, dtype=np.int64)
    if len(sel) == 0 or len(sel) == len(offsets) - 1 or np.any(np.diff(sel) <= 0):
        return offsets, u, v, r, sel
    if 2 * sample_count(offsets, sel) > int(offsets[-1]):
        return offsets, u, v, r, sel
    return (*gather_samples(offsets, u, v, r, sel), np.arange(len(sel), dtype=np.int64))


def readonly(a: np.ndarray) -> np.ndarray:
    """A read-only view of ``a`` (no copy): how the kernels take the sample data.

    numba compiles a kernel once per argument type, and an array's writeable flag is part of
    its type. The fit stage's lumitexel arrays are memory-mapped read-only; arrays derived in
    memory (:func:`split_by_shot`, held-out folds) are writeable. Without one convention every
    kernel that sees both was compiled twice: half the fit's compile time on a fresh clone.
    """
    view = a.view()
    view.flags.writeable = False
    return view


def _arrays(u, v, r):
    """``u, v, r`` as C-contiguous, read-only (:func:`readonly`) arrays of one float dtype."""
    u = np.ascontiguousarray(u)
    if u.dtype not in (np.float32, np.float64):
        u = u.astype(np.float32)
    return readonly(u), readonly(np.ascontiguousarray(v, dtype=u.dtype)), readonly(np.ascontiguousarray(r, dtype=u.dtype))


def _offsets(offsets) -> np.ndarray:
    """``offsets`` as a C-contiguous, read-only (:func:`readonly`) int64 array."""
    return readonly(np.ascontiguousarray(offsets, dtype=np.int64))


def split_by_shot(offsets, u, v, r, sample_shot, folds: int, fold: int = 0):
    """Split every lumitexel's samples into kept and held-out shots (``shot % folds == fold``).

    Parameters
    ----------
    offsets : (L+1,) int64; u, v, r : (S, ...) arrays; sample_shot : (S,) int.

    Returns
    -------
    kept, held : each ``(offsets (L+1,), u, v, r)`` over the same L lumitexels, or None when
        one side would have no samples at all.
    """
    sample_shot = np.asarray(sample_shot)
    if len(sample_shot) != offsets[-1]:
        raise ValueError(f"sample_shot has {len(sample_shot)} entries for {offsets[-1]} samples")
    held = (sample_shot % folds) == fold
    lumitexel = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))
    parts = []
    for mask in (~held, held):
        if not mask.any():
            return None
        counts = np.bincount(lumitexel[mask], minlength=len(offsets) - 1)
        part_offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        parts.append((_offsets(part_offsets), *_arrays(u[mask], v[mask], r[mask])))
    return parts[0], parts[1]


def with_censored(r, censored):
    """``r`` (S, 3) with the censoring flag as a fourth column (see the module docstring).

    Returns ``r`` itself when ``censored`` is None or flags nothing, so uncensored data take
    exactly the old paths.
    """
    if censored is None:
        return r
    censored = np.asarray(censored).astype(bool).ravel()
    if len(censored) != len(r):
        raise ValueError(f"censored has {len(censored)} rows, r has {len(r)}")
    if not censored.any():
        return r
    r = np.asarray(r)
    dtype = r.dtype if r.dtype in (np.float32, np.float64) else np.float32
    out = np.empty((len(r), 4), dtype=dtype)
    out[:, :3] = r[:, :3]
    out[:, 3] = censored
    return out


def uncensored_count(offsets, r, sel=None) -> int:
    """Samples of the lumitexels ``sel`` (None = all) that are not censored."""
    total = sample_count(offsets, sel)
    if np.shape(r)[1] <= 3 or total == 0:
        return total
    flag = np.asarray(r)[:, 3] != 0
    if sel is None:
        return total - int(flag[:int(offsets[-1])].sum())
    return total - int(flag[sample_rows(offsets, sel)].sum())


def combo_objective(params, t, offsets, u, v, r, sel=None, intensity_weight=DEFAULT_INTENSITY_WEIGHT,
                    want_grad=True):
    """Weighted SSE of a per-lumitexel non-negative combination of BRDFs, with gradient.

    Parameters
    ----------
    params : (m, 3, P) the BRDFs
    t : (n_sel, m) weights per selected lumitexel (a single BRDF fit uses m = 1, t = 1)
    offsets : (L+1,) int64; u, v, r : (S, 3)
    sel : (n_sel,) int64 lumitexel indices, None = all

    Returns
    -------
    sse : float, sum over samples of Delta^T M Delta
    grad : (m, 3, P) float64, d sse / d params
    count : int, number of samples
    """
    sel = _sel(offsets, sel)
    u, v, r = _arrays(u, v, r)
    p = np.ascontiguousarray(params, dtype=np.float64)
    t = np.ascontiguousarray(t, dtype=np.float64)
    with threads_for(sample_count(offsets, sel) * p.shape[0]):
        sse, grad, count = _combo_kernel(p, t, sel, offsets, u, v, r, error_matrix(intensity_weight),
                                         want_grad)
    return float(sse), grad, int(count)


def lumitexel_errors(params, offsets, u, v, r, sel=None, intensity_weight=DEFAULT_INTENSITY_WEIGHT,
                     chunk: int = 1 << 20) -> np.ndarray:
    """Seed eq. 1: mean weighted error of every selected lumitexel under each BRDF.

    Parameters
    ----------
    params : (C, 3, P) or (3, P)
    sel : (n_sel,) int64 or None (all lumitexels)

    Returns
    -------
    errors : (n_sel, C) float32 (0 for lumitexels without samples)
    """
    return _per_lumitexel(_lumitexel_error_kernel, params, offsets, u, v, r, sel, intensity_weight, chunk)


def best_brdfs(params, offsets, u, v, r, sel=None, intensity_weight=DEFAULT_INTENSITY_WEIGHT,
               chunk: int = 1 << 20) -> tuple[np.ndarray, np.ndarray]:
    """The BRDF that fits each selected lumitexel best (seed eq. 5) and its error: exactly
    ``argmin`` and ``min`` over axis 1 of :func:`lumitexel_errors`, at a fraction of its work
    (a BRDF stops at the sample where its running error passes the best one's).

    Parameters
    ----------
    params : (C, 3, P) or (3, P); sel : (n_sel,) int64 or None (all lumitexels)

    Returns
    -------
    best : (n_sel,) int32, the first of equal errors (0 for lumitexels without samples);
    error : (n_sel,) float32, its mean weighted error (0 without samples)
    """
    mat = error_matrix(intensity_weight)
    if not np.linalg.eigvalsh(mat).min() > 1e-6 * np.abs(mat).max():  # a term could round below 0
        errors = lumitexel_errors(params, offsets, u, v, r, sel, intensity_weight, chunk)
        return np.argmin(errors, axis=1).astype(np.int32), errors.min(axis=1, initial=np.inf)
    sel = _sel(offsets, sel)
    u, v, r = _arrays(u, v, r)
    p = np.ascontiguousarray(params, dtype=np.float64)
    if p.ndim == 2:
        p = p[None]
    best, error = np.zeros(len(sel), np.int32), np.zeros(len(sel), np.float32)
    with threads_for(sample_count(offsets, sel) * p.shape[0]):
        for piece in sample_passes(offsets, sel, u, v, r, size=chunk):
            _best_brdf_kernel(p, sel[piece], offsets, u, v, r, mat, best[piece], error[piece])
    return best, error


def own_errors(params, assignment, offsets, u, v, r, intensity_weight=DEFAULT_INTENSITY_WEIGHT) -> np.ndarray:
    """:func:`lumitexel_errors` of every lumitexel under its own BRDF only, ``params[assignment]``.

    Parameters
    ----------
    params : (C, 3, P); assignment : (L,) int, the BRDF of each lumitexel.

    Returns
    -------
    (L,) float32, the same values as ``lumitexel_errors(params, ...)[arange(L), assignment]``
    at 1/C of the work.
    """
    assignment = np.asarray(assignment)
    out = np.zeros(len(assignment), np.float32)
    for k in np.unique(assignment):
        rows = np.flatnonzero(assignment == k)
        out[rows] = lumitexel_errors(np.asarray(params)[k], offsets, u, v, r, rows, intensity_weight)[:, 0]
    return out


def _per_lumitexel(kernel, params, offsets, u, v, r, sel, intensity_weight, chunk, *extra):
    """Run a per-(lumitexel, BRDF) error ``kernel(p, sel, offsets, u, v, r, mat, *extra, out)``
    over ``sel`` in chunks (they bound the float32 output; the kernel streams the samples)."""
    sel = _sel(offsets, sel)
    u, v, r = _arrays(u, v, r)
    p = np.ascontiguousarray(params, dtype=np.float64)
    if p.ndim == 2:
        p = p[None]
    mat = error_matrix(intensity_weight)
    out = np.empty((len(sel), p.shape[0]), dtype=np.float32)
    with threads_for(sample_count(offsets, sel) * p.shape[0]):
        for piece in sample_passes(offsets, sel, u, v, r, size=chunk):
            kernel(p, sel[piece], offsets, u, v, r, mat, *extra, out[piece])
    return out


def free_diffuse_errors(params, offsets, u, v, r, lo: float, hi: float, sel=None,
                        intensity_weight=DEFAULT_INTENSITY_WEIGHT) -> np.ndarray:
    """:func:`lumitexel_errors` with each BRDF's diffuse term scaled by the factor in
    ``[lo, hi]`` that fits each lumitexel best (albedo varies inside a material).

    The error is quadratic in the factor, so its best value is exact from three sums per
    lumitexel and BRDF, in one pass (a grid of factors would take one pass per factor). Censored
    samples count one-sided at factor 1.

    Returns
    -------
    errors : (n_sel, C) float32, means over each lumitexel's samples (0 without samples)
    """
    total, _ = width_terms(params, offsets, u, v, r, lo, hi, sel=sel, intensity_weight=intensity_weight)
    counts = np.diff(offsets)[_sel(offsets, sel)]
    return (total / np.maximum(counts, 1)[:, None]).astype(np.float32)


def width_terms(params, offsets, u, v, r, lo: float, hi: float, width_scales=(1.0,), scaled=None, sel=None,
                intensity_weight=DEFAULT_INTENSITY_WEIGHT):
    """Summed free-diffuse errors over lobe widths, and lobe evidence, of every lumitexel and BRDF.

    Parameters
    ----------
    params : (C, 3, P) float; offsets, u, v, r : the samples (``r`` may carry the censoring column).
    lo, hi : range of the diffuse factor (see :func:`free_diffuse_errors`).
    width_scales : factors of the lobe exponents tried (clipped to the exponent range); 1 (the
        BRDF's own) is always tried.
    scaled : (C,) bool, which BRDFs try the other widths (None: all).
    sel : (n_sel,) int64 lumitexels, None = all.

    Returns
    -------
    total : (n_sel, C) float64, the least over factor and width of the summed weighted error;
    probed : (n_sel, C) bool, a sample of the lumitexel has a lobe value (over channels and
        lobes, own widths) of at least the BRDF's diffuse value.
    """
    sel = _sel(offsets, sel)
    u, v, r = _arrays(u, v, r)
    p = np.ascontiguousarray(params, dtype=np.float64)
    scales = (1.0,) + tuple(x for x in width_scales if x != 1.0)  # the own width first
    exponents = np.stack([p[:, :, 3::3] if x == 1.0 else np.clip(p[:, :, 3::3] * x, lf.N_MIN, lf.N_MAX)
                          for x in scales], axis=1)  # (C, W, 3, K)
    scaled = np.ones(len(p), np.bool_) if scaled is None else np.ascontiguousarray(scaled, np.bool_)
    total = np.zeros((len(sel), len(p)))
    probed = np.zeros((len(sel), len(p)), np.bool_)
    exponents, negligible = np.ascontiguousarray(exponents), negligible_bases(exponents, scaled)
    with threads_for(sample_count(offsets, sel) * len(p)):
        for piece in sample_passes(offsets, sel, u, v, r):
            _width_terms_kernel(p, scaled, exponents, negligible, sel[piece], offsets, u, v, r,
                                error_matrix(intensity_weight), float(lo), float(hi), total[piece], probed[piece])
    return total, probed


#: A lobe value below ``exp(NEGLIGIBLE_LOG)`` (~1e-26) adds nothing a double can hold to a
#: data term of a material that reflects light at all (:func:`negligible_bases`).
NEGLIGIBLE_LOG = -60.0


def negligible_bases(exponents, scaled) -> np.ndarray:
    """``(C, 3, K)`` float64: the lobe base ``C_xy dxy + C_z dz`` at and below which every width of
    lobe ``(k, c, i)`` in ``exponents (C, W, 3, K)`` is below ``exp(NEGLIGIBLE_LOG)`` (the widest
    width decides; only the own width where ``scaled[k]`` is false). Most samples of a sharp lobe
    are there: the labels' data terms took 47 % of the labels at 2048² before this (the same
    values on 1 M lumitexels there). The skip is this kernel's own: taking such values as 0 in
    every evaluation (``lafortune``) was measured too and refused, as it changed merl_gourd's
    fit (relighting 1.22 -> 1.44, |M| = 4 1.08 -> 1.38; not traced further: exact zeros meet
    the fit's tests of lobes against 0) while speeding the per-lumitexel errors 1.9x."""
    widest = np.where(np.asarray(scaled)[:, None, None], exponents.min(axis=1), exponents[:, 0])
    return np.exp(NEGLIGIBLE_LOG / np.maximum(widest, 1e-300))


def parameter_covariance(params, offsets, u, v, r, sel=None, intensity_weight=DEFAULT_INTENSITY_WEIGHT):
    """Gauss-Newton parameter covariance ``(J^T M J)^-1 sigma^2`` of a fitted BRDF.

    ``sigma^2 = SSE / (n_residuals - n_params)``; parameters that the data do not constrain
    (e.g. a lobe with zero base everywhere) get a pseudo-inverse (zero variance) instead of inf.

    Returns
    -------
    cov : (3P, 3P) float64, row-major over the (3, P) layout
    extras : dict with ``gn`` (J^T M J), ``grads`` (n_sel, 3P) per-lumitexel SSE gradients, ``sigma2``
    """
    sel = _sel(offsets, sel)
    u, v, r = _arrays(u, v, r)
    p = np.ascontiguousarray(params, dtype=np.float64)
    with threads_for(sample_count(offsets, sel) * 4):
        h, grads, sse, count = _gn_kernel(p, sel, offsets, u, v, r, error_matrix(intensity_weight))
    dof = max(3.0 * count - p.size, 1.0)
    sigma2 = sse / dof
    cov = np.linalg.pinv(h, rcond=1e-12, hermitian=True) * sigma2
    return cov, {"gn": h, "grads": grads, "sigma2": sigma2, "sse": sse, "count": count}


# --------------------------------------------------------------------------- optimiser
def _to_internal(params):
    x = np.array(params, dtype=np.float64)
    x[..., 3::3] = np.log(np.clip(x[..., 3::3], lf.N_MIN, lf.N_MAX))
    return x


def _from_internal(x):
    p = np.array(x, dtype=np.float64)
    p[..., 3::3] = np.exp(p[..., 3::3])
    return p


def _internal_bounds(shape):
    k = (shape[-1] - 1) // 3
    lb = _to_internal(np.broadcast_to(lf.lower_bounds(k), shape))
    ub = _to_internal(np.broadcast_to(lf.upper_bounds(k), shape))
    return lb, ub


def make_feasible(params) -> np.ndarray:
    """Clip to the box and shrink lobe bases until the energy bound holds; (..., 3, P) float64."""
    p = np.array(params, dtype=np.float64)
    k = (p.shape[-1] - 1) // 3
    p = np.clip(p, lf.lower_bounds(k), lf.upper_bounds(k))
    n = p[..., 3::3]
    # largest admissible base c for exponent n: n log c = log(n + 2) + log(E_max / 2 pi)
    c_max = np.exp((np.log(n + 2.0) + math.log(lf.LOBE_ENERGY_MAX / (2 * math.pi))) / n) * (1 - 1e-9)
    for col in (1, 2):
        p[..., col::3] = np.clip(p[..., col::3], -c_max, c_max)
    return p


#: nlopt's generic failure (SLSQP: "positive directional derivative for linesearch", "more
#: than 3n iterations in LSQ subproblem"). nlopt 2.11 raises it as ``nlopt.runtime_error``,
#: which is not a subclass of the builtin RuntimeError.
_NLOPT_FAILURE = getattr(nlopt, "runtime_error", RuntimeError)


def minimize_brdfs(objective, params0, maxeval=200, ftol_rel=1e-7, xtol_rel=1e-7, hessian=None):
    """Minimise ``objective(params) -> (value, grad)`` over m BRDFs with nlopt LD_SLSQP.

    Parameters
    ----------
    objective : callable, params (m, 3, P) float64 -> (float, (m, 3, P) gradient)
    params0 : (m, 3, P) start (made feasible first)
    hessian : (n, n) or None, n = m 3 P: an approximate Hessian of the objective in internal
        coordinates (log N), e.g. Gauss-Newton ``2 J^T M J``. The optimiser then works on
        whitened variables ``y`` with ``x = x0 + L^-T y``, ``H = L L^T``: the objective's
        curvature is ~identity there, so SLSQP's BFGS (which starts from identity) takes
        Gauss-Newton-like steps from the first iteration instead of spending dozens of
        evaluations learning the strongly correlated (Cxy, Cz, N) curvature. The box bounds
        become linear inequality constraints in y, which SLSQP's line search may cross far
        (beyond log N = 709 on a few samples: N = exp(log N) overflowed). The objective and
        the energy constraint are therefore functions of the nearest point of the box (their
        gradients are those of that composition), the objective plus a quadratic of the
        excess over the box (the Hessian's diagonal as curvature) that leads the search back.

    Returns
    -------
    params : (m, 3, P) float64, the best feasible point evaluated
    value : float, its objective
    evaluations : int
    """
    p0 = make_feasible(params0)
    shape = p0.shape
    n = p0.size
    lb, ub = (b.ravel() for b in _internal_bounds(shape))
    x0 = np.clip(_to_internal(p0).ravel(), lb, ub)
    val0, _ = objective(_from_internal(x0.reshape(shape)))
    fscale = 1.0 / max(val0, 1e-300)  # O(1) objective: SLSQP's tolerances like that
    if hessian is None:
        amat = None
    else:
        h = np.asarray(hessian, dtype=np.float64) * fscale
        h = 0.5 * (h + h.T)
        ridge = 1e-8 * max(float(np.trace(h)) / n, 1e-300)
        try:
            chol = np.linalg.cholesky(h + ridge * np.eye(n))
            amat = np.linalg.solve(chol.T, np.eye(n))  # L^-T
        except np.linalg.LinAlgError:
            amat = None
    best = {"y": np.zeros(n), "f": val0, "n": 1}
    # Curvature of the penalty on the excess over the box (scaled units, internal coordinates).
    outside_curvature = np.ones(n) if amat is None else np.maximum(np.diag(h), np.trace(h) / n)

    def to_x(y):
        return x0 + (amat @ y if amat is not None else y)

    def in_box(y):
        """x, its excess over the box (x - the nearest point of the box), the parameters there."""
        x = to_x(y)
        nearest = np.clip(x, lb, ub)
        return x, x - nearest, _from_internal(nearest.reshape(shape))

    def feasible(p):
        g, _ = lf.energy_constraint(p.reshape((-1,) + shape[-2:]), log_n=True)
        return bool(np.all(g <= 1e-7))

    def f(y, grad):
        _, excess, p = in_box(y)
        val, g = objective(p)
        best["n"] += 1
        outside = bool(excess.any())
        if val < best["f"] and not outside and np.all(np.isfinite(g)) and feasible(p):
            best["f"], best["y"] = val, y.copy()
        gi = np.array(g, dtype=np.float64)
        gi[..., 3::3] *= p[..., 3::3]  # d/d log N = N d/dN
        gi = gi.ravel() * fscale
        value = val * fscale
        if outside:  # f(nearest point of the box) + penalty (see the docstring)
            value += 0.5 * outside_curvature @ excess ** 2
            gi = np.where(excess != 0, outside_curvature * excess, gi)
        if grad.size:
            grad[:] = amat.T @ gi if amat is not None else gi
        return float(value)

    def cons(result, y, grad):
        x, excess, p = in_box(y)
        g, dg = lf.energy_constraint(p.reshape((-1,) + shape[-2:]), log_n=True)
        if excess.any():
            dg = np.where((excess != 0)[None, :], 0.0, dg)  # g does not change along a clipped coordinate
        if amat is None:
            result[:] = g
            if grad.size:
                grad[:] = dg
            return
        result[:] = np.concatenate([g, x - ub, lb - x])
        if grad.size:
            grad[:] = np.concatenate([dg @ amat, amat, -amat])

    opt = nlopt.opt(nlopt.LD_SLSQP, n)
    if amat is None:
        opt.set_lower_bounds(lb - x0)
        opt.set_upper_bounds(ub - x0)
    ncons = int(np.prod(shape[:-1])) * ((shape[-1] - 1) // 3) * 2 + (0 if amat is None else 2 * n)
    if ncons:
        opt.add_inequality_mconstraint(cons, np.full(ncons, 1e-9))
    opt.set_min_objective(f)
    opt.set_ftol_rel(ftol_rel)
    opt.set_xtol_rel(xtol_rel)
    opt.set_maxeval(int(maxeval))
    try:  # without a Hessian y = x - x0, so both paths share to_x
        opt.optimize(np.zeros(n))
    except (nlopt.RoundoffLimited, ValueError, RuntimeError, _NLOPT_FAILURE):
        pass  # SLSQP gives up (round-off, a failed line search); the best feasible point seen is still valid
    return _from_internal(to_x(best["y"]).reshape(shape)), float(best["f"]), best["n"]


def gn_hessian(params, offsets, u, v, r, sel, intensity_weight=DEFAULT_INTENSITY_WEIGHT):
    """Gauss-Newton Hessian ``2 D J^T M J D`` of the SSE in internal coordinates (D: dx/dlogN).

    Parameters
    ----------
    params : (3, P)

    Returns
    -------
    h : (3P, 3P) float64
    """
    p = make_feasible(params)
    with threads_for(sample_count(offsets, sel) * 4):
        h, _, _, _ = _gn_kernel(p, sel, offsets, u, v, r, error_matrix(intensity_weight))
    d = np.ones_like(p)
    d[:, 3::3] = p[:, 3::3]
    d = d.ravel()
    return 2.0 * h * np.outer(d, d)


# --------------------------------------------------------------------------- single-BRDF fits
@dataclass
class BrdfFit:
    """Result of :func:`fit_brdf`."""

    params: np.ndarray
    """(3, P) float64 fitted parameters."""
    error: float
    """Mean weighted error per sample (eq. 1 averaged over all samples of the fit)."""
    samples: int
    """Number of samples used."""
    evaluations: int
    """Objective evaluations spent."""


def initial_guesses(offsets, u, v, r, sel, lobes: int = 1, max_rows: int = 200_000, seed: int = 0):
    """Data-driven starts: rho_d from a low percentile of ``r / u_z``; lobes for several exponents.

    The lobe height per exponent is matched to the 99.5th percentile of the excess over rho_d,
    the base shrunk to satisfy the energy bound. Multi-lobe starts put the extra lobes at
    N/5 and 5N of the first with a quarter of its height.

    Returns
    -------
    starts : list of (3, 1 + 3 lobes) float64
    """
    rows = sample_rows(offsets, _sel(offsets, sel))
    if len(rows) > max_rows:  # percentiles on a fixed random subset are enough
        rows = np.sort(np.random.default_rng(seed).choice(rows, max_rows, replace=False))
    if len(rows) == 0:
        rho = np.full(3, 0.05)
        peak = np.full(3, 0.1)
    else:
        q = r[rows, :3].astype(np.float64) / np.maximum(u[rows, 2:3].astype(np.float64), 1e-3)
        rho = np.clip(np.percentile(q, 25, axis=0), 1e-4, lf.RHO_D_MAX)
        peak = np.maximum(np.percentile(q - rho, 99.5, axis=0), 1e-3)
    starts = []
    for n in EXPONENT_STARTS:
        lobes_rows = []
        for i in range(lobes):
            ni = n * (1.0 if i == 0 else (0.2 if i % 2 else 5.0) ** ((i + 1) // 2))
            hi = peak * (1.0 if i == 0 else 0.25)
            c = np.clip(hi ** (1.0 / max(ni, 1.0)), 0.05, lf.C_MAX)
            lobes_rows.append(np.stack([-c, c, np.full(3, np.clip(ni, lf.N_MIN, lf.N_MAX))], axis=1))
        p = np.concatenate([rho[:, None]] + lobes_rows, axis=1)
        starts.append(make_feasible(p))
    return starts


def fit_brdf(offsets, u, v, r, sel=None, lobes: int = 1, init=None,
             intensity_weight: float = DEFAULT_INTENSITY_WEIGHT, maxeval: int = 200,
             start_evals: int = 25, seed: int = 0, precondition: bool = True,
             revive_dead_lobes: bool = False) -> BrdfFit:
    """Fit one Lafortune BRDF to the samples of the lumitexels ``sel`` (seed 5.2).

    Parameters
    ----------
    offsets : (L+1,) int64; u, v, r : (S, 3) float32
    sel : (n_sel,) int64 lumitexel indices or None (all)
    lobes : int, K
    init : (3, P) or list of (3, P) starts; None = :func:`initial_guesses`. With several
        starts each is run for ``start_evals`` evaluations, then the best continues.
    revive_dead_lobes : bool, a start with a lobe dead in one channel and alive in another
        also tries the live lobe in every channel (:func:`shared_lobe_start`).
    maxeval : int, evaluations of the final run
    precondition : bool, whiten with the Gauss-Newton Hessian at the start (see
        :func:`minimize_brdfs`)

    Returns
    -------
    BrdfFit
    """
    offsets, u, v, r, sel = compact_selection(offsets, u, v, r, _sel(offsets, sel))
    u, v, r = _arrays(u, v, r)
    mat = error_matrix(intensity_weight)
    ones = np.ones((len(sel), 1))

    def objective(p):
        sse, g, _ = _combo_kernel(p, ones, sel, offsets, u, v, r, mat, True)
        return sse, g

    if init is None:
        starts = initial_guesses(offsets, u, v, r, sel, lobes, seed=seed)
    elif isinstance(init, (list, tuple)):
        starts = [np.asarray(s, dtype=np.float64) for s in init]
    else:
        starts = [np.asarray(init, dtype=np.float64)]
    if revive_dead_lobes:
        starts += [shared_lobe_start(s) for s in starts if has_dead_channel_lobe(s)]
    evals = 0
    if len(sel) == 0:
        return BrdfFit(params=make_feasible(starts[0]), error=0.0, samples=0, evaluations=0)

    def run(start, budget):
        h = gn_hessian(start, offsets, u, v, r, sel, intensity_weight) if precondition else None
        return minimize_brdfs(objective, start[None], maxeval=budget, hessian=h)

    with threads_for(sample_count(offsets, sel)):
        if len(starts) > 1:
            trials = []
            for s in starts:
                p, val, n = run(s, start_evals)
                trials.append((val, p[0]))
                evals += n
            start = min(trials, key=lambda t: t[0])[1]
        else:
            start = starts[0]
        p, val, n = run(start, maxeval)
    count = sample_count(offsets, sel)
    return BrdfFit(params=p[0], error=val / max(count, 1), samples=count, evaluations=evals + n)


def refit_labels(offsets, u, v, r, params, labels, lobes: int, size: int, maxeval: int, seed: int = 0,
                 intensity_weight: float = DEFAULT_INTENSITY_WEIGHT, revive_dead_lobes: bool = False) -> np.ndarray:
    """Refit every label's BRDF on up to ``size`` of its lumitexels (highlight-biased, seed
    ``seed + k`` for label k), starting from its current BRDF; a label without lumitexels keeps it.

    Parameters
    ----------
    params : (C, 3, P) float; labels : (L,) int, the label of every lumitexel.

    Returns
    -------
    (C, 3, P) float64 refitted BRDFs.
    """
    params = np.array(params, dtype=np.float64)
    for k in range(len(params)):  # per label (a handful)
        members = select_lumitexels(offsets, u, v, size, seed=seed + k, candidates=np.flatnonzero(labels == k))
        if len(members):
            params[k] = fit_brdf(offsets, u, v, r, members, lobes, init=params[k], intensity_weight=intensity_weight,
                                 maxeval=maxeval, revive_dead_lobes=revive_dead_lobes).params
    return params


#: A channel's lobe is dead when its energy is below this fraction of the strongest channel's:
#: far below any real colour of a highlight (gold's blue lobe is ~0.3 of its red).
DEAD_LOBE_RATIO = 1e-6


def has_dead_channel_lobe(params) -> bool:
    """Whether some lobe of ``params`` (3, P) is alive in one channel and dead in another
    (see :func:`shared_lobe_start`)."""
    p = np.asarray(params, dtype=np.float64)
    if p.ndim != 2 or lf.lobe_count(p) == 0:
        return False
    energy = lf.lobe_energy(p)
    strongest = energy.max(axis=0)
    return bool(np.any((strongest > 0) & (energy.min(axis=0) < DEAD_LOBE_RATIO * strongest)))


def shared_lobe_start(params) -> np.ndarray:
    """A start whose every channel carries the lobe of the channel where it is strongest.

    Each channel's lobe has parameters of its own, and a lobe that died in one channel early in
    a fit (its base below 0, or a huge N: zero value and zero gradient everywhere) never comes
    back: the channel then explains its highlight with diffuse, a blotch of the wrong colour
    under every new light (seen on red enamel: a red lobe and cyan diffuse). Restarting from the
    live lobe copied to all channels lets the fit decide per channel again.

    Parameters
    ----------
    params : (3, P) float.

    Returns
    -------
    (3, P) float64, feasible.
    """
    p = np.array(params, dtype=np.float64)
    energy = lf.lobe_energy(p)  # (3, K)
    for lobe in range(lf.lobe_count(p)):
        strongest = int(np.argmax(energy[:, lobe]))
        p[:, 1 + 3 * lobe:4 + 3 * lobe] = p[strongest, 1 + 3 * lobe:4 + 3 * lobe]
    return make_feasible(p)


def add_lobe(params, n_factor: float = 0.2, height: float = 0.25) -> np.ndarray:
    """Append a lobe to ``params`` (3, P): same direction as lobe 1, N * n_factor, scaled height."""
    p = np.asarray(params, dtype=np.float64)
    cxy, cz, n = p[:, 1], p[:, 2], p[:, 3]
    c = np.maximum(np.abs(cxy), cz)
    peak = np.exp(n * np.log(np.maximum(c, 1e-12))) * height
    n2 = np.clip(n * n_factor, lf.N_MIN, lf.N_MAX)
    c2 = np.clip(np.maximum(peak, 1e-4) ** (1.0 / n2), 0.05, lf.C_MAX)
    ratio_xy = np.where(c > 0, cxy / np.maximum(c, 1e-12), -1.0)
    ratio_z = np.where(c > 0, cz / np.maximum(c, 1e-12), 1.0)
    lobe = np.stack([ratio_xy * c2, ratio_z * c2, n2], axis=1)
    return make_feasible(np.concatenate([p, lobe], axis=1))


def strongest_lobe(params) -> np.ndarray:
    """``params`` (3, P) with only its lobe of the most energy (summed over channels): (3, 4)."""
    p = np.asarray(params, dtype=np.float64)
    lobe = int(np.argmax(lf.lobe_energy(p).sum(axis=0)))
    return np.concatenate([p[:, :1], p[:, 1 + 3 * lobe:4 + 3 * lobe]], axis=1)


#: Two lobes count as two only when their exponents differ by at least this factor (in the
#: channel where they carry the most energy): the labels' lobe widths span 2^-1/2 to 2^1/2
#: around one lobe, the roughness variation inside one material.
DISTINCT_LOBE_RATIO = 2.0


def distinct_lobes(params) -> bool:
    """Whether the lobes of ``params`` (3, P) are a sharp and a broad one, not one lobe split in two.

    A second lobe of nearly the same exponent lowers the training error of a cluster whose
    roughness varies (a blend of exponents) without being a second scale of reflection; with it
    the automatic projection becomes the texture one, which cannot pool a sparse material's
    highlights (measured on the blob: a gold cluster fitted N 71 + 90 relit at 0.144 against
    0.078 with one lobe). The exponents are compared in the channel with the most lobe energy.
    """
    p = np.asarray(params, dtype=np.float64)
    if lf.lobe_count(p) < 2:
        return True
    energy = lf.lobe_energy(p)  # (3, K)
    channel = int(np.argmax(energy.sum(axis=1)))
    exponents = p[channel, 3::3][energy[channel] > 0]
    return len(exponents) < 2 or float(exponents.max() / exponents.min()) >= DISTINCT_LOBE_RATIO


# --------------------------------------------------------------------------- selection (6.1)
@njit(parallel=prange_only(), cache=True, fastmath=False)
def _highlight_score(sel, offsets, u, v, exponent, out):
    for li in prange(sel.shape[0]):
        lum = sel[li]
        best = 0.0
        for s in range(offsets[lum], offsets[lum + 1]):
            b = -u[s, 0] * v[s, 0] - u[s, 1] * v[s, 1] + u[s, 2] * v[s, 2]
            if b > 0.0:
                val = b ** exponent
                if val > best:
                    best = val
        out[li] = best


def highlight_score(offsets, u, v, sel=None, exponent: float = 20.0) -> np.ndarray:
    """Likelihood that a lumitexel saw a highlight: max over samples of a broad mirror lobe.

    ``score = max_s max(0, -ux vx - uy vy + uz vz)^exponent`` (1 at the mirror configuration).

    Returns
    -------
    score : (n_sel,) float64 in [0, 1]
    """
    sel = _sel(offsets, sel)
    u, v, _ = _arrays(u, v, v)
    out = np.empty(len(sel))
    with threads_for(sample_count(offsets, sel)):
        for piece in sample_passes(offsets, sel, u, v):
            _highlight_score(sel[piece], offsets, u, v, float(exponent), out[piece])
    return out


def select_lumitexels(offsets, u, v, count: int, seed: int = 0, candidates=None,
                      baseline: float = 0.25) -> np.ndarray:
    """Seed 6.1: a random subset of lumitexels biased towards likely highlights.

    Weighted sampling without replacement with weight ``baseline + highlight_score`` (so
    diffuse-only lumitexels still take part), done deterministically in O(n) with
    exponential keys ``log(U) / w`` (Efraimidis-Spirakis). Lumitexels without samples are
    never selected.

    Parameters
    ----------
    count : int, subset size (all non-empty candidates if fewer)
    candidates : (n,) int64 lumitexel indices to choose from, None = all

    Returns
    -------
    sel : (<= count,) int64, sorted
    """
    cand = _sel(offsets, candidates)
    cand = cand[offsets[cand + 1] > offsets[cand]]
    if len(cand) <= count:
        return cand
    w = baseline + highlight_score(offsets, u, v, cand)
    rng = np.random.default_rng(seed)
    keys = np.log(rng.random(len(cand)).clip(1e-300)) / w
    pick = np.argpartition(-keys, count - 1)[:count]
    return np.sort(cand[pick])


# --------------------------------------------------------------------------- assigned errors
@njit(parallel=prange_only(), cache=True, fastmath=False)
def _assigned_kernel(basis, weights, cluster, sel, offsets, u, v, r, mat, out):
    """out[li] = sum over samples of lumitexel sel[li] of Delta^T M Delta, prediction
    ``sum_j weights[li, j] basis[cluster[li], j] u_z``."""
    nb = basis.shape[1]
    for li in prange(sel.shape[0]):
        lum = sel[li]
        p = basis[cluster[li]]
        e = 0.0
        for s in range(offsets[lum], offsets[lum + 1]):
            if _censored(r, s):  # the RMS figures are over uncensored samples
                continue
            dxy, dz = lf.direction_terms(u, v, s)
            d0 = -float(r[s, 0])
            d1 = -float(r[s, 1])
            d2 = -float(r[s, 2])
            for j in range(nb):
                w = float(weights[li, j])  # float64: float32 * float32 would round here
                if w == 0.0:
                    continue
                w *= float(u[s, 2])
                d0 += w * lf.brdf_value(p[j], 0, dxy, dz)
                d1 += w * lf.brdf_value(p[j], 1, dxy, dz)
                d2 += w * lf.brdf_value(p[j], 2, dxy, dz)
            e += (d0 * (mat[0, 0] * d0 + mat[0, 1] * d1 + mat[0, 2] * d2)
                  + d1 * (mat[1, 0] * d0 + mat[1, 1] * d1 + mat[1, 2] * d2)
                  + d2 * (mat[2, 0] * d0 + mat[2, 1] * d1 + mat[2, 2] * d2))
        out[li] = e


def assigned_sse(basis, weights, cluster, offsets, u, v, r, sel=None, intensity_weight: float = 1.0):
    """Per-lumitexel SSE of a projection onto per-cluster bases.

    Parameters
    ----------
    basis : (C, B, 3, P) per-cluster basis BRDFs (a plain clustering is B = 1)
    weights : (n_sel, B) non-negative weights (B = 1: all ones)
    cluster : (n_sel,) int cluster of each selected lumitexel
    sel : (n_sel,) int64 lumitexels (None = all)
    intensity_weight : s of eq. 1; the default 1 gives the plain RGB squared error used by the
        RMS figures

    Returns
    -------
    sse : (n_sel,) float64
    """
    sel = _sel(offsets, sel)
    u, v, r = _arrays(u, v, r)
    out = np.empty(len(sel))
    basis = np.ascontiguousarray(basis, dtype=np.float64)
    weights = np.ascontiguousarray(weights, dtype=np.float32)
    cluster = np.ascontiguousarray(cluster, dtype=np.int32)
    with threads_for(sample_count(offsets, sel) * np.shape(basis)[1]):
        for piece in sample_passes(offsets, sel, u, v, r):
            _assigned_kernel(basis, weights[piece], cluster[piece], sel[piece], offsets, u, v, r,
                             error_matrix(intensity_weight), out[piece])
    return out


def rms_of(sse_total: float, n_samples: int) -> float:
    """RMS over all samples and channels from a plain SSE: ``sqrt(SSE / (3 n))``."""
    return math.sqrt(sse_total / max(3 * n_samples, 1))


# --------------------------------------------------------------------------- combination GN
@njit(cache=True, fastmath=False)
def _combo_gn_block(params, t, sel, offsets, u, v, r, mat, lo, hi, acc):
    """The work of :func:`_combo_gn_kernel` for the selected lumitexels ``lo:hi``, added into
    ``acc`` (m3P, m3P)."""
    m, _, p = params.shape
    q = 3 * p
    nq = m * q
    jac = np.zeros((m, 3, p))
    row = np.zeros((3, nq))  # d pred_c / d params (flattened), per channel
    for li in range(lo, hi):
        lum = sel[li]
        for s in range(offsets[lum], offsets[lum + 1]):
            dxy, dz = lf.direction_terms(u, v, s)
            for c in range(3):
                for i in range(nq):
                    row[c, i] = 0.0
            pred0, pred1, pred2 = 0.0, 0.0, 0.0
            for j in range(m):
                tj = t[li, j]
                if tj == 0.0:
                    continue
                for c in range(3):
                    val = _jac_into(params, j, c, dxy, dz, u[s, 2], jac)
                    if c == 0:
                        pred0 += tj * val
                    elif c == 1:
                        pred1 += tj * val
                    else:
                        pred2 += tj * val
                    for k in range(p):
                        row[c, j * q + c * p + k] = tj * jac[j, c, k]
            if _censored(r, s):  # inactive one-sided residuals have no Jacobian
                for i in range(nq):
                    if pred0 >= r[s, 0]:
                        row[0, i] = 0.0
                    if pred1 >= r[s, 1]:
                        row[1, i] = 0.0
                    if pred2 >= r[s, 2]:
                        row[2, i] = 0.0
            for c in range(3):  # row[c] is non-zero only at channel-c parameters
                for c2 in range(3):
                    mc = mat[c, c2]
                    for j in range(m):
                        for k in range(p):
                            i = j * q + c * p + k
                            ri = row[c, i] * mc
                            if ri == 0.0:
                                continue
                            for j2 in range(m):
                                base = j2 * q + c2 * p
                                for k2 in range(p):
                                    acc[i, base + k2] += ri * row[c2, base + k2]


@njit(parallel=prange_only(), cache=True, fastmath=False)
def _combo_gn_kernel(params, t, sel, offsets, u, v, r, mat):
    """Gauss-Newton matrix of the combination ``sum_j t_j f_j u_z`` wrt all params, (m3P, m3P)."""
    m, _, p = params.shape
    nq = m * 3 * p
    n_sel = sel.shape[0]
    nb = min(_BLOCKS, max(n_sel, 1))
    acc = np.zeros((nb, nq, nq))
    for b in prange(nb):
        _combo_gn_block(params, t, sel, offsets, u, v, r, mat, b * n_sel // nb, (b + 1) * n_sel // nb, acc[b])
    return _sum_blocks(acc.reshape((nb, -1))).reshape((nq, nq))


def combo_hessian(params, t, offsets, u, v, r, sel, intensity_weight=DEFAULT_INTENSITY_WEIGHT):
    """Gauss-Newton Hessian ``2 D J^T M J D`` of a combination's SSE in internal coordinates.

    Parameters
    ----------
    params : (m, 3, P); t : (n_sel, m) weights; sel : (n_sel,) int64

    Returns
    -------
    h : (m 3 P, m 3 P) float64
    """
    sel = _sel(offsets, sel)
    u, v, r = _arrays(u, v, r)
    p = np.ascontiguousarray(params, dtype=np.float64)
    with threads_for(sample_count(offsets, sel) * p.size):
        h = _combo_gn_kernel(p, np.ascontiguousarray(t, dtype=np.float64), sel, offsets, u, v, r,
                             error_matrix(intensity_weight))
    d = np.ones_like(p)
    d[..., 3::3] = p[..., 3::3]
    d = d.ravel()
    return 2.0 * h * np.outer(d, d)
