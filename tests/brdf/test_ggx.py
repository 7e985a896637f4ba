"""The metallic-roughness GGX fallback model and its fit to Lafortune BRDFs."""
import math

import numpy as np
import pytest

from pipeline.brdf import ggx, lafortune


def _hemisphere(n: int, seed: int = 0) -> np.ndarray:
    """Uniform directions on the upper hemisphere (pdf 1 / 2 pi)."""
    rng = np.random.default_rng(seed)
    z = rng.random(n)
    phi = 2 * np.pi * rng.random(n)
    r = np.sqrt(1 - z ** 2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def test_quadrature_integrates_the_projected_solid_angle():
    """Per light, the view weights sum to cos(theta_i) pi / strata (cosine-weighted views)."""
    u, v, w = ggx.quadrature()
    assert np.all(v[:, 2] > 0) and np.all(w > 0)
    for light in np.unique(u[:, 2]):
        mine = u[:, 2] == light
        assert w[mine].sum() == pytest.approx(np.pi * light / ggx.QUADRATURE[0], rel=2e-3)
    assert np.degrees(np.arccos(u[:, 2].min())) < ggx.MAX_INCIDENT


def test_ggx_distribution_is_normalised_and_the_brdf_reciprocal():
    h = _hemisphere(400_000)
    for roughness in (0.3, 0.6, 1.0):
        alpha2 = roughness ** 4
        d = alpha2 / (np.pi * (h[:, 2] ** 2 * (alpha2 - 1) + 1) ** 2)
        # int D(h) (n.h) dh = 1 (Monte Carlo, pdf 1 / 2 pi)
        assert np.mean(d * h[:, 2]) * 2 * np.pi == pytest.approx(1.0, rel=0.03)
    u, v = _hemisphere(1000, 1), _hemisphere(1000, 2)
    params = dict(base=np.full((1000, 3), 0.4), metallic=np.full(1000, 0.3), f0=np.full(1000, 0.04),
                  roughness=np.full(1000, 0.4))
    np.testing.assert_allclose(ggx.evaluate(u=u, v=v, **params), ggx.evaluate(u=v, v=u, **params), rtol=1e-12)


def test_ggx_metal_conserves_energy():
    """White furnace: a white metal reflects at most what it receives, and most of it."""
    v = _hemisphere(200_000, 3)
    for theta in (0.0, 45.0, 75.0):
        u = np.broadcast_to([math.sin(math.radians(theta)), 0.0, math.cos(math.radians(theta))], v.shape)
        f = ggx.evaluate(np.ones((len(v), 3)), np.ones(len(v)), np.zeros(len(v)), np.full(len(v), 0.5), u, v)
        albedo = np.mean(f[:, 0] * v[:, 2]) * 2 * np.pi
        assert 0.8 < albedo <= 1.0 + 0.02


def _lafortune(rho_d, cz=0.0, n=1.0):
    return lafortune.join_params(np.asarray(rho_d, float), np.full((1, 3), -cz), np.full((1, 3), cz), np.full((1, 3), n))


def test_fit_of_a_diffuse_brdf_is_a_rough_dielectric_with_its_albedo():
    params = _lafortune([0.2, 0.1, 0.05])[None, None]
    fit = ggx.fit_blends(params, np.zeros(1, int), np.ones((1, 1)))
    assert fit.metallic[0] == 0.0
    np.testing.assert_allclose(fit.base[0], np.pi * np.array([0.2, 0.1, 0.05]), rtol=0.1)
    assert fit.residual[0] < 0.15


def test_fit_tells_a_metal_from_a_plastic_and_orders_widths():
    """A lobe-only BRDF becomes a metal of the lobe's colour; sharper lobes fit smoother."""
    gold = [_lafortune([0.0, 0.0, 0.0], 1.0, n) for n in (30.0, 300.0)]
    plastic = _lafortune([0.15, 0.02, 0.02], 1.0, 30.0)
    params = np.stack([gold[0], gold[1], plastic])[:, None]  # 3 clusters of one basis
    fit = ggx.fit_blends(params, np.arange(3), np.ones((3, 1)))
    assert fit.metallic[0] >= 0.8 and fit.metallic[1] >= 0.8
    assert fit.metallic[2] <= 0.2 and fit.base[2, 0] > 3 * fit.base[2, 1]
    assert fit.roughness[1] < fit.roughness[0]
    # the closed-form mapping's roughness is where the fit lands, within the GGX/Lafortune shape gap
    from pipeline.textures import lafortune_to_roughness

    assert fit.roughness[1] == pytest.approx(lafortune_to_roughness(300.0), rel=0.35)


def test_fit_errors_are_the_weighted_least_squares_of_its_parameters():
    """The kernel's closed-form error equals the error of the returned parameters, evaluated."""
    rng = np.random.default_rng(4)
    params = np.stack([_lafortune(rng.uniform(0, 0.2, 3), 1.0, n) for n in (8.0, 60.0)])[None]  # (1, 2, 3, 4)
    weights = rng.uniform(0, 1, (5, 2))
    fit = ggx.fit_blends(params, np.zeros(5, int), weights)
    u, v, w = ggx.quadrature()
    for t in range(5):
        f = weights[t, 0] * lafortune.evaluate(params[0, 0], u, v) + weights[t, 1] * lafortune.evaluate(params[0, 1], u, v)
        n = len(u)
        g = ggx.evaluate(np.broadcast_to(fit.base[t], (n, 3)), np.full(n, fit.metallic[t]), np.full(n, fit.f0[t]),
                         np.full(n, fit.roughness[t]), u, v)
        expected = np.sqrt((w[:, None] * (f - g) ** 2).sum() / (w[:, None] * f ** 2).sum())
        assert fit.residual[t] == pytest.approx(expected, rel=1e-3)


def test_affine_terms_are_the_metallic_roughness_brdf():
    """The bilinear form the fit projects on (:func:`ggx.lobe_terms`) is the glTF model, written
    out here term by term: Fresnel, GGX D, height-correlated Smith V, both workflows."""
    rng = np.random.default_rng(5)
    u, v = _hemisphere(500, 6), _hemisphere(500, 7)
    base, metallic, f0, roughness = rng.uniform(0, 1, (500, 3)), rng.uniform(0, 1, 500), rng.uniform(0, 0.9, 500), \
        rng.uniform(0.05, 1, 500)
    h = (u + v) / np.linalg.norm(u + v, axis=1, keepdims=True)
    nl, nv, nh, vh = u[:, 2], v[:, 2], h[:, 2], (v * h).sum(1)
    alpha2 = roughness ** 4
    d = alpha2 / (np.pi * (nh ** 2 * (alpha2 - 1) + 1) ** 2)
    vis = 0.5 / (nl * np.sqrt(nv ** 2 * (1 - alpha2) + alpha2) + nv * np.sqrt(nl ** 2 * (1 - alpha2) + alpha2))
    schlick = (1 - vh) ** 5
    fresnel_d = f0 + (1 - f0) * schlick
    fresnel_m = base + (1 - base) * schlick[:, None]
    expected = ((1 - metallic) * ((1 - fresnel_d) / np.pi))[:, None] * base \
        + ((1 - metallic) * fresnel_d * d * vis)[:, None] + metallic[:, None] * fresnel_m * (d * vis)[:, None]
    np.testing.assert_allclose(ggx.evaluate(base, metallic, f0, roughness, u, v), expected, rtol=1e-10, atol=1e-14)
