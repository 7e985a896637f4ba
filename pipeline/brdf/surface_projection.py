"""Projection with pooling over the surface (seed 7, eq. 7, with a spatial prior on the lobes).

Why: a lumitexel has a handful of samples (~7 on a 24-shot capture) and a narrow lobe is seen by
few of them, so its lobe weights are unknown at most texels: only ~6 % of the glossy texels of
the shared blob capture have a sample in their highlight, and a held-out highlight lands 1-2 cm
from the nearest one. What *is* known there comes from the texels around it on the surface. The
split-recluster of seed 6 also cuts one material whose exponent varies into several clusters
(the blob's gold: N = 75 and N = 102), so texels of one material must share information across
those clusters, and texture-space windows stop at every UV seam. Hence:

1. **Material groups** (:func:`material_groups`): clusters whose colour (of albedo plus lobe
   energy: a metal's colour is in its lobe), brightness and lobe peak agree are one material
   seen at different lobe widths.
2. **Group bases** (:func:`group_bases`), the same for every cluster of a group: three diffuse
   bases (one per channel, the group's rho_d) and a few lobe bases (five by default) at
   exponents spanning the group's range widened by ``1 -/+ delta``, each at the group's lobe
   *peak* ``c^N`` (Lafortune peak in the mirror direction), so the lobe weights carry the peak
   (their sum) and the width (their mix) separately, and diffuse colour is free per texel.
3. **Surface pooling** (:func:`project_surface`): each lumitexel's normal equations (eq. 7) are
   summed over its whole cluster and solved (ridge towards the cluster's own BRDF); then, coarse
   to fine, accumulated into sparse voxels of the surface per group (the first level starting
   from its lumitexels' cluster solves, averaged with its Gaussian), blurred with a Gaussian of
   width ``sigma`` times each of ``levels`` over the voxels of the same group (a sparse
   matrix: O(surface area)), and solved per voxel with a ridge towards the level before,
   interpolated to the next level's voxels; the finest level, interpolated to every
   lumitexel, is the ridge target of the lumitexel's own solve. Where a texel's samples say a
   lot (its highlight was seen) they win; elsewhere its neighbourhood does, and far from every
   observed highlight its cluster's pooled lobe: the split-recluster cuts a material along its
   exponent, so the clusters map where the material is sharper or broader. (Starting from the
   whole material's lobe instead spread one exponent over both of the blob's gold clusters:
   blob relighting 0.082 against 0.078, with |M| = 3 and automatic |M| alike.) How strongly each
   level is pulled to the one before (the pooling ridge) is chosen per group among a few
   candidates by leave-shots-out validation (:func:`_validation_scores`): how far a few
   observed highlights can be trusted depends on the material (the blob's red plastic takes
   0.001, its gold 1).
4. **Fixed peak** (optional, default on): every solve (pooled and per texel) holds the sum of
   the lobe weights (the lobe peak relative to the group's) to its cluster's, as a constraint
   of the least-squares problem, so the width (the mix) follows the samples. A texel's samples rarely
   reach its peak, and without that the fit trades peak against width along the tail; a
   material's peak is measured well by the many texels of the cluster. This is the blob's
   truth (peak fixed per material, N varies) and the usual case of real materials whose
   roughness varies more than their specular reflectance; turn it off for materials whose
   specular strength varies inside a cluster.

The numeric core only (no USD); shapes follow :mod:`projection`.
"""
from __future__ import annotations

import hashlib
import math

import numpy as np
import scipy.sparse as sparse
import numba
from numba import njit, prange
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from . import fitting as ft
from . import lafortune as lf
from . import projection as pj
from ..jit import prange_only

#: Bases per group: three diffuse (one per channel), then the lobe widths.
DIFFUSE_BASES = 3
#: Default number of lobe widths per group.
LOBE_WIDTHS = 5


def _log_peak(params: np.ndarray) -> np.ndarray:
    """``N log lobe_base`` per channel and lobe, ``(..., K, 3)`` (the layout of
    :func:`lafortune.split_params`): log of each lobe's peak value."""
    return np.swapaxes(params[..., 3::3] * np.log(np.maximum(lf.lobe_base(params), 1e-12)), -1, -2)


def material_groups(cluster_params, colour_tolerance: float = 0.15, brightness_tolerance: float = 0.5,
                    peak_tolerance: float = 0.5) -> np.ndarray:
    """Group clusters that are one material at different lobe widths.

    Two clusters are linked when the chromaticities of their total reflectance (albedo
    ``pi rho_d`` plus lobe energy, per channel) differ by less than ``colour_tolerance`` (L1),
    its brightness (sum over channels) by less than ``brightness_tolerance`` in log, and their lobe peaks by less than ``peak_tolerance`` in log
    (mean over channels); groups are the connected components.

    Parameters
    ----------
    cluster_params : (C, 3, P) cluster BRDFs.

    Returns
    -------
    group : (C,) int64, group id per cluster (0 .. G-1, in order of first cluster).
    """
    cp = np.asarray(cluster_params, dtype=np.float64)
    # the colour of everything reflected (albedo + lobe energy): a metal's diffuse term is a
    # few per mille and its chromaticity is noise, while its lobe carries the colour
    total = np.pi * np.maximum(cp[:, :, 0], 0.0) + lf.lobe_energy(cp).sum(axis=-1) + 1e-9
    brightness = np.log(total.sum(axis=1))
    chroma = total / total.sum(axis=1, keepdims=True)
    peak = _log_peak(cp).sum(axis=-2).mean(axis=-1)  # lobes summed, channels averaged
    # pairwise over a handful of clusters, then connected components
    linked = ((np.abs(chroma[:, None] - chroma[None]).sum(axis=-1) < colour_tolerance)
              & (np.abs(brightness[:, None] - brightness[None]) < brightness_tolerance)
              & (np.abs(peak[:, None] - peak[None]) < peak_tolerance))
    _, group = connected_components(sparse.csr_matrix(linked), directed=False)
    return group.astype(np.int64)  # numbered in order of each group's first cluster


def free_bases(lobes: int) -> int:
    """Bases of a group basis outside its fixed lobe peak (:func:`group_bases`): the three
    diffuse ones and, with ``lobes`` > 1, one per broader lobe."""
    return DIFFUSE_BASES + max(int(lobes), 1) - 1


