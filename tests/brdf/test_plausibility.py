"""Energy conservation: directional albedo of Lafortune BRDFs, and the clamp of fitted assets."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.brdf import lafortune as lf
from pipeline.brdf import plausibility as pl


def brute_albedo(params, cos_incident, n=600):
    """Directional albedo by a midpoint rule over the hemisphere (independent of the closed
    form): dense enough for the lobes below (N <= 200 away from a sharp peak at the grid)."""
    theta = (np.arange(n) + 0.5) / n * np.pi / 2
    phi = (np.arange(2 * n) + 0.5) / (2 * n) * 2 * np.pi
    t, p = np.meshgrid(theta, phi, indexing="ij")
    v = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    solid_angle = (np.sin(t) * (np.pi / 2 / n) * (np.pi / n)).ravel()
    u = np.array([np.sqrt(1 - cos_incident ** 2), 0.0, cos_incident])
    f = lf.evaluate(params, np.repeat(u[None], len(v), 0), v)
    return (f * v[:, 2:3] * solid_angle[:, None]).sum(0)


BRDFS = {
    "red plastic": [[0.145, -0.995, 0.995, 41.0]] * 3,
    "broad off-specular": [[0.05, -0.6, 0.9, 3.0]] * 3,
    "retro-reflective": [[0.02, 0.8, 0.8, 8.0]] * 3,
    "two lobes": [[0.03, -1.0, 1.0, 80.0, -0.7, 0.8, 4.0]] * 3,
}


@pytest.mark.parametrize("name", list(BRDFS))
@pytest.mark.parametrize("cos_incident", [1.0, 0.6, 0.2, 0.05])
def test_directional_albedo_matches_hemisphere_quadrature(name, cos_incident):
    params = np.array(BRDFS[name], dtype=np.float64)
    closed = lf.directional_albedo(params, np.array([cos_incident]))[:, 0]
    assert closed == pytest.approx(brute_albedo(params, cos_incident), rel=2e-3, abs=1e-5)


def test_sharp_lobe_albedo_is_its_energy():
    """A very sharp mirror lobe at normal incidence: the integral tends to c^N 2 pi / (N + 1)."""
    params = np.array([[0.0, -1.0, 1.0, 5000.0]] * 3)
    albedo = lf.directional_albedo(params, np.array([1.0]))[0, 0]
    assert albedo == pytest.approx(2 * np.pi / 5001, rel=1e-3)


def test_scale_brdfs_scales_values_exactly():
    rng = np.random.default_rng(1)
    params = np.array(BRDFS["two lobes"], dtype=np.float64)
    u = rng.normal(size=(50, 3)); u[:, 2] = np.abs(u[:, 2]); u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = rng.normal(size=(50, 3)); v[:, 2] = np.abs(v[:, 2]); v /= np.linalg.norm(v, axis=1, keepdims=True)
    scaled = pl.scale_brdfs(params, 0.37)
    np.testing.assert_allclose(lf.evaluate(scaled, u, v), 0.37 * lf.evaluate(params, u, v), rtol=1e-9)


def test_conserve_energy_bounds_bases_and_blends_and_keeps_plausible_texels():
    # cluster 0: a basis BRDF reflecting 1.9x what it receives; cluster 1: two plausible bases
    # that a texel stacks (weights 1 + 1) and a texel that uses one of them (untouched)
    too_bright = [[0.5, -1.0, 1.0, 20.0]] * 3
    glossy = [[0.1, -0.99, 0.99, 30.0]] * 3
    matte = [[0.15, -0.5, 0.5, 2.0]] * 3
    basis = np.array([[too_bright, glossy], [glossy, matte]], dtype=np.float64)
    count = np.array([2, 2])
    weights = np.array([[1.0, 0.0], [1.0, 1.0], [0.5, 0.3]], np.float32)
    cluster = np.array([0, 1, 1])
    assert pl.max_albedo(basis[0, 0]) > 1.5 and pl.max_albedo(basis[1, 1]) < 1.0
    new_basis, new_weights, figures = pl.conserve_energy(basis, count, weights, cluster)
    assert pl.max_albedo(new_basis).max() <= 1.0 + 1e-9
    for texel in range(3):
        albedo = np.stack([sum(new_weights[texel, b] * brute_albedo(new_basis[cluster[texel], b], c) for b in range(2))
                           for c in (1.0, 0.5, 0.1)])
        assert albedo.max() <= 1.0 + 2e-3, (texel, albedo.max())
    # the plausible texel is exactly as it was; the stacked one only scaled
    np.testing.assert_array_equal(new_weights[2], weights[2])
    assert new_weights[1, 0] == pytest.approx(new_weights[1, 1])
    assert figures["scaled_basis"] == 1 and figures["scaled_texels"] == pytest.approx(2 / 3)


def test_fitted_materials_conserve_energy_at_random_texels():
    """The property the asset promises with ``conserve_energy``: random texels' BRDFs (their
    blend of their cluster's bases) reflect at most what they receive, by an independent
    hemisphere quadrature; and the bound is not vacuous here (the data are brighter than 1)."""
    from pipeline.brdf import synthetic as sy
    from pipeline.brdf.materials import MaterialFitConfig, fit_materials

    bright = np.array([[[0.3, -1.02, 1.02, 90.0]] * 3, [[0.05, 0.0, 0.0, 1.0]] * 3])  # albedo ~1.5, ~0.16
    data = sy.make_lumitexels(bright, width=24, height=24, samples=(6, 10), seed=3)
    fit = fit_materials(data.offsets, data.u, data.v, data.r, data.texel,
                        MaterialFitConfig(materials=2, conserve_energy=True, projection="texture"))
    rng = np.random.default_rng(0)
    texels = rng.choice(len(fit.cluster), 12, replace=False)
    bases = fit.basis_params[fit.cluster[texels]].astype(np.float64)  # (12, B, 3, P)
    for texel, weights, basis in zip(texels, fit.weights[texels], bases):  # albedo is linear in them
        albedo = [sum(w * brute_albedo(b, c) for w, b in zip(weights, basis)) for c in (1.0, 0.7, 0.3, 0.1)]
        assert np.max(albedo) <= 1.0 + 3e-3, (texel, np.max(albedo))
    assert fit.energy_scaled_texels > 0.2  # the glossy half was brighter than physics allows


def _dense_max(params, n=200_000, seed=0):
    """Largest f_r (summed over RGB) over random direction pairs with v at the mirror of u
    plus some near it: an independent check of :func:`plausibility.lobe_peaks`."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u[:, 2] = np.abs(u[:, 2])
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = u * [-1.0, -1.0, 1.0] + rng.normal(scale=0.01, size=(n, 3)) * (np.arange(n) % 2)[:, None]
    v[:, 2] = np.abs(v[:, 2])
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return float(lf.evaluate(np.asarray(params, np.float64), u, v).sum(axis=1).max())


