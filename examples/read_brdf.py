"""Read the SVBRDF of a surface point from Python: cluster, basis weights, effective BRDF.

    python examples/read_brdf.py ASSET.usda X Y Z

Finds the surface point nearest to (X, Y, Z) (a ray from outside towards the asset's centre),
looks its texel up as a renderer would, and prints the cluster, the basis weights, the basis
BRDFs' parameters and the BRDF value for a few light/view directions.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import pipeline  # noqa: F401
from pipeline.brdf import lafortune
from pipeline.geometry.raycast import RayCaster
from pipeline.render.asset import evaluate_blend, load_asset


def brdf_at(asset_path: Path, point) -> dict:
    """The SVBRDF at the surface point hit by a ray from ``point`` towards the asset's centre.

    Returns
    -------
    dict with ``position`` (3,), ``st`` (2,), ``cluster`` int, ``weights`` (B,),
    ``basis`` (B, 3, P) Lafortune parameters, and ``evaluate(u, v) -> (n, 3)``.
    """
    asset = load_asset(asset_path)
    caster = RayCaster(asset.vertices, asset.faces)
    centre = 0.5 * (asset.vertices.min(axis=0) + asset.vertices.max(axis=0))
    direction = centre - np.asarray(point, float)
    direction /= np.linalg.norm(direction)
    hits = caster.intersect(np.asarray(point, float)[None], direction[None])
    if not hits.hit[0]:
        raise ValueError(f"no surface between {point} and the asset's centre")
    st = asset.st_at(hits.face, hits.bary)
    cluster, weights = asset.lookup(st)
    c = int(cluster[0])
    corner_clusters, corner_weights = asset.blend(st)  # what the renderer uses (2x2 texels)

    def evaluate(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        n = len(u)
        return evaluate_blend(asset.params, np.repeat(corner_clusters, n, axis=0),
                              np.repeat(corner_weights, n, axis=0), u, v)

    return {"position": np.asarray(point, float) + hits.distance[0] * direction, "st": st[0],
            "cluster": c, "weights": weights[0], "basis": asset.params[c], "evaluate": evaluate}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("asset", type=Path)
    parser.add_argument("point", type=float, nargs=3)
    args = parser.parse_args()
    result = brdf_at(args.asset, args.point)
    np.set_printoptions(precision=4, suppress=True)
    print(f"surface point {result['position']}, st {result['st']}, cluster {result['cluster']}")
    print(f"basis weights {result['weights']}")
    for b, params in enumerate(result["basis"]):
        rho_d, cxy, cz, n = lafortune.split_params(params)
        print(f"  basis {b}: rho_d {rho_d}  cxy {cxy[0]}  cz {cz[0]}  n {n[0]}")
    theta = np.radians([0.0, 30.0, 60.0])
    u = np.stack([np.sin(theta), np.zeros(3), np.cos(theta)], axis=1)
    mirror = u * [-1, -1, 1]
    print("f_r at the mirror direction, light at 0/30/60 degrees:")
    print(result["evaluate"](u, mirror))
