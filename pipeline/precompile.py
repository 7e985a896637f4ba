"""Compile the fit's numba kernels ahead of time, into the cache every later run reads.

numba compiles a kernel the first time it is called with a new argument type. On a machine
that has never run the fit that took 28 s of the demo's fit stage (52 s before the kernels
were restructured; issue 19). ``svbrdf precompile`` (which ``make venv`` runs once after
installing) calls :func:`pipeline.brdf.materials.fit_materials` on a small synthetic set of
lumitexels, once per projection mode and with censored samples, surface positions and shots,
so every kernel the fit stage uses is compiled for the very argument types it passes (the
lumitexel arrays read-only, see :func:`pipeline.brdf.fitting.readonly`), then the asset stage's
GGX fallback fit on its result. The kernels land in the package's cache
(:mod:`pipeline._numba_cache`): keyed by the kernel modules' contents, so a fresh clone or venv
of the same code reuses them, and any edit of a kernel recompiles.
"""
from __future__ import annotations

import time

import numpy as np


def _synthetic_capture(seed: int = 0):
    """Lumitexels of three materials on a 48 x 48 atlas, laid out on a gently curved sheet,
    with one shot id per sample and a few censored samples: what the fit stage passes."""
    from .brdf import synthetic

    data = synthetic.make_lumitexels(3, 48, 48, samples=(5, 9), seed=seed)
    texel = data.texel.astype(np.float64) / 48.0
    position = np.stack([texel[:, 0], texel[:, 1], 0.1 * np.sin(3.0 * texel[:, 0])], axis=1)
    n_samples = int(data.offsets[-1])
    rng = np.random.default_rng(seed)
    sample_shot = rng.integers(0, 12, n_samples)
    censored = np.zeros(n_samples, bool)
    censored[rng.choice(n_samples, max(n_samples // 200, 1), replace=False)] = True
    return data, position, sample_shot, censored


def precompile() -> float:
    """Run the fit on synthetic lumitexels in every mode the stage uses; seconds taken."""
    from .brdf import fitting as ft
    from .brdf import ggx
    from .brdf import lafortune as lf
    from .brdf.materials import MaterialFitConfig, fit_materials

    start = time.perf_counter()
    data, position, sample_shot, censored = _synthetic_capture()
    arrays = [ft.readonly(np.ascontiguousarray(a)) for a in (data.offsets, data.u, data.v, data.r)]
    # the second run also draws its subsets (fewer lumitexels than the set: the highlight score
    # then runs, as on every real object)
    configs = [MaterialFitConfig(), MaterialFitConfig(projection="texture", materials=2, lobes=2, coherent_labels=False,
                                                      subset_size=1000, refit_size=500)]
    for config in configs:
        fit = fit_materials(*arrays, data.texel, config, position=position, censored=censored, sample_shot=sample_shot)
    ggx.fit_blends(fit.basis_params, fit.cluster, fit.weights)  # the asset stage's fallback fit
    # one BRDF on read-only float32 samples, as plausibility.share_lobe_shapes evaluates it on a
    # cluster's gathered copy when a channel's highlight is reshaped (the synthetic set never
    # needs that: the demo's fit compiled it, a few seconds of its cold start)
    lf.radiance(fit.cluster_params[0], arrays[1], arrays[2])
    return time.perf_counter() - start
