"""Import a svbrdf-pipeline asset into Blender (bpy) and render held-out shots with Cycles.

Runs in its own venv with ``bpy`` from PyPI (see README.md): no pipeline import, no OIIO, no
pxr (bpy bundles its own USD); the manifest is plain JSON and images go through Blender.

    .venv-blender/bin/python tools/blender_check/check_asset.py OUT/blob/blob.usda \\
        ../shared/captures/blob/heldout.json --samples 64 --out out/blender
    .venv/bin/svbrdf evaluate OUT/blob/blob.usda ../shared/captures/blob/heldout.json \\
        --renders out/blender -o out/blender/evaluation

For each shot: the USD importer's view of the material (which Principled BSDF inputs are
textured), and a Cycles render ``<image stem>.exr`` with the shot's calibrated camera and light,
direct light only. ``svbrdf evaluate --renders`` then scores them with the pipeline's
relighting error. For EXR photographs this script also prints the least-squares scale from
render to photo (a scale far from 1 with a small scaled RMS points at light units, not at the
material).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import bpy
import mathutils
import numpy as np

#: Cycles point lights: radiant intensity I [W/sr] = power / (4 pi) (Blender manual, "Light
#: Objects": power in watts spread over the sphere). Checked by the scale this script prints.
WATTS_PER_INTENSITY = 4.0 * math.pi


def reset_scene():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.view_settings.view_transform = "Standard"  # linear values out, no filmic curve
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    scene.render.film_transparent = False
    scene.cycles.max_bounces = 0  # direct light only: the manifest neglects interreflections
    world = bpy.data.worlds.new("black")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.0
    scene.world = world
    return scene


def import_asset(path: Path) -> list[str]:
    """Import the USD asset as a user does; returns a report of the imported Principled BSDF inputs.

    The importer's default options (cameras and lights on), nothing filtered here: the published
    interface must bring no camera or light of its own (its ``rig`` variant defaults to ``off``,
    docs/asset.md). A stray one would light the held-out shot too, so it is refused, named.
    """
    bpy.ops.wm.usd_import(filepath=str(path))
    stray = sorted(f"{o.name} ({o.type})" for o in bpy.data.objects if o.type in ("CAMERA", "LIGHT"))
    if stray:
        raise SystemExit(f"{path}: the import brought {len(stray)} cameras / lights of its own "
                         f"({', '.join(stray[:4])}{', ...' if len(stray) > 4 else ''}); a published "
                         "asset must carry none (is its rig variant set to 'on'?)")
    report = []
    for material in bpy.data.materials:
        if not material.use_nodes:
            continue
        for node in material.node_tree.nodes:
            if node.type != "BSDF_PRINCIPLED":
                continue
            for name in ("Base Color", "Metallic", "Roughness", "IOR", "Specular Tint"):
                socket = node.inputs.get(name)
                if socket is None:
                    continue
                if socket.is_linked:
                    source = socket.links[0].from_node
                    image = getattr(source, "image", None)
                    colour = image.colorspace_settings.name if image else "-"
                    report.append(f"{material.name}: {name} <- {source.type} {image.name if image else ''} ({colour})")
                else:
                    value = socket.default_value
                    value = tuple(value) if hasattr(value, "__len__") else value
                    report.append(f"{material.name}: {name} = {value}")
    return report


def place_camera(scene, camera: dict):
    """Blender camera from a COLMAP pinhole (x right, y down, z forward; Blender looks along -z)."""
    width, height = int(camera["width"]), int(camera["height"])
    w2c = np.array(camera["world_to_camera"], dtype=np.float64)
    c2w = np.linalg.inv(w2c) @ np.diag([1.0, -1.0, -1.0, 1.0])
    data = bpy.data.cameras.new("heldout")
    data.sensor_fit = "HORIZONTAL"
    data.sensor_width = 36.0
    data.lens = float(camera["fx"]) * data.sensor_width / width
    # Shifts are in units of the larger image side.
    side = max(width, height)
    data.shift_x = (width / 2.0 - float(camera["cx"])) / side
    data.shift_y = (float(camera["cy"]) - height / 2.0) / side
    data.clip_start, data.clip_end = 1e-3, 1e3
    obj = bpy.data.objects.new("heldout", data)
    # A Matrix, not a nested list: a list assigned to matrix_world is read column-major and
    # drops the translation.
    obj.matrix_world = mathutils.Matrix(c2w.tolist())
    scene.collection.objects.link(obj)
    scene.camera = obj
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.render.pixel_aspect_x = 1.0
    scene.render.pixel_aspect_y = float(camera.get("fy", camera["fx"])) / float(camera["fx"])


def place_light(scene, light: dict, default_intensity):
    """The shot's light: a point light of radius 0, or a sun for a directional light."""
    intensity = np.array(light.get("intensity", default_intensity), dtype=np.float64)
    peak = float(intensity.max())
    directional = "direction" in light
    data = bpy.data.lights.new("heldout", "SUN" if directional else "POINT")
    data.color = tuple(intensity / peak) if peak > 0 else (1.0, 1.0, 1.0)
    obj = bpy.data.objects.new("heldout_light", data)
    if directional:
        # Sun strength is the irradiance on a surface facing it, as the manifest's directional
        # intensity; the sun shines along its local -z, the manifest's direction points to it.
        data.energy, data.angle = peak, 0.0
        obj.rotation_mode = "QUATERNION"
        obj.rotation_quaternion = mathutils.Vector(light["direction"]).to_track_quat("Z", "Y")
    else:
        data.energy = peak * WATTS_PER_INTENSITY
        data.shadow_soft_size = 0.0  # the capture's lights are points
        obj.location = tuple(light["position"])
    scene.collection.objects.link(obj)


