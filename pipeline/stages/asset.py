"""The asset stage: textures under ``maps/`` and the ``/<name>/Looks/SVBRDF`` Material.

Inputs (upstream layers)
    lumitexels: ``texel (L, 2)`` (column, row; row 0 at the top), the texture size
    (``svbrdf:textureWidth`` / ``svbrdf:textureHeight`` on ``/<name>/Pipeline/Lumitexels``) and
    the mesh's ``primvars:st``;
    fit: ``cluster (L,)``, ``weights (L, B)``, ``basis_params (C, B, 3, P)`` and its figures.

Outputs
    ``maps/index.png`` (uint16, one channel, ``EMPTY_INDEX`` = 65535 on no surface),
    ``maps/weights_<c>.exr`` (one per cluster, B float channels, zero outside the cluster),
    ``maps/preview_{diffuse,metallic,roughness,ior}.exr`` (the UsdPreviewSurface fallback; with
    ``preview="fitted"`` also ``preview_residual.exr``), every map with gutters
    (:mod:`pipeline.textures`); the Material with ``LafortuneSVBRDFAPI`` applied, a
    UsdPreviewSurface network on ``outputs:surface`` and an OpenPBR MaterialX network on
    ``outputs:mtlx:surface`` (:mod:`pipeline.exports.openpbr`), bound to the mesh. Optional:
    tiled mip-mapped ``.tx`` copies, and ``maps/<name>.usdz``, a self-contained package of the
    published look.

The schema contract and the preview mapping are documented in ``docs/asset.md``.
"""
from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pxr import Sdf, Usd, UsdGeom, UsdShade, UsdUtils, Vt

from .. import textures, usdio
from ..exports import openpbr
from ..brdf import lafortune
from ..configs import NonNegativeInt, check_config
from ..runner import StageError

NAME = "asset"
VERSION = 1
OUTPUT_DIRS = ("maps",)
SCHEMA = "LafortuneSVBRDFAPI"

#: Fit figures (``svbrdf:figures:*`` on ``/<name>/Pipeline/Fit``) -> schema fit attributes.
FIT_STATISTICS = {"rms_single": "rmsSingle", "rms_clusters": "rmsClusters",
                  "rms_projected": "rmsProjected", "rms_pfa": "rmsPfa"}


#: Preview maps the UsdPreviewSurface network reads (``maps/preview_<key>.exr``).
PREVIEW_MAPS = ("diffuse", "metallic", "roughness", "ior")


class AssetError(StageError):
    """The asset stage cannot run: a bad option (raised when the config is built) or bad data."""


@dataclass(frozen=True)
class Config:
    gutter: NonNegativeInt = 4
    """Gutter width in texels around the UV charts (filled from the nearest chart texel of the
    same texture). 4 keeps bilinear lookups and the first two mip levels free of seam bleeding."""

    index_format: Literal["png", "tif"] = "png"
    """File type of the index texture: "png" or "tif" (both one-channel uint16, lossless)."""

    fill_unmeasured: bool = True
    """Give chart texels without a lumitexel the cluster and weights of the nearest lumitexel
    (False leaves them empty: no BRDF, black in every renderer)."""

    tiled_copies: bool = False
    """Also write tiled, mip-mapped ``.tx`` copies (OIIO ``make_texture``; the index without
    mip-maps) next to the maps, for OIIO-based renderers. The asset keeps naming the originals."""

    preview: Literal["fitted", "mapped"] = "fitted"
    """How the UsdPreviewSurface / OpenPBR fallback is made: "fitted" (GGX parameters
    least-squares fitted to every texel's Lafortune BRDF, ``pipeline.brdf.ggx``; also writes
    ``preview_residual.exr``, the fit's relative error per texel) or "mapped" (the closed-form
    mapping of ``docs/asset.md``: lobe albedo -> F0, width -> roughness). docs/asset.md compares
    the two."""

    usdz: bool = False
    """Also write ``maps/<name>.usdz``: the published look (mesh, material, textures; no rig or
    pipeline data) as one package (``UsdUtils.CreateNewUsdzPackage``)."""

    def __post_init__(self):
        check_config(self, AssetError, NAME)


