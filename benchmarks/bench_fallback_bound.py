"""How well could *any* GGX fallback relight an asset? A per-photograph estimate.

The UsdPreviewSurface / OpenPBR / glTF fallback is one metallic-roughness GGX per texel
(``pipeline/brdf/ggx.py``). This script asks how far that model can go at all: for every
held-out shot separately it fits, per group of texels, the GGX (roughness, metalness, F0 on a
grid; the base colour solved exactly, as ``ggx.fit_blends`` does) that best reproduces the full
SVBRDF's radiance ``f cos`` at that photograph's own pixels, renders the shot with those GGX and
scores it against the photograph (``svbrdf evaluate``'s metric). The groups are ``--bins``
k-means groups of each cluster's texels by their basis weights (the texels' BRDF variation).

A fallback has to serve every photograph with one set of parameters, so where the groups hold
texels of nearly one BRDF this is what the model can reach at best, up to the grid. Where a
cluster's texels vary more than the bins resolve (the DiLiGenT ball: one cluster), the per-texel
fallback can beat it, and the figure is no bound there.

    python benchmarks/bench_fallback_bound.py out/blob/blob.usda ../shared/captures/blob/heldout.json

Prints per shot: the bound, and the default fallback's error for comparison. No assertions.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

#: The search grid (roughness as UsdPreviewSurface's; F0 of the dielectric part).
ROUGHNESS = np.geomspace(0.02, 1.0, 40)
METALNESS = np.linspace(0.0, 1.0, 6)
F0 = np.array([0.0, 0.02, 0.04, 0.08, 0.15, 0.3, 0.5, 0.9])
#: Pixels per group used for the fit of one shot (a random subset: enough for 4 parameters).
FIT_PIXELS = 5000


def texel_groups(asset, bins: int, seed: int = 0) -> dict[int, np.ndarray]:
    """Per cluster, ``bins`` k-means centroids ``(k, B)`` of its texels' basis weights."""
    from scipy.cluster.vq import kmeans2

    centroids = {}
    for c in range(asset.cluster_count):
        texels = asset.weights[c][asset.index == c].astype(np.float64)
        if len(texels) == 0:
            continue
        k = min(bins, len(texels))
        centroids[c], _ = kmeans2(texels, k, minit="++", seed=seed)
    return centroids


def group_of(asset, centroids, surface) -> np.ndarray:
    """Group id ``cluster * 1000 + bin`` of each hit (its nearest texel's cluster and bin)."""
    st = asset.st_at(surface.face, surface.bary)
    cluster, weights = asset.lookup(st)
    group = np.full(len(st), -1, dtype=np.int64)
    for c, centres in centroids.items():
        mine = np.flatnonzero(cluster == c)
        if len(mine):
            distance = ((weights[mine, None, :] - centres[None]) ** 2).sum(axis=2)
            group[mine] = c * 1000 + distance.argmin(axis=1)
    return group


def best_ggx(u: np.ndarray, v: np.ndarray, radiance: np.ndarray) -> tuple:
    """(roughness, metallic, f0, base (3,)) minimising ``sum |g cos - radiance|^2`` on the grid."""
    from pipeline.brdf import ggx

    cos = u[:, 2]
    terms = ggx.direction_terms(u, v)
    best = (np.inf, None)
    for roughness in ROUGHNESS:
        for metallic in METALNESS:
            for f0 in F0:
                a, b = ggx.affine_terms(roughness, metallic, f0, *terms)
                a, b = a * cos, b * cos
                base = np.clip(((radiance - b[:, None]) * a[:, None]).sum(0) / max((a * a).sum(), 1e-30), 0.0, 1.0)
                error = float(((base * a[:, None] + b[:, None] - radiance) ** 2).sum())
                if error < best[0]:
                    best = (error, (roughness, metallic, f0, base))
    return best[1]


def shot_bound(asset, preview, geometry, shot, capture, out: Path, centroids, seed: int = 0) -> float:
    """The per-photograph estimate of one shot (see the module)."""
    from pipeline.brdf import ggx
    from pipeline.evaluate import evaluate_shot
    from pipeline.render.renderer import render_surface

    recorded = []

    def record(surface, u, v):  # the full SVBRDF at this shot's hits, kept for the fit
        f = asset.brdf(surface, u, v)
        recorded.append((group_of(asset, centroids, surface), u, v, f * u[:, 2:3]))
        return f

    render_surface(geometry, shot.camera, shot.light, record, supersampling=1)
    cluster, u, v, radiance = (np.concatenate(parts) for parts in zip(*recorded))
    rng = np.random.default_rng(seed)
    fits = {}
    for c in np.unique(cluster[cluster >= 0]):
        members = np.flatnonzero(cluster == c)
        members = rng.choice(members, min(len(members), FIT_PIXELS), replace=False)
        fits[int(c)] = best_ggx(u[members], v[members], radiance[members])

    def per_cluster_ggx(surface, u, v):
        groups = group_of(asset, centroids, surface)
        f = np.zeros((len(u), 3))
        for c, (roughness, metallic, f0, base) in fits.items():
            mine = groups == c
            n = int(mine.sum())
            if n:
                f[mine] = ggx.evaluate(np.broadcast_to(base, (n, 3)), np.full(n, metallic), np.full(n, f0),
                                       np.full(n, roughness), u[mine], v[mine])
        return f

    preview.brdf = per_cluster_ggx  # evaluate_shot renders whatever BRDF the asset object gives
    return evaluate_shot(preview, geometry, shot, capture, out, 2)["relight_error"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("asset", type=Path, help="the asset's USD file")
    parser.add_argument("heldout", type=Path, help="held-out manifest v1")
    parser.add_argument("--bins", type=int, default=8, help="texel groups per cluster (default 8)")
    args = parser.parse_args(argv)

    from pipeline.evaluate import evaluate_asset
    from pipeline.manifest import load_manifest
    from pipeline.render.asset import load_asset, load_preview
    from pipeline.render.renderer import Geometry

    asset, preview = load_asset(args.asset), load_preview(args.asset)
    geometry = Geometry.from_asset(asset)
    capture = load_manifest(args.heldout)
    with tempfile.TemporaryDirectory(prefix="svbrdf-bound-") as work:
        default = evaluate_asset(args.asset, args.heldout, Path(work) / "default", progress=False, model="preview")
        centroids = texel_groups(asset, args.bins)
        bounds = [shot_bound(asset, preview, geometry, shot, capture, Path(work) / "bound", centroids)
                  for shot in capture.shots]
    print(f"{'shot':<12}{'per-photograph GGX':>20}{'default fallback':>18}")
    for shot, bound, row in zip(capture.shots, bounds, default["shots"]):
        print(f"{shot.name:<12}{bound:>20.3f}{row['relight_error']:>18.3f}")
    print(f"{'mean':<12}{np.mean(bounds):>20.3f}{default['mean_relight_error']:>18.3f}")
    print(json.dumps({"bound": bounds, "default": [s["relight_error"] for s in default["shots"]]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
