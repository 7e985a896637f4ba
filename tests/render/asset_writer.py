"""A tiny writer of LafortuneSVBRDFAPI assets for test fixtures (not the pipeline's asset stage).

Known per-texel cluster ids, basis weights and basis BRDFs -> textures + a USD stage following
the schema contract that ``pipeline.render.asset`` reads, so the reader and renderer can be
tested before (and independently of) the real asset stage.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from pxr import Sdf, Usd, UsdGeom, UsdShade, Vt

from pipeline.brdf import lafortune
from pipeline.imageio import write_image
from pipeline.usdio import to_gf_matrix


def uv_sphere(nlat: int, nlon: int, st_min: float = 0.1, st_max: float = 0.9):
    """A latitude-longitude unit sphere with an analytic atlas.

    ``s`` grows with longitude, ``t`` = 1 at the north pole (+z), both mapped into
    ``[st_min, st_max]`` so bilinear lookups never touch the texture border.

    Returns
    -------
    points : (nv, 3) float64, unique (poles and seam merged).
    faces : (nf, 3) int32, counter-clockwise from outside.
    grid_st : (nlat + 1, nlon + 1, 2) float64, st of the lattice (seam duplicated).
    corner_grid : (nf, 3) int, index of each triangle corner into the flattened lattice.
    """
    theta = np.linspace(0.0, np.pi, nlat + 1)
    phi = np.linspace(0.0, 2.0 * np.pi, nlon + 1)
    span = st_max - st_min
    grid_st = np.stack(np.meshgrid(st_min + span * phi / (2 * np.pi),
                                   st_min + span * (1.0 - theta / np.pi)), axis=-1)

    def vid(i, j):  # unique vertex of lattice node (latitude i, longitude j)
        if i == 0:
            return 0
        if i == nlat:
            return 1 + (nlat - 1) * nlon
        return 1 + (i - 1) * nlon + (j % nlon)

    points = [[0.0, 0.0, 1.0]]
    for i in range(1, nlat):
        for j in range(nlon):
            points.append([np.sin(theta[i]) * np.cos(phi[j]), np.sin(theta[i]) * np.sin(phi[j]), np.cos(theta[i])])
    points.append([0.0, 0.0, -1.0])
    faces, corners = [], []
    for i in range(nlat):
        for j in range(nlon):
            a, b, c, d = (i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)
            for tri in ((a, b, c), (a, c, d)):
                ids = [vid(*n) for n in tri]
                if len(set(ids)) == 3:  # drop the degenerate halves at the poles
                    faces.append(ids)
                    corners.append([n[0] * (nlon + 1) + n[1] for n in tri])
    return np.array(points), np.array(faces, dtype=np.int32), grid_st, np.array(corners)


def write_asset(folder: Path, points: np.ndarray, faces: np.ndarray, normals: np.ndarray,
                st_values: np.ndarray, st_indices: np.ndarray | None, st_interpolation: str,
                index: np.ndarray, empty_index: int, weights: list, params: np.ndarray,
                transform: np.ndarray | None = None, name: str = "Obj", uv_primvar: str = "st") -> Path:
    """Write textures + ``asset.usda`` in ``folder``.

    Parameters
    ----------
    points, faces, normals : local-space mesh, (nv, 3), (nf, 3), (nv, 3) vertex normals.
    st_values : (k, 2) primvar values; ``st_indices`` (nf*3,) for an indexed primvar or None.
    st_interpolation : "vertex" or "faceVarying".
    index : (h, w) uint16 cluster ids; weights : C arrays (h', w', B); params : (C, B, 3, P).
    transform : (4, 4) column-vector local-to-world matrix of the mesh's parent Xform.

    Returns
    -------
    The USD file path.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_image(folder / "index.png", np.asarray(index, dtype=np.uint16), "uint16")
    weight_files = []
    for c, texture in enumerate(weights):
        write_image(folder / f"weights_{c:02d}.exr", np.asarray(texture, dtype=np.float32), "float")
        weight_files.append(f"./weights_{c:02d}.exr")

    path = folder / "asset.usda"
    stage = Usd.Stage.CreateNew(str(path))
    root = UsdGeom.Xform.Define(stage, f"/{name}")
    stage.SetDefaultPrim(root.GetPrim())
    if transform is not None:
        root.AddTransformOp().Set(to_gf_matrix(transform))
    mesh = UsdGeom.Mesh.Define(stage, f"/{name}/Geom/Mesh")
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(points, dtype=np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(faces, dtype=np.int32).ravel()))
    mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(normals, dtype=np.float32)))
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    primvar = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(uv_primvar, Sdf.ValueTypeNames.TexCoord2fArray,
                                                     st_interpolation)
    primvar.Set(Vt.Vec2fArray.FromNumpy(np.asarray(st_values, dtype=np.float32)))
    if st_indices is not None:
        primvar.SetIndices(Vt.IntArray.FromNumpy(np.asarray(st_indices, dtype=np.int32)))

    material = UsdShade.Material.Define(stage, f"/{name}/Looks/SVBRDF")
    prim = material.GetPrim()
    prim.AddAppliedSchema("LafortuneSVBRDFAPI")
    n_clusters, n_basis = params.shape[:2]
    rho_d, cxy, cz, exponent = lafortune.split_params(params)  # (C, B, 3), (C, B, K, 3) ...
    ints = {"lobeCount": lafortune.lobe_count(params), "clusterCount": n_clusters,
            "basisCount": n_basis, "emptyIndex": empty_index}
    for key, value in ints.items():
        prim.CreateAttribute(f"lafortune:{key}", Sdf.ValueTypeNames.Int).Set(int(value))
    colours = {"diffuse": rho_d, "cxy": cxy, "cz": cz, "exponent": exponent}
    for key, value in colours.items():
        prim.CreateAttribute(f"lafortune:{key}", Sdf.ValueTypeNames.Color3fArray).Set(
            Vt.Vec3fArray.FromNumpy(np.asarray(value, dtype=np.float32).reshape(-1, 3)))
    prim.CreateAttribute("lafortune:indexTexture", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath("./index.png"))
    prim.CreateAttribute("lafortune:weightTextures", Sdf.ValueTypeNames.AssetArray).Set(
        Sdf.AssetPathArray(weight_files))
    prim.CreateAttribute("lafortune:uvPrimvar", Sdf.ValueTypeNames.Token).Set(uv_primvar)
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
    stage.GetRootLayer().Save()
    return path


