import numpy as np
import pytest
from scipy.optimize import nnls

from pipeline.brdf import fitting as ft
from pipeline.brdf import projection as pj
from pipeline.brdf import synthetic as sy


def test_batched_nnls_matches_scipy():
    rng = np.random.default_rng(0)
    for m in (1, 3, 5, 8):
        a = rng.normal(size=(200, 24, m))
        b = rng.normal(size=(200, 24))
        b[::3] = np.einsum("nrm,nm->nr", a[::3], rng.uniform(0, 1, (len(a[::3]), m)))  # interior
        x = pj.nnls_batch(a, b)
        ref = np.stack([nnls(ai, bi)[0] for ai, bi in zip(a, b)])
        assert np.all(x >= 0)
        np.testing.assert_allclose(x, ref, atol=1e-7)


def test_batched_nnls_nonnegative_data():
    rng = np.random.default_rng(1)
    a = rng.uniform(0, 1, (300, 16, 6))
    b = rng.uniform(0, 1, (300, 16))
    ref = np.stack([nnls(ai, bi)[0] for ai, bi in zip(a, b)])
    np.testing.assert_allclose(pj.nnls_batch(a, b), ref, atol=1e-7)


def test_projection_recovers_mixture_weights():
    d = sy.make_lumitexels(2, width=20, height=20, noise=0.0, seed=3)
    basis = np.stack([sy.MATERIAL_LIBRARY["red plastic"], sy.MATERIAL_LIBRARY["blue matte"]])
    rng = np.random.default_rng(0)
    w_true = rng.uniform(0, 1, (400, 2))
    w_true[::4, 1] = 0.0
    per_lum = np.einsum("lj,jcp->lcp", w_true, np.zeros_like(basis))  # shape only
    r = np.zeros_like(d.r)
    for j in range(2):  # rendering the mixture: linear in the weights
        rj = sy.render_lumitexels(np.broadcast_to(basis[j], per_lum.shape), d.offsets, d.u, d.v)
        r += rj * np.repeat(w_true[:, j], np.diff(d.offsets))[:, None]
    w = pj.project(basis[None], np.array([2]), np.zeros(400, np.int32), d.offsets, d.u, d.v, r, ridge=0.0)
    np.testing.assert_allclose(w, w_true, atol=2e-4)


def test_build_bases_order_and_adjacency():
    params = np.stack([sy.MATERIAL_LIBRARY[n] for n in ("red plastic", "gold", "blue matte")])
    texel = np.array([[x, y] for y in range(4) for x in range(6)], np.int32)
    cluster = np.where(texel[:, 0] < 2, 0, np.where(texel[:, 0] < 4, 1, 2)).astype(np.int32)
    adj = pj.cluster_adjacency(cluster, texel, 3)
    np.testing.assert_array_equal(adj, [[0, 4, 0], [4, 0, 4], [0, 4, 0]])
    basis, nb = pj.build_bases(params, cluster, texel, basis_size=4)
    assert basis.shape == (3, 4, 3, 4) and np.all(nb == 4)
    np.testing.assert_array_equal(basis[0, 0], params[0])
    np.testing.assert_allclose(basis[0, 1, :, 0], params[0, :, 0] * 1.2)
    np.testing.assert_array_equal(basis[0, 3], params[1])  # the spatial neighbour


def test_pfa_does_not_increase_error():
    d = sy.make_lumitexels(1, width=20, height=20, variation=0.2, seed=4)
    truth = sy.MATERIAL_LIBRARY["red plastic"]
    base = truth.copy()
    base[:, 3] *= 1.3  # a wrong basis leaves room for refinement
    basis = np.stack([base, base * [1.2, 1, 1, 1.2]])
    members = np.arange(400)
    w = pj.project(basis[None], np.array([2]), np.zeros(400, np.int32), d.offsets, d.u, d.v, d.r, ridge=0.0)
    before, _, _ = ft.combo_objective(basis, w, d.offsets, d.u, d.v, d.r)
    refined, after = pj.refine_basis(basis, d.offsets, d.u, d.v, d.r, members, iterations=60)
    assert after < 0.5 * before