def pixels_of(path: Path) -> np.ndarray:
    """(h, w, 3) float32 of an image file through Blender (linear for EXR)."""
    image = bpy.data.images.load(str(path), check_existing=False)
    image.colorspace_settings.name = "Non-Color"  # values as stored
    width, height = image.size
    pixels = np.array(image.pixels[:], dtype=np.float32).reshape(height, width, image.channels)
    bpy.data.images.remove(image)
    return pixels[::-1, :, :3]  # Blender stores the bottom row first


def compare(render: np.ndarray, photo: np.ndarray) -> dict:
    mask = (photo.sum(-1) > 0) | (render.sum(-1) > 0)
    r, p = render[mask].ravel(), photo[mask].ravel()
    scale = float(r @ p / max(r @ r, 1e-30))
    return {"pixels": int(mask.sum()), "rms": float(np.sqrt(np.mean((r - p) ** 2))),
            "scale": scale, "rms_scaled": float(np.sqrt(np.mean((scale * r - p) ** 2))),
            "photo_mean": float(p.mean())}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("asset", type=Path, help="OUT/<name>/<name>.usda")
    parser.add_argument("manifest", type=Path, help="held-out shots (svbrdf-capture/1 JSON)")
    parser.add_argument("--shots", type=int, nargs="*", help="shot indices (default: every shot)")
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--out", type=Path, default=Path("blender_check"))
    args = parser.parse_args(argv)
    manifest = json.loads(args.manifest.read_text())
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    for index in (range(len(manifest["shots"])) if args.shots is None else args.shots):
        shot = manifest["shots"][index]
        scene = reset_scene()
        scene.cycles.samples = args.samples
        report = import_asset(args.asset.resolve())
        place_camera(scene, shot["camera"])
        place_light(scene, shot["light"], manifest.get("light_intensity"))
        # Named like the shot's (first) image, as `svbrdf evaluate --renders` expects.
        first = shot["image"] if "image" in shot else shot["brackets"][0]["image"]
        target = args.out / f"{Path(first).stem}.exr"
        scene.render.filepath = str(target)
        bpy.ops.render.render(write_still=True)
        result = {"shot": index, "render": str(target), "material": report}
        photo = args.manifest.parent / first
        if photo.suffix.lower() == ".exr" and photo.is_file():  # a quick look; the figure is evaluate's
            result.update(compare(pixels_of(target), pixels_of(photo)))
        results.append(result)
        print(json.dumps(result, indent=1))
    (args.out / "results.json").write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else None))
