"""Mitsuba 3 scenes of an asset with its exact SVBRDF (the ``lafortune_svbrdf`` BSDF plugin).

``svbrdf export mitsuba ASSET -o DIR [--shots MANIFEST]`` writes::

    DIR/<name>.usdc, DIR/maps/   the published asset (``svbrdf export usd``): the BSDF reads it
    DIR/<name>.ply               the mesh: triangle corners sharing position, normal and st share
                                 a vertex; st as USD has it (Mitsuba's PLY reader keeps it)
    DIR/<name>.xml               the object alone: the shape with its BSDF, to include in a scene
    DIR/<shot>.xml               one scene per shot: includes the object, adds the camera, the
                                 light, the integrator and the film
    DIR/shots.json               the shots written, in order

The shots are the capture's (the asset's rig) or a manifest's (``--shots heldout.json``).
Conventions (manifest v1 -> Mitsuba):

* camera: the COLMAP/OpenCV camera looks along +z with x right and y down; Mitsuba's looks
  along +z with x left and y up, so ``to_world = inverse(world_to_camera) diag(-1, -1, 1, 1)``.
  ``fov`` is the horizontal one (``fov_axis = x``); the principal point goes in
  ``principal_point_offset_x/y`` as fractions of the image, ``0.5 - cx / width`` and
  ``0.5 - cy / height`` (Mitsuba adds them to the [0, 1] film position). Distortion, skew and
  non-square pixels have no Mitsuba equivalent: such shots are refused, naming the shot.
* pixels: a box reconstruction filter, so each pixel is the average over [i, i+1) x [j, j+1), as
  this project's renderer samples it; a stratified sampler.
* lights: a ``point`` emitter with ``intensity`` (radiant intensity: pixel = f I cos / d^2) or a
  ``directional`` one with ``irradiance`` and ``direction`` pointing from the light (the
  manifest's points towards it).
* integrator: ``direct`` with one emitter sample and no BSDF sample: both lights are delta
  lights, which BSDF samples never hit, so the render is the project's renderer's equation
  (direct light with shadows, no interreflection) with no variance from light transport.
  Add area or environment lights and BSDF samples (``bsdf_samples``) are worth it again.

Rendering the scenes needs ``register()`` of the plugin first (:func:`load_plugin`).
"""
from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from .packages import ExportError

#: Mitsuba variant of the renders: the BSDF plugin needs a vectorised RGB one.
DEFAULT_VARIANT = "llvm_ad_rgb"
#: Samples per pixel written in the shot scenes (the issue's check uses 64).
DEFAULT_SPP = 64


# --------------------------------------------------------------------------- the plugin
def plugin_file() -> Path:
    """``plugins/mitsuba/lafortune_svbrdf.py``: in an installed wheel or at the top of a checkout."""
    here = Path(__file__).resolve().parent.parent
    for folder in (here / "_plugins" / "mitsuba", here.parent / "plugins" / "mitsuba"):
        if (folder / "lafortune_svbrdf.py").is_file():
            return folder / "lafortune_svbrdf.py"
    raise FileNotFoundError("plugins/mitsuba/lafortune_svbrdf.py not found beside the package")


def load_plugin():
    """Import the plugin module (once) and return it; call its ``register()`` after ``set_variant``."""
    name = "lafortune_svbrdf"  # the plugin file's module name
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, plugin_file())
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


def _import_mitsuba():
    """``mitsuba``, or one error saying how to install it."""
    try:
        import mitsuba
    except ImportError:
        raise RuntimeError("the Mitsuba export needs the mitsuba package: "
                           "pip install 'svbrdf-pipeline[mitsuba]' (mitsuba 3.9.1)") from None
    return mitsuba


#: The BSDF's plugin name in scene files (defined by the plugin).
PLUGIN_NAME = load_plugin().PLUGIN_NAME


def set_variant(variant: str = DEFAULT_VARIANT):
    """Select a Mitsuba variant and register ``lafortune_svbrdf`` in it; returns ``mitsuba``.

    Raises
    ------
    RuntimeError naming the variant when it cannot run here (the llvm variants need libLLVM).
    """
    mi = _import_mitsuba()
    try:
        mi.set_variant(variant)
    except Exception as error:  # Mitsuba raises ImportError/RuntimeError depending on the cause
        raise RuntimeError(f"mitsuba variant {variant!r} is not usable here ({error}); the llvm variants "
                           "need libLLVM (Debian: apt-get install libllvm19)") from None
    load_plugin().register()
    return mi


