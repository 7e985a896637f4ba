"""``report.html`` per object: what people would rather look at than read.

The seed's Table 1 figures, the cluster map and basis-weight maps as pictures, the
photo | render | error triplets of ``svbrdf evaluate``, and the error against the number of
clusters along the splitting. Written next to the asset (``OUT/<name>/report.html``) with its
pictures under ``OUT/<name>/report/``; self-contained HTML, no scripts.
"""
from __future__ import annotations

import html
import json
import os
import shutil
from pathlib import Path

import numpy as np

from . import usdio
from .imageio import write_image
from .runner import ObjectFolder

#: Distinct, colour-blind-friendly cluster colours (Okabe-Ito, then Tol's muted).
PALETTE = np.array([[230, 159, 0], [86, 180, 233], [0, 158, 115], [240, 228, 66], [0, 114, 178],
                    [213, 94, 0], [204, 121, 167], [136, 34, 85], [68, 170, 153], [153, 153, 51],
                    [221, 204, 119], [51, 34, 136], [170, 68, 153], [17, 119, 51], [102, 153, 204]],
                   dtype=np.uint8)


def cluster_map(texel: np.ndarray, cluster: np.ndarray, width: int, height: int) -> np.ndarray:
    """Colour-coded cluster of every lumitexel's texel ``(height, width, 3) uint8`` (grey = no surface)."""
    image = np.full((height, width, 3), 40, dtype=np.uint8)
    image[texel[:, 1], texel[:, 0]] = PALETTE[cluster % len(PALETTE)]
    return image


def weight_map(texel: np.ndarray, weights: np.ndarray, width: int, height: int) -> np.ndarray:
    """The first three basis weights of each texel as RGB ``(height, width, 3) float32``, each
    channel scaled to its 99th percentile (weight 0 of a basis = the cluster's own BRDF)."""
    image = np.zeros((height, width, 3), dtype=np.float32)
    shown = np.zeros((len(texel), 3), dtype=np.float32)
    count = min(3, weights.shape[1])
    shown[:, :count] = weights[:, :count]
    scale = np.percentile(shown, 99, axis=0)
    image[texel[:, 1], texel[:, 0]] = shown / np.where(scale > 0, scale, 1.0)
    return np.clip(image, 0, 1)


def cluster_view(asset_path: Path, camera) -> np.ndarray:
    """The object seen through ``camera``, each surface point coloured by its cluster (as the
    asset's index texture says), lit from the camera: ``(h, w, 3) uint8``."""
    from .manifest import Light
    from .render.asset import load_asset
    from .render.renderer import Geometry, render_surface

    asset = load_asset(asset_path)
    colours = np.vstack([PALETTE, [[40, 40, 40]]]).astype(np.float64) / 255.0

    def flat_cluster_colour(surface, u, v):
        cluster, _ = asset.lookup(asset.st_at(surface.face, surface.bary))
        index = np.where((cluster >= 0) & (cluster < asset.cluster_count), cluster % len(PALETTE), len(PALETTE))
        return colours[index] / np.pi  # Lambertian: radiance = colour under unit irradiance

    towards_camera = -camera.world_to_camera[2, :3]
    light = Light("directional", np.ones(3), direction=towards_camera)
    image = render_surface(Geometry.from_asset(asset), camera, light, flat_cluster_colour, supersampling=2,
                           shadows=False).image
    return np.round(np.clip(image, 0, 1) ** (1 / 2.2) * 255).astype(np.uint8)


def error_plot_svg(history: list, width: int = 420, height: int = 240) -> str:
    """An inline SVG line plot of total RMS against the number of clusters."""
    if len(history) < 1:
        return "<p>(no clustering history)</p>"
    clusters = np.array([h[0] for h in history], dtype=float)
    rms = np.array([h[1] for h in history], dtype=float)
    pad = 40
    x_span = max(clusters.max() - clusters.min(), 1.0)
    y_max = rms.max() * 1.1 if rms.max() > 0 else 1.0
    x = pad + (clusters - clusters.min()) / x_span * (width - 2 * pad)
    y = height - pad - rms / y_max * (height - 2 * pad)
    points = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(x, y))
    dots = "".join(f'<circle cx="{a:.1f}" cy="{b:.1f}" r="3"/>' for a, b in zip(x, y))
    labels = "".join(f'<text x="{a:.1f}" y="{height - pad + 16}" text-anchor="middle">{int(c)}</text>'
                     for a, c in zip(x, clusters))
    return (f'<svg width="{width}" height="{height}" font-size="11" font-family="sans-serif">'
            f'<line x1="{pad}" y1="{height - pad}" x2="{width - pad}" y2="{height - pad}" stroke="#888"/>'
            f'<line x1="{pad}" y1="{pad}" x2="{pad}" y2="{height - pad}" stroke="#888"/>'
            f'<polyline points="{points}" fill="none" stroke="#0072b2" stroke-width="2"/>'
            f'<g fill="#0072b2">{dots}</g>{labels}'
            f'<text x="{width / 2}" y="{height - 6}" text-anchor="middle">clusters</text>'
            f'<text x="{pad - 4}" y="{pad - 8}">RMS (max {rms.max():.3g})</text></svg>')


