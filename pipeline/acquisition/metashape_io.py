"""Agisoft Metashape camera XML in and out of capture manifest v1 (``svbrdf import metashape``).

Metashape's frame camera (its manual, appendix "Camera models") looks along +z with +y down,
as COLMAP and manifest v1 do, and projects (x, y = X/Z, Y/Z, r^2 = x^2 + y^2)::

    x' = x (1 + K1 r^2 + K2 r^4 + K3 r^6 + K4 r^8) + P1 (r^2 + 2 x^2) + 2 P2 x y
    y' = y (1 + K1 r^2 + ...) + P2 (r^2 + 2 y^2) + 2 P1 x y
    u = w / 2 + cx + x' (f + B1) + y' B2
    v = h / 2 + cy + y' f

so ``fx = f + B1``, ``fy = f``, the manifest's ``cx`` is ``w / 2 + cx`` (the offset from the
image centre is the convention of format 1.4 and later; the pixel grid's corner is (0, 0) in
both, so there is no half-pixel shift), and OpenCV's ``p1, p2`` are Metashape's ``P2, P1``
(the tangential terms are named the other way round). ``K4``, ``B2`` (skew) and ``P3``/``P4``
have no place in manifest v1 and are refused by name when they are not zero.

Each camera's ``transform`` maps camera to chunk coordinates; the chunk's own ``transform``
(rotation, translation, scale) maps chunk to world coordinates, the mesh's frame when it was
exported from Metashape in world coordinates (else give ``mesh_from_world``). A camera in the
mesh frame is then rigid again after scaling camera coordinates (see :mod:`colmap_io`).
Disabled cameras and cameras without a transform (not aligned) are skipped and listed.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from .colmap_io import (CaptureImportError, ImportedCapture, _model_pose, _relative, build_manifest, similarity_matrix,
                        world_to_camera_in_mesh_frame)

#: Calibration terms manifest v1 cannot hold: refused when not zero.
UNSUPPORTED_TERMS = ("k4", "b2", "p3", "p4")
#: Image file suffixes tried for a camera label without one.
IMAGE_SUFFIXES = (".exr", ".tif", ".tiff", ".png", ".jpg", ".jpeg", ".hdr")


def _numbers(element, where: str, count: int) -> np.ndarray:
    try:
        values = np.array([float(x) for x in (element.text or "").split()])
    except ValueError as error:
        raise CaptureImportError(f"{where}: not numbers ({error})") from error
    if len(values) != count:
        raise CaptureImportError(f"{where}: {len(values)} numbers where {count} are expected")
    return values


def _calibration(sensor, where: str) -> dict:
    """A manifest camera's intrinsics (no pose) from a ``<sensor>``."""
    calibrations = sensor.findall("calibration")
    if not calibrations:
        raise CaptureImportError(f"{where}: no <calibration>")
    calibration = next((c for c in calibrations if c.get("class") == "adjusted"), calibrations[0])
    resolution = calibration.find("resolution")
    if resolution is None:
        resolution = sensor.find("resolution")
    if resolution is None:
        raise CaptureImportError(f"{where}: no <resolution>")
    width, height = int(resolution.get("width")), int(resolution.get("height"))
    term = {child.tag: float(child.text) for child in calibration if child.tag not in ("resolution",)}
    for name in UNSUPPORTED_TERMS:
        if term.get(name, 0.0) != 0.0:
            raise CaptureImportError(f"{where}: calibration term {name} = {term[name]} cannot be carried by "
                                     "manifest v1 (k1-k3, p1, p2, b1, f, cx, cy can)")
    if "f" not in term:
        raise CaptureImportError(f"{where}: calibration without <f>")
    out = {"width": width, "height": height, "fx": term["f"] + term.get("b1", 0.0), "fy": term["f"],
           "cx": 0.5 * width + term.get("cx", 0.0), "cy": 0.5 * height + term.get("cy", 0.0)}
    distortion = [term.get("k1", 0.0), term.get("k2", 0.0), term.get("p2", 0.0), term.get("p1", 0.0),
                  term.get("k3", 0.0)]
    if any(distortion):
        out["distortion"] = distortion
    return out