# --------------------------------------------------------------------------- conventions
def sensor_properties(camera, where: str) -> dict:
    """Mitsuba ``perspective`` sensor properties of a manifest-v1 camera (see the module).

    Returns
    -------
    dict: ``fov`` (degrees, horizontal), ``principal_point_offset_x/y``, ``to_world (4, 4)``,
    ``width``, ``height``.
    """
    if np.any(np.asarray(camera.distortion, dtype=float)):
        raise ExportError(f"{where}: camera distortion {tuple(camera.distortion)} has no Mitsuba equivalent")
    if abs(camera.fx - camera.fy) > 1e-9 * max(camera.fx, camera.fy):
        raise ExportError(f"{where}: fx {camera.fx} != fy {camera.fy} (non-square pixels) has no Mitsuba equivalent")
    if abs(float(camera.K[0, 1])) > 0:
        raise ExportError(f"{where}: camera skew has no Mitsuba equivalent")
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    return {"fov": math.degrees(2.0 * math.atan(camera.width / (2.0 * camera.fx))),
            "principal_point_offset_x": 0.5 - camera.cx / camera.width,
            "principal_point_offset_y": 0.5 - camera.cy / camera.height,
            "to_world": np.linalg.inv(np.asarray(camera.world_to_camera, dtype=np.float64)) @ flip,
            "width": int(camera.width), "height": int(camera.height)}


def _vector(values) -> str:
    return ", ".join(repr(float(v)) for v in values)


def _emitter_xml(light) -> str:
    intensity = _vector(np.asarray(light.intensity, dtype=np.float64))
    if light.kind == "point":
        x, y, z = (float(v) for v in light.position)
        return (f'    <emitter type="point">\n        <point name="position" x="{x!r}" y="{y!r}" z="{z!r}"/>\n'
                f'        <rgb name="intensity" value="{intensity}"/>\n    </emitter>\n')
    x, y, z = (-float(v) for v in light.direction)  # Mitsuba: the direction light travels
    return (f'    <emitter type="directional">\n        <vector name="direction" x="{x!r}" y="{y!r}" z="{z!r}"/>\n'
            f'        <rgb name="irradiance" value="{intensity}"/>\n    </emitter>\n')


def shot_xml(object_file: str, camera, light, where: str, spp: int = DEFAULT_SPP) -> str:
    """One shot's scene file: the object included, its camera, light, integrator and film."""
    sensor = sensor_properties(camera, where)
    matrix = " ".join(repr(float(v)) for v in sensor["to_world"].reshape(-1))
    return (f'<scene version="3.0.0">\n'
            f'    <!-- {where}: written by svbrdf export mitsuba (docs/exports.md) -->\n'
            f'    <include filename={quoteattr(object_file)}/>\n'
            f'    <integrator type="direct">\n'
            f'        <integer name="emitter_samples" value="1"/>\n'
            f'        <integer name="bsdf_samples" value="0"/>\n'
            f'    </integrator>\n'
            f'    <sensor type="perspective">\n'
            f'        <string name="fov_axis" value="x"/>\n'
            f'        <float name="fov" value="{sensor["fov"]!r}"/>\n'
            f'        <float name="principal_point_offset_x" value="{sensor["principal_point_offset_x"]!r}"/>\n'
            f'        <float name="principal_point_offset_y" value="{sensor["principal_point_offset_y"]!r}"/>\n'
            f'        <transform name="to_world"><matrix value="{matrix}"/></transform>\n'
            f'        <sampler type="stratified"><integer name="sample_count" value="{int(spp)}"/></sampler>\n'
            f'        <film type="hdrfilm">\n'
            f'            <integer name="width" value="{sensor["width"]}"/>\n'
            f'            <integer name="height" value="{sensor["height"]}"/>\n'
            f'            <string name="pixel_format" value="rgb"/>\n'
            f'            <rfilter type="box"/>\n'
            f'        </film>\n'
            f'    </sensor>\n'
            f'{_emitter_xml(light)}'
            f'</scene>\n')


def object_xml(name: str, mesh_file: str, asset_file: str) -> str:
    """The object's scene fragment: the PLY shape with the ``lafortune_svbrdf`` BSDF."""
    return (f'<scene version="3.0.0">\n'
            f'    <!-- {name}: the exact SVBRDF; render after lafortune_svbrdf.register() (docs/exports.md) -->\n'
            f'    <shape type="ply" id={quoteattr(name)}>\n'
            f'        <string name="filename" value={quoteattr(mesh_file)}/>\n'
            f'        <bsdf type="{PLUGIN_NAME}">\n'
            f'            <string name="filename" value={quoteattr(asset_file)}/>\n'
            f'        </bsdf>\n'
            f'    </shape>\n'
            f'</scene>\n')


