import numpy as np
import pytest

from pipeline.brdf import lafortune as lf
from pipeline.brdf import surface_projection as sp
from pipeline.brdf import synthetic as sy

RED = sy.MATERIAL_LIBRARY["red plastic"]
GOLD = sy.MATERIAL_LIBRARY["gold"]
BLUE = sy.MATERIAL_LIBRARY["blue matte"]


def _with_exponent(params, n):
    """The same material with exponent ``n`` at the same lobe peak c^N."""
    p = np.array(params, dtype=np.float64)
    c = lf.lobe_base(p)[:, 0] ** (p[:, 3] / n)
    p[:, 1], p[:, 2], p[:, 3] = np.sign(p[:, 1]) * c, c, n
    return p


def test_material_groups_join_exponent_variants_only():
    clusters = np.stack([RED, _with_exponent(GOLD, 70.0), BLUE, _with_exponent(RED, 30.0), GOLD])
    group = sp.material_groups(clusters)
    assert group[0] == group[3] and group[1] == group[4]
    assert len({group[0], group[1], group[2]}) == 3


def test_material_groups_judge_a_metal_by_its_lobe_colour():
    """Gold's diffuse term is a few per mille: its chromaticity is noise (the blob's two gold
    clusters differ by 0.17 in it), while the lobe carries the colour."""
    other = _with_exponent(GOLD, 70.0)
    other[:, 0] = other[:, 0].mean() * np.array([0.6, 1.0, 1.6])  # a bluish diffuse of the same size
    group = sp.material_groups(np.stack([GOLD, other, RED]))
    assert group[0] == group[1] != group[2]


def test_group_bases_prior_reproduces_each_cluster():
    clusters = np.stack([_with_exponent(GOLD, 70.0), GOLD])
    group = np.array([0, 0])
    basis, nbasis, prior = sp.group_bases(clusters, group)
    width = 3 + sp.LOBE_WIDTHS
    assert basis.shape == (2, width, 3, 4) and np.all(nbasis == width)
    np.testing.assert_array_equal(basis[0], basis[1])  # one basis per group
    rng = np.random.default_rng(0)
    u = sy._hemisphere(rng, 2000)
    v = sy._around(rng, u * [-1.0, -1.0, 1.0], 0.05)  # near the mirror: where the lobe matters
    for k in range(2):
        f_basis = sum(prior[k, j] * lf.evaluate(basis[k, j], u, v) for j in range(width))
        f_true = lf.evaluate(clusters[k], u, v)
        np.testing.assert_allclose(prior[k, 3:].sum(), 1.0)  # the lobe peak is the cluster's
        assert np.median(np.abs(f_basis - f_true) / f_true) < 0.05



def _core_and_shoulder(core_n, shoulder_peak, swap=False):
    """A metal of two lobes: a sharp core (gold's colour at ``core_n``) and a broad shoulder
    (N = 12) peaking at ``shoulder_peak`` per channel; ``swap`` stores the shoulder first."""
    core = _with_exponent(GOLD, core_n)[:, 1:4]
    base = shoulder_peak ** (1.0 / 12.0)
    shoulder = np.stack([-base * np.ones(3), base * np.ones(3), np.full(3, 12.0)], axis=1)
    lobes = (shoulder, core) if swap else (core, shoulder)
    return np.concatenate([GOLD[:, :1], *lobes], axis=1)


