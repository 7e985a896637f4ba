"""Projection of lumitexels onto per-cluster basis BRDFs and PFA refinement (seed 7, 7.1).

Basis of a cluster (:func:`build_bases`), in this order, duplicates removed, at most
``basis_size`` BRDFs: the cluster's own BRDF; two variants of it with rho_d and N both scaled
by ``1 + delta`` and by ``1 - delta`` (they let a lumitexel be a bit brighter / glossier or
duller than its cluster); BRDFs of spatially neighbouring clusters (texels 4-adjacent in the
atlas, most shared edges first); then BRDFs of similar clusters (smallest parameter distance,
measured in the optimiser's normalised coordinates, log N for exponents).

Projection (eq. 7): per lumitexel non-negative weights t, one per basis BRDF and the same for
all channels, minimising ``sum_samples (sum_j t_j f_j u_z - r)^T M (...)`` with M the eq. 1
error matrix of :mod:`fitting`. Solved for all lumitexels at once in one numba kernel that
accumulates the m x m normal equations per lumitexel and runs Lawson-Hanson NNLS on them.
A lumitexel without samples gets weight 1 on its cluster's own BRDF (index 0), i.e. it is
rendered with the cluster BRDF.

PFA (eq. 8, :func:`refine_basis`): the m basis BRDFs of a cluster are optimised with nlopt
(SLSQP, same bounds as every fit), the lumitexels being re-projected inside every objective
evaluation; the gradient treats the NNLS weights as fixed (exact at the NNLS optimum by the
envelope theorem, because the weights minimise the same objective).
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from ..jit import prange_only
from . import fitting as ft
from . import lafortune as lf

_PROJECT_BLOCKS = 512


# --------------------------------------------------------------------------- NNLS
@njit(cache=True, fastmath=False, inline="always")
def _solve_passive(ata, atb, passive, m, z, a, b):
    """z = solution of ata[P, P] z_P = atb[P] (z = 0 off P), Gaussian elimination with pivoting.

    The passive set is walked through its flags, not gathered into an index array: that array
    was allocated on every call (a few per lumitexel), a heap allocation in the projection's
    innermost loop."""
    k = 0
    for row in range(m):
        z[row] = 0.0
        if passive[row]:
            b[k] = atb[row]
            i = 0
            for col in range(m):
                if passive[col]:
                    a[k, i] = ata[row, col]
                    i += 1
            a[k, k] += 1e-13 * ata[row, row] + 1e-300  # ridge against exactly singular sets
            k += 1
    for col in range(k):
        piv = col
        for i in range(col + 1, k):
            if abs(a[i, col]) > abs(a[piv, col]):
                piv = i
        if piv != col:
            for j in range(k):
                a[col, j], a[piv, j] = a[piv, j], a[col, j]
            b[col], b[piv] = b[piv], b[col]
        d = a[col, col]
        if d == 0.0:
            continue
        for i in range(col + 1, k):
            f = a[i, col] / d
            if f != 0.0:
                for j in range(col, k):
                    a[i, j] -= f * a[col, j]
                b[i] -= f * b[col]
    for i in range(k - 1, -1, -1):
        s = b[i]
        for j in range(i + 1, k):
            s -= a[i, j] * b[j]
        b[i] = s / a[i, i] if a[i, i] != 0.0 else 0.0
    i = 0
    for row in range(m):
        if passive[row]:
            z[row] = b[i]
            i += 1


@njit(cache=True, fastmath=False)
def nnls_normal(ata, atb, m, x, passive, z, w, a, b):
    """Lawson-Hanson NNLS on normal equations: min |A x - y|, x >= 0, from ata = A^T A, atb = A^T y.

    Works on the leading m x m block; x (out), passive, z, w, a, b are caller buffers (>= m).
    """
    scale = 0.0
    for j in range(m):
        x[j] = 0.0
        passive[j] = False
        scale = max(scale, abs(atb[j]))
    tol = 1e-12 * scale
    for _ in range(3 * m):
        for j in range(m):
            s = atb[j]
            for i in range(m):
                s -= ata[j, i] * x[i]
            w[j] = s
        best, jbest = tol, -1
        for j in range(m):
            if not passive[j] and w[j] > best:
                best, jbest = w[j], j
        if jbest < 0:
            break
        passive[jbest] = True
        for _inner in range(3 * m):
            _solve_passive(ata, atb, passive, m, z, a, b)
            ok = True
            for j in range(m):
                if passive[j] and z[j] <= 0.0:
                    ok = False
            if ok:
                for j in range(m):
                    x[j] = z[j]
                break
            alpha = 1.0
            for j in range(m):
                if passive[j] and z[j] <= 0.0:
                    den = x[j] - z[j]
                    al = x[j] / den if den > 0.0 else 0.0
                    if al < alpha:
                        alpha = al
            for j in range(m):
                x[j] += alpha * (z[j] - x[j])
                if passive[j] and x[j] <= 1e-15 * (1.0 + abs(z[j])):
                    passive[j] = False
                    x[j] = 0.0


@njit(parallel=prange_only(), cache=True, fastmath=False)
def _nnls_batch_kernel(ata, atb, out):
    n, m = atb.shape
    for i in prange(n):
        passive = np.zeros(m, np.bool_)
        z, w, b = np.zeros(m), np.zeros(m), np.zeros(m)
        a = np.zeros((m, m))
        nnls_normal(ata[i], atb[i], m, out[i], passive, z, w, a, b)


def nnls_batch(a, b) -> np.ndarray:
    """Batched non-negative least squares ``min |A_i x_i - b_i|, x_i >= 0``.

    Parameters
    ----------
    a : (n, rows, m) float
    b : (n, rows) float

    Returns
    -------
    x : (n, m) float64
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    ata = np.ascontiguousarray(np.einsum("nri,nrj->nij", a, a))
    atb = np.ascontiguousarray(np.einsum("nri,nr->ni", a, b))
    out = np.zeros(atb.shape)
    _nnls_batch_kernel(ata, atb, out)
    return out


