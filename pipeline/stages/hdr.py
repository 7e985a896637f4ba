"""HDR assembly: every bracketed shot becomes one linear float EXR (Debevec & Malik 1997).

Brackets are decoded from the manifest's colour space with OCIO (or with a response recovered
from the brackets when the colour space is ``"unknown"`` or ``recover_response`` is set), divided
by their exposure and merged with hat weights (:mod:`pipeline.acquisition.hdr`).

What the layer overrides (later stages read it through :func:`pipeline.usdio.read_shots` and
:func:`pipeline.usdio.capture_settings`):

- each camera's ``svbrdf:image`` -> ``./data/hdr/shot_NNN.exr`` and ``svbrdf:exposure`` -> 1;
- the rig's ``svbrdf:colorSpace`` -> the working space and ``svbrdf:saturation`` -> 0 (none).

Because the rig's colour space is one value for every shot, a capture that mixes bracketed and
single-image shots gets *all* its shots written in the working space (a single image is decoded
and divided by its exposure: a one-bracket merge). Pixels clipped in every bracket are written
as ``+inf``: :func:`pipeline.imageio.read_linear` reports non-finite pixels as clipped, so the
lumitexel stage drops them exactly as it drops clipped pixels of a single photograph.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import numpy as np
from pxr import Sdf

from ..configs import NonNegativeFloat, PositiveInt, Range, check_config
from .. import imageio, usdio
from ..acquisition import hdr
from ..manifest import Bracket
from ..runner import StageError

NAME = "hdr"
VERSION = 1


class HdrStageError(StageError):
    """The hdr stage cannot run: a bad option (raised when the config is built) or bad data."""


@dataclass(frozen=True)
class Config:
    working_space: str = imageio.WORKING_SPACE
    """OCIO colour space of the merged images (linear): ``lin_rec709`` (default) or ``acescg``."""

    recover_response: bool = False
    """Recover the camera response from the brackets (Debevec-Malik) even when the manifest's
    colour space is known. Always done for ``color_space: "unknown"``."""

    low: Annotated[float, Range(ge=0, lt=0.5)] = 0.02
    """Near-black code level (file units, 0..1): codes at or below it get no weight."""

    response_samples: PositiveInt = 300
    """Pixels per shot sampled for response recovery (stratified over brightness)."""

    response_smoothness: NonNegativeFloat = 100.0
    """Debevec-Malik lambda: weight of the response curve's second differences."""

    response_levels: Annotated[int, Range(ge=2)] = 256
    """Code levels of a recovered response (16-bit files are binned to it)."""

    seed: int = 0
    """Seed of the pixel sampling for response recovery (same input, same bytes)."""

    def __post_init__(self):
        check_config(self, HdrStageError, NAME)


def applies(ctx, config: Config) -> bool:
    """Only captures with at least one bracketed shot need merging."""
    return any(shot.brackets for shot in usdio.read_shots(ctx.stage))


def _check_config(config: Config) -> None:
    if not imageio.colour_space_known(config.working_space):
        raise HdrStageError(f"hdr: working_space {config.working_space!r} is not an OCIO colour space of {imageio.OCIO_CONFIG}")


def _recover(shots, config: Config) -> hdr.Response:
    """One response for the capture (one camera), from samples of every bracketed shot."""
    rng = np.random.default_rng(config.seed)
    samples = [hdr.response_samples_from_files(shot.brackets, config.response_samples, rng)
               for shot in shots if len(shot.brackets) > 1]
    if not samples:
        raise HdrStageError("hdr: response recovery needs shots with two or more brackets; none has")
    try:
        return hdr.recover_response(samples, config.response_levels, config.response_smoothness, config.low, 1.0)
    except hdr.HdrError as error:
        raise HdrStageError(f"hdr: {error}") from None


def run(ctx, config: Config) -> dict:
    _check_config(config)
    stage = ctx.stage
    shots = usdio.read_shots(stage)
    settings = usdio.capture_settings(stage)
    colour_space = settings["color_space"]
    recover = config.recover_response or colour_space == "unknown"
    response = _recover(shots, config) if recover else None
    out = ctx.output_dir()
    rig = usdio.rig_path(ctx.name)
    clipped = underexposed = pixels = 0
    stops = []
    for shot in shots:
        brackets = shot.brackets or (Bracket(shot.image, shot.exposure),)
        try:
            merged = hdr.merge_files(brackets, colour_space, settings["saturation"], config.working_space,
                                     config.low, response)
        except (hdr.HdrError, imageio.ImageError) as error:
            raise HdrStageError(f"hdr: {shot.name}: {error}") from None
        radiance = merged.radiance.copy()
        radiance[merged.clipped] = np.inf
        path = imageio.write_image(out / f"{shot.name}.exr", radiance, dtype="float")
        prim = stage.GetPrimAtPath(rig.AppendChild(shot.name))
        prim.CreateAttribute("svbrdf:image", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(ctx.asset_path(path)))
        prim.CreateAttribute("svbrdf:exposure", Sdf.ValueTypeNames.Double).Set(1.0)
        clipped += int(merged.clipped.sum())
        underexposed += int(merged.underexposed.sum())
        pixels += merged.clipped.size
        stops.append(hdr.dynamic_range_stops(merged.radiance, ~merged.clipped))
    rig_prim = stage.GetPrimAtPath(rig)
    rig_prim.CreateAttribute("svbrdf:colorSpace", Sdf.ValueTypeNames.Token).Set(config.working_space)
    rig_prim.CreateAttribute("svbrdf:saturation", Sdf.ValueTypeNames.Double).Set(0.0)
    record = ctx.pipeline_prim()
    if response is not None:
        np.save(out / "response.npy", response.log_inverse)
        usdio.set_data_paths(record, {"response": ctx.asset_path(out / "response.npy")})
    figures = {"merged_shots": sum(bool(s.brackets) for s in shots), "shots_written": len(shots),
               "response": "recovered" if recover else f"ocio:{colour_space}",
               "working_space": config.working_space,
               "clipped_fraction": clipped / max(pixels, 1),
               "underexposed_fraction": underexposed / max(pixels, 1),
               "median_dynamic_range_stops": float(np.median(stops)) if stops else 0.0}
    usdio.set_figures(record, figures)
    return figures
