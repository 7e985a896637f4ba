import json

import numpy as np
import pytest

from pipeline.brdf import materials as mt
from pipeline.brdf import synthetic as sy

from test_labels import ENAMEL  # the twins' glossy material


@pytest.fixture(scope="module")
def data():
    return sy.make_lumitexels(3, width=70, height=70, empty_fraction=0.01, seed=3)


@pytest.fixture(scope="module")
def fit(data):
    cfg = mt.MaterialFitConfig(materials=3, subset_size=2000, refit_size=4000, pfa_subset=500,
                               pfa_iterations=15)
    steps = []
    res = mt.fit_materials(data.offsets, data.u, data.v, data.r, data.texel, cfg,
                           progress=lambda s, f: steps.append(s))
    res.steps = steps
    return res


def test_shapes_and_weights(fit, data):
    n_lum = len(data.offsets) - 1
    c = fit.cluster_params.shape[0]
    assert fit.cluster.shape == (n_lum,) and fit.cluster.dtype == np.int32
    assert fit.basis_params.shape[:2] == (c, 6) and fit.basis_params.dtype == np.float32
    assert fit.weights.shape == (n_lum, 6) and np.all(fit.weights >= 0)
    for k in range(c):  # unused basis slots are zero and carry zero weight
        m = fit.basis_count[k]
        assert np.all(fit.basis_params[k, m:] == 0)
        assert np.all(fit.weights[fit.cluster == k, m:] == 0)
    empty = np.diff(data.offsets) == 0
    # unmeasured lumitexels borrow their neighbours' weights (pooled projection), never zero
    assert empty.any() and np.all(fit.weights[empty].sum(axis=1) > 0.5)
    assert "select" in fit.steps and "pfa" in fit.steps
    json.dumps(fit.to_dict())


def test_rms_decreases(fit):
    assert fit.rms_single > fit.rms_clusters > fit.rms_projected >= fit.rms_pfa
    assert fit.rms_by_cluster_count[0][0] == 1 and len(fit.rms_by_cluster_count) == 5


def test_materials_are_separated_and_albedo_recovered(fit, data):
    for m in range(3):
        dom = [k for k in range(len(fit.cluster_params))
               if np.bincount(data.material[fit.cluster == k], minlength=3).argmax() == m]
        assert np.isin(fit.cluster[data.material == m], dom).mean() >= 0.95
    # diffuse albedo of each lumitexel from its weighted basis vs truth
    rho = np.einsum("lb,lbc->lc", fit.weights, fit.basis_params[fit.cluster][..., 0])
    has = np.diff(data.offsets) > 0
    rel = np.abs(rho[has] - data.params[has, :, 0]) / data.params[has, :, 0]
    assert np.median(rel) < 0.05


def test_deterministic(data):
    cfg = mt.MaterialFitConfig(materials=2, subset_size=800, refit_size=1000, pfa_iterations=5,
                               pfa_subset=200, basis_size=4)
    a = mt.fit_materials(data.offsets, data.u, data.v, data.r, data.texel, cfg)
    b = mt.fit_materials(data.offsets, data.u, data.v, data.r, data.texel, cfg)
    np.testing.assert_array_equal(a.cluster, b.cluster)
    np.testing.assert_array_equal(a.weights, b.weights)


def test_auto_lobes_and_tiny_input():
    d = sy.make_lumitexels(1, width=10, height=10, seed=7)
    cfg = mt.MaterialFitConfig(lobes="auto", subset_size=100, pfa_iterations=5)
    res = mt.fit_materials(d.offsets, d.u, d.v, d.r, d.texel, cfg)
    assert res.lobe_count in (1, 2)
    assert res.basis_params.shape[-1] == 1 + 3 * res.lobe_count
    assert res.rms_projected <= res.rms_clusters * 1.001


def test_timings_account_for_the_whole_fit():
    """Steps plus ``other`` add up to the wall time of the call (nothing hides, issue 19)."""
    import time

    d = sy.make_lumitexels(1, width=10, height=10, seed=7)
    start = time.perf_counter()
    res = mt.fit_materials(d.offsets, d.u, d.v, d.r, d.texel, mt.MaterialFitConfig(subset_size=100, pfa_iterations=5))
    wall = time.perf_counter() - start
    steps = {k: v for k, v in res.timings.items() if k != "total"}
    assert "other" in steps and all(v >= 0 for v in steps.values())
    assert sum(steps.values()) == pytest.approx(res.timings["total"], rel=1e-9, abs=1e-9)
    assert res.timings["total"] <= wall and res.timings["total"] >= 0.9 * wall


