"""Coherent material labels: neighbours that saw a highlight decide for those that did not."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.brdf import labels as lb
from pipeline.brdf import synthetic as sy

#: Twins of one colour: red enamel (a white mirror lobe) and red matte (diffuse, a negligible lobe).
ENAMEL = np.array([[0.14, -1.0, 1.0, 60.0], [0.03, -1.0, 1.0, 60.0], [0.02, -1.0, 1.0, 60.0]])
MATTE = np.array([[0.14, -0.01, 0.01, 1.0], [0.03, -0.01, 0.01, 1.0], [0.02, -0.01, 0.01, 1.0]])


def _twins(seed=0):
    # 4 % of the samples look near the mirror direction: with 5 samples, ~80 % of the enamel
    # lumitexels never see their highlight and match the matte twin as well as their own.
    data = sy.make_lumitexels(np.stack([ENAMEL, MATTE]), width=60, height=60, samples=5, noise=0.01,
                              variation=0.1, patches_per_material=2, highlight_fraction=0.04, seed=seed)
    position = np.concatenate([data.texel * 0.01, np.zeros((len(data.texel), 1))], axis=1)
    return data, position


def _purity(labels, material):
    counts = np.zeros((labels.max() + 1, material.max() + 1), int)
    np.add.at(counts, (labels, material), 1)
    dominant = counts.argmax(axis=1)
    return np.array([(dominant[labels[material == m]] == m).mean() for m in range(material.max() + 1)])


def test_surface_graph_is_symmetric_free_and_local():
    position = np.random.default_rng(0).uniform(size=(500, 3))
    edges, weights = lb.surface_graph(position, neighbours=6)
    assert edges.dtype == np.int32 and np.all(edges[:, 0] < edges[:, 1])
    assert len(np.unique(edges, axis=0)) == len(edges)
    assert len(edges) >= 500 * 6 // 2 and np.all((weights > 0) & (weights <= 1))


def test_graph_cut_labels_same_coloured_twins_by_their_neighbours():
    data, position = _twins()
    candidates = np.stack([ENAMEL, MATTE])
    unary = lb.data_terms(candidates, data.offsets, data.u, data.v, data.r)
    alone = np.argmin(unary, axis=1)
    edges, weights = lb.surface_graph(position)
    coherent = lb.graph_cut(unary, edges, weights, lb.potts_weight(unary, 1.0))
    purity_alone = _purity(alone, data.material)
    purity_coherent = _purity(coherent, data.material)
    assert purity_alone.min() < 0.9  # each texel on its own cannot tell the twins apart
    assert purity_coherent.min() >= 0.93, purity_coherent


def test_coherent_labels_refit_recovers_both_twins_from_a_merged_start():
    """Start from the twins merged into one diffuse-ish BRDF plus a lobe-only BRDF (what the
    clustering gives on such data): the labels and refits must end with an enamel and a matte."""
    data, position = _twins(seed=1)
    merged = MATTE.copy()
    lobe_only = ENAMEL.copy()
    lobe_only[:, 0] = 0.0
    params, labels, history = lb.coherent_labels(np.stack([merged, lobe_only]), data.offsets, data.u, data.v,
                                                 data.r, position, rounds=4)
    assert history and len(params) == 2
    assert _purity(labels, data.material).min() >= 0.9
    enamel = int(np.argmax(params[:, 0, 3]))
    assert params[enamel, 0, 0] > 0.1  # the glossy label regained its diffuse



def test_lobe_probed_marks_only_lumitexels_with_a_sample_in_the_lobe():
    data, _ = _twins(seed=2)
    probed = lb.lobe_probed(np.stack([ENAMEL, MATTE]), data.offsets, data.u, data.v)
    # by hand: a sample probes the enamel lobe where the lobe is at least its diffuse value
    lobe = (np.clip(-data.u[:, 0] * data.v[:, 0] - data.u[:, 1] * data.v[:, 1] + data.u[:, 2] * data.v[:, 2],
                    0, None) ** 60.0) * 3
    hit = lobe >= ENAMEL[:, 0].sum()
    expected = np.array([hit[a:b].any() for a, b in zip(data.offsets[:-1], data.offsets[1:])])
    assert np.array_equal(probed[:, 0], expected)
    assert 0.05 < expected.mean() < 0.6  # some but not all lumitexels saw the highlight
    assert not probed[:, 1].any()  # the matte lobe (peak 0.01) never outweighs its diffuse


def test_neutralise_twins_equalises_only_where_the_lobe_was_not_probed():
    unary = np.array([[1.0, 2.0], [5.0, 3.0], [4.0, 9.0]])
    probed = np.array([[False, False], [False, False], [True, False]])
    out = lb.neutralise_twins(unary, probed, lb.twin_matrix(np.array([-1, 0])))
    assert np.array_equal(out, [[1.0, 1.0], [3.0, 3.0], [4.0, 9.0]])
    assert np.array_equal(unary, [[1.0, 2.0], [5.0, 3.0], [4.0, 9.0]])  # a copy


def test_pair_twins_pairs_a_lobe_free_label_with_every_glossy_label_of_its_colour():
    darker = ENAMEL.copy()
    darker[:, 0] *= 1.3  # within +-41 %: the same colour
    other = ENAMEL.copy()
    other[:, 0] = [0.02, 0.1, 0.1]  # teal
    twin = ENAMEL.copy()
    twin[:, 1:] = [0.0, 0.0, 1.0]
    pairs = lb.pair_twins(np.stack([ENAMEL, darker, other, twin]))
    assert pairs.shape == (4, 4) and np.array_equal(np.argwhere(pairs), [[3, 0], [3, 1]])
    assert np.array_equal(np.argwhere(lb.twin_matrix(np.array([-1, -1, -1, 1]))), [[3, 1]])


def test_neutralise_twins_equalises_a_group_where_no_lobe_of_it_was_probed():
    unary = np.array([[3.0, 1.0, 2.0], [3.0, 1.0, 2.0], [3.0, 1.0, 2.0]])  # glossy 0, 1; twin 2
    probed = np.array([[False, False, False], [False, True, False], [True, True, False]])
    pairs = np.zeros((3, 3), bool)
    pairs[2, [0, 1]] = True
    out = lb.neutralise_twins(unary, probed, pairs)
    assert np.array_equal(out, [[1.0, 1.0, 1.0],  # blind to both: all three equal
                                [2.0, 1.0, 2.0],  # probed glossy 1: only glossy 0 and the twin
                                [3.0, 1.0, 2.0]])  # probed both: unchanged


def test_coherent_labels_keep_a_glossy_region_without_highlights_glossy():
    """A glossy patch whose texels rarely see the highlight, offered with its lobe-free twin:
    the texels that did see it decide for the rest (without the twin link, the twin's slightly
    better refitted diffuse takes texels that carry no evidence)."""
    data, position = _twins(seed=3)
    twin = ENAMEL.copy()
    twin[:, 1:] = [0.0, 0.0, 1.0]
    params, labels, _ = lb.coherent_labels(np.stack([ENAMEL, twin]), data.offsets, data.u, data.v, data.r,
                                           position, rounds=3, twin_of=np.array([-1, 0]))
    assert _purity(labels, data.material).min() >= 0.95  # 0.83 without twin_of


def test_coarse_graph_keeps_the_potts_energy_of_labels_constant_per_cell():
    rng = np.random.default_rng(7)
    position = np.concatenate([rng.uniform(size=(3000, 2)), np.zeros((3000, 1))], axis=1)
    edges, weights = lb.surface_graph(position)
    cell, cell_edges, cell_weights = lb.coarse_graph(position, edges, weights)
    n_cells = cell.max() + 1
    assert 3000 / 15 < n_cells < 3000 / 3  # ~cell_edges^2 lumitexels per cell
    cell_label = rng.integers(0, 3, size=n_cells)
    fine = cell_label[cell]
    fine_cut = weights[fine[edges[:, 0]] != fine[edges[:, 1]]].sum()
    coarse_cut = cell_weights[cell_label[cell_edges[:, 0]] != cell_label[cell_edges[:, 1]]].sum()
    assert coarse_cut == pytest.approx(fine_cut)


def test_coarse_graph_caps_its_cells_and_band_cut_equals_the_full_cut():
    """Twins on 3600 lumitexels, cut coarsely with at most ~100 cells (~36 lumitexels each): the
    band cut, solved near the coarse boundaries only, reaches the full fine cut's energy."""
    data, position = _twins(seed=2)
    edges, weights = lb.surface_graph(position)
    unary = lb.data_terms(np.stack([ENAMEL, MATTE]), data.offsets, data.u, data.v, data.r)
    potts = lb.potts_weight(unary, 1.0)
    cell, cell_pairs, cell_weights = lb.coarse_graph(position, edges, weights, max_cells=100)
    n_cells = cell.max() + 1
    assert 60 < n_cells < 160
    capped = np.minimum(unary - unary.min(axis=1, keepdims=True), lb.DECISIVE * potts)
    summed = np.zeros((n_cells, 2))
    np.add.at(summed, cell, capped)
    coarse = lb.graph_cut(summed, cell_pairs, cell_weights, potts, decisive=np.inf)[cell]
    band, fraction = lb.band_cut(unary, edges, weights, potts, coarse, cell, cell_pairs)
    full = lb.graph_cut(unary, edges, weights, potts)

    def energy(labels):
        return unary[np.arange(len(labels)), labels].sum() + potts * weights[labels[edges[:, 0]] != labels[edges[:, 1]]].sum()

    assert 0.05 < fraction < 0.9  # the band is a part of the surface
    assert energy(band) < energy(coarse)
    assert energy(band) == pytest.approx(energy(full), rel=1e-3)
    assert np.mean(band == full) > 0.99


