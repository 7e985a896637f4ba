import os
import warnings

import numpy as np
import pytest

from pipeline.brdf import fitting as ft
from pipeline.brdf import lafortune as lf
from pipeline.brdf import synthetic as sy


def test_single_fit_recovers_gold_with_noise():
    truth = sy.MATERIAL_LIBRARY["gold"]
    d = sy.make_lumitexels(truth[None], width=30, height=30, variation=0.0, noise=0.01, seed=1)
    fit = ft.fit_brdf(d.offsets, d.u, d.v, d.r)
    np.testing.assert_allclose(fit.params[:, 0], truth[:, 0], rtol=0.05)
    np.testing.assert_allclose(fit.params[:, 1:3], truth[:, 1:3], rtol=0.01)
    np.testing.assert_allclose(fit.params[:, 3], truth[:, 3], rtol=0.03)


def test_single_fit_recovers_matte_and_covariance_is_sane():
    truth = sy.MATERIAL_LIBRARY["blue matte"]
    d = sy.make_lumitexels(truth[None], width=30, height=30, variation=0.0, noise=0.01, seed=2)
    fit = ft.fit_brdf(d.offsets, d.u, d.v, d.r)
    np.testing.assert_allclose(fit.params[:, 0], truth[:, 0], rtol=0.05)
    lobe_true = lf.radiance(truth, d.u[:2000], d.v[:2000])
    lobe_fit = lf.radiance(fit.params, d.u[:2000], d.v[:2000])
    assert np.sqrt(np.mean((lobe_true - lobe_fit) ** 2)) < 0.003 * lobe_true.mean() + 1e-4
    cov, ex = ft.parameter_covariance(fit.params, d.offsets, d.u, d.v, d.r)
    assert cov.shape == (12, 12)
    sd = np.sqrt(np.diag(cov)).reshape(3, 4)
    assert np.all(sd[:, 0] < 0.01) and np.all(np.isfinite(sd))
    assert ex["sigma2"] > 0


def test_objective_gradient_matches_finite_differences():
    d = sy.make_lumitexels(2, width=8, height=8, seed=4)
    p = np.stack([sy.MATERIAL_LIBRARY["red plastic"], sy.MATERIAL_LIBRARY["blue matte"]]) * 1.05
    t = np.random.default_rng(0).uniform(0, 1, (64, 2))
    _, g, _ = ft.combo_objective(p, t, d.offsets, d.u, d.v, d.r)
    num = np.zeros_like(g)
    for idx in np.ndindex(p.shape):
        h = 1e-6 * max(1.0, abs(p[idx]))
        pp, pm = p.copy(), p.copy()
        pp[idx] += h
        pm[idx] -= h
        num[idx] = (ft.combo_objective(pp, t, d.offsets, d.u, d.v, d.r)[0]
                    - ft.combo_objective(pm, t, d.offsets, d.u, d.v, d.r)[0]) / (2 * h)
    np.testing.assert_allclose(g, num, rtol=1e-4, atol=1e-9)


def test_error_matrix_is_intensity_plus_colour():
    m = ft.error_matrix(3.0)
    grey = np.ones(3) * 0.1
    colour = np.array([0.1, -0.1, 0.0])
    np.testing.assert_allclose(grey @ m @ grey, 3.0 * grey @ grey)
    np.testing.assert_allclose(colour @ m @ colour, colour @ colour)


def test_selection_prefers_highlights_and_is_deterministic():
    d = sy.make_lumitexels(1, width=40, height=40, samples=4, highlight_fraction=0.1, seed=5)
    sel = ft.select_lumitexels(d.offsets, d.u, d.v, 300, seed=0)
    assert len(sel) == 300 and np.all(np.diff(sel) > 0)
    np.testing.assert_array_equal(sel, ft.select_lumitexels(d.offsets, d.u, d.v, 300, seed=0))
    score = ft.highlight_score(d.offsets, d.u, d.v)
    assert score[sel].mean() > 1.2 * score.mean()


