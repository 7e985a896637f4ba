"""Physically plausible fitted BRDFs: energy conservation of every basis BRDF and texel blend.

A surface reflects at most the light it receives: the directional albedo (the fraction of
light from one incident direction reflected into the hemisphere) is at most 1 for every
incident direction. A fit to a few samples can violate that without any sample noticing (a
lobe far stronger than the light it was fitted to, a blend of bases that stacks their lobes),
and the asset then shows light under new directions that the object never reflects.

:func:`conserve_energy` enforces it, exactly and cheaply: the albedo is linear in a texel's
weights, so the albedo of every basis BRDF on a grid of incident angles
(:func:`pipeline.brdf.lafortune.directional_albedo`) gives every texel's by a matrix product.
A basis BRDF above 1 is scaled down (its weights scaled up by the same factor: the texels do
not change), then every texel whose blend is above 1 has its weights scaled down.
"""
from __future__ import annotations

import numpy as np

from . import lafortune as lf

#: Incident angles of the energy check: 0 to 89 degrees in 1-degree steps (the albedo of a
#: Lafortune BRDF is smooth in the incident angle; grazing is where sharp lobes peak).
INCIDENT_COSINES = np.cos(np.radians(np.arange(0.0, 90.0, 1.0)))


def scale_brdfs(params: np.ndarray, factor: np.ndarray) -> np.ndarray:
    """BRDFs multiplied by ``factor`` exactly: ``rho_d`` times it, each lobe's ``Cxy`` and
    ``Cz`` times ``factor^(1/N)`` (so ``(C b)^N`` is times ``factor``).

    Parameters
    ----------
    params : (..., 3, P) float; factor : (...) float > 0.

    Returns
    -------
    (..., 3, P) float64.
    """
    p = np.array(params, dtype=np.float64)
    f = np.asarray(factor, dtype=np.float64)[..., None]  # (..., 1): the same for all channels
    p[..., 0] *= f
    for lobe in range(lf.lobe_count(p)):
        n = p[..., 3 + 3 * lobe]
        root = f ** (1.0 / np.maximum(n, lf.N_MIN))
        p[..., 1 + 3 * lobe] *= root
        p[..., 2 + 3 * lobe] *= root
    return p


def max_albedo(params: np.ndarray) -> np.ndarray:
    """Largest directional albedo over channels and :data:`INCIDENT_COSINES`, shape ``(...)``."""
    return lf.directional_albedo(params, INCIDENT_COSINES).max(axis=(-1, -2))


def conserve_energy(basis: np.ndarray, basis_count: np.ndarray, weights: np.ndarray, cluster: np.ndarray,
                    chunk: int = 1 << 17) -> tuple[np.ndarray, np.ndarray, dict]:
    """Scale basis BRDFs and texel weights so that nothing reflects more than it receives.

    Parameters
    ----------
    basis : (C, B, 3, P) float basis BRDFs; basis_count : (C,) int valid slots per cluster.
    weights : (L, B) float non-negative weights; cluster : (L,) int cluster per lumitexel.
    chunk : lumitexels per matrix product (bounds memory: chunk x 3 x 90 floats).

    Returns
    -------
    basis : (C, B, 3, P) float64 with every valid basis BRDF's albedo <= 1.
    weights : (L, B) float32 with every texel's blend albedo <= 1 (on the incident grid).
    figures : dict, ``scaled_basis`` (how many basis BRDFs were scaled down) and
        ``scaled_texels`` (fraction of lumitexels whose weights were scaled down).
    """
    basis = np.asarray(basis, dtype=np.float64)
    weights = np.array(weights, dtype=np.float32)
    cluster = np.asarray(cluster)
    n_clusters, n_basis = basis.shape[:2]
    valid = np.arange(n_basis)[None, :] < np.asarray(basis_count)[:, None]
    albedo = lf.directional_albedo(basis, INCIDENT_COSINES)  # (C, B, 3, T)
    excess = np.where(valid, np.maximum(albedo.max(axis=(-1, -2)), 1.0), 1.0)  # (C, B)
    basis = scale_brdfs(basis, 1.0 / excess)
    albedo = albedo / excess[..., None, None]
    scaled = 0
    for k in range(n_clusters):
        members = np.flatnonzero(cluster == k)
        if len(members) == 0:
            continue
        weights[members] *= excess[k].astype(np.float32)  # the texels are unchanged so far
        table = albedo[k].reshape(n_basis, -1)  # (B, 3 T)
        for start in range(0, len(members), chunk):
            rows = members[start:start + chunk]
            blend = (weights[rows].astype(np.float64) @ table).max(axis=1)
            over = blend > 1.0
            weights[rows[over]] *= (1.0 / blend[over]).astype(np.float32)[:, None]
            scaled += int(over.sum())
    figures = {"scaled_basis": int((excess > 1.0).sum()), "scaled_texels": scaled / max(len(cluster), 1)}
    return basis, weights, figures