def test_two_lobe_group_bases_keep_the_shoulder_apart_from_the_core():
    """With two lobes the sharpest one takes the widths and the broader one a basis of its own,
    outside the fixed peak (stored in either order): the prior reproduces each cluster, and a
    region whose shoulder is twice its cluster's gets that from its samples while the core's
    peak stays fixed; its texels keep it (their shoulder pulled to the region's,
    ``SHOULDER_RIDGE``). (All lobes scaled together at one peak, the rule before, cannot.)"""
    from pipeline.brdf import projection as pj
    clusters = np.stack([_core_and_shoulder(70.0, 0.3), _core_and_shoulder(140.0, 0.3, swap=True)])
    basis, nbasis, prior = sp.group_bases(clusters, np.array([0, 0]))
    free = sp.free_bases(2)
    assert free == 4 and basis.shape == (2, free + sp.LOBE_WIDTHS, 3, 7)
    assert np.all(basis[:, 3, :, 1:4] == 0) and np.all(basis[:, 3, :, 4] < 0)  # the shoulder basis: lobe 2 only
    assert np.all(basis[:, free:, :, 4:6] == 0)  # the width bases: the core only
    assert np.all(np.diff(basis[0, free:, 0, 3]) > 0)  # at increasing exponents
    rng = np.random.default_rng(0)
    u = sy._hemisphere(rng, 3000)
    v = sy._around(rng, u * [-1.0, -1.0, 1.0], 0.3)
    for k in range(2):
        f_basis = sum(prior[k, j] * lf.evaluate(basis[k, j], u, v) for j in range(nbasis[k]))
        f_true = lf.evaluate(clusters[k], u, v)
        np.testing.assert_allclose(prior[k, free:].sum(), 1.0)  # the core's peak is the cluster's
        assert np.median(np.abs(f_basis - f_true) / f_true) < 0.05
    # a region of cluster 0 whose shoulder is twice as strong, seen away from the core: 30 texels'
    # equations pooled (the surface projection's levels), then one texel's own solve towards them
    truth = _core_and_shoulder(70.0, 0.6)
    mirror = u * [-1.0, -1.0, 1.0]
    angle = np.degrees(np.arccos(np.clip(np.sum(v * mirror, axis=1), -1, 1)))
    keep = np.flatnonzero((angle > 15) & (u[:, 2] > 0.3) & (v[:, 2] > 0.3))[:300]
    su, sv = u[keep], v[keep]
    r = lf.evaluate(truth, su, sv) * su[:, 2:3]
    texels = np.zeros(30, np.int32)
    offsets = np.arange(0, 301, 10, dtype=np.int64)
    ata, atb = pj.normal_equations(basis, nbasis, texels, offsets, su, sv, r)
    pooled = pj.stack_normal_equations(ata.sum(axis=0)[None], atb.sum(axis=0)[None])
    fit = lambda w: np.abs(sum(w[j] * lf.evaluate(basis[0, j], su, sv) for j in range(nbasis[0])) * su[:, 2:3] - r).sum()
    region = sp._solve_pooled(pooled, prior[[0]], texels[:1], nbasis, 0.001, True, free)[0]
    np.testing.assert_allclose(region[free:].sum(), prior[0, free:].sum(), rtol=1e-3)  # the core's peak
    assert region[3] == pytest.approx(2.0 * prior[0, 3], rel=0.1)
    # holding every lobe basis to one peak (one lobe's layout) cannot follow it
    held_all = sp._solve_pooled(pooled, prior[[0]], texels[:1], nbasis, 0.001, True, 3)[0]
    assert fit(region) < 0.5 * fit(held_all)
    own = sp._own_solve(ata[:1], atb[:1], texels[:1], nbasis, region[None], prior[[0]], 0.01, True, free)[0]
    assert own[3] == pytest.approx(region[3], rel=0.05)  # a texel keeps its region's shoulder

def _plane_capture(seed=0, size=30, seen=10):
    """Lumitexels on a plane; only the columns < ``seen`` have samples near their mirror lobe.

    The truth has N = 50 everywhere and a per-texel random albedo; the cluster BRDF says N = 41.
    """
    rng = np.random.default_rng(seed)
    col, row = np.meshgrid(np.arange(size), np.arange(size))
    texel = np.stack([col.ravel(), row.ravel()], axis=1).astype(np.int32)
    position = np.concatenate([texel * 1e-3, np.zeros((len(texel), 1))], axis=1)
    truth = np.repeat(_with_exponent(RED, 50.0)[None], len(texel), axis=0)
    truth[:, :, 0] *= rng.uniform(0.8, 1.2, (len(texel), 1))
    counts = np.full(len(texel), 8)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    u = sy._hemisphere(rng, offsets[-1])
    v = sy._hemisphere(rng, offsets[-1])
    lum = np.repeat(np.arange(len(texel)), counts)
    mirror = u * [-1.0, -1.0, 1.0]
    highlight = (texel[lum, 0] < seen) & (rng.random(len(u)) < 0.5)
    v[highlight] = sy._around(rng, mirror[highlight], 0.1)
    far = ~highlight & ((v * mirror).sum(axis=1) > np.cos(np.radians(30)))  # no lobe elsewhere
    v[far] = v[far] * [-1.0, -1.0, 1.0]
    u, v = u.astype(np.float32), v.astype(np.float32)
    r = sy.render_lumitexels(truth, offsets, u, v)
    return texel, position, truth, offsets, u, v, r