def test_automatic_material_count(data):
    cfg = mt.MaterialFitConfig(materials=None, subset_size=2000, refit_size=3000, pfa_iterations=0)
    res = mt.fit_materials(data.offsets, data.u, data.v, data.r, data.texel, cfg)
    assert 3 <= len(res.cluster_params) <= 12
    for m in range(3):
        dom = [k for k in range(len(res.cluster_params))
               if np.bincount(data.material[res.cluster == k], minlength=3).argmax() == m]
        assert np.isin(res.cluster[data.material == m], dom).mean() >= 0.95
    assert res.rms_pfa == res.rms_projected  # PFA disabled


def test_single_material_with_clipped_highlights_converges():
    # a DiLiGenT-like case: one glossy material, many samples per lumitexel, clipped highlights
    d = sy.make_lumitexels(sy.MATERIAL_LIBRARY["red plastic"][None], width=12, height=12,
                           samples=80, seed=8)
    r = np.minimum(d.r, np.float32(0.3))
    assert (r < d.r).mean() > 0.01  # highlights really are clipped
    cfg = mt.MaterialFitConfig(subset_size=100, pfa_iterations=10, pfa_subset=100)
    res = mt.fit_materials(d.offsets, d.u, d.v, r, d.texel, cfg)
    assert np.isfinite(res.rms_projected) and res.rms_projected < res.rms_single
    assert np.all(np.isfinite(res.basis_params)) and np.all(res.weights >= 0)


def test_censored_highlights_raise_the_fitted_lobe_and_leave_the_rms_uncensored():
    d = sy.make_lumitexels(sy.MATERIAL_LIBRARY["red plastic"][None], width=12, height=12,
                           samples=80, seed=8)
    censored = (d.r >= 0.3).any(axis=1)
    r = np.minimum(d.r, np.float32(0.3))
    cfg = mt.MaterialFitConfig(materials=1, subset_size=100, pfa_iterations=10, pfa_subset=100)
    naive = mt.fit_materials(d.offsets, d.u, d.v, r, d.texel, cfg)
    same = mt.fit_materials(d.offsets, d.u, d.v, r, d.texel, cfg, censored=np.zeros(len(r), bool))
    assert same.rms_pfa == naive.rms_pfa and np.array_equal(same.weights, naive.weights)
    cens = mt.fit_materials(d.offsets, d.u, d.v, r, d.texel, cfg, censored=censored)
    assert np.all(np.isfinite(cens.basis_params)) and np.all(cens.weights >= 0)
    from pipeline.brdf import lafortune as lf
    peak = lambda res: lf.radiance(res.cluster_params[0].astype(np.float64), d.u[censored], d.v[censored]).mean()
    assert peak(cens) > peak(naive) and peak(cens) >= 0.3
    assert np.isfinite(cens.rms_projected) and cens.rms_projected < cens.rms_single


def _twins_with_shots(seed=0, materials=None):
    """Same-coloured twins (red enamel and red matte, tests/brdf/test_labels.py) in patches, with
    a shot id per sample (8 shots) so that the labels can be judged on held-out shots."""
    from test_labels import ENAMEL, MATTE

    brdfs = np.stack([ENAMEL, MATTE]) if materials is None else materials
    d = sy.make_lumitexels(brdfs, width=60, height=60, samples=6, noise=0.01, variation=0.1,
                           patches_per_material=2, highlight_fraction=0.05, seed=seed)
    position = np.concatenate([d.texel * 0.01, np.zeros((len(d.texel), 1))], axis=1)
    shot = np.random.default_rng(seed).integers(0, 8, size=len(d.u))
    return d, position, shot


def _material_purity(cluster, material):
    from test_labels import _purity

    return _purity(cluster, material)