def sharpest_first(params: np.ndarray) -> np.ndarray:
    """BRDFs ``(C, 3, P)`` with each one's lobes reordered by exponent (mean over channels),
    sharpest first (the same BRDFs: eq. 2 sums its lobes). float64."""
    rho_d, cxy, cz, n = lf.split_params(np.asarray(params, dtype=np.float64))  # lobes (C, K, 3)
    order = np.argsort(-n.mean(axis=-1), axis=1, kind="stable")[:, :, None]  # (C, K, 1)
    return lf.join_params(rho_d, *(np.take_along_axis(x, order, axis=1) for x in (cxy, cz, n)))


def group_bases(cluster_params, group, delta: float = 0.25, widths_count: int = LOBE_WIDTHS):
    """Per-cluster bases shared by the clusters of a group, and each cluster's own weights.

    With one lobe: three diffuse bases and W widths of the lobe at the group's peak. With K > 1
    lobes (a sharp core and a broad shoulder, as measured metals have), the sharpest lobe takes
    the W widths and every other lobe one basis of its own (the group's mean shape, exponent and
    peak), outside the fixed peak (:func:`free_bases`): each texel weighs its shoulder freely, and
    the core's width and the shoulder's strength move apart. (Scaling all lobes of a BRDF
    together at one peak, the rule before, could not: on merl_gourd blotches, p99.9 x 12.6.)

    Parameters
    ----------
    cluster_params : (C, 3, P) cluster BRDFs (any lobe count K).
    group : (C,) int from :func:`material_groups`.
    delta : the lobe bases span the group's exponents times ``1 - delta`` to ``1 + delta``.
    widths_count : W, lobe bases per group (at least 2).

    Returns
    -------
    basis : (C, F + W, 3, P) float64, F = :func:`free_bases` (K): rho_d of the group in channel
        0, 1, 2 alone (no lobe), the broader lobes one by one, then the sharpest lobe (its mean
        shape ``(c_xy, c_z) / max(|c_xy|, |c_z|)`` and peak) at W exponents evenly spaced in log.
    nbasis : (C,) int64, all F + W.
    prior : (C, F + W) float64, weights that reproduce each cluster's BRDF approximately in its
        basis (its rho_d per channel; its broader lobes' peaks relative to the group's; its
        sharpest exponent interpolated between the two nearest widths, in log): the ridge
        target where nothing is measured.
    """
    cp = sharpest_first(cluster_params)
    n_c = len(cp)
    if widths_count < 2:
        raise ValueError(f"lobe widths must be at least 2, got {widths_count}")
    k_lobes = lf.lobe_count(cp)
    free = free_bases(k_lobes)
    b = free + widths_count
    basis = np.zeros((n_c, b, 3, cp.shape[-1]))  # a lobe a basis does not hold: base 0, value 0
    prior = np.zeros((n_c, b))
    rho_d, cxy, cz, n = lf.split_params(cp)  # (C, 3), (C, K, 3) each
    for g in np.unique(group):  # loop over groups (a handful)
        members = np.flatnonzero(group == g)
        rho_g = rho_d[members].mean(axis=0)
        # diffuse basis c: the group's rho_d in channel c alone, no lobe
        basis[members, :DIFFUSE_BASES] = lf.join_params(np.diag(rho_g), *np.zeros((3, DIFFUSE_BASES, k_lobes, 3)))
        prior[members, :DIFFUSE_BASES] = np.divide(rho_d[members], rho_g, out=np.zeros((len(members), 3)),
                                                   where=rho_g > 0)
        for lobe in range(1, k_lobes):  # the broader lobes: one basis each
            shoulder = _mean_lobe(cp, members, lobe, alive_only=True)
            if shoulder is not None:
                shape_xy, shape_z, exponent, weight, log_peak, _ = shoulder
                lobe_base = np.exp(log_peak / exponent)
                basis[members, DIFFUSE_BASES + lobe - 1] = _lobe_brdf(k_lobes, lobe, shape_xy * lobe_base,
                                                                      shape_z * lobe_base, exponent)
                prior[members, DIFFUSE_BASES + lobe - 1] = weight
        # the sharpest lobe at W widths, at the group's peak
        shape_xy, shape_z, _, _, log_peak, log_n = _mean_lobe(cp, members, 0)
        widths = np.linspace(log_n.min() + np.log(1 - delta), log_n.max() + np.log(1 + delta), widths_count)
        for j in range(widths_count):
            exponent = np.full(3, np.exp(widths[j]))
            lobe_base = np.exp(log_peak / exponent)
            basis[members, free + j] = _lobe_brdf(k_lobes, 0, shape_xy * lobe_base, shape_z * lobe_base, exponent)
        own = log_n.mean(axis=1)  # (m,) each member's sharpest exponent, in log
        j = np.clip(np.searchsorted(widths, own), 1, widths_count - 1)
        a = np.clip((own - widths[j - 1]) / np.maximum(widths[j] - widths[j - 1], 1e-12), 0.0, 1.0)
        prior[members, free + j - 1] = 1.0 - a
        prior[members, free + j] = a
    return basis, np.full(n_c, b, np.int64), prior


def _mean_lobe(params, members, lobe: int, alive_only: bool = False):
    """Lobe ``lobe`` of the BRDFs ``params[members]`` (C, 3, P) averaged over them: its shape
    ``(cxy, cz) / max(|cxy|, cz)`` and log peak per channel, and each member's weight (its peak
    over the mean's, mean over channels) and log exponents ``(m, 3)``. ``alive_only``: over the
    members whose lobe is alive (the others weigh 0), None when none is.

    Returns
    -------
    shape_xy, shape_z (3,); exponent (3,), the mean in log; weight (m,); log_peak (3,);
    log_n (m', 3) over the members averaged.
    """
    members = np.asarray(members)
    base = np.swapaxes(lf.lobe_base(params[members]), -1, -2)[:, lobe]  # (m, 3)
    alive = np.any(base > 0, axis=1) if alive_only else np.ones(len(members), bool)
    if not alive.any():
        return None
    _, cxy, cz, n = lf.split_params(params[members[alive]])
    base = np.maximum(base[alive], 1e-12)
    log_peak_each = _log_peak(params[members[alive]])[:, lobe]  # (m', 3)
    log_peak = log_peak_each.mean(axis=0)
    log_n = np.log(np.maximum(n[:, lobe], 1e-6))
    weight = np.zeros(len(members))
    weight[alive] = np.exp((log_peak_each - log_peak).mean(axis=1))
    shape_xy, shape_z = (cxy[:, lobe] / base).mean(axis=0), (cz[:, lobe] / base).mean(axis=0)
    return shape_xy, shape_z, np.exp(log_n.mean(axis=0)), weight, log_peak, log_n