def chunk_matrix(chunk, where: str) -> np.ndarray:
    """The chunk's world_from_chunk similarity (4, 4); identity without a ``<transform>``."""
    transform = chunk.find("transform")
    matrix = np.eye(4)
    if transform is None:
        return matrix
    rotation = transform.find("rotation")
    translation = transform.find("translation")
    scale = transform.find("scale")
    r = np.eye(3) if rotation is None else _numbers(rotation, f"{where}: chunk rotation", 9).reshape(3, 3)
    s = 1.0 if scale is None else float(_numbers(scale, f"{where}: chunk scale", 1)[0])
    matrix[:3, :3] = s * r
    if translation is not None:
        matrix[:3, 3] = _numbers(translation, f"{where}: chunk translation", 3)
    return similarity_matrix(matrix)


def world_to_camera(camera_to_chunk: np.ndarray, mesh_from_chunk: np.ndarray) -> np.ndarray:
    """The manifest's ``world_to_camera`` (4, 4) of a camera given camera-to-chunk, in the mesh
    frame ``x_mesh = S x_chunk`` (S a similarity): the inverse pose, through the same similarity
    as a COLMAP model's (:func:`colmap_io.world_to_camera_in_mesh_frame`)."""
    return world_to_camera_in_mesh_frame(np.linalg.inv(camera_to_chunk), mesh_from_chunk)


def _image_for(label: str, images_dir: Path) -> Path | None:
    path = images_dir / label
    if path.is_file():
        return path
    return next((images_dir / f"{label}{suffix}" for suffix in IMAGE_SUFFIXES
                 if (images_dir / f"{label}{suffix}").is_file()), None)


def read_metashape(xml_path, images_dir, mesh, lights: dict, output: Path, name: str | None = None,
                   mesh_from_world=None, light_intensity=(1.0, 1.0, 1.0), color_space: str = "lin_rec709",
                   chunk_label: str | None = None) -> ImportedCapture:
    """A manifest v1 from a Metashape camera XML export (File > Export > Export Cameras).

    Parameters
    ----------
    xml_path : the cameras XML; images_dir : the photographs (camera labels are their names,
        with or without a suffix); mesh : PLY or OBJ in Metashape's world frame unless
        ``mesh_from_world`` (a similarity) is given.
    lights : {image file name or camera label: light object}, or ``{"*": light}``.
    chunk_label : which chunk when the file holds several (default: the first).

    Returns
    -------
    ImportedCapture.
    """
    xml_path, images_dir, output = Path(xml_path), Path(images_dir), Path(output)
    try:
        root = ET.parse(xml_path).getroot()
    except (OSError, ET.ParseError) as error:
        raise CaptureImportError(f"{xml_path}: not a readable Metashape camera XML ({error})") from error
    chunks = root.findall("chunk") if root.tag == "document" else [root] if root.tag == "chunk" else []
    if chunk_label is not None:
        chunks = [c for c in chunks if c.get("label") == chunk_label]
    if not chunks:
        raise CaptureImportError(f"{xml_path}: no <chunk>" + (f" labelled {chunk_label!r}" if chunk_label else ""))
    chunk = chunks[0]
    mesh_from_chunk = chunk_matrix(chunk, str(xml_path))
    if mesh_from_world is not None:
        mesh_from_chunk = similarity_matrix(mesh_from_world) @ mesh_from_chunk
    sensors = {s.get("id"): s for s in chunk.iter("sensor")}
    shots, skipped = [], []
    for camera in chunk.iter("camera"):
        label = camera.get("label", camera.get("id"))
        where = f"{xml_path}: camera {label}"
        if camera.get("enabled", "true").lower() in ("false", "0"):
            skipped.append((label, "disabled"))
            continue
        transform = camera.find("transform")
        if transform is None:
            skipped.append((label, "not aligned (no transform)"))
            continue
        sensor = sensors.get(camera.get("sensor_id"))
        if sensor is None:
            raise CaptureImportError(f"{where}: sensor {camera.get('sensor_id')} is not in <sensors>")
        intrinsics = _calibration(sensor, f"{xml_path}: sensor {sensor.get('id')} ({label})")
        camera_to_chunk = _numbers(transform, f"{where}: transform", 16).reshape(4, 4)
        path = _image_for(label, images_dir)
        if path is None:
            skipped.append((label, f"no image file {images_dir / label}[.ext]"))
            continue
        light = lights.get(path.name, lights.get(label, lights.get("*")))
        if light is None:
            skipped.append((label, "no light given for it"))
            continue
        pose = world_to_camera(camera_to_chunk, mesh_from_chunk)
        shots.append({"image": _relative(path, output.parent), "camera": {**intrinsics, "world_to_camera": pose.tolist()},
                      "light": light})
    return build_manifest(shots, skipped, xml_path, mesh, output, name, light_intensity, color_space)


