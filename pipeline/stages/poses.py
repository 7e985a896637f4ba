"""Pose refinement from the manifest's poses, in the mesh's frame: SIFT + pycolmap bundle
adjustment, or the mesh's silhouette against each photograph's mask when features are too few.

Opt-in: runs when ``Config.enabled`` is set or the manifest says ``"refine_poses": true``.
Reads each shot's working image (the merged HDR when the hdr stage ran), its mask, the cameras
and the mesh of the layers below. ``method="auto"`` runs
:func:`pipeline.acquisition.poses.refine_poses` and, when it finds too few feature matches (a
smooth, untextured object), :func:`pipeline.acquisition.silhouettes.refine_by_silhouettes`.
When every check passes it overrides each camera's ``xformOp:transform`` (and its lens
attributes when focal lengths are refined). A refinement that fails a check stops the stage
with every reason; nothing is written.
"""
from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pxr import Sdf

from ..configs import PositiveFloat, PositiveInt, Range, check_config
from .. import conventions, imageio, usdio
from ..acquisition import poses as refine
from ..acquisition import silhouettes
from ..runner import StageError

log = logging.getLogger("svbrdf")

NAME = "poses"
VERSION = 3  # 2: silhouettes; 3: the silhouettes' last fit classifies the target's boundary pixels

# Defaults live with the algorithm (pipeline/acquisition/poses.py); the Config documents them.
_OPTIONS, _LIMITS = refine.RefineOptions(), refine.Limits()
_SILHOUETTES = silhouettes.SilhouetteOptions()


class PosesError(StageError):
    """The poses stage cannot run: a bad option (raised when the config is built) or bad data."""


@dataclass(frozen=True)
class Config:
    enabled: bool = False
    """Refine poses even when the manifest does not ask for it (``"refine_poses": true``)."""

    method: Literal["auto", "features", "silhouettes"] = "auto"
    """"features": SIFT matches and bundle adjustment (textured objects). "silhouettes": each
    shot's pose alone, the mesh's outline fitted to the shot's mask (or, without one, to the lit
    region of its photograph). "auto": features, and silhouettes when the features are too few
    to refine anything (a smooth object of one colour)."""

    lit_fraction: Annotated[float, Range(gt=0, lt=1)] = _SILHOUETTES.lit_fraction
    """Silhouettes of a shot without a mask: its lit region is the pixels brighter than this
    fraction of the photograph's 99th percentile (the background must be dark)."""

    silhouette_iterations: PositiveInt = _SILHOUETTES.silhouette_iterations
    """Silhouettes: rounds of (extract the mesh's contour, fit the pose to the outline)."""

    silhouette_label_px: PositiveFloat = _SILHOUETTES.label_px
    """Silhouettes: how exactly a target's pixels are known to be object or background, as a
    distance to the true outline (pixels): the width of the last fit's probit loss on the
    boundary pixels (annealed from 20 times it). A mask drawn from the object's geometry at
    pixel centres is exact; a noisy matte wants ~0.3, though its pixels that disagree with the
    outline are fitted by least squares either way."""

    max_silhouette_px: PositiveFloat = 0.5
    """Silhouettes: refuse a shot whose refined outline stays further than this from the
    photograph's (RMS, pixels; a pixel-centre mask alone leaves ~0.15)."""

    max_silhouette_sigma_px: PositiveFloat = 1.0
    """Silhouettes: refuse a shot whose outline leaves its pose unconstrained: the standard
    deviation of its rotation (times the focal length) or of its camera centre (over the
    footprint of a pixel at the object) above this many pixels. A near-sphere seen against a
    lit region covering half its rim is the usual case."""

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


def check_silhouettes(result: silhouettes.SilhouetteRefinement, shots: list, distances: np.ndarray,
                      config: Config) -> list[str]:
    """Reasons to refuse a silhouette refinement (empty when it passes), one per shot and check."""
    problems = []
    for k, shot in enumerate(shots):
        camera = shot.camera
        footprint = distances[k] / camera.fx  # world units per pixel at the object
        rms, sigma_rotation = result.rms_after_px[k], np.radians(result.rotation_sigma_deg[k]) * camera.fx
        sigma_centre = result.centre_sigma[k] / footprint
        where = f"{shot.name} ({result.target[k]})"
        if not rms <= config.max_silhouette_px:
            problems.append(f"{where}: the mesh's outline stays {rms:.2f} px (RMS) from the photograph's "
                            f"(max_silhouette_px {config.max_silhouette_px})")
        if not max(sigma_rotation, sigma_centre) <= config.max_silhouette_sigma_px:
            problems.append(f"{where}: the outline leaves the pose unconstrained (standard deviation "
                            f"{sigma_rotation:.2f} px in rotation, {sigma_centre:.2f} px in position; "
                            f"max_silhouette_sigma_px {config.max_silhouette_sigma_px}); give the shot a mask")
    names = [f"{shot.name} ({target})" for shot, target in zip(shots, result.target)]
    return problems + refine.pose_change_problems(names, result.rotation_change_deg, result.centre_change,
                                                  distances, _limits(config))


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
        masks = [imageio.read_mask(shot.mask) if shot.mask is not None else None for shot in shots]
    except imageio.ImageError as error:
        raise PosesError(f"poses: {error}") from None
    centroid = mesh.vertices.mean(axis=0)
    distances = np.array([np.linalg.norm(camera.centre - centroid) for camera in cameras])
    feature_error = None
    if config.method != "silhouettes":
        try:
            result = refine.refine_poses(images, cameras, mesh.vertices, mesh.faces, _options(config), masks)
        except refine.PoseError as error:
            if config.method == "features":
                raise PosesError(f"poses: {error}; nothing written") from None
            feature_error = str(error)
            log.warning("poses: features: %s; refining by silhouettes", error)
        else:
            return _apply_features(ctx, config, shots, result, distances)
    return _apply_silhouettes(ctx, config, shots, images, masks, mesh, distances, feature_error)