def test_empty_lumitexels_are_harmless():
    d = sy.make_lumitexels(1, width=10, height=10, empty_fraction=0.3, seed=6)
    err = ft.lumitexel_errors(sy.MATERIAL_LIBRARY["red plastic"], d.offsets, d.u, d.v, d.r)
    empty = np.diff(d.offsets) == 0
    assert empty.any() and np.all(err[empty] == 0) and np.all(np.isfinite(err))
    sel = ft.select_lumitexels(d.offsets, d.u, d.v, 1000)
    assert not np.any(empty[sel])


def _clipped(d, level=0.3):
    """Lumitexels with their highlights clipped at ``level``: values and the censoring flag."""
    censored = (d.r >= level).any(axis=1)
    r = d.r.copy()
    r[censored] = np.minimum(r[censored], np.float32(level))
    return r, censored


def test_censored_samples_are_one_sided_and_gradient_matches_finite_differences():
    d = sy.make_lumitexels(2, width=8, height=8, seed=4)
    r, censored = _clipped(d, 0.1)
    assert 0.01 < censored.mean() < 0.5
    rc = ft.with_censored(r, censored)
    assert rc.shape == (len(r), 4) and ft.with_censored(r, None) is r
    assert ft.with_censored(r, np.zeros(len(r), bool)) is r  # nothing censored: the old arrays
    assert ft.uncensored_count(d.offsets, rc) == int((~censored).sum())
    p = np.stack([sy.MATERIAL_LIBRARY["red plastic"], sy.MATERIAL_LIBRARY["blue matte"]]) * 1.05
    t = np.random.default_rng(0).uniform(0, 1, (64, 2))
    sse, g, _ = ft.combo_objective(p, t, d.offsets, d.u, d.v, rc)
    # By hand: censored channels count only where under-predicted.
    pred = t[:, :1].repeat(np.diff(d.offsets), 0) * lf.radiance(p[0], d.u, d.v) \
        + t[:, 1:].repeat(np.diff(d.offsets), 0) * lf.radiance(p[1], d.u, d.v)
    res = pred - r
    res[censored] = np.minimum(res[censored], 0.0)
    m = ft.error_matrix()
    np.testing.assert_allclose(sse, np.einsum("sc,cd,sd->", res, m, res), rtol=1e-6)
    num = np.zeros_like(g)
    for idx in np.ndindex(p.shape):
        h = 1e-6 * max(1.0, abs(p[idx]))
        pp, pm = p.copy(), p.copy()
        pp[idx] += h
        pm[idx] -= h
        num[idx] = (ft.combo_objective(pp, t, d.offsets, d.u, d.v, rc)[0]
                    - ft.combo_objective(pm, t, d.offsets, d.u, d.v, rc)[0]) / (2 * h)
    np.testing.assert_allclose(g, num, rtol=1e-4, atol=1e-9)
    # The per-lumitexel errors use the same one-sided residual; the plain SSE skips them.
    err = ft.lumitexel_errors(p, d.offsets, d.u, d.v, rc)
    lum = np.repeat(np.arange(64), np.diff(d.offsets))
    for k in range(2):
        rk = lf.radiance(p[k], d.u, d.v) - r
        rk[censored] = np.minimum(rk[censored], 0.0)
        e = np.bincount(lum, np.einsum("sc,cd,sd->s", rk, m, rk), 64) / np.maximum(np.diff(d.offsets), 1)
        np.testing.assert_allclose(err[:, k], e, rtol=1e-4, atol=1e-9)
    sse_plain = ft.assigned_sse(p[:1, None], np.ones((64, 1)), np.zeros(64, np.int32), d.offsets, d.u, d.v, rc)
    plain = (lf.radiance(p[0], d.u, d.v) - r) ** 2
    np.testing.assert_allclose(sse_plain.sum(), plain[~censored].sum(), rtol=1e-5)


