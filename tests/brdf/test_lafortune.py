import math

import numpy as np
import pytest

from pipeline.brdf import lafortune as lf


def _dirs(n, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d[:, 2] = np.abs(d[:, 2]) + 0.1
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_evaluate_hand_computed():
    # two lobes, channel-specific values; u, v chosen so the bases are easy by hand
    params = np.array([[0.1, -1.0, 1.0, 2.0, 0.5, 0.2, 1.0],
                       [0.2, -0.5, 0.5, 3.0, 0.0, 0.0, 1.0],
                       [0.0, 1.0, 1.0, 1.0, -2.0, 0.0, 4.0]])
    s = 1 / math.sqrt(2)
    u = np.array([[s, 0.0, s]])
    v = np.array([[-s, 0.0, s]])  # mirror of u: dxy = -0.5, dz = 0.5
    f = lf.evaluate(params, u, v)[0]
    r0 = 0.1 + (0.5 + 0.5) ** 2 + max(0.0, 0.5 * -0.5 + 0.2 * 0.5) ** 1.0  # 2nd lobe base -0.15 -> 0
    r1 = 0.2 + (0.25 + 0.25) ** 3
    r2 = 0.0 + max(0.0, -0.5 + 0.5) ** 1 + (1.0) ** 4  # first base 0 -> 0, second (-2)(-0.5) = 1
    np.testing.assert_allclose(f, [r0, r1, r2], rtol=1e-12)
    np.testing.assert_allclose(lf.radiance(params, u, v)[0], f * s, rtol=1e-12)


def test_negative_base_contributes_zero():
    params = np.tile([0.05, -1.0, 1.0, 10.0], (3, 1))
    u = np.array([[0.6, 0.0, 0.8]])
    v = np.array([[0.6, 0.0, 0.8]])  # base = -0.36 + 0.64 > 0; flip to retro config below
    v2 = np.array([[0.96, 0.0, 0.28]])  # base = -0.576 + 0.224 < 0
    assert lf.evaluate(params, u, v)[0, 0] > 0.05
    np.testing.assert_allclose(lf.evaluate(params, u, v2), 0.05, rtol=1e-12)


def test_dtype_and_per_sample_params():
    u, v = _dirs(50, 1), _dirs(50, 2)
    params = np.tile([0.1, -0.9, 0.9, 20.0], (3, 1))
    f32 = lf.evaluate(params, u.astype(np.float32), v.astype(np.float32))
    assert f32.dtype == np.float32
    f64 = lf.evaluate(np.broadcast_to(params, (50, 3, 4)), u, v)
    assert f64.dtype == np.float64
    np.testing.assert_allclose(f32, f64, rtol=1e-5)


def test_jacobian_matches_finite_differences():
    u, v = _dirs(200, 3), _dirs(200, 4)
    params = np.array([[0.1, -0.9, 1.0, 8.0, 0.3, 0.5, 2.0],
                       [0.05, -1.1, 1.05, 30.0, -0.6, 0.7, 3.0],
                       [0.2, -0.5, 0.6, 2.5, 0.2, 0.9, 1.5]])
    jac = lf.radiance_jacobian(params, u, v)
    assert jac.shape == (200, 3, 7)
    num = np.zeros_like(jac)
    for c in range(3):
        for j in range(7):
            h = 1e-6 * max(1.0, abs(params[c, j]))
            pp, pm = params.copy(), params.copy()
            pp[c, j] += h
            pm[c, j] -= h
            num[:, c, j] = (lf.radiance(pp, u, v)[:, c] - lf.radiance(pm, u, v)[:, c]) / (2 * h)
    np.testing.assert_allclose(jac, num, rtol=1e-5, atol=1e-8)


def test_split_join_roundtrip():
    rng = np.random.default_rng(0)
    params = rng.normal(size=(5, 3, 7))
    rho, cxy, cz, n = lf.split_params(params)
    assert rho.shape == (5, 3) and cxy.shape == (5, 2, 3)
    np.testing.assert_array_equal(cz[:, 1, 2], params[:, 2, 5])
    np.testing.assert_array_equal(n[:, 0, 1], params[:, 1, 3])
    np.testing.assert_array_equal(lf.join_params(rho, cxy, cz, n), params)


def test_bounds_and_energy_constraint_gradient():
    lb, ub = lf.lower_bounds(2), lf.upper_bounds(2)
    assert lb.shape == (3, 7) and np.all(lb < ub) and lb[0, 2] == 0.0 and lb[0, 3] == lf.N_MIN
    p = np.array([[[0.1, -1.02, 1.01, 50.0, 0.3, 0.5, 3.0]] * 3])
    g, dg = lf.energy_constraint(p, log_n=False)
    num = np.zeros_like(dg)
    for i in range(p.size):
        pp, pm = p.copy().ravel(), p.copy().ravel()
        pp[i] += 1e-6
        pm[i] -= 1e-6
        num[:, i] = (lf.energy_constraint(pp.reshape(p.shape), False)[0]
                     - lf.energy_constraint(pm.reshape(p.shape), False)[0]) / 2e-6
    np.testing.assert_allclose(dg, num, atol=1e-5)
    # g <= 0 exactly when the approximate lobe energy is within the bound
    e = lf.lobe_energy(p)
    assert np.all((g.reshape(1, 3, 2, 2).max(-1) <= 0) == (e <= lf.LOBE_ENERGY_MAX))


def test_bad_shapes_raise():
    with pytest.raises(ValueError):
        lf.evaluate(np.zeros((3, 5)), _dirs(3), _dirs(3))


def test_without_lobes_keeps_the_diffuse_and_only_the_chosen_brdfs():
    params = np.random.default_rng(0).uniform(0.1, 2.0, (4, 3, 7))
    off = lf.without_lobes(params)
    u = np.tile([0.0, 0.0, 1.0], (5, 1))
    assert np.allclose(lf.evaluate(off[0], u, u), params[0, :, 0])  # the diffuse alone
    some = lf.without_lobes(params, [True, False, True, False])
    assert np.array_equal(some[[0, 2]], off[[0, 2]]) and np.array_equal(some[[1, 3]], params[[1, 3]])