def _lobe_brdf(lobes: int, lobe: int, cxy, cz, n) -> np.ndarray:
    """A BRDF ``(3, 1 + 3 lobes)`` with no diffuse term and only lobe ``lobe`` (per-channel
    ``cxy, cz, n (3,)``), the others zero."""
    parts = np.zeros((3, lobes, 3))  # cxy, cz, n (K, 3) each
    parts[:, lobe] = cxy, cz, n
    return lf.join_params(np.zeros(3), *parts)


def surface_voxels(position, group_of_lumitexel, voxel: float):
    """Sparse voxels of the surface, one set per group.

    Returns
    -------
    voxel_of : (L,) int64, voxel of each lumitexel; voxel_group : (V,) int64;
    centre : (V, 3) float64, mean position of each voxel's lumitexels.
    """
    position = np.asarray(position)
    columns = [np.asarray(group_of_lumitexel, np.int64)] + [
        np.floor(position[:, i].astype(np.float64) / voxel).astype(np.int64) for i in range(3)]
    group_index, voxel_of = _unique_rows(columns)
    counts = np.bincount(voxel_of, minlength=len(group_index))
    centre = np.stack([np.bincount(voxel_of, position[:, i].astype(np.float64), minlength=len(group_index))
                       for i in range(3)], axis=1)
    return voxel_of, group_index, centre / counts[:, None]


def _unique_rows(columns):
    """The rows of the ``(n, d)`` int64 table whose columns are ``columns`` (d arrays (n,)), as
    ``np.unique(table, axis=0, return_inverse=True)`` orders them: ``(first column of each
    unique row (m,), inverse (n,))``. Through one mixed-radix int64 per row where the ranges
    allow: the same lexicographic order, while sorting whole rows took 35 % of the surface
    projection on 7.5 M lumitexels."""
    if len(columns[0]) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    low = [int(c.min()) for c in columns]
    span = [int(c.max()) - lo + 1 for c, lo in zip(columns, low)]
    if np.prod(np.array(span, np.float64)) >= 2.0 ** 62:
        unique, inverse = np.unique(np.stack(columns, axis=1), axis=0, return_inverse=True)
        return unique[:, 0], inverse.ravel()
    code = columns[0] - low[0]
    for column, lo, size in zip(columns[1:], low[1:], span[1:]):
        code = code * size + (column - lo)
    codes, inverse = _unique_of_runs(code)
    return codes // int(np.prod(np.array(span[1:], np.int64))) + low[0], inverse


def _unique_of_runs(code):
    """``np.unique(code, return_inverse=True)`` of ``code (n,)`` int64, ``(unique (m,), inverse
    (n,))``, with the sort on its runs of equal values only. Lumitexels come in texel order, so
    neighbours along a chart's rows share a voxel: the 2048² object's 7.5 M codes are 0.25-1.1 M
    runs, and sorting those instead of every code took the voxels of its four pooling levels
    from 2.4 s to 0.2 s (the same arrays)."""
    if len(code) == 0:
        return np.zeros(0, code.dtype), np.zeros(0, np.int64)
    start = np.flatnonzero(np.concatenate([[True], code[1:] != code[:-1]]))
    unique, run_inverse = np.unique(code[start], return_inverse=True)
    return unique, np.repeat(run_inverse.ravel(), np.diff(np.append(start, len(code))))


def gaussian_voxel_matrix(centre, voxel_group, sigma: float) -> sparse.csr_matrix:
    """(V, V) sparse Gaussian weights ``exp(-d^2 / 2 sigma^2)`` between voxels of one group
    within ``3 sigma``, row-compressed with sorted columns; the diagonal is 2.

    (The diagonal: this was first built from ``cKDTree.sparse_distance_matrix``, which keeps a
    voxel's zero distance to itself, and the identity was added on top; every default was chosen
    with that weight, and a diagonal of 1 measured no better: relighting blob 0.0777 -> 0.0778
    (|M| = 3: 0.0771 -> 0.0772), gourd 0.4184 -> 0.4188 (|M| = 4: 0.8284 -> 0.8287), the ball and
    merl_gourd unchanged. The pairs now come from ``query_pairs`` and the matrix is assembled
    directly: the same bits at half the time, 1.4 of 2.5 s on the demo's pyramid; its rows are
    filled and sorted by :func:`_fill_symmetric_rows`, the same bits again, 5.9 -> 2.8 s on the
    2048² object's finest level.)
    """
    centre = np.ascontiguousarray(centre, dtype=np.float64)
    firsts, seconds = [], []
    for g in np.unique(voxel_group):
        idx = np.flatnonzero(voxel_group == g)
        pairs = cKDTree(centre[idx]).query_pairs(3.0 * sigma, output_type="ndarray")
        firsts.append(idx[pairs[:, 0]])
        seconds.append(idx[pairs[:, 1]])
    n = len(centre)
    i, j = (np.concatenate(x) if x else np.zeros(0, np.int64) for x in (firsts, seconds))
    del firsts, seconds
    weight = np.empty(len(i))
    _gaussian_exponents(centre, i, j, float(sigma), weight)
    np.exp(weight, out=weight)  # numpy's exp, as before (numba's libm exp differs in the last bit)
    indptr = np.zeros(n + 1, np.int64)
    indptr[1:] = np.cumsum(np.bincount(i, minlength=n) + np.bincount(j, minlength=n) + 1)
    index = np.int32 if n < 2 ** 31 and indptr[-1] < 2 ** 31 else np.int64
    indices = np.empty(indptr[-1], index)
    data = np.empty(indptr[-1])
    _fill_symmetric_rows(indptr, i, j, weight, 2.0, indices, data, numba.get_num_threads())
    return sparse.csr_matrix((data, indices, indptr.astype(index)), shape=(n, n))


@njit(parallel=prange_only(), cache=True)
def _gaussian_exponents(centre, first, second, sigma, out):
    """``out[p] = -0.5 (|centre[first[p]] - centre[second[p]]| / sigma)^2``, each operation as
    numpy evaluates the same expression on the gathered rows (the same bits), without the
    gathered ``(n, 3)`` copies."""
    for p in prange(first.shape[0]):
        a, b = first[p], second[p]
        squared = 0.0
        for k in range(3):
            d = centre[a, k] - centre[b, k]
            squared += d * d
        ratio = math.sqrt(squared) / sigma
        out[p] = -0.5 * (ratio * ratio)


