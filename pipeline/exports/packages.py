"""File exports of a published asset: the self-contained USD, the OpenPBR network as ``.mtlx``, an
ARKit USDZ (and, in their own modules, glTF and Mitsuba 3 scenes).

All read the asset's USD file as a DCC does (the interface ``<name>.usda``, rig off) and
write nothing next to it: every output goes under the folder given, atomically.

ARKit USDZ (``UsdUtils.CreateNewARKitUsdzPackage``)
    AR Quick Look / RealityKit take a flattened stage whose shaders are UsdPreviewSurface,
    UsdUVTexture and UsdPrimvarReader only, and textures in PNG or JPEG. The package keeps the
    mesh and the UsdPreviewSurface network; it drops the ``LafortuneSVBRDFAPI`` attributes (their
    textures are EXR and no AR viewer reads them), the OpenPBR nodes, the rig and the pipeline
    scope. The maps become 8-bit PNGs: the base colour sRGB-encoded (``sourceColorSpace =
    "sRGB"``), metallic and roughness raw, the ior as ``(ior - 1) / (ior_max - 1)`` with the
    UsdUVTexture's ``scale`` and ``bias`` undoing it (``ior_max`` the asset's largest ior).
"""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np

from .. import usdio
from ..imageio import WORKING_SPACE, convert_colour, write_image
from . import openpbr

#: UsdPreviewSurface input -> preview map key.
PREVIEW_KEYS = {"diffuseColor": "diffuse", "metallic": "metallic", "roughness": "roughness", "ior": "ior"}


class ExportError(ValueError):
    """An asset that cannot be exported (names the file and what is missing)."""


def open_asset(asset_file: str | Path):
    """The asset's USD file as a ``Usd.Stage`` (the renderer's reader, one error naming the file)."""
    from ..render.asset import open_stage

    return open_stage(Path(asset_file))


def preview_textures(stage) -> dict[str, Path]:
    """Preview map key -> resolved file of each UsdPreviewSurface input's UsdUVTexture."""
    from pxr import UsdShade

    material = UsdShade.Material(stage.GetPrimAtPath(usdio.material_path(usdio.asset_name(stage))))
    surface = material.ComputeSurfaceSource()[0] if material else None
    if not surface:
        raise ExportError(f"{stage.GetRootLayer().identifier}: no UsdPreviewSurface on the asset's material")
    files = {}
    for input_name, key in PREVIEW_KEYS.items():
        connected = surface.GetInput(input_name).GetConnectedSources()[0] if surface.GetInput(input_name) else []
        if not connected:
            raise ExportError(f"{surface.GetPath()}.inputs:{input_name}: no texture connected")
        texture = UsdShade.Shader(connected[0].source.GetPrim())
        resolved = texture.GetInput("file").Get().resolvedPath
        if not resolved or not Path(resolved).is_file():
            raise ExportError(f"{texture.GetPath()}.inputs:file: {texture.GetInput('file').Get().path!r} not found")
        files[key] = Path(resolved)
    return files


def export_mtlx(asset_file: str | Path, out_dir: str | Path) -> Path:
    """Write ``OUT/<name>.mtlx`` (the OpenPBR network) with its maps copied to ``OUT/maps/``.

    Returns
    -------
    The ``.mtlx`` path (validated by MaterialX before it is written).
    """
    stage = open_asset(asset_file)
    name = usdio.asset_name(stage)
    textures = preview_textures(stage)  # every input checked before anything is written
    out_dir = Path(out_dir)
    (out_dir / "maps").mkdir(parents=True, exist_ok=True)
    maps = {}
    for key, source in textures.items():
        shutil.copyfile(source, out_dir / "maps" / source.name)
        maps[key] = f"maps/{source.name}"
    return openpbr.write_mtlx(out_dir / f"{name}.mtlx", maps, material_name=f"{name}_SVBRDF")


