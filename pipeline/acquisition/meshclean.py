"""Scanned-mesh preparation: repair (pymeshlab), optional Taubin smoothing, decimation
(fast-simplification) and the silhouette check used to accept a decimation.

Repairs, in order (each one's removed-element count is reported):

1. merge duplicate vertices (exactly coincident positions: split seams of a scan export);
2. remove duplicate faces (the same three vertices);
3. remove zero-area faces (collinear or repeated corners, to a relative tolerance: no normal);
4. repair non-manifold edges (edges of three or more faces): the loosest faces on such an edge
   (most open edges: fins, flaps) are dropped first, pymeshlab fixes any remainder; the
   lumitexel stage's ray casting and normal interpolation assume a 2-manifold surface;
5. remove small disconnected pieces (fewer than ``min_component_fraction`` of the faces:
   floating scan debris that would occlude shots);
6. remove unreferenced vertices.

A mesh none of these touch is returned as the very same arrays, so a clean input stays
bit-identical.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class MeshPrepError(ValueError):
    """A mesh the preparation cannot deliver (nothing left after cleaning, bad target)."""


@dataclass(frozen=True)
class CleanOptions:
    """Which repairs to run (see the module docstring)."""

    merge_duplicate_vertices: bool = True
    remove_duplicate_faces: bool = True
    remove_zero_area_faces: bool = True
    repair_non_manifold_edges: bool = True
    min_component_fraction: float = 0.002
    remove_unreferenced_vertices: bool = True
    degenerate_height: float = 1e-5
    taubin_steps: int = 0
    taubin_lambda: float = 0.5
    taubin_mu: float = -0.53


def _meshset(vertices: np.ndarray, faces: np.ndarray):
    import pymeshlab

    meshset = pymeshlab.MeshSet()
    meshset.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(vertices, dtype=np.float64),
                                    face_matrix=np.asarray(faces, dtype=np.int32)))
    return meshset


def _counts(meshset) -> tuple[int, int]:
    mesh = meshset.current_mesh()
    return mesh.vertex_number(), mesh.face_number()


def _edge_faces(faces: np.ndarray):
    """Undirected edges of every face: ``edge id (nf, 3)`` and the face count of each edge id."""
    faces = np.asarray(faces, dtype=np.int64)
    first = faces[:, [0, 1, 2]]
    second = faces[:, [1, 2, 0]]
    # One int64 key per undirected edge: 1-D unique is ~10x faster than unique over rows.
    keys = np.minimum(first, second) * (int(faces.max(initial=0)) + 1) + np.maximum(first, second)
    _, ids, counts = np.unique(keys.ravel(), return_inverse=True, return_counts=True)
    return ids.reshape(-1, 3), counts


def loose_non_manifold_faces(faces: np.ndarray, rounds: int = 10) -> np.ndarray:
    """Faces to drop so that no edge has more than two faces, preferring "loose" faces.

    On an edge with three or more faces, the faces with the most boundary edges go first: a fin
    or a dangling flap (scan artefacts) has open edges, the surface around it has none.
    pymeshlab's own repair removes *some* minimal set, which can punch a hole in the surface
    and keep the fin.

    Parameters
    ----------
    faces : (nf, 3) int.

    Returns
    -------
    drop : (nf,) bool, True for the faces to remove.
    resolved : bool, no non-manifold edge is left once they are removed.
    """
    drop = np.zeros(len(faces), dtype=bool)
    for _ in range(rounds):
        keep = np.nonzero(~drop)[0]
        ids, counts = _edge_faces(faces[keep])
        if counts.max(initial=0) <= 2:
            return drop, True
        looseness = (counts[ids] == 1).sum(axis=1)
        for edge in np.nonzero(counts > 2)[0]:
            local = np.nonzero((ids == edge).any(axis=1))[0]
            # Loosest first; among equals the later face (appended geometry) goes first.
            order = local[np.lexsort((-local, -looseness[local]))]
            drop[keep[order[: len(order) - 2]]] = True
    return drop, _edge_faces(faces[~drop])[1].max(initial=0) <= 2


def degenerate_faces(vertices: np.ndarray, faces: np.ndarray, height: float = 1e-5) -> np.ndarray:
    """Faces of (numerically) zero area: height over the longest edge below ``height``.

    Exact zero is the wrong test once points went through float32 (USD, PLY): a corner on the
    opposite edge is then off by ~1e-8 relative. A triangle 1e5 times longer than high has no
    usable normal either.

    Returns
    -------
    (nf,) bool.
    """
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    double_area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    longest = np.max([np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1),
                      np.linalg.norm(a - c, axis=1)], axis=0)
    return double_area <= height * longest**2


def _remove_degenerate_faces(meshset, height: float):
    mesh = meshset.current_mesh()
    vertices = np.asarray(mesh.vertex_matrix(), dtype=np.float64)
    faces = np.asarray(mesh.face_matrix(), dtype=np.int32)
    bad = degenerate_faces(vertices, faces, height)
    return _meshset(vertices, faces[~bad]) if bad.any() else meshset


def _repair_non_manifold_edges(meshset):
    """Drop loose faces on non-manifold edges, then let pymeshlab fix whatever remains."""
    mesh = meshset.current_mesh()
    vertices = np.asarray(mesh.vertex_matrix(), dtype=np.float64)
    faces = np.asarray(mesh.face_matrix(), dtype=np.int32)
    drop, resolved = loose_non_manifold_faces(faces)
    if drop.any():
        meshset = _meshset(vertices, faces[~drop])
    if not resolved:
        meshset.meshing_repair_non_manifold_edges()
    return meshset


def clean_mesh(vertices: np.ndarray, faces: np.ndarray, options: CleanOptions = CleanOptions()):
    """Repair a triangle mesh (and optionally smooth it).

    Parameters
    ----------
    vertices : (nv, 3) float64, world units.
    faces : (nf, 3) int.

    Returns
    -------
    vertices : (nv', 3) float64; faces : (nf', 3) int32 -- the input arrays themselves when
        nothing changed.
    report : dict of int, elements removed per repair (``duplicate_vertices``,
        ``duplicate_faces``, ``zero_area_faces``, ``non_manifold_faces``, ``small_piece_faces``,
        ``unreferenced_vertices``), ``smoothing_steps`` and ``changed`` (bool).

    Raises
    ------
    MeshPrepError when no face survives, or when a vertex is NaN or infinite or a face indexes a
        missing vertex (pymeshlab would drop those silently, and the faces around them).
    """
    from ..geometry.mesh import nonfinite_vertices

    problem = nonfinite_vertices(np.asarray(vertices, dtype=np.float64))
    faces_array = np.asarray(faces)
    if problem is None and faces_array.size and (faces_array.min() < 0 or faces_array.max() >= len(vertices)):
        problem = f"faces index vertices outside 0..{len(vertices) - 1}"
    if problem:
        raise MeshPrepError(problem)
    meshset = _meshset(vertices, faces)
    report = {}
    steps = [
        # Zero-area first: merging vertices later collapses more faces, counted there too.
        ("zero_area_faces", options.remove_zero_area_faces, None, {}),
        ("duplicate_vertices", options.merge_duplicate_vertices, "meshing_remove_duplicate_vertices", {}),
        ("duplicate_faces", options.remove_duplicate_faces, "meshing_remove_duplicate_faces", {}),
        ("non_manifold_faces", options.repair_non_manifold_edges, None, {}),
        ("small_piece_faces", options.min_component_fraction > 0, "meshing_remove_connected_component_by_face_number",
         {"mincomponentsize": max(int(np.ceil(options.min_component_fraction * len(faces))), 1), "removeunref": False}),
        ("unreferenced_vertices", options.remove_unreferenced_vertices, "meshing_remove_unreferenced_vertices", {}),
    ]
    for key, enabled, name, kwargs in steps:
        action = getattr(meshset, name) if name else None
        nv, nf = _counts(meshset)
        if enabled and key == "non_manifold_faces":
            meshset = _repair_non_manifold_edges(meshset)
        elif enabled and key == "zero_area_faces":
            meshset = _remove_degenerate_faces(meshset, options.degenerate_height)
        elif enabled:
            action(**kwargs)
        dv, df = nv - _counts(meshset)[0], nf - _counts(meshset)[1]
        if key == "duplicate_vertices":
            report[key] = dv
            # Faces whose corners merged into one another have zero area.
            report["zero_area_faces"] += df
        else:
            report[key] = dv if key == "unreferenced_vertices" else df
    if options.taubin_steps > 0:
        meshset.apply_coord_taubin_smoothing(lambda_=options.taubin_lambda, mu=options.taubin_mu,
                                             stepsmoothnum=options.taubin_steps)
    report["smoothing_steps"] = int(options.taubin_steps)
    mesh = meshset.current_mesh()
    if mesh.face_number() == 0:
        raise MeshPrepError("no face left after cleaning")
    out_vertices = np.asarray(mesh.vertex_matrix(), dtype=np.float64)
    out_faces = np.asarray(mesh.face_matrix(), dtype=np.int32)
    unchanged = (options.taubin_steps == 0 and out_vertices.shape == np.shape(vertices)
                 and out_faces.shape == np.shape(faces) and np.array_equal(out_faces, faces)
                 and np.array_equal(out_vertices, vertices))
    report["changed"] = not unchanged
    if unchanged:
        return vertices, faces, report
    return out_vertices, out_faces, report


def decimate(vertices: np.ndarray, faces: np.ndarray, target_faces: int | None = None,
             max_error: float | None = None, aggressiveness: float = 7.0):
    """Quadric decimation (fast-simplification) to a face count or to a geometric error.

    Parameters
    ----------
    target_faces : wanted face count (the result may be slightly below or above).
    max_error : alternatively, the largest distance (world units) allowed between the input's
        vertices and the decimated surface (pymeshlab Hausdorff sampling); the coarsest mesh of
        a bisection over face counts that meets it is returned.
    aggressiveness : fast-simplification ``agg`` (lower: slower, better shape).

    Returns
    -------
    vertices : (nv', 3) float64; faces : (nf', 3) int32; error : float, measured max distance.
    """
    import fast_simplification

    if (target_faces is None) == (max_error is None):
        raise MeshPrepError("decimate: give exactly one of target_faces or max_error")

    def run(count: int):
        # Fresh writable C arrays: the extension rejects read-only views (e.g. of USD arrays).
        v, f = fast_simplification.simplify(np.array(vertices, np.float64, order="C"),
                                            np.array(faces, np.int32, order="C"),
                                            target_count=int(count), agg=aggressiveness)
        return v, f.astype(np.int32)

    if target_faces is not None:
        if not 4 <= target_faces:
            raise MeshPrepError(f"decimate: target_faces must be >= 4, got {target_faces}")
        if target_faces >= len(faces):
            return vertices, faces, 0.0
        v, f = run(target_faces)
        return v, f, surface_distance(vertices, faces, v, f)
    low, high = 4, len(faces)
    best = (vertices, faces, 0.0)
    # Bisection on log(face count): the error grows roughly monotonically as faces go.
    for _ in range(8):
        count = int(round(np.sqrt(low * high)))
        if count >= high or count <= low:
            break
        v, f = run(count)
        error = surface_distance(vertices, faces, v, f)
        if error <= max_error:
            best, high = (v, f, error), count
        else:
            low = count
    return best


def surface_distance(vertices: np.ndarray, faces: np.ndarray, new_vertices: np.ndarray, new_faces: np.ndarray) -> float:
    """Largest distance from the original vertices to the new surface (pymeshlab Hausdorff)."""
    import pymeshlab

    meshset = _meshset(vertices, faces)
    meshset.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(new_vertices, np.float64),
                                    face_matrix=np.asarray(new_faces, np.int32)))
    result = meshset.get_hausdorff_distance(sampledmesh=0, targetmesh=1, samplevert=True, sampleface=False)
    return float(result["max"])


# --------------------------------------------------------------------------- silhouettes
def silhouette(caster, camera, scale: float = 0.25) -> np.ndarray:
    """Coverage of a mesh seen through a camera at reduced resolution (ray through each pixel centre).

    Parameters
    ----------
    caster : :class:`pipeline.geometry.raycast.RayCaster` of the mesh.
    camera : :class:`pipeline.manifest.Camera`.
    scale : resolution factor (0.25: a quarter of the width and height).

    Returns
    -------
    (round(h scale), round(w scale)) bool.
    """
    from .. import conventions

    width, height = max(int(round(camera.width * scale)), 1), max(int(round(camera.height * scale)), 1)
    sx, sy = width / camera.width, height / camera.height
    K = conventions.intrinsic_matrix(camera.fx * sx, camera.fy * sy, camera.cx * sx, camera.cy * sy)
    pixels = conventions.pixel_centres(width, height).reshape(-1, 2)
    origins, directions = conventions.camera_rays(pixels, K, camera.world_to_camera, camera.distortion)
    return caster.intersect(origins, directions).hit.reshape(height, width)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks (1.0 when both are empty)."""
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)


def silhouette_ious(before, after, cameras, scale: float = 0.25) -> list[float]:
    """IoU of the silhouettes of two meshes ``(vertices, faces)`` in every camera."""
    from ..geometry.raycast import RayCaster

    first, second = RayCaster(*before), RayCaster(*after)
    return [iou(silhouette(first, camera, scale), silhouette(second, camera, scale)) for camera in cameras]
