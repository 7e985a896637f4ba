"""The library's entry point: a capture manifest in, the asset out (what ``svbrdf run`` does).

::

    import pipeline
    asset = pipeline.reconstruct("capture.json", "out", fit={"materials": 3})
    # out/<name>/<name>.usda

``svbrdf run`` / ``svbrdf ingest``, ``svbrdf demo``, ``examples/reconstruct.py`` and the tests
call these functions; the command line only parses options into their arguments.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable

from .configs import with_overrides
from .presets import preset_overrides

#: The stages of ``ingest``: the capture and mesh layers.
INGEST_STAGES = ("capture", "mesh")


def stage_configs(preset: str | None = None, **configs) -> dict:
    """Every available stage's config: its defaults, then the preset's overrides, then ``configs``.

    Parameters
    ----------
    preset : a name of :data:`pipeline.presets.PRESETS`, or None (the defaults).
    **configs : per stage (``fit=...``), either a config instance, used as is (the preset does
        not touch it), or a dict of field values applied over the preset's.

    Raises
    ------
    ValueError for an unknown preset, stage or field (naming what there is); the stage's
    :class:`~pipeline.errors.StageError` subclass for a value outside a field's choices or range.
    """
    from .runner import available_stages, stage_module

    stages = available_stages()
    unknown = sorted(set(configs) - set(stages))
    if unknown:
        raise ValueError(f"no stage {', '.join(map(repr, unknown))}; stages: {', '.join(stages)}")
    overrides = preset_overrides(preset)
    out = {}
    for name in stages:
        config_cls = stage_module(name).Config
        given = configs.get(name)
        if given is not None and not isinstance(given, dict):
            if not isinstance(given, config_cls):
                raise ValueError(f"{name}=: expected a {config_cls.__module__}.{config_cls.__qualname__} "
                                 f"or a dict of its fields, got {type(given).__name__}")
            out[name] = given
            continue
        out[name] = with_overrides(config_cls, {**overrides.get(name, {}), **(given or {})}, stage=name)
    return out


def reconstruct(manifest: str | Path, out: str | Path, *, preset: str | None = None, force: bool = False,
                up_axis: str | None = None, allow_outside_paths: bool = False,
                on_result: Callable[[dict], None] | None = None, **configs) -> Path:
    """Ingest a capture and run every stage in order: what ``svbrdf run MANIFEST -o OUT`` does.

    Each stage is skipped when its inputs and config have not changed (``force`` redoes it).

    Parameters
    ----------
    manifest : the capture manifest (``svbrdf-capture/1`` JSON).
    out : output folder; the object goes to ``out/<name>/`` (``name`` from the manifest).
    preset : a named preset (:data:`pipeline.presets.PRESETS`: "seed", "sparse", "lightstage").
    force : redo every stage even when up to date.
    up_axis : the stage's ``upAxis`` metadata, "Y" or "Z" (None: the capture config's, "Z").
    allow_outside_paths : accept image and mesh paths that leave the manifest's folder.
    on_result : called with each stage's result dict (``stage``, ``status``, ``seconds``,
        ``figures``) as soon as that stage is done.
    **configs : stage configs by stage name, e.g. ``fit=MaterialFitConfig(materials=3)`` or
        ``fit={"materials": 3}, lumitexels={"density": 0.5}`` (see :func:`stage_configs`).

    Returns
    -------
    Path of the asset interface ``out/<name>/<name>.usda`` (the file to open in a DCC tool; its
    folder is the object folder the per-stage commands take).
    """
    from .runner import available_stages

    return _run(manifest, out, available_stages(), preset, force, up_axis, allow_outside_paths, on_result, configs)


def ingest(manifest: str | Path, out: str | Path, *, force: bool = False, up_axis: str | None = None,
           allow_outside_paths: bool = False, on_result: Callable[[dict], None] | None = None, **configs) -> Path:
    """Validate a capture manifest and write the object's capture and mesh layers (``svbrdf ingest``).

    Parameters and return value as :func:`reconstruct` (no preset: it touches no ingest stage).
    """
    return _run(manifest, out, INGEST_STAGES, None, force, up_axis, allow_outside_paths, on_result, configs)


def _run(manifest, out, stages, preset, force, up_axis, allow_outside_paths, on_result, configs) -> Path:
    from .manifest import load_manifest
    from .runner import ObjectFolder, run_pipeline

    resolved = stage_configs(preset, **configs)  # a bad option fails before anything is read
    # Fails early, naming the file, shot and key, before anything is written: every image is
    # decoded here (the capture stage's own check skips the files decoded unchanged since).
    capture = load_manifest(manifest, allow_outside_paths=allow_outside_paths)
    capture_fields = {"manifest": capture.path, "allow_outside_paths": allow_outside_paths}
    if up_axis is not None:
        capture_fields["up_axis"] = up_axis
    resolved["capture"] = dataclasses.replace(resolved["capture"], **capture_fields)
    folder = ObjectFolder(Path(out).resolve() / capture.name)
    folder.path.mkdir(parents=True, exist_ok=True)
    run_pipeline(folder, resolved, force=force, stages=list(stages), on_result=on_result)
    return folder.interface