def test_coherent_labels_separate_twins_and_are_kept_by_the_held_out_shots():
    d, position, shot = _twins_with_shots(seed=5)
    base = dict(materials=None, subset_size=2000, refit_size=3000, projection="texture", pfa_iterations=0)
    plain = mt.fit_materials(d.offsets, d.u, d.v, d.r, d.texel, mt.MaterialFitConfig(**base, coherent_labels=False),
                             position=position, sample_shot=shot)
    coherent = mt.fit_materials(d.offsets, d.u, d.v, d.r, d.texel, mt.MaterialFitConfig(**base),
                                position=position, sample_shot=shot)
    assert plain.labels_kept is None
    assert coherent.labels_kept is True and coherent.labels_heldout_gain > 0.02
    assert _material_purity(coherent.cluster, d.material).min() >= 0.95
    assert _material_purity(coherent.cluster, d.material).min() > _material_purity(plain.cluster, d.material).min()


def test_coherent_labels_add_no_twin_to_a_single_material():
    from test_labels import ENAMEL

    d, position, shot = _twins_with_shots(seed=6, materials=ENAMEL[None])
    cfg = mt.MaterialFitConfig(materials=None, subset_size=2000, refit_size=3000, projection="texture",
                               pfa_iterations=0)
    res = mt.fit_materials(d.offsets, d.u, d.v, d.r, d.texel, cfg, position=position, sample_shot=shot)
    # the clustering splits the material along its albedo / exponent variation (4 clusters);
    # the labels may regroup those, but no lumitexel may end in a lobe-free twin
    from pipeline.brdf import plausibility as pl

    _, peak = pl.lobe_peaks(res.cluster_params)
    assert np.all(peak[np.unique(res.cluster)] > 1.0)


def _one_material_with_shots(variation, seed):
    from test_labels import ENAMEL

    d = sy.make_lumitexels(ENAMEL[None], width=50, height=50, samples=8, noise=0.03, variation=variation,
                           patches_per_material=1, highlight_fraction=0.2, seed=seed)
    shot = np.random.default_rng(seed).integers(0, 8, size=len(d.u))
    return d, shot


@pytest.mark.parametrize("variation, kept", [(0.4, True), (0.0, False)])
def test_texture_projection_is_kept_only_where_it_predicts_held_out_shots(variation, kept):
    """Albedo and exponent that vary over the surface: the blend of bases predicts held-out
    shots better than the cluster BRDF, so it stays. One uniform material: a per-texel blend
    can only fit the noise of the kept shots, so every texel takes the cluster BRDF."""
    d, shot = _one_material_with_shots(variation, seed=11)
    cfg = mt.MaterialFitConfig(materials=1, lobes=1, projection="texture", subset_size=1500, refit_size=2500,
                               pfa_iterations=5, pfa_subset=300, coherent_labels=False)
    res = mt.fit_materials(d.offsets, d.u, d.v, d.r, d.texel, cfg, sample_shot=shot)
    assert res.projected == [kept]
    one_hot = np.zeros(res.weights.shape[1], np.float32)
    one_hot[0] = 1.0
    assert bool(np.all(res.weights == one_hot)) == (not kept)
    unchecked = mt.fit_materials(d.offsets, d.u, d.v, d.r, d.texel, mt.MaterialFitConfig(
        **{**cfg.__dict__, "validate_projection": False}), sample_shot=shot)
    assert unchecked.projected == [True]


@pytest.mark.parametrize("rerun_kind, kept_state", [("merged", True), ("same", False)])
def test_automatic_material_count_keeps_the_rerun_unless_the_held_out_state_fits_better(
        monkeypatch, rerun_kind, kept_state):
    """The clustering of all shots, stopped at the size the held-out shots chose, is the result
    unless the held-out choice's own state, refitted like it, fits all samples better: a rerun
    that merged the twins into one BRDF loses to it; one as good (the same clusters) stays."""
    from pipeline.brdf import clustering as cl

    d, position, shot = _twins_with_shots(seed=7)
    runs = []
    original = cl.cluster_lumitexels

    def counted(*args, **kwargs):
        result = original(*args, **kwargs)
        if runs:  # the rerun on all shots
            params = runs[0].params.copy()
            if rerun_kind == "merged":
                params[:] = result.single
            result = cl.Clustering(params=params, assign=runs[0].assign, sel=result.sel, single=result.single,
                                   history=result.history)
        runs.append(result)
        return result

    monkeypatch.setattr(cl, "cluster_lumitexels", counted)
    cfg = mt.MaterialFitConfig(materials=None, subset_size=1500, refit_size=2500, projection="texture",
                               pfa_iterations=0, coherent_labels=False)
    res = mt.fit_materials(d.offsets, d.u, d.v, d.r, d.texel, cfg, position=position, sample_shot=shot)
    assert len(runs) == 2 and res.held_out_clusters == len(runs[0].params) >= 2
    assert res.clusters_from_kept_shots is kept_state


