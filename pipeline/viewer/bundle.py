"""An asset -> the files the browser viewer reads (``svbrdf view --static OUT_DIR``).

The page cannot decode a 16-bit PNG exactly (browsers hand images to WebGL as 8 bits) nor an
OpenEXR file, so the bundle holds *browser-friendly copies* of the values the USD asset's files
carry, as raw little-endian arrays, plus ``scene.json`` that describes them:

``mesh.bin``
    float32, per triangle corner (non-indexed): positions ``(nf*3, 3)`` in world space (the mesh
    prims' local-to-world transform applied), then unit shading normals ``(nf*3, 3)``, then USD
    ``st`` ``(nf*3, 2)``.
``index.bin``
    uint16 ``(h, w)``, row 0 at the top of the image (USD ``t`` = 1): the index texture exactly.
``weights.bin``
    float32 ``(L, h, w, 4)``, ``L = ceil(B / 4)`` layers of 4 basis weights. Texel (r, c) holds
    the weights of *its own* cluster's weight texture, ``W[index[r, c]][r, c]``: the only ones
    :meth:`pipeline.render.asset.LafortuneAsset.blend` ever reads there (each of a point's 2x2
    corner texels contributes its own cluster's BRDF with its own weights), so one packed
    texture replaces C textures exactly. Texels of no cluster (gutters) hold the sum of the
    clusters' textures there, i.e. the one cluster whose gutter reaches them
    (``ambiguous_texels`` in ``scene.json`` counts texels where two clusters' gutters overlap;
    there the page reads their sum).
``preview_<input>.bin``
    float32 ``(h, w, c)``: the UsdPreviewSurface fallback's textures (or a constant in
    ``scene.json``), for the page's fallback view.

``scene.json`` also carries the basis table ``(C, B, 3, P)`` (from the schema attributes, as
:func:`pipeline.render.asset.load_asset` reads it), the cluster palette of the report, the
object's bounding sphere, and the shots to jump to: the capture rig's cameras and lights (when the
asset's stage has the rig variant) and those of ``--shots`` manifests.
"""
from __future__ import annotations

import json
import math
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..render.asset import AssetError, LafortuneAsset, PreviewAsset, load_asset, load_preview

#: The bundle format (``scene.json["format"]``).
FORMAT = "svbrdf-viewer/1"
#: The page's own files, copied into every bundle.
STATIC = Path(__file__).resolve().parent / "static"
PAGE_FILES = ("index.html", "viewer.js")


@dataclass
class ViewShot:
    """A camera and light the page can jump to.

    Attributes
    ----------
    label : shown in the page's camera list.
    camera : a :class:`pipeline.manifest.Camera`.
    light : a :class:`pipeline.manifest.Light`.
    exposure : the photograph's exposure (pixel value = radiance * exposure).
    """

    label: str
    camera: object
    light: object
    exposure: float = 1.0


def shots_from_manifest(path: str | Path, label: str | None = None) -> list[ViewShot]:
    """The shots of a manifest v1 (e.g. ``heldout.json``) as :class:`ViewShot`."""
    from ..manifest import load_manifest

    capture = load_manifest(path, check_images=False)
    label = label or Path(path).stem
    return [ViewShot(f"{label} {shot.index}", shot.camera, shot.light, float(shot.exposure)) for shot in capture.shots]


def shots_from_rig(stage) -> list[ViewShot]:
    """The capture rig's shots of an asset's ``Usd.Stage`` (none when it has no rig); switches
    the rig variant on in the stage's session layer."""
    from .. import usdio

    try:
        stage = usdio.select_rig(stage, on=True)
        shots = usdio.read_shots(stage)
    except (FileNotFoundError, ValueError):
        return []
    return [ViewShot(f"capture {shot.index}", shot.camera, shot.light, float(shot.exposure)) for shot in shots]


# --------------------------------------------------------------------------- the arrays
def packed_weights(asset: LafortuneAsset) -> tuple[np.ndarray, int]:
    """Every texel's own cluster's basis weights in one array (module docstring).

    Returns
    -------
    weights : (L, h, w, 4) float32, ``L = ceil(B / 4)``; basis b in layer b // 4, channel b % 4.
    ambiguous : int, texels of no cluster where two or more clusters' weight textures are non-zero.
    """
    height, width = asset.index.shape
    bases = asset.basis_count
    packed = np.zeros((height, width, 4 * math.ceil(bases / 4)), dtype=np.float32)
    index = asset.index
    empty = (index < 0) | (index >= asset.cluster_count)
    nonzero_gutters = np.zeros((height, width), dtype=np.int32)
    for cluster, texture in enumerate(asset.weights):
        own = index == cluster
        packed[own, :bases] = texture[own]
        gutter = empty & np.any(texture != 0, axis=2)
        packed[gutter, :bases] += texture[gutter]
        nonzero_gutters += gutter
    layers = packed.reshape(height, width, -1, 4).transpose(2, 0, 1, 3)
    return np.ascontiguousarray(layers), int((nonzero_gutters > 1).sum())


def mesh_arrays(asset) -> np.ndarray:
    """Positions, normals and st per triangle corner, concatenated as float32 (module docstring)."""
    corners = asset.vertices[asset.faces].reshape(-1, 3)
    return np.concatenate([corners.astype(np.float32).ravel(),
                           asset.corner_normals.reshape(-1, 3).astype(np.float32).ravel(),
                           asset.corner_st.reshape(-1, 2).astype(np.float32).ravel()])