def test_coherent_labels_of_a_large_object_cut_a_band_as_well_as_the_whole_graph(monkeypatch):
    """The path of objects above BAND_ABOVE lumitexels (coarse cells capped, the last cut on a
    band with its data terms only there, lambda from a sample), forced on 3600 lumitexels: the
    twins come out as pure as with the whole graph's cut."""
    data, position = _twins(seed=1)
    merged, lobe_only = MATTE.copy(), ENAMEL.copy()
    lobe_only[:, 0] = 0.0
    start = np.stack([merged, lobe_only])
    _, whole, _ = lb.coherent_labels(start, data.offsets, data.u, data.v, data.r, position, rounds=4)
    monkeypatch.setattr(lb, "BAND_ABOVE", 100)
    monkeypatch.setattr(lb, "MAX_CELLS", 150)
    monkeypatch.setattr(lb, "POTTS_SAMPLE", 1000)
    _, banded, history = lb.coherent_labels(start, data.offsets, data.u, data.v, data.r, position, rounds=4)
    assert history[-1]["fine"] and 0.0 < history[-1]["band"] < 1.0
    purity_whole, purity_band = _purity(whole, data.material), _purity(banded, data.material)
    assert purity_band.min() >= purity_whole.min() - 0.02, (purity_whole, purity_band)