@njit(parallel=prange_only(), cache=True)
def _fill_symmetric_rows(indptr, first, second, weight, diagonal, indices, data, parts):
    """CSR rows of the symmetric matrix with ``weight`` at (first, second) and (second, first)
    and ``diagonal`` on the diagonal, each row's columns sorted (the entries are unique).

    Written by hand: assembling it from coordinates (scipy's conversion, or one argsort of every
    entry) took 3.9-5.9 s for the 23 M entries of the 2048² object's finest level, most of it in
    sorting and in the coordinate arrays' own memory; a row's sort here is of ~200 columns. The
    rows are filled in ``parts`` ranges at once, each range's entries in pair order: the same
    arrays for any ``parts``."""
    n = indptr.shape[0] - 1
    fill = indptr[:-1].copy()
    for part in prange(parts):  # row ranges in parallel: each reads every pair, writes its rows
        lo, hi = part * n // parts, (part + 1) * n // parts
        for row in range(lo, hi):
            indices[fill[row]] = row
            data[fill[row]] = diagonal
            fill[row] += 1
        for p in range(first.shape[0]):
            a, b = first[p], second[p]
            if lo <= a < hi:
                indices[fill[a]] = b
                data[fill[a]] = weight[p]
                fill[a] += 1
            if lo <= b < hi:
                indices[fill[b]] = a
                data[fill[b]] = weight[p]
                fill[b] += 1
    for row in prange(n):
        lo, hi = indptr[row], indptr[row + 1]
        order = np.argsort(indices[lo:hi])
        cols = indices[lo:hi][order]
        vals = data[lo:hi][order]
        indices[lo:hi] = cols
        data[lo:hi] = vals


def interpolation_matrix(centre, voxel_group, points, point_group, voxel: float, k: int = 8,
                         trees: dict | None = None) -> sparse.csr_matrix:
    """``(n, V)`` sparse weights of the ``k`` nearest voxel centres of each point's group
    (Gaussian of width one voxel, rows summing to 1): smooth where a nearest-voxel lookup would
    leave voxel-sized steps. ``matrix @ values (V, q)`` interpolates.

    Parameters
    ----------
    centre : (V, 3) float; voxel_group : (V,) int; points : (n, 3) float; point_group : (n,) int.
    trees : optional dict, group -> (its voxels, their k-d tree), filled and reused: a caller
        that asks for the same voxels piece by piece builds each tree once (the same answers).
    """
    points = np.asarray(points, np.float64)
    trees = {} if trees is None else trees
    rows, cols, vals = [], [], []
    for g in np.unique(point_group):
        if g not in trees:
            vox = np.flatnonzero(voxel_group == g)
            trees[g] = (vox, cKDTree(centre[vox]))
        vox, tree = trees[g]
        pts = np.flatnonzero(point_group == g)
        kk = min(k, len(vox))
        dist, idx = tree.query(points[pts], k=kk, workers=-1)  # every core: the same answers
        dist, idx = dist.reshape(len(pts), kk), idx.reshape(len(pts), kk)
        w = np.exp(-0.5 * (dist / voxel) ** 2) + 1e-300
        rows.append(np.repeat(pts, kk))
        cols.append(vox[idx].ravel())
        vals.append((w / w.sum(axis=1, keepdims=True)).ravel())
    shape = (len(points), len(centre))
    if not rows:
        return sparse.csr_matrix(shape)
    return sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=shape)


