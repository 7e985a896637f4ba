"""Top-level material fit: lumitexels -> clusters -> per-lumitexel projections (the fit stage's API).

Steps (``MaterialFit.timings`` keys)
    select   seed 6.1: ``subset_size`` lumitexels, biased to likely highlights
    cluster  seed 6.2-6.4 on the subset (:mod:`clustering`), including the average BRDF
    assign   eq. 5 over ALL lumitexels (argmin of eq. 1); lumitexels without samples take the
             cluster of a 4-neighbour texel that has samples, else cluster 0
    refit    seed 6.1 "refit on more": every cluster refitted on up to ``refit_size`` of its
             lumitexels (highlight-biased again), the extra lobe tried when ``lobes="auto"``,
             then one more eq. 5 assignment of all lumitexels
    labels   coherent labels over the surface (:mod:`labels`, ``coherent_labels``): graph cuts
             alternated with refits, the clusters' lobe-free twins among the candidates, less
             any label made of other labels' highlight texels; kept only where they predict
             held-out shots better than the clusters
    project  seed 7: per-cluster bases, NNLS weights for every lumitexel; with shots known, a
             cluster keeps them only where they predict held-out shots better than its BRDF
    pfa      seed 7.1: bases refined on up to ``pfa_subset`` lumitexels per cluster, everything
             re-projected; a cluster keeps its refined basis only if the error over all of its
             lumitexels went down (so F-RMS <= P-RMS by construction) and, with the shots
             known, the held-out shots' error too
    rms      1-RMS (one pass over all samples); C-, P- and F-RMS come out of the projection
             kernel (plain normal equations accumulated next to the weighted ones)
    lobe_shapes  a colour channel's lobes in the shape the other channels share where its
             highlight was far brighter and its samples do not object (``shared_lobe_shape``,
             :func:`plausibility.share_lobe_shapes`)
    peaks    optional (``cap_peaks``): texels' lobe peaks held to what their cluster's samples saw
    energy   optional (``conserve_energy``): directional albedo <= 1 everywhere
    project_rejected  a surface projection rejected by its safeguard (the texture projection
             that replaced it is ``project``): its validation only, when the held-out shots
             reject it (no solve of all lumitexels), else the whole projection
    other    what no step owns (arrays, the unmeasured texels' neighbours, packing the result)
    total    wall time of the whole call: the steps and ``other`` add up to it

Lumitexels without samples: cluster as above, weight 1 on the cluster's own BRDF (basis slot 0).

Censored samples (``censored``: saturated pixels, ``r`` a lower bound) take part with a
one-sided residual in every fit, assignment and PFA objective, enter the projection only where
the cluster BRDF under-predicts them (:func:`projection._censored_target`), and are left out of
the RMS figures, which are over the uncensored samples.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from typing import Annotated, Literal

import numpy as np

from ..configs import Fraction, NonNegativeFloat, NonNegativeInt, PositiveFloat, PositiveInt, Range, check_config
from ..errors import StageError
from . import clustering as cl
from . import fitting as ft
from . import labels as lb
from . import lafortune as lf
from . import plausibility as pl
from . import projection as pj
from . import surface_projection as sp

#: The surface projection is rejected (the texture projection taken) when its held-out RMS, or
#: without validation its training RMS, exceeds this many times the cluster BRDFs' RMS
#: (:func:`_project_on_surface`).
SURFACE_REJECT_FACTOR = 5.0


class FitError(StageError):
    """The fit stage cannot run: a bad option (raised when the config is built) or bad data."""


@dataclass(frozen=True)
class MaterialFitConfig:
    """Configuration of :func:`fit_materials` (the fit stage's options, ``svbrdf fit --help``).

    Checked when built (:func:`pipeline.configs.check_config`): a value outside a field's
    choices or range raises :class:`FitError`. Why the defaults are what they are:
    docs/stages.md, "Departures from the seed".
    """

    materials: PositiveInt | None = None
    """|M|, number of materials; clustering stops at 2|M| - 1 clusters. None: automatic
    (see :mod:`clustering`: a split must lower the error by ``split_margin``)."""
    lobes: PositiveInt | Literal["auto"] = "auto"
    """Lafortune lobes per BRDF, or "auto": a cluster gets a second lobe (a sharp and a broad
    one, as measured metals and paints need) when that lowers its error by more than
    ``lobe_margin`` (relative) and the two exponents differ by at least
    :data:`fitting.DISTINCT_LOBE_RATIO`. docs/stages.md has the measurements."""
    tau: PositiveFloat = 0.5
    """Eq. 4 split scale, in units of the per-lumitexel parameter spread."""
    epsilon: Fraction = 0.01
    """Global reclustering stops when fewer than this fraction of lumitexels change cluster."""
    max_global_iterations: NonNegativeInt = 10
    """Upper bound on global reclustering iterations per split."""
    subset_size: PositiveInt = 4000
    """Seed 6.1: lumitexels used for clustering."""
    refit_size: PositiveInt = 20000
    """Seed 6.1: lumitexels per cluster for the final refit."""
    basis_size: PositiveInt = 6
    """m: at most this many basis BRDFs per cluster (own, 2 variants, neighbours, similar)."""
    pfa_iterations: NonNegativeInt = 40
    """Objective evaluations of the PFA refinement per cluster (0 disables PFA)."""
    pfa_subset: PositiveInt = 1500
    """Lumitexels per cluster used by the PFA refinement."""
    seed: int = 0
    """Seed of every random choice (same input and seed -> same output)."""
    intensity_weight: NonNegativeFloat = ft.DEFAULT_INTENSITY_WEIGHT
    """s of eq. 1 (intensity vs colour error), see :mod:`fitting`."""
    split_margin: NonNegativeFloat = 0.02
    """Automatic |M|: minimum error decrease of a split, relative to the single-BRDF error."""
    lobe_margin: NonNegativeFloat = 0.05
    """lobes="auto": minimum relative error decrease for a second lobe."""
    max_clusters: PositiveInt = 32
    """Cap on the number of clusters in automatic mode."""
    cluster_folds: NonNegativeInt = 4
    """Automatic |M| with the samples' shots known: every ``cluster_folds``-th shot is held out
    while clustering, and |M| is the fewest clusters that predict them within
    ``validation_margin`` of the best (see :mod:`clustering`). 0 or 1: training error only."""
    validation_margin: NonNegativeFloat = 0.02
    """Automatic |M|: held-out error allowed above the best clustering's (relative)."""
    variant_delta: NonNegativeFloat = 0.2
    """Relative rho_d / N change of the two variant BRDFs in each basis."""
    projection_radius: NonNegativeInt = 2
    """Spatial pooling of the projection: each texel's weights also fit the samples of its
    same-cluster neighbours within this many texels (Gaussian weights, sigma = radius / 2).
    0 = the seed's per-lumitexel projection. See :func:`projection.project_pooled`."""
    projection_ridge: NonNegativeFloat = 0.01
    """Ridge of the projection (eq. 7) towards the cluster's own BRDF, relative to each
    lumitexel's normal matrix: keeps weights bounded where a few samples cannot pin them
    (0 = plain NNLS, the seed's)."""
    projection: Literal["auto", "surface", "texture"] = "auto"
    """How eq. 7 is regularised: "auto" (surface when lumitexels have fewer than
    ``surface_below_samples`` samples on average and the BRDFs have one lobe, else texture: on
    measured two-lobe BRDFs the surface projection was not better overall, see docs/stages.md), "surface" (:mod:`surface_projection`: clusters of one material share a
    basis of diffuse channels and lobe widths, a broader second lobe a basis of its own, lobe
    weights pooled over the surface with a Gaussian of ``surface_sigma``, the sharpest lobe's
    peak fixed per cluster with ``fixed_peak``; needs surface positions) or "texture" (the
    seed's per-cluster bases of :mod:`projection`, pooled in texture space over
    ``projection_radius``, then PFA)."""
    surface_below_samples: NonNegativeFloat = 16.0
    """projection="auto": average samples per lumitexel below which the surface projection is
    taken (sparse sampling); at or above it, the texture projection and PFA (dense sampling,
    e.g. a light stage)."""
    surface_sigma: PositiveFloat = 0.02
    """Surface pooling width, as a fraction of the diagonal of the object's bounding box."""
    surface_levels: tuple[PositiveFloat, ...] = (4.0, 2.0, 1.0, 0.5)
    """Surface projection: pooling widths (times ``surface_sigma``), coarse to fine, after each
    whole cluster; each level's solve is pulled to the one before it, so a texel far from every
    observed highlight takes its cluster's pooled lobe."""
    lobe_widths: PositiveInt = 5
    """Surface projection: lobe bases per material, at exponents spread evenly in log over the
    material's range."""
    surface_ridge: NonNegativeFloat = 1.0
    """Surface projection: ridge of each texel's own solve towards its neighbourhood's weights
    (relative to its normal matrix; larger = smoother lobes)."""
    surface_coarse_ridge: tuple[NonNegativeFloat, ...] = (0.001, 0.003, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0)
    """Surface projection: ridge of the pooled (voxel) solves towards the level before, relative
    to the pooled normal matrix (small: a material's highlights lead; large: its clusters' own
    lobes do). Several values: each material takes the one that best predicts held-out shots
    (``validation_folds``); one value: used as is."""
    validation_folds: NonNegativeInt = 3
    """Surface projection: shots are split into this many folds (shot id modulo it) to choose
    ``surface_coarse_ridge`` per material: each fold is left out in turn and predicted."""
    fixed_peak: bool = True
    """Surface projection: every texel keeps its cluster's lobe peak (c^N); its samples choose
    the lobe width. Off for materials whose specular strength varies within a cluster."""
    lobe_width_delta: Annotated[float, Range(ge=0, lt=1)] = 0.25
    """Surface projection: the lobe bases span the group's exponents times 1 -/+ this."""
    projection_coarse_radius: NonNegativeInt = 0
    """Two-scale projection (:func:`projection.project_multiscale`): weights first from the
    same-cluster lumitexels of a wide texture-space window (two box filters of this half-width),
    then each texel's (pooled over ``projection_radius``) with a ridge of
    ``projection_coarse_ridge`` towards them. Highlights are seen by few texels; the wide
    window carries their lobe weights to the texels around. 0 = single scale."""
    projection_coarse_ridge: NonNegativeFloat = 0.3
    """Ridge of the fine step towards the coarse weights (relative, as ``projection_ridge``)."""
    validate_projection: bool = True
    """Texture projection with the samples' shots known (``cluster_folds`` > 1): a cluster keeps
    its blend of bases only where that predicts held-out shots better than its own BRDF by
    ``validation_margin``; elsewhere its lumitexels take the cluster BRDF. Where the model
    cannot follow the material (measured BRDFs), a per-texel blend fits the sampled directions
    and not the others."""
    refit_evals: NonNegativeInt = 40
    """Objective evaluations of warm-started refits during clustering."""
    final_evals: NonNegativeInt = 150
    """Objective evaluations of the final per-cluster refit."""
    revive_dead_lobes: bool = True
    """Every warm-started fit whose start has a lobe alive in one colour channel and dead in
    another (zero value and gradient: it never comes back) also tries the live lobe in every
    channel (:func:`fitting.shared_lobe_start`). The labels need it: a label is known by its
    lobe (docs/stages.md)."""
    coherent_labels: bool = True
    """Relabel lumitexels by a graph cut over the surface alternated with per-label refits
    (:mod:`labels`): a texel that never saw its highlight takes the material of neighbours that
    did. Candidates are the clustering's BRDFs and their lobe-free twins; the labels replace the
    clusters only when they predict held-out shots better (``cluster_folds``,
    ``validation_margin``). Needs positions."""
    label_smoothness: PositiveFloat = 8.0
    """Potts weight of the coherent labels, in units of the median lumitexel residual: a label
    boundary costs about as much as this many typical lumitexels' misfit."""
    label_rounds: PositiveInt = 4
    """Most graph-cut / refit alternations of the coherent labels."""
    grow_label_lobes: bool = True
    """Coherent labels: a label left lobe-free by the cut (whose lobes could not be evidenced
    sample by sample) is refitted with a broad lobe too, kept where that lobe peaks below the
    diffuse term and fits the label's samples better by ``lobe_margin``: a matte paint's broad
    sheen is seen a little in many samples."""
    conserve_energy: bool = False
    """Scale basis BRDFs and texel weights so that no directional albedo exceeds 1
    (:mod:`plausibility`). Off by default: why, in docs/stages.md."""
    shared_lobe_shape: bool = True
    """A colour channel of a cluster BRDF whose highlight is more than twice as bright as one
    lobe shape shared by all channels makes it takes that shape (``Cxy``, ``Cz``, ``N`` of the
    channel where the lobe is strongest over the samples, scaled by a least-squares factor),
    unless its own lobes fit its samples better by ``lobe_margin``
    (:func:`plausibility.share_lobe_shapes`): a channel fitted to its lobe's tail alone cannot
    grow a highlight of another colour than the samples show."""
    cap_peaks: bool = False
    """Hold every texel's BRDF peak (diffuse plus lobe peaks, summed over RGB) to twice the
    brightest ``f_r`` among its cluster's samples (:func:`plausibility.observed_peaks`): a lobe
    fitted to its tail alone cannot become far brighter than anything the material was seen to
    reflect. Clusters with clipped samples are exempt. Off by default: on sparse captures the
    brightest sample is far below the true peak (docs/stages.md)."""

    def __post_init__(self):
        check_config(self, FitError, "fit")


@dataclass
class MaterialFit:
    """Result of :func:`fit_materials`."""

    cluster: np.ndarray
    """(L,) int32 cluster per lumitexel."""
    basis_params: np.ndarray
    """(C, B, 3, P) float32 per-cluster basis BRDFs; unused slots zero (and zero weight)."""
    weights: np.ndarray
    """(L, B) float32 non-negative weights into the basis of the lumitexel's cluster."""
    basis_count: np.ndarray
    """(C,) int32 valid basis BRDFs per cluster."""
    cluster_params: np.ndarray
    """(C, 3, P) float32 cluster BRDFs (basis slot 0 before PFA)."""
    lobe_count: int
    """K, lobes of every BRDF (clusters with fewer lobes carry zero lobes)."""
    rms_single: float
    """1-RMS: one average BRDF for all lumitexels."""
    rms_clusters: float
    """C-RMS: every lumitexel with its cluster BRDF."""
    rms_projected: float
    """P-RMS: projection onto the cluster bases."""
    rms_pfa: float
    """F-RMS: projection onto the PFA-refined bases."""
    rms_by_cluster_count: list = field(default_factory=list)
    """[(clusters, rms)] along the splitting (on the clustering subset)."""
    timings: dict = field(default_factory=dict)
    """Seconds per step."""
    single_params: np.ndarray | None = None
    """(3, P) float32 the average BRDF."""
    projection: str = "texture"
    """The projection used ("surface" or "texture", see ``MaterialFitConfig.projection``)."""
    material_group: list = field(default_factory=list)
    """Surface projection: the material group of each cluster (clusters of one material)."""
    held_out_clusters: int | None = None
    """Automatic |M|: the clusters the held-out shots chose (before the labels), or None."""
    clusters_from_kept_shots: bool | None = None
    """Automatic |M|: whether the clusters are the held-out choice's own state (True) or the
    clustering of all shots stopped at its size (False); None without the shots."""
    energy_scaled_texels: float = 0.0
    """Fraction of lumitexels whose weights :func:`plausibility.conserve_energy` scaled down."""
    labels_kept: bool | None = None
    """Coherent labels: whether they replaced the clusters (None: not tried)."""
    labels_heldout_gain: float | None = None
    """Coherent labels: relative decrease of the held-out shots' error against the clusters (on
    the thinned copy when they were rejected there, see ``labels_screened_on``)."""
    labels_screened_on: int = 0
    """Coherent labels: lumitexels of the thinned copy they were first tried on (an object of
    more than ``materials.LABELS_SCREENED_ABOVE``); 0 when the whole object was the only run."""
    labels_dropped: int = 0
    """Coherent labels: labels made of other labels' highlight texels, dropped because they
    predicted those texels' held-out samples no better (``materials._without_highlight_labels``;
    on the thinned copy when the labels were rejected there)."""
    peak_capped_texels: float = 0.0
    """Fraction of lumitexels whose lobes :func:`plausibility.cap_peaks` scaled down."""
    projected: list = field(default_factory=list)
    """Texture projection: per cluster, whether it kept its blend of bases (False: the held-out
    shots preferred the cluster BRDF, ``validate_projection``); empty for the surface projection."""
    pooling_ridge: list = field(default_factory=list)
    """Surface projection: the pooling ridge each cluster's group took (leave-shots-out choice
    among ``MaterialFitConfig.surface_coarse_ridge``)."""
    surface_validated_on: int = 0
    """Surface projection: lumitexels its validation and safeguard saw (all of them, or a random
    ``surface_projection.THINNED_LUMITEXELS`` of a larger object); 0 when it was not validated."""

    def to_dict(self) -> dict:
        """JSON-friendly summary (figures, timings, cluster BRDFs; no per-lumitexel arrays)."""
        d = {k: v for k, v in asdict(self).items()
             if k not in ("cluster", "weights", "basis_params", "single_params")}
        d["cluster_params"] = np.asarray(self.cluster_params).tolist()
        d["basis_count"] = np.asarray(self.basis_count).tolist()
        d["cluster_sizes"] = np.bincount(self.cluster, minlength=len(self.cluster_params)).tolist()
        d["rms_by_cluster_count"] = [[int(c), float(r)] for c, r in self.rms_by_cluster_count]
        d["lumitexels"] = int(len(self.cluster))
        return d


def _fill_empty(cluster, counts, texel):
    """Lumitexels without samples take the cluster of a 4-neighbour texel with samples, else 0."""
    empty = np.flatnonzero(counts == 0)
    if len(empty) == 0:
        return cluster
    texel = np.asarray(texel, dtype=np.int64)
    width = int(texel[:, 0].max()) + 3
    key = (texel[:, 1] + 1) * width + texel[:, 0] + 1  # +1 margin: no wrap-around at the edges
    order = np.argsort(key, kind="stable")
    skey = key[order]
    out = cluster.copy()
    out[empty] = 0
    found = np.zeros(len(empty), bool)
    for dk in (-1, 1, -width, width):
        want = key[empty] + dk
        pos = np.minimum(np.searchsorted(skey, want), len(skey) - 1)
        nb = order[pos]
        ok = (~found) & (skey[pos] == want) & (counts[nb] > 0)
        out[empty[ok]] = cluster[nb[ok]]
        found |= ok
    return out


def nearest_measured(position, counts):
    """For every lumitexel without samples, the index of the nearest (3D) one with samples.

    Parameters
    ----------
    position : (L, 3) float surface positions; counts : (L,) samples per lumitexel.

    Returns
    -------
    empty : (e,) int64 lumitexels without samples; source : (e,) int64 their nearest measured
        lumitexel (texture space would cross UV seams; the surface does not).
    """
    from scipy.spatial import cKDTree

    empty = np.flatnonzero(counts == 0)
    measured = np.flatnonzero(counts > 0)
    if len(empty) == 0 or len(measured) == 0:
        return empty[:0], empty[:0]
    position = np.asarray(position)
    # an unbalanced, uncompacted tree (built in 1.2 s instead of 3.0 on the 2048² object's 7.5 M
    # lumitexels); of two equally near ones the lower index, so the answer is not the tree's
    # (every shared capture has such a tie)
    tree = cKDTree(np.asarray(position[measured], dtype=np.float64), balanced_tree=False, compact_nodes=False)
    k = min(2, len(measured))
    distance, nearest = (a.reshape(len(empty), k) for a in tree.query(np.asarray(position[empty], dtype=np.float64),
                                                                       k=k, workers=-1))
    if k == 2:
        tie = distance[:, 1] == distance[:, 0]
        nearest[tie, 0] = nearest[tie].min(axis=1)
    return empty, measured[nearest[:, 0]]


def _shots_of(offsets, sample_shot, rows) -> np.ndarray:
    """The shots of the samples of the lumitexels ``rows`` (a copy, in the order of
    :func:`fitting.gather_samples`), the mapped input's pages then released as
    ``gather_samples`` releases the samples'."""
    shots = np.asarray(sample_shot)[ft.sample_rows(ft._offsets(offsets), rows)]
    ft.release_pages(sample_shot)
    return shots


def _release_mapped(*arrays):
    """Drop the pages of the memory-mapped inputs among ``arrays`` from the resident set once a
    step that read them all over is done (:func:`fitting.release_pages`; the passes over every
    sample release theirs as they go): the fit holds its own arrays, not the lumitexels'."""
    for a in arrays:
        if a is not None:
            ft.release_pages(a)


def _assign_all(params, offsets, u, v, r, counts, texel, cfg, fill=None):
    cluster, _ = ft.best_brdfs(params, offsets, u, v, r, None, cfg.intensity_weight)
    if fill is not None and len(fill[0]):
        cluster[fill[0]] = cluster[fill[1]]
        return cluster
    return _fill_empty(cluster, counts, texel)


def _pad_lobes(params, k):
    """Append zero lobes (Cxy = Cz = 0, N = 1: base 0, contributes 0) up to k lobes."""
    p = np.asarray(params, dtype=np.float64)
    have = lf.lobe_count(p)
    if have >= k:
        return p
    zero = np.tile(np.array([0.0, 0.0, 1.0]), (k - have))
    return np.concatenate([p, np.broadcast_to(zero, p.shape[:-1] + zero.shape)], axis=-1)


def _rms(basis, weights, cluster, offsets, u, v, r, n_samples):
    sse = ft.assigned_sse(basis, weights, cluster, offsets, u, v, r, None, 1.0)
    return ft.rms_of(sse.sum(), n_samples), sse


def fit_materials(offsets, u, v, r, texel, config: MaterialFitConfig = MaterialFitConfig(),
                  progress=None, position=None, censored=None, sample_shot=None) -> MaterialFit:
    """Fit spatially varying materials to lumitexels (seed sections 5 - 7).

    Parameters
    ----------
    offsets : (L+1,) int64, samples of lumitexel i are rows offsets[i]:offsets[i+1]
    u, v : (S, 3) float32 local light / view directions; r : (S, 3) float32 f_r u_z
    texel : (L, 2) int32 (column, row) of each lumitexel
    config : MaterialFitConfig
    progress : optional callable(step_name: str, fraction: float)
    position : (L, 3) float, optional surface positions: lumitexels without samples then take
        the cluster and weights of the nearest measured lumitexel on the surface (else of a
        texel 4-neighbour, else cluster 0 with its own BRDF)
    censored : (S,) bool, optional: samples whose ``r`` is only a lower bound (clipped
        highlights); None = none
    sample_shot : (S,) int, optional: the shot of each sample, for the surface projection's
        leave-shots-out choice of its ridge (without it, the candidate nearest 0.01 is used)

    Returns
    -------
    MaterialFit
    """
    cfg = config
    report = progress or (lambda step, frac: None)
    offsets = ft._offsets(offsets)
    start = time.perf_counter()
    given_r = r
    u, v, r = ft._arrays(u, v, ft.with_censored(r, censored))
    if not np.may_share_memory(r, given_r):
        ft.release_pages(given_r)  # copied with the censoring column: the mapped pages are not read again
    n_lum = len(offsets) - 1
    counts = np.diff(offsets)
    n_samples = ft.uncensored_count(offsets, r)  # the RMS figures are over uncensored samples
    fill = nearest_measured(position, counts) if position is not None else None
    timings = {}
    k_cluster = 1 if cfg.lobes == "auto" else int(cfg.lobes)  # lobes of the clustering
    split_memo = []

    def shot_split(rows=None):
        """(kept, held-out) samples, every ``cluster_folds``-th shot held out, or None without
        shots: of every lumitexel (built once, for the automatic |M| and the labels' and the
        projection's checks) or of the lumitexels ``rows`` (their samples only, not kept)."""
        usable = sample_shot is not None and cfg.cluster_folds > 1
        if rows is not None:
            if not usable:
                return None
            return ft.split_by_shot(*ft.gather_samples(offsets, u, v, r, rows), _shots_of(offsets, sample_shot, rows),
                                    cfg.cluster_folds)
        if not split_memo:
            split_memo.append(ft.split_by_shot(offsets, u, v, r, sample_shot, cfg.cluster_folds) if usable else None)
        return split_memo[0]

    t = time.perf_counter()
    report("select", 0.0)
    sel = ft.select_lumitexels(offsets, u, v, cfg.subset_size, seed=cfg.seed)
    timings["select"] = time.perf_counter() - t

    t = time.perf_counter()
    report("cluster", 0.0)
    if len(sel) == 0:  # nothing measured at all: one neutral BRDF
        single = ft.initial_guesses(offsets, u, v, r, sel, k_cluster)[0]
        clus = cl.Clustering(params=single[None], assign=np.zeros(0, np.int32), sel=sel,
                             single=single, history=[])
        held_out_clusters = alternative = None
    else:
        clus, held_out_clusters, alternative = _cluster(offsets, u, v, r, sel, k_cluster, cfg, report,
                                                        shot_split() if cfg.materials is None else None)
    from_kept_shots = None if held_out_clusters is None else False
    _release_mapped(u, v, r, sample_shot)  # the subset fits read pages all over the samples
    timings["cluster"] = time.perf_counter() - t

    if alternative is not None:
        # automatic |M|: the clustering of all shots and the held-out choice's own state, both
        # refitted on a subset of fixed size (``refit_size / 4`` lumitexels per cluster,
        # ``refit_evals``: a tenth of the full refit's work); the second is taken when it then
        # fits every sample better (_cluster)
        screen = replace(cfg, refit_size=max(cfg.refit_size // 4, 1), final_evals=cfg.refit_evals)
        sse = [_assigned_sse_total(_refit_clusters(c.params, offsets, u, v, r, counts, texel, screen, fill, report,
                                                   timings)[0], offsets, u, v, r, cfg.intensity_weight)
               for c in (clus, alternative)]
        from_kept_shots = bool(sse[1] < (1.0 - cfg.validation_margin) * sse[0])
        if from_kept_shots:
            clus = alternative
    params, cluster = _refit_clusters(clus.params, offsets, u, v, r, counts, texel, cfg, fill, report, timings)
    lobes = lf.lobe_count(params)

    if cfg.coherent_labels and position is not None and params.shape[0] > 0 and lobes:
        t = time.perf_counter()
        report("labels", 0.0)
        params, cluster, label_figures = _coherent(params, cluster, offsets, u, v, r, position, shot_split,
                                                   lobes, cfg, lambda f: report("labels", f))
        _release_mapped(u, v, r, sample_shot)
        timings["labels"] = time.perf_counter() - t
    else:
        label_figures = {}

    if cfg.shared_lobe_shape and lobes:  # before the bases are built from them
        t = time.perf_counter()
        params = _share_lobe_shapes(params, cluster, offsets, u, v, r, cfg)
        _release_mapped(u, v, r)
        timings["lobe_shapes"] = time.perf_counter() - t

    mode = cfg.projection
    if mode == "auto":
        # two lobes: the seed's bases (the surface bases with their shoulder relit merl_gourd
        # |M| = 4 at 1.151 against 1.077, automatic |M| at 1.213 against 1.221: not better overall)
        few_samples = len(counts) and counts.mean() < cfg.surface_below_samples
        mode = "surface" if few_samples and lobes == 1 else "texture"
    if mode not in ("surface", "texture"):
        raise ValueError(f'projection must be "auto", "surface" or "texture", got {cfg.projection!r}')
    surface = mode == "surface" and position is not None
    pooling = {}
    projected = np.zeros(0, bool)
    if surface:
        basis, nbasis, weights, rms_clusters, rms_proj, rms_pfa = _project_on_surface(
            params, cluster, offsets, u, v, r, position, sample_shot, n_samples, cfg, report, timings, pooling)
        surface = basis is not None
        if not surface:
            timings["project_rejected"] = timings.pop("project")
    if not surface:
        basis, nbasis, weights, rms_clusters, rms_proj, rms_pfa, projected = _project_in_texture(
            params, cluster, offsets, u, v, r, texel, n_samples, cfg, report, timings,
            shot_split() if cfg.validate_projection else None)

    t = time.perf_counter()
    single = _pad_lobes(clus.single, lobes)
    ones = np.ones((n_lum, 1), np.float32)
    rms_single, _ = _rms(single[None, None], ones, np.zeros(n_lum, np.int32), offsets, u, v, r, n_samples)
    timings["rms"] = time.perf_counter() - t
    if fill is not None and len(fill[0]):  # unmeasured texels: the nearest measured one's BRDF
        weights[fill[0]] = weights[fill[1]]
    peak_capped = 0.0
    if cfg.cap_peaks and len(cluster):
        t = time.perf_counter()
        cap = pl.observed_peaks(offsets, u, r, cluster)
        cap = np.pad(cap, (0, max(0, basis.shape[0] - len(cap))), constant_values=np.inf)
        weights, peak_capped = pl.cap_peaks(basis, nbasis, weights, cluster, cap)
        params = pl.cap_brdf_peaks(params, cap[:params.shape[0]])
        timings["peaks"] = time.perf_counter() - t
    energy = {}
    if cfg.conserve_energy:
        t = time.perf_counter()
        basis, weights, energy = pl.conserve_energy(basis, nbasis, weights, cluster)
        params = pl.scale_brdfs(params, 1.0 / np.maximum(pl.max_albedo(params), 1.0))
        timings["energy"] = time.perf_counter() - t
    report("done", 1.0)
    timings["total"] = time.perf_counter() - start
    timings["other"] = max(timings["total"] - sum(v for k, v in timings.items() if k != "total"), 0.0)
    return MaterialFit(
        cluster=cluster, basis_params=basis.astype(np.float32), weights=weights,
        basis_count=nbasis.astype(np.int32), cluster_params=params.astype(np.float32),
        lobe_count=int(lobes), rms_single=rms_single, rms_clusters=rms_clusters,
        rms_projected=rms_proj, rms_pfa=rms_pfa,
        rms_by_cluster_count=[(int(c), float(x)) for c, x in clus.history],
        timings=timings, single_params=single.astype(np.float32),
        projection="surface" if surface else "texture",
        material_group=pooling.get("group", []) if surface else [],
        pooling_ridge=pooling.get("ridge", []) if surface else [], held_out_clusters=held_out_clusters,
        surface_validated_on=int(pooling.get("validated_on", 0)),
        clusters_from_kept_shots=from_kept_shots,
        energy_scaled_texels=float(energy.get("scaled_texels", 0.0)), peak_capped_texels=float(peak_capped),
        labels_kept=label_figures.get("labels_kept"), labels_heldout_gain=label_figures.get("labels_heldout_gain"),
        labels_screened_on=int(label_figures.get("labels_screened_on", 0)),
        labels_dropped=int(label_figures.get("labels_dropped", 0)),
        projected=[bool(x) for x in projected])


def _share_lobe_shapes(params, cluster, offsets, u, v, r, cfg: MaterialFitConfig) -> np.ndarray:
    """:func:`plausibility.share_lobe_shapes` of every cluster's BRDF on the samples of its own
    lumitexels (up to ``refit_size``, highlight-biased, as its refit), with ``lobe_margin``.
    (Judged on the directions of the whole object instead, a spike the cluster's samples never
    saw outweighs the lobe they did: measured on merl_gourd, a blue spike then set the shape.)

    Parameters
    ----------
    params : (C, 3, P) float; cluster : (L,) int.

    Returns
    -------
    (C, 3, P) float64.
    """
    out = np.array(params, dtype=np.float64)
    for k in range(len(out)):  # a handful of clusters
        members = ft.select_lumitexels(offsets, u, v, cfg.refit_size, seed=cfg.seed + 401 + k,
                                       candidates=np.flatnonzero(cluster == k))
        # gathered slice by slice, the mapped pages released: a cluster's members are spread
        # over the whole table (all of it resident at once otherwise: 2.4 GB at 2048²)
        _, su, sv, sr = ft.gather_samples(offsets, u, v, r, members)
        out[k] = pl.share_lobe_shapes(out[k], su, sv, sr, cfg.lobe_margin)
    return out


def _refit_clusters(params, offsets, u, v, r, counts, texel, cfg: MaterialFitConfig, fill, report, timings):
    """Seed 6.1's "refit on more": every lumitexel assigned (eq. 5), every cluster refitted on up
    to ``refit_size`` of its lumitexels, the second lobe tried with ``lobes="auto"``, then every
    lumitexel assigned again. Adds to ``timings["assign"]`` and ``timings["refit"]``.

    Returns
    -------
    params : (C, 3, P) float64 with the lobes of the BRDF that has most (zero lobes padded);
    cluster : (L,) int32.
    """
    t = time.perf_counter()
    report("assign", 0.0)
    params = np.array(params, dtype=np.float64)
    cluster = _assign_all(params, offsets, u, v, r, counts, texel, cfg, fill)
    timings["assign"] = timings.get("assign", 0.0) + time.perf_counter() - t
    t = time.perf_counter()
    auto_lobes = cfg.lobes == "auto"
    k_cluster = 1 if auto_lobes else int(cfg.lobes)
    refined = []
    for k in range(params.shape[0]):  # per cluster (a handful): refit on more lumitexels
        report("refit", k / params.shape[0])
        members = ft.select_lumitexels(offsets, u, v, cfg.refit_size, seed=cfg.seed + 1 + k,
                                       candidates=np.flatnonzero(cluster == k))
        if len(members) == 0:
            refined.append(params[k])
            continue
        fit1 = ft.fit_brdf(offsets, u, v, r, members, k_cluster, init=params[k],
                           intensity_weight=cfg.intensity_weight, maxeval=cfg.final_evals,
                           revive_dead_lobes=cfg.revive_dead_lobes)
        best = fit1.params
        if auto_lobes:
            starts = [ft.add_lobe(fit1.params, nf) for nf in (0.2, 5.0)]
            fit2 = ft.fit_brdf(offsets, u, v, r, members, 2, init=starts,
                               intensity_weight=cfg.intensity_weight, maxeval=cfg.final_evals,
                               revive_dead_lobes=cfg.revive_dead_lobes)
            # the one-lobe rival also starts from the two-lobe fit's stronger lobe: the two-lobe
            # fit starts from more points, and a gain that one lobe alone keeps is no second lobe
            # (measured on the gourd: a "second" lobe of peak < 0.005 won by a better first lobe)
            one = ft.fit_brdf(offsets, u, v, r, members, 1, init=[fit1.params, ft.strongest_lobe(fit2.params)],
                              intensity_weight=cfg.intensity_weight, maxeval=cfg.refit_evals,
                              revive_dead_lobes=cfg.revive_dead_lobes)
            if one.error < fit1.error:
                fit1, best = one, one.params
            if fit2.error < (1.0 - cfg.lobe_margin) * fit1.error and ft.distinct_lobes(fit2.params):
                best = fit2.params
        refined.append(best)
        _release_mapped(u, v, r)  # the members' samples lie on pages all over the arrays
    lobes = max(lf.lobe_count(p) for p in refined)
    params = np.stack([_pad_lobes(p, lobes) for p in refined])
    cluster = _assign_all(params, offsets, u, v, r, counts, texel, cfg, fill)
    timings["refit"] = timings.get("refit", 0.0) + time.perf_counter() - t
    return params, cluster


def _assigned_sse_total(params, offsets, u, v, r, intensity_weight) -> float:
    """Summed seed eq. 1 error of every lumitexel's samples under the BRDF that fits them best."""
    counts = np.diff(offsets).astype(np.float64)
    return float((ft.best_brdfs(params, offsets, u, v, r, None, intensity_weight)[1] * counts).sum())


#: Above this many lumitexels, coherent labels are first tried on a random thinned copy of
#: :data:`LABELS_SCREEN_SIZE` (:func:`surface_projection.thinned_lumitexels`): if those do not
#: predict the held-out shots better, the whole object's labels are not computed (issue 19: on
#: the 24 x 2048^2 object they took 117 s to be rejected). The surface graph of the copy joins
#: farther neighbours, and every weight of the cut is relative to the data terms
#: (:func:`labels.potts_weight`): the same object at a lower resolution. Objects up to this size
#: (every shared capture) take the one whole-object run.
LABELS_SCREENED_ABOVE = 1 << 20
#: Lumitexels of that thinned copy: the held-out gain is a mean over its texels, and the copy
#: is the size of the objects the whole-object run is judged on (the shared captures: 34 k to
#: 558 k lumitexels). On the 24 x 2048^2 object the gain was -17.9 % on 2^20 texels, -6.8 % on
#: 2^19 (-5.1 % once labels of highlight texels are dropped) and -7.4 % on the whole object.
#: From 2^19 to 2^18 the verdict held on every object it was measured on (the same screen run on
#: a copy of that size; the margin is 2 %): the 2048^2 object -5.1 -> -5.7 %, the 1024^2 one
#: -9.0 -> -5.9 %, and, thinned from their whole-object runs, gourd +99.4 -> +99.6 %,
#: merl_gourd +85.4 -> +74.1 %, the blob -48.4 -> -41.1 %; the screen took 26 -> 12 s at 2048^2.
LABELS_SCREEN_SIZE = 1 << 18


def _coherent(params, cluster, offsets, u, v, r, position, shot_split, lobes, cfg: MaterialFitConfig, progress):
    """Coherent labels (:mod:`labels`) from the clusters and their lobe-free twins, kept only
    if they predict held-out shots better than the clusters do.

    With the samples' shots known (and ``cluster_folds`` > 1), the labels are found on all but
    every ``cluster_folds``-th shot and both assignments predict those (each lumitexel in the
    cluster that fits its kept samples best; label BRDFs as refitted on the kept shots; the
    cluster BRDFs saw every shot, which favours them): the labels must lower the held-out
    error by ``validation_margin`` (the rule automatic |M| follows), else the clusters stay. A
    capture with one material and no twin (the DiLiGenT ball) so keeps its one cluster unless
    a second material really predicts better. Every label's BRDF is then refitted on all its
    lumitexels' samples like the clusters' (``final_evals``). An object of more than
    :data:`LABELS_SCREENED_ABOVE` lumitexels must first pass the same check on a thinned copy
    (:data:`LABELS_SCREEN_SIZE`).
    ``shot_split(rows=None)`` gives the kept and held-out samples of every lumitexel or of
    ``rows`` (None without shots).

    Returns
    -------
    params : (C', 3, P) float64; cluster : (L,) int32; figures : dict (``labels_kept``,
        ``labels_heldout_gain``: relative held-out error decrease, None without shots;
        ``labels_screened_on``: lumitexels of the thinned copy, 0 when none was used).
    """
    screened_on = 0
    rows = (sp.thinned_lumitexels(len(cluster), LABELS_SCREEN_SIZE, seed=cfg.seed)
            if len(cluster) > LABELS_SCREENED_ABOVE else None)
    thinned = None if rows is None else shot_split(rows)
    if thinned is not None:
        _, _, gain, dropped = _checked_labels(params, cluster[rows], position[rows], thinned, lobes, cfg,
                                              lambda f: progress(0.25 * f))
        screened_on = len(rows)
        if not gain > cfg.validation_margin:
            return params, cluster, {"labels_kept": False, "labels_heldout_gain": gain, "labels_screened_on": screened_on,
                                     "labels_dropped": dropped}
    whole_progress = progress if thinned is None else (lambda f: progress(0.25 + 0.75 * f))
    split = shot_split()
    data = split if split is not None else ((offsets, u, v, r), None)
    label_params, labels, gain, dropped = _checked_labels(params, cluster, position, data, lobes, cfg, whole_progress)
    figures = {"labels_kept": gain is None or gain > cfg.validation_margin, "labels_heldout_gain": gain,
               "labels_screened_on": screened_on, "labels_dropped": dropped}
    if not figures["labels_kept"]:
        return params, cluster, figures
    refined = ft.refit_labels(offsets, u, v, r, label_params, labels, lobes, cfg.refit_size, cfg.final_evals,
                              seed=cfg.seed + 301, intensity_weight=cfg.intensity_weight,
                              revive_dead_lobes=cfg.revive_dead_lobes)  # the final refit, as for the clusters
    if cfg.grow_label_lobes:
        refined = _grown_lobes(refined, labels, (offsets, u, v, r), lobes, cfg)
    return refined, labels.astype(np.int32), figures


def _grown_lobes(params, labels, samples, lobes: int, cfg: MaterialFitConfig):
    """The lobe-free labels' BRDFs ``(C, 3, P)`` refitted with a broad lobe (starts:
    :func:`_sheen_starts`), each kept where that lobe peaks below the diffuse term and fits the
    label's samples better by ``lobe_margin`` (the rule a second lobe follows); a float64 copy.

    During the cut a label's lobes are switched off when they peak below its diffuse term
    (:func:`labels.without_unseen_lobes`: no single sample can evidence such a lobe), so a
    matte paint's broad sheen never survives the rounds, and its label was relit without it.
    A label's final BRDF is a fit of all its samples, where a broad lobe seen a little in many
    of them is evidenced: the gourd's red matte label takes a lobe of exponent 5.4 peaking at
    0.017 in red against a diffuse of 0.158 (the truth: 3.8, 0.015 against 0.16). A grown lobe
    peaking above the diffuse is not kept: such a lobe is the cut's to evidence. (Keeping any lobe that
    lowered the label's held-out error instead, from these starts or the data-driven ones, gave
    ``merl_gourd``'s lobe-free labels per-channel lobes of exponent 2 000 - 10 000 and held-out
    renders 1.9-2.1x brighter than their photographs: relighting 1.221 -> 1.27-1.42.)

    Parameters
    ----------
    params : (C, 3, P) label BRDFs; labels : (L,) int; samples : ``(offsets, u, v, r)``.
    """
    out = np.array(params, dtype=np.float64)
    offsets, u, v = samples[:3]
    for k in np.flatnonzero(pl.lobe_peaks(out)[1] == 0):  # the lobe-free labels (a handful)
        members = ft.select_lumitexels(offsets, u, v, cfg.refit_size, seed=cfg.seed + 301 + int(k),
                                       candidates=np.flatnonzero(labels == k))
        if len(members) == 0:
            continue
        grown = ft.fit_brdf(*samples, members, lobes, init=_sheen_starts(out[k]),
                            intensity_weight=cfg.intensity_weight, maxeval=cfg.final_evals)
        diffuse, peak = pl.lobe_peaks(grown.params)
        if peak < diffuse and grown.error < (1.0 - cfg.lobe_margin) * _error_of(out[k], samples, members, cfg):
            out[k] = grown.params
    return out


def _error_of(params, samples, sel, cfg: MaterialFitConfig) -> float:
    """Mean weighted error (seed eq. 1) per sample of one BRDF ``(3, P)`` on the samples of
    the lumitexels ``sel``."""
    sse, _, count = ft.combo_objective(np.asarray(params)[None], np.ones((len(sel), 1)), *samples, sel,
                                       cfg.intensity_weight, want_grad=False)
    return sse / max(count, 1)


#: Exponents of the broad lobes a lobe-free label's refit starts from (:func:`_sheen_starts`).
SHEEN_START_EXPONENTS = (3.0, 10.0)


def _sheen_starts(params) -> list:
    """Starts ``(3, P)`` for a lobe-free BRDF ``params (3, P)``: its first lobe at the mirror
    direction with each exponent of :data:`SHEEN_START_EXPONENTS`, peaking at half its diffuse
    term in every channel (the other lobes stay off)."""
    rho_d, cxy, cz, n = (np.array(a, dtype=np.float64) for a in lf.split_params(params))
    starts = []
    for exponent in SHEEN_START_EXPONENTS:
        base = np.clip((0.5 * np.maximum(rho_d, 1e-6)) ** (1.0 / exponent), 0.05, lf.C_MAX)
        cxy[0], cz[0], n[0] = -base, base, exponent
        starts.append(ft.make_feasible(lf.join_params(rho_d, cxy, cz, n)))
    return starts


def _checked_labels(params, cluster, position, split, lobes, cfg: MaterialFitConfig, progress):
    """Labels found on ``split[0]`` (kept shots), without the labels made of other labels'
    highlight texels (:func:`_without_highlight_labels`), and their held-out gain on ``split[1]``
    (None: no held-out shots, no gain, nothing dropped). Returns (label BRDFs, labels (L,), gain,
    labels dropped)."""
    candidates = np.concatenate([params, lf.without_lobes(params)])  # the matte twin of each
    twin_of = np.r_[np.full(len(params), -1), np.arange(len(params))]
    data, held = split
    label_params, labels, _ = lb.coherent_labels(
        candidates, *data, position, cfg.label_smoothness, cfg.label_rounds, twin_of=twin_of,
        refit_size=cfg.refit_size, refit_evals=cfg.refit_evals, intensity_weight=cfg.intensity_weight,
        seed=cfg.seed, progress=progress, revive_dead_lobes=cfg.revive_dead_lobes)
    if held is None:
        return label_params, labels, None, 0
    found = len(label_params)
    label_params, labels = _without_highlight_labels(label_params, labels, data, held, cfg)
    counts = np.diff(held[0]).astype(np.float64)

    def heldout_sse(brdfs, assignment):
        return float((ft.own_errors(brdfs, assignment, *held, cfg.intensity_weight) * counts).sum())

    # both assignments from the kept shots only: the clusters' own assignment saw the
    # held-out highlights (measured on twins: it then "predicts" them 5x better than labels
    # of purity 0.99 do)
    kept_counts = np.diff(data[0])
    assigned, _ = ft.best_brdfs(params, *data, intensity_weight=cfg.intensity_weight)
    assigned = np.where(kept_counts > 0, assigned, cluster)
    before, after = heldout_sse(params, assigned), heldout_sse(label_params, labels)
    return label_params, labels, 1.0 - after / before if before > 0 else 0.0, found - len(label_params)


def _without_highlight_labels(label_params, labels, kept, held, cfg: MaterialFitConfig):
    """The labels without those made of other labels' highlight texels.

    A lumitexel whose samples probed a lobe decides its label alone (its residuals outweigh any
    Potts cost, :mod:`labels`), so the highlight texels of a material whose lobe is stronger or
    sharper there than on average can form a label of their own, in specks over the surface. Such a
    label fits the kept samples it was refitted on, not the shots it never saw. So a lobed label
    most of whose lumitexels probed its lobe (in their kept samples) is dropped when its BRDF
    predicts those lumitexels' held-out samples no better than the labels they would otherwise
    take (each the other label that fits its kept samples best), smallest label first. Measured
    on the gourd with |M| = 4: a label of 4 405 silver and enamel highlight texels in 285 specks
    (holes in a held-out highlight) predicted its texels' held-out samples 30x worse than the
    labels around them. A label of whole regions (most of its texels never saw its highlight:
    the blob's gold predicts its held-out highlights worse than a broader gold label, and the
    surface projection needs both) and a lobe-free one are never dropped here.

    Parameters
    ----------
    label_params : (C, 3, P) float; labels : (L,) int.
    kept, held : ``(offsets, u, v, r)`` of the kept and the held-out shots' samples.

    Returns
    -------
    label_params : (C', 3, P); labels : (L,) int32, renumbered.
    """
    labels = np.asarray(labels, np.int32).copy()
    n_labels = len(label_params)
    if n_labels < 2:
        return label_params, labels
    probed = lb.lobe_probed(label_params, kept[0], kept[1], kept[2])
    has_lobe = pl.lobe_peaks(label_params)[1] > 0
    kept_errors = held_errors = None
    alive = np.ones(n_labels, bool)
    for label in np.argsort(np.bincount(labels, minlength=n_labels), kind="stable"):
        others = np.flatnonzero(alive & (np.arange(n_labels) != label))
        rows = np.flatnonzero(labels == label)
        if len(others) == 0 or len(rows) == 0 or not has_lobe[label] or not probed[rows, label].mean() > 0.5:
            continue
        if kept_errors is None:  # only when some label is made of highlight texels
            kept_errors = ft.lumitexel_errors(label_params, *kept, intensity_weight=cfg.intensity_weight)
            held_errors = ft.lumitexel_errors(label_params, *held, intensity_weight=cfg.intensity_weight)
            held_counts = np.diff(held[0]).astype(np.float64)
        instead = others[np.argmin(kept_errors[rows][:, others], axis=1)]
        own = float((held_errors[rows, label] * held_counts[rows]).sum())
        merged = float((held_errors[rows, instead] * held_counts[rows]).sum())
        if not own < merged:
            labels[rows] = instead
            alive[label] = False
    used, labels = np.unique(labels, return_inverse=True)
    return label_params[used], labels.astype(np.int32)


def _cluster(offsets, u, v, r, sel, lobes, cfg: MaterialFitConfig, report, split):
    """Splitting and reclustering; automatic |M| chosen by held-out shots when they are known.

    With automatic |M| and the samples' shots, a first clustering on all but every
    ``cluster_folds``-th shot picks how many clusters predict the held-out shots (see
    :mod:`clustering`); a clustering of all shots then stops there. Both clusterings of that
    size go to the refit, and the first one's is kept only where its refitted BRDFs fit all
    samples better by ``validation_margin`` (equal sizes: a fair comparison on all shots).
    Measured: the DiLiGenT ball (one material, 80 lights) gets 1 cluster instead of 4
    (relighting 0.074 instead of 0.186); the blob keeps its materials apart (full density: 4
    clusters, 0.078).

    Returns
    -------
    Clustering of all shots; the number of clusters the held-out shots chose; the held-out
    choice's own state, the other candidate of that size (both None without the shots).
    """
    def run(data, max_clusters, validation=None):
        weight, offset = (0.5, 0.0) if validation is not None else (0.5, 0.5) if split is not None else (1.0, 0.0)
        return cl.cluster_lumitexels(
            *data, sel, cfg.materials, lobes, cfg.tau, cfg.epsilon, cfg.max_global_iterations,
            split_margin=cfg.split_margin, max_clusters=max_clusters, intensity_weight=cfg.intensity_weight,
            refit_evals=cfg.refit_evals, progress=lambda f: report("cluster", offset + weight * f),
            validation=validation, validation_margin=cfg.validation_margin,
            revive_dead_lobes=cfg.revive_dead_lobes)

    if cfg.materials is None and split is not None:
        validated = run(split[0], cfg.max_clusters, validation=split[1])
        size = validated.params.shape[0]
        # The rerun on all shots, stopped at that size, may split other clusters first than the
        # validated run did (measured on merl_gourd at half density: the validated run split the
        # red phenolic from the red fabric as its 5th cluster, the rerun split the brass twice
        # instead and left the phenolic merged, purity 0.003). Both are refitted; the caller
        # keeps the rerun unless the validated state then fits all samples better. One cluster
        # has no order of splits: the single BRDF of all shots is the one to keep.
        return run((offsets, u, v, r), size), size, validated if size > 1 else None
    return run((offsets, u, v, r), cfg.max_clusters), None, None


def _project_on_surface(params, cluster, offsets, u, v, r, position, sample_shot, n_samples, cfg, report,
                        timings, pooling):
    """Eq. 7 with group bases and surface pooling (:mod:`surface_projection`); no PFA (the
    group bases span diffuse colour and lobe width by construction). Fills ``pooling`` with the
    group and chosen ridge of every cluster, and the validation's held-out RMS."""
    t = time.perf_counter()
    report("project", 0.0)
    position = np.asarray(position)  # float32 as stored: every use converts what it reads
    diagonal = (float(np.linalg.norm(position.max(axis=0).astype(np.float64) - position.min(axis=0)))
                if len(position) else 1.0)
    group = sp.material_groups(params)
    basis, nbasis, prior = sp.group_bases(params, group, cfg.lobe_width_delta, cfg.lobe_widths)
    ones = np.ones((len(cluster), 1), np.float32)
    rms_clusters, _ = _rms(params[:, None], ones, cluster, offsets, u, v, r, n_samples)
    # A safeguard against a broken basis, not a tuning: group bases that cannot represent the
    # clusters (held-out error many times the cluster BRDFs' training error; a near-zero cz once
    # gave 0.57 against 0.01) fall back to the seed's projection. Judged on the held-out shots
    # of the validation before anything is solved (a rejected projection costs no solve), else
    # on the training error. The margin is wide because pooling legitimately costs training
    # error where it wins on held-out light: blob P-RMS 1.6-2.4x C-RMS at relighting 0.083,
    # against 0.174 for the cluster BRDFs alone.
    sigma = cfg.surface_sigma * max(diagonal, 1e-12)
    shared = (basis, nbasis, prior, group)
    options = dict(intensity_weight=cfg.intensity_weight, ridge=cfg.surface_coarse_ridge, fine_ridge=cfg.surface_ridge,
                   fixed_peak=cfg.fixed_peak, levels=cfg.surface_levels, folds=cfg.validation_folds)
    thinned = sp.thinned_lumitexels(len(cluster)) if sample_shot is not None else None
    group_ridge = None
    if thinned is not None:  # a large object: validation and safeguard on a thinned copy
        sub_offsets, sub_u, sub_v, sub_r = ft.gather_samples(offsets, u, v, r, thinned)
        sub_shot = _shots_of(offsets, sample_shot, thinned)
        sub_n = ft.uncensored_count(sub_offsets, sub_r)
        sub_rms, _ = _rms(params[:, None], ones[thinned], cluster[thinned], sub_offsets, sub_u, sub_v, sub_r, sub_n)
        limit = SURFACE_REJECT_FACTOR * sub_rms
        _, _, group_ridge, heldout_sse = sp.project_surface(
            *shared, cluster[thinned], sub_offsets, sub_u, sub_v, sub_r, position[thinned], sigma,
            sample_shot=sub_shot, heldout_limit=-np.inf, **options)
        if heldout_sse is not None:
            pooling["heldout_rms"] = ft.rms_of(heldout_sse, sub_n)
            rejected = pooling["heldout_rms"] > limit
        else:
            rejected, group_ridge = False, None
        weights = sse = None
        if not rejected:
            weights, sse, chosen, _ = sp.project_surface(*shared, cluster, offsets, u, v, r, position, sigma,
                                                         group_ridge=group_ridge, **options)
        pooling["validated_on"] = len(thinned)
    else:
        limit = SURFACE_REJECT_FACTOR * rms_clusters
        weights, sse, chosen, heldout_sse = sp.project_surface(
            *shared, cluster, offsets, u, v, r, position, sigma, sample_shot=sample_shot,
            heldout_limit=3 * n_samples * limit ** 2, **options)
        if heldout_sse is not None:  # every sample predicted once, from the folds without it
            pooling["heldout_rms"] = ft.rms_of(heldout_sse, n_samples)
            pooling["validated_on"] = len(cluster)
    chosen = group_ridge if group_ridge is not None else chosen
    pooling["group"] = [int(g) for g in group]
    pooling["ridge"] = [float(chosen[g]) for g in group]
    timings["project"] = time.perf_counter() - t
    timings["pfa"] = 0.0
    if weights is None:
        return (None,) * 6
    rms_proj = ft.rms_of(sse.sum(), n_samples)
    if "heldout_rms" not in pooling and rms_proj > SURFACE_REJECT_FACTOR * rms_clusters:
        return (None,) * 6
    return basis, nbasis, weights, rms_clusters, rms_proj, rms_proj


def _project_in_texture(params, cluster, offsets, u, v, r, texel, n_samples, cfg, report, timings, split=None):
    """Eq. 7 on per-cluster bases pooled in texture space (:mod:`projection`), then PFA (eq. 8).

    With ``split`` (kept and held-out shots, :func:`fitting.split_by_shot`), each cluster keeps
    the projection only where it predicts the held-out shots better than the cluster's own BRDF
    (:func:`_projection_pays`); elsewhere its lumitexels take the cluster BRDF (weight 1 on slot
    0) and its basis is not refined. A refined basis is kept where it lowers the error of all
    the cluster's samples and, with ``split``, of the held-out shots (weights from the kept ones).

    Returns
    -------
    basis, nbasis, weights, rms_clusters, rms_proj, rms_pfa, projected (C,) bool.
    """
    t = time.perf_counter()
    report("project", 0.0)
    basis, nbasis = pj.build_bases(params, cluster, texel, cfg.basis_size, cfg.variant_delta)
    pool = pj.texel_neighbours(texel, cfg.projection_radius) if cfg.projection_radius > 0 else None

    def project_all(current_basis, data=(offsets, u, v, r)):
        if cfg.projection_coarse_radius > 0:
            return pj.project_multiscale(current_basis, nbasis, cluster, *data, texel,
                                         cfg.projection_coarse_radius, cfg.projection_radius,
                                         cfg.intensity_weight, cfg.projection_ridge,
                                         cfg.projection_coarse_ridge)
        if pool is None:
            return pj.project(current_basis, nbasis, cluster, *data, None, cfg.intensity_weight,
                              return_sse=True, ridge=cfg.projection_ridge)
        return pj.project_pooled(current_basis, nbasis, cluster, *data, pool[0], pool[1],
                                 cfg.intensity_weight, cfg.projection_ridge)

    weights, sse = project_all(basis)
    projected = np.ones(params.shape[0], bool)
    if split is not None:
        kept_weights = project_all(basis, split[0])[0]
        held_projected = _heldout_errors(basis, cluster, kept_weights, split[1], cfg)
        projected = _projection_pays(basis, cluster, held_projected, split[1], cfg)
        own = ~projected[cluster]
        weights[own] = 0.0
        weights[own, 0] = 1.0
        sse[own, 0] = sse[own, 1]
    sse_proj = sse[:, 0]
    rms_proj = ft.rms_of(sse_proj.sum(), n_samples)
    rms_clusters = ft.rms_of(sse[:, 1].sum(), n_samples)  # slot 0 is the cluster BRDF
    timings["project"] = time.perf_counter() - t

    t = time.perf_counter()
    rms_pfa = rms_proj
    if cfg.pfa_iterations > 0 and projected.any():
        new_basis = basis.copy()
        for k in np.flatnonzero(projected):
            report("pfa", k / params.shape[0])
            members = ft.select_lumitexels(offsets, u, v, cfg.pfa_subset, seed=cfg.seed + 101 + k,
                                           candidates=np.flatnonzero(cluster == k))
            if len(members) == 0:
                continue
            m = int(nbasis[k])
            new_basis[k, :m], _ = pj.refine_basis(basis[k, :m], offsets, u, v, r, members,
                                                  cfg.pfa_iterations, cfg.intensity_weight, cfg.projection_ridge)
        new_weights, sse = project_all(new_basis)
        sse_new = sse[:, 0]
        n_c = params.shape[0]
        better = projected & (np.bincount(cluster, sse_new, minlength=n_c)
                              < np.bincount(cluster, sse_proj, minlength=n_c))
        if split is not None and better.any():
            # the refined bases must predict the held-out shots too: PFA refits every channel
            # of every basis BRDF to the training samples, and a refined basis whose blends
            # peak where no sample looked passes the training error (measured on merl_gourd:
            # marble texels' blends at 5x their cluster's peak, relighting 0.50 -> 4.60 on a shot)
            held_refined = _heldout_errors(new_basis, cluster, project_all(new_basis, split[0])[0], split[1], cfg)
            better &= held_refined < held_projected
        take = better[cluster]
        basis[better] = new_basis[better]
        weights[take] = new_weights[take]
        rms_pfa = ft.rms_of(np.where(take, sse_new, sse_proj).sum(), n_samples)
    timings["pfa"] = time.perf_counter() - t
    return basis, nbasis, weights, rms_clusters, rms_proj, rms_pfa, projected


def _heldout_errors(basis, cluster, kept_weights, held, cfg: MaterialFitConfig) -> np.ndarray:
    """(C,) float: each cluster's held-out error (seed eq. 1) under ``basis`` with weights
    projected from the kept shots only."""
    sse = ft.assigned_sse(basis, kept_weights, cluster, *held, None, cfg.intensity_weight)
    return np.bincount(cluster, sse, minlength=basis.shape[0])


def _projection_pays(basis, cluster, held_projected, held, cfg: MaterialFitConfig) -> np.ndarray:
    """(C,) bool: clusters whose projection predicts held-out shots better than their own BRDF.

    ``held_projected`` (C,) is the held-out error of the weights projected from the kept shots
    only (:func:`_heldout_errors`), against weight 1 on the cluster's BRDF (basis slot 0),
    which was fitted to every shot (a few parameters over a cluster's many samples: no
    advantage worth the name). The projection must win by ``validation_margin`` (relative),
    the rule of automatic |M|: a blend of bases is the more complex model. Measured on
    merl_gourd at half density (measured BRDFs no Lafortune blend fits away from its samples):
    relighting 0.98 with every cluster projected against 0.68 with the cluster BRDFs alone,
    p99.9 brightness 1.74x the photograph's against 1.53x.
    """
    own = np.zeros((len(cluster), basis.shape[1]), np.float32)
    own[:, 0] = 1.0
    return held_projected < (1.0 - cfg.validation_margin) * _heldout_errors(basis, cluster, own, held, cfg)