def test_lobe_peaks_bound_the_brdf_and_reach_it_at_the_mirror():
    params = np.array([[0.15, -1.013, 1.013, 311.0], [0.025, -1.013, 1.013, 311.0], [0.019, -1.013, 1.013, 311.0]])
    diffuse, peak = pl.lobe_peaks(params)
    assert diffuse == pytest.approx(0.194)
    assert peak == pytest.approx(3 * 1.013 ** 311, rel=1e-9)  # ~165: the gourd's enamel cluster
    assert _dense_max(params) == pytest.approx(diffuse + peak, rel=1e-3)
    lobe_free = params.copy()
    lobe_free[:, 1:] = [0.0, 0.0, 0.0]  # how the surface projection stores a diffuse basis (N 0)
    assert pl.lobe_peaks(lobe_free)[1] == 0.0


def test_cap_peaks_holds_texels_to_the_cap_and_keeps_their_diffuse():
    diffuse_r = np.array([[0.2, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]], float)
    lobe = np.array([[0.0, -1.02, 1.02, 200.0]] * 3)  # peak 3 x 52.5
    basis = np.stack([diffuse_r, lobe])[None]  # one cluster, B = 2
    weights = np.array([[1.0, 1.0], [1.0, 0.01], [2.0, 0.5]], np.float32)
    cap = np.array([40.0])
    out, scaled = pl.cap_peaks(basis, np.array([2]), weights, np.zeros(3, int), cap)
    assert scaled == pytest.approx(2 / 3)
    assert np.allclose(out[:, 0], weights[:, 0])  # diffuse weights kept
    assert np.allclose(out[1], weights[1])  # under the cap: unchanged
    for w in out[[0, 2]]:  # the blend's largest value: its diffuse plus its lobe at the mirror
        assert w[0] * 0.2 + w[1] * 3 * 1.02 ** 200 == pytest.approx(40.0, rel=1e-5)


