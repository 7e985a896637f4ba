"""Small helpers to read the object's USD stage and author a stage's layer.

Prim layout of an object ``<name>`` (every stage writes under these paths):

``/<name>``                  Xform, kind = component, the asset's defaultPrim
``/<name>/Geom/Mesh``        UsdGeomMesh (mesh layer; ``primvars:st`` from the lumitexel layer)
``/<name>/Looks/SVBRDF``     Material with LafortuneSVBRDFAPI + UsdPreviewSurface (asset layer)
``/<name>/Rig``              Scope of the capture: one UsdGeomCamera and one light per shot
``/<name>/Rig/shot_000``     Camera;  ``/<name>/Rig/shot_000/Light`` its light
``/<name>/Pipeline/<Stage>`` Scope per stage: its key figures and data-file asset paths

The rig and pipeline scopes are separate from geometry and looks, so a published asset can
leave them out. The asset interface ``<name>.usda`` switches the rig off by default: its root
prim has the variant set ``rig`` (:data:`RIG_VARIANT_SET`) whose ``off`` variant (the default
selection) deactivates ``/<name>/Rig`` and whose ``on`` variant keeps it. Pipeline code that
needs the shots opens the object with the rig on (:func:`select_rig`,
``ObjectFolder.open_stage``); the stages compose the stage layers directly and always see it.

Data files (numpy arrays) are referenced with ``asset svbrdf:data:<array>`` attributes on the
stage's pipeline prim, relative to the layer that authors them, and read memory-mapped.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux

from . import conventions
from .geometry.mesh import TriangleMesh
from .manifest import Bracket, Camera, Light, Shot

DATA_PREFIX = "svbrdf:data:"


# --------------------------------------------------------------------------- paths
def root_path(name: str) -> Sdf.Path:
    return Sdf.Path(f"/{name}")


def mesh_path(name: str) -> Sdf.Path:
    return Sdf.Path(f"/{name}/Geom/Mesh")


def rig_path(name: str) -> Sdf.Path:
    return Sdf.Path(f"/{name}/Rig")


#: The interface's variant set that switches the capture rig on and off, its variants and default.
RIG_VARIANT_SET = "rig"
RIG_OFF, RIG_ON = "off", "on"


def material_path(name: str) -> Sdf.Path:
    return Sdf.Path(f"/{name}/Looks/SVBRDF")


def pipeline_path(name: str, stage_name: str) -> Sdf.Path:
    return Sdf.Path(f"/{name}/Pipeline/{stage_name.capitalize()}")


def asset_name(stage: Usd.Stage) -> str:
    """The object's name: the stage's default prim (or first root prim)."""
    prim = stage.GetDefaultPrim()
    if not prim:
        prim = next(iter(stage.GetPseudoRoot().GetChildren()))
    return prim.GetName()


def author_rig_variants(stage: Usd.Stage, name: str) -> None:
    """Author the ``rig`` variant set on ``/<name>`` of an asset interface, selecting ``off``.

    ``off`` deactivates ``/<name>/Rig`` (a variant opinion is stronger than the payload that
    defines the rig), so the published asset carries no cameras and lights into a user's scene;
    ``on`` adds nothing and the rig composes as the stage layers author it.
    """
    variants = stage.GetPrimAtPath(root_path(name)).GetVariantSets().AddVariantSet(RIG_VARIANT_SET)
    for variant in (RIG_OFF, RIG_ON):
        variants.AddVariant(variant)
    variants.SetVariantSelection(RIG_OFF)
    with variants.GetVariantEditContext():
        stage.OverridePrim(rig_path(name)).SetActive(False)


def select_rig(stage: Usd.Stage, on: bool = True) -> Usd.Stage:
    """Switch the capture rig of an opened asset interface on (or off) for this stage only.

    The selection is authored in the stage's session layer: the files are not changed. A stage
    without the ``rig`` variant set (the stage layers composed directly) is left as it is.
    """
    root = stage.GetDefaultPrim()
    if root and root.GetVariantSets().HasVariantSet(RIG_VARIANT_SET):
        with Usd.EditContext(stage, stage.GetSessionLayer()):
            root.GetVariantSets().GetVariantSet(RIG_VARIANT_SET).SetVariantSelection(RIG_ON if on else RIG_OFF)
    return stage


def _rig_prim(stage: Usd.Stage) -> Usd.Prim:
    """``/<name>/Rig``, or a FileNotFoundError saying how to get it."""
    name = asset_name(stage)
    rig = stage.GetPrimAtPath(rig_path(name))
    if rig and not rig.IsActive():
        raise FileNotFoundError(
            f"{stage.GetRootLayer().identifier}: the capture rig {rig_path(name)} is switched off "
            f"(variant set {RIG_VARIANT_SET!r} of /{name} selects {RIG_OFF!r} by default); open it with "
            f"usdio.select_rig(stage) or ObjectFolder.open_stage(), or select {RIG_VARIANT_SET}={RIG_ON} in usdview")
    if not rig:
        raise FileNotFoundError("the stage has no capture rig: run ingest first")
    return rig


# --------------------------------------------------------------------------- matrices
def to_gf_matrix(matrix: np.ndarray) -> Gf.Matrix4d:
    """Column-vector ``(4, 4)`` numpy matrix -> USD's row-vector ``Gf.Matrix4d`` (transpose)."""
    return Gf.Matrix4d(np.asarray(matrix, dtype=np.float64).T.tolist())


