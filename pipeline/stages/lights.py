"""Light calibration (seed section 3): override the lights of the rig from calibration images.

Reads the manifest's ``calibration`` extension (documented in ``docs/acquisition.md``)::

    "calibration": {
      "mirror_spheres": {"spheres": [{"centre": [x, y, z], "radius": r}, ...],
                         "images": [{"image": "calib/s0_a.exr", "shot": 0, "camera": {...}}, ...]},
      "grey_card": {"albedo": [0.18, 0.18, 0.18], "centre": [...], "normal": [...], "radius": 0.03,
                    "images": [{"image": "calib/card.exr", "shot": 0}], "shots": "all"}
    }

Mirror spheres: every image shows the highlights of one shot's light (``shot``) in the spheres;
the highlight rays of all images of a shot are intersected (:mod:`pipeline.acquisition.lights`)
and the shot's light position is overridden. Grey card: one intensity (per channel) is fitted
over the card pixels of every grey-card image (with positions calibrated first) and written to
the lights of ``shots`` (default all). An image entry without ``camera`` uses the shot's camera
(as the layers below define it, so refined poses count); a grey-card entry may give its own
``light`` instead of ``shot``.

Calibration images are decoded like the shots (manifest ``color_space`` and ``saturation``, into
the linear working space; a response recovered by the hdr stage when the colour space is
``"unknown"``). A calibration that fails its checks (too few rays, rays too far apart, a poor
grey-card fit) stops the stage with a message; nothing is written.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf

from ..configs import PositiveFloat, PositiveInt, check_config
from .. import imageio, usdio
from ..acquisition import lights as calib
from ..acquisition.hdr import Response
from ..manifest import Light, Checker, parse_camera, parse_light
from ..runner import StageError, file_digest

NAME = "lights"
VERSION = 1


class LightsError(StageError):
    """The lights stage cannot run: a bad option (raised when the config is built) or bad data."""


@dataclass(frozen=True)
class Config:
    enabled: bool = True
    """Run when the manifest has a ``calibration`` section (False: never)."""

    highlight_window: PositiveInt = 6
    """Half size (pixels) of the window around a highlight's peak used for its centroid."""

    max_ray_rms_mm: PositiveFloat = 2.0
    """Refuse a light position whose highlight rays pass further than this (RMS, millimetres)."""

    max_card_residual: PositiveFloat = 0.1
    """Refuse a grey-card fit whose relative RMS residual exceeds this (noise, glare, wrong card)."""

    max_position_change_mm: PositiveFloat = 200.0
    """Refuse a calibrated light position further than this from the manifest's (a wrong shot index)."""

    def __post_init__(self):
        check_config(self, LightsError, NAME)


# --------------------------------------------------------------------------- the manifest extension
@dataclass(frozen=True)
class CalibrationImage:
    """One calibration photograph: file, exposure, the shot it belongs to, optional own camera/light."""

    image: Path
    exposure: float
    shot: int | None
    camera: object | None
    light: Light | None


def _manifest_data(ctx) -> tuple[dict, Path]:
    prim = ctx.stage.GetPrimAtPath(usdio.pipeline_path(ctx.name, "capture"))
    if not prim:
        raise LightsError("lights: no capture layer; run `svbrdf ingest` first")
    path = Path(prim.GetAttribute("svbrdf:manifest").Get().path)
    return json.loads(path.read_text()), path


