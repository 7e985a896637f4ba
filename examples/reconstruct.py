"""Reconstruct a capture: manifest v1 in, USD asset with a spatially varying BRDF out.

    python examples/reconstruct.py CAPTURE.json OUT [--materials N]

The same as ``svbrdf run CAPTURE.json -o OUT``, from Python: every stage, in order, each
skipped when up to date.
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

import pipeline  # noqa: F401  (registers the USD schema first)
from pipeline.brdf.materials import MaterialFitConfig
from pipeline.manifest import load_manifest
from pipeline.runner import ObjectFolder, run_pipeline
from pipeline.stages import capture as capture_stage


def reconstruct(manifest: Path, out: Path, materials: int | None = None) -> Path:
    """Run the whole pipeline; returns the asset's USD file."""
    capture = load_manifest(manifest)
    folder = ObjectFolder(Path(out) / capture.name)
    folder.path.mkdir(parents=True, exist_ok=True)
    configs = {"capture": capture_stage.Config(manifest=capture.path),
               "fit": MaterialFitConfig(materials=materials)}
    for result in run_pipeline(folder, configs, metrics=(capture.meters_per_unit, "Z")):
        print(f"{result['stage']:>11}: {result['status']}")
    return folder.interface


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("manifest", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--materials", type=int, default=None)
    args = parser.parse_args()
    print(f"asset: {reconstruct(args.manifest, args.out, args.materials)}")