def from_gf_matrix(matrix: Gf.Matrix4d) -> np.ndarray:
    """USD row-vector ``Gf.Matrix4d`` -> column-vector ``(4, 4)`` numpy matrix."""
    return np.array(matrix, dtype=np.float64).T


# --------------------------------------------------------------------------- authoring
def define_scope(stage: Usd.Stage, path: Sdf.Path) -> Usd.Prim:
    """Define ``path`` and any undefined ancestors as Scopes (``/<name>`` stays an Xform)."""
    for prefix in path.GetPrefixes():
        prim = stage.GetPrimAtPath(prefix)
        if not prim or not prim.IsDefined():
            if prefix.pathElementCount == 1:
                UsdGeom.Xform.Define(stage, prefix)
            else:
                UsdGeom.Scope.Define(stage, prefix)
    return stage.GetPrimAtPath(path)


def set_figures(prim: Usd.Prim, figures: dict, namespace: str = "svbrdf:figures:") -> None:
    """Author scalar key figures (int, float, str, bool) as attributes under ``namespace``."""
    for key, value in figures.items():
        if isinstance(value, bool):
            prim.CreateAttribute(namespace + key, Sdf.ValueTypeNames.Bool).Set(value)
        elif isinstance(value, (int, np.integer)):
            prim.CreateAttribute(namespace + key, Sdf.ValueTypeNames.Int64).Set(int(value))
        elif isinstance(value, (float, np.floating)):
            prim.CreateAttribute(namespace + key, Sdf.ValueTypeNames.Double).Set(float(value))
        elif isinstance(value, str):
            prim.CreateAttribute(namespace + key, Sdf.ValueTypeNames.String).Set(value)


def get_figures(prim: Usd.Prim, namespace: str = "svbrdf:figures:") -> dict:
    """Read back the attributes written by :func:`set_figures`."""
    return {attr.GetName()[len(namespace):]: attr.Get()
            for attr in prim.GetAttributes() if attr.GetName().startswith(namespace)}


def set_data_paths(prim: Usd.Prim, files: dict[str, str]) -> None:
    """Author ``asset svbrdf:data:<key>`` attributes; ``files`` maps key -> layer-relative path."""
    for key, relative in files.items():
        prim.CreateAttribute(DATA_PREFIX + key, Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(relative))


def read_arrays(stage: Usd.Stage, path: Sdf.Path, mmap: bool = True) -> dict[str, np.ndarray]:
    """Load every ``svbrdf:data:*`` array of a pipeline prim (memory-mapped ``.npy``).

    Raises
    ------
    FileNotFoundError naming the prim when the stage that writes it has not run.
    """
    prim = stage.GetPrimAtPath(path)
    if not prim:
        raise FileNotFoundError(f"{path} is not on the stage: run the stage that writes it first")
    arrays = {}
    for attr in prim.GetAttributes():
        name = attr.GetName()
        if name.startswith(DATA_PREFIX):
            resolved = attr.Get().resolvedPath
            if not resolved:
                raise FileNotFoundError(f"{path}.{name}: data file {attr.Get().path} not found")
            arrays[name[len(DATA_PREFIX):]] = np.load(resolved, mmap_mode="r" if mmap else None)
    return arrays


# --------------------------------------------------------------------------- reading back
def read_mesh(stage: Usd.Stage) -> TriangleMesh:
    """The object's mesh in world coordinates (points transformed by the prim's local-to-world).

    ``uvs`` is left None here: the atlas lives in ``primvars:st``, see :func:`read_st`.
    """
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(mesh_path(asset_name(stage))))
    if not mesh:
        raise FileNotFoundError("the stage has no mesh: run ingest first")
    transform = from_gf_matrix(mesh.ComputeLocalToWorldTransform(Usd.TimeCode.Default()))
    points = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64)
    faces = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), dtype=np.int32).reshape(-1, 3)
    normals = np.asarray(mesh.GetNormalsAttr().Get(), dtype=np.float64)
    points = points @ transform[:3, :3].T + transform[:3, 3]
    normals = normals @ np.linalg.inv(transform[:3, :3])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return TriangleMesh(points, faces, normals, True, None)