@pytest.mark.parametrize("sigma,ridge,levels", [
    (0.01, 1e-4, (1.0,)),  # one level wide enough to reach the unseen texels, a weak voxel ridge
    (0.002, 1e-4, (1.0,)),  # 3 sigma = 6 mm < 10 mm: only the whole-material level reaches them
    (0.004, 0.01, (4.0, 2.0, 1.0, 0.5)),  # the defaults' levels
])
def test_surface_pooling_carries_the_lobe_width_to_texels_that_never_saw_it(sigma, ridge, levels):
    texel, position, truth, offsets, u, v, r = _plane_capture()
    clusters = RED[None]  # N = 41: wrong for this surface
    group = sp.material_groups(clusters)
    basis, nbasis, prior = sp.group_bases(clusters, group)
    width = basis.shape[1]
    cluster = np.zeros(len(texel), np.int32)
    weights, sse, _, _ = sp.project_surface(basis, nbasis, prior, group, cluster, offsets, u, v, r, position,
                                      sigma=sigma, ridge=ridge, levels=levels)
    assert weights.shape == (len(texel), width) and np.all(weights >= 0) and sse.shape == (len(texel),)
    np.testing.assert_allclose(weights[:, 3:].sum(axis=1), 1.0, rtol=1e-5)  # fixed peak
    # the lobe 8 degrees off the mirror direction, at texels whose samples never came near it
    # (columns >= 20: at least 10 mm from the columns < 10 that saw it)
    rng = np.random.default_rng(5)
    unseen = np.flatnonzero(texel[:, 0] >= 20)
    du = sy._hemisphere(rng, len(unseen), min_cos=0.5)
    axis = du * [-1.0, -1.0, 1.0]
    perp = np.cross(axis, [0.0, 0.0, 1.0])
    perp /= np.linalg.norm(perp, axis=1, keepdims=True)
    dv = np.cos(np.radians(8)) * axis + np.sin(np.radians(8)) * perp
    f_true = lf.evaluate(truth[unseen], du, dv)
    f_fit = sum(weights[unseen, j, None] * lf.evaluate(basis[0, j], du, dv) for j in range(width))
    f_prior = lf.evaluate(RED, du, dv)
    error_fit = np.median(np.abs(f_fit - f_true) / f_true)
    error_prior = np.median(np.abs(f_prior - f_true) / f_true)
    assert error_fit < 0.5 * error_prior, (error_fit, error_prior)
    # diffuse colour stays per texel (not pooled): recovered albedo within a few percent
    rho_fit = weights[:, :3] * basis[0, [0, 1, 2], [0, 1, 2], 0]
    assert np.median(np.abs(rho_fit / truth[:, :, 0] - 1.0)) < 0.03


