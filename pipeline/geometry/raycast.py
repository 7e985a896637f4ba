"""Batched ray queries against a triangle mesh with Embree (``embreex``).

Embree casts ~3 M rays/s per call here; callers pass millions of rays at once and never loop per
pixel. Rays are cast in float32 (Embree's precision), so shadow and visibility rays start a small
offset ``epsilon`` (in world units, scaled to the mesh) away from the surface.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Rays per Embree call: bounds the temporary float32 arrays (~100 MB per chunk).
RAY_CHUNK = 2_000_000


@dataclass
class Hits:
    """First intersections of a batch of rays.

    Attributes
    ----------
    hit : (n,) bool
    distance : (n,) float64, ray parameter t (ray directions are unit, so a distance); inf on a miss.
    face : (n,) int32, triangle index, -1 on a miss.
    bary : (n, 2) float64, Embree barycentrics (u, v) of the hit: ``p = (1-u-v) p0 + u p1 + v p2``.
    """

    hit: np.ndarray
    distance: np.ndarray
    face: np.ndarray
    bary: np.ndarray


class RayCaster:
    """An Embree scene of one triangle mesh.

    Parameters
    ----------
    vertices : (nv, 3) float
    faces : (nf, 3) int
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        from embreex import mesh_construction, rtcore_scene

        self._scene = rtcore_scene.EmbreeScene()
        self._vertices = np.ascontiguousarray(vertices, dtype=np.float32)
        self._faces = np.ascontiguousarray(faces, dtype=np.int32)
        self._mesh = mesh_construction.TriangleMesh(self._scene, self._vertices, self._faces)
        diagonal = float(np.linalg.norm(self._vertices.max(0) - self._vertices.min(0)))
        #: self-intersection offset: float32 spacing at the scene's scale, with margin.
        self.epsilon = max(diagonal, 1e-6) * 2e-5

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """First hits of rays ``origins (n, 3)``, unit ``directions (n, 3)``."""
        n = len(origins)
        distance = np.full(n, np.inf)
        face = np.full(n, -1, dtype=np.int32)
        bary = np.zeros((n, 2))
        for start in range(0, n, RAY_CHUNK):
            stop = min(start + RAY_CHUNK, n)
            out = self._scene.run(np.ascontiguousarray(origins[start:stop], dtype=np.float32),
                                  np.ascontiguousarray(directions[start:stop], dtype=np.float32),
                                  output=1)
            ids = out["primID"]
            hit = ids >= 0
            face[start:stop] = ids
            distance[start:stop] = np.where(hit, out["tfar"], np.inf)
            bary[start:stop, 0] = out["u"]
            bary[start:stop, 1] = out["v"]
        return Hits(face >= 0, distance, face, bary)

    def occluded(self, origins: np.ndarray, directions: np.ndarray, max_distance: np.ndarray | float) -> np.ndarray:
        """Whether anything blocks each ray before ``max_distance`` ``(n,)`` (inf allowed).

        Returns
        -------
        (n,) bool
        """
        n = len(origins)
        limit = np.broadcast_to(np.asarray(max_distance, dtype=np.float64), (n,))
        limit = np.minimum(limit, 1e30).astype(np.float32)
        blocked = np.zeros(n, dtype=bool)
        for start in range(0, n, RAY_CHUNK):
            stop = min(start + RAY_CHUNK, n)
            out = self._scene.run(np.ascontiguousarray(origins[start:stop], dtype=np.float32),
                                  np.ascontiguousarray(directions[start:stop], dtype=np.float32),
                                  dists=np.ascontiguousarray(limit[start:stop]), query="OCCLUDED")
            blocked[start:stop] = np.asarray(out) >= 0
        return blocked

    def _offset(self, points, direction, normals):
        """Ray origins moved off the surface: along the geometric side of the normal when given
        (robust at grazing angles), else along the ray."""
        if normals is None:
            return points + self.epsilon * direction
        side = np.sign(np.einsum("ij,ij->i", normals, direction))[:, None]
        return points + self.epsilon * (side * normals + direction)

    def visible_from(self, points: np.ndarray, eye: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
        """Whether surface ``points (n, 3)`` are unobstructed from a point ``eye (3,)``.

        The ray starts just off the surface (see ``_offset``) and stops short of the eye.
        """
        delta = np.asarray(eye, dtype=np.float64)[None, :] - points
        distance = np.linalg.norm(delta, axis=1)
        direction = delta / distance[:, None]
        origins = self._offset(points, direction, normals)
        return ~self.occluded(origins, direction, distance - 3 * self.epsilon)

    def lit_by(self, points: np.ndarray, to_light: np.ndarray, light_distance: np.ndarray,
               normals: np.ndarray | None = None) -> np.ndarray:
        """Whether ``points (n, 3)`` see the light along unit ``to_light (n, 3)`` (shadow rays).

        ``light_distance (n,)`` is inf for a directional light.
        """
        limit = np.where(np.isfinite(light_distance), light_distance - 3 * self.epsilon, np.inf)
        return ~self.occluded(self._offset(points, to_light, normals), to_light, limit)
