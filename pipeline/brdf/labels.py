"""Spatially coherent material labels: a graph cut over the surface, alternated with refits.

A lumitexel with 4-7 samples rarely sees its own highlight, so its samples alone cannot tell a
glossy material from a matte one of the same colour; its neighbours that did see a highlight
can. The labels are therefore the minimum of an energy over the surface graph (each lumitexel
joined to its ``k`` nearest neighbours in 3-D, which crosses UV seams)::

    E(labels) = sum_i D_i(label_i) + lambda * sum_(i,j) w_ij [label_i != label_j]     (Potts)

``D_i(c)`` is the weighted squared error (seed eq. 1) of lumitexel ``i``'s samples under
cluster ``c``'s BRDF, with the BRDF's diffuse part scaled by the best factor within +-41 %
(exactly, :func:`pipeline.brdf.fitting.free_diffuse_errors`) and its lobe exponents by the best
of a few factors (albedo and roughness vary inside a material; the lobe's presence, colour and
peak identify it).
Lumitexels without samples have ``D = 0`` and take their neighbours' label.

**Twins and evidence.** A candidate may be the lobe-free twin of another (a matte material of
the same colour as a glossy one). Only a sample where the glossy candidate's lobe outweighs its
diffuse term can tell the two apart (:func:`lobe_probed`); a lumitexel with no such sample
carries no evidence either way, and both twins get the lesser of their two data terms there
(:func:`neutralise_twins`). Without that, the small systematic differences of a refitted
diffuse term decide for the thousands of texels that never saw a highlight: measured on the
shared gourd, the black twin of silver took 39 k never-lit silver texels and red matte stayed
mixed with enamel (purity 0.38 at ``smoothness`` 8). With it, those texels follow the
neighbours that did probe the lobe, and the Potts term alone shapes the regions between them.

The energy is minimised by alpha-expansion (``gco-wrapper``, Boykov-Veksler-Zabih graph cuts:
a well-kept implementation with guarantees no hand-written ICM has), then every label's BRDF is
refitted on the lumitexels the labels give it (a glossy material's highlight texels and their
neighbours that saw only its diffuse part together pin both parts), and the two steps alternate.
The alternating rounds cut a graph of cells of ~9 neighbouring lumitexels
(:func:`coarse_graph`, the same energy for labels constant per cell: ~10x fewer sites, and
never more than :data:`MAX_CELLS`), and one cut of the full graph then places the boundaries
lumitexel by lumitexel, on an object of over a million lumitexels solved on a band of cells
around them (:func:`band_cut`). Measured on the
shared gourd: relighting 0.42 against 0.57 with every round on the full graph (fewer, larger
regions and less churn between rounds); its fit stage took 104 s against 139 s (both with
another fit running beside it on the 2 cores).

``lambda`` has no unit of its own: it is a multiple (``smoothness``) of the median over
lumitexels of their best data term (:func:`potts_weight`), so it means the same on any capture,
at any exposure and sample count.
"""
from __future__ import annotations

import numpy as np

from . import fitting as ft
from . import lafortune as lf
from . import plausibility as pl

