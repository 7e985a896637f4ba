"""Relight an asset under a new camera and light, as a DCC would: read the USD, render.

    python examples/relight.py ASSET.usda OUT.exr --eye 0.5,0.2,0.3 --light 0.3,-0.4,0.5 [--size 256]

The camera looks from ``--eye`` at the asset's centre; the point light sits at ``--light``.
Writes a linear EXR and a display PNG next to it.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import pipeline  # noqa: F401
from pipeline.imageio import convert_colour, write_image
from pipeline.manifest import Camera, Light
from pipeline.render.asset import load_asset
from pipeline.render.renderer import render
from pipeline.synth import look_at


def relight(asset_path: Path, out: Path, eye, light_position, size: int = 256,
            intensity=(0.3, 0.3, 0.3), field_of_view_deg: float = 30.0) -> np.ndarray:
    """Render the asset from ``eye`` lit by a point light; returns the ``(size, size, 3)`` image."""
    asset = load_asset(asset_path)
    centre = 0.5 * (asset.vertices.min(axis=0) + asset.vertices.max(axis=0))
    focal = 0.5 * size / np.tan(np.radians(field_of_view_deg) / 2)
    camera = Camera(size, size, focal, focal, size / 2, size / 2, look_at(np.asarray(eye, float), centre))
    light = Light("point", np.asarray(intensity, float), position=np.asarray(light_position, float))
    image = render(asset, camera, light, supersampling=2).image
    write_image(out, image, "float")
    display = np.clip(convert_colour(image / max(np.percentile(image, 99.5), 1e-8), "lin_rec709", "srgb_tx"), 0, 1)
    write_image(Path(out).with_suffix(".png"), np.round(display * 255).astype(np.uint8), "uint8")
    return image


def _vector(text: str) -> np.ndarray:
    return np.array([float(x) for x in text.split(",")])


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("asset", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--eye", type=_vector, required=True, help="camera position x,y,z")
    parser.add_argument("--light", type=_vector, required=True, help="point light position x,y,z")
    parser.add_argument("--size", type=int, default=256)
    args = parser.parse_args()
    relight(args.asset, args.out, args.eye, args.light, args.size)
    print(f"wrote {args.out} and {args.out.with_suffix('.png')}")
