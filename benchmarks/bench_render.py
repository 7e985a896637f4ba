"""Renderer throughput: a 512 x 512 render with 2 x 2 supersampling.

Prints rays/s and wall time for (a) the asset path (USD + textures, the known-SVBRDF sphere of
the render tests, 3 clusters x 2 bases x 2 lobes) and (b) the shared blob mesh (82k triangles)
with the procedural SVBRDF of ``pipeline.synth``. Run: ``.venv/bin/python benchmarks/bench_render.py``.
Set ``OPENBLAS_NUM_THREADS=1`` to see the effect of BLAS threads on the small ``(n, 3) @ (3, 3)``
products of ``conventions.camera_rays`` (2-3x on a loaded 2-core machine).
"""
from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "render"))

import pipeline  # noqa: E402,F401
from pipeline.manifest import Camera, Light  # noqa: E402
from pipeline.render.asset import load_asset  # noqa: E402
from pipeline.render.renderer import Geometry, render, render_surface  # noqa: E402
from pipeline.synth import ProceduralSVBRDF, look_at  # noqa: E402

SIZE, K = 512, 2


def _rig(distance: float, radius: float):
    eye = np.array([distance, 0.3 * distance, 0.2 * distance])
    f = SIZE * distance / (2.6 * radius)
    camera = Camera(SIZE, SIZE, f, f, SIZE / 2, SIZE / 2, look_at(eye, np.zeros(3)))
    return camera, Light("point", np.array([0.3, 0.29, 0.27]), position=eye + [0.0, 0.2 * distance, 0.2 * distance])


def _report(name: str, result, build: float) -> None:
    covered = result.coverage.mean()
    print(f"{name}: {SIZE}x{SIZE} k={K}: {result.seconds:.2f} s render (+{build:.2f} s scene build), "
          f"{result.rays / 1e6:.2f} M rays, {result.rays / result.seconds / 1e6:.2f} M rays/s, coverage {covered:.0%}")


def main() -> None:
    import os

    from asset_writer import sphere_asset

    print(f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}")

    with tempfile.TemporaryDirectory() as folder:
        path, _ = sphere_asset(Path(folder), nlat=80, nlon=128)
        start = time.perf_counter()
        asset = load_asset(path)
        geometry = Geometry.from_asset(asset)
        build = time.perf_counter() - start
        camera, light = _rig(3.0, 1.0)
        render(asset, camera, light, 1, geometry=geometry)  # warm the numba kernels
        _report("asset sphere", render(asset, camera, light, K, geometry=geometry), build)

    blob = Path(__file__).resolve().parents[2] / "shared" / "captures" / "blob" / "mesh.ply"
    if blob.is_file():
        from pipeline.geometry.mesh import load_mesh

        mesh = load_mesh(blob)
        start = time.perf_counter()
        geometry = Geometry(mesh.vertices, mesh.faces, mesh.normals)
        build = time.perf_counter() - start
        brdf = ProceduralSVBRDF.create(3, 0.15, np.random.default_rng(0))
        camera, light = _rig(0.55, 0.1)
        _report("blob procedural", render_surface(geometry, camera, light, brdf, K), build)


if __name__ == "__main__":
    main()