def test_censored_fit_recovers_the_clipped_lobe_height():
    truth = sy.MATERIAL_LIBRARY["red plastic"]
    d = sy.make_lumitexels(truth[None], width=20, height=20, samples=40, variation=0.0, noise=0.0, seed=5)
    level = np.float32(np.percentile(d.r.max(axis=1), 97))
    r, censored = _clipped(d, level)
    exact = ft.fit_brdf(d.offsets, d.u, d.v, d.r)
    naive = ft.fit_brdf(d.offsets, d.u, d.v, r)
    cens = ft.fit_brdf(d.offsets, d.u, d.v, ft.with_censored(r, censored))
    peak = d.r.max(axis=1) >= level
    top = lambda p: lf.radiance(p, d.u[peak], d.v[peak]).mean()
    want = d.r[peak].mean()
    # Taking clipped values as exact flattens the lobe; as lower bounds it comes back.
    assert abs(top(cens.params) - want) < 0.5 * abs(top(naive.params) - want)
    assert top(cens.params) > top(naive.params)
    np.testing.assert_allclose(cens.params[:, 3], exact.params[:, 3], rtol=0.1)


def test_fit_revives_a_lobe_dead_in_some_channels():
    """A warm start whose lobe died in G and B (zero value and gradient everywhere there) used
    to stay stuck, explaining the white highlight of red enamel with cyan diffuse (gourd: error
    0.76 -> 0.04 with the revived start); with ``revive_dead_lobes`` the fit also tries the live
    lobe in every channel."""
    truth = np.array([[0.14, -1.0, 1.0, 60.0], [0.03, -1.0, 1.0, 60.0], [0.02, -1.0, 1.0, 60.0]])
    d = sy.make_lumitexels(truth[None], width=30, height=30, variation=0.0, noise=0.01, seed=5)
    stuck = truth.copy()
    stuck[1:, 0] = 0.5  # highlight energy put in diffuse
    stuck[1:, 1:] = [0.05, 0.07, 180.0]  # base <= 0.07: (0.07)^180 is zero to the last digit
    assert ft.has_dead_channel_lobe(stuck) and not ft.has_dead_channel_lobe(truth)
    stays = ft.fit_brdf(d.offsets, d.u, d.v, d.r, init=stuck, maxeval=150)
    assert stays.params[1, 0] > 0.2  # without the revived start the highlight stays in diffuse
    fit = ft.fit_brdf(d.offsets, d.u, d.v, d.r, init=stuck, maxeval=150, revive_dead_lobes=True)
    assert fit.error < 0.2 * stays.error
    np.testing.assert_allclose(fit.params[:, 0], truth[:, 0], rtol=0.1, atol=0.003)
    np.testing.assert_allclose(fit.params[:, 3], truth[:, 3], rtol=0.05)


@pytest.mark.parametrize("material, seed, width, samples", [
    ("gold", 0, 1, 3), ("gold", 3, 2, 2), ("white gloss", 0, 1, 3), ("gold", 4, 2, 2)])
def test_fit_on_few_samples_stays_inside_the_parameter_box(material, seed, width, samples):
    """A two-lobe fit to a few samples: SLSQP's line search in the whitened variables stepped to
    log N > 709, where exp overflowed (a RuntimeWarning on the terminal; the last case ended in an
    uncaught ``nlopt.runtime_error``). Now every evaluation is inside the box, without warnings."""
    d = sy.make_lumitexels(sy.MATERIAL_LIBRARY[material][None], width=width, height=width,
                           samples=samples, noise=0.05, seed=seed)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        fit = ft.fit_brdf(d.offsets, d.u, d.v, d.r, lobes=2)
    assert np.all(np.isfinite(fit.params)) and np.isfinite(fit.error)
    assert np.all(fit.params >= lf.lower_bounds(2) - 1e-9) and np.all(fit.params <= lf.upper_bounds(2) + 1e-9)
    assert np.all(lf.energy_constraint(fit.params[None])[0] <= 1e-7)


