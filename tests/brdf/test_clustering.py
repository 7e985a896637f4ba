import numpy as np
import pytest

from pipeline.brdf import clustering as cl
from pipeline.brdf import fitting as ft
from pipeline.brdf import synthetic as sy

SAME_COLOUR = np.stack([sy._mirror_lobe([0.1, 0.1, 0.1], 0.9, 8.0),
                        sy._mirror_lobe([0.1, 0.1, 0.1], 1.0, 60.0)])


@pytest.fixture(scope="module")
def same_colour_data():
    return sy.make_lumitexels(SAME_COLOUR, width=48, height=48, noise=0.01, seed=2)


def _purity(assign, truth, n_true):
    """Fraction of each true material's lumitexels in clusters dominated by that material."""
    out = []
    for m in range(n_true):
        dom = [k for k in np.unique(assign) if np.bincount(truth[assign == k], minlength=n_true).argmax() == m]
        out.append(np.isin(assign[truth == m], dom).mean())
    return np.array(out)


@pytest.mark.parametrize("materials", [2, None])
def test_same_colour_different_specularity_is_separated(same_colour_data, materials):
    d = same_colour_data
    sel = ft.select_lumitexels(d.offsets, d.u, d.v, 1500, seed=0)
    res = cl.cluster_lumitexels(d.offsets, d.u, d.v, d.r, sel, materials=materials)
    if materials is not None:
        assert res.params.shape[0] == 3  # 2|M| - 1
    assert 2 <= res.params.shape[0] <= 6
    assert np.all(_purity(res.assign, d.material[sel], 2) > 0.97)
    # the clusters' exponents are near one of the true ones
    n = res.params[:, 0, 3]
    assert np.all(np.minimum(abs(n - 8) / 8, abs(n - 60) / 60) < 0.25)
    rms = [r for _, r in res.history]
    assert all(b < a for a, b in zip(rms, rms[1:]))


def test_split_brdf_moves_along_the_disagreement(same_colour_data):
    d = same_colour_data
    sel = ft.select_lumitexels(d.offsets, d.u, d.v, 1000, seed=0)
    avg = ft.fit_brdf(d.offsets, d.u, d.v, d.r, sel).params
    p1, p2, _ = cl.split_brdf(avg, d.offsets, d.u, d.v, d.r, sel, tau=0.5)
    # the split opens the exponents towards the two true ones (8 and 60)
    n_lo, n_hi = sorted([p1[0, 3], p2[0, 3]])
    assert n_lo < avg[0, 3] < n_hi and n_lo < 20 and n_hi > 40
    e = ft.lumitexel_errors(np.stack([p1, p2]), d.offsets, d.u, d.v, d.r, sel)
    side = e[:, 1] < e[:, 0]
    truth = d.material[sel]
    # the split direction already separates the materials better than chance
    agree = max(np.mean(side == (truth == 1)), np.mean(side == (truth == 0)))
    assert agree > 0.8


def test_distribute_never_returns_an_empty_side():
    side = cl._distribute(np.zeros(10), np.zeros(10))
    assert 0 < side.sum() < 10


def test_split_by_shot_keeps_every_sample_once_in_order():
    offsets = np.array([0, 3, 3, 7])
    u = np.arange(21, dtype=np.float32).reshape(7, 3)
    shot = np.array([0, 1, 2, 3, 5, 4, 1])
    kept, held = ft.split_by_shot(offsets, u, u + 100, u + 200, shot, folds=2)  # even shots held out
    np.testing.assert_array_equal(kept[0], [0, 1, 1, 4])  # lumitexel 1 has no samples on either side
    np.testing.assert_array_equal(held[0], [0, 2, 2, 3])
    np.testing.assert_array_equal(kept[1][:, 0], u[[1, 3, 4, 6], 0])
    np.testing.assert_array_equal(held[1][:, 0], u[[0, 2, 5], 0])
    np.testing.assert_array_equal(held[3], held[1] + 200)
    assert ft.split_by_shot(offsets, u, u, u, np.zeros(7, int), folds=2) is None  # nothing held out


def test_held_out_choice_takes_the_fewest_clusters_near_the_best():
    class Scripted:  # held-out errors of the states 1, 2, 3, 4 clusters
        def __init__(self, errors):
            self.errors = iter(errors)

        def sse(self, params, assign):
            return next(self.errors)

    states = [(None, None)] * 4
    assert cl._held_out_choice(Scripted([68.0, 126.0, 79.0, 107.0]), states, 0.02) == 0  # the ball
    assert cl._held_out_choice(Scripted([1861.0, 10134.0, 10107.0, 133.0]), states, 0.02) == 3  # the blob
    assert cl._held_out_choice(Scripted([100.0, 49.9, 49.5, 49.0]), states, 0.02) == 1  # within 2 %


def test_held_out_shots_keep_real_materials_apart(same_colour_data):
    """Automatic |M| with held-out shots still separates two materials of one colour."""
    d = same_colour_data
    shot = np.arange(d.offsets[-1]) % 8  # synthetic shot ids, spread over every lumitexel
    kept, held = ft.split_by_shot(d.offsets, d.u, d.v, d.r, shot, folds=4)
    sel = ft.select_lumitexels(d.offsets, d.u, d.v, 1500, seed=0)
    res = cl.cluster_lumitexels(*kept, sel, materials=None, validation=held)
    assert res.params.shape[0] >= 2 and len(res.history) == res.params.shape[0]
    assert np.all(_purity(res.assign, d.material[sel], 2) > 0.97)