def test_projection_sse_matches_direct_evaluation():
    d = sy.make_lumitexels(2, width=16, height=16, empty_fraction=0.05, seed=5)
    params = np.stack([sy.MATERIAL_LIBRARY["red plastic"], sy.MATERIAL_LIBRARY["blue matte"]])
    cluster = (d.material % 2).astype(np.int32)
    basis, nb = pj.build_bases(params, cluster, d.texel, basis_size=4)
    w, sse = pj.project(basis, nb, cluster, d.offsets, d.u, d.v, d.r, return_sse=True, ridge=0.0)
    direct = ft.assigned_sse(basis, w, cluster, d.offsets, d.u, d.v, d.r)
    own = ft.assigned_sse(basis[:, :1], np.ones((len(cluster), 1)), cluster, d.offsets, d.u, d.v, d.r)
    # the kernel's SSE comes from normal equations (r^T r - 2 x^T A^T r + x^T A^T A x): it
    # cancels, so tiny per-lumitexel SSEs carry an absolute error ~1e-9 of the signal energy;
    # the returned weights are float32 as well
    np.testing.assert_allclose(sse[:, 0], direct, rtol=1e-2, atol=1e-6)
    np.testing.assert_allclose(sse[:, 1], own, rtol=1e-2, atol=1e-6)
    np.testing.assert_allclose(sse.sum(0), [direct.sum(), own.sum()], rtol=1e-5)
    assert np.all(sse[:, 0] <= sse[:, 1] * (1 + 1e-9) + 1e-12)


def test_sample_values_kept_by_the_normal_equations_give_the_same_sse():
    """The SSE from the basis values one pass of the normal equations kept is the SSE of
    evaluating the basis again, bit for bit; the equations are unchanged by keeping them."""
    d = sy.make_lumitexels(2, width=16, height=16, empty_fraction=0.05, seed=6)
    params = np.stack([sy.MATERIAL_LIBRARY["red plastic"], sy.MATERIAL_LIBRARY["blue matte"]])
    cluster = (d.material % 2).astype(np.int32)
    basis, nb = pj.build_bases(params, cluster, d.texel, basis_size=4)
    rows = np.arange(30, 170)
    weights = np.random.default_rng(0).uniform(0, 1, (len(rows), basis.shape[1]))
    values = pj.sample_values(d.offsets, rows, basis.shape[1])
    kept = pj.normal_equations(basis, nb, cluster[rows], d.offsets, d.u, d.v, d.r, sel=rows, values=values)
    plain = pj.normal_equations(basis, nb, cluster[rows], d.offsets, d.u, d.v, d.r, sel=rows)
    for a, b in zip(kept, plain):
        np.testing.assert_array_equal(a, b)
    from_values = pj.lumitexel_sse(basis, nb, cluster[rows], d.offsets, d.u, d.v, d.r, weights, sel=rows, values=values)
    evaluated = pj.lumitexel_sse(basis, nb, cluster[rows], d.offsets, d.u, d.v, d.r, weights, sel=rows)
    np.testing.assert_array_equal(from_values, evaluated)
    assert from_values[:, 0].sum() > 0
    with pytest.raises(ValueError, match="consecutive"):
        pj.lumitexel_sse(basis, nb, cluster[rows[::2]], d.offsets, d.u, d.v, d.r, weights[::2], sel=rows[::2],
                         values=values)


def test_ridge_bounds_weights_of_unpinned_bases():
    """A basis BRDF that is ~0 at every sampled direction must not get an unbounded weight."""
    d = sy.make_lumitexels(1, width=10, height=10, samples=(3, 4), seed=3)
    own = d.material_params[0]
    sharp = own.copy()
    sharp[:, 0] = 1e-6  # no diffuse part: zero wherever the lobe is not hit
    sharp[:, 3] = 5000.0
    basis = np.stack([own, sharp])[None]
    plain = pj.project(basis, np.array([2]), np.zeros(100, np.int32), d.offsets, d.u, d.v, d.r, ridge=0.0)
    ridged = pj.project(basis, np.array([2]), np.zeros(100, np.int32), d.offsets, d.u, d.v, d.r)
    assert ridged.max() < 5.0
    assert ridged.max() <= plain.max()


