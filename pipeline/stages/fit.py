"""Material fitting (seed sections 5-7): Lafortune clusters, projection onto basis BRDFs, PFA.

Reads the lumitexel arrays, calls :func:`pipeline.brdf.materials.fit_materials` (the numeric
core: no USD there) and writes

- ``data/fit/cluster.npy`` (L,) int32, ``weights.npy`` (L, B) float32, ``basis_params.npy``
  (C, B, 3, P) float32, ``cluster_params.npy`` (C, 3, P) float32 — the layout of
  :mod:`pipeline.brdf.lafortune` (P = 1 + 3K per channel: rho_d, then cxy, cz, n per lobe);
- the key figures (the seed's Table 1 columns) on ``/<name>/Pipeline/Fit``;
- ``OUT/<name>/report.json`` with ``lumitexels``, ``samples_per_lumitexel``, ``clusters``,
  ``basis``, ``rms_single``, ``rms_clusters``, ``rms_projected``, ``rms_pfa``,
  ``shots_without_samples`` (the lumitexels stage's shots that gave no sample: ``[{"shot": 3,
  "image": "images/003.exr"}]``) and the fitted parameters (the same bytes for the same input);
- ``OUT/<name>/timings.json``, seconds per step (select, cluster, ...), the one output that
  differs from run to run.
"""
from __future__ import annotations

import json

import numpy as np
from pxr import Sdf

from .. import usdio
from ..brdf.materials import MaterialFitConfig, fit_materials
from ..progress import log, progress
from .lumitexels import shots_without_samples

NAME = "fit"
VERSION = 1
#: Seconds per step of the fit (``MaterialFit.timings``): the one file of an object folder whose
#: bytes change from run to run.
TIMINGS_FILE = "timings.json"
OUTPUT_FILES = ("report.json", TIMINGS_FILE)

#: The stage's options are the numeric core's, one to one (``svbrdf fit OBJ --materials 3``).
Config = MaterialFitConfig


class _StepProgress:
    """Adapts fit_materials' ``progress(step, fraction)`` to one progress bar per step."""

    def __init__(self):
        self.step, self.bar, self.done = None, None, 0

    def __call__(self, step: str, fraction: float) -> None:
        if step != self.step:
            self.close()
            self.step, self.bar, self.done = step, progress(100, f"fit: {step}"), 0
        target = int(round(100 * min(max(fraction, 0.0), 1.0)))
        if target > self.done:
            self.bar.update(target - self.done)
            self.done = target

    def close(self) -> None:
        if self.bar is not None:
            self.bar.update(100 - self.done)
            self.bar.close()


def run(ctx, config: MaterialFitConfig) -> dict:
    arrays = usdio.read_arrays(ctx.stage, usdio.pipeline_path(ctx.name, "lumitexels"))
    offsets = np.asarray(arrays["offsets"])
    counts = np.diff(offsets)
    reporter = _StepProgress()
    try:
        fit = fit_materials(offsets, arrays["u"], arrays["v"], arrays["r"], np.asarray(arrays["texel"]),
                            config, progress=reporter, position=np.asarray(arrays["position"]),
                            censored=arrays.get("censored"), sample_shot=arrays.get("shot"))
    finally:
        reporter.close()
    out = ctx.output_dir()
    files = {}
    for key, value, dtype in (("cluster", fit.cluster, np.int32), ("weights", fit.weights, np.float32),
                              ("basis_params", fit.basis_params, np.float32),
                              ("cluster_params", fit.cluster_params, np.float32),
                              ("basis_count", fit.basis_count, np.int32)):
        path = out / f"{key}.npy"
        np.save(path, np.ascontiguousarray(value, dtype=dtype))
        files[key] = ctx.asset_path(path)
    prim = ctx.pipeline_prim()
    usdio.set_data_paths(prim, files)
    prim.CreateAttribute("svbrdf:lobeCount", Sdf.ValueTypeNames.Int).Set(int(fit.lobe_count))
    prim.CreateAttribute("svbrdf:clusterCount", Sdf.ValueTypeNames.Int).Set(int(fit.basis_params.shape[0]))
    prim.CreateAttribute("svbrdf:basisCount", Sdf.ValueTypeNames.Int).Set(int(fit.basis_params.shape[1]))
    figures = {
        "lumitexels": int(len(counts)),
        "samples_per_lumitexel": float(counts.mean()) if len(counts) else 0.0,
        "clusters": int(fit.basis_params.shape[0]),
        "basis": int(fit.basis_params.shape[1]),
        "lobes": int(fit.lobe_count),
        "rms_single": float(fit.rms_single),
        "rms_clusters": float(fit.rms_clusters),
        "rms_projected": float(fit.rms_projected),
        "rms_pfa": float(fit.rms_pfa),
        "projection": fit.projection,
    }
    usdio.set_figures(prim, figures)
    # Wall-clock seconds go to their own file, so that report.json is the same bytes for the same input.
    summary = {k: v for k, v in fit.to_dict().items() if k != "timings"}
    report = {**summary, **figures, "shots_without_samples": shots_without_samples(ctx.stage, ctx.name)}
    ctx.output_file("report.json").write_text(json.dumps(report, indent=1, sort_keys=True))
    timings = {k: round(float(v), 3) for k, v in fit.timings.items()}
    ctx.output_file(TIMINGS_FILE).write_text(json.dumps(timings, indent=1))
    log.info("fit: %d clusters, 1-RMS %.4g  C-RMS %.4g  P-RMS %.4g  F-RMS %.4g", figures["clusters"],
             fit.rms_single, fit.rms_clusters, fit.rms_projected, fit.rms_pfa)
    if fit.held_out_clusters is not None:
        log.info("fit: automatic |M|: the held-out shots chose %d clusters", fit.held_out_clusters)
    if fit.projected and not all(fit.projected):
        log.info("fit: texture projection kept by the held-out shots in %d of %d clusters (the rest: their "
                 "cluster BRDF)", sum(fit.projected), len(fit.projected))
    if fit.pooling_ridge:
        log.info("fit: surface projection, material group / pooling ridge per cluster: %s",
                 ", ".join(f"{g}/{r:g}" for g, r in zip(fit.material_group, fit.pooling_ridge)))
    for message in projection_warnings(config.projection, fit.projection, figures["samples_per_lumitexel"],
                                       config.surface_below_samples):
        log.warning("fit: %s", message)
    return figures


def projection_warnings(requested: str, used: str, samples_per_lumitexel: float, surface_below: float) -> list[str]:
    """What a user who asked for a projection should know about the one the fit used.

    Parameters
    ----------
    requested : the config's ``projection`` ("auto", "surface" or "texture"); used : the fit's.
    samples_per_lumitexel : mean samples per lumitexel; surface_below : the config's
        ``surface_below_samples``.

    Returns
    -------
    list of str, empty when there is nothing to say.
    """
    if requested != "surface":
        return []
    if used != "surface":
        return ["the surface projection was asked for but its safeguard rejected it (its held-out error was "
                "many times the cluster BRDFs'): the texture projection was used"]
    if samples_per_lumitexel >= surface_below:
        return [f"the surface projection on {samples_per_lumitexel:.1f} samples per lumitexel: it is made for "
                f"sparse captures (projection=auto takes it below {surface_below:g}); on dense ones the texture "
                "projection usually predicts new light better (docs/stages.md)"]
    return []