def test_leave_shots_out_validation_picks_the_ridge_that_predicts_held_out_shots():
    """The cluster says N = 41, the surface N = 50: a huge pooling ridge keeps the cluster's
    lobe, a small one follows the observed highlights. Held-out shots are better predicted by
    the small one, so the validation must choose it (and with one candidate, use it as is)."""
    texel, position, truth, offsets, u, v, r = _plane_capture()
    clusters = RED[None]
    group = sp.material_groups(clusters)
    basis, nbasis, prior = sp.group_bases(clusters, group)
    cluster = np.zeros(len(texel), np.int32)
    shot = np.random.default_rng(1).integers(0, 6, offsets[-1])
    candidates = (10.0, 1e-4)  # the right one second: an uninformative score would pick the first
    weights, _, chosen, heldout = sp.project_surface(basis, nbasis, prior, group, cluster, offsets, u, v, r, position,
                                            sigma=0.01, ridge=candidates, sample_shot=shot, folds=3)
    assert chosen.tolist() == [1e-4]
    alone, _, used, none = sp.project_surface(basis, nbasis, prior, group, cluster, offsets, u, v, r, position,
                                        sigma=0.01, ridge=1e-4)
    assert used.tolist() == [1e-4] and none is None  # one candidate: no validation
    assert heldout > 0
    np.testing.assert_allclose(weights, alone, atol=1e-6)
    stiff, _, _, _ = sp.project_surface(basis, nbasis, prior, group, cluster, offsets, u, v, r, position,
                                     sigma=0.01, ridge=10.0)
    assert not np.allclose(stiff, alone, atol=1e-3)  # the two candidates really differ
    # a caller's rejection threshold: below the held-out SSE nothing is solved, above it the same
    args = (basis, nbasis, prior, group, cluster, offsets, u, v, r, position)
    rejected, no_sse, same_choice, same_heldout = sp.project_surface(
        *args, sigma=0.01, ridge=candidates, sample_shot=shot, folds=3, heldout_limit=0.99 * heldout)
    assert rejected is None and no_sse is None and same_choice.tolist() == [1e-4] and same_heldout == heldout
    kept, *_ = sp.project_surface(*args, sigma=0.01, ridge=candidates, sample_shot=shot, folds=3,
                                  heldout_limit=1.01 * heldout)
    np.testing.assert_array_equal(kept, weights)


