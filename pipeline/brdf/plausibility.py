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

:func:`cap_peaks` bounds what energy conservation cannot: a lobe's *peak*. A lobe fitted to
samples that all lie in its tail can trade width against height (Lafortune ``C > 1`` at a large
``N``: ``C^N`` grows without any sample seeing it) and stay within albedo 1 while its peak is
many times brighter than anything the material was ever seen to reflect. Measured on the shared
gourd: a red enamel cluster peaked at 165 (f_r summed over RGB) against 34 for its brightest
sample, a held-out render 17.7x brighter than its photograph (on the MERL gourd: 783 against
0.73). Every texel's peak is therefore held to :data:`PEAK_SUPPORT` times the brightest
``f_r`` observed among its cluster's samples: a new light cannot show a highlight much
brighter than every photograph of that material did. Not tighter: a sharp highlight's core is
rarely sampled exactly (the blob's gold peaks at 27.7, its brightest sample is 25.2; holding
it to 25.2 costs relighting 0.078 -> 0.108). A cluster with a censored (clipped) sample is not
held at all: its brightest values are only lower bounds (the DiLiGenT ball).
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


def lobe_peaks(params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Diffuse value and largest lobe value of BRDFs, each summed over channels.

    Parameters
    ----------
    params : (..., 3, P) float.

    Returns
    -------
    diffuse : (...) float64, ``sum_c rho_d``; peak : (...) float64, ``sum_c sum_k base^N`` over
        the lobes that are alive (base > 0, N > 0): the largest lobe value over directions (see
        :func:`pipeline.brdf.lafortune.lobe_base`), an upper bound of it for several lobes.
    """
    p = np.asarray(params, dtype=np.float64)
    diffuse = np.maximum(p[..., 0], 0.0).sum(axis=-1)
    if lf.lobe_count(p) == 0:
        return diffuse, np.zeros_like(diffuse)
    return diffuse, _channel_peaks(p).sum(axis=-1)


#: How far above its brightest sample a cluster's peak is supported: a lobe seen anywhere
#: inside its half maximum has a peak at most twice that sample.
PEAK_SUPPORT = 2.0


def observed_peaks(offsets, u, r, cluster) -> np.ndarray:
    """The supported peak of each cluster: :data:`PEAK_SUPPORT` times its brightest sample.

    Parameters
    ----------
    offsets : (L+1,) int64; u : (S, 3) light directions; r : (S, 3) samples ``f_r u_z``, or
        (S, 4) with the censoring flag (:func:`pipeline.brdf.fitting.with_censored`);
        cluster : (L,) int.

    Returns
    -------
    (C,) float64, C = cluster.max() + 1: ``PEAK_SUPPORT * max f_r`` (``f_r = r / u_z`` summed
    over channels) over the cluster's samples; ``inf`` for a cluster without samples or with a
    censored one (a clipped sample bounds nothing from above).
    """
    counts = np.diff(offsets)
    sample_cluster = np.repeat(np.asarray(cluster), counts)
    rows = int(offsets[-1])
    f = (np.asarray(r[:rows, :3], dtype=np.float64).sum(axis=1)
         / np.maximum(np.asarray(u[:rows, 2], np.float64), 1e-6))
    size = int(np.max(cluster)) + 1 if len(cluster) else 0
    out = np.zeros(size)
    np.maximum.at(out, sample_cluster, f)
    out = PEAK_SUPPORT * out
    out[out <= 0] = np.inf
    if np.shape(r)[1] > 3:
        clipped = np.bincount(sample_cluster, weights=np.asarray(r[:rows, 3], np.float64) != 0, minlength=size)
        out[clipped > 0] = np.inf
    return out


def cap_peaks(basis, basis_count, weights, cluster, cap, chunk: int = 1 << 18):
    """Scale the lobed part of every texel whose peak exceeds its cluster's ``cap``.

    A texel's BRDF is ``sum_b w_b f_b``; its largest value over directions is at most
    ``D + P`` with ``D = sum_b w_b diffuse_b`` over lobe-free bases and ``P = sum_b w_b (peak_b
    + diffuse_b)`` over the others (:func:`lobe_peaks`). Where ``D + P > cap`` the weights of the
    lobed bases are scaled by ``(cap - D) / P``, so the lobe-free (diffuse) part stays as fitted.

    Parameters
    ----------
    basis : (C, B, 3, P) float; basis_count : (C,) int; weights : (L, B) float; cluster : (L,) int.
    cap : (C,) float, e.g. :func:`observed_peaks`.

    Returns
    -------
    weights : (L, B) float32; scaled : float, the fraction of lumitexels scaled.
    """
    weights = np.array(weights, dtype=np.float32)
    diffuse, peak = lobe_peaks(basis)  # (C, B) each
    n_basis = basis.shape[1]
    valid = np.arange(n_basis)[None, :] < np.asarray(basis_count)[:, None]
    lobed = valid & (peak > 0)
    plain = valid & ~lobed
    cap = np.asarray(cap, dtype=np.float64)
    scaled = 0
    for start in range(0, len(weights), chunk):
        rows = slice(start, start + chunk)
        k = np.asarray(cluster[rows])
        w = weights[rows].astype(np.float64)
        d = (w * np.where(plain[k], diffuse[k], 0.0)).sum(axis=1)
        p = (w * np.where(lobed[k], diffuse[k] + peak[k], 0.0)).sum(axis=1)
        over = (d + p > cap[k]) & (p > 0)
        factor = np.clip((cap[k][over] - d[over]) / p[over], 0.0, 1.0)
        block = weights[rows]
        block[np.flatnonzero(over)] *= np.where(lobed[k[over]], factor[:, None], 1.0).astype(np.float32)
        scaled += int(over.sum())
    return weights, scaled / max(len(weights), 1)


def cap_brdf_peaks(params, cap) -> np.ndarray:
    """BRDFs (C, 3, P) whose lobes are scaled (``C^N`` times a factor) so that diffuse + peak
    <= ``cap`` (C,); the diffuse term is kept."""
    p = np.array(params, dtype=np.float64)
    diffuse, peak = lobe_peaks(p)
    factor = np.where(diffuse + peak > cap, np.clip((cap - diffuse) / np.maximum(peak, 1e-300), 1e-12, 1.0), 1.0)
    rho = p[..., 0].copy()
    p = scale_brdfs(p, factor)
    p[..., 0] = rho
    return p


def share_lobe_shapes(params: np.ndarray, u: np.ndarray, v: np.ndarray, r: np.ndarray, margin: float = 0.05) -> np.ndarray:
    """A BRDF's lobes with one shape in all colour channels, where its samples do not object.

    Lafortune lobes are fitted per channel (seed eq. 2), so a channel whose samples all lie in
    its lobe's tail can take any sharper, stronger lobe that matches them there: its highlight
    then has another colour than the one every sample saw. Measured on the shared MERL gourd:
    a brass label whose blue lobe reached N 10 000 with a peak 66x its red one, while its blue
    samples were a quarter of its red ones (a held-out render 67x too blue, relighting 38 on that
    shot). A lobe's width and direction are the material's roughness, the same in every channel;
    its colour is a factor. So a channel whose highlight is more than :data:`PEAK_SUPPORT` times
    brighter than one shared shape makes it (summed lobe peaks; each lobe in the shape of the
    channel where it is strongest over the samples, times the least-squares factor of the
    channel's own lobe on that shape there: :func:`_one_shape_per_lobe`) takes the shared
    lobes, unless its own fit its samples better by ``margin`` (relative squared error, clipped
    samples one-sided; the rule a second lobe follows). Channels within that factor keep their
    fit: sharing every channel changed nothing but the fit elsewhere (merl_gourd at half density
    0.666 -> 0.671), and where the samples saw another shape (the DiLiGenT ball's red channel
    fits a broad lobe where green and blue fit a near-diffuse one in the same slot) the margin
    keeps it (forced, the ball went 0.065 -> 0.075). The diffuse terms are kept.

    Parameters
    ----------
    params : (3, P) float BRDF.
    u, v : (S, 3) float light / view directions of the samples it was fitted to; r : (S, 3) or
        (S, 4) their ``f_r u_z`` (a fourth column flags censored samples: only a BRDF below
        them errs, and the shared shape is found without them).
    margin : float.

    Returns
    -------
    (3, P) float64.
    """
    own = np.array(params, dtype=np.float64)
    if lf.lobe_count(own) == 0 or len(u) == 0:
        return own
    r = np.asarray(r, dtype=np.float64)
    clipped = r[:, 3:4] != 0 if r.shape[1] > 3 else np.zeros((len(r), 1), bool)
    exact = ~clipped[:, 0]
    shared = _one_shape_per_lobe(own, u[exact], v[exact])
    # only a highlight brighter than its shared shape allows (PEAK_SUPPORT: what a sample inside
    # its half maximum supports) is reshaped; a channel within that keeps its own fit
    brighter = _channel_peaks(own) > PEAK_SUPPORT * _channel_peaks(shared)  # (3,)
    if not brighter.any():
        return own
    errors = []
    for p in (own, shared):
        residual = lf.radiance(p, u, v) - r[:, :3]
        residual = np.where(clipped, np.minimum(residual, 0.0), residual)  # a clipped sample: a lower bound
        errors.append((residual ** 2).sum(axis=0))
    keep_own = (errors[0] < (1.0 - margin) * errors[1]) | ~brighter
    shared[keep_own] = own[keep_own]
    return shared


def _channel_peaks(params: np.ndarray) -> np.ndarray:
    """(..., 3) float64: each channel's summed lobe peaks ``sum_k base^N`` (see :func:`lobe_peaks`)."""
    base, n = lf.lobe_base(params), np.asarray(params, np.float64)[..., 3::3]
    alive = (base > 0) & (n > 0)
    with np.errstate(divide="ignore"):
        log_peak = np.where(alive, n * np.log(np.where(alive, base, 1.0)), -np.inf)
    return np.exp(np.minimum(log_peak, 700.0)).sum(axis=-1)


def _one_shape_per_lobe(params: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(3, P) float64: every lobe in the shape of its strongest channel over the samples ``u, v``
    (S, 3), each channel scaled by the least-squares factor ``k`` of its own lobe there on that
    shape, exact in the model: ``k (C . x)^N = (k^(1/N) C . x)^N``. (Not the factor of what the
    samples leave to the lobe: a spike that no sample constrains takes its colour from the few
    samples at its foot, and on merl_gourd at half density a white phenolic spike turned blue.)"""
    shared = params.copy()
    for k in range(lf.lobe_count(params)):
        slot = slice(1 + 3 * k, 4 + 3 * k)
        alone = np.zeros((3, 4))
        alone[:, 1:] = params[:, slot]
        value = lf.radiance(alone, u, v).astype(np.float64)  # (S, 3)
        power = (value ** 2).sum(axis=0)
        ref = int(np.argmax(power))
        if not power[ref] > 0:
            continue
        factor = np.maximum(value.T @ value[:, ref], 0.0) / power[ref]  # (3,)
        root = factor ** (1.0 / max(float(params[ref, slot][2]), lf.N_MIN))
        shared[:, slot] = params[ref, slot] * np.column_stack([root, root, np.ones(3)])
    return shared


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