# --------------------------------------------------------------------------- projection
@njit(cache=True, fastmath=False, inline="always")
def _censored_target(vals, r0, r1, r2, reference, m):
    """Eq. 7 target of a censored sample (its ``r`` a lower bound; see :mod:`fitting`).

    The projection is linear least squares, so the one-sided residual is linearised at the
    cluster BRDF, ``sum_j reference[j] vals[j]`` (``reference (B,)``: its weights in the basis,
    slot 0 alone where the basis starts with the cluster BRDF): the sample enters the normal
    equations only when that BRDF under-predicts the bound in some channel, with target
    ``max(bound, its prediction)`` per channel - an under-predicted channel is pulled up to the
    bound, an over-predicted one is held at the cluster's value (no pull down from a mere lower
    bound). Returns ``(t0, t1, t2, keep)``.
    """
    p0, p1, p2 = 0.0, 0.0, 0.0
    for j in range(m):
        p0 += reference[j] * vals[j, 0]
        p1 += reference[j] * vals[j, 1]
        p2 += reference[j] * vals[j, 2]
    keep = p0 < r0 or p1 < r1 or p2 < r2
    return max(r0, p0), max(r1, p1), max(r2, p2), keep


def _slot_zero_reference(n_clusters: int, bmax: int) -> np.ndarray:
    """``(C, B)`` reference weights of bases that start with the cluster BRDF: 1 on slot 0."""
    reference = np.zeros((n_clusters, bmax))
    reference[:, 0] = 1.0
    return reference


@njit(cache=True, fastmath=False)
def ridge_nnls(ata, atb, m, ridge, target, x, passive, z, w, a, b):
    """NNLS with a ridge pulling the weights towards ``target``, on normal equations (in place).

    The ridge of weight j is ``ridge[j]`` times the mean diagonal of ``ata``: relative to the
    lumitexel's own normal matrix, so it means the same for bright and dark texels. A few samples
    cannot pin m weights; without it a basis BRDF that is ~0 at every sampled direction gets an
    unbounded weight, which then explodes under new lights and views. ``ata``/``atb`` are modified.
    """
    add_ridge(ata, atb, m, ridge, target)
    nnls_normal(ata, atb, m, x, passive, z, w, a, b)


@njit(cache=True, fastmath=False)
def add_ridge(ata, atb, m, ridge, target) -> float:
    """Add the relative ridge of :func:`ridge_nnls` to ``ata``/``atb`` in place; returns the
    mean-diagonal scale it used (the trace of the data's ``ata``)."""
    trace = 0.0
    for j in range(m):
        trace += ata[j, j]
    for j in range(m):
        reg = trace * (ridge[j] / m)
        ata[j, j] += reg
        atb[j] += reg * target[j]
    return trace