def write_metashape(capture, path, world_from_chunk=None, chunk_label: str = "Chunk 1") -> Path:
    """Write a loaded capture's cameras as Metashape camera XML (format 1.5.0), one sensor per
    shot: the round trip of :func:`read_metashape`, with an optional chunk transform
    ``world_from_chunk`` (a similarity: the cameras are then stored in chunk coordinates)."""
    path = Path(path)
    world_from_chunk = np.eye(4) if world_from_chunk is None else similarity_matrix(world_from_chunk)
    scale = np.cbrt(np.linalg.det(world_from_chunk[:3, :3]))
    rotation, translation = world_from_chunk[:3, :3] / scale, world_from_chunk[:3, 3]
    document = ET.Element("document", version="1.5.0")
    chunk = ET.SubElement(document, "chunk", label=chunk_label, enabled="true")
    sensors = ET.SubElement(chunk, "sensors", next_id=str(len(capture.shots)))
    cameras = ET.SubElement(chunk, "cameras", next_id=str(len(capture.shots)), next_group_id="0")
    for index, shot in enumerate(capture.shots):
        c = shot.camera
        sensor = ET.SubElement(sensors, "sensor", id=str(index), label=f"sensor {index}", type="frame")
        ET.SubElement(sensor, "resolution", width=str(c.width), height=str(c.height))
        calibration = ET.SubElement(sensor, "calibration", type="frame", **{"class": "adjusted"})
        ET.SubElement(calibration, "resolution", width=str(c.width), height=str(c.height))
        k1, k2, p1, p2, k3 = (tuple(c.distortion) + (0.0,) * 5)[:5]
        terms = {"f": c.fy, "cx": c.cx - 0.5 * c.width, "cy": c.cy - 0.5 * c.height, "b1": c.fx - c.fy,
                 "k1": k1, "k2": k2, "k3": k3, "p1": p2, "p2": p1}
        for tag, value in terms.items():
            ET.SubElement(calibration, tag).text = repr(float(value))
        # camera_to_chunk: the inverse of the camera's pose in chunk coordinates (colmap_io's
        # model pose, the chunk playing the model)
        matrix = np.linalg.inv(_model_pose(np.asarray(c.world_to_camera, dtype=np.float64), world_from_chunk))
        camera = ET.SubElement(cameras, "camera", id=str(index), sensor_id=str(index), label=Path(shot.image).stem)
        ET.SubElement(camera, "transform").text = " ".join(repr(float(x)) for x in matrix.ravel())
    transform = ET.SubElement(chunk, "transform")
    ET.SubElement(transform, "rotation", locked="false").text = " ".join(repr(float(x)) for x in rotation.ravel())
    ET.SubElement(transform, "translation", locked="false").text = " ".join(repr(float(x)) for x in translation)
    ET.SubElement(transform, "scale", locked="false").text = repr(float(scale))
    ET.ElementTree(document).write(path, encoding="UTF-8", xml_declaration=True)
    return path
