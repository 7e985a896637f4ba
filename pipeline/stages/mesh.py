"""Ingest, part 2: the mesh layer — the scanned mesh as a ``UsdGeomMesh`` at ``/<name>/Geom/Mesh``.

Points, triangle indices, vertex normals (computed, area-weighted, when the file has none) and
extent, in the manifest's world frame (no transform).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal
from pathlib import Path

import numpy as np
from pxr import Sdf, UsdGeom, Vt

from ..configs import check_config
from .. import usdio
from ..geometry.mesh import load_mesh
from ..runner import StageError, file_digest

NAME = "mesh"
VERSION = 1


class MeshStageError(StageError):
    """The mesh stage cannot run: a bad option (raised when the config is built) or bad data."""


@dataclass(frozen=True)
class Config:
    subdivision_scheme: Literal["none", "catmullClark", "loop", "bilinear"] = "none"
    """USD ``subdivisionScheme`` of the mesh. Scans are final triangles: "none" keeps renderers
    from smoothing them (and from moving the surface the BRDF was measured on)."""

    def __post_init__(self):
        check_config(self, MeshStageError, NAME)


def mesh_file(ctx) -> Path:
    prim = ctx.stage.GetPrimAtPath(usdio.pipeline_path(ctx.name, "capture"))
    if not prim:
        raise FileNotFoundError("no capture layer: run `svbrdf ingest` first")
    return Path(prim.GetAttribute("svbrdf:meshFile").Get().path)


def fingerprint(ctx, config: Config) -> str:
    return file_digest(mesh_file(ctx))


def author_mesh(stage, path: Sdf.Path, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray,
                subdivision_scheme: str = "none") -> UsdGeom.Mesh:
    """Author (or override) the object's mesh prim: points, indices, vertex normals, extent."""
    usdio.define_scope(stage, path.GetParentPath())
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(vertices, dtype=np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(faces, dtype=np.int32).ravel()))
    mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(normals, dtype=np.float32)))
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    mesh.CreateSubdivisionSchemeAttr(subdivision_scheme)
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    mesh.CreateDoubleSidedAttr(False)
    extent = np.stack([vertices.min(0), vertices.max(0)]).astype(np.float32)
    mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(extent))
    return mesh


def run(ctx, config: Config) -> dict:
    path = mesh_file(ctx)
    mesh = load_mesh(path)
    author_mesh(ctx.stage, usdio.mesh_path(ctx.name), mesh.vertices, mesh.faces, mesh.normals,
                config.subdivision_scheme)
    figures = {"vertices": len(mesh.vertices), "faces": len(mesh.faces),
               "normals_computed": not mesh.normals_from_file}
    usdio.set_figures(ctx.pipeline_prim(), figures)
    return figures