#: Integer resolution of one Potts unit in :func:`graph_cut`.
POTTS_UNITS = 100
#: Data-term margins, in Potts units, beyond which a lumitexel decides its label alone.
DECISIVE = 50.0
#: Range of the diffuse scale factor fitted per lumitexel in the data term (+-41 %, even in log).
DIFFUSE_RANGE = (2.0 ** -0.5, 2.0 ** 0.5)
#: Side of the cells of the coarse cut (:func:`coarse_graph`), in median surface-graph edges.
CELL_EDGES = 3.0
#: About the most cells of the coarse cut (:func:`coarse_graph`): 2^17, as many as an object
#: of ~1.2 M lumitexels has at :data:`CELL_EDGES`; a larger object gets larger cells.
MAX_CELLS = 1 << 17
#: Lumitexels above which the fine cut is solved on a band (:func:`band_cut`); below, on the
#: whole graph (~15 s at 2^20). The band reaches the full cut's energy (1e-6 on 7.5 M
#: lumitexels) but not its local optimum exactly: on the shared gourd and merl_gourd (~430 k)
#: it moved the relighting by -0.1 %, +0.1 % and -0.9 %, and merl_gourd's 99.9th-percentile
#: brightness ratio from 1.29 to 2.56, so smaller objects keep the full cut.
BAND_ABOVE = 1 << 20
#: Lumitexels of the sample the band cut's lambda (:func:`potts_weight`) is taken on.
POTTS_SAMPLE = 1 << 18
#: Rings of cells around a boundary the band cut (:func:`band_cut`) may move it through.
BAND_RINGS = 1
#: A lumitexel whose data term prefers another label than its cell's by more than this share
#: of its edges' Potts cost puts its cell into the band cut.
DISSENT = 0.5
#: Points per k-nearest-neighbour query of :func:`surface_graph` (bounds its tables: at 7.5 M
#: points the whole query and its pair arrays peaked 3.5 GB above the data).
GRAPH_CHUNK = 1 << 20
#: Lobe exponent factors tried in the data term (the same +-41 %): roughness varies inside a
#: material, and a texel whose samples see its lobe's tail must not pass for a lobe-free one
#: because its lobe is a little narrower than its cluster's.
LOBE_WIDTH_SCALES = (2.0 ** -0.5, 1.0, 2.0 ** 0.5)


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
    tree = cKDTree(position)
    keys, lengths = [], []
    for start in range(0, count, GRAPH_CHUNK):  # the query's (n, k+1) tables, a chunk at a time
        distance, index = tree.query(position[start:start + GRAPH_CHUNK], k + 1, workers=-1)
        first = np.repeat(np.arange(start, start + len(index)), k)
        second = index[:, 1:].ravel()
        # one int64 key per pair: np.unique on rows (axis=0) sorts a structured view, ~5x slower
        keys.append(np.minimum(first, second) * count + np.maximum(first, second))
        lengths.append(distance[:, 1:].ravel())
    del tree, distance, index, first, second
    key, unique = np.unique(np.concatenate(keys), return_index=True)
    del keys
    length = np.concatenate(lengths)[unique]
    del lengths, unique
    first, second = (key // count).astype(np.int32), (key % count).astype(np.int32)
    del key
    keep = first != second
    pairs, length = np.stack([first[keep], second[keep]], axis=1), length[keep]
    scale = max(float(np.median(length)), 1e-12) if len(length) else 1.0
    return pairs, np.exp(-0.5 * (length / scale) ** 2)


def label_terms(params, offsets, u, v, r, intensity_weight: float = ft.DEFAULT_INTENSITY_WEIGHT, sel=None):
    """``D_i(c)`` of every lumitexel and candidate, and whether its samples probe each lobe.

    Parameters
    ----------
    params : (C, 3, P) float candidate BRDFs.
    offsets : (L+1,) int64; u, v, r : (S, 3) samples (``r`` may carry the censoring column).
    sel : (n,) int lumitexels, None = all (then ``L`` below is ``n``).

    Returns
    -------
    unary : (L, C) float64, the summed weighted error (seed eq. 1) of the lumitexel's samples,
        the least over a diffuse factor in :data:`DIFFUSE_RANGE` and the lobe widths of
        :data:`LOBE_WIDTH_SCALES` (for candidates with a lobe); 0 for lumitexels without samples.
    probed : (L, C) bool, a sample of the lumitexel has a lobe value (summed over channels and
        lobes) of at least the candidate's diffuse value: a sample that would show its
        highlight. (A lobe a little narrower than the candidate's, seen in its tail, must not
        pass for no lobe there: :data:`LOBE_WIDTH_SCALES` in the data term sees to that.
        Requiring half the peak instead left too few matte texels with evidence: gourd red
        matte purity 0.36 against 0.89, measured while these labels were built.)
    """
    params = np.asarray(params, dtype=np.float64)
    return ft.width_terms(params, offsets, u, v, r, *DIFFUSE_RANGE, width_scales=LOBE_WIDTH_SCALES,
                          scaled=pl.lobe_peaks(params)[1] > 0,  # a lobe-free BRDF has no width
                          sel=sel, intensity_weight=intensity_weight)


def data_terms(params, offsets, u, v, r, intensity_weight: float = ft.DEFAULT_INTENSITY_WEIGHT) -> np.ndarray:
    """``D_i(c)``, (L, C) float64: the first half of :func:`label_terms`."""
    return label_terms(params, offsets, u, v, r, intensity_weight)[0]


def lobe_probed(params, offsets, u, v) -> np.ndarray:
    """(L, C) bool, the second half of :func:`label_terms` (no radiance needed)."""
    return label_terms(params, offsets, u, v, np.zeros((len(u), 3), np.float32))[1]


def pair_twins(params) -> np.ndarray:
    """Which lobe-free candidates are twins of which lobed ones: the same diffuse colour.

    "The same" is what :func:`data_terms` already treats as one material: every channel of
    ``rho_d`` within the range of :data:`DIFFUSE_RANGE` (+-41 %). Every such lobed candidate,
    not only the nearest: a texel that probed none of their lobes cannot tell any of them from
    the twin, and a glossy label left out would win such texels by the small differences of
    its refitted diffuse (measured on the gourd at half density with |M| = 4: the red matte's
    twin paired with a small enamel label of 3 k texels, the main enamel label took 31 k
    never-lit matte texels, matte purity 0.000). Re-paired after every refit: a twin whose
    glossy candidate fell out of use is judged against the glossy ones of its colour that
    remain.

    Parameters
    ----------
    params : (C, 3, P) float.

    Returns
    -------
    (C, C) bool, ``[twin, glossy]``.
    """
    params = np.asarray(params, dtype=np.float64)
    _, peak = pl.lobe_peaks(params)
    log_rho = np.log(np.maximum(params[:, :, 0], 1e-6))  # (C, 3)
    gap = np.abs(log_rho[:, None, :] - log_rho[None, :, :]).max(axis=-1)  # (C, C)
    return (gap <= np.log(DIFFUSE_RANGE[1]) + 1e-9) & (peak == 0)[:, None] & (peak > 0)[None, :]


def twin_matrix(twin_of) -> np.ndarray:
    """(C, C) bool ``[twin, glossy]`` from ``twin_of`` (C,) int: each candidate's glossy twin or -1."""
    twin_of = np.asarray(twin_of, np.int64)
    out = np.zeros((len(twin_of), len(twin_of)), bool)
    has = np.flatnonzero(twin_of >= 0)
    out[has, twin_of[has]] = True
    return out


def without_unseen_lobes(params) -> np.ndarray:
    """The BRDFs, with every lobe switched off in those whose lobes peak below their diffuse.

    :func:`label_terms` counts a sample as evidence of a lobe only where the lobe reaches the
    diffuse term; a lobe that peaks below it can never be evidenced, so such a label is a
    lobe-free one in all but name, and a compromise between a glossy and a matte material:
    refitted on the never-lit texels of the glossy one and the matte one (indistinguishable by
    their own samples), a weak lobe fits both a little better than either twin, and the Potts
    term then keeps both in it. As a lobe-free label it is paired with the glossy labels of its
    colour (:func:`pair_twins`) and the texels that probed a lobe decide.

    Parameters
    ----------
    params : (C, 3, P) float.

    Returns
    -------
    (C, 3, P) float64.
    """
    diffuse, peak = pl.lobe_peaks(params)
    return lf.without_lobes(params, (peak > 0) & (peak < diffuse))


def neutralise_twins(unary, probed, twins, copy: bool = True) -> np.ndarray:
    """Equal data terms for twin candidates where a lumitexel's samples cannot tell them apart.

    Parameters
    ----------
    unary : (L, C) float data terms; probed : (L, C) bool from :func:`lobe_probed`.
    twins : (C, C) bool ``[twin, glossy]`` (:func:`pair_twins`, :func:`twin_matrix`).
    copy : bool, False to change a float64 ``unary`` in place (a copy of a 7.5 M x 18 table is a
        gigabyte).

    Returns
    -------
    (L, C) float64: for every twin and the glossy candidates ``G`` it is paired with, wherever
    lumitexel ``i`` has no sample in the lobe of ``g`` in ``G``, ``D_i(g)`` and ``D_i(twin)``
    become the least of ``D_i(twin)`` and the ``D_i(g')`` of every ``g'`` it has none in.
    """
    out = np.array(unary, dtype=np.float64) if copy else np.asarray(unary, dtype=np.float64)
    for twin in np.flatnonzero(np.asarray(twins).any(axis=1)):  # a handful of labels
        blind = {g: ~probed[:, g] for g in np.flatnonzero(twins[twin])}
        least = out[:, twin].copy()
        for g, rows in blind.items():
            least[rows] = np.minimum(least[rows], out[rows, g])
        for g, rows in blind.items():
            out[rows, g] = least[rows]
        out[:, twin] = least
    return out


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


def coarse_graph(position: np.ndarray, edges: np.ndarray, weights: np.ndarray, cell_edges: float = CELL_EDGES,
                 max_cells: int | None = None):
    """Cells of nearby lumitexels and the graph between them, for a faster cut.

    Cells are the voxels of side ``cell_edges`` median edge lengths that hold lumitexels (about
    ``cell_edges^2`` of them on a surface), larger where that would make more than about
    ``max_cells`` cells (the coarse cut then costs the same on any object; the band cut of
    :func:`band_cut` places the boundaries); two cells are joined by the summed weight of the
    fine edges between them. For labels constant in every cell, the Potts energy of the cell
    graph (with summed data terms) is exactly the fine graph's, so a cut of ~10x fewer sites
    finds the regions, and one fine cut then places their boundaries texel by texel.

    Parameters
    ----------
    position : (L, 3) float; edges : (E, 2) int, weights : (E,) float from :func:`surface_graph`.
    cell_edges : float, least cell side in median edge lengths.
    max_cells : int, about the most cells (None: :data:`MAX_CELLS`).

    Returns
    -------
    cell : (L,) int64 cell of each lumitexel; cell_edges_out : (E', 2) int32; cell_weights : (E',)
        float64.
    """
    position = np.asarray(position, dtype=np.float64)
    if len(edges) == 0:
        return np.arange(len(position)), np.zeros((0, 2), np.int32), np.zeros(0)
    length = np.median(np.linalg.norm(position[edges[:, 0]] - position[edges[:, 1]], axis=1))
    # a lumitexel covers about length^2 of surface: cells of side s hold ~(s / length)^2 of them
    cells_side = max(float(cell_edges), float(np.sqrt(len(position) / (max_cells or MAX_CELLS))))
    side = max(float(length) * cells_side, 1e-12)
    voxel = np.floor((position - position.min(axis=0)) / side).astype(np.int64)
    extent = voxel.max(axis=0) + 1
    _, cell = np.unique((voxel[:, 0] * extent[1] + voxel[:, 1]) * extent[2] + voxel[:, 2], return_inverse=True)
    cell = cell.ravel()
    n_cells = int(cell.max()) + 1
    a, b = cell[edges[:, 0]], cell[edges[:, 1]]
    across = a != b
    key, inverse = np.unique(np.minimum(a, b)[across] * n_cells + np.maximum(a, b)[across], return_inverse=True)
    pairs = np.stack([key // n_cells, key % n_cells], axis=1)
    summed = np.bincount(inverse.ravel(), weights=np.asarray(weights, np.float64)[across], minlength=len(pairs))
    return cell, pairs.astype(np.int32), summed


def graph_cut(unary: np.ndarray, edges: np.ndarray, weights: np.ndarray, potts: float,
              decisive: float = DECISIVE) -> np.ndarray:
    """Labels minimising ``sum D + potts * sum w [l_i != l_j]`` by alpha-expansion.

    Parameters
    ----------
    unary : (L, C) float data terms; edges : (E, 2) int32 (i < j); weights : (E,) float.
    potts : float, lambda of the Potts term.
    decisive : cap of each site's terms relative to its best, in Potts units (``inf`` for
        terms capped already, as the sums of :func:`coarse_graph` cells are).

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
    unary_int = np.round(np.minimum(relative / potts, decisive) * POTTS_UNITS).astype(np.int32)
    weights_int = np.maximum(np.round(np.asarray(weights, np.float64) * POTTS_UNITS), 1).astype(np.int32)
    pairwise = (1 - np.eye(n_labels)).astype(np.int32)
    return gco.cut_general_graph(np.ascontiguousarray(edges, np.int32), weights_int, unary_int, pairwise,
                                 algorithm="expansion", down_weight_factor=1).astype(np.int32)


def cell_sums(unary: np.ndarray, cell: np.ndarray, potts: float) -> np.ndarray:
    """Every cell's summed data terms ``(n_cells, C)``, each lumitexel's relative to its best and
    capped at :data:`DECISIVE` Potts units as :func:`graph_cut` caps them (uncapped without a
    Potts weight). One label at a time: a relative copy of the whole table was a gigabyte on a
    7.5 M-lumitexel object."""
    best = unary.min(axis=1)
    cap = DECISIVE * potts if potts > 0 else np.inf
    n_cells = int(cell.max()) + 1 if len(cell) else 0
    out = np.empty((n_cells, unary.shape[1]))
    for label in range(unary.shape[1]):
        relative = unary[:, label] - best if potts > 0 else unary[:, label]
        out[:, label] = np.bincount(cell, weights=np.minimum(relative, cap), minlength=n_cells)
    return out


def band_of(unary: np.ndarray, edges: np.ndarray, weights: np.ndarray, potts: float, labels: np.ndarray,
            cell: np.ndarray, cell_pairs: np.ndarray, rings: int = BAND_RINGS, dissent: float = DISSENT) -> np.ndarray:
    """The lumitexels ``(L,) bool`` the band cut (:func:`band_cut`) is solved on.

    Every cell beside a cell of another label, every cell holding a lumitexel that prefers
    another label than its cell's by more than ``dissent`` of the Potts cost of all its edges
    (a small patch of another material inside a cell), and ``rings`` rings of cells around
    those. Parameters as for :func:`band_cut`.
    """
    count = len(labels)
    labels = np.asarray(labels, np.int32)
    n_cells = int(cell.max()) + 1
    cell_label = np.zeros(n_cells, np.int32)
    cell_label[cell] = labels
    first, second = cell_pairs[:, 0], cell_pairs[:, 1]
    band = np.zeros(n_cells, bool)
    across = cell_label[first] != cell_label[second]
    band[first[across]] = True
    band[second[across]] = True
    degree = np.bincount(edges.ravel(), weights=np.repeat(np.asarray(weights, np.float64), 2), minlength=count)
    preference = unary[np.arange(count), labels] - unary.min(axis=1)
    band[cell[preference > dissent * potts * degree]] = True
    for _ in range(rings):
        grown = band.copy()
        grown[first[band[second]]] = True
        grown[second[band[first]]] = True
        band = grown
    return band[cell]


def cut_band(unary_inside: np.ndarray, inside: np.ndarray, edges: np.ndarray, weights: np.ndarray, potts: float,
             labels: np.ndarray) -> np.ndarray:
    """:func:`graph_cut` of the lumitexels ``inside (L,) bool`` (their data terms
    ``unary_inside (n_inside, C)``), every other lumitexel keeping its label. Edges from the band
    to the fixed lumitexels become data terms (their fixed neighbour's label costs nothing, any
    other its weight), so inside the band the energy is the full graph's. Returns (L,) int32."""
    labels = np.asarray(labels, np.int32)
    if not inside.any():
        return labels.copy()
    n_labels = unary_inside.shape[1]
    index = np.full(len(labels), -1, np.int64)
    index[inside] = np.arange(int(inside.sum()))
    sub_unary = np.array(unary_inside, dtype=np.float64)
    for near, far in ((edges[:, 0], edges[:, 1]), (edges[:, 1], edges[:, 0])):
        leaving = inside[near] & ~inside[far]
        rows, cost = index[near[leaving]], potts * np.asarray(weights, np.float64)[leaving]
        sub_unary += np.bincount(rows, weights=cost, minlength=len(sub_unary))[:, None]
        sub_unary -= np.bincount(rows * n_labels + labels[far[leaving]], weights=cost,
                                 minlength=sub_unary.size).reshape(sub_unary.shape)
    both = inside[edges[:, 0]] & inside[edges[:, 1]]
    sub_edges = np.stack([index[edges[both, 0]], index[edges[both, 1]]], axis=1).astype(np.int32)
    out = labels.copy()
    out[inside] = graph_cut(sub_unary, sub_edges, np.asarray(weights)[both], potts)
    return out


def band_cut(unary: np.ndarray, edges: np.ndarray, weights: np.ndarray, potts: float, labels: np.ndarray,
             cell: np.ndarray, cell_pairs: np.ndarray, rings: int = BAND_RINGS, dissent: float = DISSENT):
    """The fine cut of :func:`graph_cut`, solved on the lumitexels near the coarse labels'
    boundaries only (:func:`band_of`); every other lumitexel keeps its cell's label
    (:func:`cut_band`). Measured on a 7.5 M-lumitexel object: a band of 13 %, 12.6 s against
    165 s for the full cut, the same energy to 1e-6 and 99.98 % of the labels.

    Parameters
    ----------
    unary : (L, C) float; edges : (E, 2) int32; weights : (E,) float; potts : float, as for
        :func:`graph_cut`.
    labels : (L,) int, the coarse cut's labels (constant in every cell).
    cell : (L,) int; cell_pairs : (E', 2) int, from :func:`coarse_graph`.

    Returns
    -------
    labels : (L,) int32; band : float, the fraction of the lumitexels the cut was solved on.
    """
    inside = band_of(unary, edges, weights, potts, labels, cell, cell_pairs, rings, dissent)
    return cut_band(unary[inside], inside, edges, weights, potts, labels), float(inside.mean())


def coherent_labels(params, offsets, u, v, r, position, smoothness: float = 1.0, rounds: int = 4,
                    neighbours: int = 6, refit_size: int = 20000, refit_evals: int = 40,
                    intensity_weight: float = ft.DEFAULT_INTENSITY_WEIGHT, epsilon: float = 0.005,
                    seed: int = 0, progress=None, revive_dead_lobes: bool = False, twin_of=None):
    """Alternate graph-cut labels and per-label refits (module docstring).

    Parameters
    ----------
    params : (C, 3, P) float candidate BRDFs (the clustering's).
    twin_of : (C,) int or None, for each candidate the glossy candidate it is the lobe-free twin
        of (-1: none); their data terms are equal where no sample probes the lobe
        (:func:`neutralise_twins`). After the first round, twins are paired again by colour
        (:func:`pair_twins`). None: no twins.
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
    cell, cell_pairs, cell_weights = coarse_graph(position, edges, weights)
    labels = np.full(len(counts), -1, np.int32)
    history = []
    lobes = (params.shape[-1] - 1) // 3
    twins = twin_of is not None

    def unary_terms(round_index, sel=None):
        """Data terms of the lumitexels ``sel`` (None: all), twins neutralised."""
        unary, probed = label_terms(params, offsets, u, v, r, intensity_weight, sel=sel)
        if twins:
            pairs = twin_matrix(twin_of) if round_index == 0 else pair_twins(params)
            if pairs.any():
                unary = neutralise_twins(unary, probed, pairs, copy=False)
        return unary

    for round_index in range(rounds):
        unary = unary_terms(round_index)
        potts = potts_weight(unary[measured], smoothness)
        # the regions on the cell graph: each lumitexel's terms capped as in graph_cut, summed per cell
        cut = graph_cut(cell_sums(unary, cell, potts), cell_pairs, cell_weights, potts, decisive=np.inf)[cell]
        changed = float(np.mean(cut != labels))  # both numbered by the rows of ``params``
        used, labels = np.unique(cut, return_inverse=True)  # labels in use, renumbered
        labels = labels.astype(np.int32)
        params = ft.refit_labels(offsets, u, v, r, params[used], labels, lobes, refit_size, refit_evals, seed=seed + 7,
                                 intensity_weight=intensity_weight, revive_dead_lobes=revive_dead_lobes)
        if twins:
            params = without_unseen_lobes(params)
        history.append({"labels": int(len(params)), "changed": changed, "potts": potts})
        if progress is not None:
            progress((round_index + 1) / rounds)
        if changed < epsilon:
            break
    if len(params) > 1:  # boundaries texel by texel: one cut of the fine graph, near them
        if len(labels) > BAND_ABOVE:
            # the band from the last round's terms (on which these labels were cut); the refitted
            # BRDFs' terms only there, and lambda from a fixed-size sample of the lumitexels
            inside = band_of(unary, edges, weights, potts, labels, cell, cell_pairs)
            del unary
            sample = np.zeros(len(labels), bool)
            sample[np.flatnonzero(measured)[::max(1, int(measured.sum()) // POTTS_SAMPLE)]] = True
            rows = np.flatnonzero(inside | sample)
            unary_rows = unary_terms(len(history), rows)
            potts = potts_weight(unary_rows[sample[rows]], smoothness)
            fine = cut_band(unary_rows[inside[rows]], inside, edges, weights, potts, labels)
            band = float(inside.mean())
        else:
            unary = unary_terms(len(history))
            potts = potts_weight(unary[measured], smoothness)
            fine, band = graph_cut(unary, edges, weights, potts), 1.0
        used, labels = np.unique(fine, return_inverse=True)
        labels = labels.astype(np.int32)
        params = params[used]
        history.append({"labels": int(len(params)), "changed": None, "potts": potts, "fine": True, "band": band})
    return params, labels, history