def read_st(stage: Usd.Stage) -> tuple[np.ndarray, np.ndarray] | None:
    """The mesh's ``st`` primvar as per-corner values: ``(uv (k, 2) float64, corner_index (nf, 3))``.

    Returns None when no stage has authored UVs yet.
    """
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(mesh_path(asset_name(stage))))
    primvar = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    if not primvar or not primvar.HasValue():
        return None
    values = np.asarray(primvar.Get(), dtype=np.float64)
    faces = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), dtype=np.int32).reshape(-1, 3)
    if primvar.GetInterpolation() == UsdGeom.Tokens.faceVarying:
        indices = np.asarray(primvar.GetIndices(), dtype=np.int32) if primvar.IsIndexed() else np.arange(faces.size, dtype=np.int32)
        return values, indices.reshape(-1, 3)
    indices = np.asarray(primvar.GetIndices(), dtype=np.int32) if primvar.IsIndexed() else None
    return values, (faces if indices is None else indices[faces])


def capture_settings(stage: Usd.Stage) -> dict:
    """Radiometric settings of the capture, from the rig scope: ``color_space``, ``saturation``."""
    rig = _rig_prim(stage)
    saturation = rig.GetAttribute("svbrdf:saturation").Get()
    return {"color_space": rig.GetAttribute("svbrdf:colorSpace").Get(),
            "saturation": None if saturation is None or saturation <= 0 else float(saturation)}


def _camera_from_prim(prim: Usd.Prim) -> Camera:
    camera = UsdGeom.Camera(prim)
    width, height = prim.GetAttribute("svbrdf:width").Get(), prim.GetAttribute("svbrdf:height").Get()
    fx, fy, cx, cy = conventions.pinhole_from_usd_lens(
        camera.GetFocalLengthAttr().Get(), camera.GetHorizontalApertureAttr().Get(),
        camera.GetVerticalApertureAttr().Get(), camera.GetHorizontalApertureOffsetAttr().Get(),
        camera.GetVerticalApertureOffsetAttr().Get(), width, height)
    camera_to_world = from_gf_matrix(camera.ComputeLocalToWorldTransform(Usd.TimeCode.Default()))
    distortion = prim.GetAttribute("svbrdf:distortion").Get()
    return Camera(int(width), int(height), fx, fy, cx, cy,
                  conventions.world_to_camera_from_usd(camera_to_world),
                  tuple(float(x) for x in distortion) if distortion else (0.0,) * 5)


def _light_from_prim(prim: Usd.Prim) -> Light:
    light = UsdLux.LightAPI(prim)
    colour = np.array(light.GetColorAttr().Get(), dtype=np.float64)
    intensity = colour * light.GetIntensityAttr().Get()
    transform = from_gf_matrix(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default()))
    if prim.IsA(UsdLux.DistantLight):
        # A distant light shines along its local -z: the direction towards the light is +z.
        direction = transform[:3, 2] / np.linalg.norm(transform[:3, 2])
        return Light("directional", intensity, direction=direction)
    return Light("point", intensity, position=transform[:3, 3].copy())


def read_shots(stage: Usd.Stage) -> list[Shot]:
    """Every shot of the rig, as authored by ingest (and overridden by later stages, e.g. poses).

    Images resolve to absolute paths; ``image`` is the working image of the shot (the merged HDR
    when the hdr stage has run), ``brackets`` the original exposures.
    """
    rig = _rig_prim(stage)
    shots = []
    for prim in rig.GetChildren():
        if not prim.IsA(UsdGeom.Camera):
            continue
        image_attr = prim.GetAttribute("svbrdf:image")
        image = image_attr.Get() if image_attr else None
        brackets = ()
        bracket_images = prim.GetAttribute("svbrdf:brackets:images")
        if bracket_images and bracket_images.Get():
            exposures = prim.GetAttribute("svbrdf:brackets:exposures").Get()
            brackets = tuple(Bracket(Path(a.resolvedPath), float(e)) for a, e in zip(bracket_images.Get(), exposures))
        exposure = prim.GetAttribute("svbrdf:exposure").Get()
        mask_attr = prim.GetAttribute("svbrdf:mask")
        mask = mask_attr.Get() if mask_attr else None
        shots.append(Shot(int(prim.GetAttribute("svbrdf:shotIndex").Get()), _camera_from_prim(prim),
                          _light_from_prim(prim.GetChild("Light")),
                          Path(image.resolvedPath) if image and image.path else None,
                          1.0 if exposure is None else float(exposure), brackets,
                          Path(mask.resolvedPath) if mask and mask.path else None))
    return sorted(shots, key=lambda shot: shot.index)


def validation_errors(stage: Usd.Stage) -> list[str]:
    """Every error of all registered ``UsdValidation`` validators on ``stage``, as strings.

    The MaterialX node definitions of the OpenPBR network are registered with Sdr first
    (:func:`pipeline.exports.openpbr.register_node_definitions`: usd-core has no usdMtlx).
    """
    from pxr import UsdValidation

    from .exports.openpbr import register_node_definitions

    register_node_definitions()
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    return [f"{e.GetValidator().GetMetadata().name if e.GetValidator() else ''}: {e.GetMessage()}"
            for e in errors if e.GetType() == UsdValidation.ValidationErrorType.Error]
