"""Triangle meshes: loading (pymeshlab), vertex normals, barycentric interpolation."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


class MeshError(ValueError):
    """A mesh file that cannot be used (missing, unreadable, no triangles, non-finite vertices,
    faces indexing missing vertices)."""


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


def nonfinite_vertices(values: np.ndarray, what: str = "vertex", limit: int = 3) -> str | None:
    """A message naming the first rows of ``values (n, c)`` with a NaN or infinite entry (index
    and value), or None when every value is finite."""
    bad = np.flatnonzero(~np.isfinite(values).all(axis=1))
    if len(bad) == 0:
        return None
    named = ", ".join(f"{what} {i} = {np.asarray(values[i]).tolist()}" for i in bad[:limit])
    more = f" and {len(bad) - limit} more" if len(bad) > limit else ""
    return f"a NaN or infinite value in {len(bad)} of {len(values)} {what} entries: {named}{more}"


#: PLY scalar property types -> numpy type codes.
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _ply_vertices(data: bytes) -> tuple[int | None, np.ndarray | None]:
    """The declared vertex count and the stored ``x, y, z`` of a PLY file's bytes.

    Read here, not by pymeshlab, whose loader silently drops a vertex with a NaN or infinite
    coordinate and every face using it. The positions are None for layouts this reader does not
    cover (a list property before the coordinates); the count still lets the caller notice a
    dropped vertex.
    """
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        return None, None
    body = data.index(b"\n", end) + 1
    fmt, elements = None, []  # (name, count, [(property, type, or None for a list)])
    for line in data[:end].decode("ascii", "replace").splitlines():
        words = line.split()
        if len(words) >= 2 and words[0] == "format":
            fmt = words[1]
        elif len(words) >= 3 and words[0] == "element":
            elements.append((words[1], int(words[2]), []))
        elif len(words) >= 3 and words[0] == "property" and elements:
            elements[-1][2].append((words[-1], None if words[1] == "list" else words[1]))
    count = next((n for name, n, _ in elements if name == "vertex"), None)
    try:
        if fmt == "ascii":
            lines = data[body:].splitlines()
            start = 0
            for name, n, props in elements:
                if name == "vertex":
                    names = [prop for prop, _ in props]
                    columns = [names.index(k) for k in "xyz"]
                    if any(kind is None for _, kind in props[:max(columns) + 1]):
                        return count, None
                    # one parse of the whole vertex block (fixed-width rows: no list properties)
                    values = np.array(b" ".join(lines[start:start + n]).split(), dtype=np.float64)
                    return count, values.reshape(n, len(props))[:, columns]
                start += n
        elif fmt in ("binary_little_endian", "binary_big_endian"):
            order = "<" if fmt == "binary_little_endian" else ">"
            offset = body
            for name, n, props in elements:
                if any(kind is None for _, kind in props):
                    return count, None  # variable-length records: cannot skip to the vertices
                dtype = np.dtype([(prop, order + _PLY_TYPES[kind]) for prop, kind in props])
                if name == "vertex":
                    records = np.frombuffer(data, dtype, n, offset)
                    return count, np.stack([records[k].astype(np.float64) for k in "xyz"], axis=1)
                offset += dtype.itemsize * n
    except (KeyError, ValueError, IndexError):
        pass  # malformed: pymeshlab's own error (or the count) speaks for the file
    return count, None


def _obj_problems(data: bytes) -> tuple[np.ndarray, str | None]:
    """Stored vertex positions of an OBJ file, and a message naming its faces that index a
    missing vertex (None when there are none).

    pymeshlab drops both without a word: a vertex with a non-finite coordinate, and a face whose
    index points past the vertices. OBJ indices are 1-based; negative ones count back from the
    vertices read so far.
    """
    vertices, bad = [], []
    face = 0
    for number, line in enumerate(data.decode("utf-8", "replace").splitlines(), start=1):
        words = line.split()
        if len(words) >= 4 and words[0] == "v":
            vertices.append([float(x) for x in words[1:4]])
        elif words and words[0] == "f":
            for corner in words[1:]:
                index = int(corner.split("/")[0])
                resolved = index - 1 if index > 0 else len(vertices) + index
                if index == 0 or not 0 <= resolved < len(vertices):
                    bad.append(f"face {face} (line {number}) uses vertex {index} of {len(vertices)}")
                    break
            face += 1
    message = None
    if bad:
        more = f" and {len(bad) - 3} more" if len(bad) > 3 else ""
        message = f"{len(bad)} face(s) index a missing vertex: {', '.join(bad[:3])}{more}"
    return np.array(vertices, dtype=np.float64).reshape(-1, 3), message


def _file_problems(path: Path, loaded_vertices: int) -> list[str]:
    """What pymeshlab's loader would hide: non-finite vertices, faces indexing missing vertices
    (OBJ; the PLY loader refuses those itself), vertices it dropped (PLY)."""
    data = path.read_bytes()
    problems = []
    if path.suffix.lower() == ".obj":
        try:
            positions, face_problem = _obj_problems(data)
        except ValueError as error:
            return [f"cannot parse OBJ: {error}"]
        problems += [face_problem] if face_problem else []
        count = None  # pymeshlab may split OBJ vertices (per-corner texture coordinates)
    else:
        count, positions = _ply_vertices(data)
    message = None if positions is None else nonfinite_vertices(positions)
    if message:
        problems.append(message)
    elif count is not None and count != loaded_vertices:
        problems.append(f"the file declares {count} vertices but only {loaded_vertices} could be read")
    return problems


def load_mesh(path: str | Path) -> TriangleMesh:
    """Read a PLY or OBJ triangle mesh with pymeshlab.

    Raises
    ------
    MeshError
        naming the file when it is missing, unreadable or has no triangles, and naming the
        vertex (index and value) or face when a coordinate or normal is NaN or infinite or a
        face indexes a missing vertex: a mesh is refused, never silently repaired.
    """
    import pymeshlab

    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{path}: mesh file not found")
    meshset = pymeshlab.MeshSet()
    try:
        meshset.load_new_mesh(str(path))
    except pymeshlab.PyMeshLabException as error:
        # pymeshlab's message spans lines; one line keeps a manifest error one line per problem.
        raise MeshError(f"{path}: cannot read mesh: {' '.join(str(error).split())}") from None
    mesh = meshset.current_mesh()
    problems = _file_problems(path, mesh.vertex_number())
    if problems:
        raise MeshError(f"{path}: {'; '.join(problems)}")
    vertices = np.asarray(mesh.vertex_matrix(), dtype=np.float64)
    faces = np.asarray(mesh.face_matrix(), dtype=np.int32)
    if faces.size == 0 or faces.ndim != 2 or faces.shape[1] != 3:
        raise MeshError(f"{path}: mesh has no triangles")
    has_normals = _file_has_normals(path)
    if has_normals:
        normals = np.asarray(mesh.vertex_normal_matrix(), dtype=np.float64)
        message = nonfinite_vertices(normals, "normal")
        if message:
            raise MeshError(f"{path}: {message}")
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