def test_pooled_projection_uses_neighbours_and_fills_unmeasured():
    d = sy.make_lumitexels(1, width=12, height=12, samples=(5, 8), empty_fraction=0.2, seed=4)
    own = d.material_params[0]
    basis = np.stack([own, own * [[1.2, 1, 1, 1]]])[None]
    cluster = np.zeros(144, np.int32)
    neighbours, weights = pj.texel_neighbours(d.texel, 1)
    assert neighbours.shape == (144, 8) and (neighbours >= 0).sum() == 2 * (2 * 11 * 12) + 4 * 11 * 11
    w, sse = pj.project_pooled(basis, np.array([2]), cluster, d.offsets, d.u, d.v, d.r, neighbours, weights)
    empty = np.diff(d.offsets) == 0
    assert empty.any() and np.all(w[empty].sum(axis=1) > 0.5)  # neighbours' weights, not zero
    plain, sse_plain = pj.project(basis, np.array([2]), cluster, d.offsets, d.u, d.v, d.r, return_sse=True)
    assert sse[:, 0].sum() >= sse_plain[:, 0].sum() * 0.999  # pooling trades training error for stability


def test_box_pool_sums_same_cluster_window():
    texel = np.array([[x, y] for y in range(6) for x in range(6)])
    cluster = (texel[:, 0] >= 3).astype(np.int32)  # left / right halves
    values = np.ones((36, 1))
    pooled = pj._box_pool(values, cluster, texel, 2, 1, passes=1)
    # texel (1, 1): its full 3x3 window is in cluster 0; texel (2, 1): the column x = 3 is not
    assert pooled[1 * 6 + 1, 0] == pytest.approx(9.0)
    assert pooled[1 * 6 + 2, 0] == pytest.approx(6.0)


def test_multiscale_projection_keeps_the_cluster_brdf_and_fills_unmeasured():
    d = sy.make_lumitexels(1, width=12, height=12, samples=(5, 8), empty_fraction=0.2, seed=4)
    own = d.material_params[0]
    basis = np.stack([own, own * [[1.2, 1, 1, 1]]])[None]
    cluster = np.zeros(144, np.int32)
    w, sse = pj.project_multiscale(basis, np.array([2]), cluster, d.offsets, d.u, d.v, d.r, d.texel,
                                   coarse_radius=2, fine_radius=1)
    assert w.shape == (144, 2) and np.all(w >= 0)
    empty = np.diff(d.offsets) == 0
    assert empty.any() and np.all(w[empty].sum(axis=1) > 0.5)
    pred = w[:, 0] + 1.2 * w[:, 1]  # rho_d scale relative to the cluster BRDF
    assert np.median(np.abs(pred[~empty] - 1.0)) < 0.1


