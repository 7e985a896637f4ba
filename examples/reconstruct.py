"""Reconstruct a capture: manifest v1 in, USD asset with a spatially varying BRDF out.

    python examples/reconstruct.py CAPTURE.json OUT [--materials N] [--preset seed|sparse|lightstage]

The same as ``svbrdf run CAPTURE.json -o OUT``, from Python: :func:`pipeline.reconstruct` runs
every stage, in order, each skipped when up to date. Any stage's options can be given, as a
config or a dict of fields (``fit={"materials": 3, "projection": "texture"}``).
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

import pipeline


def print_stage(result: dict) -> None:
    print(f"{result['stage']:>11}: {result['status']}")


def reconstruct(manifest: Path, out: Path, materials: int | None = None, preset: str | None = None) -> Path:
    """Run the whole pipeline; returns the asset's USD file (``OUT/<name>/<name>.usda``)."""
    return pipeline.reconstruct(manifest, out, preset=preset, on_result=print_stage,
                                fit={"materials": materials})


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("manifest", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--materials", type=int, default=None)
    parser.add_argument("--preset", default=None)
    args = parser.parse_args()
    print(f"asset: {reconstruct(args.manifest, args.out, args.materials, args.preset)}")
