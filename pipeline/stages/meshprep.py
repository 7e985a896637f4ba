"""Mesh preparation: repair the scanned mesh, optionally smooth and decimate it, recompute normals.

Reads the mesh of the layers below (:func:`pipeline.usdio.read_mesh`), runs
:func:`pipeline.acquisition.meshclean.clean_mesh` and, when asked, Taubin smoothing and quadric
decimation, and re-authors the mesh prim in this layer (points, indices, area-weighted vertex
normals, extent) with :func:`pipeline.stages.mesh.author_mesh`. A decimation is accepted only
when the silhouettes of the new mesh match the old ones in every shot (IoU, Embree ray casting
at reduced resolution); otherwise the stage fails and writes nothing.

With the defaults a clean mesh is not re-authored at all: the mesh layer's points stay
bit-identical, and the figures say ``changed = False``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import numpy as np

from ..configs import Fraction, NonNegativeFloat, NonNegativeInt, PositiveFloat, Range, check_config
from .. import usdio
from ..acquisition import meshclean
from ..geometry.mesh import vertex_normals
from ..runner import StageError
from .mesh import author_mesh

NAME = "meshprep"
VERSION = 1


class MeshPrepStageError(StageError):
    """The meshprep stage cannot run: a bad option (raised when the config is built) or bad data."""


@dataclass(frozen=True)
class Config:
    merge_duplicate_vertices: bool = True
    """Merge vertices at exactly the same position."""

    remove_duplicate_faces: bool = True
    """Remove faces repeating another face's three vertices."""

    remove_zero_area_faces: bool = True
    """Remove degenerate faces (zero area, to the tolerance ``degenerate_height``)."""

    degenerate_height: NonNegativeFloat = 1e-5
    """A face is degenerate when its height is below this fraction of its longest edge."""

    repair_non_manifold_edges: bool = True
    """Remove the fewest faces that leave every edge with at most two faces."""

    min_component_fraction: Annotated[float, Range(ge=0, lt=0.5)] = 0.002
    """Remove disconnected pieces with fewer than this fraction of the faces (0: keep all)."""

    taubin_steps: NonNegativeInt = 0
    """Taubin smoothing iterations (0: none). Smoothing moves the surface: use on noisy scans only."""

    taubin_lambda: float = 0.5
    """Taubin shrink factor."""

    taubin_mu: float = -0.53
    """Taubin inflate factor (negative, |mu| > lambda)."""

    target_faces: NonNegativeInt = 0
    """Decimate to about this many faces (0: no decimation by count)."""

    max_error: NonNegativeFloat = 0.0
    """Decimate as far as possible while every input vertex stays within this distance (world
    units) of the new surface (0: no decimation by error). Exclusive with ``target_faces``."""

    min_silhouette_iou: Fraction = 0.98
    """A decimated or smoothed mesh must keep at least this silhouette IoU in every shot."""

    silhouette_scale: PositiveFloat = 0.25
    """Resolution factor of the silhouette check (of each shot's image size)."""

    def __post_init__(self):
        check_config(self, MeshPrepStageError, NAME)
        if self.target_faces and self.max_error:
            raise MeshPrepStageError("meshprep: give target_faces or max_error, not both")


def _options(config: Config) -> meshclean.CleanOptions:
    return meshclean.CleanOptions(
        merge_duplicate_vertices=config.merge_duplicate_vertices, remove_duplicate_faces=config.remove_duplicate_faces,
        remove_zero_area_faces=config.remove_zero_area_faces, repair_non_manifold_edges=config.repair_non_manifold_edges,
        min_component_fraction=config.min_component_fraction, remove_unreferenced_vertices=True,
        degenerate_height=config.degenerate_height, taubin_steps=config.taubin_steps,
        taubin_lambda=config.taubin_lambda, taubin_mu=config.taubin_mu)


def run(ctx, config: Config) -> dict:
    mesh = usdio.read_mesh(ctx.stage)
    before = (mesh.vertices, mesh.faces)
    try:
        vertices, faces, report = meshclean.clean_mesh(mesh.vertices, mesh.faces, _options(config))
        error = 0.0
        if config.target_faces or config.max_error:
            vertices, faces, error = meshclean.decimate(vertices, faces, config.target_faces or None,
                                                        config.max_error or None)
            report["changed"] = report["changed"] or len(faces) != len(before[1])
    except meshclean.MeshPrepError as exc:
        raise MeshPrepStageError(f"meshprep: {exc}") from None
    figures = {"vertices_before": len(before[0]), "faces_before": len(before[1]),
               "vertices_after": len(vertices), "faces_after": len(faces),
               **{k: v for k, v in report.items()}, "decimation_error": error}
    if report["changed"] and (config.taubin_steps or config.target_faces or config.max_error):
        # Reshaping operations must not change what the cameras see.
        shots = usdio.read_shots(ctx.stage)
        ious = meshclean.silhouette_ious(before, (vertices, faces), [s.camera for s in shots], config.silhouette_scale)
        worst = int(np.argmin(ious))
        figures["min_silhouette_iou"] = float(ious[worst])
        if ious[worst] < config.min_silhouette_iou:
            raise MeshPrepStageError(f"meshprep: silhouette IoU {ious[worst]:.4f} in {shots[worst].name} is below "
                             f"min_silhouette_iou {config.min_silhouette_iou}; decimate less (target_faces / "
                             "max_error) or smooth less. Nothing written.")
    if report["changed"]:
        author_mesh(ctx.stage, usdio.mesh_path(ctx.name), vertices, faces, vertex_normals(vertices, faces))
    usdio.set_figures(ctx.pipeline_prim(), figures)
    return figures