class SurfacePyramid:
    """The pooling geometry of :func:`project_surface`: fixed by the positions, not the samples.

    Built once (voxels, Gaussian matrices, interpolation weights take most of the time), then
    :meth:`targets` pools any set of normal equations with any ridge, which lets the ridge be
    chosen by validation on held-out shots at little cost.

    Parameters
    ----------
    position : (L, 3) float; group_of_lumitexel : (L,) int; sigma : pooling width (scene units);
    levels : widths in units of ``sigma``, coarse to fine; voxels_per_sigma : voxel = width / this.
    free : the bases' :func:`free_bases`, for every solve's fixed peak.
    """

    def __init__(self, position, group_of_lumitexel, cluster_of_lumitexel, sigma: float, levels=(1.0,),
                 voxels_per_sigma: float = 2.5, free: int = DIFFUSE_BASES):
        self.free = int(free)  # bases outside the fixed peak (:func:`free_bases`)
        self.group = np.asarray(group_of_lumitexel, np.int64)
        self.cluster = np.asarray(cluster_of_lumitexel, np.int64)
        n_lum = len(self.group)
        self.n_clusters = int(self.cluster.max()) + 1 if n_lum else 0
        # lumitexel -> cluster / voxel sums are index arrays; their sparse matrices are built
        # where used (:func:`_sum_matrix`, 120 MB each for 7.5 M lumitexels), for a chunk's range only
        self.levels = []  # (voxel of each lumitexel, blur, voxel cluster, link from the level before)
        before = None  # (centre, voxel_group, voxel) of the level before; None: the whole cluster
        for scale in levels:
            width = sigma * scale
            voxel = width / voxels_per_sigma
            voxel_of, voxel_group, centre = surface_voxels(position, self.group, voxel)
            voxel_of = voxel_of.astype(np.int32 if len(centre) < 2 ** 31 else np.int64)
            aggregate = _sum_matrix(voxel_of, len(centre))
            blur = gaussian_voxel_matrix(centre, voxel_group, width)
            # the first level starts from its lumitexels' cluster solves (see :meth:`targets`)
            link = None if before is None else interpolation_matrix(*before[:2], centre, voxel_group, before[2])
            # a cluster standing for each voxel (for its basis size: a group's clusters share bases)
            voxel_cluster = _most_frequent(voxel_of, self.cluster, len(centre), self.n_clusters)
            if link is None:  # the first level's Gaussian-weighted lumitexel counts
                self.first_count = np.maximum(blur @ np.asarray(aggregate.sum(axis=1)).ravel(), 1e-12)
            del aggregate
            self.levels.append((voxel_of, blur, voxel_cluster, link))  # blur @ aggregate is much denser
            before = (centre, voxel_group, voxel)
        # the finest level -> lumitexel interpolation (k per lumitexel: ~1 GB for 7.5 M of them) is
        # built for the lumitexels asked for (:meth:`at`), the last rows' kept for the next call
        self.finest = before
        self.position = np.asarray(position)  # as given (float32: half the memory); rows are converted
        self._interpolation = (None, None)
        self._finest_trees = {}  # the finest level's k-d trees per group, for every piece (:meth:`interpolation`)

    def pool(self, stack) -> list:
        """Pooled normal equations: each whole cluster's ``(C, S)``, then each level's ``(V_l, S)``.

        stack : (L, S) stacked normal equations per lumitexel.
        """
        return self.pool_streamed([(np.arange(len(stack)), stack)])

    def pool_streamed(self, parts) -> list:
        """:meth:`pool` of equations given in parts: ``parts`` yields ``(rows (n,) int, stack
        (n, S))`` with every lumitexel in one part, so the whole ``(L, S)`` is never held."""
        sums = None
        for rows, stack in parts:
            start = int(rows[0]) if len(rows) else 0
            span = slice(start, start + len(rows))  # consecutive rows (_row_chunks)
            part = [_sum_matrix(self.cluster[span], self.n_clusters) @ stack] + [
                _sum_matrix(voxel_of[span], blur.shape[0]) @ stack for voxel_of, blur, _, _ in self.levels]
            sums = part if sums is None else [a + b for a, b in zip(sums, part)]
        return [sums[0]] + [blur @ summed for summed, (_, blur, _, _) in zip(sums[1:], self.levels)]

    def targets(self, pooled, cluster_prior, nbasis, ridge: float, fixed_peak: bool = True, rows=None) -> np.ndarray:
        """Pooled weights at every lumitexel, coarse to fine, each solve pulled to the one before.

        Parameters
        ----------
        pooled : from :meth:`pool`; cluster_prior : (C, B) each cluster's BRDF in its basis;
        ridge : relative ridge of every solve.
        rows : (n,) int lumitexels to interpolate the finest level to; None = all.

        Returns
        -------
        (L, B) float64 (``(n, B)`` with ``rows``)
        """
        return self.at(self.level_weights(pooled, cluster_prior, nbasis, ridge, fixed_peak), rows)

    def at(self, weights, rows=None, within=None) -> np.ndarray:
        """The finest level's weights ``(V, B)`` (:meth:`level_weights`) at the lumitexels ``rows``
        (None = all): ``(n, B)`` float64; with ``within (m,)``, indices into ``rows``, at those
        only (``(m, B)``: the rows' interpolation is built once for every subset of them)."""
        if self.finest is None:
            picked = weights if rows is None else weights[rows]
        else:
            picked = self.interpolation(rows)
        if within is not None:
            picked = picked[within]
        return picked if self.finest is None else picked @ weights

    def interpolation(self, rows=None) -> sparse.csr_matrix:
        """``(n, V)`` :func:`interpolation_matrix` from the finest level to the lumitexels ``rows``
        (None = all); the one of the last ``rows`` asked for is reused (the validation asks for
        the same rows once per fold and candidate)."""
        key = None if rows is None else hashlib.sha1(np.ascontiguousarray(rows, np.int64).tobytes()).digest()
        if self._interpolation[1] is None or self._interpolation[0] != key:
            points = slice(None) if rows is None else rows
            centre, voxel_group, voxel = self.finest
            self._interpolation = (key, interpolation_matrix(centre, voxel_group, self.position[points],
                                                             self.group[points], voxel, trees=self._finest_trees))
        return self._interpolation[1]

    def level_weights(self, pooled, cluster_prior, nbasis, ridge: float, fixed_peak: bool = True) -> np.ndarray:
        """The solves of :meth:`targets` before the lumitexels: the finest level's ``(V, B)``
        (each lumitexel's cluster solve ``(L, B)`` without levels)."""
        weights = _solve_pooled(pooled[0], cluster_prior, np.arange(self.n_clusters), nbasis, ridge, fixed_peak,
                                self.free)
        weights = weights[self.cluster]  # (L, B)
        for level_pooled, (voxel_of, blur, voxel_cluster, link) in zip(pooled[1:], self.levels):
            if link is None:
                # the first level's prior: the cluster solves of its lumitexels, averaged with the
                # level's own Gaussian. The clusters cut a material whose lobe varies smoothly
                # into pieces; a voxel-sharp prior kept their steps (blob: red plastic split in
                # two relit 0.073 instead of 0.041 on a shot across the cut)
                prior = (blur @ (_sum_matrix(voxel_of, blur.shape[0]) @ weights)) / self.first_count[:, None]
            else:
                prior = link @ weights
            weights = _solve_pooled(level_pooled, prior, voxel_cluster, nbasis, ridge, fixed_peak, self.free)
        return weights


def _most_frequent(index, value, n_index: int, n_values: int) -> np.ndarray:
    """``(n_index,)`` int64: for each ``index`` (voxel), the ``value`` (cluster) most of its
    entries have, the lowest of equally frequent ones (0 where it has none); ``index, value (n,)``.
    (A table of counts: the sparse lumitexel-by-cluster product it replaces took ~1 s of the
    2048² object's pyramid.)"""
    counts = np.bincount(np.asarray(index, np.int64) * n_values + np.asarray(value, np.int64),
                         minlength=n_index * n_values)
    return np.argmax(counts.reshape(n_index, n_values), axis=1)


def _sum_matrix(index, n_out: int) -> sparse.csc_matrix:
    """``(n_out, n)`` sparse matrix summing ``n`` lumitexels into ``index (n,)`` (cluster or voxel):
    one 1 per column, column-compressed (its products are the same bits as row-compressed)."""
    n = len(index)  # built as compressed arrays: no conversion from coordinates, no sort
    return sparse.csc_matrix((np.ones(n), np.asarray(index), np.arange(n + 1)), shape=(n_out, n))


def _solve_pooled(stack, prior, cluster, nbasis, ridge: float, fixed_peak: bool = True,
                  free: int = DIFFUSE_BASES) -> np.ndarray:
    """Solve pooled normal equations, pulled towards ``prior`` by a ridge relative to their mean
    diagonal (see :func:`projection.ridge_nnls`).

    The ridge is relative to the whole pooled matrix, so it grows with the amount pooled: a wide
    level moves from its prior only where its highlights say so clearly. (A pull worth a fixed
    number of texels instead let the wide levels follow a few highlights: blob relighting 0.112
    at best, against 0.094.)

    Parameters
    ----------
    stack : (V, B(B+1)/2 + B) pooled normal equations (:func:`projection.stack_normal_equations`),
        or the ``(a, rhs)`` of :func:`_unstacked`.
    prior : (V, B) float; cluster : (V,) int, a cluster standing for each (it gives the basis size).
    free : the bases outside the fixed peak (:func:`free_bases`).

    Returns
    -------
    (V, B) float64 non-negative weights.
    """
    a, rhs = stack if isinstance(stack, tuple) else pj.unstack_normal_equations(np.asarray(stack, dtype=np.float64))
    prior = np.asarray(prior, dtype=np.float64)
    if not fixed_peak:
        return pj.prior_solve(a, rhs, cluster, nbasis, prior, float(ridge))
    # the lobe sum (peak) stays the prior's: a pooled solve with a free peak trades it against
    # the width along the tails, as a texel's does (see :func:`_own_solve`)
    return pj.prior_solve(a, rhs, cluster, nbasis, prior, float(ridge), free, prior[:, free:].sum(axis=1),
                          PEAK_PENALTY)


