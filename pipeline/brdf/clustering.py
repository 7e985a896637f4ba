"""Splitting-and-reclustering of lumitexels into BRDF clusters (seed sections 6.2 - 6.4).

Runs on a selected subset of lumitexels (seed 6.1; see :func:`fitting.select_lumitexels`).

1. Fit one BRDF to all selected lumitexels (the average BRDF, 1-RMS).
2. Repeat: take the cluster with the largest total error (eq. 3, ``sum_L E_f(L)``); split it
   along the eigenvector of the largest eigenvalue of its parameter covariance (eq. 4,
   ``f_{1,2} = f +- tau sqrt(lambda_max) e_max``); distribute its lumitexels to the two new
   BRDFs by E (eq. 1); refit both; redistribute; until the membership stops changing (at most
   ``max_local_iterations``). Then global reclustering (eq. 5): every lumitexel moves to the
   BRDF with the smallest E, refit, until the changed fraction < ``epsilon`` or
   ``max_global_iterations``.

Covariance used for the split
    The Gauss-Newton covariance ``(J^T M J)^-1 sigma^2`` measures only noise, and with a
    scalar sigma its eigenvectors do not see *which way the lumitexels disagree*. The split
    therefore uses the sandwich (robust, Huber-White) form of the same Gauss-Newton
    covariance, ``H^-1 (sum_L g_L g_L^T) H^-1`` with g_L the gradient of lumitexel L's error -
    it reduces to the Gauss-Newton one when the model fits and all lumitexels agree - scaled
    by the number of lumitexels so that its square root is the spread of single-lumitexel
    Gauss-Newton steps. It is computed in the optimiser's coordinates (log N for exponents),
    so one eigenvector mixes lobe width and height on comparable scales.

Number of clusters
    With ``materials`` = |M| given, stop at ``2 |M| - 1`` clusters (the seed's rule: more
    clusters than materials absorb the smooth variation within a material). Automatic (None):
    splitting goes on while splits pay off (below), at most ``max_clusters``.

Which cluster to split
    Eq. 3's total error, divided by the cluster's mean signal energy ``r^T M r`` per
    lumitexel. With absolute errors a glossy material (highlights 10x brighter than any
    diffuse colour, 1 % noise on them) always has the largest error and is split over and over
    while two diffuse materials of different colour stay merged; in signal units the merged
    pair is the worst cluster, as it should be.

Splits that do not pay off
    With noise proportional to the signal, a glossy cluster has the largest total error even
    when its BRDF is exact; splitting it only fits noise. So a split is kept only when the
    two locally refitted children lower the error of the cluster's lumitexels by at least
    ``split_margin`` (2 %) - relative to the cluster's own total error when |M| is given. In
    automatic mode (the automatic |M| rule) the gain, in units of the cluster's signal energy,
    must be at least 2 % of the single average BRDF's total error in units of the mean signal
    energy of all lumitexels: a split must remove a noticeable part of the initial relative
    error to count as a new material.
    A cluster whose split is refused is not tried again; the next-largest is split instead.

Held-out shots (automatic |M| only)
    The training error always drops when a cluster is split; on real photographs (a BRDF the
    Lafortune model only approximates, clipped highlights) splitting one material can go on
    fitting how the mismatch varies with direction. Given ``validation`` (the same lumitexels'
    samples from held-out shots, :func:`fitting.split_by_shot`), the splitting runs as above
    on the other shots, and the result is the state along the way (1, 2, ... clusters) with the
    fewest clusters whose held-out error is within ``validation_margin`` (relative) of the
    lowest.
    The sum is fragile: on the blob 97-99 % of it comes from the 5 % of lumitexels with the
    brightest held-out samples (highlights), and at density 0.25 (or a 1-px silhouette margin)
    it keeps 1 cluster, which relights at 2.6 where 5 clusters give 0.88 (0.69 with the margin).
    Tried without a fix for every capture: each lumitexel's error bounded by its signal
    energy (the margin case then takes 3 clusters, but synthetic twins take 1), and the
    relative error min(e / signal, 1) (the density case takes 4, but the DiLiGenT ball 7).
    What is left is scoring the states as the asset predicts (clusters + projection).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import fitting as ft


@dataclass
class Clustering:
    """Result of :func:`cluster_lumitexels` (all on the selected subset)."""

    params: np.ndarray
    """(C, 3, P) float64 cluster BRDFs."""
    assign: np.ndarray
    """(n_sel,) int32 cluster of each selected lumitexel."""
    sel: np.ndarray
    """(n_sel,) int64 the selected lumitexels."""
    single: np.ndarray
    """(3, P) float64 the average BRDF (one BRDF fitted to the whole subset)."""
    history: list = field(default_factory=list)
    """[(clusters, rms on the subset)] after each accepted split (starts with (1, rms_single))."""


def split_brdf(params, offsets, u, v, r, members, tau: float = 0.5,
               intensity_weight: float = ft.DEFAULT_INTENSITY_WEIGHT):
    """Eq. 4: two BRDFs ``f +- tau sqrt(lambda_max) e_max`` from the split covariance.

    Parameters
    ----------
    params : (3, P) the cluster's BRDF
    members : (n,) int64 its lumitexels

    Returns
    -------
    p1, p2 : (3, P) float64, feasible
    preference : (n,) float64, each member's single-lumitexel Gauss-Newton step projected on
        e_max (> 0: the lumitexel prefers p1) - the fallback distribution of a split
    """
    _, ex = ft.parameter_covariance(params, offsets, u, v, r, members, intensity_weight)
    p = np.asarray(params, dtype=np.float64)
    d = np.ones_like(p)
    d[:, 3::3] = p[:, 3::3]  # chain rule to log N coordinates: dp/dx = N
    d = d.ravel()
    h = 2.0 * ex["gn"] * np.outer(d, d)  # Hessian of the SSE, internal coordinates
    g = ex["grads"] * d[None, :]
    h_inv = np.linalg.pinv(h, rcond=1e-10, hermitian=True)
    spread = len(members) * h_inv @ (g.T @ g) @ h_inv
    lam, vec = np.linalg.eigh(spread)
    step = tau * np.sqrt(max(lam[-1], 0.0)) * vec[:, -1]
    preference = -(g @ h_inv) @ vec[:, -1]  # delta_L = -n H^-1 g_L, up to the positive n
    x = ft._to_internal(p).ravel()
    lb, ub = (b.ravel() for b in ft._internal_bounds(p.shape))
    out = []
    for sign in (1.0, -1.0):
        xi = np.clip(x + sign * step, lb, ub).reshape(p.shape)
        out.append(ft.make_feasible(ft._from_internal(xi)))
    return out[0], out[1], preference


class _State:
    """Clustering of the subset: parameters, assignment and per-lumitexel errors."""

    def __init__(self, data, sel, lobes, cfg):
        self.data, self.sel, self.lobes, self.cfg = data, sel, lobes, cfg
        self.counts = (data[0][sel + 1] - data[0][sel]).astype(np.float64)

    def errors(self, params, local=None):
        """(n, C) eq. 1 errors of the subset (or of its lumitexels ``local``)."""
        offsets, u, v, r = self.data
        sel = self.sel if local is None else self.sel[local]
        return ft.lumitexel_errors(params, offsets, u, v, r, sel, self.cfg["intensity_weight"])

    def fit(self, members_local, init, maxeval=None):
        offsets, u, v, r = self.data
        res = ft.fit_brdf(offsets, u, v, r, self.sel[members_local], self.lobes, init=init,
                          intensity_weight=self.cfg["intensity_weight"],
                          maxeval=maxeval or self.cfg["refit_evals"],
                          revive_dead_lobes=self.cfg.get("revive_dead_lobes", False))
        return res.params

    def sse(self, params, assign):
        """Sum over the subset of each lumitexel's samples' eq. 1 error under its BRDF."""
        err = self.errors(params)
        return float((err[np.arange(len(assign)), assign] * self.counts).sum())

    def total_error(self, err, assign):
        """Eq. 3 summed over clusters: sum_L E_f(L) of the assigned BRDF."""
        return float(err[np.arange(len(assign)), assign].sum())

    def rms(self, params, assign):
        offsets, u, v, r = self.data
        sse = ft.assigned_sse(params[:, None], np.ones((len(assign), 1), np.float32), assign,
                              offsets, u, v, r, self.sel, 1.0)
        return ft.rms_of(sse.sum(), ft.uncensored_count(offsets, r, self.sel))  # RMS: uncensored


def _distribute(e1, e2):
    """Members to child 0/1 by smaller E; a degenerate (< 2 %) side falls back to a median split."""
    side = (e2 < e1).astype(np.int32)
    n = len(side)
    if n >= 2 and min(side.sum(), n - side.sum()) < max(1, int(0.02 * n)):
        diff = e1 - e2
        side = (diff > np.median(diff)).astype(np.int32)
        if side.sum() in (0, n):  # all differences equal: split by order (still deterministic)
            side = (np.arange(n) >= n // 2).astype(np.int32)
    return side


def _local_split(state, children, members, side, max_iterations):
    """Recluster-fit the two children over the members until the membership is stable.

    Returns (children, side) or (children, None) when one side ends up empty.
    """
    children = children.copy()
    for it in range(max_iterations):
        if it > 0 or side is None:
            e = state.errors(children, members)
            new_side = _distribute(e[:, 0], e[:, 1])
            if side is not None and it > 0 and np.array_equal(new_side, side):
                break
            side = new_side
        if side.sum() in (0, len(side)):
            return children, None
        for c in (0, 1):
            children[c] = state.fit(members[side == c], children[c])
    else:
        e = state.errors(children, members)
        side = _distribute(e[:, 0], e[:, 1])
    if side.sum() in (0, len(side)):
        return children, None
    return children, side


def _global_recluster(state, params, assign):
    """Eq. 5 reclustering with refits until < epsilon of the lumitexels change."""
    cfg = state.cfg
    for _ in range(cfg["max_global_iterations"]):
        err = state.errors(params)
        new = np.argmin(err, axis=1).astype(np.int32)
        changed = np.flatnonzero(new != assign)
        frac = len(changed) / max(len(assign), 1)
        # refit only clusters whose membership changed noticeably (>= 1 %): a refit after a
        # handful of moved lumitexels changes nothing but costs a full optimisation
        n_c = params.shape[0]
        moved = np.bincount(assign[changed], minlength=n_c) + np.bincount(new[changed], minlength=n_c)
        size = np.bincount(new, minlength=n_c)
        touched = np.flatnonzero(moved >= np.maximum(2, 0.01 * size))
        assign = new
        # drop clusters that lost every member
        used = np.unique(assign)
        if len(used) < params.shape[0]:
            remap = np.full(params.shape[0], -1, np.int32)
            remap[used] = np.arange(len(used), dtype=np.int32)
            params, assign = params[used], remap[assign]
            touched = remap[touched]
            touched = touched[touched >= 0]
        for k in touched:
            params[k] = state.fit(np.flatnonzero(assign == k), params[k])
        if frac < cfg["epsilon"]:
            break
    err = state.errors(params)
    return params, assign, err


def cluster_lumitexels(offsets, u, v, r, sel, materials=None, lobes: int = 1, tau: float = 0.5,
                       epsilon: float = 0.01, max_global_iterations: int = 10,
                       max_local_iterations: int = 8, split_margin: float = 0.02,
                       max_clusters: int = 32, intensity_weight: float = ft.DEFAULT_INTENSITY_WEIGHT,
                       refit_evals: int = 40, single_evals: int = 200, progress=None,
                       validation=None, validation_margin: float = 0.02,
                       revive_dead_lobes: bool = False) -> Clustering:
    """Cluster the lumitexels ``sel`` by splitting and reclustering (seed 6.2 - 6.4).

    Parameters
    ----------
    offsets : (L+1,) int64; u, v, r : (S, 3) float32
    sel : (n_sel,) int64 selected (non-empty) lumitexels
    materials : int |M| (stop at 2|M| - 1 clusters) or None (automatic, see module docstring)
    lobes : int, lobes per BRDF during clustering
    tau : float, eq. 4 split scale (in units of the per-lumitexel spread)
    epsilon : float, stop global reclustering below this changed fraction
    progress : optional callable(fraction in [0, 1])
    validation : optional (offsets, u, v, r) of held-out samples of the same lumitexels (same
        indexing); automatic |M| then returns the fewest clusters whose held-out error is within
        ``validation_margin`` (relative) of the best state's. Ignored when ``materials`` is given.
    revive_dead_lobes : bool, see :func:`pipeline.brdf.fitting.fit_brdf`.

    Returns
    -------
    Clustering
    """
    sel = np.ascontiguousarray(sel, dtype=np.int64)
    cfg = dict(intensity_weight=intensity_weight, refit_evals=refit_evals, epsilon=epsilon,
               max_global_iterations=max_global_iterations, revive_dead_lobes=revive_dead_lobes)
    state = _State((offsets, u, v, r), sel, lobes, cfg)
    single = ft.fit_brdf(offsets, u, v, r, sel, lobes, intensity_weight=intensity_weight,
                         maxeval=single_evals).params
    params = single[None].copy()
    assign = np.zeros(len(sel), np.int32)
    err = state.errors(params)
    history = [(1, state.rms(params, assign))]
    reference = state.total_error(err, assign)  # automatic |M|: margins relative to 1 BRDF
    # signal energy r^T M r per lumitexel (the error of the zero BRDF): scale of each cluster
    signal = state.errors(np.zeros_like(single)[None])[:, 0].astype(np.float64)
    signal_all = max(float(signal.mean()), 1e-30)
    target = None if materials is None else max(2 * int(materials) - 1, 1)
    limit = target if target is not None else max_clusters
    states = [(params, assign)]  # after each accepted split, for the held-out choice
    unsplittable: set = set()  # clusters whose split did not pay off (noise-limited)
    while params.shape[0] < limit:
        n_c = params.shape[0]
        totals = np.bincount(assign, weights=err[np.arange(len(assign)), assign], minlength=n_c)
        scale = np.maximum(np.bincount(assign, signal, n_c) / np.maximum(np.bincount(assign, None, n_c), 1),
                           1e-30)
        order = [k for k in np.argsort(-totals / scale, kind="stable") if int(k) not in unsplittable
                 and np.count_nonzero(assign == k) >= 4]
        if not order:
            break
        k = int(order[0])  # eq. 3: the largest total error, in units of the cluster's signal
        members = np.flatnonzero(assign == k)
        p1, p2, pref = split_brdf(params[k], offsets, u, v, r, sel[members], tau, intensity_weight)
        if target is None:  # automatic |M|: in signal units, against the single-BRDF error
            needed = split_margin * reference / signal_all * scale[k]
        else:
            needed = split_margin * totals[k]
        # seed: distribute by E; if that does not pay off, start from the lumitexels' own
        # preferred direction along e_max instead (then refit / redistribute by E as usual)
        for first in (None, (pref <= 0).astype(np.int32)):
            children, side = _local_split(state, np.stack([p1, p2]), members, first,
                                          max_local_iterations)
            if side is None:
                continue
            e = state.errors(children, members)
            gain = totals[k] - float(e[np.arange(len(members)), side].sum())
            if gain >= needed:
                break
        else:
            unsplittable.add(k)
            continue
        trial_params = np.concatenate([params, children[1:2]], axis=0)
        trial_params[k] = children[0]
        trial_assign = assign.copy()
        trial_assign[members[side == 1]] = params.shape[0]
        trial_params, trial_assign, trial_err = _global_recluster(state, trial_params, trial_assign)
        if trial_params.shape[0] <= params.shape[0]:  # the split collapsed in reclustering
            unsplittable.add(k)
            continue
        params, assign, err = trial_params, trial_assign, trial_err
        unsplittable.clear()  # memberships changed: a refused cluster may split now
        history.append((params.shape[0], state.rms(params, assign)))
        states.append((params, assign))
        if progress is not None:
            progress(min(params.shape[0] / limit, 1.0))
    if validation is not None and target is None and len(states) > 1:
        chosen = _held_out_choice(_State(validation, sel, lobes, cfg), states, validation_margin)
        params, assign = states[chosen]
        history = history[:chosen + 1]
    return Clustering(params=params, assign=assign, sel=sel, single=single, history=history)


def _held_out_choice(held_out: "_State", states: list, margin: float) -> int:
    """Index of the fewest-cluster state whose held-out error is within ``margin`` of the best.

    The whole sequence is scored, not each split on its own: an intermediate state (one
    material split off, the rest still merged) can predict held-out light worse than both its
    neighbours (measured on the blob: 2 and 3 clusters 5x the one-BRDF error, 4 clusters 0.07x).
    """
    errors = np.array([held_out.sse(params, assign) for params, assign in states])
    return int(np.flatnonzero(errors <= (1.0 + margin) * errors.min())[0])
