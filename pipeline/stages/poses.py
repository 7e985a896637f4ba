"""Pose refinement: SIFT + pycolmap bundle adjustment from the manifest's poses, in the mesh's frame.

Opt-in: runs when ``Config.enabled`` is set or the manifest says ``"refine_poses": true``.
Reads each shot's working image (the merged HDR when the hdr stage ran), the cameras and the
mesh of the layers below, runs :func:`pipeline.acquisition.poses.refine_poses` and, when every
check of :func:`pipeline.acquisition.poses.check_refinement` passes, overrides each camera's
``xformOp:transform`` (and its lens attributes when focal lengths are refined). A refinement
that fails a check stops the stage with every reason; nothing is written.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Annotated
from pathlib import Path

import numpy as np
from pxr import Sdf

from ..configs import PositiveFloat, PositiveInt, Range, check_config
from .. import conventions, imageio, usdio
from ..acquisition import poses as refine
from ..runner import StageError

NAME = "poses"
VERSION = 1

# Defaults live with the algorithm (pipeline/acquisition/poses.py); the Config documents them.
_OPTIONS, _LIMITS = refine.RefineOptions(), refine.Limits()


class PosesError(StageError):
    """The poses stage cannot run: a bad option (raised when the config is built) or bad data."""


@dataclass(frozen=True)
class Config:
    enabled: bool = False
    """Refine poses even when the manifest does not ask for it (``"refine_poses": true``)."""

    refine_focal: bool = _OPTIONS.refine_focal
    """Also refine each camera's focal length (fx and fy by one factor; principal point fixed)."""

    max_features: PositiveInt = _OPTIONS.max_features
    """SIFT features per image."""

    ratio: Annotated[float, Range(gt=0, le=1)] = _OPTIONS.ratio
    """Lowe's ratio test threshold for descriptor matches."""

    min_pair_matches: PositiveInt = _OPTIONS.min_pair_matches
    """A pair of shots needs this many verified matches to contribute."""

    ransac_px: PositiveFloat = _OPTIONS.ransac_px
    """Essential-matrix RANSAC inlier threshold (pixels)."""

    triangulation_gate_px: PositiveFloat = _OPTIONS.triangulation_gate_px
    """Tracks reprojecting worse than this with the initial poses are dropped (pixels)."""

    outlier_px: PositiveFloat = _OPTIONS.outlier_px
    """Observations worse than this after the first bundle adjustment are dropped (pixels)."""

    max_reprojection_px: PositiveFloat = _LIMITS.max_reprojection_px
    """Refuse a refinement whose RMS reprojection error stays above this (pixels)."""

    min_observations: PositiveInt = _LIMITS.min_observations
    """Refuse when a shot keeps fewer feature observations than this."""

    max_surface_px: PositiveFloat = _LIMITS.max_surface_px
    """Refuse when the refined points lie further than this off the mesh (RMS, in pixel footprints)."""

    max_scale_change: PositiveFloat = _LIMITS.max_scale_change
    """Refuse when the refined rig is scaled by more than this against the initial one."""

    max_rotation_change_deg: PositiveFloat = _LIMITS.max_rotation_change_deg
    """Refuse when a camera turns by more than this (the initial poses are meant to be close)."""

    max_centre_change_fraction: PositiveFloat = _LIMITS.max_centre_change_fraction
    """Refuse when a camera moves by more than this fraction of its distance to the object."""

    def __post_init__(self):
        check_config(self, PosesError, NAME)


def _manifest_asks(ctx) -> bool:
    prim = ctx.stage.GetPrimAtPath(usdio.pipeline_path(ctx.name, "capture"))
    if not prim:
        return False
    path = Path(prim.GetAttribute("svbrdf:manifest").Get().path)
    return bool(json.loads(path.read_text()).get("refine_poses", False))


def applies(ctx, config: Config) -> bool:
    return config.enabled or _manifest_asks(ctx)


