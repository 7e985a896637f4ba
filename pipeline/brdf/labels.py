"""Spatially coherent material labels: a graph cut over the surface, alternated with refits.

A lumitexel with 4-7 samples rarely sees its own highlight, so its samples alone cannot tell a
glossy material from a matte one of the same colour; its neighbours that did see a highlight
can. The labels are therefore the minimum of an energy over the surface graph (each lumitexel
joined to its ``k`` nearest neighbours in 3-D, which crosses UV seams)::

    E(labels) = sum_i D_i(label_i) + lambda * sum_(i,j) w_ij [label_i != label_j]     (Potts)

``D_i(c)`` is the weighted squared error (seed eq. 1) of lumitexel ``i``'s samples under
cluster ``c``'s BRDF, with the BRDF's diffuse part scaled by the best of a few factors around 1
(albedo varies inside a material; the lobe, which identifies the material, is kept as is).
Lumitexels without samples have ``D = 0`` and take their neighbours' label.

The energy is minimised by alpha-expansion (``gco-wrapper``, Boykov-Veksler-Zabih graph cuts:
a well-kept implementation with guarantees no hand-written ICM has), then every label's BRDF is
refitted on the lumitexels the labels give it (a glossy material's highlight texels and their
neighbours that saw only its diffuse part together pin both parts), and the two steps alternate.

``lambda`` has no unit of its own: it is a multiple (``smoothness``) of the median over
lumitexels of their best data term (:func:`potts_weight`), so it means the same on any capture,
at any exposure and sample count.
"""
from __future__ import annotations

import numpy as np

from . import fitting as ft

#: Integer resolution of one Potts unit in :func:`graph_cut`.
POTTS_UNITS = 100
#: Data-term margins, in Potts units, beyond which a lumitexel decides its label alone.
DECISIVE = 50.0
#: Diffuse scale factors tried in the data term (2^(k/4), k = -2..2: +-41 %, in even log steps).
DIFFUSE_SCALES = tuple(float(2.0 ** (k / 4.0)) for k in range(-2, 3))