def _table(report: dict) -> str:
    keys = [("lumitexels", "lumitexels"), ("samples_per_lumitexel", "samples / lumitexel"),
            ("clusters", "clusters"), ("basis", "basis BRDFs"), ("rms_single", "1-RMS"),
            ("rms_clusters", "C-RMS"), ("rms_projected", "P-RMS"), ("rms_pfa", "F-RMS")]
    head = "".join(f"<th>{label}</th>" for _, label in keys)
    cells = "".join(f"<td>{_fmt(report.get(key))}</td>" for key, _ in keys)
    return f"<table><tr>{head}</tr><tr>{cells}</tr></table>"


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return html.escape(str(value)) if value is not None else "–"


def write_report(object_folder: str | Path, evaluation_dir: str | Path | None = None) -> Path:
    """Write ``OUT/<name>/report.html`` from the fit's report.json, its arrays and an evaluation.

    Parameters
    ----------
    object_folder : ``OUT/<name>``; the lumitexel and fit stages must have run.
    evaluation_dir : a ``svbrdf evaluate`` output folder (its ``evaluate.json`` and side-by-side
        PNGs are shown); optional.
    """
    folder = ObjectFolder(Path(object_folder).resolve())
    report = json.loads((folder.path / "report.json").read_text())
    stage = folder.open_stage()
    lumi = usdio.read_arrays(stage, usdio.pipeline_path(folder.name, "lumitexels"))
    fit = usdio.read_arrays(stage, usdio.pipeline_path(folder.name, "fit"))
    record = stage.GetPrimAtPath(usdio.pipeline_path(folder.name, "lumitexels"))
    width = int(record.GetAttribute("svbrdf:textureWidth").Get())
    height = int(record.GetAttribute("svbrdf:textureHeight").Get())
    pictures = folder.path / "report"
    pictures.mkdir(exist_ok=True)
    texel = np.asarray(lumi["texel"])
    write_image(pictures / "clusters.png", cluster_map(texel, np.asarray(fit["cluster"]), width, height), "uint8")
    weights = weight_map(texel, np.asarray(fit["weights"]), width, height)
    write_image(pictures / "weights.png", np.round(weights * 255).astype(np.uint8), "uint8")

    sections = [f"<h1>{html.escape(folder.name)}</h1>", "<h2>Fit (the seed's Table 1)</h2>", _table(report)]
    from .stages.fit import TIMINGS_FILE

    timings_file = folder.path / TIMINGS_FILE  # apart from report.json: run-to-run seconds
    timings = json.loads(timings_file.read_text()) if timings_file.is_file() else {}
    if timings:
        sections.append("<p>Seconds per step: " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()) + "</p>")
    sections += ["<h2>Error against the number of clusters</h2>", error_plot_svg(report.get("rms_by_cluster_count", [])),
                 "<h2>Cluster map and basis weights (texture space)</h2>",
                 '<img src="report/clusters.png" class="map"> <img src="report/weights.png" class="map">',
                 "<p>Left: cluster per texel. Right: the first three basis weights of each texel as RGB.</p>"]
    if evaluation_dir is not None:
        sections += _cluster_view_section(Path(evaluation_dir), folder, pictures)
        sections += _evaluation_section(Path(evaluation_dir), folder.path, pictures)
    page = ("<!doctype html><meta charset=utf-8><title>" + html.escape(folder.name) + " — svbrdf report</title>"
            "<style>body{font-family:sans-serif;margin:2em;max-width:1200px}table{border-collapse:collapse}"
            "td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}img.map{width:45%;image-rendering:pixelated}"
            "img.triplet{width:100%;margin-bottom:1em}</style>" + "\n".join(sections))
    target = folder.path / "report.html"
    temporary = target.with_name(f".report.{os.getpid()}.html")
    temporary.write_text(page)
    os.replace(temporary, target)
    return target


def _cluster_view_section(evaluation_dir: Path, folder: ObjectFolder, pictures: Path) -> list[str]:
    """Clusters on the object, seen from the first evaluated shot's camera."""
    from .manifest import load_manifest

    results_path = evaluation_dir / "evaluate.json"
    if not results_path.is_file():
        return []
    manifest = json.loads(results_path.read_text()).get("manifest")
    if not manifest or not Path(manifest).is_file():
        return []
    camera = load_manifest(manifest, check_images=False).shots[0].camera
    write_image(pictures / "clusters_view.png", cluster_view(folder.interface, camera), "uint8")
    return ["<h2>Clusters on the object</h2>", '<img src="report/clusters_view.png" class="map">']


def _evaluation_section(evaluation_dir: Path, root: Path, pictures: Path) -> list[str]:
    results_path = evaluation_dir / "evaluate.json"
    if not results_path.is_file():
        return [f"<p>(no evaluation in {html.escape(str(evaluation_dir))})</p>"]
    results = json.loads(results_path.read_text())
    shots = results.get("shots", [])
    rows = "".join(f"<tr><td>{html.escape(str(s.get('image', s.get('name', ''))))}</td>"
                   f"<td>{_fmt(s.get('relight_error'))}</td><td>{_fmt(s.get('psnr'))}</td></tr>" for s in shots)
    out = ["<h2>Relighting under held-out shots</h2>",
           f"<p>Mean relighting error {_fmt(results.get('mean_relight_error'))}, mean PSNR {_fmt(results.get('mean_psnr'))} dB.</p>",
           f"<table><tr><th>shot</th><th>relighting error</th><th>PSNR</th></tr>{rows}</table>",
           "<p>photo | render | error</p>"]
    for shot in shots:
        triplet = evaluation_dir / shot["compare"]
        if triplet.is_file():
            shutil.copy(triplet, pictures / triplet.name)
            out.append(f'<img src="report/{html.escape(triplet.name)}" class="triplet">')
    return out
