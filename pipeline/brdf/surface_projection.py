"""Projection with pooling over the surface (seed 7, eq. 7, with a spatial prior on the lobes).

Why: a lumitexel has a handful of samples (~7 on a 24-shot capture) and a narrow lobe is seen by
few of them, so its lobe weights are unknown at most texels: only ~6 % of the glossy texels of
the shared blob capture have a sample in their highlight, and a held-out highlight lands 1-2 cm
from the nearest one. What *is* known there comes from the texels around it on the surface. The
split-recluster of seed 6 also cuts one material whose exponent varies into several clusters
(the blob's gold: N = 75 and N = 102), so texels of one material must share information across
those clusters, and texture-space windows stop at every UV seam. Hence:

1. **Material groups** (:func:`material_groups`): clusters whose diffuse colour and lobe peak
   agree are one material seen at different lobe widths.
2. **Group bases** (:func:`group_bases`), the same for every cluster of a group: three diffuse
   bases (one per channel, the group's rho_d) and three lobe bases at exponents spanning the
   group's range widened by ``1 -/+ delta``, each at the group's lobe *peak* ``c^N`` (Lafortune
   peak in the mirror direction), so the lobe weights carry the peak (their sum) and the width
   (their mix) separately, and diffuse colour is free per texel.
3. **Surface pooling** (:func:`project_surface`): each lumitexel's normal equations (eq. 7) are
   accumulated into sparse voxels of the surface per group, blurred with a Gaussian of width
   ``sigma`` over the voxels of the same group (a sparse matrix: O(surface area)), solved per
   voxel (ridge towards the clusters' own BRDFs), interpolated back to every lumitexel, and
   used as the ridge target of the lumitexel's own solve. Where a texel's samples say a lot
   (its highlight was seen) they win; elsewhere the neighbourhood does.
4. **Fixed peak** (optional, default on): the lobe weights of each texel are rescaled so their
   sum (its lobe peak relative to the group's) equals its cluster's. A texel's samples rarely
   reach its peak, and without that the fit trades peak against width along the tail; a
   material's peak is measured well by the many texels of the cluster. This is the blob's
   truth (peak fixed per material, N varies) and the usual case of real materials whose
   roughness varies more than their specular reflectance; turn it off for materials whose
   specular strength varies inside a cluster.

The numeric core only (no USD); shapes follow :mod:`projection`.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sparse
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from . import fitting as ft
from . import lafortune as lf
from . import projection as pj

#: Bases per group: three diffuse (one per channel) then three lobe widths.
DIFFUSE_BASES = 3
LOBE_WIDTHS = 3


def _log_peak(params: np.ndarray) -> np.ndarray:
    """``N log lobe_base`` per channel and lobe, ``(..., K, 3)`` (the layout of
    :func:`lafortune.split_params`): log of each lobe's peak value."""
    return np.swapaxes(params[..., 3::3] * np.log(np.maximum(lf.lobe_base(params), 1e-12)), -1, -2)


def material_groups(cluster_params, colour_tolerance: float = 0.15, brightness_tolerance: float = 0.5,
                    peak_tolerance: float = 0.5) -> np.ndarray:
    """Group clusters that are one material at different lobe widths.

    Two clusters are linked when their diffuse chromaticities differ by less than
    ``colour_tolerance`` (L1), their diffuse brightness (sum of rho_d) by less than
    ``brightness_tolerance`` in log, and their lobe peaks by less than ``peak_tolerance`` in log
    (mean over channels); groups are the connected components.

    Parameters
    ----------
    cluster_params : (C, 3, P) cluster BRDFs.

    Returns
    -------
    group : (C,) int64, group id per cluster (0 .. G-1, in order of first cluster).
    """
    cp = np.asarray(cluster_params, dtype=np.float64)
    rho = np.maximum(cp[:, :, 0], 1e-9)
    brightness = np.log(rho.sum(axis=1))
    chroma = rho / rho.sum(axis=1, keepdims=True)
    peak = _log_peak(cp).sum(axis=-2).mean(axis=-1)  # lobes summed, channels averaged
    # pairwise over a handful of clusters, then connected components
    linked = ((np.abs(chroma[:, None] - chroma[None]).sum(axis=-1) < colour_tolerance)
              & (np.abs(brightness[:, None] - brightness[None]) < brightness_tolerance)
              & (np.abs(peak[:, None] - peak[None]) < peak_tolerance))
    _, group = connected_components(sparse.csr_matrix(linked), directed=False)
    return group.astype(np.int64)  # numbered in order of each group's first cluster


