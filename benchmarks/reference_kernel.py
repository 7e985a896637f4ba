"""A frozen copy of the fit objective with its gradient, as the product had it on 2026-12-24
(commit 35e38a3: ``fitting._combo_kernel`` with ``want_grad``, its helpers not inlined).

:func:`bench_scale.machine_reference` times this kernel to say how fast the shared VM is at
the hour a benchmark runs. It must never change: the product's own kernel got 1.3x faster when
its helpers were inlined (2026-12-25), and a reference that follows the product's code would
stop meaning the same thing across sessions (idle here: ~12 ms on one thread, ~6.1 ms on two).
Bit for bit the same arithmetic as the product's kernel, so its results are checked against it.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange
from numba.core.cpu import ParallelOptions

LOG_CLAMP = 300.0
BLOCKS = 64
#: ``pipeline.jit.prange_only()`` as it was: only the prange loop is parallel
PRANGE_ONLY = ParallelOptions(dict(prange=True, comprehension=False, reduction=False, inplace_binop=False,
                                   setitem=False, numpy=False, stencil=False, fusion=False))


@njit(cache=True, fastmath=False)
def _sum_blocks(acc):
    out = np.zeros(acc.shape[1])
    for b in range(acc.shape[0]):
        for i in range(acc.shape[1]):
            out[i] += acc[b, i]
    return out


@njit(cache=True, fastmath=False)
def _censored(r, s):
    return r.shape[1] > 3 and r[s, 3] != 0.0


@njit(cache=True, fastmath=False)
def _direction_terms(u, v, s):
    return float(u[s, 0]) * v[s, 0] + float(u[s, 1]) * v[s, 1], float(u[s, 2]) * v[s, 2]


@njit(cache=True, fastmath=False)
def _jac_into(params, j, c, dxy, dz, uz, jac):
    k = (params.shape[2] - 1) // 3
    val = params[j, c, 0]
    jac[j, c, 0] = uz
    for i in range(k):
        b = params[j, c, 1 + 3 * i] * dxy + params[j, c, 2 + 3 * i] * dz
        if b > 0.0:
            n = params[j, c, 3 + 3 * i]
            lb = math.log(b)
            e = n * lb
            if e > LOG_CLAMP:
                e = LOG_CLAMP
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
def _block(params, t, sel, offsets, u, v, r, mat, lo, hi, g):
    m, _, p = params.shape
    jac = np.zeros((m, 3, p))
    res = np.zeros(3)
    e = 0.0
    cnt = 0.0
    for li in range(lo, hi):
        lum = sel[li]
        for s in range(offsets[lum], offsets[lum + 1]):
            dxy, dz = _direction_terms(u, v, s)
            uz = u[s, 2]
            res[0] = -r[s, 0]
            res[1] = -r[s, 1]
            res[2] = -r[s, 2]
            for j in range(m):
                tj = t[li, j]
                if tj == 0.0:
                    continue
                for c in range(3):
                    res[c] += tj * _jac_into(params, j, c, dxy, dz, uz, jac)
            cens = _censored(r, s)
            if cens:
                for c in range(3):
                    if res[c] > 0.0:
                        res[c] = 0.0
            for c in range(3):
                w = mat[c, 0] * res[0] + mat[c, 1] * res[1] + mat[c, 2] * res[2]
                e += res[c] * w
                if not (cens and res[c] == 0.0):
                    for j in range(m):
                        tw = 2.0 * t[li, j] * w
                        if tw == 0.0:
                            continue
                        for q in range(p):
                            g[j, c, q] += tw * jac[j, c, q]
            cnt += 1.0
    return e, cnt


@njit(parallel=PRANGE_ONLY, cache=True, fastmath=False)
def objective_and_gradient(params, t, sel, offsets, u, v, r, mat):
    """(sse, grad (m, 3, P), sample count): ``fitting.combo_objective``'s figures."""
    m, _, p = params.shape
    n_sel = sel.shape[0]
    nb = min(BLOCKS, max(n_sel, 1))
    acc_e = np.zeros(nb)
    acc_n = np.zeros(nb)
    acc_g = np.zeros((nb, m, 3, p))
    for b in prange(nb):
        acc_e[b], acc_n[b] = _block(params, t, sel, offsets, u, v, r, mat,
                                    b * n_sel // nb, (b + 1) * n_sel // nb, acc_g[b])
    return acc_e.sum(), _sum_blocks(acc_g.reshape((nb, -1))).reshape((m, 3, p)), acc_n.sum()