def test_free_diffuse_errors_match_a_dense_grid_of_diffuse_factors():
    """The closed-form best diffuse factor against a brute-force grid (numpy, per sample)."""
    from pipeline.brdf import lafortune as lf
    from pipeline.brdf import synthetic as sy

    data = sy.make_lumitexels(3, width=10, height=10, samples=(3, 9), noise=0.01, seed=4)
    params = sy.default_materials(3)
    censored = np.zeros(len(data.r), bool)
    censored[::7] = True  # one-sided; counted at factor 1
    fast = ft.free_diffuse_errors(params, data.offsets, data.u, data.v, ft.with_censored(data.r, censored), 0.7, 1.4)
    mat = ft.error_matrix()
    lumitexel = np.repeat(np.arange(len(data.offsets) - 1), np.diff(data.offsets))
    counts = np.diff(data.offsets)
    for k, p in enumerate(params):
        diffuse = p[:, 0][None] * data.u[:, 2:3]
        rest = lf.radiance(p, data.u, data.v).astype(np.float64) - diffuse - data.r
        one_sided = np.minimum(diffuse + rest, 0.0)
        fixed = np.bincount(lumitexel, np.where(censored, np.einsum("si,ij,sj->s", one_sided, mat, one_sided), 0.0),
                            minlength=len(counts))
        best = np.full(len(counts), np.inf)
        for factor in np.linspace(0.7, 1.4, 1401):
            d = factor * diffuse + rest
            e = np.where(censored, 0.0, np.einsum("si,ij,sj->s", d, mat, d))
            best = np.minimum(best, np.bincount(lumitexel, e, minlength=len(counts)))
        expected = (best + fixed) / np.maximum(counts, 1)
        # atol: the reference's float32 radiance, not the kernel (float64 sums), sets the floor
        assert np.allclose(fast[:, k], expected, rtol=1e-4, atol=1e-8), k


def test_kernels_keep_prange_only_after_compiling():
    """numba pops the keys of a ``parallel=`` dict as it reads them: a dict left the dispatcher
    with ``{}`` ("everything parallel") for its next specialisation. pipeline.jit passes an
    options object instead; it must still read prange-only after a compilation."""
    from pipeline.brdf import synthetic as sy

    data = sy.make_lumitexels(1, width=4, height=4, samples=3, seed=0)
    ft.combo_objective(sy.default_materials(1), np.ones((16, 1)), data.offsets, data.u, data.v, data.r)
    options = ft._combo_kernel.targetoptions["parallel"]
    assert options.prange and not (options.numpy or options.reduction or options.setitem or options.fusion)


def test_distinct_lobes_tells_a_sharp_and_a_broad_lobe_from_one_lobe_split_in_two():
    def two(n1, n2, weak=1.0):
        lobe = lambda n, c: [-c, c, n]
        return np.array([[0.1, *lobe(n1, 1.0), *lobe(n2, weak)]] * 3)

    assert ft.distinct_lobes(two(1000.0, 20.0))
    assert not ft.distinct_lobes(two(90.0, 70.0))
    assert ft.distinct_lobes(two(90.0, 70.0)[:, :4])  # one lobe: nothing to tell apart
    # the exponents are read where the lobes carry their energy: a dead lobe does not count
    assert ft.distinct_lobes(two(90.0, 20.0, weak=0.0))
    strongest = ft.strongest_lobe(two(90.0, 20.0, weak=0.5))
    assert strongest.shape == (3, 4) and np.all(strongest[:, 3] == 90.0)


def test_own_errors_are_the_lumitexel_errors_of_the_assigned_brdf():
    d = sy.make_lumitexels(3, width=20, height=20, samples=(3, 9), empty_fraction=0.1, seed=2)
    params = d.material_params
    assignment = np.random.default_rng(0).integers(0, 3, len(d.texel))
    every = ft.lumitexel_errors(params, d.offsets, d.u, d.v, d.r)
    own = ft.own_errors(params, assignment, d.offsets, d.u, d.v, d.r)
    np.testing.assert_array_equal(own, every[np.arange(len(assignment)), assignment])
    assert own.dtype == np.float32 and (own > 0).any()