# --------------------------------------------------------------------------- inputs
@dataclass
class AssetInputs:
    """What the stage reads from upstream, checked for consistent shapes.

    Attributes
    ----------
    texel : (L, 2) int64, (column, row) of each lumitexel, row 0 at the top.
    cluster : (L,) int64; weights : (L, B) float32; basis_params : (C, B, 3, P) float64.
    width, height : texture size.
    corner_st : (nf, 3, 2) float64 or None, the mesh's st at triangle corners.
    fit_figures, lumitexel_figures : dict of the upstream stages' key figures.
    """

    texel: np.ndarray
    cluster: np.ndarray
    weights: np.ndarray
    basis_params: np.ndarray
    width: int
    height: int
    corner_st: np.ndarray | None
    fit_figures: dict
    lumitexel_figures: dict

    @property
    def shape(self) -> tuple[int, int, int]:
        """(clusters C, basis size B, lobes K)."""
        c, b = self.basis_params.shape[:2]
        return c, b, lafortune.lobe_count(self.basis_params)


def read_inputs(stage: Usd.Stage, name: str) -> AssetInputs:
    """Read and check the lumitexel and fit outputs on ``stage``.

    Raises
    ------
    StageError naming the missing stage or the inconsistent array.
    """
    lumitexel_path, fit_path = usdio.pipeline_path(name, "lumitexels"), usdio.pipeline_path(name, "fit")
    try:
        lumitexels = usdio.read_arrays(stage, lumitexel_path)
        fit = usdio.read_arrays(stage, fit_path)
    except FileNotFoundError as error:
        raise StageError(f"asset: {error} (the lumitexels and fit stages must run first)") from None
    for where, arrays, keys in ((lumitexel_path, lumitexels, ("texel",)),
                                (fit_path, fit, ("cluster", "weights", "basis_params"))):
        missing = [key for key in keys if key not in arrays]
        if missing:
            raise StageError(f"asset: {where} has no data array(s) {missing}: re-run that stage")
    prim = stage.GetPrimAtPath(lumitexel_path)
    size = [prim.GetAttribute(f"svbrdf:texture{side}").Get() for side in ("Width", "Height")]
    if not all(isinstance(v, int) and v > 0 for v in size):
        raise StageError(f"asset: {lumitexel_path} lacks svbrdf:textureWidth / svbrdf:textureHeight")
    inputs = AssetInputs(
        texel=np.asarray(lumitexels["texel"], dtype=np.int64), cluster=np.asarray(fit["cluster"], dtype=np.int64),
        weights=np.asarray(fit["weights"], dtype=np.float32), basis_params=np.asarray(fit["basis_params"], dtype=np.float64),
        width=int(size[0]), height=int(size[1]), corner_st=_corner_st(stage),
        fit_figures=usdio.get_figures(stage.GetPrimAtPath(fit_path)),
        lumitexel_figures=usdio.get_figures(prim))
    _check_shapes(inputs)
    return inputs


def _corner_st(stage: Usd.Stage) -> np.ndarray | None:
    st = usdio.read_st(stage)
    if st is None:
        return None
    values, corners = st
    return values[corners]


def _check_shapes(inputs: AssetInputs) -> None:
    count = len(inputs.texel)
    params = inputs.basis_params
    if params.ndim != 4 or params.shape[2] != 3:
        raise StageError(f"asset: fit basis_params must be (C, B, 3, P), got {params.shape}")
    clusters, bases = params.shape[:2]
    problems = []
    if inputs.texel.shape != (count, 2):
        problems.append(f"lumitexel texel {inputs.texel.shape} is not (L, 2)")
    if inputs.cluster.shape != (count,):
        problems.append(f"fit cluster {inputs.cluster.shape} is not ({count},) (one per lumitexel)")
    if inputs.weights.shape != (count, bases):
        problems.append(f"fit weights {inputs.weights.shape} is not ({count}, {bases})")
    if count and (inputs.cluster.min() < 0 or inputs.cluster.max() >= clusters):
        problems.append(f"fit cluster ids outside 0..{clusters - 1}")
    if clusters >= textures.EMPTY_INDEX:
        problems.append(f"{clusters} clusters do not fit a uint16 index below {textures.EMPTY_INDEX}")
    if problems:
        raise StageError("asset: inconsistent upstream data: " + "; ".join(problems))


# --------------------------------------------------------------------------- maps
@dataclass
class Maps:
    """Files written under ``maps/`` (staging paths) and per-texel statistics."""

    index: Path
    weights: list
    preview: dict
    surface_texels: int
    gutter_texels: int
    filled_texels: int
    extra: list