def _subset(cls, config: Config):
    """``cls`` (RefineOptions or Limits) from the Config fields of the same names."""
    return cls(**{f.name: getattr(config, f.name) for f in dataclasses.fields(cls) if hasattr(config, f.name)})


def _options(config: Config) -> refine.RefineOptions:
    return _subset(refine.RefineOptions, config)


def _limits(config: Config) -> refine.Limits:
    return _subset(refine.Limits, config)


def _author(ctx, shot, world_to_camera: np.ndarray, focal, refine_focal: bool) -> None:
    prim = ctx.stage.GetPrimAtPath(usdio.rig_path(ctx.name).AppendChild(shot.name))
    prim.GetAttribute("xformOp:transform").Set(usdio.to_gf_matrix(conventions.usd_camera_to_world(world_to_camera)))
    if refine_focal:
        camera = shot.camera
        lens = conventions.usd_camera_lens(focal[0], focal[1], camera.cx, camera.cy, camera.width, camera.height)
        for name, value in lens.items():
            prim.GetAttribute(name).Set(value)


def run(ctx, config: Config) -> dict:
    stage = ctx.stage
    shots = usdio.read_shots(stage)
    if len(shots) < 2:
        raise PosesError("poses: pose refinement needs at least two shots")
    settings = usdio.capture_settings(stage)
    if settings["color_space"] == "unknown":
        raise PosesError("poses: the images' colour space is 'unknown'; run the hdr stage first")
    images = []
    for shot in shots:
        if shot.image is None:
            raise PosesError(f"poses: {shot.name} has brackets but no merged image; run the hdr stage first")
        try:
            images.append(imageio.read_linear(shot.image, settings["color_space"], settings["saturation"])[0])
        except imageio.ImageError as error:
            raise PosesError(f"poses: {shot.name}: {error}") from None
    mesh = usdio.read_mesh(stage)
    cameras = [shot.camera for shot in shots]
    try:
        result = refine.refine_poses(images, cameras, mesh.vertices, mesh.faces, _options(config))
    except refine.PoseError as error:
        raise PosesError(f"poses: {error}; nothing written") from None
    centroid = mesh.vertices.mean(axis=0)
    distances = np.array([np.linalg.norm(camera.centre - centroid) for camera in cameras])
    problems = refine.check_refinement(result, [s.name for s in shots], distances, _limits(config))
    if problems:
        raise PosesError("poses: refinement refused, nothing written:\n  " + "\n  ".join(problems))
    for shot, world_to_camera, focal in zip(shots, result.world_to_camera, result.focal):
        _author(ctx, shot, world_to_camera, focal, config.refine_focal)
    report = {shot.name: {"rotation_change_deg": float(a), "centre_change": float(c), "observations": int(o),
                          "focal": list(f), "world_to_camera": w.tolist()}
              for shot, a, c, o, f, w in zip(shots, result.rotation_change_deg, result.centre_change,
                                              result.observations, result.focal, result.world_to_camera)}
    out = ctx.output_dir()
    (out / "refinement.json").write_text(json.dumps(report, indent=1))
    prim = ctx.pipeline_prim()
    prim.CreateAttribute("svbrdf:refinementRecord", Sdf.ValueTypeNames.Asset).Set(
        Sdf.AssetPath(ctx.asset_path(out / "refinement.json")))
    figures = {"reprojection_before_px": result.reprojection_before, "reprojection_after_px": result.reprojection_after,
               "points": result.points, "min_observations": int(result.observations.min()),
               "surface_rms_px": result.surface_rms / result.footprint, "scale_vs_initial": result.scale_vs_initial,
               "max_rotation_change_deg": float(result.rotation_change_deg.max()),
               "max_centre_change": float(result.centre_change.max()),
               "mean_centre_change": float(result.centre_change.mean())}
    usdio.set_figures(prim, figures)
    return figures