def test_best_brdfs_are_the_argmin_and_min_of_the_lumitexel_errors():
    d = sy.make_lumitexels(3, width=24, height=24, samples=(3, 9), empty_fraction=0.1, seed=4)
    params = np.concatenate([d.material_params, d.material_params[1:2]])  # 3 and 1 tie exactly
    censored = np.random.default_rng(1).random(len(d.u)) < 0.05
    r = ft.with_censored(d.r, censored)
    every = ft.lumitexel_errors(params, d.offsets, d.u, d.v, r)
    best, error = ft.best_brdfs(params, d.offsets, d.u, d.v, r)
    np.testing.assert_array_equal(best, np.argmin(every, axis=1))  # the tie goes to 1, never 3
    np.testing.assert_array_equal(error, every.min(axis=1))
    assert best.dtype == np.int32 and set(np.unique(best)) == {0, 1, 2} and (error > 0).any()
    sel = np.arange(5, len(d.texel), 7)
    sub_best, sub_error = ft.best_brdfs(params, d.offsets, d.u, d.v, r, sel)
    np.testing.assert_array_equal(sub_best, best[sel])
    np.testing.assert_array_equal(sub_error, error[sel])
    # no intensity weight: M is singular, a sample's term may round below 0, the whole rows decide
    flat = ft.lumitexel_errors(params, d.offsets, d.u, d.v, r, intensity_weight=0.0)
    flat_best, flat_error = ft.best_brdfs(params, d.offsets, d.u, d.v, r, intensity_weight=0.0)
    np.testing.assert_array_equal(flat_best, np.argmin(flat, axis=1))
    np.testing.assert_array_equal(flat_error, flat.min(axis=1))


