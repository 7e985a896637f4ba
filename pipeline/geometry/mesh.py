"""Triangle meshes: loading (pymeshlab), vertex normals, barycentric interpolation."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


class MeshError(ValueError):
    """A mesh file that cannot be used (missing, unreadable, no triangles)."""


@dataclass
class TriangleMesh:
    """An indexed triangle mesh in world units.

    Attributes
    ----------
    vertices : (nv, 3) float64
    faces : (nf, 3) int32, counter-clockwise seen from outside.
    normals : (nv, 3) float64, unit vertex normals.
    normals_from_file : bool, False when the normals were computed here.
    uvs : (nv, 2) float64 or None, per-vertex texture coordinates when the mesh carries them.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    normals_from_file: bool = True
    uvs: np.ndarray | None = None

    @property
    def extent(self) -> np.ndarray:
        """Axis-aligned bounds ``(2, 3)``: min and max corner."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])


def face_normals(vertices: np.ndarray, faces: np.ndarray, normalise: bool = True) -> np.ndarray:
    """Face normals ``(nf, 3)``; unnormalised they have length twice the triangle's area."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    if normalise:
        length = np.linalg.norm(n, axis=1, keepdims=True)
        n = n / np.where(length > 0, length, 1.0)
    return n


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals ``(nv, 3)`` (unit; zero-area neighbourhoods give +z)."""
    weighted = face_normals(vertices, faces, normalise=False)
    normals = np.zeros_like(vertices, dtype=np.float64)
    for k in range(3):
        np.add.at(normals, faces[:, k], weighted)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.where(length > 0, normals / np.where(length > 0, length, 1.0), [0.0, 0.0, 1.0])
    return normals


def _file_has_normals(path: Path) -> bool:
    """Whether a PLY header declares ``nx`` or an OBJ has ``vn`` lines (pymeshlab always fills some)."""
    with open(path, "rb") as handle:
        head = handle.read(1 << 16)
    if path.suffix.lower() == ".ply":
        header = head.split(b"end_header", 1)[0]
        return b" nx" in header
    return b"\nvn " in head or head.startswith(b"vn ")


def load_mesh(path: str | Path) -> TriangleMesh:
    """Read a PLY or OBJ triangle mesh with pymeshlab.

    Raises
    ------
    MeshError
        naming the file when it is missing, unreadable or has no triangles.
    """
    import pymeshlab

    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{path}: mesh file not found")
    meshset = pymeshlab.MeshSet()
    try:
        meshset.load_new_mesh(str(path))
    except pymeshlab.PyMeshLabException as error:
        raise MeshError(f"{path}: cannot read mesh: {error}") from None
    mesh = meshset.current_mesh()
    vertices = np.asarray(mesh.vertex_matrix(), dtype=np.float64)
    faces = np.asarray(mesh.face_matrix(), dtype=np.int32)
    if faces.size == 0 or faces.ndim != 2 or faces.shape[1] != 3:
        raise MeshError(f"{path}: mesh has no triangles")
    has_normals = _file_has_normals(path)
    if has_normals:
        normals = np.asarray(mesh.vertex_normal_matrix(), dtype=np.float64)
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        normals = normals / np.where(length > 0, length, 1.0)
    else:
        normals = vertex_normals(vertices, faces)
    uvs = None
    if mesh.has_vertex_tex_coord():
        uvs = np.asarray(mesh.vertex_tex_coord_matrix(), dtype=np.float64)
    return TriangleMesh(vertices, faces, normals, has_normals, uvs)


def interpolate(values: np.ndarray, faces: np.ndarray, face_ids: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Barycentric interpolation of per-vertex values at surface points.

    Parameters
    ----------
    values : (nv, c) per-vertex values.
    faces : (nf, 3) int.
    face_ids : (n,) int, the triangle of each point.
    bary : (n, 2) float, Embree's (u, v): the point is ``(1-u-v) p0 + u p1 + v p2``.

    Returns
    -------
    (n, c) interpolated values.
    """
    tri = faces[face_ids]
    b1, b2 = bary[:, 0:1], bary[:, 1:2]
    return (1.0 - b1 - b2) * values[tri[:, 0]] + b1 * values[tri[:, 1]] + b2 * values[tri[:, 2]]