def test_surface_projection_in_chunks_gives_the_weights_of_the_whole_object(monkeypatch):
    # two groups with their own ridges: the pooled equations summed chunk by chunk, each chunk's
    # own equations built again, must give the one-piece solve's weights and SSE
    texel, position, truth, offsets, u, v, r = _plane_capture()
    clusters = np.stack([RED, RED[[2, 1, 0]]])
    group = sp.material_groups(clusters)
    assert len(set(group)) == 2
    basis, nbasis, prior = sp.group_bases(clusters, group)
    cluster = (texel[:, 1] % 7 == 0).astype(np.int32)
    args = (basis, nbasis, prior, group, cluster, offsets, u, v, r, position)
    options = dict(sigma=0.004, levels=(4.0, 2.0, 1.0, 0.5), group_ridge=np.array([1e-3, 3.0]))
    whole, whole_sse, chosen, _ = sp.project_surface(*args, **options)
    assert chosen.tolist() == [1e-3, 3.0]
    monkeypatch.setattr(sp, "SOLVE_CHUNK", 97)  # not a divisor of the lumitexel count
    monkeypatch.setattr(sp, "VALUE_CHUNK", 41)  # the second pass in pieces of its own
    assert len(list(sp._row_chunks(len(cluster)))) > 5
    chunked, chunked_sse, _, _ = sp.project_surface(*args, **options)
    np.testing.assert_allclose(chunked, whole, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(chunked_sse, whole_sse, rtol=1e-6, atol=1e-12)


def test_validation_needs_a_shot_per_sample_and_two_folds():
    texel, position, truth, offsets, u, v, r = _plane_capture(size=6, seen=2)
    clusters = RED[None]
    group = sp.material_groups(clusters)
    basis, nbasis, prior = sp.group_bases(clusters, group)
    cluster = np.zeros(len(texel), np.int32)
    args = (basis, nbasis, prior, group, cluster, offsets, u, v, r, position)
    with pytest.raises(ValueError, match="one shot per sample"):
        sp.project_surface(*args, sigma=0.01, ridge=(1e-3, 1.0), sample_shot=np.zeros(3, int))
    with pytest.raises(ValueError, match="at least 2 folds"):
        sp.project_surface(*args, sigma=0.01, ridge=(1e-3, 1.0), sample_shot=np.zeros(offsets[-1], int), folds=1)
    # one shot only: every fold is empty or everything, the scores say nothing: the fallback
    _, _, chosen, heldout = sp.project_surface(*args, sigma=0.01, ridge=(1e-3, 1.0), sample_shot=np.zeros(offsets[-1], int))
    assert chosen.tolist() == [1e-3]  # the candidate nearest projection.DEFAULT_RIDGE (0.01) in log
    assert heldout is None


def test_fixed_peak_is_a_constraint_of_the_solve_so_a_seen_tail_is_fitted():
    """One texel of gold at N = 95 seen only in its tail (8-20 degrees from the mirror), its
    pooled target at N = 60: the lobe weights keep the cluster's peak (their sum) and follow
    the seen samples. Rescaling a free solve to the peak afterwards (the former rule) misses
    them here by 62 % (the free solve trades peak against width along a tail)."""
    from pipeline.brdf import projection as pj
    clusters = np.stack([_with_exponent(GOLD, 60.0), _with_exponent(GOLD, 120.0)])
    basis, nbasis, prior = sp.group_bases(clusters, np.array([0, 0]), delta=0.1)
    truth = _with_exponent(GOLD, 95.0)
    rng = np.random.default_rng(3)
    u = sy._hemisphere(rng, 4000)
    mirror = u * [-1.0, -1.0, 1.0]
    v = sy._around(rng, mirror, 0.35)
    angle = np.degrees(np.arccos(np.clip(np.sum(v * mirror, axis=1), -1, 1)))
    keep = (angle > 8) & (angle < 20) & (u[:, 2] > 0.3) & (v[:, 2] > 0.3)
    u, v = u[keep][:12], v[keep][:12]
    r = lf.evaluate(truth, u, v) * u[:, 2:3]
    cluster = np.array([0], np.int32)
    ata, atb = pj.normal_equations(basis, nbasis, cluster, np.array([0, len(u)], np.int64), u, v, r)
    target = prior[[0]]  # the N = 60 cluster's weights

    def misfit(weights):  # relative L1 of the red channel over the seen samples
        f = sum(weights[j] * lf.evaluate(basis[0, j], u, v) for j in range(nbasis[0]))[:, 0] * u[:, 2]
        return np.abs(f - r[:, 0]).sum() / r[:, 0].sum()

    weights = sp._own_solve(ata, atb, cluster, nbasis, target, prior[[0]], 0.1, True)
    np.testing.assert_allclose(weights[0, 3:].sum(), prior[0, 3:].sum(), rtol=1e-9)
    assert misfit(target[0]) > 0.5  # what a texel that saw nothing keeps
    assert misfit(weights[0]) < 0.15  # measured 0.11


def test_clipped_highlights_do_not_pull_the_surface_projection_down():
    """Samples above a clip level become lower bounds (censored). They are linearised at the
    cluster's own BRDF (its prior weights), not at basis slot 0, which is a diffuse basis in
    the surface projection: linearised there, every clipped sample counted as exact at the clip
    level and the seen texels' lobe peak came out 9 % low (0.907 against 0.988)."""
    from pipeline.brdf import fitting as ft
    texel, position, truth, offsets, u, v, r = _plane_capture()
    clusters = RED[None]
    group = sp.material_groups(clusters)
    basis, nbasis, prior = sp.group_bases(clusters, group)
    cluster = np.zeros(len(texel), np.int32)
    clip = np.percentile(r[:, 0], 97)
    censored = (r > clip).any(axis=1)
    assert censored.sum() > 100
    seen = texel[:, 0] < 10
    peak = {}
    for name, rr in (("full", r), ("clipped", ft.with_censored(np.minimum(r, clip), censored))):
        weights, *_ = sp.project_surface(basis, nbasis, prior, group, cluster, offsets, u, v, rr, position,
                                         sigma=0.004, ridge=0.01, levels=(4.0, 2.0, 1.0, 0.5), fixed_peak=False)
        peak[name] = np.median(weights[seen, 3:].sum(axis=1))
    assert abs(peak["clipped"] / peak["full"] - 1.0) < 0.02, peak


def test_validation_rows_bound_every_group_and_repeat():
    from pipeline.brdf import surface_projection as sp

    group = np.repeat([0, 1, 2], [50, 5000, 300])
    rows = sp.validation_rows(group, 3, limit=400, seed=0)
    assert np.array_equal(rows, np.sort(rows)) and len(np.unique(rows)) == len(rows)
    per_group = np.bincount(group[rows], minlength=3)
    assert list(per_group) == [50, 400, 300]  # small groups whole, the large one capped
    assert np.array_equal(rows, sp.validation_rows(group, 3, limit=400, seed=0))  # same input, same rows


def test_gaussian_voxel_matrix_is_the_dense_gaussian_within_three_sigma_of_each_group():
    rng = np.random.default_rng(3)
    centre = rng.uniform(0.0, 1.0, (300, 3))
    group = rng.integers(0, 3, 300)
    sigma = 0.08
    matrix = sp.gaussian_voxel_matrix(centre, group, sigma)
    distance = np.linalg.norm(centre[:, None] - centre[None], axis=2)
    want = np.where((distance <= 3 * sigma) & (group[:, None] == group[None]),
                    np.exp(-0.5 * (distance / sigma) ** 2), 0.0)
    np.fill_diagonal(want, 2.0)  # the weight every default was chosen with (see the docstring)
    assert matrix.has_canonical_format
    np.testing.assert_allclose(matrix.toarray(), want, rtol=1e-12, atol=0)
    assert matrix.nnz == np.count_nonzero(want)


def test_sum_matrix_adds_each_lumitexel_into_its_voxel():
    index = np.array([2, 0, 2, 1, 2])
    values = np.arange(10.0).reshape(5, 2)
    np.testing.assert_array_equal(sp._sum_matrix(index, 4) @ values,
                                  [[2, 3], [6, 7], [0 + 4 + 8, 1 + 5 + 9], [0, 0]])


@pytest.mark.parametrize("n, spread", [(0, 1), (1, 1), (1000, 3), (5000, 10 ** 12)])
def test_unique_of_runs_is_numpys_unique_with_its_inverse(n, spread):
    rng = np.random.default_rng(n)
    code = np.repeat(rng.integers(-spread, spread, max(n // 4, 1)), rng.integers(1, 8, max(n // 4, 1)))[:n]
    unique, inverse = sp._unique_of_runs(code.astype(np.int64))
    expected, expected_inverse = np.unique(code, return_inverse=True)
    assert np.array_equal(unique, expected) and np.array_equal(inverse, expected_inverse.ravel())
    assert np.array_equal(unique[inverse], code)


def test_most_frequent_value_per_index_takes_the_lowest_of_equally_frequent():
    index = np.array([0, 0, 0, 1, 1, 2, 2, 2, 2, 1])
    value = np.array([2, 2, 1, 0, 3, 1, 0, 0, 1, 3])  # 2: values 0 and 1 twice each
    np.testing.assert_array_equal(sp._most_frequent(index, value, 4, 4), [2, 3, 0, 0])



def test_interpolation_reuses_its_trees_and_gives_the_same_weights():
    """The finest level's k-d trees are built once per group for all pieces (issue 19: 1093
    builds, 2.6 s, at 2048²): the same matrix as without the cache, piece by piece."""
    rng = np.random.default_rng(5)
    centre = rng.uniform(0, 1, (400, 3))
    voxel_group = rng.integers(0, 3, 400)
    points = rng.uniform(0, 1, (1000, 3))
    point_group = rng.integers(0, 3, 1000)
    whole = sp.interpolation_matrix(centre, voxel_group, points, point_group, 0.1)
    trees = {}
    pieces = [sp.interpolation_matrix(centre, voxel_group, points[rows], point_group[rows], 0.1, trees=trees)
              for rows in np.array_split(np.arange(1000), 4)]
    assert sorted(trees) == [0, 1, 2]
    first = {g: id(tree) for g, (_, tree) in trees.items()}
    again = sp.interpolation_matrix(centre, voxel_group, points[:10], point_group[:10], 0.1, trees=trees)
    assert {g: id(tree) for g, (_, tree) in trees.items()} == first  # built once
    stacked = sp.sparse.vstack(pieces).toarray()
    np.testing.assert_array_equal(stacked, whole.toarray())
    np.testing.assert_array_equal(again.toarray(), whole[:10].toarray())