def test_observed_peaks_and_capped_cluster_brdfs():
    offsets = np.array([0, 2, 3])
    u = np.array([[0, 0, 1.0], [0, 0.6, 0.8], [0, 0, 0.5]])
    r = np.array([[0.1, 0.1, 0.1], [0.8, 0.0, 0.0], [1.0, 1.0, 1.0]])
    assert np.allclose(pl.observed_peaks(offsets, u, r, np.array([0, 1])), [2.0, 12.0])  # twice the brightest
    censored = np.concatenate([r, [[0.0], [1.0], [0.0]]], axis=1)
    assert np.allclose(pl.observed_peaks(offsets, u, censored, np.array([0, 1])), [np.inf, 12.0])
    assert np.allclose(pl.observed_peaks(offsets, u, r, np.array([0, 2])), [2.0, np.inf, 12.0])  # 1 is empty
    params = np.array([[[0.15, -1.013, 1.013, 311.0]] * 3])
    capped = pl.cap_brdf_peaks(params, np.array([34.0]))
    diffuse, peak = pl.lobe_peaks(capped)
    assert diffuse[0] == pytest.approx(0.45) and diffuse[0] + peak[0] == pytest.approx(34.0)
    assert np.allclose(capped[..., 3], 311.0)  # the width is kept: only the height goes down


def _hemisphere(count, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(count, 3))
    d[:, 2] = np.abs(d[:, 2])
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_shared_lobe_shapes_keep_brdfs_whose_channels_share_a_shape_or_whose_samples_saw_another():
    u, v = _hemisphere(4000, 1), _hemisphere(4000, 2)
    colour = np.array([1.0, 0.6, 0.25])
    lobe = np.column_stack([-1.01 * colour ** (1 / 60), 1.01 * colour ** (1 / 60), np.full(3, 60.0)])
    params = np.column_stack([[0.1, 0.05, 0.02], lobe, np.tile([-0.7, 0.8, 4.0], (3, 1))])  # two lobes
    r = lf.radiance(params, u, v)
    assert np.allclose(pl.share_lobe_shapes(params, u, v, r), params, rtol=1e-12, atol=1e-12)
    other = params.copy()
    other[2, 1:4] = [-0.9, 0.9, 3.0]  # blue's first lobe broad, and its samples show it
    assert np.array_equal(pl.share_lobe_shapes(other, u, v, lf.radiance(other, u, v)), other)


def test_shared_lobe_shapes_take_a_spike_no_sample_saw_out_of_a_channel():
    # the samples: one lobe shape in every channel, blue a quarter of red
    truth = np.array([[0.02, -1.0, 1.0005, 300.0], [0.015, -1.0, 1.0005, 300.0], [0.01, -1.0, 1.0005, 300.0]])
    truth[1:, 1:3] *= np.array([[0.6], [0.25]]) ** (1 / 300)
    u, v = _hemisphere(20000, 3), _hemisphere(20000, 4)
    mirror_z = (u + v)[:, 2] / np.linalg.norm(u + v, axis=1)
    away = mirror_z < np.cos(np.radians(10.0))  # no sample near the normal's mirror geometry
    u, v = u[away], v[away]
    r = lf.radiance(truth, u, v)
    # the fit: blue took the spike measured on merl_gourd (N 10 000, Cz > 1), whose peak near
    # normal incidence dwarfs red's, while at the samples it is ~0
    params = truth.copy()
    params[2, 1:] = [-0.9823, 1.00085, 1e4]
    peak = lambda p: np.exp(p[:, 3] * np.log(lf.lobe_base(p)[:, 0]))
    assert peak(params)[2] > 50 * peak(params)[0]
    shared = pl.share_lobe_shapes(params, u, v, r)
    assert np.array_equal(shared[:2], params[:2])  # red and green kept
    assert shared[2, 3] == 300.0 and shared[2, 0] == params[2, 0]  # red's width, blue's diffuse
    assert peak(shared)[2] < 1e-3 * peak(shared)[0]  # nothing left of the spike
    error = lambda p: ((lf.radiance(p, u, v) - r)[:, 2] ** 2).sum()
    assert error(shared) <= error(params)  # and the samples agree
    # a spike a clipped sample needs (a highlight at the mirror that saturated the pixel) stays
    near = np.array([[np.sin(0.005), 0.0, np.cos(0.005)]])
    u2, v2 = np.concatenate([u, near]), np.concatenate([v, near * [-1.0, 1.0, 1.0]])
    at_spike = 0.9 * lf.radiance(params, near, near * [-1.0, 1.0, 1.0])
    clipped = np.column_stack([np.concatenate([r, at_spike]), np.arange(len(u2)) == len(u)])
    assert np.array_equal(pl.share_lobe_shapes(params, u2, v2, clipped), params)