def test_surface_validation_of_a_large_object_runs_on_a_thinned_copy(monkeypatch):
    """Above ``THINNED_LUMITEXELS`` the surface projection's validation and safeguard see a
    random thinned copy (its cost stops growing with the object), then the whole object is
    projected once with the ridges it chose; the fit must stay as good as the full validation's."""
    from pipeline.brdf import surface_projection as sp

    d = sy.make_lumitexels(3, width=60, height=60, samples=6, noise=0.01, variation=0.1, seed=4)
    position = np.concatenate([d.texel * 0.01, np.zeros((len(d.texel), 1))], axis=1)
    shot = np.random.default_rng(4).integers(0, 8, size=len(d.u))
    cfg = mt.MaterialFitConfig(materials=3, subset_size=2000, refit_size=3000, projection="surface",
                               coherent_labels=False)
    full = mt.fit_materials(d.offsets, d.u, d.v, d.r, d.texel, cfg, position=position, sample_shot=shot)
    n_lum = len(d.offsets) - 1
    monkeypatch.setattr(sp, "THINNED_LUMITEXELS", n_lum // 3)
    thinned = mt.fit_materials(d.offsets, d.u, d.v, d.r, d.texel, cfg, position=position, sample_shot=shot)
    assert full.surface_validated_on == n_lum and thinned.surface_validated_on == n_lum // 3
    assert full.projection == thinned.projection == "surface"
    assert set(thinned.pooling_ridge) <= set(cfg.surface_coarse_ridge)
    assert thinned.rms_projected <= 1.1 * full.rms_projected
    np.testing.assert_array_equal(thinned.cluster, full.cluster)  # only the projection saw the thinning


def test_labels_of_a_large_object_are_first_tried_on_a_thinned_copy(monkeypatch):
    # twins: the thinned copy's labels pay, so the whole object's are found and kept; one
    # material: the thinned copy's do not, and the whole object's are never computed
    from pipeline.brdf import labels as lb

    sizes = []
    real = lb.coherent_labels
    monkeypatch.setattr(lb, "coherent_labels", lambda params, offsets, *a, **k: sizes.append(len(offsets) - 1)
                        or real(params, offsets, *a, **k))
    monkeypatch.setattr(mt, "LABELS_SCREENED_ABOVE", 3000)
    monkeypatch.setattr(mt, "LABELS_SCREEN_SIZE", 1500)
    base = dict(materials=None, subset_size=2000, refit_size=3000, projection="texture", pfa_iterations=0)
    d, position, shot = _twins_with_shots(seed=5)
    twins = mt.fit_materials(d.offsets, d.u, d.v, d.r, d.texel, mt.MaterialFitConfig(**base), position=position,
                             sample_shot=shot)
    assert sizes == [1500, 3600] and twins.labels_screened_on == 1500 and twins.labels_kept is True
    assert _material_purity(twins.cluster, d.material).min() >= 0.95
    from test_labels import ENAMEL

    sizes.clear()
    d, position, shot = _twins_with_shots(seed=6, materials=ENAMEL[None])
    one = mt.fit_materials(d.offsets, d.u, d.v, d.r, d.texel, mt.MaterialFitConfig(**{**base, "materials": 1}),
                           position=position, sample_shot=shot)
    assert one.labels_kept is False and sizes == [1500] and one.labels_screened_on == 1500


# --------------------------------------------------------------------------- labels made of highlights
#: a sharper, stronger lobe of the same colour: what a label of the enamel's brightest highlight
#: texels looks like
SHARP = np.array([[0.14, -1.02, 1.02, 150.0], [0.03, -1.02, 1.02, 150.0], [0.02, -1.02, 1.02, 150.0]])


def _kept_and_held(materials, seed=0):
    """Synthetic lumitexels whose samples alternate between a kept and a held-out half."""
    from pipeline.brdf import fitting as ft

    data = sy.make_lumitexels(materials, width=40, height=40, samples=(10, 14), noise=0.01, variation=0.05,
                              highlight_fraction=0.3, patches_per_material=2, seed=seed)
    parity = np.arange(len(data.u)) % 2
    kept, held = ft.split_by_shot(data.offsets, data.u, data.v, data.r, parity, 2, fold=1)
    return data, kept, held


def _probed_by(params, kept):
    from pipeline.brdf import labels as lb

    return lb.lobe_probed(params[None], kept[0], kept[1], kept[2])[:, 0]


def test_a_label_of_one_materials_highlight_texels_is_dropped():
    """The enamel's highlight texels put in a label of their own, with a lobe they do not have:
    it predicts their held-out samples worse than the enamel does, so they go back to it."""
    data, kept, held = _kept_and_held(np.stack([ENAMEL]))
    labels = _probed_by(SHARP, kept).astype(np.int32)  # the texels that saw the sharp lobe
    assert 0.1 < labels.mean() < 0.9
    params, out = mt._without_highlight_labels(np.stack([ENAMEL, SHARP]), labels, kept, held, mt.MaterialFitConfig())
    assert len(params) == 1 and np.allclose(params[0], ENAMEL) and np.all(out == 0)


def test_a_label_of_a_real_material_stays_even_where_its_texels_saw_highlights():
    """The same labels where those texels really are of the sharper material (each texel's data
    from its true material): the label predicts their held-out samples better and stays, and so
    does a lobe-free label whatever it predicts."""
    data, kept, held = _kept_and_held(np.stack([ENAMEL, SHARP]))
    labels = data.material.astype(np.int32)
    assert _probed_by(SHARP, kept)[labels == 1].mean() > 0.5  # the rule's premise holds here
    params, out = mt._without_highlight_labels(np.stack([ENAMEL, SHARP]), labels, kept, held, mt.MaterialFitConfig())
    assert len(params) == 2 and np.array_equal(out, labels)
    lobe_free = SHARP.copy()
    lobe_free[:, 1:] = [0.0, 0.0, 1.0]
    params, out = mt._without_highlight_labels(np.stack([ENAMEL, lobe_free]), labels, kept, held,
                                               mt.MaterialFitConfig())
    assert len(params) == 2 and np.array_equal(out, labels)


@pytest.mark.parametrize("sheen, grows", [((-0.3, 0.3, 3.0), True), ((0.0, 0.0, 1.0), False)])
def test_a_lobe_free_label_grows_the_broad_sheen_its_samples_show_and_a_lambertian_one_stays_lobe_free(sheen, grows):
    from pipeline.brdf import lafortune as lf
    from pipeline.brdf import plausibility as pl

    # a red matte paint: its broad sheen peaks at a sixth of its diffuse term (0.027 against 0.16)
    truth = np.array([[0.16, *sheen], [0.022, *sheen], [0.016, *sheen]])
    d = sy.make_lumitexels(truth[None], width=40, height=40, samples=8, variation=0.0, seed=2)
    labels = np.zeros(len(d.offsets) - 1, np.int32)
    start = lf.without_lobes(truth)[None]  # the cut's lobe-free label
    grown = mt._grown_lobes(start, labels, (d.offsets, d.u, d.v, d.r), 1, mt.MaterialFitConfig(refit_size=3000))
    assert bool(pl.lobe_peaks(grown)[1][0] == 0) is not grows
    if grows:  # the sheen's peak is recovered to within a quarter
        peak = lambda p: np.exp(p[0, 3] * np.log(max(abs(p[0, 1]), p[0, 2])))
        assert abs(peak(grown[0]) / peak(truth) - 1.0) < 0.25


def test_nearest_measured_takes_the_nearest_and_the_lower_of_two_equally_near():
    position = np.array([[0.0, 0, 0], [1.0, 0, 0], [-1.0, 0, 0], [0.2, 0, 0], [5.0, 0, 0], [3.0, 0, 0]])
    counts = np.array([0, 4, 3, 0, 2, 0])  # 0 sits between 1 and 2; 3 nearest 1; 5 between 1 and 4
    empty, source = mt.nearest_measured(position, counts)
    np.testing.assert_array_equal(empty, [0, 3, 5])
    np.testing.assert_array_equal(source, [1, 1, 1])
    flipped = position.copy()
    flipped[[1, 2]] = flipped[[2, 1]]  # the same tie with the indices swapped: still the lower
    np.testing.assert_array_equal(mt.nearest_measured(flipped, counts)[1], [1, 2, 2])