def _unstacked(pooled) -> list:
    """Pooled equations (:meth:`SurfacePyramid.pool`) as ``(a (V, B, B), rhs (V, B))`` float64
    pairs, for solving them with several ridges without unstacking each time (the larger form:
    for the validation's thinned copies, not the whole object)."""
    return [pj.unstack_normal_equations(np.asarray(stack, dtype=np.float64)) for stack in pooled]


#: How much harder than the sharpest lobe's a broader lobe's weight is pulled to the pooled one
#: in each lumitexel's solve (:func:`_own_solve`). Measured on merl_gourd, ``--projection
#: surface``: x1 (as free as the core's mix) relit |M| = 4 at 1.138 and automatic |M| at 1.253
#: (p99.9 x 1.92), x10 1.148 / 1.215 (x 1.46), x100 1.151 / 1.213 (x 1.35); the shoulder per
#: texel without a pull (the diffuse's ridge) 1.466 / 2.414 (blotches, x 6.6).
SHOULDER_RIDGE = 100.0

#: weight of the fixed-peak constraint ``sum(lobe weights) = peak`` against the lumitexel's data
#: (times its mean normal-matrix diagonal): a penalty large enough to hold the sum to ~1e-4.
PEAK_PENALTY = 1e4


def _own_solve(ata, atb, cluster, nbasis, target, prior_l, fine_ridge, fixed_peak, free: int = DIFFUSE_BASES):
    """Each lumitexel's eq. 7 pulled to its pooled ``target``, with the fixed peak (see module)
    as a constraint of the solve on the bases from ``free`` on (:func:`free_bases`).

    (The peak was once fixed by rescaling the solved lobe weights afterwards. A texel's samples
    rarely reach its peak, so the free solve trades peak against width along the tail, and the
    rescale then broke the fit of the very samples that had been seen: the blob's gold texels
    with a sample in their highlight fitted those samples 10-17 % low, against 1 % for the truth.)
    """
    b = atb.shape[1]
    # the lobe weights are pulled to the neighbourhood's with ``fine_ridge``, the diffuse ones
    # only a little (albedo detail is measured well by every texel's samples)
    strength = np.full(b, pj.DEFAULT_RIDGE)
    strength[DIFFUSE_BASES:] = float(fine_ridge)
    # a broader lobe's weight is its neighbourhood's (pooled): a texel's few samples pin a broad
    # shoulder poorly and trade it against its diffuse term (see SHOULDER_RIDGE)
    strength[DIFFUSE_BASES:free] = SHOULDER_RIDGE * float(fine_ridge)
    target = np.asarray(target, dtype=np.float64)
    if not fixed_peak:
        return pj.prior_solve(ata, atb, cluster, nbasis, target, strength)
    want = np.ascontiguousarray(prior_l[:, free:b].sum(axis=1))
    # the pooled target's lobe mix at the fixed peak: where the texel says nothing, the ridge
    # keeps that mix (a plain ridge would shift every lobe weight by the same amount instead,
    # towards the widest and the narrowest lobes)
    target = _with_lobe_sum(target, want, prior_l, free)
    weights = pj.prior_solve(ata, atb, cluster, nbasis, target, strength, free, want, PEAK_PENALTY)
    return _with_lobe_sum(weights, want, prior_l, free)  # the penalty holds the sum to ~1e-4: make it exact


def _with_lobe_sum(weights, want, fallback, free: int = DIFFUSE_BASES):
    """``weights (L, B)`` with the peak's lobe weights (from ``free`` on) scaled to sum to
    ``want (L,)``; rows without them take those of ``fallback (L, B)``. Returns a new array."""
    lobes = slice(free, weights.shape[1])
    have = weights[:, lobes].sum(axis=1)
    out = weights.copy()
    out[:, lobes] *= np.where(have > 1e-9, want / np.maximum(have, 1e-9), 0.0)[:, None]
    empty = have <= 1e-9
    out[empty, lobes] = fallback[empty, lobes]
    return out


def _split_samples(offsets, keep):
    """Offsets of the samples ``keep (S,) bool`` per lumitexel (the rows are ``keep``'s, in order)."""
    kept = np.concatenate([[0], np.cumsum(keep)])
    return kept[offsets].astype(np.int64)