def group_bases(cluster_params, group, delta: float = 0.25):
    """Per-cluster bases shared by the clusters of a group, and each cluster's own weights.

    Parameters
    ----------
    cluster_params : (C, 3, P) cluster BRDFs (any lobe count K).
    group : (C,) int from :func:`material_groups`.
    delta : the lobe bases span the group's exponents times ``1 - delta`` to ``1 + delta``.

    Returns
    -------
    basis : (C, 6, 3, P) float64: rho_d of the group in channel 0, 1, 2 alone (no lobe), then
        the group's lobes (each lobe's mean shape ``(c_xy, c_z) / max(|c_xy|, |c_z|)`` and peak) at
        three exponents.
    nbasis : (C,) int64, all 6.
    prior : (C, 6) float64, weights that reproduce each cluster's BRDF approximately in its
        basis (its rho_d per channel; its exponent interpolated between the two nearest lobe
        widths, in log): the ridge target where nothing is measured.
    """
    cp = np.asarray(cluster_params, dtype=np.float64)
    n_c, _, p = cp.shape
    b = DIFFUSE_BASES + LOBE_WIDTHS
    basis = np.zeros((n_c, b, 3, p))
    prior = np.zeros((n_c, b))
    rho_d, cxy, cz, n = lf.split_params(cp)  # (C, 3), (C, K, 3) each
    for g in np.unique(group):  # loop over groups (a handful)
        members = np.flatnonzero(group == g)
        rho_g = rho_d[members].mean(axis=0)
        log_n = np.log(np.maximum(n[members], 1e-6))  # (m, K, 3)
        # a lobe's peak is lobe_base^N; its shape is (cxy, cz) / lobe_base
        base = np.maximum(np.swapaxes(lf.lobe_base(cp[members]), -1, -2), 1e-12)  # (m, K, 3)
        log_peak = _log_peak(cp[members]).mean(axis=0)  # (K, 3)
        shape_xy, shape_z = (cxy[members] / base).mean(axis=0), (cz[members] / base).mean(axis=0)
        widths = np.linspace(log_n.min(axis=(0, 2)) + np.log(1 - delta),
                             log_n.max(axis=(0, 2)) + np.log(1 + delta), LOBE_WIDTHS)  # (W, K)
        for k in members:
            for c in range(3):
                basis[k, c, c, 0] = rho_g[c]
                prior[k, c] = rho_d[k, c] / rho_g[c] if rho_g[c] > 0 else 0.0
            for j in range(LOBE_WIDTHS):
                exponent = np.exp(widths[j])[:, None] * np.ones((1, 3))  # (K, 3)
                lobe_base = np.exp(log_peak / exponent)
                basis[k, DIFFUSE_BASES + j] = lf.join_params(np.zeros(3), shape_xy * lobe_base,
                                                             shape_z * lobe_base, exponent)
            own = np.log(np.maximum(n[k], 1e-6)).mean()
            grid = widths.mean(axis=1)
            j = int(np.clip(np.searchsorted(grid, own), 1, LOBE_WIDTHS - 1))
            a = float(np.clip((own - grid[j - 1]) / max(grid[j] - grid[j - 1], 1e-12), 0.0, 1.0))
            prior[k, DIFFUSE_BASES + j - 1] = 1.0 - a
            prior[k, DIFFUSE_BASES + j] = a
    return basis, np.full(n_c, b, np.int64), prior