def _images(check: Checker, section: dict, where: str, folder: Path, shots: dict, allow_light: bool):
    items = section.get("images")
    if not isinstance(items, list) or not items:
        check.fail(f"{where}.images", "expected a non-empty list of {image, shot, camera?, exposure?}")
        return []
    out = []
    for k, item in enumerate(items):
        at = f"{where}.images[{k}]"
        if not isinstance(item, dict):
            check.fail(at, f"expected an object, got {item!r}")
            continue
        path = check.file(item.get("image"), f"{at}.image", folder, allow_outside=False) if "image" in item else check.require(item, "image", f"{at}.")
        exposure = check.number(item.get("exposure", 1.0), f"{at}.exposure", positive=True)
        shot = item.get("shot")
        if shot is not None and shot not in shots:
            check.fail(f"{at}.shot", f"no shot with index {shot!r} (shots: 0..{max(shots)})")
            continue
        camera = parse_camera(check, item["camera"], f"{at}.camera.") if "camera" in item else None
        light = parse_light(check, item["light"], f"{at}.light.", np.ones(3)) if allow_light and "light" in item else None
        if shot is None and (camera is None or (allow_light and light is None)):
            check.fail(at, "needs 'shot', or its own 'camera'" + (" and 'light'" if allow_light else ""))
            continue
        if not allow_light and shot is None:
            check.fail(f"{at}.shot", "missing: the shot whose light the highlights show")
            continue
        if isinstance(path, Path) and exposure is not None:
            out.append(CalibrationImage(path, exposure, shot, camera, light))
    return out


def parse_calibration(data: dict, manifest: Path, shots: dict) -> dict:
    """Validate the ``calibration`` section; every problem is reported at once, naming the key.

    Returns
    -------
    dict with optional ``spheres`` (list of (centre, radius)), ``sphere_images``, and ``card``
    (dict: albedo (3,), centre, normal, radius, images, shots).
    """
    check = Checker(manifest)
    section = data.get("calibration")
    result = {}
    if not isinstance(section, dict):
        raise LightsError(f"{manifest}: calibration: expected an object")
    folder = manifest.parent
    if "mirror_spheres" in section:
        mirror = section["mirror_spheres"]
        spheres = []
        for k, sphere in enumerate(mirror.get("spheres") or []):
            centre = check.vector(sphere.get("centre"), f"calibration.mirror_spheres.spheres[{k}].centre", 3)
            radius = check.number(sphere.get("radius"), f"calibration.mirror_spheres.spheres[{k}].radius", positive=True)
            if centre is not None and radius is not None:
                spheres.append((centre, radius))
        if not spheres:
            check.fail("calibration.mirror_spheres.spheres", "expected a non-empty list of {centre, radius}")
        result["spheres"] = spheres
        result["sphere_images"] = _images(check, mirror, "calibration.mirror_spheres", folder, shots, allow_light=False)
    if "grey_card" in section:
        card = section["grey_card"]
        where = "calibration.grey_card"
        albedo = card.get("albedo")
        albedo = check.vector([albedo] * 3 if isinstance(albedo, (int, float)) else albedo, f"{where}.albedo", 3)
        centre = check.vector(card.get("centre"), f"{where}.centre", 3)
        normal = check.vector(card.get("normal"), f"{where}.normal", 3)
        radius = check.number(card.get("radius"), f"{where}.radius", positive=True)
        targets = card.get("shots", "all")
        if targets == "all":
            targets = sorted(shots)
        elif not isinstance(targets, list) or any(t not in shots for t in targets):
            check.fail(f"{where}.shots", f"expected \"all\" or a list of shot indices, got {targets!r}")
        if albedo is not None and np.any(albedo <= 0):
            check.fail(f"{where}.albedo", "must be positive")
        result["card"] = {"albedo": albedo, "centre": centre, "normal": normal, "radius": radius, "shots": targets,
                          "images": _images(check, card, where, folder, shots, allow_light=True)}
    if check.problems:
        raise LightsError("\n".join(check.problems))
    return result


# --------------------------------------------------------------------------- the stage
def applies(ctx, config: Config) -> bool:
    if not config.enabled:
        return False
    data, _ = _manifest_data(ctx)
    return bool(data.get("calibration"))