def project_surface(basis, nbasis, prior, group, cluster, offsets, u, v, r, position, sigma: float,
                    intensity_weight: float = ft.DEFAULT_INTENSITY_WEIGHT, ridge=pj.DEFAULT_RIDGE,
                    fine_ridge: float = 1.0, fixed_peak: bool = True, voxels_per_sigma: float = 2.5,
                    levels: tuple = (1.0,), sample_shot=None, folds: int = 3, heldout_limit: float | None = None,
                    group_ridge=None):
    """Eq. 7 with the lobe weights pooled over the surface (see the module docstring).

    Parameters
    ----------
    basis, nbasis, prior : from :func:`group_bases`.
    group : (C,) int group per cluster; cluster : (L,) int cluster per lumitexel.
    offsets, u, v, r : the lumitexel samples (:mod:`fitting` layout; r may carry the censored column).
    position : (L, 3) float surface positions.
    sigma : Gaussian width of the surface pooling, in scene units.
    ridge : ridge of the pooled solves towards the level before (relative to the mean diagonal
        of the pooled normal matrix). A sequence: candidates, one chosen per group by leave-shots-out validation (needs
        ``sample_shot``; without it, the candidate nearest ``projection.DEFAULT_RIDGE``): how
        far to trust a few observed highlights depends on the material.
    fine_ridge : ridge of each lumitexel's lobe weights towards its pooled ones (relative).
    fixed_peak : hold each solve's lobe-weight sum to its cluster's (pooled: the prior's).
    voxels_per_sigma : voxel size is ``sigma / voxels_per_sigma`` at each level.
    levels : pooling widths in units of ``sigma``, coarse to fine; before them each whole
        cluster is pooled. Each level's voxel solves are pulled (``ridge``) to the level before, the
        lumitexels' own solves to the last.
    sample_shot : (S,) int, the shot of each sample (for the validation); folds : shots are
        split into this many folds (shot id modulo ``folds``).
    heldout_limit : the caller's rejection threshold on the validation's held-out SSE: above it
        the projection is not solved (issue 19: no work the stage will not use) and the weights
        and SSE come back None. None: always solved.
    group_ridge : (G,) float, the ridge of each group chosen beforehand (e.g. by a validation on
        :func:`thinned_lumitexels`): used as is, no validation here.

    Returns
    -------
    weights : (L, B) float32 (None when rejected by ``heldout_limit``)
    sse : (L,) float64, plain (RGB) SSE per lumitexel with its weights (uncensored samples; None
        when rejected).
    chosen : (G,) float64, the ridge used for each group.
    heldout_sse : float or None, the validation's SSE with the chosen ridges, every sample
        predicted from the folds that do not hold it, scaled from the scored lumitexels'
        samples (:func:`validation_rows`) to all (None without validation).
    """
    u, v, r = ft._arrays(u, v, r)
    basis = np.ascontiguousarray(basis, dtype=np.float64)
    nbasis = np.ascontiguousarray(nbasis, np.int64)
    cluster = np.ascontiguousarray(cluster, np.int32)
    offsets = ft._offsets(offsets)
    group_l = np.asarray(group, np.int64)[cluster]
    n_groups = int(np.max(group)) + 1
    candidates = np.atleast_1d(np.asarray(ridge, dtype=np.float64))
    free = free_bases(lf.lobe_count(basis))
    pyramid = SurfacePyramid(position, group_l, cluster, sigma, levels, voxels_per_sigma, free)
    cluster_prior = np.asarray(prior, dtype=np.float64)
    validate = group_ridge is None and len(candidates) > 1 and sample_shot is not None
    # censored samples are linearised at each cluster's own BRDF (slot 0 here is a diffuse basis);
    # the whole object's equations are held only for the validation (else built chunk by chunk)
    ata, atb = (pj.normal_equations(basis, nbasis, cluster, offsets, u, v, r, intensity_weight, cluster_prior)
                if validate or len(cluster) <= SOLVE_CHUNK else (None, None))

    def weights_for(pooled_, ata_, atb_, value, rows=None):
        """Weights of every lumitexel (or of ``rows``, whose ``ata_``/``atb_`` these are)."""
        target = pyramid.targets(pooled_, cluster_prior, nbasis, value, fixed_peak, rows)
        mine = cluster if rows is None else cluster[rows]
        return _own_solve(ata_, atb_, mine, nbasis, target, cluster_prior[mine], fine_ridge, fixed_peak, free)

    # without shots to validate on (or a group the folds say nothing about): the candidate
    # nearest the projection's usual ridge
    pick = np.full(n_groups, np.argmin(np.abs(np.log(candidates / pj.DEFAULT_RIDGE))))
    heldout_sse = None
    if group_ridge is not None:
        candidates, pick = np.unique(np.asarray(group_ridge, dtype=np.float64), return_inverse=True)
    elif validate:
        sample_shot = np.asarray(sample_shot)
        if len(sample_shot) != offsets[-1] or folds < 2:
            raise ValueError(f"validation needs one shot per sample ({len(sample_shot)} for {offsets[-1]}) "
                             f"and at least 2 folds (got {folds})")
        score = _validation_scores(basis, nbasis, cluster, offsets, u, v, r, sample_shot, folds,
                                   intensity_weight, ata, atb, group_l, n_groups, candidates, pyramid, weights_for,
                                   cluster_prior)
        informative = score.max(axis=1) > score.min(axis=1)
        pick[informative] = np.argmin(score[informative], axis=1)
        if informative.any():  # else every sample sat in one fold: nothing was predicted
            heldout_sse = float(score[np.arange(n_groups), pick].sum())
    chosen = candidates[pick]
    if heldout_limit is not None and heldout_sse is not None and heldout_sse > heldout_limit:
        return None, None, chosen, heldout_sse
    weights, sse = _solve_in_chunks(basis, nbasis, cluster, offsets, u, v, r, intensity_weight, cluster_prior,
                                    pyramid, chosen[group_l], fine_ridge, fixed_peak,
                                    None if ata is None else (ata, atb))
    return weights, sse, chosen, heldout_sse


#: Lumitexels whose normal equations :func:`project_surface`'s final solve holds at once (~1 kB
#: each with 8 basis BRDFs): an object up to this size is solved in one piece.
SOLVE_CHUNK = 1 << 18


def _row_chunks(n: int, size: int | None = None):
    """Consecutive ``(m,)`` int64 row ranges of at most ``size`` (None: :data:`SOLVE_CHUNK`)
    covering ``range(n)`` (one empty range for n = 0)."""
    size = SOLVE_CHUNK if size is None else int(size)
    if n == 0:  # one empty chunk: the pooled sums of no lumitexel are zeros, not missing
        yield np.zeros(0, np.int64)
    for start in range(0, n, size):
        yield np.arange(start, min(start + size, n), dtype=np.int64)


def _solve_in_chunks(basis, nbasis, cluster, offsets, u, v, r, intensity_weight, reference, pyramid, ridge_l,
                     fine_ridge, fixed_peak, equations=None):
    """:func:`project_surface`'s weights and SSE of every lumitexel, ``(L, B)`` float32 and
    ``(L,)`` float64, in chunks of :data:`SOLVE_CHUNK` lumitexels.

    The pooled equations are sums over lumitexels, so they are accumulated chunk by chunk; each
    chunk's own equations are then built again for its solve (one more pass over the samples,
    against holding ``(L, B, B)`` for the whole object), in pieces of :data:`VALUE_CHUNK` whose
    basis values that pass keeps for the SSE. ``ridge_l (L,)`` is each lumitexel's
    chosen ridge; each ridge's pooled solves are done once. ``equations``: ``(ata, atb)`` of
    every lumitexel when the caller has them already (used when one chunk holds them all).
    """
    n_lum = len(cluster)
    chunks = list(_row_chunks(n_lum))

    def own_equations(rows, values=None):
        if equations is None:
            return pj.normal_equations(basis, nbasis, cluster[rows], offsets, u, v, r, intensity_weight, reference,
                                       sel=rows, values=values)
        return equations if len(chunks) == 1 else (equations[0][rows], equations[1][rows])

    pooled = pyramid.pool_streamed((rows, pj.stack_normal_equations(*own_equations(rows))) for rows in chunks)
    level = {value: pyramid.level_weights(pooled, reference, nbasis, value, fixed_peak) for value in np.unique(ridge_l)}
    weights = np.zeros((n_lum, basis.shape[1]), np.float32)
    sse = np.zeros(n_lum)
    # the second pass: each piece's equations built again, their basis values kept for its SSE
    # (pieces of VALUE_CHUNK: ~100 MB of values; per-lumitexel solves, so the same weights)
    pieces = chunks if equations is not None else list(_row_chunks(n_lum, VALUE_CHUNK))
    for rows in pieces:
        values = None if equations is not None else pj.sample_values(offsets, rows, basis.shape[1])
        ata, atb = own_equations(rows, values)
        chunk = np.zeros((len(rows), basis.shape[1]))
        for value, solves in level.items():
            mine = np.flatnonzero(ridge_l[rows] == value)
            if len(mine) == 0:
                continue
            at = rows[mine]
            chunk[mine] = _own_solve(ata[mine], atb[mine], cluster[at], nbasis, pyramid.at(solves, rows, mine),
                                     reference[cluster[at]], fine_ridge, fixed_peak, pyramid.free)
        weights[rows] = chunk
        sse[rows] = pj.lumitexel_sse(basis, nbasis, cluster[rows], offsets, u, v, r, chunk, sel=rows,
                                     values=values)[:, 0]
    return weights, sse