def write_maps(folder: Path, inputs: AssetInputs, config: Config) -> Maps:
    """Compute and write every texture of the asset into ``folder``.

    Returns
    -------
    Maps (paths inside ``folder``).
    """
    coverage = None
    if config.fill_unmeasured and inputs.corner_st is not None:
        coverage = textures.chart_coverage(inputs.corner_st, inputs.width, inputs.height)
    cluster_image, weight_image, surface, filled = textures.texel_images(
        inputs.texel, inputs.cluster, inputs.weights, inputs.width, inputs.height, coverage)
    gutter = textures.gutter_mask(surface, config.gutter)
    sources = textures.nearest_known(surface, gutter, config.gutter)  # the index's and the previews' gutter
    index = textures.index_texture(cluster_image, surface, config.gutter, sources)
    index_path = textures.write_index(folder / f"index.{config.index_format}", index)

    clusters = inputs.shape[0]
    weight_paths = [textures.write_float(folder / f"weights_{c:02d}.exr", texture)
                    for c, texture in textures.weight_textures(index, weight_image, surface, clusters, config.gutter)]
    # (a comprehension, not a loop: a loop variable would keep the last map's buffer, 0.5 GB at
    # 2048², alive through the preview fit, the stage's peak)

    if config.preview == "fitted":
        values = textures.fitted_preview_values(inputs.basis_params, cluster_image, weight_image, surface)
    else:
        values = textures.preview_values(inputs.basis_params, cluster_image, weight_image, surface)
    preview = {}
    for key in PREVIEW_MAPS + (("residual",) if "residual" in values else ()):
        filled_map = textures.fill_from(values[key], sources)
        preview[key] = textures.write_float(folder / f"preview_{key}.exr", filled_map, "half")

    extra = []
    if config.tiled_copies:
        for path in [index_path, *weight_paths, *preview.values()]:
            copy = path.with_suffix(".tx")
            textures.make_tiled_copy(path, copy, mipmap=path != index_path)
            extra.append(copy)
    return Maps(index_path, weight_paths, preview, int(surface.sum()), int(gutter.sum()), filled, extra)


# --------------------------------------------------------------------------- the material
def _colours(values: np.ndarray) -> Vt.Vec3fArray:
    return Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(np.asarray(values, dtype=np.float32).reshape(-1, 3)))


def author_lafortune(material: UsdShade.Material, inputs: AssetInputs, index: str, weights: list[str],
                     uv_primvar: str = "st") -> None:
    """Apply ``LafortuneSVBRDFAPI`` to ``material`` and author every schema attribute.

    Parameters
    ----------
    index, weights : asset paths (layer-relative) of the index texture and weight textures.
    """
    prim = material.GetPrim()
    if not prim.ApplyAPI(SCHEMA):
        raise StageError(f"asset: cannot apply {SCHEMA} to {prim.GetPath()} (schema plugin not registered?)")
    clusters, bases, lobes = inputs.shape
    rho_d, cxy, cz, n = lafortune.split_params(inputs.basis_params)  # (C,B,3), (C,B,K,3) x 3
    values = {
        "lobeCount": lobes, "clusterCount": clusters, "basisCount": bases,
        "indexTexture": Sdf.AssetPath(index), "emptyIndex": textures.EMPTY_INDEX,
        "weightTextures": Sdf.AssetPathArray([Sdf.AssetPath(p) for p in weights]),
        # Row-major reshape: (C, B) -> c * B + b and (C, B, K) -> (c * B + b) * K + i.
        "diffuse": _colours(rho_d), "cxy": _colours(cxy), "cz": _colours(cz), "exponent": _colours(n),
        "uvPrimvar": uv_primvar,
    }
    values.update(_fit_statistics(inputs))
    for name, value in values.items():
        attr = prim.GetAttribute(f"lafortune:{name}")
        if not attr or not attr.Set(value):
            raise StageError(f"asset: cannot set lafortune:{name} on {prim.GetPath()}")


def _fit_statistics(inputs: AssetInputs) -> dict:
    """Schema ``fit:*`` values from the fit (and lumitexel) figures that exist."""
    figures = inputs.fit_figures
    out = {f"fit:{attr}": float(figures[key]) for key, attr in FIT_STATISTICS.items() if figures.get(key) is not None}
    out["fit:lumitexels"] = int(figures.get("lumitexels", len(inputs.texel)))
    for source in (figures, inputs.lumitexel_figures):
        if source.get("samples_per_lumitexel") is not None:
            out["fit:samplesPerLumitexel"] = float(source["samples_per_lumitexel"])
            break
        if source.get("samples") is not None and len(inputs.texel):
            out["fit:samplesPerLumitexel"] = float(source["samples"]) / len(inputs.texel)
            break
    return out