def _published_stage(stage, name: str):
    """The composed asset flattened, without the rig and the pipeline scope (an in-memory stage)."""
    from pxr import Sdf, Usd, UsdGeom

    flat = stage.Flatten(addSourceFileComment=False)
    flat.pseudoRoot.SetInfo("metersPerUnit", float(UsdGeom.GetStageMetersPerUnit(stage)))
    flat.pseudoRoot.SetInfo("upAxis", str(UsdGeom.GetStageUpAxis(stage)))
    for scope in (usdio.rig_path(name), usdio.root_path(name).AppendChild("Pipeline")):
        if flat.GetPrimAtPath(scope):
            edit = Sdf.BatchNamespaceEdit()
            edit.Add(scope, Sdf.Path.emptyPath)
            flat.Apply(edit)
    flat.defaultPrim = name
    published = Usd.Stage.Open(flat)
    for prim in published.Traverse():  # the rig variant set is meaningless without the rig
        if prim.GetVariantSets().HasVariantSet("rig"):
            prim.GetVariantSets().RemoveVariantSet("rig")
    return published


def _preview_only(published, name: str) -> None:
    """Strip the material down to its UsdPreviewSurface network (what ARKit accepts)."""
    from pxr import UsdShade

    material = published.GetPrimAtPath(usdio.material_path(name))
    for prop in list(material.GetProperties()):
        if prop.GetName().startswith(("lafortune:", "outputs:mtlx:")):
            material.RemoveProperty(prop.GetName())
    for schema in list(material.GetAppliedSchemas()):
        material.RemoveAppliedSchema(schema)
    for child in list(material.GetChildren()):
        shader = UsdShade.Shader(child)
        if shader and str(shader.GetIdAttr().Get() or "").startswith("ND_"):
            published.RemovePrim(child.GetPath())


def _png_maps(published, name: str, folder: Path) -> None:
    """Every UsdUVTexture of the material -> an 8-bit PNG in ``folder`` (see the module)."""
    import OpenImageIO as oiio
    from pxr import Gf, Sdf, UsdShade

    surface = UsdShade.Material(published.GetPrimAtPath(usdio.material_path(name))).ComputeSurfaceSource()[0]
    for input_name, key in PREVIEW_KEYS.items():
        texture = UsdShade.Shader(surface.GetInput(input_name).GetConnectedSources()[0][0].source.GetPrim())
        source = texture.GetInput("file").Get().resolvedPath
        buf = oiio.ImageBuf(source)
        pixels = np.asarray(buf.get_pixels(oiio.FLOAT), dtype=np.float32)
        if buf.has_error or pixels.ndim != 3:
            raise ExportError(f"{source}: cannot read: {buf.geterror()}")
        if key == "diffuse":
            pixels = np.clip(convert_colour(pixels[..., :3], WORKING_SPACE, "srgb_tx"), 0.0, 1.0)
            texture.GetInput("sourceColorSpace").Set("sRGB")
        elif key == "ior":  # 8 bits over the asset's own range of ior
            span = max(float(pixels[..., 0].max()) - 1.0, 1e-3)
            pixels = np.clip((pixels[..., :1] - 1.0) / span, 0.0, 1.0)
            texture.CreateInput("scale", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(span, 1, 1, 1))
            texture.CreateInput("bias", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(1.0, 0, 0, 0))
        else:
            pixels = np.clip(pixels[..., :1], 0.0, 1.0)
        png = folder / f"preview_{key}.png"
        write_image(png, pixels, "uint8")
        texture.GetInput("file").Set(Sdf.AssetPath(f"./{png.name}"))


def shared_vertices(geometry, rotation: np.ndarray | None = None, scale: float = 1.0):
    """Vertices of an asset's triangles shared where corners agree in position, normal and st.

    Parameters
    ----------
    geometry : a :class:`pipeline.render.asset.AssetGeometry` (world space, per-corner normals/st).
    rotation : (3, 3) applied to positions and normals (default none); scale : to positions.

    Returns
    -------
    positions, normals : (n, 3) float32; st : (n, 2) float32 (USD orientation);
    indices : (nf * 3,) uint32, three per triangle.
    """
    rotation = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
    positions = geometry.vertices[geometry.faces.reshape(-1)] @ rotation.T * scale
    normals = geometry.corner_normals.reshape(-1, 3) @ rotation.T
    table = np.column_stack([positions, normals, geometry.corner_st.reshape(-1, 2)]).astype(np.float32)
    unique, indices = np.unique(table, axis=0, return_inverse=True)
    return (np.ascontiguousarray(unique[:, :3]), np.ascontiguousarray(unique[:, 3:6]),
            np.ascontiguousarray(unique[:, 6:8]), indices.reshape(-1).astype(np.uint32))