def surface_graph(position: np.ndarray, neighbours: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Edges joining every point to its ``neighbours`` nearest points in 3-D.

    Parameters
    ----------
    position : (L, 3) float surface positions.
    neighbours : int, k of the k-nearest-neighbour graph.

    Returns
    -------
    edges : (E, 2) int32 unique pairs with ``edges[:, 0] < edges[:, 1]``.
    weights : (E,) float64 ``exp(-d^2 / (2 h^2))`` with ``h`` the median edge length, so that
        a neighbour twice as far as usual binds less.
    """
    from scipy.spatial import cKDTree

    position = np.asarray(position, dtype=np.float64)
    count = len(position)
    k = min(int(neighbours), count - 1)
    if k < 1:
        return np.zeros((0, 2), np.int32), np.zeros(0)
    distance, index = cKDTree(position).query(position, k + 1)
    first = np.repeat(np.arange(count), k)
    second = index[:, 1:].ravel()
    length = distance[:, 1:].ravel()
    pairs = np.stack([np.minimum(first, second), np.maximum(first, second)], axis=1)
    pairs, unique = np.unique(pairs, axis=0, return_index=True)
    length = length[unique]
    keep = pairs[:, 0] != pairs[:, 1]
    pairs, length = pairs[keep], length[keep]
    scale = max(float(np.median(length)), 1e-12) if len(length) else 1.0
    return pairs.astype(np.int32), np.exp(-0.5 * (length / scale) ** 2)


def data_terms(params, offsets, u, v, r, intensity_weight: float = ft.DEFAULT_INTENSITY_WEIGHT) -> np.ndarray:
    """``D_i(c)``: the summed weighted error of every lumitexel under every cluster BRDF.

    Parameters
    ----------
    params : (C, 3, P) float cluster BRDFs.
    offsets : (L+1,) int64; u, v, r : (S, 3) samples (``r`` may carry the censoring column).

    Returns
    -------
    (L, C) float64, the least error over :data:`DIFFUSE_SCALES` of the diffuse part; 0 for
    lumitexels without samples.
    """
    params = np.asarray(params, dtype=np.float64)
    counts = np.diff(offsets).astype(np.float64)
    best = None
    for scale in DIFFUSE_SCALES:
        scaled = params.copy()
        scaled[:, :, 0] *= scale
        mean = ft.lumitexel_errors(scaled, offsets, u, v, r, None, intensity_weight).astype(np.float64)
        best = mean if best is None else np.minimum(best, mean)
    return best * counts[:, None]


def potts_weight(unary: np.ndarray, smoothness: float) -> float:
    """``lambda``: ``smoothness`` times the median over lumitexels of their best data term.

    A label boundary then costs about one lumitexel's residual: a lumitexel whose samples
    prefer one label by more than that (it saw a highlight) decides for itself and pulls its
    neighbours; one whose labels fit about equally well (the usual case for twins of one colour
    away from their highlights) follows its neighbours. The residual is in the data's own units,
    so the weight means the same on any capture, exposure and sample count. (The median margin
    between the best and second-best label is no such scale: where twins exist it is ~0.)
    """
    if unary.shape[1] < 2 or len(unary) == 0:
        return 0.0
    best = np.min(unary, axis=1)
    best = best[best > 0]
    return float(smoothness * np.median(best)) if len(best) else 0.0


def graph_cut(unary: np.ndarray, edges: np.ndarray, weights: np.ndarray, potts: float) -> np.ndarray:
    """Labels minimising ``sum D + potts * sum w [l_i != l_j]`` by alpha-expansion.

    Parameters
    ----------
    unary : (L, C) float data terms; edges : (E, 2) int32 (i < j); weights : (E,) float.
    potts : float, lambda of the Potts term.

    Returns
    -------
    (L,) int32 labels.
    """
    import gco

    n_labels = unary.shape[1]
    if n_labels < 2 or potts <= 0 or len(edges) == 0:
        return np.argmin(unary, axis=1).astype(np.int32)
    # gco works in integers (its float mode rescales by the largest term, which rounds every
    # ordinary term and edge weight of a capture with a few bright highlights to 0). So: one
    # Potts unit = POTTS_UNITS integers; each lumitexel's terms relative to its best, capped at
    # DECISIVE Potts units (no neighbourhood can overturn more: a lumitexel has ~6-12 edges of
    # weight <= 1). Neither changes the minimiser; it keeps every sum far inside int32.
    relative = np.asarray(unary, dtype=np.float64) - np.min(unary, axis=1, keepdims=True)
    unary_int = np.round(np.minimum(relative / potts, DECISIVE) * POTTS_UNITS).astype(np.int32)
    weights_int = np.maximum(np.round(np.asarray(weights, np.float64) * POTTS_UNITS), 1).astype(np.int32)
    pairwise = (1 - np.eye(n_labels)).astype(np.int32)
    return gco.cut_general_graph(np.ascontiguousarray(edges, np.int32), weights_int, unary_int, pairwise,
                                 algorithm="expansion", down_weight_factor=1).astype(np.int32)


def coherent_labels(params, offsets, u, v, r, position, smoothness: float = 1.0, rounds: int = 4,
                    neighbours: int = 6, refit_size: int = 20000, refit_evals: int = 40,
                    intensity_weight: float = ft.DEFAULT_INTENSITY_WEIGHT, epsilon: float = 0.005,
                    seed: int = 0, progress=None, revive_dead_lobes: bool = False):
    """Alternate graph-cut labels and per-label refits (module docstring).

    Parameters
    ----------
    params : (C, 3, P) float candidate BRDFs (the clustering's).
    offsets : (L+1,) int64; u, v, r : (S, 3) samples; position : (L, 3) float.
    smoothness : float, lambda in units of the median best data term (:func:`potts_weight`).
    rounds : int, most cut / refit alternations; stops earlier when fewer than ``epsilon`` of
        the lumitexels change label.
    refit_size, refit_evals : lumitexels and objective evaluations of each label's refit.
    progress : optional callable(fraction).
    revive_dead_lobes : bool, see :func:`pipeline.brdf.fitting.fit_brdf`.

    Returns
    -------
    params : (C', 3, P) float64 refitted BRDFs of the labels in use (C' <= C).
    labels : (L,) int32.
    history : list of dicts per round (labels in use, changed fraction, lambda).
    """
    params = np.array(params, dtype=np.float64)
    counts = np.diff(offsets)
    measured = counts > 0
    edges, weights = surface_graph(position, neighbours)
    labels = np.full(len(counts), -1, np.int32)
    history = []
    lobes = (params.shape[-1] - 1) // 3
    for round_index in range(rounds):
        unary = data_terms(params, offsets, u, v, r, intensity_weight)
        potts = potts_weight(unary[measured], smoothness)
        cut = graph_cut(unary, edges, weights, potts)
        changed = float(np.mean(cut != labels))  # both numbered by the rows of ``params``
        used, labels = np.unique(cut, return_inverse=True)  # labels in use, renumbered
        labels = labels.astype(np.int32)
        params = params[used]
        for k in range(len(params)):
            members = ft.select_lumitexels(offsets, u, v, refit_size, seed=seed + 7 + k,
                                           candidates=np.flatnonzero(labels == k))
            if len(members):
                params[k] = ft.fit_brdf(offsets, u, v, r, members, lobes, init=params[k],
                                        intensity_weight=intensity_weight, maxeval=refit_evals,
                                        revive_dead_lobes=revive_dead_lobes).params
        history.append({"labels": int(len(params)), "changed": changed, "potts": potts})
        if progress is not None:
            progress((round_index + 1) / rounds)
        if changed < epsilon:
            break
    return params, labels, history
