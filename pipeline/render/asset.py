"""Read a ``LafortuneSVBRDFAPI`` asset (a USD stage and its textures) into arrays.

This module reads ONLY what a DCC would read: the USD stage and the texture files its asset
paths name, never the fitter's data files. The schema contract:

Material prim with ``LafortuneSVBRDFAPI`` applied
    ``int lafortune:lobeCount`` K, ``int lafortune:clusterCount`` C, ``int lafortune:basisCount`` B;
    ``asset lafortune:indexTexture``: one-channel 16-bit integer image, cluster id per texel;
    ``int lafortune:emptyIndex``: the id of texels on no surface;
    ``asset[] lafortune:weightTextures``: one float EXR per cluster, B channels, zero outside
    its cluster (with gutters, so bilinear lookups are correct);
    ``color3f[] lafortune:diffuse`` (C*B, rho_d), ``lafortune:cxy``, ``lafortune:cz``,
    ``lafortune:exponent`` (C*B*K each, ordered cluster, then basis, then lobe);
    ``token lafortune:uvPrimvar`` (usually ``st``).
Mesh
    the ``UsdGeomMesh`` bound to that material (``UsdShade.MaterialBindingAPI``), or the first
    mesh of the stage: points, faceVertexIndices, normals, the uv primvar (any interpolation,
    indexed or not); transformed to world space by the prim's local-to-world matrix.

BRDF at a surface point (seed eq. 2 per basis): ``f = sum_b w_b f_(c,b)`` with ``c`` from the
index texture (never filtered: ids are labels) and ``w`` from cluster ``c``'s weight texture,
evaluated in the frame of the interpolated normal. Between texel centres the lookup is bilinear
in the BRDF, as the seed's per-cluster textures intend: each of the 2x2 texels around the point
contributes its own cluster's BRDF with its own weights, i.e. ``f = sum_c sum_b bilerp(W_c)_b
f_(c,b)`` over every cluster ``c`` (weight texture ``c`` is zero outside cluster ``c``). Taking
``c`` from the nearest texel alone and bilinear weights from its texture would instead darken a
one-texel line along every boundary between two clusters (the neighbour's texels are zero there).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import conventions
from ..brdf import lafortune

#: Name of the applied API schema that marks the material.
SCHEMA = "LafortuneSVBRDFAPI"
NAMESPACE = "lafortune:"


class AssetError(ValueError):
    """An asset that does not follow the schema contract (names the prim / attribute / file)."""


@dataclass(kw_only=True)
class AssetGeometry:
    """The meshes bound to an asset's material, merged (world space); see the subclasses."""

    path: str
    vertices: np.ndarray
    faces: np.ndarray
    corner_normals: np.ndarray
    corner_st: np.ndarray
    material_prim: str = ""
    mesh_prims: tuple = ()