def bounding_sphere(vertices: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre of the bounding box and the radius that holds every vertex."""
    centre = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
    return centre, float(np.linalg.norm(vertices - centre, axis=1).max())


def _camera_json(camera) -> dict:
    return {"width": int(camera.width), "height": int(camera.height), "fx": float(camera.fx), "fy": float(camera.fy),
            "cx": float(camera.cx), "cy": float(camera.cy),
            "world_to_camera": np.asarray(camera.world_to_camera, dtype=np.float64).tolist(),
            "distortion": [float(k) for k in camera.distortion]}


def _light_json(light) -> dict:
    entry = {"kind": light.kind, "intensity": np.asarray(light.intensity, dtype=np.float64).tolist()}
    if light.kind == "point":
        entry["position"] = np.asarray(light.position, dtype=np.float64).tolist()
    else:
        entry["direction"] = np.asarray(light.direction, dtype=np.float64).tolist()
    return entry


def _preview_json(preview: PreviewAsset | None, write) -> dict | None:
    """The fallback's inputs: a file per texture, a value per constant (None: no fallback)."""
    if preview is None:
        return None
    inputs = {}
    for name, value in preview.inputs.items():
        value = np.asarray(value, dtype=np.float32)
        if value.ndim == 3:
            file_name = f"preview_{name}.bin"
            write(file_name, value)
            inputs[name] = {"file": file_name, "height": value.shape[0], "width": value.shape[1],
                            "channels": value.shape[2]}
        else:
            inputs[name] = {"value": value.tolist()}
    return inputs


# --------------------------------------------------------------------------- the bundle
def write_bundle(asset_path: str | Path, out_dir: str | Path, shots: list[ViewShot] = ()) -> Path:
    """Write the viewer's files for an asset; returns ``out_dir / "index.html"``.

    Parameters
    ----------
    asset_path : the asset's USD file (its interface file also gives the capture rig's shots).
    out_dir : the folder to write (created; the viewer's files in it are replaced, each through a
        temporary file, ``scene.json`` last, so a page never reads a half-written bundle).
    shots : more cameras and lights to jump to (e.g. :func:`shots_from_manifest` of held-out shots).

    Raises
    ------
    AssetError when the asset breaks the schema contract (the reader's message).
    """
    from pxr import UsdGeom

    from ..render.asset import open_stage
    from ..report import PALETTE

    asset_path = Path(asset_path)
    stage = open_stage(asset_path)
    asset = load_asset(stage)
    try:
        preview = load_preview(stage)
    except AssetError:  # another writer's asset without the fallback network: the toggle is off
        preview = None
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    def write(file_name: str, array: np.ndarray) -> None:
        temporary = out_dir / f".{file_name}.tmp"
        np.ascontiguousarray(array).astype(array.dtype.newbyteorder("<"), copy=False).tofile(temporary)
        temporary.replace(out_dir / file_name)

    write("mesh.bin", mesh_arrays(asset))
    if int(asset.index.max()) > 65535 or int(asset.index.min()) < 0:
        raise AssetError(f"{asset_path}: index ids outside 0..65535 cannot be shown exactly")
    write("index.bin", asset.index.astype(np.uint16))
    weights, ambiguous = packed_weights(asset)
    write("weights.bin", weights)
    centre, radius = bounding_sphere(asset.vertices)
    up_axis = str(UsdGeom.GetStageUpAxis(stage))
    all_shots = shots_from_rig(stage) + list(shots)  # last: the rig variant changes the stage
    height, width = asset.index.shape
    scene = {
        "format": FORMAT,
        "note": "browser-friendly copies of the asset's values (raw little-endian arrays); see pipeline/viewer/bundle.py",
        "asset": str(asset_path), "material": asset.material_prim, "meshes": list(asset.mesh_prims),
        "up_axis": up_axis,
        "mesh": {"file": "mesh.bin", "triangles": int(len(asset.faces))},
        "bounds": {"centre": centre.tolist(), "radius": radius},
        "svbrdf": {"clusters": asset.cluster_count, "bases": asset.basis_count, "lobes": asset.lobe_count,
                   "empty_index": int(asset.empty_index),
                   "index": {"file": "index.bin", "width": width, "height": height},
                   "weights": {"file": "weights.bin", "layers": int(weights.shape[0]),
                               "ambiguous_texels": ambiguous},
                   "params": asset.params.astype(np.float32).ravel().tolist()},
        "preview": _preview_json(preview, write),
        "palette": (PALETTE.astype(np.float64) / 255.0).tolist(),
        "shots": [{"label": s.label, "camera": _camera_json(s.camera), "light": _light_json(s.light),
                   "exposure": s.exposure} for s in all_shots],
    }
    for name in PAGE_FILES:
        temporary = out_dir / f".{name}.tmp"
        shutil.copyfile(STATIC / name, temporary)
        temporary.replace(out_dir / name)
    temporary = out_dir / ".scene.json.tmp"
    temporary.write_text(json.dumps(scene))
    temporary.replace(out_dir / "scene.json")
    return out_dir / "index.html"