def test_multiscale_projection_in_row_bands_gives_the_weights_of_the_whole_cluster():
    # two clusters, one cut into bands of ~40 lumitexels: each band's margin must hold every
    # same-cluster lumitexel its pooled equations reach (2 coarse radii), or its weights differ
    d = sy.make_lumitexels(2, width=24, height=20, samples=(4, 9), empty_fraction=0.1, seed=7)
    cluster = d.material.astype(np.int32)
    basis = np.stack([np.stack([p, p * [[1.3, 1, 1, 1]], p * [[0.7, 1, 1, 1]]]) for p in d.material_params])
    args = (basis, np.array([3, 3]), cluster, d.offsets, d.u, d.v, d.r, d.texel)
    whole, whole_sse = pj.project_multiscale(*args, coarse_radius=2, fine_radius=1)
    chunks = list(pj.pooling_chunks(cluster, d.texel, 4, 40))
    assert len(chunks) > 4
    own = np.concatenate([outer[inner] for inner, outer in chunks])
    assert np.array_equal(np.sort(own), np.arange(len(cluster)))  # every lumitexel in one band
    banded, banded_sse = pj.project_multiscale(*args, coarse_radius=2, fine_radius=1, chunk=40)
    np.testing.assert_allclose(banded, whole, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(banded_sse, whole_sse, rtol=1e-6, atol=1e-12)


def test_censored_samples_enter_the_projection_only_where_under_predicted():
    from pipeline.brdf import lafortune as lf

    truth = sy.MATERIAL_LIBRARY["red plastic"]
    d = sy.make_lumitexels(truth[None], width=6, height=6, samples=30, variation=0.0, noise=0.0, seed=3)
    basis = truth[None, None].astype(np.float64)  # one cluster, one basis BRDF (the truth)
    nb, cluster = np.array([1]), np.zeros(36, np.int32)
    pred = lf.radiance(truth, d.u, d.v).astype(np.float32)
    censored = np.zeros(len(pred), bool)
    censored[::5] = True
    w_exact, sse_exact = pj.project(basis, nb, cluster, d.offsets, d.u, d.v, pred, ridge=0.0, return_sse=True)
    np.testing.assert_allclose(w_exact[:, 0], 1.0, rtol=1e-5)
    # Over-predicted bounds (half the value) carry no information: same weights, no SSE from them.
    low = pred.copy()
    low[censored] *= 0.5
    w_low, sse_low = pj.project(basis, nb, cluster, d.offsets, d.u, d.v, ft.with_censored(low, censored),
                                ridge=0.0, return_sse=True)
    np.testing.assert_allclose(w_low[:, 0], 1.0, rtol=1e-5)
    assert np.all(sse_low < 1e-5) and np.all(sse_exact < 1e-5)  # normal-equation round-off only
    # Under-predicted bounds (twice the value) pull the weights up.
    high = pred.copy()
    high[censored] *= 2.0
    w_high = pj.project(basis, nb, cluster, d.offsets, d.u, d.v, ft.with_censored(high, censored), ridge=0.0)
    assert np.all(w_high[:, 0] > 1.0)
    # Pooled and two-scale projections use the same normal equations.
    neighbours, weights = pj.texel_neighbours(d.texel, 1)
    w_pool, _ = pj.project_pooled(basis, nb, cluster, d.offsets, d.u, d.v, ft.with_censored(low, censored),
                                  neighbours, weights, ridge=0.0)
    np.testing.assert_allclose(w_pool[:, 0], 1.0, rtol=1e-5)


def test_group_bases_share_one_log_per_channel_and_keep_their_values():
    """The surface projection's group bases (one lobe shape at several widths) take the shared-log
    path (:func:`projection.lobe_sharing`): its basis values equal every basis BRDF evaluated on its
    own (:func:`lafortune.brdf_value`, the path without sharing), and so does the SSE. The seed's
    bases (unrelated lobes) are evaluated one by one."""
    from pipeline.brdf import lafortune as lf
    from pipeline.brdf import surface_projection as sp

    params = np.stack([sy.MATERIAL_LIBRARY["red plastic"], sy.MATERIAL_LIBRARY["blue matte"]])
    params[1, :, 1:3] = [[-0.4, 0.6], [-0.5, 0.7], [0.0, 0.0]]  # a lobe in two channels only
    params[1, :, 3] = 12.0
    basis, nbasis, _ = sp.group_bases(params, np.array([0, 1]))
    shared_from, log_ratio = pj.lobe_sharing(basis, nbasis)
    assert shared_from.tolist() == [sp.DIFFUSE_BASES] * 2
    alone = np.full(2, -1, np.int64)
    rng = np.random.default_rng(1)
    shared, single = np.zeros((basis.shape[1], 3)), np.zeros((basis.shape[1], 3))
    for k in (0, 1):
        for dxy, dz, uz in zip(rng.uniform(-1, 1, 200), rng.uniform(0, 1, 200), rng.uniform(0.05, 1, 200)):
            lf.basis_values(basis, k, basis.shape[1], shared_from, log_ratio, dxy, dz, uz, shared)
            lf.basis_values(basis, k, basis.shape[1], alone, log_ratio, dxy, dz, uz, single)
            np.testing.assert_allclose(shared, single, rtol=1e-10, atol=1e-14)  # exp of n log b: n x its rounding
    d = sy.make_lumitexels(2, width=16, height=16, seed=7)
    cluster = (d.material % 2).astype(np.int32)
    seed_basis, seed_nb = pj.build_bases(params, cluster, d.texel, basis_size=4)
    assert pj.lobe_sharing(seed_basis, seed_nb)[0].tolist() == [-1, -1]
    # a lobe that is not the first one's shape scaled: no sharing for that cluster
    bent = basis.copy()
    bent[0, -1, 0, 1] *= 1.01
    assert pj.lobe_sharing(bent, nbasis)[0].tolist() == [-1, sp.DIFFUSE_BASES]