def fingerprint(ctx, config: Config) -> str:
    """Digests of the calibration images (the manifest itself is in the capture's digest)."""
    data, manifest = _manifest_data(ctx)
    section = data.get("calibration") or {}
    files = [manifest.parent / item["image"] for part in section.values() if isinstance(part, dict)
             for item in part.get("images", []) if isinstance(item, dict) and "image" in item]
    return json.dumps([file_digest(path) if path.is_file() else f"missing:{path}" for path in files])


def _response(ctx) -> Response | None:
    prim = ctx.stage.GetPrimAtPath(usdio.pipeline_path(ctx.name, "hdr"))
    if prim and prim.GetAttribute(usdio.DATA_PREFIX + "response"):
        return Response(np.asarray(usdio.read_arrays(ctx.stage, prim.GetPath(), mmap=False)["response"]))
    return None


def _decode(item: CalibrationImage, data: dict, response: Response | None) -> tuple[np.ndarray, np.ndarray]:
    """Linear pixels divided by the exposure, and the clipped mask, of a calibration image."""
    colour, saturation = data["color_space"], data.get("saturation")
    try:
        if colour == "unknown":
            if response is None:
                raise LightsError(f"lights: {item.image}: color_space is 'unknown' and no response was recovered "
                                 "(run the hdr stage on bracketed shots, or give the manifest's color_space)")
            raw, info = imageio.read_raw(item.image)
            clipped = (raw >= imageio.saturation_level(info, saturation)).any(axis=2)
            return response.linearise(raw) / item.exposure, clipped
        pixels, clipped = imageio.read_linear(item.image, colour, saturation)
    except imageio.ImageError as error:
        raise LightsError(f"lights: {error}") from None
    return pixels / np.float32(item.exposure), clipped


def _calibrate_positions(parsed, shots, data, response, config: Config, metres: float) -> dict:
    """shot index -> (PositionFit, previous position) for every shot with mirror-sphere images."""
    groups = {}
    for item in parsed.get("sphere_images", []):
        groups.setdefault(item.shot, []).append(item)
    fits = {}
    for index, items in sorted(groups.items()):
        shot = shots[index]
        if shot.light.kind != "point":
            raise LightsError(f"lights: shot {index}: mirror spheres calibrate point lights; this light is directional")
        points, directions = [], []
        for item in items:
            image, _ = _decode(item, data, response)
            camera = item.camera or shot.camera
            for centre, radius in parsed["spheres"]:
                highlight = calib.find_highlight(image, camera, centre, radius, config.highlight_window)
                if highlight is not None:
                    points.append(highlight.point)
                    directions.append(highlight.direction)
        try:
            fit = calib.triangulate_rays(np.array(points).reshape(-1, 3), np.array(directions).reshape(-1, 3))
        except calib.CalibrationError as error:
            raise LightsError(f"lights: {shot.name}: {error} ({len(items)} mirror-sphere images)") from None
        if fit.rms_distance * metres * 1e3 > config.max_ray_rms_mm:
            raise LightsError(f"lights: {shot.name}: highlight rays miss the fitted light by {fit.rms_distance * metres * 1e3:.2f} mm "
                             f"RMS (> max_ray_rms_mm {config.max_ray_rms_mm}); check sphere centres/radii and the cameras")
        change = np.linalg.norm(fit.position - shot.light.position) * metres * 1e3
        if change > config.max_position_change_mm:
            raise LightsError(f"lights: {shot.name}: calibrated position is {change:.0f} mm from the manifest's "
                             f"(> max_position_change_mm {config.max_position_change_mm}); wrong 'shot' index?")
        fits[index] = (fit, shot.light.position.copy())
    return fits


