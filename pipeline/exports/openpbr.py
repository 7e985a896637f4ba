"""OpenPBR Surface network on the preview maps: authored in USD and written as a ``.mtlx``.

Renderers that read MaterialX networks in USD (Houdini/Karma, RenderMan, Omniverse, Arnold)
look for ``outputs:mtlx:surface`` on the Material. The network here is the UsdPreviewSurface
fallback's content in OpenPBR terms, read from the same maps:

==========================  =========================  ====================================
OpenPBR input               node                       map
==========================  =========================  ====================================
``base_color``              ``ND_image_color3``        ``preview_diffuse.exr`` (linear)
``base_metalness``          ``ND_image_float``         ``preview_metallic.exr``
``specular_roughness``      ``ND_image_float``         ``preview_roughness.exr``
``specular_ior``            ``ND_image_float``         ``preview_ior.exr``
==========================  =========================  ====================================

with ``base_weight`` = ``specular_weight`` = 1 and a white ``specular_color``: the
metallic-roughness GGX of :mod:`pipeline.brdf.ggx` (OpenPBR's roughness is squared into alpha
as UsdPreviewSurface's is). Every image node reads ``ND_texcoord_vector2`` (index 0, the mesh's
``st``; MaterialX and USD both put texture coordinate (0, 0) at the image's lower-left corner),
clamps at the border and takes the file as linear Rec.709 (``lin_rec709``: the maps are data or
already linear).

usd-core has no usdMtlx plugin, so the USD prims are authored by their node definition ids
(``info:id``); :func:`network` is the one description both writers follow, and
:func:`mtlx_document` builds the MaterialX document that ``MaterialX`` itself validates and
generates GLSL, OSL and MDL from (``tests/exports/test_exports.py``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

#: Node definition of the surface shader.
SURFACE_NODEDEF = "ND_open_pbr_surface_surfaceshader"
#: Colour space of every image (MaterialX name; the maps are linear).
COLOR_SPACE = "lin_rec709"
#: Preview map -> (OpenPBR input, its type, image node definition).
MAP_INPUTS = {"diffuse": ("base_color", "color3", "ND_image_color3"),
              "metallic": ("base_metalness", "float", "ND_image_float"),
              "roughness": ("specular_roughness", "float", "ND_image_float"),
              "ior": ("specular_ior", "float", "ND_image_float")}
#: OpenPBR inputs set to constants.
CONSTANTS = {"base_weight": ("float", 1.0), "specular_weight": ("float", 1.0),
             "specular_color": ("color3", (1.0, 1.0, 1.0))}


@dataclass
class Node:
    """One node of the network: its name, node definition id, constant and connected inputs.

    Attributes
    ----------
    name : prim / node name.
    nodedef : MaterialX node definition (``info:id`` in USD).
    output : (name, type) of the node's output.
    values : input name -> (type, value); a ``filename`` value is a map file path.
    connections : input name -> (type, upstream node name).
    """

    name: str
    nodedef: str
    output: tuple[str, str]
    values: dict = field(default_factory=dict)
    connections: dict = field(default_factory=dict)


def network(maps: dict[str, str]) -> list[Node]:
    """The OpenPBR network on the preview maps, upstream nodes first.

    Parameters
    ----------
    maps : preview map key (``diffuse``, ``metallic``, ``roughness``, ``ior``) -> file path as
        it should appear in the written file (layer- or document-relative).
    """
    nodes = [Node("mtlx_texcoord", "ND_texcoord_vector2", ("out", "vector2"), {"index": ("integer", 0)})]
    surface = Node("OpenPBRSurface", SURFACE_NODEDEF, ("out", "surfaceshader"), dict(CONSTANTS))
    for key, (input_name, kind, nodedef) in MAP_INPUTS.items():
        image = Node(f"mtlx_{key}", nodedef, ("out", kind),
                     {"file": ("filename", maps[key]), "uaddressmode": ("string", "clamp"),
                      "vaddressmode": ("string", "clamp")},
                     {"texcoord": ("vector2", "mtlx_texcoord")})
        nodes.append(image)
        surface.connections[input_name] = (kind, image.name)
    nodes.append(surface)
    return nodes


# --------------------------------------------------------------------------- USD
def _usd_type(kind: str):
    from pxr import Sdf

    return {"float": Sdf.ValueTypeNames.Float, "color3": Sdf.ValueTypeNames.Color3f,
            "vector2": Sdf.ValueTypeNames.Float2, "integer": Sdf.ValueTypeNames.Int,
            "string": Sdf.ValueTypeNames.String, "filename": Sdf.ValueTypeNames.Asset,
            "surfaceshader": Sdf.ValueTypeNames.Token}[kind]


def author_usd(stage, material, maps: dict[str, str]):
    """Author the network under ``material`` and connect it to ``outputs:mtlx:surface``.

    Parameters
    ----------
    stage : the ``Usd.Stage`` being written; material : its ``UsdShade.Material``.
    maps : preview map key -> layer-relative asset path.

    Returns
    -------
    The OpenPBR surface ``UsdShade.Shader``.
    """
    from pxr import Gf, Sdf, UsdShade

    shaders = {}
    for node in network(maps):
        shader = UsdShade.Shader.Define(stage, material.GetPath().AppendChild(node.name))
        shader.CreateIdAttr(node.nodedef)
        for name, (kind, value) in node.values.items():
            attr = shader.CreateInput(name, _usd_type(kind))
            if kind == "filename":
                attr.Set(Sdf.AssetPath(value))
                attr.GetAttr().SetColorSpace(COLOR_SPACE)
            elif kind == "color3":
                attr.Set(Gf.Vec3f(*value))
            else:
                attr.Set(value)
        for name, (kind, upstream) in node.connections.items():
            source = shaders[upstream]
            shader.CreateInput(name, _usd_type(kind)).ConnectToSource(
                source.ConnectableAPI(), "out")
        out_name, out_kind = node.output
        shader.CreateOutput(out_name, _usd_type(out_kind))
        shaders[node.name] = shader
    surface = shaders["OpenPBRSurface"]
    material.CreateSurfaceOutput("mtlx").ConnectToSource(surface.ConnectableAPI(), "out")
    return surface


# --------------------------------------------------------------------------- MaterialX
def mtlx_document(maps: dict[str, str], material_name: str = "SVBRDF"):
    """The same network as a MaterialX document (``surfacematerial`` named ``material_name``).

    Returns
    -------
    ``MaterialX.Document`` (the standard libraries are imported only for validation, see
    :func:`validate`).
    """
    import MaterialX as mx

    doc = mx.createDocument()
    doc.setColorSpace(COLOR_SPACE)
    created = {}
    for node in network(maps):
        category = node.nodedef[3:].rsplit("_", 1)[0] if node.nodedef != SURFACE_NODEDEF else "open_pbr_surface"
        element = doc.addNode(category, node.name, node.output[1])
        element.setNodeDefString(node.nodedef)
        for name, (kind, value) in node.values.items():
            attr = element.setInputValue(name, mx.Color3(*value) if kind == "color3" else value, kind)
            if kind == "filename":
                attr.setColorSpace(COLOR_SPACE)
        for name, (kind, upstream) in node.connections.items():
            element.addInput(name, kind).setConnectedNode(created[upstream])
        created[node.name] = element
    material = doc.addMaterialNode(material_name, created["OpenPBRSurface"])
    material.setNodeDefString("ND_surfacematerial")
    return doc


def standard_libraries():
    """MaterialX's standard data libraries (the node definitions, OpenPBR's included)."""
    import MaterialX as mx

    library = mx.createDocument()
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), library)
    return library


def validate(doc) -> tuple[bool, str]:
    """``doc.validate()`` with the standard libraries imported: (ok, message)."""
    import MaterialX as mx

    checked = mx.createDocument()
    checked.copyContentFrom(doc)
    checked.importLibrary(standard_libraries())
    return checked.validate()


def write_mtlx(path: str | Path, maps: dict[str, str], material_name: str = "SVBRDF") -> Path:
    """Write the network as ``path`` (map paths as given, e.g. relative to the file).

    Raises
    ------
    ValueError with MaterialX's message when the document does not validate.
    """
    import MaterialX as mx

    doc = mtlx_document(maps, material_name)
    ok, message = validate(doc)
    if not ok:
        raise ValueError(f"{path}: the OpenPBR network does not validate: {message}")
    path = Path(path)
    temporary = path.with_name(f".{path.name}.tmp")
    mx.writeToXmlFile(doc, str(temporary))
    temporary.replace(path)
    return path


#: MaterialX shader generators by target name (module, class).
GENERATORS = {"glsl": ("PyMaterialXGenGlsl", "GlslShaderGenerator"),
              "osl": ("PyMaterialXGenOsl", "OslShaderGenerator"),
              "mdl": ("PyMaterialXGenMdl", "MdlShaderGenerator")}


def generate(doc, target: str) -> str:
    """Shader source for the document's material with MaterialX's own ``target`` generator.

    Parameters
    ----------
    target : "glsl" (pixel stage), "osl" or "mdl".

    Returns
    -------
    The generated source code.
    """
    import importlib

    import MaterialX as mx
    from MaterialX import PyMaterialXGenShader as mx_gen

    module_name, class_name = GENERATORS[target]
    generator = getattr(importlib.import_module(f"MaterialX.{module_name}"), class_name).create()
    document = mx.createDocument()
    document.copyContentFrom(doc)
    document.importLibrary(standard_libraries())
    context = mx_gen.GenContext(generator)
    context.registerSourceCodeSearchPath(mx.getDefaultDataSearchPath())
    element = document.getMaterialNodes()[0]
    shader = generator.generate(element.getName(), element, context)
    stage = mx_gen.PIXEL_STAGE if target == "glsl" else shader.getStage(0).getName()
    return shader.getSourceCode(stage)


# --------------------------------------------------------------------------- Sdr definitions
#: MaterialX type -> Sdf value type name (the types of the network's inputs and outputs).
_SDF_TYPES = {"float": "Float", "color3": "Color3f", "color4": "Color4f", "vector2": "Float2",
              "vector3": "Float3", "vector4": "Float4", "integer": "Int", "boolean": "Bool",
              "string": "String", "filename": "Asset", "surfaceshader": "Token", "matrix33": "Matrix3d",
              "matrix44": "Matrix4d", "integerarray": "IntArray", "floatarray": "FloatArray"}
_registered: list = []


def register_node_definitions() -> None:
    """Make the network's MaterialX node definitions known to USD's shader registry (Sdr).

    usd-core ships no usdMtlx plugin, so ``ND_open_pbr_surface_surfaceshader`` and the image
    nodes are unknown to Sdr, and ``UsdValidation``'s ShaderSdrCompliance check reports every
    prim of the network. This writes, once per process, a UsdShade shader-definition layer
    generated from MaterialX's own standard libraries (inputs, outputs and types read from the
    node definitions; the implementation is the library's ``.mtlx`` file) and adds its
    discovery results to the registry, which is what usdMtlx's discovery would provide.
    """
    if _registered:
        return
    import atexit
    import shutil
    import tempfile

    from pxr import Sdf, Sdr, Usd, UsdShade

    library = standard_libraries()
    folder = Path(tempfile.mkdtemp(prefix="svbrdf-mtlx-defs-"))
    atexit.register(shutil.rmtree, folder, True)
    path = folder / "mtlxShaderDefs.usda"
    stage = Usd.Stage.CreateNew(str(path))
    shaders = []
    for nodedef_name in sorted({node.nodedef for node in network({k: "" for k in MAP_INPUTS})}):
        nodedef = library.getNodeDef(nodedef_name)
        shader = UsdShade.Shader.Define(stage, Sdf.Path("/" + nodedef_name))
        shader.CreateIdAttr(nodedef_name)
        shader.SetSourceAsset(Sdf.AssetPath(_library_file(nodedef)), "mtlx")
        for port in nodedef.getActiveInputs():
            if port.getType() in _SDF_TYPES:
                shader.CreateInput(port.getName(), getattr(Sdf.ValueTypeNames, _SDF_TYPES[port.getType()]))
        for port in nodedef.getActiveOutputs():
            shader.CreateOutput(port.getName(), getattr(Sdf.ValueTypeNames, _SDF_TYPES[port.getType()]))
        shaders.append(shader)
    stage.Save()
    registry = Sdr.Registry()
    for shader in shaders:
        for result in UsdShade.ShaderDefUtils.GetDiscoveryResults(shader, str(path)):
            registry.AddDiscoveryResult(result)
    _registered.append(path)


def _library_file(nodedef) -> str:
    """The standard library file that defines ``nodedef`` (its source URI made absolute)."""
    import MaterialX as mx

    uri = nodedef.getSourceUri()
    if Path(uri).is_absolute() and Path(uri).is_file():
        return str(Path(uri).resolve())
    for folder in mx.getDefaultDataSearchPath().asStringVec():
        candidate = Path(folder) / uri
        if candidate.is_file():
            return str(candidate.resolve())
        candidate = Path(folder) / "libraries" / uri
        if candidate.is_file():
            return str(candidate.resolve())
    raise FileNotFoundError(f"MaterialX library file of {nodedef.getName()} not found ({uri!r})")