@dataclass(kw_only=True)
class LafortuneAsset(AssetGeometry):
    """A Lafortune SVBRDF asset as arrays (world space).

    Attributes
    ----------
    path : the stage's root layer file (or "<in-memory>").
    vertices : (nv, 3) float64, world coordinates.
    faces : (nf, 3) int32, triangles (polygons are fan-triangulated).
    corner_normals : (nf, 3, 3) float64, unit world-space shading normal at each triangle corner.
    corner_st : (nf, 3, 2) float64, texture coordinates at each triangle corner.
    index : (h, w) int32, cluster id per texel (row 0 at the top, USD t = 1).
    empty_index : int, id of texels on no surface.
    weights : list of C arrays (hc, wc, B) float32, one basis-weight texture per cluster.
    params : (C, B, 3, P) float64, the Lafortune parameters of every basis BRDF, P = 1 + 3K.
    material_prim, mesh_prims : prim paths read (for messages).
    """

    index: np.ndarray
    empty_index: int
    weights: list
    params: np.ndarray

    @property
    def cluster_count(self) -> int:
        return self.params.shape[0]

    @property
    def basis_count(self) -> int:
        return self.params.shape[1]

    @property
    def lobe_count(self) -> int:
        return lafortune.lobe_count(self.params)

    def st_at(self, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Texture coordinates ``(n, 2)`` at hit points (``face (n,)``, Embree ``bary (n, 2)``)."""
        return _corner_interpolate(self.corner_st, face, bary)

    def lookup(self, st: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The nearest texel's cluster and that cluster's bilinear weights, per point.

        A one-cluster view (cluster maps, reading a texel's BRDF); rendering uses :meth:`blend`,
        which also counts the neighbouring clusters' share near a cluster boundary.

        Parameters
        ----------
        st : (n, 2) float, USD texture coordinates.

        Returns
        -------
        cluster : (n,) int32, nearest index texel (``empty_index`` off the atlas).
        weights : (n, B) float64, the share of that cluster in :meth:`blend` (its bilinear weights
            where the 2x2 texels are its own; 0 where empty).
        """
        cluster = lookup_nearest(self.index, st)
        corner_clusters, corner_weights = self.blend(st)
        return cluster, np.einsum("nk,nkb->nb", corner_clusters == cluster[:, None], corner_weights)

    def brdf(self, surface, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """BRDF values at hit points: the renderer's "BRDF callable".

        Parameters
        ----------
        surface : an object with ``face (n,)`` and ``bary (n, 2)`` (see ``renderer.SurfacePoints``).
        u, v : (n, 3) float, unit light / view directions in the local shading frame.

        Returns
        -------
        f : (n, 3) float64; zero on texels of no cluster (``empty_index``).
        """
        clusters, weights = self.blend(self.st_at(surface.face, surface.bary))
        return evaluate_blend(self.params, clusters, weights, u, v)

    def blend(self, st: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The 2x2 index texels around each point with their bilinear share of their weights.

        Parameters
        ----------
        st : (n, 2) float, USD texture coordinates.

        Returns
        -------
        clusters : (n, 4) int32, index texel ids. A corner on an empty texel takes the cluster
            of the point's own texel (``empty_index`` when that is empty too) and reads that
            cluster's weight texture there. Assets of this pipeline have index gutters, so this
            only matters for other writers' assets whose weight textures carry gutters the
            index lacks.
        weights : (n, 4, B) float64, each corner's basis weights (from its own cluster's
            weight texture) times its bilinear factor (0 where that texture is 0).
        """
        rows, cols, factors = bilinear_corners(self.index.shape, st)
        clusters = self.index[rows, cols]
        empty = (clusters < 0) | (clusters >= self.cluster_count)
        if empty.any():
            own = np.broadcast_to(lookup_nearest(self.index, st)[:, None], clusters.shape)
            clusters = np.where(empty, own, clusters)
        weights = np.zeros(clusters.shape + (self.basis_count,))
        for c in np.unique(clusters):
            if 0 <= c < self.cluster_count:
                corner = clusters == c
                weights[corner] = self.weights[c][rows[corner], cols[corner]] * factors[corner][:, None]
        return clusters, weights


# --------------------------------------------------------------------------- evaluation
def evaluate_svbrdf(params: np.ndarray, cluster: np.ndarray, weights: np.ndarray,
                    u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``f = sum_b w_b f_(c,b)(u, v)`` per sample (seed eq. 2 for each basis BRDF).

    Parameters
    ----------
    params : (C, B, 3, P) float, basis BRDFs per cluster.
    cluster : (n,) int, cluster id per sample; ids outside ``0..C-1`` give f = 0.
    weights : (n, B) float, basis weights.
    u, v : (n, 3) float, local light / view directions.

    Returns
    -------
    f : (n, 3) float64
    """
    f = np.zeros((len(cluster), 3))
    n_clusters, n_basis = params.shape[:2]
    for c in np.unique(cluster):
        if not 0 <= c < n_clusters:
            continue
        sel = np.flatnonzero(cluster == c)
        uc, vc = np.ascontiguousarray(u[sel], dtype=np.float64), np.ascontiguousarray(v[sel], dtype=np.float64)
        for b in range(n_basis):
            f[sel] += weights[sel, b, None] * lafortune.evaluate(params[c, b], uc, vc)
    return f


# --------------------------------------------------------------------------- texture lookups
def evaluate_blend(params: np.ndarray, clusters: np.ndarray, weights: np.ndarray,
                   u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``f = sum_k sum_b w_kb f_(c_k,b)(u, v)`` over a few (cluster, weights) pairs per sample.

    Parameters
    ----------
    params : (C, B, 3, P) float, basis BRDFs per cluster.
    clusters : (n, K) int, cluster id of each pair (e.g. the 2x2 texels of :meth:`LafortuneAsset.blend`).
    weights : (n, K, B) float, basis weights of each pair.
    u, v : (n, 3) float, local light / view directions.

    Returns
    -------
    f : (n, 3) float64
    """
    f = np.zeros((len(clusters), 3))
    for c in np.unique(clusters):
        if not 0 <= c < params.shape[0]:
            continue
        mine = clusters == c
        sel = np.flatnonzero(mine.any(axis=1))  # most samples see one cluster only: one evaluation
        summed = np.einsum("nk,nkb->nb", mine[sel], weights[sel])
        f[sel] += evaluate_svbrdf(params, np.full(len(sel), c), summed, u[sel], v[sel])
    return f


def lookup_nearest(texture: np.ndarray, st: np.ndarray) -> np.ndarray:
    """Value of the texel containing each ``st`` (no filtering), clamped to the image.

    Parameters
    ----------
    texture : (h, w) array, row 0 at the top.
    st : (n, 2) float, USD texture coordinates ((0, 0) = lower-left).

    Returns
    -------
    (n,) values of ``texture``'s dtype.
    """
    height, width = texture.shape[:2]
    xy = conventions.st_to_texel(st, width, height)
    col = np.clip(np.floor(xy[:, 0]).astype(np.int64), 0, width - 1)
    row = np.clip(np.floor(xy[:, 1]).astype(np.int64), 0, height - 1)
    return texture[row, col]


def bilinear_corners(shape: tuple[int, int], st: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 2x2 texel centres around each point and their bilinear factors (clamped at the border).

    Parameters
    ----------
    shape : (h, w) of the texture.
    st : (n, 2) float, USD texture coordinates.

    Returns
    -------
    rows, cols : (n, 4) int64, texel of each corner (row 0 at the top).
    factors : (n, 4) float64, bilinear factors (they sum to 1).
    """
    height, width = shape[:2]
    xy = conventions.st_to_texel(st, width, height) - 0.5  # lattice of texel centres
    x0 = np.floor(xy[:, 0])
    y0 = np.floor(xy[:, 1])
    fx = xy[:, 0] - x0
    fy = xy[:, 1] - y0
    x0 = x0.astype(np.int64)
    y0 = y0.astype(np.int64)
    xa, xb = np.clip(x0, 0, width - 1), np.clip(x0 + 1, 0, width - 1)
    ya, yb = np.clip(y0, 0, height - 1), np.clip(y0 + 1, 0, height - 1)
    rows = np.stack([ya, ya, yb, yb], axis=1)
    cols = np.stack([xa, xb, xa, xb], axis=1)
    factors = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    return rows, cols, factors


def lookup_bilinear(texture: np.ndarray, st: np.ndarray) -> np.ndarray:
    """Bilinear lookup between texel centres, clamped at the image border.

    Parameters
    ----------
    texture : (h, w, c) float.
    st : (n, 2) float, USD texture coordinates.

    Returns
    -------
    (n, c) float64
    """
    rows, cols, factors = bilinear_corners(texture.shape, st)
    corners = texture[rows, cols].astype(np.float64, copy=False)  # (n, 4, c)
    return np.einsum("nk,nkc->nc", factors, corners)


def read_index_texture(path: str | Path) -> np.ndarray:
    """Read a one-channel integer index texture exactly.

    Returns
    -------
    (h, w) int32, row 0 at the top.

    Raises
    ------
    AssetError when the file is missing, unreadable or not an integer image.
    """
    import OpenImageIO as oiio

    source = oiio.ImageInput.open(str(path))
    if source is None:
        raise AssetError(f"{path}: cannot read index texture: {oiio.geterror()}")
    try:
        spec = source.spec()
        base = spec.format.basetype
        if base in (oiio.HALF, oiio.FLOAT, oiio.DOUBLE):
            raise AssetError(f"{path}: index texture must be an integer image, got {spec.format}")
        # Read in the file's own integer type: no normalisation, ids come back exactly.
        native = "uint32" if base in (oiio.UINT32, oiio.INT32) else "uint16"
        pixels = source.read_image(native)
    finally:
        source.close()
    if pixels is None:
        raise AssetError(f"{path}: cannot decode index texture")
    pixels = np.asarray(pixels).reshape(spec.height, spec.width, -1)
    return pixels[..., 0].astype(np.int32)


def read_weight_texture(path: str | Path) -> np.ndarray:
    """Read a float weight texture ``(h, w, channels)`` float32 (row 0 at the top)."""
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(str(path))
    pixels = buf.get_pixels(oiio.FLOAT)
    if buf.has_error or pixels is None:
        raise AssetError(f"{path}: cannot read weight texture: {buf.geterror()}")
    spec = buf.spec()
    return np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, -1)


# --------------------------------------------------------------------------- USD reading
def find_material(stage):
    """The first prim with ``LafortuneSVBRDFAPI`` applied.

    The schema may not be registered in the reading process (a DCC without the plugin), so the
    authored ``apiSchemas`` list is consulted as well as ``GetAppliedSchemas``.
    """
    for prim in stage.Traverse():
        applied = list(prim.GetAppliedSchemas())
        listop = prim.GetMetadata("apiSchemas")
        if listop is not None:
            applied += list(listop.ApplyOperations([]))
        if SCHEMA in applied:
            return prim
    raise AssetError(f"{_stage_name(stage)}: no prim has {SCHEMA} applied")


def _stage_name(stage) -> str:
    return stage.GetRootLayer().realPath or stage.GetRootLayer().identifier


def _attribute(prim, name: str, required: bool = True):
    attr = prim.GetAttribute(NAMESPACE + name)
    value = attr.Get() if attr else None
    if value is None and required:
        raise AssetError(f"{prim.GetPath()}: missing attribute {NAMESPACE}{name}")
    return value


def _resolve(stage, prim, name: str, asset_path) -> Path:
    """An asset path -> an existing file (USD's resolution, else relative to the root layer)."""
    resolved = asset_path.resolvedPath
    if not resolved and asset_path.path:
        candidate = Path(asset_path.path)
        if not candidate.is_absolute() and stage.GetRootLayer().realPath:
            candidate = Path(stage.GetRootLayer().realPath).parent / candidate
        resolved = str(candidate) if candidate.is_file() else ""
    if not resolved:
        raise AssetError(f"{prim.GetPath()}.{NAMESPACE}{name}: texture file {asset_path.path!r} not found")
    return Path(resolved)


def _bound_meshes(stage, material):
    """Meshes bound to ``material``; the first mesh of the stage when none is bound."""
    from pxr import UsdGeom, UsdShade

    meshes = [prim for prim in stage.Traverse() if prim.IsA(UsdGeom.Mesh)]
    if not meshes:
        raise AssetError(f"{_stage_name(stage)}: the stage has no UsdGeomMesh")
    bound = []
    for prim in meshes:
        target, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
        if target and target.GetPrim().GetPath() == material.GetPath():
            bound.append(prim)
    return bound or meshes[:1]


def _fan_triangles(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fan triangulation of polygons: face-vertex positions of every triangle corner.

    Returns
    -------
    corners : (nt, 3) int64, indices into the flat faceVertexIndices array.
    polygon : (nt,) int64, the polygon each triangle comes from (for uniform primvars).
    """
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    tri_per_poly = np.maximum(counts - 2, 0)
    polygon = np.repeat(np.arange(len(counts)), tri_per_poly)
    first = np.repeat(starts, tri_per_poly)
    k = np.arange(len(polygon)) - np.repeat(np.cumsum(tri_per_poly) - tri_per_poly, tri_per_poly)
    corners = np.stack([first, first + k + 1, first + k + 2], axis=1)
    return corners, polygon


def _per_corner(values: np.ndarray, interpolation: str, vertex_ids: np.ndarray,
                corners: np.ndarray, polygon: np.ndarray, where: str) -> np.ndarray:
    """Expand a (flattened) primvar to triangle corners ``(nt, 3, c)``."""
    if interpolation in ("vertex", "varying"):
        table = vertex_ids
    elif interpolation == "faceVarying":
        table = corners
    elif interpolation == "uniform":
        table = np.repeat(polygon[:, None], 3, axis=1)
    elif interpolation == "constant":
        table = np.zeros_like(corners)
    else:
        raise AssetError(f"{where}: unsupported interpolation {interpolation!r}")
    if table.size and table.max() >= len(values):
        raise AssetError(f"{where}: {len(values)} values for {interpolation} interpolation is too few")
    return values[table]


def _read_mesh(prim, uv_name: str):
    """One mesh prim -> world vertices, triangles, corner normals, corner st."""
    from pxr import Usd, UsdGeom

    from ..geometry.mesh import vertex_normals
    from ..usdio import from_gf_matrix

    mesh = UsdGeom.Mesh(prim)
    where = str(prim.GetPath())
    points = np.asarray(mesh.GetPointsAttr().Get(), dtype=np.float64)
    indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), dtype=np.int64)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(), dtype=np.int64)
    if points.size == 0 or indices.size == 0:
        raise AssetError(f"{where}: empty mesh")
    corners, polygon = _fan_triangles(counts)
    faces = indices[corners]
    transform = from_gf_matrix(mesh.ComputeLocalToWorldTransform(Usd.TimeCode.Default()))
    linear = transform[:3, :3]
    world = points @ linear.T + transform[:3, 3]

    primvars = UsdGeom.PrimvarsAPI(prim)
    normal_primvar = primvars.GetPrimvar("normals")
    if normal_primvar and normal_primvar.HasValue():  # primvars:normals wins over normals (USD rule)
        normals = np.asarray(normal_primvar.ComputeFlattened(), dtype=np.float64)
        interpolation = normal_primvar.GetInterpolation()
    elif mesh.GetNormalsAttr().HasValue():
        normals = np.asarray(mesh.GetNormalsAttr().Get(), dtype=np.float64)
        interpolation = mesh.GetNormalsInterpolation()
    else:  # smooth normals in world space, as a DCC shows a mesh without authored normals
        normals = vertex_normals(world, faces)
        interpolation, linear = "vertex", np.eye(3)
    corner_normals = _per_corner(normals, interpolation, faces, corners, polygon, f"{where}.normals")
    corner_normals = corner_normals @ np.linalg.inv(linear)  # normals transform by the inverse transpose
    corner_normals /= np.maximum(np.linalg.norm(corner_normals, axis=-1, keepdims=True), 1e-300)

    uv = primvars.GetPrimvar(uv_name)
    if not uv or not uv.HasValue():
        raise AssetError(f"{where}: missing primvars:{uv_name} (lafortune:uvPrimvar)")
    st = np.asarray(uv.ComputeFlattened(), dtype=np.float64).reshape(-1, 2)
    corner_st = _per_corner(st, uv.GetInterpolation(), faces, corners, polygon, f"{where}.primvars:{uv_name}")
    return world, faces.astype(np.int32), corner_normals, corner_st


def _read_params(prim, clusters: int, bases: int, lobes: int) -> np.ndarray:
    """The colour arrays -> ``(C, B, 3, P)`` Lafortune parameters."""
    arrays = {}
    for name, length in (("diffuse", clusters * bases), ("cxy", clusters * bases * lobes),
                         ("cz", clusters * bases * lobes), ("exponent", clusters * bases * lobes)):
        values = np.asarray(_attribute(prim, name), dtype=np.float64).reshape(-1, 3)
        if len(values) != length:
            raise AssetError(f"{prim.GetPath()}.{NAMESPACE}{name}: expected {length} colours, got {len(values)}")
        arrays[name] = values
    rho_d = arrays["diffuse"].reshape(clusters, bases, 3)
    lobe_shape = (clusters, bases, lobes, 3)
    return lafortune.join_params(rho_d, arrays["cxy"].reshape(lobe_shape), arrays["cz"].reshape(lobe_shape),
                                 arrays["exponent"].reshape(lobe_shape)).astype(np.float64)


def open_stage(stage_or_path):
    """A ``Usd.Stage`` as given, or opened from a USD file path (an :class:`AssetError` naming
    the file when it is missing or not USD)."""
    from pxr import Usd

    if isinstance(stage_or_path, Usd.Stage):
        return stage_or_path
    if not Path(stage_or_path).is_file():
        raise AssetError(f"{stage_or_path}: asset file not found")
    stage = Usd.Stage.Open(str(stage_or_path))
    if stage is None:
        raise AssetError(f"{stage_or_path}: not a USD file")
    return stage


def load_asset(stage_or_path) -> LafortuneAsset:
    """Read a Lafortune SVBRDF asset.

    Parameters
    ----------
    stage_or_path : a ``Usd.Stage`` or the path of a USD file.

    Raises
    ------
    AssetError naming the prim, attribute or file that breaks the contract.
    """
    stage = open_stage(stage_or_path)
    material = find_material(stage)
    lobes = int(_attribute(material, "lobeCount"))
    clusters = int(_attribute(material, "clusterCount"))
    bases = int(_attribute(material, "basisCount"))
    uv_name = _attribute(material, "uvPrimvar", required=False) or "st"
    params = _read_params(material, clusters, bases, lobes)

    index = read_index_texture(_resolve(stage, material, "indexTexture", _attribute(material, "indexTexture")))
    empty = int(_attribute(material, "emptyIndex"))
    paths = list(_attribute(material, "weightTextures"))
    if len(paths) != clusters:
        raise AssetError(f"{material.GetPath()}.{NAMESPACE}weightTextures: {len(paths)} files for {clusters} clusters")
    weights = []
    for path in paths:
        texture = read_weight_texture(_resolve(stage, material, "weightTextures", path))
        if texture.shape[2] < bases:
            raise AssetError(f"{path.path}: {texture.shape[2]} channels for {bases} basis weights")
        weights.append(np.ascontiguousarray(texture[..., :bases]))

    return LafortuneAsset(**_bound_geometry(stage, material, uv_name),
                          index=index, empty_index=empty, weights=weights, params=params)


def _bound_geometry(stage, material, uv_name: str) -> dict:
    """The meshes bound to ``material``, merged: the geometry fields of both asset readers."""
    mesh_prims = _bound_meshes(stage, material)
    parts = [_read_mesh(prim, uv_name) for prim in mesh_prims]
    offsets = np.cumsum([0] + [len(p[0]) for p in parts[:-1]])
    return dict(path=_stage_name(stage),
                vertices=np.concatenate([p[0] for p in parts]),
                faces=np.concatenate([p[1] + o for p, o in zip(parts, offsets)]).astype(np.int32),
                corner_normals=np.concatenate([p[2] for p in parts]),
                corner_st=np.concatenate([p[3] for p in parts]),
                material_prim=str(material.GetPath()),
                mesh_prims=tuple(str(p.GetPath()) for p in mesh_prims))


def _corner_interpolate(corner_values: np.ndarray, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Barycentric interpolation of per-corner values ``(nf, 3, c)`` at hits -> ``(n, c)``."""
    tri = corner_values[face]
    b1, b2 = bary[:, 0:1], bary[:, 1:2]
    return (1.0 - b1 - b2) * tri[:, 0] + b1 * tri[:, 1] + b2 * tri[:, 2]


# --------------------------------------------------------------------------- the preview fallback
#: UsdPreviewSurface inputs the fallback renderer reads, with the spec's defaults.
PREVIEW_INPUTS = {"diffuseColor": (0.18, 0.18, 0.18), "metallic": 0.0, "roughness": 0.5, "ior": 1.5}


@dataclass(kw_only=True)
class PreviewAsset(AssetGeometry):
    """The UsdPreviewSurface fallback of an asset, read as a DCC reads it, for rendering.

    Attributes
    ----------
    path, vertices, faces, corner_normals, corner_st : as :class:`LafortuneAsset`.
    inputs : dict ``diffuseColor`` / ``metallic`` / ``roughness`` / ``ior`` -> a texture
        ``(h, w, c)`` float32 (row 0 at the top, looked up bilinearly and clamped, as
        ``UsdUVTexture`` with ``wrap clamp``) or a constant ``(c,)`` array.
    material_prim, mesh_prims : prim paths read (for messages).
    """

    inputs: dict

    def values(self, st: np.ndarray) -> dict[str, np.ndarray]:
        """Each input at ``st (n, 2)``: ``(n, c)`` float64."""
        out = {}
        for name, value in self.inputs.items():
            if value.ndim == 3:
                out[name] = lookup_bilinear(value, st)
            else:
                out[name] = np.broadcast_to(value.astype(np.float64), (len(st), value.shape[0]))
        return out

    def brdf(self, surface, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The renderer's BRDF callable: :func:`pipeline.brdf.ggx.evaluate` of the inputs."""
        from ..brdf import ggx

        values = self.values(_corner_interpolate(self.corner_st, surface.face, surface.bary))
        base = values["diffuseColor"][:, :3]
        return ggx.evaluate(base, values["metallic"][:, 0], ggx.ior_to_f0(values["ior"][:, 0]),
                            values["roughness"][:, 0], u, v)


def _preview_surface(stage, material_prim):
    """The UsdPreviewSurface shader connected to the material's ``outputs:surface``."""
    from pxr import UsdShade

    material = UsdShade.Material(material_prim)
    shader = material.ComputeSurfaceSource()[0] if material else None
    if not shader or shader.GetIdAttr().Get() != "UsdPreviewSurface":
        raise AssetError(f"{material_prim.GetPath()}: outputs:surface is not connected to a UsdPreviewSurface")
    return shader


def _preview_input(stage, shader, name: str, default) -> np.ndarray:
    """One input: the texture a ``UsdUVTexture`` connected to it reads, else its value."""
    from pxr import UsdShade

    channels = {"r": slice(0, 1), "g": slice(1, 2), "b": slice(2, 3), "a": slice(3, 4), "rgb": slice(0, 3)}
    shader_input = shader.GetInput(name)
    if shader_input and shader_input.HasConnectedSource():
        source, output, _ = shader_input.GetConnectedSource()
        texture = UsdShade.Shader(source.GetPrim())
        if texture.GetIdAttr().Get() != "UsdUVTexture":
            raise AssetError(f"{shader.GetPath()}.inputs:{name}: connected to {texture.GetIdAttr().Get()}, "
                             "only UsdUVTexture is read")
        file_input = texture.GetInput("file")
        path = _resolve(stage, texture.GetPrim(), f"{name} file", file_input.Get())
        pixels = read_weight_texture(path)  # any float image, row 0 at the top
        if output not in channels:
            raise AssetError(f"{texture.GetPath()}.outputs:{output}: unsupported output")
        return np.ascontiguousarray(pixels[..., channels[output]])
    value = shader_input.Get() if shader_input else None
    return np.atleast_1d(np.asarray(default if value is None else value, dtype=np.float32))


def load_preview(stage_or_path) -> PreviewAsset:
    """Read the UsdPreviewSurface fallback of a Lafortune asset (the same material prim).

    Raises
    ------
    AssetError naming the prim, input or file that cannot be read.
    """
    stage = open_stage(stage_or_path)
    material = find_material(stage)
    shader = _preview_surface(stage, material)
    inputs = {name: _preview_input(stage, shader, name, default) for name, default in PREVIEW_INPUTS.items()}
    uv_name = _attribute(material, "uvPrimvar", required=False) or "st"
    return PreviewAsset(**_bound_geometry(stage, material, uv_name), inputs=inputs)