def export_usd(asset_file: str | Path, out_dir: str | Path) -> Path:
    """Write ``OUT/<name>.usdc`` with its textures in ``OUT/maps/``: the published asset, self-contained.

    All three looks (``LafortuneSVBRDFAPI``, OpenPBR, UsdPreviewSurface) and the mesh, flattened
    into one layer; the capture rig and the pipeline scope are left out; every texture the layer
    names is copied and its path rewritten to ``./maps/<file>``.

    Returns
    -------
    The ``.usdc`` path.
    """
    from pxr import UsdUtils

    stage = open_asset(asset_file)
    name = usdio.asset_name(stage)
    published = _published_stage(stage, name)
    layer = published.GetRootLayer()
    sources = {}

    def relocate(path: str) -> str:
        if not path:
            return path
        source = Path(path)
        if not source.is_file():
            raise ExportError(f"{asset_file}: texture {path!r} not found")
        target = sources.setdefault(source.name, source)
        if target != source:
            raise ExportError(f"{asset_file}: two textures named {source.name} ({target}, {source})")
        return f"./maps/{source.name}"

    UsdUtils.ModifyAssetPaths(layer, relocate)  # checks every texture before anything is written
    out_dir = Path(out_dir)
    (out_dir / "maps").mkdir(parents=True, exist_ok=True)
    for file_name, source in sources.items():
        temporary = out_dir / "maps" / f".{file_name}.tmp"
        shutil.copyfile(source, temporary)
        temporary.replace(out_dir / "maps" / file_name)
    target = out_dir / f"{name}.usdc"
    temporary = out_dir / f".{name}.tmp.usdc"
    layer.Export(str(temporary))
    temporary.replace(target)
    return target


def export_arkit_usdz(asset_file: str | Path, out_dir: str | Path) -> Path:
    """Write ``OUT/<name>_arkit.usdz``: the preview look for AR viewers (see the module).

    Returns
    -------
    The package path.
    """
    from pxr import Sdf, UsdUtils

    from ..stages.asset import pin_zip_dates

    stage = open_asset(asset_file)
    name = usdio.asset_name(stage)
    preview_textures(stage)  # every input checked before anything is written
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    package = out_dir / f"{name}_arkit.usdz"
    with tempfile.TemporaryDirectory(prefix="svbrdf-arkit-") as work:
        work = Path(work)
        published = _published_stage(stage, name)
        _preview_only(published, name)
        _png_maps(published, name, work)
        root = work / f"{name}.usdc"
        published.GetRootLayer().Export(str(root))
        temporary = out_dir / f".{package.name}.tmp.usdz"
        if not UsdUtils.CreateNewARKitUsdzPackage(Sdf.AssetPath(str(root)), str(temporary)):
            raise ExportError(f"{package}: UsdUtils could not write an ARKit package")
        temporary.replace(package)
    return pin_zip_dates(package)


def export_gltf(asset_file: str | Path, out_dir: str | Path) -> Path:
    """``OUT/<name>.glb``: see :mod:`pipeline.exports.gltf`."""
    from .gltf import export_gltf as write

    return write(asset_file, out_dir)


def export_mitsuba(asset_file: str | Path, out_dir: str | Path, shots: str | Path | None = None,
                   spp: int = 64) -> Path:
    """Mitsuba 3 scenes with the exact SVBRDF: see :mod:`pipeline.exports.mitsuba`."""
    from .mitsuba import export_mitsuba as write

    return write(asset_file, out_dir, shots=shots, spp=spp)