def random_params(rng: np.random.Generator, clusters: int, bases: int, lobes: int) -> np.ndarray:
    """Plausible Lafortune bases ``(C, B, 3, 1 + 3K)`` float32-exact (as USD stores them)."""
    rho_d = rng.uniform(0.02, 0.3, (clusters, bases, 3))
    cxy = -rng.uniform(0.6, 1.0, (clusters, bases, lobes, 1)) * np.ones(3)
    cz = rng.uniform(0.6, 1.0, (clusters, bases, lobes, 1)) * np.ones(3)
    exponent = rng.uniform(5.0, 40.0, (clusters, bases, lobes, 1)) * np.ones(3)
    params = lafortune.join_params(rho_d, cxy, cz, exponent)
    return params.astype(np.float32).astype(np.float64)


def mesh_transform() -> np.ndarray:
    """A non-trivial local-to-world ``(4, 4)``: 30 degrees about (1, 1, 0), scale 0.05, a shift."""
    angle = np.radians(30.0)
    axis = np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rotation = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    matrix = np.eye(4)
    matrix[:3, :3] = 0.05 * rotation
    matrix[:3, 3] = [0.01, -0.02, 0.03]
    return matrix


# --------------------------------------------------------------------------- a known SVBRDF sphere
#: Region boundaries of the analytic SVBRDF in st (texel boundaries of the textures below).
S_SPLIT, T_SPLIT = 0.5, 0.66
INDEX_SIZE = (50, 80)  # (h, w): s = 0.5 -> column 40, t = 0.66 -> row 17 exactly
EMPTY = 65535


def known_cluster(st: np.ndarray) -> np.ndarray:
    """Cluster of the analytic SVBRDF ``(n,)``: 2 above ``t = T_SPLIT``, else 0 / 1 by ``s``."""
    return np.where(st[:, 1] > T_SPLIT, 2, np.where(st[:, 0] < S_SPLIT, 0, 1))


def known_weights(st: np.ndarray) -> np.ndarray:
    """Basis weights ``(n, 2)``, linear in st (so bilinear reconstruction is exact)."""
    return np.stack([0.2 + 0.6 * st[:, 0], 0.3 + 0.5 * st[:, 1]], axis=1)


def rasterise_known(shape=INDEX_SIZE, gutter: int = 2):
    """Index and weight textures of the analytic SVBRDF over the atlas ``[0.1, 0.9]^2``.

    Weight texture c holds the weights on cluster c's texels dilated by ``gutter`` texels (so a
    bilinear lookup inside the cluster only reads valid texels) and zero elsewhere.
    """
    from scipy.ndimage import binary_dilation

    from pipeline.conventions import texel_to_st

    h, w = shape
    rows, cols = np.mgrid[0:h, 0:w]
    st = texel_to_st(cols.ravel(), rows.ravel(), w, h)
    inside = ((st >= 0.1) & (st <= 0.9)).all(axis=1).reshape(h, w)
    cluster = known_cluster(st).reshape(h, w)
    index = np.where(inside, cluster, EMPTY).astype(np.uint16)
    weights = []
    for c in range(3):
        region = binary_dilation(index == c, iterations=gutter)
        weights.append(np.where(region[..., None], known_weights(st).reshape(h, w, 2), 0.0).astype(np.float32))
    return index, weights


def sphere_asset(folder: Path, interpolation: str = "faceVarying", transform=None, lobes: int = 2,
                 seed: int = 0, nlat: int = 20, nlon: int = 32):
    """The known-SVBRDF UV sphere written as an asset.

    Returns
    -------
    path : the USD file.
    local : dict with ``points (nv, 3)``, ``faces (nf, 3)``, ``normals (nv, 3)`` and
        ``corner_st (nf, 3, 2)`` of the written mesh (local space), ``params (3, 2, 3, P)``.
    """
    points, faces, grid_st, corners = uv_sphere(nlat, nlon)
    flat_st = grid_st.reshape(-1, 2)
    if interpolation == "faceVarying":  # unique points, indexed per-corner st
        st_values, st_indices = flat_st, corners.ravel()
    else:  # seam and poles duplicated: one st per vertex
        theta = np.linspace(0.0, np.pi, nlat + 1)
        phi = np.linspace(0.0, 2.0 * np.pi, nlon + 1)
        tt, pp = np.meshgrid(theta, phi, indexing="ij")
        points = np.stack([np.sin(tt) * np.cos(pp), np.sin(tt) * np.sin(pp), np.cos(tt)], -1).reshape(-1, 3)
        faces, st_values, st_indices = corners.astype(np.int32), flat_st, None
    normals = points / np.linalg.norm(points, axis=1, keepdims=True)
    index, weights = rasterise_known()
    params = random_params(np.random.default_rng(seed), 3, 2, lobes)
    path = write_asset(folder, points, faces, normals, st_values, st_indices, interpolation,
                       index, EMPTY, weights, params, transform)
    local = {"points": points.astype(np.float32).astype(np.float64), "faces": faces,
             "normals": normals, "corner_st": flat_st[corners], "params": params}
    return path, local
