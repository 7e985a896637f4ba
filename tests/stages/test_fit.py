"""The fit stage: materials separated and albedo recovered on the shared captures, the report and
layer written on a synthetic one.

The blob (three materials with variation, 1 % noise) and the DiLiGenT ball (one material,
real photographs) run through ingest -> lumitexels (reduced density for CI time) -> fit.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipeline import usdio
from pipeline.brdf.materials import MaterialFitConfig
from pipeline.runner import run_stage

REPORT_KEYS = ("lumitexels", "samples_per_lumitexel", "clusters", "basis", "rms_single",
               "rms_clusters", "rms_projected", "rms_pfa", "cluster_params")


@pytest.fixture(scope="module")
def blob_folder(tmp_path_factory, blob_dir, prepared_object):
    return prepared_object(blob_dir / "capture.json", tmp_path_factory.mktemp("fit_blob"), density=0.3)


@pytest.fixture(scope="module")
def blob_truth(blob_dir):
    return np.load(blob_dir / "truth.npz")


@pytest.fixture(scope="module")
def synth_folder(tmp_path_factory, synthetic_capture, prepared_object):
    """The synthetic blob after lumitexels, for the stage's contract (report, layer)."""
    return prepared_object(synthetic_capture, tmp_path_factory.mktemp("fit_synth"), density=0.3)


def _truth_figures(folder, truth):
    stage = folder.open_stage()
    lumi = usdio.read_arrays(stage, usdio.pipeline_path(folder.name, "lumitexels"))
    fit = usdio.read_arrays(stage, usdio.pipeline_path(folder.name, "fit"))
    distance, nearest = cKDTree(truth["points"]).query(np.asarray(lumi["position"]))
    near = distance < 0.002
    material = truth["material"][nearest[near]]
    cluster = np.asarray(fit["cluster"])[near]
    n_clusters = fit["basis_params"].shape[0]
    dominant = np.array([np.bincount(material[cluster == c], minlength=3).argmax() if (cluster == c).any() else -1
                         for c in range(n_clusters)])
    purity = [float((dominant[cluster[material == m]] == m).mean()) for m in range(3)]
    basis = np.asarray(fit["basis_params"])
    weights = np.asarray(fit["weights"])[near]
    rho = np.einsum("lb,lbc->lc", weights, basis[cluster][:, :, :, 0])
    true_rho = truth["rho_d"][nearest[near]]
    albedo_error = float(np.median(np.abs(rho - true_rho) / true_rho))
    return purity, albedo_error, n_clusters


@pytest.mark.parametrize("materials,projection", [(3, "texture"), (None, "texture"), (3, "surface")],
                         ids=["materials3", "automatic", "materials3-surface"])
def test_blob_materials_separated_and_albedo_recovered(blob_folder, blob_truth, materials, projection, capsys):
    config = MaterialFitConfig(materials=materials, projection=projection)
    result = run_stage(blob_folder, "fit", config, force=True)
    purity, albedo_error, clusters = _truth_figures(blob_folder, blob_truth)
    with capsys.disabled():
        print(f"\nblob fit ({'|M|=3' if materials else 'automatic |M|'}, {projection}): {clusters} clusters, "
              f"purity {[round(p, 4) for p in purity]}, median albedo error {albedo_error:.4f}, "
              f"1-RMS {result['figures']['rms_single']:.4g} C-RMS {result['figures']['rms_clusters']:.4g} "
              f"P-RMS {result['figures']['rms_projected']:.4g} F-RMS {result['figures']['rms_pfa']:.4g}")
    assert min(purity) >= 0.95
    assert albedo_error <= 0.05
    figures = result["figures"]
    assert figures["projection"] == projection
    if projection == "texture":  # the seed's Table 1 order: projection and PFA fit the texels better
        assert figures["rms_single"] > figures["rms_clusters"] > figures["rms_projected"] >= figures["rms_pfa"]
    else:  # pooled lobes and the fixed peak trade training error for held-out relighting
        # (blob: P-RMS about 2x C-RMS at relighting 0.083, cluster BRDFs alone relight at 0.174)
        assert figures["rms_single"] > 5 * figures["rms_projected"]
        assert figures["rms_projected"] < 3 * figures["rms_clusters"]
    if materials:
        assert clusters == 2 * materials - 1


def test_fit_report_and_layer(synth_folder):
    run_stage(synth_folder, "fit", MaterialFitConfig(materials=3))
    report = json.loads((synth_folder.path / "report.json").read_text())
    for key in REPORT_KEYS:
        assert key in report, key
    # seconds per step live apart, so that report.json is the same bytes for the same input
    assert "timings" not in report
    assert "cluster" in json.loads((synth_folder.path / "timings.json").read_text())
    stage = synth_folder.open_stage()
    prim = stage.GetPrimAtPath(usdio.pipeline_path(synth_folder.name, "fit"))
    figures = usdio.get_figures(prim)
    assert figures["clusters"] == report["clusters"] and figures["rms_pfa"] == pytest.approx(report["rms_pfa"])
    assert prim.GetAttribute("svbrdf:lobeCount").Get() == report["lobes"]
    arrays = usdio.read_arrays(stage, usdio.pipeline_path(synth_folder.name, "fit"))
    assert arrays["weights"].shape[0] == report["lumitexels"] and np.all(np.asarray(arrays["weights"]) >= 0)


def test_ball_fit_converges(tmp_path, ball_dir, prepared_object):
    folder = prepared_object(ball_dir / "capture.json", tmp_path, density=0.5)
    result = run_stage(folder, "fit", MaterialFitConfig())
    figures = result["figures"]
    assert np.isfinite(figures["rms_pfa"])
    assert figures["rms_projected"] < figures["rms_single"]


def test_a_requested_surface_projection_says_when_it_was_not_used_or_not_made_for_the_capture():
    from pipeline.stages.fit import projection_warnings
    assert projection_warnings("auto", "texture", 30.0, 16.0) == []
    assert projection_warnings("surface", "surface", 6.5, 16.0) == []
    rejected = projection_warnings("surface", "texture", 6.5, 16.0)
    assert len(rejected) == 1 and "rejected" in rejected[0]
    dense = projection_warnings("surface", "surface", 30.0, 16.0)
    assert len(dense) == 1 and "30.0 samples" in dense[0] and "below 16" in dense[0]