def _apply_features(ctx, config: Config, shots: list, result: refine.Refinement, distances: np.ndarray) -> dict:
    problems = refine.check_refinement(result, [s.name for s in shots], distances, _limits(config))
    if problems:
        raise PosesError("poses: refinement refused, nothing written:\n  " + "\n  ".join(problems))
    for shot, world_to_camera, focal in zip(shots, result.world_to_camera, result.focal):
        _author(ctx, shot, world_to_camera, focal, config.refine_focal)
    report = {shot.name: {"rotation_change_deg": float(a), "centre_change": float(c), "observations": int(o),
                          "focal": list(f), "world_to_camera": w.tolist()}
              for shot, a, c, o, f, w in zip(shots, result.rotation_change_deg, result.centre_change,
                                              result.observations, result.focal, result.world_to_camera)}
    figures = {"method": "features", "reprojection_before_px": result.reprojection_before,
               "reprojection_after_px": result.reprojection_after,
               "points": result.points, "min_observations": int(result.observations.min()),
               "surface_rms_px": result.surface_rms / result.footprint, "scale_vs_initial": result.scale_vs_initial,
               "max_rotation_change_deg": float(result.rotation_change_deg.max()),
               "max_centre_change": float(result.centre_change.max()),
               "mean_centre_change": float(result.centre_change.mean())}
    return _record(ctx, report, figures)


def _apply_silhouettes(ctx, config: Config, shots: list, images: list, masks: list, mesh, distances: np.ndarray,
                       feature_error: str | None) -> dict:
    from ..progress import progress

    options = silhouettes.SilhouetteOptions(lit_fraction=config.lit_fraction,
                                            silhouette_iterations=config.silhouette_iterations,
                                            label_px=config.silhouette_label_px)
    with progress(len(shots), "poses: silhouettes") as bar:
        result = silhouettes.refine_by_silhouettes(images, masks, [s.camera for s in shots], [s.light for s in shots],
                                                   mesh.vertices, mesh.faces, options, progress=lambda: bar.update(1))
    problems = check_silhouettes(result, shots, distances, config)
    if problems:
        head = f"features: {feature_error}; " if feature_error else ""
        raise PosesError(f"poses: {head}silhouette refinement refused, nothing written:\n  " + "\n  ".join(problems))
    for shot, world_to_camera in zip(shots, result.world_to_camera):
        _author(ctx, shot, world_to_camera, None, False)
    report = {shot.name: {"rotation_change_deg": float(result.rotation_change_deg[k]),
                          "centre_change": float(result.centre_change[k]), "target": result.target[k],
                          "outline_rms_before_px": float(result.rms_before_px[k]),
                          "outline_rms_after_px": float(result.rms_after_px[k]),
                          "contour_points": int(result.contour_points[k]),
                          "rotation_sigma_deg": float(result.rotation_sigma_deg[k]),
                          "centre_sigma": float(result.centre_sigma[k]),
                          "world_to_camera": result.world_to_camera[k].tolist()}
              for k, shot in enumerate(shots)}
    figures = {"method": "silhouettes", "features": feature_error or "not tried",
               "outline_rms_before_px": float(np.mean(result.rms_before_px)),
               "outline_rms_after_px": float(np.mean(result.rms_after_px)),
               "masked_shots": int(sum(target == "mask" for target in result.target)),
               "max_rotation_sigma_deg": float(result.rotation_sigma_deg.max()),
               "max_centre_sigma": float(result.centre_sigma.max()),
               "max_rotation_change_deg": float(result.rotation_change_deg.max()),
               "max_centre_change": float(result.centre_change.max()),
               "mean_centre_change": float(result.centre_change.mean())}
    return _record(ctx, report, figures)


def _record(ctx, report: dict, figures: dict) -> dict:
    out = ctx.output_dir()
    (out / "refinement.json").write_text(json.dumps(report, indent=1))
    prim = ctx.pipeline_prim()
    prim.CreateAttribute("svbrdf:refinementRecord", Sdf.ValueTypeNames.Asset).Set(
        Sdf.AssetPath(ctx.asset_path(out / "refinement.json")))
    usdio.set_figures(prim, figures)
    return figures