def test_label_terms_equal_one_pass_per_lobe_width_and_censoring():
    """The fused kernel (one log shared by the widths, evidence in the same pass) against the
    passes it replaced: :func:`fitting.free_diffuse_errors` once per lobe width, the lobe-free
    candidate at its own width only, censored samples one-sided."""
    from pipeline.brdf import fitting as ft
    from pipeline.brdf import lafortune as lf

    data, _ = _twins(seed=4)
    censored = np.zeros(len(data.u), bool)
    censored[::37] = True
    r = ft.with_censored(data.r, censored)
    wide = ENAMEL.copy()
    wide[:, 3] = 9000.0  # x sqrt(2) leaves the exponent range: clipped to N_MAX
    candidates = np.stack([ENAMEL, wide, MATTE * [1, 0, 0, 1]])  # the last one lobe-free
    unary, probed = lb.label_terms(candidates, data.offsets, data.u, data.v, r)
    counts = np.diff(data.offsets)[:, None]
    expected = np.full(unary.shape, np.inf)
    for width in lb.LOBE_WIDTH_SCALES:
        rows = [0, 1] if width != 1.0 else [0, 1, 2]
        scaled = candidates[rows].copy()
        scaled[:, :, 3::3] = np.clip(scaled[:, :, 3::3] * width, lf.N_MIN, lf.N_MAX)
        mean = ft.free_diffuse_errors(scaled, data.offsets, data.u, data.v, r, *lb.DIFFUSE_RANGE)
        expected[:, rows] = np.minimum(expected[:, rows], mean.astype(np.float64) * counts)
    np.testing.assert_allclose(unary, expected, rtol=1e-6, atol=1e-12)
    assert np.array_equal(probed[:, 0], lb.lobe_probed(candidates[:1], data.offsets, data.u, data.v)[:, 0])
    assert not probed[:, 2].any()


def test_without_unseen_lobes_switches_off_only_lobes_that_peak_below_the_diffuse():
    weak = ENAMEL.copy()
    weak[:, 1:] = [-0.5, 0.5, 4.0]  # peak 3 x 0.5^4 = 0.1875 against the diffuse's 0.19
    params = np.stack([ENAMEL, weak, MATTE])  # MATTE's lobe: peak 3 x 0.01 against 0.19
    out = lb.without_unseen_lobes(params)
    assert np.array_equal(out[0], ENAMEL)
    assert np.array_equal(out[1:, :, 0], params[1:, :, 0])  # the diffuse kept
    assert np.all(lb.pl.lobe_peaks(out[1:])[1] == 0)
    # no sample of any lumitexel probes such a lobe: that is why it may go
    data, _ = _twins(seed=4)
    assert not lb.lobe_probed(params[1:], data.offsets, data.u, data.v).any()
    assert lb.lobe_probed(params[:1], data.offsets, data.u, data.v).any()