#: Lumitexels per piece of :func:`_solve_in_chunks`'s second pass (its sample values: ~8
#: samples x 8 bases x 3 channels x 8 bytes each, ~100 MB per piece).
VALUE_CHUNK = 1 << 16


#: Lumitexels the surface projection's validation and its safeguard look at, at most: a larger
#: object is thinned at random to this many (:func:`thinned_lumitexels`). Thinning keeps the
#: pooling's extent (voxels and Gaussians are in scene units) and every ridge is relative to the
#: pooled matrix, so the thinned object behaves like the same object at a lower resolution; the
#: validation's cost then stops growing with the object (issue 19: 45 % of the fit stage at
#: 2048², for a projection the safeguard then rejected).
THINNED_LUMITEXELS = 1 << 19


def thinned_lumitexels(n_lumitexels: int, limit: int | None = None, seed: int = 0) -> np.ndarray | None:
    """Sorted random lumitexel indices ``(limit,)`` int64 (deterministic for a ``seed``), or None
    when there are at most ``limit`` (default :data:`THINNED_LUMITEXELS`)."""
    limit = THINNED_LUMITEXELS if limit is None else int(limit)
    if n_lumitexels <= limit:
        return None
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n_lumitexels, limit, replace=False)).astype(np.int64)


#: Lumitexels per material group that score the validation's candidate ridges: a random
#: subset (fixed seed) once a group has more. The held-out error of a ridge is a mean over
#: texels, so its estimate from 16 k of them does not depend on the object's size, and
#: neither does the validation's cost beyond one pass over the samples per fold (issue 19:
#: at 2048² it took 45 % of the fit stage on all 4.6 M lumitexels).
VALIDATION_LUMITEXELS = 16384


def validation_rows(group_l, n_groups: int, limit: int = VALIDATION_LUMITEXELS, seed: int = 0) -> np.ndarray:
    """Sorted lumitexel indices: every lumitexel of a group with at most ``limit``, else a
    random ``limit`` of them (deterministic for a given ``seed``); (n,) int64."""
    rng = np.random.default_rng(seed)
    rows = []
    for g in range(n_groups):
        idx = np.flatnonzero(group_l == g)
        if len(idx) > limit:
            idx = rng.choice(idx, limit, replace=False)
        rows.append(idx)
    return np.sort(np.concatenate(rows)).astype(np.int64) if rows else np.zeros(0, np.int64)


def _validation_scores(basis, nbasis, cluster, offsets, u, v, r, sample_shot, folds, intensity_weight,
                       ata, atb, group_l, n_groups, candidates, pyramid, weights_for, reference) -> np.ndarray:
    """Held-out SSE per group and candidate ridge, ``(G, n_candidates)``, over shot folds, on
    the lumitexels of :func:`validation_rows` (all of them in a group of at most
    :data:`VALIDATION_LUMITEXELS`).

    Each fold's samples (shots with ``shot % folds == f``) are removed from the normal
    equations (subtracted: the equations are sums over samples), the weights solved with each
    candidate, and scored on the removed samples, as `evaluate` scores held-out photographs.
    (Exact also with censored samples: whether one enters the equations depends on it and the
    cluster BRDF only.) The training equations overwrite the fold's in place: one extra
    ``(L, B, B)`` array, not three.

    Returns
    -------
    (G, n_candidates) float64, each group's scored SSE scaled by its held-out (uncensored)
    samples over those scored: an estimate of the SSE over all its lumitexels.
    """
    score = np.zeros((n_groups, len(candidates)))
    rows = validation_rows(group_l, n_groups)
    held_total, held_scored = np.zeros(n_groups), np.zeros(n_groups)
    for fold in range(folds):
        held = (sample_shot % folds) == fold
        if not held.any() or held.all():
            continue
        held_offsets = ft._offsets(_split_samples(offsets, held))
        held_u, held_v, held_r = ft._arrays(u[held], v[held], r[held])
        ata_t, atb_t = pj.normal_equations(basis, nbasis, cluster, held_offsets, held_u, held_v, held_r,
                                           intensity_weight, reference)
        np.subtract(ata, ata_t, out=ata_t)  # training = all - held out
        np.subtract(atb, atb_t, out=atb_t)
        pooled_t = _unstacked(pyramid.pool(pj.stack_normal_equations(ata_t, atb_t)))  # for every candidate
        scored = ft.gather_samples(held_offsets, held_u, held_v, held_r, rows)
        for g in range(n_groups):  # a handful of groups
            held_total[g] += ft.uncensored_count(held_offsets, held_r, np.flatnonzero(group_l == g))
            held_scored[g] += ft.uncensored_count(held_offsets, held_r, rows[group_l[rows] == g])
        ata_rows, atb_rows = ata_t[rows], atb_t[rows]
        for j, value in enumerate(candidates):
            weights = weights_for(pooled_t, ata_rows, atb_rows, value, rows)
            sse = pj.lumitexel_sse(basis, nbasis, cluster[rows], *scored, weights)[:, 0]
            score[:, j] += np.bincount(group_l[rows], weights=sse, minlength=n_groups)
    return score * (held_total / np.maximum(held_scored, 1))[:, None]