def test_released_pages_of_a_mapped_array_read_back_the_same(tmp_path):
    data = np.random.default_rng(0).random((50000, 3)).astype(np.float32)
    np.save(tmp_path / "r.npy", data)
    mapped = np.load(tmp_path / "r.npy", mmap_mode="r")
    assert float(mapped.sum()) == float(data.sum())
    assert ft.release_pages(mapped[10:]) is True  # a view of the map: the map itself
    np.testing.assert_array_equal(mapped, data)
    assert ft.release_pages(data) is False  # in memory: nothing to release
    written = np.load(tmp_path / "r.npy", mmap_mode="c")  # copy-on-write: its writes live in its pages
    written[0] = 7.0
    assert ft.release_pages(written) is False
    assert (written[0] == 7.0).all()


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="Linux resident-set figures")
def test_a_pass_over_mapped_samples_leaves_only_what_it_did_not_read_resident(tmp_path, resident_mb):
    d = sy.make_lumitexels(2, width=64, height=64, samples=(6, 9), seed=4)
    many = 6_000_000 // len(d.u)  # ~70 MB per array: far above the test process's other file pages
    offsets = np.concatenate([[0], np.cumsum(np.tile(np.diff(d.offsets), many))])
    for name, a in (("u", d.u), ("v", d.v), ("r", d.r)):
        np.save(tmp_path / f"{name}.npy", np.tile(a, (many, 1)))
    u, v, r = (np.load(tmp_path / f"{name}.npy", mmap_mode="r") for name in "uvr")
    before = resident_mb("RssFile")
    half = np.arange((len(offsets) - 1) // 2)
    errors = ft.lumitexel_errors(d.material_params, offsets, u, v, r, half)  # releases what it read
    assert resident_mb("RssFile") - before < 10
    float(u[: len(u) // 2].sum())  # reading again maps the pages back in, with the same values
    assert resident_mb("RssFile") - before > 20
    np.testing.assert_array_equal(ft.lumitexel_errors(d.material_params, offsets, u, v, r, half[:100]),
                                  errors[:100])
    ft.release_pages(u, (0, len(u) // 2))
    assert resident_mb("RssFile") - before < 10


def test_gather_in_slices_copies_the_rows_samples_of_a_mapped_table(tmp_path):
    # the thinned copies are gathered slice by slice from the memory-mapped table (its pages
    # released after each): the same samples, in the rows' order, as one fancy-indexed gather
    rng = np.random.default_rng(3)
    counts = rng.integers(0, 6, 500)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    mapped = []
    for name, width in (("u", 3), ("v", 3), ("r", 4)):
        np.save(tmp_path / f"{name}.npy", rng.random((int(offsets[-1]), width), dtype=np.float32))
        mapped.append(np.load(tmp_path / f"{name}.npy", mmap_mode="r"))
    rows = np.sort(rng.choice(500, 123, replace=False)).astype(np.int64)
    take = np.concatenate([np.arange(offsets[i], offsets[i + 1]) for i in rows])
    sub_offsets, *copies = ft.gather_samples(offsets, *mapped, rows, chunk=7)
    np.testing.assert_array_equal(sub_offsets, np.concatenate([[0], np.cumsum(counts[rows])]))
    for copy, source in zip(copies, mapped):
        assert copy.dtype == np.float32 and not copy.flags.writeable
        np.testing.assert_array_equal(copy, np.asarray(source)[take])


def test_fit_of_a_subset_is_the_same_on_its_compact_copy(monkeypatch):
    # fit_brdf fits a sorted subset on a copy of its samples (compact_selection): the same
    # parameters and error, bit for bit, as reading them in place from the whole table
    data = sy.make_lumitexels(2, 40, 30, samples=(5, 9), seed=4)
    sel = np.sort(np.random.default_rng(1).choice(len(data.offsets) - 1, 200, replace=False)).astype(np.int64)
    compact = ft.compact_selection(data.offsets, data.u, data.v, data.r, sel)
    assert len(compact[0]) == len(sel) + 1 and compact[-1].tolist() == list(range(len(sel)))
    assert ft.compact_selection(data.offsets, data.u, data.v, data.r, sel[::-1])[1] is data.u  # unsorted: as is
    copied = ft.fit_brdf(data.offsets, data.u, data.v, data.r, sel, maxeval=60)
    monkeypatch.setattr(ft, "compact_selection", lambda offsets, u, v, r, sel: (offsets, u, v, r, sel))
    in_place = ft.fit_brdf(data.offsets, data.u, data.v, data.r, sel, maxeval=60)
    np.testing.assert_array_equal(copied.params, in_place.params)
    assert copied.error == in_place.error and copied.samples == in_place.samples


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="Linux resident-set figures")
def test_a_fit_of_a_spread_subset_leaves_no_mapped_page_resident(tmp_path, resident_mb):
    # every 10th lumitexel of a mapped table touches every one of its pages: fitted in place,
    # the whole table stayed resident (2.2 GB of the 2048² fit stage's peak)
    d = sy.make_lumitexels(2, width=64, height=64, samples=(6, 9), seed=4)
    many = 6_000_000 // len(d.u)
    offsets = np.concatenate([[0], np.cumsum(np.tile(np.diff(d.offsets), many))])
    for name, a in (("u", d.u), ("v", d.v), ("r", d.r)):
        np.save(tmp_path / f"{name}.npy", np.tile(a, (many, 1)))
    u, v, r = (np.load(tmp_path / f"{name}.npy", mmap_mode="r") for name in "uvr")
    before = resident_mb("RssFile")
    spread = np.arange(0, len(offsets) - 1, 10, dtype=np.int64)
    fit = ft.fit_brdf(offsets, u, v, r, spread, maxeval=3, start_evals=2)
    assert fit.samples == ft.sample_count(offsets, spread) and np.isfinite(fit.error)
    assert resident_mb("RssFile") - before < 10
    float(u[::1000].sum())  # the check can fail: reading maps pages back in
    assert resident_mb("RssFile") - before > 20