@njit(parallel=prange_only(), cache=True, fastmath=False)
def _project_kernel(basis, nbasis, cluster, sel, offsets, u, v, r, mat, ridge, out, sse):
    """NNLS weights ``out`` (n_sel, B) and plain SSEs ``sse`` (n_sel, 2): [:, 0] with the NNLS
    weights, [:, 1] with weight 1 on basis slot 0 (the cluster BRDF) - both from plain normal
    equations accumulated alongside the M-weighted ones, so the RMS figures need no extra pass."""
    bmax = basis.shape[1]
    n_sel = sel.shape[0]
    nb = min(_PROJECT_BLOCKS, max(n_sel, 1))
    for blk in prange(nb):
        ata = np.zeros((bmax, bmax))
        atb = np.zeros(bmax)
        gram = np.zeros((bmax, bmax))  # plain A^T A and A^T r for the SSE
        gr = np.zeros(bmax)
        vals = np.zeros((bmax, 3))
        mv = np.zeros((bmax, 3))
        x, z, w, b = np.zeros(bmax), np.zeros(bmax), np.zeros(bmax), np.zeros(bmax)
        a = np.zeros((bmax, bmax))
        passive = np.zeros(bmax, np.bool_)
        own = np.zeros(bmax)  # ridge target: weight 1 on slot 0, the cluster BRDF
        own[0] = 1.0
        ridges = np.full(bmax, ridge)
        for li in range(blk * n_sel // nb, (blk + 1) * n_sel // nb):
            lum = sel[li]
            k = cluster[li]
            m = nbasis[k]
            for j in range(bmax):
                out[li, j] = 0.0
            sse[li, 0] = 0.0
            sse[li, 1] = 0.0
            if offsets[lum + 1] == offsets[lum]:
                out[li, 0] = 1.0  # no samples: the cluster's own BRDF
                continue
            rr = 0.0
            used = 0  # samples in the normal equations (censored ones may all be left out)
            for j in range(m):
                atb[j] = 0.0
                gr[j] = 0.0
                for i in range(m):
                    ata[j, i] = 0.0
                    gram[j, i] = 0.0
            for s in range(offsets[lum], offsets[lum + 1]):
                dxy, dz = lf.direction_terms(u, v, s)
                r0, r1, r2 = float(r[s, 0]), float(r[s, 1]), float(r[s, 2])  # no float32 squares
                for j in range(m):
                    for c in range(3):
                        vals[j, c] = lf.brdf_value(basis[k, j], c, dxy, dz) * u[s, 2]
                cens = ft._censored(r, s)
                if cens:
                    r0, r1, r2, keep = _censored_target(vals, r0, r1, r2, own, m)
                    if not keep:
                        continue
                else:
                    rr += r0 * r0 + r1 * r1 + r2 * r2
                used += 1
                for j in range(m):
                    for c in range(3):
                        mv[j, c] = mat[c, 0] * vals[j, 0] + mat[c, 1] * vals[j, 1] + mat[c, 2] * vals[j, 2]
                    atb[j] += mv[j, 0] * r0 + mv[j, 1] * r1 + mv[j, 2] * r2
                    if not cens:
                        gr[j] += vals[j, 0] * r[s, 0] + vals[j, 1] * r[s, 1] + vals[j, 2] * r[s, 2]
                    for i in range(j + 1):
                        q = mv[j, 0] * vals[i, 0] + mv[j, 1] * vals[i, 1] + mv[j, 2] * vals[i, 2]
                        ata[j, i] += q
                        if i != j:
                            ata[i, j] += q
                        if not cens:
                            g = vals[j, 0] * vals[i, 0] + vals[j, 1] * vals[i, 1] + vals[j, 2] * vals[i, 2]
                            gram[j, i] += g
                            if i != j:
                                gram[i, j] += g
            if used == 0:  # only censored samples, all over-predicted: the cluster's own BRDF
                out[li, 0] = 1.0
                continue
            ridge_nnls(ata, atb, m, ridges, own, x, passive, z, w, a, b)  # towards the cluster BRDF
            e = rr
            for j in range(m):
                out[li, j] = x[j]
                e -= 2.0 * x[j] * gr[j]
                for i in range(m):
                    e += x[j] * gram[j, i] * x[i]
            sse[li, 0] = max(e, 0.0)
            sse[li, 1] = max(rr - 2.0 * gr[0] + gram[0, 0], 0.0)


def lobe_sharing(basis: np.ndarray, nbasis: np.ndarray, tolerance: float = 1e-12):
    """Where a cluster's lobe bases are one lobe shape at several widths (the surface
    projection's group bases: ``C_j = shape · base_j`` per channel), the first of them and each
    one's ``log(base_j / base_first)``: then ``b_j = (base_j / base_first) b_first`` and one log
    per channel serves every width (:func:`lafortune.basis_values`: the normal equations spent most of their
    time in one log and one exp per basis, channel and sample).

    Parameters
    ----------
    basis : (C, B, 3, P) float64; nbasis : (C,) int.

    Returns
    -------
    shared_from : (C,) int64, the first lobe basis (-1: the bases do not share a shape, every
        basis evaluated on its own); log_ratio : (C, B, 3) float64.
    """
    clusters, bases = basis.shape[:2]
    shared_from = np.full(clusters, -1, np.int64)
    log_ratio = np.zeros((clusters, bases, 3))
    if basis.shape[3] != 4:  # one lobe per basis BRDF only
        return shared_from, log_ratio
    for k in range(clusters):
        m = int(nbasis[k])
        lobed = [j for j in range(m) if np.any(basis[k, j, :, 1:3] != 0)]
        if len(lobed) < 2 or lobed != list(range(lobed[0], m)) or np.any(basis[k, :lobed[0], :, 1:3] != 0):
            continue
        first = basis[k, lobed[0], :, 1:3]  # (3, 2) c_xy, c_z per channel
        lobes = basis[k, lobed[0]:m, :, 1:3]  # (w, 3, 2)
        axis = np.argmax(np.abs(first), axis=1)  # the larger coefficient of each channel
        ref = first[np.arange(3), axis]
        ratio = np.divide(lobes[:, np.arange(3), axis], ref, out=np.zeros(lobes.shape[:2]), where=ref != 0)
        expected = ratio[:, :, None] * first[None]
        if np.any(ratio[:, ref != 0] <= 0) or np.any(np.abs(lobes - expected) > tolerance * np.abs(lobes).max(initial=0)):
            continue
        shared_from[k] = lobed[0]
        log_ratio[k, lobed[0]:m] = np.log(np.where(ratio > 0, ratio, 1.0))
    return shared_from, log_ratio


@njit(parallel=prange_only(), cache=True, fastmath=False)
def _normal_equations_kernel(basis, nbasis, cluster, sel, offsets, u, v, r, mat, reference, ata_all, atb_all,
                             values, first_sample, shared_from, log_ratio):
    """M-weighted normal equations ``ata_all (n_sel, B, B)``, ``atb_all (n_sel, B)`` per lumitexel
    (censored samples linearised at ``reference (C, B)``, see :func:`_censored_target`). With a
    non-empty ``values (S', B, 3)``, each sample's basis values go to row ``s - first_sample``.
    ``shared_from``, ``log_ratio``: :func:`lobe_sharing` of the basis."""
    bmax = basis.shape[1]
    keep_values = values.shape[0] > 0
    n_sel = sel.shape[0]
    nb = min(_PROJECT_BLOCKS, max(n_sel, 1))
    for blk in prange(nb):
        vals = np.zeros((bmax, 3))
        mv = np.zeros((bmax, 3))
        for li in range(blk * n_sel // nb, (blk + 1) * n_sel // nb):
            lum = sel[li]
            k = cluster[li]
            m = nbasis[k]
            for s in range(offsets[lum], offsets[lum + 1]):
                dxy, dz = lf.direction_terms(u, v, s)
                lf.basis_values(basis, k, m, shared_from, log_ratio, dxy, dz, u[s, 2], vals)
                if keep_values:
                    for j in range(m):
                        for c in range(3):
                            values[s - first_sample, j, c] = vals[j, c]
                r0, r1, r2 = r[s, 0], r[s, 1], r[s, 2]
                if ft._censored(r, s):
                    r0, r1, r2, keep = _censored_target(vals, float(r0), float(r1), float(r2), reference[k], m)
                    if not keep:
                        continue
                for j in range(m):
                    for c in range(3):
                        mv[j, c] = mat[c, 0] * vals[j, 0] + mat[c, 1] * vals[j, 1] + mat[c, 2] * vals[j, 2]
                    atb_all[li, j] += mv[j, 0] * r0 + mv[j, 1] * r1 + mv[j, 2] * r2
                    for i in range(j + 1):
                        q = mv[j, 0] * vals[i, 0] + mv[j, 1] * vals[i, 1] + mv[j, 2] * vals[i, 2]
                        ata_all[li, j, i] += q
                        if i != j:
                            ata_all[li, i, j] += q


@njit(parallel=prange_only(), cache=True, fastmath=False)
def _pooled_solve_kernel(ata_all, atb_all, cluster, nbasis, neighbours, nweights, ridge, out):
    """NNLS per lumitexel on its normal equations plus its same-cluster neighbours' (weighted)."""
    n_sel, bmax = atb_all.shape
    nb = min(_PROJECT_BLOCKS, max(n_sel, 1))
    for blk in prange(nb):
        ata = np.zeros((bmax, bmax))
        atb = np.zeros(bmax)
        x, z, w, b = np.zeros(bmax), np.zeros(bmax), np.zeros(bmax), np.zeros(bmax)
        a = np.zeros((bmax, bmax))
        passive = np.zeros(bmax, np.bool_)
        own = np.zeros(bmax)  # ridge target: weight 1 on slot 0, the cluster BRDF
        own[0] = 1.0
        ridges = np.full(bmax, ridge)
        for li in range(blk * n_sel // nb, (blk + 1) * n_sel // nb):
            k = cluster[li]
            m = nbasis[k]
            for j in range(m):
                atb[j] = atb_all[li, j]
                for i in range(m):
                    ata[j, i] = ata_all[li, j, i]
            for q in range(neighbours.shape[1]):
                other = neighbours[li, q]
                if other < 0 or cluster[other] != k:
                    continue
                wq = nweights[q]
                for j in range(m):
                    atb[j] += wq * atb_all[other, j]
                    for i in range(m):
                        ata[j, i] += wq * ata_all[other, j, i]
            measured = 0.0
            for j in range(m):
                measured += ata[j, j]
            for j in range(bmax):
                out[li, j] = 0.0
            if measured <= 0.0:
                out[li, 0] = 1.0  # nothing measured here or around: the cluster's own BRDF
                continue
            ridge_nnls(ata, atb, m, ridges, own, x, passive, z, w, a, b)
            for j in range(m):
                out[li, j] = x[j]


@njit(parallel=prange_only(), cache=True, fastmath=False)
def _sse_kernel(basis, nbasis, cluster, sel, offsets, u, v, r, weights, sse, values, first_sample, shared_from,
                log_ratio):
    """Plain SSE per lumitexel with its weights (column 0) and with the cluster BRDF alone (1);
    the basis values are read from a non-empty ``values`` (see :func:`_normal_equations_kernel`)."""
    stored = values.shape[0] > 0
    n_sel = sel.shape[0]
    nb = min(_PROJECT_BLOCKS, max(n_sel, 1))
    for blk in prange(nb):
        vals = np.zeros((basis.shape[1], 3))
        for li in range(blk * n_sel // nb, (blk + 1) * n_sel // nb):
            lum = sel[li]
            k = cluster[li]
            m = nbasis[k]
            e0 = 0.0
            e1 = 0.0
            for s in range(offsets[lum], offsets[lum + 1]):
                if ft._censored(r, s):  # the RMS figures are over uncensored samples
                    continue
                if stored:
                    for j in range(m):
                        for c in range(3):
                            vals[j, c] = values[s - first_sample, j, c]
                else:
                    dxy, dz = lf.direction_terms(u, v, s)
                    lf.basis_values(basis, k, m, shared_from, log_ratio, dxy, dz, u[s, 2], vals)
                for c in range(3):
                    own = vals[0, c]
                    pred = weights[li, 0] * own
                    for j in range(1, m):
                        pred += weights[li, j] * vals[j, c]
                    e0 += (pred - r[s, c]) ** 2
                    e1 += (own - r[s, c]) ** 2
            sse[li, 0] = e0
            sse[li, 1] = e1


def normal_equations(basis, nbasis, cluster, offsets, u, v, r,
                     intensity_weight: float = ft.DEFAULT_INTENSITY_WEIGHT, reference=None, sel=None, values=None):
    """Eq. 7's normal equations of every (selected) lumitexel in its cluster's basis.

    Parameters
    ----------
    basis : (C, B, 3, P) float64; nbasis : (C,) int64; cluster : (n,) int32 (contiguous), the
        cluster of each selected lumitexel.
    offsets, u, v, r : the lumitexel samples (:mod:`fitting` layout).
    reference : (C, B) float, each cluster's BRDF as weights of its basis, where censored
        samples are linearised (:func:`_censored_target`); None: basis slot 0 is the cluster BRDF.
    sel : (n,) int lumitexels, None = all (n = L).
    values : optional :func:`sample_values` buffer of ``sel``, filled with every sample's basis
        values for :func:`lumitexel_sse` (which then evaluates no BRDF).

    Returns
    -------
    ata : (n, B, B) float64; atb : (n, B) float64.
    """
    sel = ft._sel(offsets, sel)
    values, first_sample = _value_store(values, offsets, sel, basis.shape[1])
    sharing = lobe_sharing(basis, nbasis)
    bmax = basis.shape[1]
    ata = np.zeros((len(sel), bmax, bmax))
    atb = np.zeros((len(sel), bmax))
    with ft.threads_for(ft.sample_count(offsets, sel) * bmax):
        reference = (_slot_zero_reference(basis.shape[0], bmax) if reference is None
                     else np.ascontiguousarray(reference, dtype=np.float64))
        for piece in ft.sample_passes(offsets, sel, u, v, r):
            _normal_equations_kernel(basis, nbasis, cluster[piece], sel[piece], offsets, u, v, r,
                                     ft.error_matrix(intensity_weight), reference, ata[piece], atb[piece],
                                     values, first_sample, *sharing)
    return ata, atb


def lumitexel_sse(basis, nbasis, cluster, offsets, u, v, r, weights, sel=None, values=None) -> np.ndarray:
    """``(n, 2)`` plain SSE per (selected, ``sel (n,)``, None = all) lumitexel with ``weights
    (n, B)`` / with basis slot 0 alone; ``cluster (n,)`` of the selected lumitexels. ``values``:
    the buffer :func:`normal_equations` filled for the same ``sel`` (the same bits, no BRDF
    evaluated)."""
    sel = ft._sel(offsets, sel)
    values, first_sample = _value_store(values, offsets, sel, basis.shape[1])
    sharing = lobe_sharing(basis, nbasis)
    sse = np.zeros((len(sel), 2))
    with ft.threads_for(ft.sample_count(offsets, sel) * basis.shape[1]):
        weights = np.ascontiguousarray(weights)
        for piece in ft.sample_passes(offsets, sel, u, v, r):
            _sse_kernel(basis, nbasis, cluster[piece], sel[piece], offsets, u, v, r, weights[piece], sse[piece],
                        values, first_sample, *sharing)
    return sse


def sample_values(offsets, sel, bases: int) -> np.ndarray:
    """An empty buffer for the basis values of the samples of ``sel``, consecutive lumitexels:
    ``(S', B, 3)`` float64, one row per sample (what one pass of :func:`normal_equations` can
    hand to :func:`lumitexel_sse`: the BRDF evaluations are most of either pass)."""
    sel = np.asarray(sel)
    count = int(offsets[sel[-1] + 1] - offsets[sel[0]]) if len(sel) else 0
    return np.empty((count, bases, 3))


def _value_store(values, offsets, sel, bases: int):
    """The kernels' ``(values, first_sample)``: an empty array when there is no buffer, else the
    buffer checked against ``sel`` (consecutive lumitexels, as :func:`sample_values` made it)."""
    if values is None:
        return np.zeros((0, bases, 3)), 0
    first = int(offsets[sel[0]]) if len(sel) else 0
    if len(sel) and (np.any(np.diff(sel) != 1) or values.shape != (int(offsets[sel[-1] + 1]) - first, bases, 3)):
        raise ValueError("a sample-value buffer needs consecutive lumitexels and one row per sample")
    return values, first


def texel_neighbours(texel, radius: int):
    """Texels within a ``(2 radius + 1)^2`` window of every lumitexel's texel, and Gaussian weights.

    Parameters
    ----------
    texel : (n, 2) int (column, row) of each lumitexel.
    radius : int >= 1.

    Returns
    -------
    neighbours : (n, K) int64 lumitexel index of each window position (-1 where no lumitexel),
        the centre excluded.
    weights : (K,) float64, ``exp(-d^2 / (2 (radius/2)^2))`` of each window position.
    """
    texel = np.asarray(texel, dtype=np.int64)
    width = int(texel[:, 0].max()) + 2 * radius + 2 if len(texel) else 1
    key = (texel[:, 1] + radius) * width + texel[:, 0] + radius
    order = np.argsort(key, kind="stable")
    skey = key[order]
    steps = [(dx, dy) for dy in range(-radius, radius + 1) for dx in range(-radius, radius + 1) if dx or dy]
    neighbours = np.full((len(texel), len(steps)), -1, dtype=np.int64)
    sigma = max(radius / 2.0, 0.5)
    weights = np.array([np.exp(-(dx * dx + dy * dy) / (2 * sigma * sigma)) for dx, dy in steps])
    for q, (dx, dy) in enumerate(steps):
        want = key + dy * width + dx
        pos = np.minimum(np.searchsorted(skey, want), max(len(skey) - 1, 0))
        found = skey[pos] == want
        neighbours[found, q] = order[pos[found]]
    return neighbours, weights


def project_pooled(basis, nbasis, cluster, offsets, u, v, r, neighbours, neighbour_weights,
                   intensity_weight: float = ft.DEFAULT_INTENSITY_WEIGHT, ridge: float = None):
    """Eq. 7 with spatial pooling: each lumitexel's weights fit its own samples and, with
    ``neighbour_weights``, those of its same-cluster texel neighbours.

    A lumitexel has a handful of samples (often ~7 for 6 basis weights), too few to pin its
    weights away from the sampled directions; the material varies smoothly, so adding the
    normal equations of the texels around it (weighted, same cluster only) conditions the
    problem without blurring across materials. Texels without samples get their neighbours'.

    Parameters
    ----------
    neighbours : (L, K) int64 from :func:`texel_neighbours` (all lumitexels, sel = all).
    neighbour_weights : (K,) float.

    Returns
    -------
    weights : (L, B) float32
    sse : (L, 2) float64 as in :func:`project` (plain SSE with the weights / with slot 0 alone).
    """
    ridge = DEFAULT_RIDGE if ridge is None else ridge
    u, v, r = ft._arrays(u, v, r)
    basis = np.ascontiguousarray(basis, dtype=np.float64)
    nbasis = np.ascontiguousarray(nbasis, np.int64)
    cluster = np.ascontiguousarray(cluster, np.int32)
    ata, atb = normal_equations(basis, nbasis, cluster, offsets, u, v, r, intensity_weight)
    weights = np.zeros(atb.shape)
    with ft.threads_for(ft.sample_count(offsets, None) * basis.shape[1]):
        _pooled_solve_kernel(ata, atb, cluster, nbasis, np.ascontiguousarray(neighbours, np.int64),
                             np.ascontiguousarray(neighbour_weights, np.float64), float(ridge), weights)
    sse = lumitexel_sse(basis, nbasis, cluster, offsets, u, v, r, weights)
    return weights.astype(np.float32), sse


#: Default ridge of the projection (relative to the mean diagonal of each lumitexel's normal matrix).
DEFAULT_RIDGE = 0.01


def project(basis, nbasis, cluster, offsets, u, v, r, sel=None,
            intensity_weight: float = ft.DEFAULT_INTENSITY_WEIGHT, return_sse: bool = False,
            ridge: float = DEFAULT_RIDGE):
    """Eq. 7: non-negative basis weights of every (selected) lumitexel.

    Parameters
    ----------
    basis : (C, B, 3, P) per-cluster bases (slots >= nbasis[c] unused)
    nbasis : (C,) int number of valid basis BRDFs per cluster
    cluster : (n_sel,) int cluster of each selected lumitexel
    sel : (n_sel,) int64 lumitexels (None = all)
    return_sse : also return the plain (RGB, unweighted) SSE per lumitexel
    ridge : Tikhonov weight pulling the weights towards (1, 0, ..., 0) (the cluster BRDF),
        relative to the mean diagonal of each lumitexel's normal matrix; 0 = plain NNLS

    Returns
    -------
    weights : (n_sel, B) float32, zero beyond the cluster's basis size
    sse : (n_sel, 2) float64, only with ``return_sse``: column 0 with the weights, column 1
        with the cluster BRDF alone (weight 1 on slot 0)
    """
    sel = ft._sel(offsets, sel)
    u, v, r = ft._arrays(u, v, r)
    out = np.zeros((len(sel), basis.shape[1]), dtype=np.float32)
    sse = np.zeros((len(sel), 2))
    with ft.threads_for(ft.sample_count(offsets, sel) * basis.shape[1]):
        _project_kernel(np.ascontiguousarray(basis, dtype=np.float64),
                        np.ascontiguousarray(nbasis, np.int64), np.ascontiguousarray(cluster, np.int32),
                        sel, offsets, u, v, r, ft.error_matrix(intensity_weight), float(ridge), out, sse)
    return (out, sse) if return_sse else out


# --------------------------------------------------------------------------- basis
def cluster_adjacency(cluster, texel, n_clusters: int) -> np.ndarray:
    """Number of 4-neighbour texel pairs between clusters, (C, C) int64 symmetric, zero diagonal."""
    texel = np.asarray(texel, dtype=np.int64)
    if len(texel) == 0:
        return np.zeros((n_clusters, n_clusters), np.int64)
    width = int(texel[:, 0].max()) + 2
    key = texel[:, 1] * width + texel[:, 0]
    order = np.argsort(key, kind="stable")
    skey = key[order]
    counts = np.zeros((n_clusters, n_clusters), np.int64)
    for dk in (1, width):  # right and lower neighbour: every adjacent pair once
        pos = np.searchsorted(skey, key + dk)
        pos = np.minimum(pos, len(skey) - 1)
        hit = skey[pos] == key + dk
        a = cluster[hit]
        b = cluster[order[pos[hit]]]
        diff = a != b
        np.add.at(counts, (a[diff], b[diff]), 1)
    return counts + counts.T


def build_bases(cluster_params, cluster, texel, basis_size: int = 6, delta: float = 0.2):
    """Per-cluster bases of BRDFs (see module docstring for the order).

    Parameters
    ----------
    cluster_params : (C, 3, P) cluster BRDFs
    cluster : (L,) int cluster per lumitexel; texel : (L, 2) int (column, row)
    basis_size : int, at most this many BRDFs per basis (>= 1)
    delta : relative change of rho_d and N of the two variants

    Returns
    -------
    basis : (C, B, 3, P) float64, B = basis_size, unused slots zero
    nbasis : (C,) int64
    """
    cp = np.asarray(cluster_params, dtype=np.float64)
    n_c, _, p = cp.shape
    adj = cluster_adjacency(np.asarray(cluster), texel, n_c)
    lb, ub = ft._internal_bounds(cp.shape[1:])
    x = ((ft._to_internal(cp) - lb) / (ub - lb)).reshape(n_c, -1)
    dist = np.sqrt(((x[:, None] - x[None]) ** 2).sum(-1))
    basis = np.zeros((n_c, basis_size, 3, p))
    nbasis = np.zeros(n_c, np.int64)
    for k in range(n_c):  # loop over clusters (a handful), not lumitexels
        cand = [cp[k]]
        for sgn in (1.0, -1.0):
            var = cp[k].copy()
            var[:, 0] *= 1.0 + sgn * delta
            var[:, 3::3] *= 1.0 + sgn * delta
            cand.append(ft.make_feasible(var))
        neigh = [j for j in np.argsort(-adj[k], kind="stable") if adj[k, j] > 0 and j != k]
        similar = [j for j in np.argsort(dist[k], kind="stable") if j != k]
        cand += [cp[j] for j in neigh] + [cp[j] for j in similar]
        chosen = []
        for c in cand:
            if len(chosen) == basis_size:
                break
            if not any(np.allclose(c, q, rtol=1e-9, atol=1e-12) for q in chosen):
                chosen.append(c)
        basis[k, :len(chosen)] = chosen
        nbasis[k] = len(chosen)
    return basis, nbasis


def refine_basis(basis_k, offsets, u, v, r, members, iterations: int = 30,
                 intensity_weight: float = ft.DEFAULT_INTENSITY_WEIGHT, ridge: float = DEFAULT_RIDGE):
    """PFA (eq. 8): optimise a cluster's m basis BRDFs, re-projecting inside every evaluation.

    Parameters
    ----------
    basis_k : (m, 3, P) the cluster's basis
    members : (n,) int64 lumitexels of the cluster used for the refinement

    Returns
    -------
    basis : (m, 3, P) float64 refined basis
    sse : float, weighted SSE over the members after refinement
    """
    basis_k = np.asarray(basis_k, dtype=np.float64)
    m = basis_k.shape[0]
    zeros = np.zeros(len(members), np.int32)
    nb = np.array([m], np.int64)

    def objective(p):
        w = project(p[None], nb, zeros, offsets, u, v, r, members, intensity_weight, ridge=ridge)
        sse, grad, _ = ft.combo_objective(p, w, offsets, u, v, r, members, intensity_weight)
        return sse, grad

    # Gauss-Newton preconditioning at the start (weights of the start projection), on a
    # spread subset of the members: a preconditioner needs no precision, and the m 3 P square
    # matrix costs (m 3 P)^2 per sample
    w0 = project(basis_k[None], nb, zeros, offsets, u, v, r, members, intensity_weight, ridge=ridge)
    step = max(1, len(members) // 200)
    h = ft.combo_hessian(basis_k, w0[::step], offsets, u, v, r, members[::step], intensity_weight)
    h *= len(members) / max(len(members[::step]), 1)
    with ft.threads_for(ft.sample_count(offsets, members) * m):
        p, val, _ = ft.minimize_brdfs(objective, basis_k, maxeval=iterations, hessian=h)
    return p, val


# --------------------------------------------------------------------------- wide pooling
def stack_normal_equations(ata, atb):
    """``(n, B, B)`` symmetric normal matrices and ``(n, B)`` right-hand sides as one ``(n, q)``
    float64 array (upper triangle row by row, then right-hand side) that pools by plain sums or
    linear filters."""
    ata = np.ascontiguousarray(ata, dtype=np.float64)
    atb = np.ascontiguousarray(atb, dtype=np.float64)
    b = atb.shape[1]
    stack = np.empty((len(atb), b * (b + 1) // 2 + b))
    _stack_kernel(ata, atb, stack)
    return stack


def unstack_normal_equations(stack):
    """Inverse of :func:`stack_normal_equations`: ``(ata (n, B, B), atb (n, B))`` float64."""
    stack = np.ascontiguousarray(stack, dtype=np.float64)
    b = int(round((np.sqrt(9 + 8 * stack.shape[1]) - 3) / 2))  # q = B (B + 1) / 2 + B
    ata, atb = np.empty((len(stack), b, b)), np.empty((len(stack), b))
    _unstack_kernel(stack, ata, atb)
    return ata, atb


# Element copies in a prange loop rather than numpy's fancy indexing (``ata[:, iu, ju]``): the
# same values, 8x faster (issue 19: the stacking of 7.5 M lumitexels' equations took 14 s).
@njit(parallel=prange_only(), cache=True, fastmath=False)
def _stack_kernel(ata, atb, stack):
    b = atb.shape[1]
    for i in prange(atb.shape[0]):
        q = 0
        for j in range(b):
            for k in range(j, b):
                stack[i, q] = ata[i, j, k]
                q += 1
        for j in range(b):
            stack[i, q + j] = atb[i, j]


@njit(parallel=prange_only(), cache=True, fastmath=False)
def _unstack_kernel(stack, ata, atb):
    b = atb.shape[1]
    for i in prange(stack.shape[0]):
        q = 0
        for j in range(b):
            for k in range(j, b):
                ata[i, j, k] = stack[i, q]
                ata[i, k, j] = stack[i, q]
                q += 1
        for j in range(b):
            atb[i, j] = stack[i, q + j]


def _box_pool(values, cluster, texel, n_clusters, radius, passes=2):
    """Sum of ``values (L, q)`` over the same-cluster lumitexels in a texture-space window.

    ``passes`` box filters of half-width ``radius`` (separable, O(1) per texel whatever the
    radius; two passes give a triangular kernel of half-width ``2 radius``), done per cluster
    on the cluster's own texels only, so materials never mix. Returns (L, q) float64.
    """
    from scipy.ndimage import uniform_filter1d

    texel = np.asarray(texel, dtype=np.int64)
    out = np.zeros(values.shape, dtype=np.float64)
    size = 2 * int(radius) + 1
    for k in range(n_clusters):
        idx = np.flatnonzero(cluster == k)
        if len(idx) == 0:
            continue
        col, row = texel[idx, 0], texel[idx, 1]
        c0, r0 = col.min() - size * passes, row.min() - size * passes
        w = int(col.max() - c0) + size * passes + 1
        h = int(row.max() - r0) + size * passes + 1
        cc, rr = col - c0, row - r0
        for q in range(values.shape[1]):
            img = np.zeros((h, w))
            img[rr, cc] = values[idx, q]
            for _ in range(passes):
                img = uniform_filter1d(img, size, axis=0, mode="constant")
                img = uniform_filter1d(img, size, axis=1, mode="constant")
            out[idx, q] = img[rr, cc] * size ** (2 * passes)
    return out


@njit(parallel=prange_only(), cache=True, fastmath=False)
def _prior_solve_kernel(ata_all, atb_all, cluster, nbasis, prior, ridge, held_from, held_sum, penalty, out):
    """NNLS per lumitexel with a ridge pulling its weights towards ``prior (L, B)``; ``ridge (B,)``
    per weight, relative (see :func:`ridge_nnls`); weights ``held_from:`` held to sum
    ``held_sum (L,)`` by a quadratic penalty ``penalty`` (relative to the same mean diagonal;
    none when ``held_from >= B``)."""
    n_sel, bmax = atb_all.shape
    nb = min(_PROJECT_BLOCKS, max(n_sel, 1))
    for blk in prange(nb):
        ata = np.zeros((bmax, bmax))
        atb = np.zeros(bmax)
        x, z, w, b = np.zeros(bmax), np.zeros(bmax), np.zeros(bmax), np.zeros(bmax)
        a = np.zeros((bmax, bmax))
        passive = np.zeros(bmax, np.bool_)
        for li in range(blk * n_sel // nb, (blk + 1) * n_sel // nb):
            m = nbasis[cluster[li]]
            measured = 0.0
            for j in range(m):
                atb[j] = atb_all[li, j]
                measured += ata_all[li, j, j]
                for i in range(m):
                    ata[j, i] = ata_all[li, j, i]
            for j in range(bmax):
                out[li, j] = 0.0
            if measured <= 0.0:
                for j in range(m):
                    out[li, j] = prior[li, j]
                continue
            trace = add_ridge(ata, atb, m, ridge, prior[li])
            hold = trace * (penalty / m)  # after the ridge: the ridge stays relative to the data
            for j in range(held_from, m):
                atb[j] += hold * held_sum[li]
                for i in range(held_from, m):
                    ata[j, i] += hold
            nnls_normal(ata, atb, m, x, passive, z, w, a, b)
            for j in range(m):
                out[li, j] = x[j]


def prior_solve(ata, atb, cluster, nbasis, prior, ridge, held_from=None, held_sum=None, penalty: float = 1e4):
    """NNLS of every lumitexel's normal equations with a ridge towards ``prior``, optionally with
    the weights ``held_from:`` held to a given sum (a quadratic penalty: large enough by default
    to hold it to ~1e-4).

    Parameters
    ----------
    ata : (L, B, B) float64; atb : (L, B) float64; cluster : (L,) int (gives the basis size);
    nbasis : (C,) int64; prior : (L, B) float; ridge : float or (B,) relative ridge per weight;
    held_from : int or None; held_sum : (L,) float, the sum to hold.

    Returns
    -------
    (L, B) float64 non-negative weights.
    """
    bmax = atb.shape[1]
    out = np.zeros(atb.shape)
    first = bmax if held_from is None else int(held_from)
    held = np.zeros(len(atb)) if held_sum is None else np.ascontiguousarray(held_sum, dtype=np.float64)
    _prior_solve_kernel(ata, atb, np.ascontiguousarray(cluster, np.int32), nbasis,
                        np.ascontiguousarray(prior, dtype=np.float64),
                        # a copy: broadcast_to of an (bmax,) array is a read-only view, and the
                        # writeable flag is part of the kernel's type (one compilation, not two)
                        np.array(np.broadcast_to(np.asarray(ridge, np.float64), (bmax,))),
                        first, held, 0.0 if held_from is None else float(penalty), out)
    return out


#: Lumitexels of one chunk of :func:`project_multiscale` (its normal equations and pooling
#: images: ~1.5 kB per lumitexel with 6 basis BRDFs, so ~0.4 GB a chunk). A cluster up to this
#: size is one chunk, its lumitexels all at once, as before chunking.
MULTISCALE_CHUNK = 2 ** 18


def project_multiscale(basis, nbasis, cluster, offsets, u, v, r, texel, coarse_radius: int = 8,
                       fine_radius: int = 2, intensity_weight: float = ft.DEFAULT_INTENSITY_WEIGHT,
                       ridge: float = None, fine_ridge: float = 0.1, prior_weights=None,
                       chunk: int = MULTISCALE_CHUNK):
    """Eq. 7 in two scales: weights from wide same-cluster pooling, then refined per texel.

    coarse: each lumitexel's normal equations summed over the same-cluster lumitexels of a
    texture-space window (:func:`_box_pool`, half-width ~``2 coarse_radius``) and solved with
    the ridge towards the cluster BRDF; fine: its normal equations pooled over
    ``fine_radius`` and solved with a ridge (``fine_ridge``) towards the coarse weights. A
    highlight is seen by few lumitexels (a handful of shots x a narrow lobe), so the lobe
    weights of most lumitexels can only come from the wider neighbourhood; where their own
    samples say more, the fine step follows them.

    prior_weights : (C, B) weights that reproduce each cluster's BRDF in its basis (the
        ridge's target); None = (1, 0, ..., 0), the basis starting with the cluster BRDF.
    chunk : lumitexels solved at once (:func:`pooling_chunks`): memory is bounded by the chunk,
        not the object; the weights are those of the whole cluster at once.

    Returns
    -------
    weights : (L, B) float32; sse : (L, 2) float64 as in :func:`project`.
    """
    ridge = DEFAULT_RIDGE if ridge is None else ridge
    u, v, r = ft._arrays(u, v, r)
    n_sel, bmax = len(offsets) - 1, basis.shape[1]
    basis = np.ascontiguousarray(basis, dtype=np.float64)
    nbasis = np.ascontiguousarray(nbasis, np.int64)
    cluster = np.ascontiguousarray(cluster, np.int32)
    texel = np.asarray(texel, dtype=np.int64)
    if prior_weights is None:
        prior_of = np.zeros((basis.shape[0], bmax))
        prior_of[:, 0] = 1.0
    else:
        prior_of = np.asarray(prior_weights, np.float64)
    weights = np.zeros((n_sel, bmax), np.float32)
    sse = np.zeros((n_sel, 2))
    # a lumitexel's pooled equations reach 2 coarse_radius (two box passes) or fine_radius away
    reach = max(2 * coarse_radius, fine_radius, 0)
    for inner, outer in pooling_chunks(cluster, texel, reach, chunk):
        chunk_weights = _multiscale_chunk(basis, nbasis, cluster[outer], offsets, u, v, r, texel[outer],
                                          outer, coarse_radius, fine_radius, intensity_weight, ridge,
                                          fine_ridge, prior_of)[inner]
        rows = outer[inner]
        weights[rows] = chunk_weights
        sse[rows] = lumitexel_sse(basis, nbasis, cluster[rows], offsets, u, v, r, chunk_weights, sel=rows)
    return weights, sse


def pooling_chunks(cluster, texel, reach: int, budget: int):
    """Split lumitexels into chunks whose texture-space pooling can be done on its own.

    Pooling never crosses clusters, so each cluster is a chunk; a cluster of more than
    ``budget`` lumitexels is cut into bands of texel rows of about ``budget`` lumitexels, each
    with a margin of ``reach`` rows of the same cluster on both sides: the pooled equations of
    the band's own lumitexels then are the same as over the whole cluster.

    Parameters
    ----------
    cluster : (L,) int; texel : (L, 2) int (column, row); reach : int >= 0; budget : int >= 1.

    Yields
    ------
    inner : (m,) int64 positions, in ``outer``, of the chunk's own lumitexels;
    outer : (n,) int64 lumitexels whose equations the chunk needs (its own and the margin's),
        ascending, so that a whole cluster is passed in its original order.
    """
    order = np.argsort(cluster, kind="stable")
    bounds = np.searchsorted(cluster[order], np.arange(int(cluster.max()) + 2 if len(cluster) else 1))
    for k in range(len(bounds) - 1):
        members = order[bounds[k]:bounds[k + 1]]
        if len(members) <= budget:
            if len(members):
                yield np.arange(len(members)), members
            continue
        rows = texel[members, 1]
        by_row = members[np.argsort(rows, kind="stable")]
        sorted_rows = np.sort(rows, kind="stable")
        cuts = np.unique(sorted_rows[np.arange(budget, len(members), budget)])
        edges = np.unique(np.concatenate([[sorted_rows[0]], cuts, [sorted_rows[-1] + 1]]))
        for lo, hi in zip(edges[:-1], edges[1:]):
            a, b = np.searchsorted(sorted_rows, [lo - reach, hi + reach])
            outer = np.sort(by_row[a:b])
            own = (texel[outer, 1] >= lo) & (texel[outer, 1] < hi)
            yield np.flatnonzero(own), outer


def _multiscale_chunk(basis, nbasis, cluster, offsets, u, v, r, texel, sel, coarse_radius, fine_radius,
                      intensity_weight, ridge, fine_ridge, prior_of) -> np.ndarray:
    """:func:`project_multiscale`'s weights ``(n, B)`` of the lumitexels ``sel (n,)`` (clusters
    ``cluster (n,)``, texels ``texel (n, 2)``), pooled among themselves."""
    n_c = basis.shape[0]
    ata, atb = normal_equations(basis, nbasis, cluster, offsets, u, v, r, intensity_weight, sel=sel)
    with ft.threads_for(ft.sample_count(offsets, sel) * basis.shape[1]):
        prior = np.ascontiguousarray(prior_of[cluster])
        stack = stack_normal_equations(ata, atb)
        if coarse_radius > 0:
            ata_c, atb_c = unstack_normal_equations(_box_pool(stack, cluster, texel, n_c, coarse_radius))
            prior = prior_solve(ata_c, atb_c, cluster, nbasis, prior, float(ridge))
            del ata_c, atb_c
            fr = fine_ridge
        else:
            fr = ridge
        if fine_radius > 0:
            del ata, atb
            ata, atb = unstack_normal_equations(_box_pool(stack, cluster, texel, n_c, fine_radius, passes=1))
        del stack
        return prior_solve(ata, atb, cluster, nbasis, prior, float(fr))