# --------------------------------------------------------------------------- writing
def write_ply(path: Path, positions: np.ndarray, normals: np.ndarray, st: np.ndarray, indices: np.ndarray) -> Path:
    """A binary PLY through Mitsuba's own mesh writer (what its ``ply`` shape reads back)."""
    mi = _import_mitsuba()
    if mi.variant() is None:
        mi.set_variant("scalar_rgb")  # always available; writing needs no vectorised variant
    mesh = mi.Mesh(path.stem, len(positions), len(indices) // 3, has_vertex_normals=True, has_vertex_texcoords=True)
    params = mi.traverse(mesh)
    params["vertex_positions"] = np.ascontiguousarray(positions, dtype=np.float32).ravel()
    params["vertex_normals"] = np.ascontiguousarray(normals, dtype=np.float32).ravel()
    params["vertex_texcoords"] = np.ascontiguousarray(st, dtype=np.float32).ravel()
    params["faces"] = np.ascontiguousarray(indices, dtype=np.uint32).ravel()
    params.update()
    temporary = path.with_name(f".{path.name}.tmp.ply")
    mesh.write_ply(str(temporary))
    temporary.replace(path)
    return path


def _shots(stage, manifest: str | Path | None) -> list[tuple[str, object, object]]:
    """(description, camera, light, file stem) of the capture's shots (the asset's rig) or of
    ``manifest``; the stem (the image's) names the shot's scene file."""
    from .. import usdio
    from ..manifest import load_manifest

    if manifest is not None:
        capture = load_manifest(manifest, check_images=False)
        return [(f"{Path(capture.path).name} shot {s.index} ({Path(s.images[0]).stem})", s.camera, s.light,
                 Path(s.images[0]).stem) for s in capture.shots]
    usdio.select_rig(stage)
    shots = usdio.read_shots(stage)
    return [(f"{stage.GetRootLayer().identifier} rig shot {s.index}", s.camera, s.light,
             Path(s.images[0]).stem if s.images else f"shot_{s.index:03d}") for s in shots]


def export_mitsuba(asset_file: str | Path, out_dir: str | Path, shots: str | Path | None = None,
                   spp: int = DEFAULT_SPP) -> Path:
    """Write the Mitsuba scenes of an asset (see the module).

    Parameters
    ----------
    asset_file : the asset's USD file.
    out_dir : output folder.
    shots : a manifest v1 whose cameras and lights to write (default: the capture's, from the rig).
    spp : samples per pixel written in the shot scenes.

    Returns
    -------
    ``out_dir/<name>.xml`` (the object); the shot scenes are listed in ``out_dir/shots.json``.
    """
    from .. import usdio
    from ..render.asset import load_asset
    from .packages import export_usd, open_asset, shared_vertices

    stage = open_asset(asset_file)
    name = usdio.asset_name(stage)
    shot_list = _shots(stage, shots)
    scenes = {f"{stem}.xml": shot_xml(f"{name}.xml", camera, light, where, spp)  # refuses bad cameras first
              for where, camera, light, stem in shot_list}
    if len(scenes) != len(shot_list) or f"{name}.xml" in scenes:
        raise ExportError(f"{shots or asset_file}: two shots share an image name; each names its scene file")
    asset = load_asset(stage)  # the whole schema and its textures read before anything is written
    out_dir = Path(out_dir)
    published = export_usd(asset_file, out_dir)
    write_ply(out_dir / f"{name}.ply", *shared_vertices(asset))
    files = {f"{name}.xml": object_xml(name, f"{name}.ply", published.name), **scenes}
    for file_name, text in files.items():
        temporary = out_dir / f".{file_name}.tmp"
        temporary.write_text(text)
        temporary.replace(out_dir / file_name)
    listing = {"object": f"{name}.xml", "asset": published.name,
               "shots": [{"scene": f"{stem}.xml", "shot": where} for where, _, _, stem in shot_list]}
    (out_dir / "shots.json").write_text(json.dumps(listing, indent=1))
    return out_dir / f"{name}.xml"


# --------------------------------------------------------------------------- rendering
def render_scene(scene_file: str | Path, spp: int | None = None, variant: str = DEFAULT_VARIANT) -> np.ndarray:
    """Render one shot scene; ``(h, w, 3)`` float32 linear radiance (exposure 1, working space)."""
    mi = set_variant(variant)
    scene = mi.load_file(str(scene_file))
    image = mi.render(scene, spp=spp or 0)
    return np.asarray(image, dtype=np.float32)[..., :3]
