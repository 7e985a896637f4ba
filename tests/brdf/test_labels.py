"""Coherent material labels: neighbours that saw a highlight decide for those that did not."""
from __future__ import annotations

import numpy as np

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