def surface_voxels(position, group_of_lumitexel, voxel: float):
    """Sparse voxels of the surface, one set per group.

    Returns
    -------
    voxel_of : (L,) int64, voxel of each lumitexel; voxel_group : (V,) int64;
    centre : (V, 3) float64, mean position of each voxel's lumitexels.
    """
    position = np.asarray(position, dtype=np.float64)
    cell = np.floor(position / voxel).astype(np.int64)
    key = np.concatenate([np.asarray(group_of_lumitexel, np.int64)[:, None], cell], axis=1)
    unique, voxel_of = np.unique(key, axis=0, return_inverse=True)
    voxel_of = voxel_of.ravel()
    counts = np.bincount(voxel_of, minlength=len(unique))
    centre = np.zeros((len(unique), 3))
    np.add.at(centre, voxel_of, position)
    return voxel_of, unique[:, 0], centre / counts[:, None]


def gaussian_voxel_matrix(centre, voxel_group, sigma: float) -> sparse.csr_matrix:
    """(V, V) sparse Gaussian weights ``exp(-d^2 / 2 sigma^2)`` between voxels of one group
    within ``3 sigma`` (diagonal 1)."""
    rows, cols, vals = [], [], []
    for g in np.unique(voxel_group):
        idx = np.flatnonzero(voxel_group == g)
        tree = cKDTree(centre[idx])
        near = tree.sparse_distance_matrix(tree, 3.0 * sigma, output_type="coo_matrix")
        rows += [idx[near.row], idx]
        cols += [idx[near.col], idx]
        vals += [np.exp(-0.5 * (near.data / sigma) ** 2), np.ones(len(idx))]  # zero distances drop out
    shape = (len(centre), len(centre))
    return sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=shape)


def interpolate_voxels(values, centre, voxel_group, position, group_of_lumitexel, voxel: float, k: int = 8):
    """Values at lumitexels from the ``k`` nearest voxel centres of their group (Gaussian weights
    of width one voxel): smooth where a nearest-voxel lookup would leave voxel-sized steps.

    values : (V, q); returns (L, q) float64.
    """
    out = np.zeros((len(position), values.shape[1]))
    for g in np.unique(voxel_group):
        vox = np.flatnonzero(voxel_group == g)
        lum = np.flatnonzero(group_of_lumitexel == g)
        if len(lum) == 0:
            continue
        kk = min(k, len(vox))
        dist, near = cKDTree(centre[vox]).query(np.asarray(position, np.float64)[lum], k=kk)
        dist, near = dist.reshape(len(lum), kk), near.reshape(len(lum), kk)
        weight = np.exp(-0.5 * (dist / voxel) ** 2) + 1e-300
        weight /= weight.sum(axis=1, keepdims=True)
        out[lum] = np.einsum("lk,lkq->lq", weight, values[vox][near])
    return out


