"""glTF 2.0 binary (``.glb``) of the GGX fallback: metallic-roughness with ``KHR_materials_ior``
and ``KHR_materials_specular``, 8-bit PNG textures.

The mesh and the maps are read from the asset's USD file as a DCC reads them
(:func:`pipeline.render.asset.load_preview`): the UsdPreviewSurface inputs become

==========================  ==================================================================
glTF                        from
==========================  ==================================================================
``baseColorTexture``        base colour (``diffuseColor``), sRGB-encoded PNG (glTF's rule)
``metallicRoughnessTexture`` G = roughness, B = metallic (linear PNG)
``KHR_materials_ior``       ior 1.5 (glTF's default F0 of 0.04; glTF has no ior texture)
``KHR_materials_specular``  ``specularColorTexture`` x ``specularColorFactor`` = the texel's
                            dielectric F0 over 0.04 (see :func:`material_images`)
==========================  ==================================================================

glTF is +Y up and in metres: a Z-up stage is turned by -90 degrees about X and scaled by its
``metersPerUnit``. glTF's texture coordinates have (0, 0) at the image's *upper*-left corner,
USD's at the lower-left: ``uv = (s, 1 - t)``, with the images written top row first as usual.
Triangle corners that share position, normal and uv share a vertex.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from ..imageio import WORKING_SPACE, convert_colour, write_image
from .packages import ExportError

#: glTF extensions the file uses (all listed in ``extensionsUsed``, none required).
EXTENSIONS = ("KHR_materials_ior", "KHR_materials_specular")
#: glTF sampler wrap mode CLAMP_TO_EDGE and filters LINEAR / LINEAR_MIPMAP_LINEAR.
CLAMP, LINEAR, LINEAR_MIPMAP_LINEAR = 33071, 9729, 9987


def _png(pixels: np.ndarray) -> bytes:
    """8-bit PNG bytes of ``pixels (h, w, c)`` in [0, 1] (rows top first), through OIIO."""
    with tempfile.TemporaryDirectory(prefix="svbrdf-gltf-") as work:
        return write_image(Path(work) / "map.png", np.clip(pixels, 0.0, 1.0), "uint8").read_bytes()


def _up_axis_rotation(up_axis: str) -> np.ndarray:
    """3x3 rotation from the stage's frame to glTF's (+Y up)."""
    if up_axis == "Y":
        return np.eye(3)
    return np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # Z up -> Y up


def mesh_arrays(preview, meters_per_unit: float, up_axis: str):
    """Shared vertices of the asset's triangles in glTF's frame.

    Returns
    -------
    positions, normals : (n, 3) float32; uvs : (n, 2) float32 (glTF orientation);
    indices : (nf * 3,) uint32.
    """
    from .packages import shared_vertices

    positions, normals, st, indices = shared_vertices(preview, _up_axis_rotation(up_axis), meters_per_unit)
    uvs = np.column_stack([st[:, 0], 1.0 - st[:, 1]]).astype(np.float32)
    return positions, normals, uvs, indices


#: The dielectric F0 of glTF's default ior (1.5): KHR_materials_specular scales it.
GLTF_F0 = 0.04


def material_images(preview) -> tuple[dict[str, np.ndarray], float]:
    """The three texture images (float, [0, 1], rows top first) and the specular colour factor.

    The texel's dielectric F0 travels through ``KHR_materials_specular``: glTF's
    ``dielectric_f0 = min(0.04 specularColorFactor specularColorTexture, 1)`` at ior 1.5, with a
    grey ``specularColorTexture`` ``F0 / (0.04 k)`` and ``specularColorFactor`` ``k`` (the
    largest F0 over 0.04). That texture is sRGB-encoded, as glTF's colour textures are, which
    keeps 8 bits fine at the small F0 of most dielectrics (~4 % steps at F0 0.04).
    """
    from ..brdf import ggx

    inputs = {name: np.asarray(value, dtype=np.float32) for name, value in preview.inputs.items()}
    for name in ("diffuseColor", "metallic", "roughness", "ior"):
        if inputs[name].ndim != 3:
            raise ExportError(f"{preview.material_prim}: inputs:{name} is a constant; the glTF export reads the maps")
    rough, metal = inputs["roughness"][..., 0], inputs["metallic"][..., 0]
    if rough.shape != metal.shape:
        raise ExportError(f"{preview.material_prim}: roughness and metallic maps differ in size")
    srgb = lambda linear: np.clip(convert_colour(linear, WORKING_SPACE, "srgb_tx"), 0.0, 1.0)  # noqa: E731
    base = srgb(inputs["diffuseColor"][..., :3])
    metallic_roughness = np.stack([np.ones_like(rough), rough, metal], axis=-1)
    f0 = ggx.ior_to_f0(np.clip(inputs["ior"][..., 0], 1.0, None))
    factor = max(float(f0.max()) / GLTF_F0, 1e-6)
    specular = srgb(np.repeat((f0 / (GLTF_F0 * factor))[..., None], 3, axis=-1).astype(np.float32))
    return {"baseColor": base, "metallicRoughness": metallic_roughness, "specularColor": specular}, factor


def _add_view(gl, blob: bytearray, views: list, data: bytes, target: int | None = None) -> int:
    """Append ``data`` to the binary buffer (4-byte aligned) as a new buffer view; its index."""
    while len(blob) % 4:
        blob.append(0)
    views.append(gl.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data), target=target))
    blob.extend(data)
    return len(views) - 1


def _geometry_buffers(gl, positions, normals, uvs, indices):
    """The buffer, its views and the accessors 0-3 (POSITION, NORMAL, TEXCOORD_0, indices)."""
    blob, views, accessors = bytearray(), [], []
    for array, kind in ((positions, gl.VEC3), (normals, gl.VEC3), (uvs, gl.VEC2)):
        view = _add_view(gl, blob, views, array.tobytes(), gl.ARRAY_BUFFER)
        bounds = {"min": array.min(axis=0).tolist(), "max": array.max(axis=0).tolist()} if array is positions else {}
        accessors.append(gl.Accessor(bufferView=view, componentType=gl.FLOAT, count=len(array), type=kind, **bounds))
    view = _add_view(gl, blob, views, indices.tobytes(), gl.ELEMENT_ARRAY_BUFFER)
    accessors.append(gl.Accessor(bufferView=view, componentType=gl.UNSIGNED_INT, count=len(indices), type=gl.SCALAR))
    return blob, views, accessors


def export_gltf(asset_file: str | Path, out_dir: str | Path) -> Path:
    """Write ``OUT/<name>.glb`` (see the module).

    Returns
    -------
    The ``.glb`` path.
    """
    import pygltflib as gl
    from pxr import UsdGeom

    from .. import usdio
    from ..render.asset import load_preview
    from .packages import open_asset

    stage = open_asset(asset_file)
    name = usdio.asset_name(stage)
    preview = load_preview(stage)
    positions, normals, uvs, indices = mesh_arrays(preview, UsdGeom.GetStageMetersPerUnit(stage),
                                                   UsdGeom.GetStageUpAxis(stage))
    images, specular_factor = material_images(preview)

    blob, views, accessors = _geometry_buffers(gl, positions, normals, uvs, indices)
    image_list, textures = [], {}
    for key, pixels in images.items():
        image_list.append(gl.Image(bufferView=_add_view(gl, blob, views, _png(pixels)), mimeType="image/png", name=key))
        textures[key] = len(image_list) - 1

    material = gl.Material(
        name=f"{name}_SVBRDF_fallback",
        pbrMetallicRoughness=gl.PbrMetallicRoughness(
            baseColorTexture=gl.TextureInfo(index=textures["baseColor"]),
            metallicRoughnessTexture=gl.TextureInfo(index=textures["metallicRoughness"]),
            metallicFactor=1.0, roughnessFactor=1.0),
        extensions={"KHR_materials_ior": {"ior": 1.5},
                    "KHR_materials_specular": {"specularFactor": 1.0,
                                               "specularColorFactor": [specular_factor] * 3,
                                               "specularColorTexture": {"index": textures["specularColor"]}}})
    gltf = gl.GLTF2(
        asset=gl.Asset(version="2.0", generator="svbrdf-pipeline"),
        scene=0, scenes=[gl.Scene(nodes=[0])], nodes=[gl.Node(mesh=0, name=name)],
        meshes=[gl.Mesh(name=name, primitives=[gl.Primitive(
            attributes=gl.Attributes(POSITION=0, NORMAL=1, TEXCOORD_0=2), indices=3, material=0)])],
        materials=[material], accessors=accessors, bufferViews=views,
        buffers=[gl.Buffer(byteLength=0)], images=image_list,
        samplers=[gl.Sampler(magFilter=LINEAR, minFilter=LINEAR_MIPMAP_LINEAR, wrapS=CLAMP, wrapT=CLAMP)],
        textures=[gl.Texture(source=i, sampler=0) for i in range(len(image_list))],
        extensionsUsed=list(EXTENSIONS))
    while len(blob) % 4:
        blob.append(0)
    gltf.buffers[0].byteLength = len(blob)
    gltf.set_binary_blob(bytes(blob))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{name}.glb"
    temporary = out_dir / f".{name}.glb.tmp"
    gltf.save_binary(str(temporary))
    temporary.replace(path)
    return path