def author_preview(stage: Usd.Stage, material: UsdShade.Material, maps: dict[str, str],
                   uv_primvar: str = "st") -> UsdShade.Shader:
    """The UsdPreviewSurface fallback network (metallic workflow, metal mask) under ``material``.

    Parameters
    ----------
    maps : asset paths of the ``diffuse`` (linear RGB EXR), ``metallic``, ``roughness`` and
        ``ior`` textures.

    Returns
    -------
    The UsdPreviewSurface shader.
    """
    path = material.GetPath()
    reader = UsdShade.Shader.Define(stage, path.AppendChild("stReader"))
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set(uv_primvar)
    st = reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)

    surface = UsdShade.Shader.Define(stage, path.AppendChild("PreviewSurface"))
    surface.CreateIdAttr("UsdPreviewSurface")
    # Metallic workflow: Blender's importer ignores useSpecularWorkflow (docs/asset.md).
    surface.CreateInput("useSpecularWorkflow", Sdf.ValueTypeNames.Int).Set(0)
    channels = {"diffuse": ("diffuseColor", Sdf.ValueTypeNames.Color3f, "rgb", Sdf.ValueTypeNames.Float3),
                "metallic": ("metallic", Sdf.ValueTypeNames.Float, "r", Sdf.ValueTypeNames.Float),
                "roughness": ("roughness", Sdf.ValueTypeNames.Float, "r", Sdf.ValueTypeNames.Float),
                "ior": ("ior", Sdf.ValueTypeNames.Float, "r", Sdf.ValueTypeNames.Float)}
    for key, (input_name, input_type, output_name, output_type) in channels.items():
        texture = UsdShade.Shader.Define(stage, path.AppendChild(f"{key.capitalize()}Texture"))
        texture.CreateIdAttr("UsdUVTexture")
        texture.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(maps[key]))
        texture.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(st)
        # Every map is linear float EXR, the colour one included: "raw" means no decoding.
        texture.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("raw")
        texture.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set("clamp")
        texture.CreateInput("wrapT", Sdf.ValueTypeNames.Token).Set("clamp")
        output = texture.CreateOutput(output_name, output_type)
        surface.CreateInput(input_name, input_type).ConnectToSource(output)
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    return surface


def author_material(stage: Usd.Stage, name: str, inputs: AssetInputs, index: str, weights: list[str],
                    preview: dict[str, str]) -> UsdShade.Material:
    """Define ``/<name>/Looks/SVBRDF`` (schema + preview network) and bind it to the mesh."""
    path = usdio.material_path(name)
    usdio.define_scope(stage, path.GetParentPath())
    material = UsdShade.Material.Define(stage, path)
    material.GetPrim().SetDocumentation(
        "Spatially varying Lafortune BRDF (LafortuneSVBRDFAPI, docs/asset.md); the UsdPreviewSurface "
        "network (outputs:surface) and the OpenPBR MaterialX network (outputs:mtlx:surface) are "
        "approximations for renderers without the schema.")
    uv_primvar = "st"
    author_lafortune(material, inputs, index, weights, uv_primvar)
    author_preview(stage, material, preview, uv_primvar)
    openpbr.author_usd(stage, material, preview)
    mesh = stage.GetPrimAtPath(usdio.mesh_path(name))
    if not mesh or not mesh.IsA(UsdGeom.Mesh):
        raise StageError(f"asset: no mesh at {usdio.mesh_path(name)}: run ingest first")
    UsdShade.MaterialBindingAPI.Apply(mesh).Bind(material)
    return material


# --------------------------------------------------------------------------- usdz
#: MS-DOS time and date of 1980-01-01 00:00, the earliest a zip entry can hold.
_ZIP_EPOCH = (0, (1 << 5) | 1)


