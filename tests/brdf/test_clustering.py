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