def project_surface(basis, nbasis, prior, group, cluster, offsets, u, v, r, position, sigma: float,
                    intensity_weight: float = ft.DEFAULT_INTENSITY_WEIGHT, ridge: float = pj.DEFAULT_RIDGE,
                    fine_ridge: float = 1.0, fixed_peak: bool = True, voxels_per_sigma: float = 2.5):
    """Eq. 7 with the lobe weights pooled over the surface (see the module docstring).

    Parameters
    ----------
    basis, nbasis, prior : from :func:`group_bases`.
    group : (C,) int group per cluster; cluster : (L,) int cluster per lumitexel.
    offsets, u, v, r : the lumitexel samples (:mod:`fitting` layout; r may carry the censored column).
    position : (L, 3) float surface positions.
    sigma : Gaussian width of the surface pooling, in scene units.
    ridge : ridge of the voxel solves towards the clusters' own weights, and of each lumitexel's
        diffuse weights towards its pooled ones (relative to the mean diagonal of the normal matrix).
    fine_ridge : ridge of each lumitexel's lobe weights towards its pooled ones (relative).
    fixed_peak : rescale each lumitexel's lobe weights to its cluster's lobe sum.
    voxels_per_sigma : voxel size is ``sigma / voxels_per_sigma``.

    Returns
    -------
    weights : (L, B) float32
    sse : (L,) float64, plain (RGB) SSE per lumitexel with its weights (uncensored samples).
    """
    sel = ft._sel(offsets, None)
    u, v, r = ft._arrays(u, v, r)
    basis = np.ascontiguousarray(basis, dtype=np.float64)
    nbasis = np.ascontiguousarray(nbasis, np.int64)
    cluster = np.ascontiguousarray(cluster, np.int32)
    n_lum, b = len(sel), basis.shape[1]
    prior_l = np.ascontiguousarray(np.asarray(prior, np.float64)[cluster])
    group_l = np.asarray(group, np.int64)[cluster]
    ata = np.zeros((n_lum, b, b))
    atb = np.zeros((n_lum, b))
    with ft.threads_for(ft.sample_count(offsets, sel) * b):
        pj._normal_equations_kernel(basis, nbasis, cluster, sel, offsets, u, v, r,
                                    ft.error_matrix(intensity_weight), ata, atb)
    stack = pj.stack_normal_equations(ata, atb)
    voxel = sigma / voxels_per_sigma
    voxel_of, voxel_group, centre = surface_voxels(position, group_l, voxel)
    n_vox = len(centre)
    summed = np.zeros((n_vox, stack.shape[1]))
    np.add.at(summed, voxel_of, stack)
    pooled_a, pooled_b = pj.unstack_normal_equations(gaussian_voxel_matrix(centre, voxel_group, sigma) @ summed)
    voxel_prior = np.zeros((n_vox, b))
    np.add.at(voxel_prior, voxel_of, prior_l)
    voxel_prior /= np.bincount(voxel_of, minlength=n_vox)[:, None]
    # any cluster of the group stands for the voxel: they share the basis
    representative = np.array([np.flatnonzero(np.asarray(group) == g)[0] for g in range(int(np.max(group)) + 1)])
    voxel_cluster = np.ascontiguousarray(representative[voxel_group], np.int32)
    coarse = np.zeros((n_vox, b))
    pj._prior_solve_kernel(pooled_a, pooled_b, voxel_cluster, nbasis, np.ascontiguousarray(voxel_prior),
                           np.full(b, float(ridge)), coarse)
    del pooled_a, pooled_b
    target = np.ascontiguousarray(interpolate_voxels(coarse, centre, voxel_group, position, group_l, voxel))
    # own solve: the lobe weights are pulled to the neighbourhood's with ``fine_ridge``, the
    # diffuse ones only with ``ridge`` (albedo detail is measured well by every texel's samples)
    strength = np.full(b, float(ridge))
    strength[DIFFUSE_BASES:] = float(fine_ridge)
    weights = np.zeros((n_lum, b))
    pj._prior_solve_kernel(ata, atb, cluster, nbasis, target, strength, weights)
    if fixed_peak:
        lobes = slice(DIFFUSE_BASES, b)
        have = weights[:, lobes].sum(axis=1)
        want = prior_l[:, lobes].sum(axis=1)
        scale = np.where(have > 1e-9, want / np.maximum(have, 1e-9), 0.0)
        weights[:, lobes] *= scale[:, None]
        none = have <= 1e-9
        weights[none, lobes] = prior_l[none, lobes]
    sse = np.zeros((n_lum, 2))
    with ft.threads_for(ft.sample_count(offsets, sel) * b):
        pj._sse_kernel(basis, nbasis, cluster, sel, offsets, u, v, r, weights, sse)
    return weights.astype(np.float32), sse[:, 0]