def pin_zip_dates(path: Path) -> Path:
    """Set every entry's modification time in a zip (usdz) file to :data:`_ZIP_EPOCH`, in place.

    USD's zip writer stamps each entry with its source file's mtime, so the same textures give a
    different package on every run. Only the two time fields of each local and central header
    change: data, offsets and the 64-byte alignment usdz requires are untouched.

    Raises
    ------
    StageError naming the file when it has no zip end-of-central-directory record.
    """
    data = bytearray(Path(path).read_bytes())
    end = data.rfind(b"PK\x05\x06")
    if end < 0:
        raise StageError(f"asset: {path} is not a zip file")
    count, _, start = struct.unpack_from("<HII", data, end + 10)
    entry = start
    for _ in range(count):
        if data[entry:entry + 4] != b"PK\x01\x02":
            raise StageError(f"asset: {path}: broken zip central directory")
        struct.pack_into("<HH", data, entry + 12, *_ZIP_EPOCH)
        names, extra, comment = struct.unpack_from("<HHH", data, entry + 28)
        (local,) = struct.unpack_from("<I", data, entry + 42)
        struct.pack_into("<HH", data, local + 10, *_ZIP_EPOCH)
        entry += 46 + names + extra + comment
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    temporary.write_bytes(data)
    os.replace(temporary, path)
    return path


def write_usdz(stage: Usd.Stage, name: str, maps_dir: Path, metrics: tuple[float, str],
               relative_maps: str = "./maps/") -> Path:
    """Package the published look (mesh + material + textures) as ``maps_dir/<name>.usdz``.

    The composed stage is flattened, the rig and pipeline scopes are dropped, and texture paths
    are rewritten relative to ``maps_dir``, where the package's root layer is written first.

    Parameters
    ----------
    metrics : (metersPerUnit, upAxis) of the object (the stage's root layer is anonymous and
        does not carry them; the stage layers do).
    """
    flat = stage.Flatten(addSourceFileComment=False)
    flat.pseudoRoot.SetInfo("metersPerUnit", float(metrics[0]))
    flat.pseudoRoot.SetInfo("upAxis", str(metrics[1]))
    for scope in (usdio.rig_path(name), usdio.root_path(name).AppendChild("Pipeline")):
        if flat.GetPrimAtPath(scope):
            edit = Sdf.BatchNamespaceEdit()
            edit.Add(scope, Sdf.Path.emptyPath)
            flat.Apply(edit)
    looks = flat.GetPrimAtPath(usdio.material_path(name).GetParentPath())

    def relocate(value):
        if isinstance(value, Sdf.AssetPath) and value.path.startswith(relative_maps):
            return Sdf.AssetPath("./" + value.path[len(relative_maps):])
        return value

    def visit(path):
        spec = flat.GetObjectAtPath(path)
        if isinstance(spec, Sdf.AttributeSpec) and spec.default is not None:
            value = spec.default
            if isinstance(value, Sdf.AssetPathArray):
                spec.default = Sdf.AssetPathArray([relocate(v) for v in value])
            else:
                spec.default = relocate(value)

    flat.Traverse(looks.path, visit)
    flat.defaultPrim = name
    root = maps_dir / f".{name}.published.usdc"
    flat.Export(str(root))
    package = maps_dir / f"{name}.usdz"
    try:
        if not UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(root)), str(package), f"{name}.usdc"):
            raise StageError(f"asset: could not write {package}")
    finally:
        root.unlink(missing_ok=True)
    return pin_zip_dates(package)


# --------------------------------------------------------------------------- run
def run(ctx, config: Config) -> dict:
    """Write the maps and author the Material; returns the key figures (texel counts, sizes)."""
    inputs = read_inputs(ctx.stage, ctx.name)
    folder = ctx.output_dir("maps")
    maps = write_maps(folder, inputs, config)
    author_material(ctx.stage, ctx.name, inputs, ctx.asset_path(maps.index),
                    [ctx.asset_path(p) for p in maps.weights],
                    {key: ctx.asset_path(p) for key, p in maps.preview.items()})
    clusters, bases, lobes = inputs.shape
    figures = {"clusters": clusters, "basis": bases, "lobes": lobes,
               "texture_width": inputs.width, "texture_height": inputs.height,
               "surface_texels": maps.surface_texels, "gutter_texels": maps.gutter_texels,
               "filled_texels": maps.filled_texels,
               "maps": 1 + len(maps.weights) + len(maps.preview) + len(maps.extra)}
    if config.usdz:
        write_usdz(ctx.stage, ctx.name, folder, ctx.metrics)
        figures["usdz"] = True
    usdio.set_figures(ctx.pipeline_prim(), figures)
    return figures