def _calibrate_intensity(card, shots, positions, data, response, config: Config) -> calib.IntensityFit:
    observations = []
    for item in card["images"]:
        shot = shots.get(item.shot)
        camera = item.camera or shot.camera
        light = item.light or shot.light
        if item.light is None and item.shot in positions:
            light = Light("point", light.intensity, position=positions[item.shot])
        pixels, clipped = _decode(item, data, response)
        index, points = calib.card_pixels(camera, card["centre"], card["normal"], card["radius"])
        keep = ~clipped.ravel()[index]
        observations.append((pixels.reshape(-1, 3)[index[keep]], calib.card_shading(points[keep], card["normal"], light)))
    try:
        fit = calib.fit_intensity(observations, card["albedo"])
    except calib.CalibrationError as error:
        raise LightsError(f"lights: {error}") from None
    if fit.residual > config.max_card_residual:
        raise LightsError(f"lights: grey card fit residual {fit.residual:.3f} > max_card_residual {config.max_card_residual}: "
                         "check albedo, plane, radius (inside the card) and the light")
    return fit


def _set_intensity(prim, intensity: np.ndarray) -> None:
    """The capture stage's encoding: ``intensity`` = largest channel, ``color`` = the ratios."""
    peak = float(np.max(intensity))
    prim.GetAttribute("inputs:intensity").Set(peak)
    prim.GetAttribute("inputs:color").Set(Gf.Vec3f(*(intensity / peak if peak > 0 else np.ones(3))))


def run(ctx, config: Config) -> dict:
    data, manifest = _manifest_data(ctx)
    shots = {shot.index: shot for shot in usdio.read_shots(ctx.stage)}
    parsed = parse_calibration(data, manifest, shots)
    metres = ctx.metrics.meters_per_unit  # the composed stage's root layer carries no metrics
    response = _response(ctx)
    fits = _calibrate_positions(parsed, shots, data, response, config, metres)
    positions = {index: fit.position for index, (fit, _) in fits.items()}
    intensity = None
    if "card" in parsed:
        intensity = _calibrate_intensity(parsed["card"], shots, positions, data, response, config)
    # Every check passed: author.
    rig = usdio.rig_path(ctx.name)
    for index, position in positions.items():
        prim = ctx.stage.GetPrimAtPath(rig.AppendChild(shots[index].name).AppendChild("Light"))
        prim.GetAttribute("xformOp:translate").Set(Gf.Vec3d(*position))
    if intensity is not None:
        for index in parsed["card"]["shots"]:
            _set_intensity(ctx.stage.GetPrimAtPath(rig.AppendChild(shots[index].name).AppendChild("Light")),
                           intensity.intensity)
    record = {"positions": {shots[i].name: {"position": fit.position.tolist(), "previous": previous.tolist(),
                                            "rays": fit.rays, "rms_distance": fit.rms_distance}
                            for i, (fit, previous) in fits.items()}}
    figures = {"lights_positioned": len(fits)}
    if fits:
        figures["max_ray_rms_mm"] = max(f.rms_distance for f, _ in fits.values()) * metres * 1e3
        figures["max_position_change_mm"] = max(np.linalg.norm(f.position - p) for f, p in fits.values()) * metres * 1e3
    if intensity is not None:
        record["intensity"] = {"value": intensity.intensity.tolist(), "pixels": intensity.pixels,
                               "residual": intensity.residual, "shots": parsed["card"]["shots"]}
        figures.update({"lights_intensity_set": len(parsed["card"]["shots"]), "card_pixels": intensity.pixels,
                        "card_residual": intensity.residual, "intensity_r": float(intensity.intensity[0]),
                        "intensity_g": float(intensity.intensity[1]), "intensity_b": float(intensity.intensity[2])})
    out = ctx.output_dir()
    (out / "calibration.json").write_text(json.dumps(record, indent=1))
    prim = ctx.pipeline_prim()
    # Not an ``svbrdf:data:`` array (those are .npy files read by usdio.read_arrays).
    prim.CreateAttribute("svbrdf:calibrationRecord", Sdf.ValueTypeNames.Asset).Set(
        Sdf.AssetPath(ctx.asset_path(out / "calibration.json")))
    usdio.set_figures(prim, figures)
    return figures
