"""The stage contract: order, input digests, skip / ``--force``, atomic writes.

An object's folder ``OUT/<name>/`` (ASWF asset structure)::

    <name>.usda        asset interface: defaultPrim /<name>, kind component, payload -> payload.usda,
                       variant set ``rig`` (``off`` by default: the capture's cameras and lights)
    payload.usda       sublayers every stage layer that has run, strongest (latest stage) first
    <stage>.usda       one layer per stage (capture, mesh, hdr, ..., lumitexels, fit, asset)
    data/<stage>/      that stage's data files (numpy arrays), referenced from its layer
    maps/              textures (written by the asset stage)

A stage is a module of :mod:`pipeline.stages` with

``NAME``          the stage's name (its layer is ``<NAME>.usda``)
``VERSION``       bumped when the stage's output changes for the same input
``Config``        a frozen dataclass, one docstring per field
``OUTPUT_DIRS``   optional, folders (relative to the object folder) the stage owns; default ``data/<NAME>``
``OUTPUT_FILES``  optional, single files at the object folder's top the stage owns (``report.json``)
``fingerprint``   optional ``(ctx, config) -> str``: digest of inputs outside the stage (ingest: files)
``applies``       optional ``(ctx, config) -> bool``: False skips the stage for this object
``run``           ``(ctx, config) -> dict`` of key figures; authors into ``ctx.stage``

The stage reads the layers of the stages before it (``ctx.stage`` composes them under its own new
layer, the edit target) and never calls another stage. The runner records a digest of the config,
the stage version, the upstream digests and the fingerprint in the layer's ``customLayerData``; a
re-run with the same digest is skipped unless forced. Output is written to staging folders and
renamed into place, the layer last: a stage killed halfway leaves the previous state intact, and
a data folder whose ``.digest`` does not match its layer is never trusted.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import gc
import hashlib
import importlib
import json
import logging
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
from pxr import Sdf, Usd, UsdGeom

from . import usdio
from .errors import StageError  # defined without USD, for the numeric core; runner.StageError is the contract's name

log = logging.getLogger("svbrdf")

#: Every stage in pipeline order. A stage whose module is absent is not part of the pipeline yet.
STAGE_ORDER = ("capture", "mesh", "hdr", "meshprep", "poses", "lights", "lumitexels", "fit", "asset")
PAYLOAD = "payload.usda"
DIGEST_FILE = ".digest"


class StageMetrics(NamedTuple):
    """The numbers every stage of an object shares (USD stage metadata), on :class:`StageContext`."""

    meters_per_unit: float
    up_axis: str


def stage_module(name: str):
    """The module of stage ``name``, or None when the pipeline has no such stage yet."""
    try:
        return importlib.import_module(f"pipeline.stages.{name}")
    except ModuleNotFoundError as error:
        if error.name == f"pipeline.stages.{name}":
            return None
        raise


def available_stages() -> list[str]:
    """Stages of :data:`STAGE_ORDER` that exist, in order."""
    return [name for name in STAGE_ORDER if stage_module(name) is not None]


#: Field-metadata key marking a config field as execution-only (see :func:`execution_field`).
EXECUTION = "svbrdf:execution"


def execution_field(default, **kwargs) -> dataclasses.Field:
    """A config field that says how a stage runs, never what it computes (workers, batch sizes).

    Such a field stays out of the stage's digest and its recorded config, so an object folder
    moved to a machine with another core count is still up to date and its layers' bytes do not
    name the machine. A field may be marked only when every value gives bit-identical output;
    a test shows it for each marked field.
    """
    return dataclasses.field(default=default, metadata={**kwargs.pop("metadata", {}), EXECUTION: True}, **kwargs)


def is_execution_field(config_field: dataclasses.Field) -> bool:
    """Whether a dataclass field was declared with :func:`execution_field`."""
    return bool(config_field.metadata.get(EXECUTION, False))


def config_to_dict(config, execution: bool = True) -> dict:
    """A config dataclass as JSON-ready values (paths and tuples turned into str and lists,
    numpy scalars into Python numbers: ``np.int64(3)`` and ``3`` are the same config).

    ``execution=False`` leaves out the execution-only fields (:func:`execution_field`): what the
    digest and the layer's record hold, the fields that decide the result.
    """
    def plain(value):
        if isinstance(value, Path):
            return str(value)
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        if isinstance(value, np.generic):
            return value.item()
        return value
    return {f.name: plain(getattr(config, f.name)) for f in dataclasses.fields(config)
            if execution or not is_execution_field(f)}


def file_digest(path: Path) -> str:
    """blake2b of a file's bytes (streamed)."""
    digest = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


# --------------------------------------------------------------------------- the object folder
@dataclass
class ObjectFolder:
    """``OUT/<name>/`` of one object."""

    path: Path

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def interface(self) -> Path:
        return self.path / f"{self.name}.usda"

    def layer(self, stage: str) -> Path:
        return self.path / f"{stage}.usda"

    def layer_record(self, stage: str) -> dict | None:
        """The ``svbrdf`` record (digest, config, figures) of a stage's layer, or None."""
        path = self.layer(stage)
        if not path.is_file():
            return None
        layer = Sdf.Layer.OpenAsAnonymous(str(path))
        return dict(layer.customLayerData.get("svbrdf", {})) if layer else None

    def done_stages(self) -> list[str]:
        return [name for name in STAGE_ORDER if self.layer(name).is_file()]

    def differing_outputs(self, other: "ObjectFolder") -> list[Path]:
        """Files of ``maps/`` and ``data/`` (relative paths) whose bytes differ in ``other`` or
        that it lacks: same input, same output (``svbrdf batch`` against ``svbrdf run``)."""
        mine = sorted(p for part in ("maps", "data") for p in (self.path / part).rglob("*") if p.is_file())
        return [p.relative_to(self.path) for p in mine
                if not (other.path / p.relative_to(self.path)).is_file()
                or (other.path / p.relative_to(self.path)).read_bytes() != p.read_bytes()]

    def committed_layers(self) -> dict[str, int]:
        """``{stage: its layer's mtime_ns}`` of every committed stage (whether a rerun rewrote one)."""
        return {name: self.layer(name).stat().st_mtime_ns for name in self.done_stages()}

    def open_stage(self, rig: bool = True) -> Usd.Stage:
        """The composed object stage (interface with its payload loaded).

        Parameters
        ----------
        rig : select the interface's ``rig`` variant ``on`` (in the session layer), so the
            capture's cameras and lights (``usdio.read_shots``) are there; False gives the
            published view, as a user's import sees it (rig off).
        """
        if not self.interface.is_file():
            raise StageError(f"{self.path}: not an object folder (no {self.interface.name}); run `svbrdf ingest` first")
        return usdio.select_rig(Usd.Stage.Open(str(self.interface)), rig)


def write_layer_atomically(layer: Sdf.Layer, path: Path) -> None:
    """Export an Sdf layer to ``path`` through a temporary file and a rename."""
    temporary = path.with_name(f".{path.stem}.{os.getpid()}.tmp.usda")
    if not layer.Export(str(temporary)):
        raise StageError(f"{path}: USD could not write the layer")
    os.replace(temporary, path)
    # A layer already open in this process would keep serving its old content.
    cached = Sdf.Layer.Find(str(path))
    if cached:
        cached.Reload(force=True)


def write_asset_structure(folder: ObjectFolder, meters_per_unit: float, up_axis: str) -> None:
    """(Re)write ``<name>.usda`` and ``payload.usda`` to match the stage layers present."""
    name = folder.name
    payload = Sdf.Layer.CreateAnonymous(".usda")
    payload.subLayerPaths = [f"./{stage}.usda" for stage in reversed(STAGE_ORDER) if folder.layer(stage).is_file()]
    payload.defaultPrim = name
    _set_metrics(payload, meters_per_unit, up_axis)
    write_layer_atomically(payload, folder.path / PAYLOAD)

    interface = Sdf.Layer.CreateAnonymous(".usda")
    stage = Usd.Stage.Open(interface, Usd.Stage.LoadNone)
    root = UsdGeom.Xform.Define(stage, usdio.root_path(name)).GetPrim()
    stage.SetDefaultPrim(root)
    Usd.ModelAPI(root).SetKind("component")
    root.GetPayloads().AddPayload(f"./{PAYLOAD}")
    # The capture rig (a camera and a light per shot) is provenance, not part of the component:
    # off by default so an import does not light the user's scene, `rig = "on"` brings it back.
    usdio.author_rig_variants(stage, name)
    UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    UsdGeom.SetStageUpAxis(stage, up_axis)
    interface.documentation = f"{name}: asset interface (svbrdf-pipeline). Stages: {', '.join(folder.done_stages())}"
    write_layer_atomically(interface, folder.interface)


def _set_metrics(layer: Sdf.Layer, meters_per_unit: float, up_axis: str) -> None:
    layer.pseudoRoot.SetInfo("metersPerUnit", meters_per_unit)
    layer.pseudoRoot.SetInfo("upAxis", up_axis)


# --------------------------------------------------------------------------- the stage context
@dataclass
class StageContext:
    """What a stage's ``run`` gets: the composed upstream stage and where to write.

    Attributes
    ----------
    folder : the object folder.
    stage_name : this stage's name.
    stage : ``Usd.Stage`` composing the upstream layers, edit target = this stage's new layer.
    layer : the new (anonymous) layer; saved as ``<stage_name>.usda`` when ``run`` returns.
    metrics : the object's :class:`StageMetrics` (metersPerUnit, upAxis), read from its capture
        layer; the capture stage, which has none yet, sets them from the manifest.
    """

    folder: ObjectFolder
    stage_name: str
    stage: Usd.Stage
    layer: Sdf.Layer
    output_dirs: tuple[str, ...]
    _module: object = None
    _staging: dict = field(default_factory=dict)
    _staged_files: dict = field(default_factory=dict)
    _metrics: StageMetrics | None = None

    @property
    def name(self) -> str:
        return self.folder.name

    @property
    def metrics(self) -> StageMetrics:
        if self._metrics is None:
            raise StageError(f"{self.folder.path}: no capture layer; run `svbrdf ingest` first")
        return self._metrics

    @metrics.setter
    def metrics(self, value) -> None:
        self._metrics = StageMetrics(float(value[0]), str(value[1]))

    def output_dir(self, relative: str | None = None) -> Path:
        """The staging folder standing in for ``relative`` (default ``data/<stage>``) until commit."""
        relative = relative or self.output_dirs[0]
        if relative not in self.output_dirs:
            raise StageError(f"stage {self.stage_name} does not own {relative!r} (OUTPUT_DIRS: {self.output_dirs})")
        if relative not in self._staging:
            staging = self.folder.path / f".staging-{relative.replace('/', '-')}-{os.getpid()}"
            shutil.rmtree(staging, ignore_errors=True)
            staging.mkdir(parents=True)
            self._staging[relative] = staging
        return self._staging[relative]

    def output_file(self, relative: str) -> Path:
        """A staging path for a single file the stage owns at the object folder's top (``report.json``);
        renamed into place at commit, with the folders, before the layer."""
        if relative not in getattr(self._module, "OUTPUT_FILES", ()):
            raise StageError(f"stage {self.stage_name} does not own {relative!r} (OUTPUT_FILES)")
        staged = self.folder.path / f".staging-file-{relative.replace('/', '-')}-{os.getpid()}"
        self._staged_files[relative] = staged
        return staged

    def asset_path(self, staged_file: Path) -> str:
        """Layer-relative asset path (``./data/<stage>/x.npy``) of a file written in a staging folder."""
        staged_file = Path(staged_file)
        for relative, staging in self._staging.items():
            if staged_file.is_relative_to(staging):
                return f"./{relative}/{staged_file.relative_to(staging).as_posix()}"
        if staged_file.is_relative_to(self.folder.path):
            return f"./{staged_file.relative_to(self.folder.path).as_posix()}"
        raise StageError(f"{staged_file} is not inside an output folder of stage {self.stage_name}")

    def pipeline_prim(self):
        """This stage's ``/<name>/Pipeline/<Stage>`` scope (defined on first use)."""
        return usdio.define_scope(self.stage, usdio.pipeline_path(self.name, self.stage_name))


# --------------------------------------------------------------------------- running one stage
def upstream_stages(folder: ObjectFolder, name: str) -> list[str]:
    """Stages before ``name`` in order whose layers exist."""
    before = STAGE_ORDER[: STAGE_ORDER.index(name)]
    return [stage for stage in before if folder.layer(stage).is_file()]


def compute_digest(module, config, upstream_records: list[dict], fingerprint: str) -> str:
    """Digest of what decides a stage's output: stage, version, the result-changing config
    fields (not the execution-only ones), the upstream digests and the stage's fingerprint."""
    payload = json.dumps({"stage": module.NAME, "version": getattr(module, "VERSION", 1),
                          "config": config_to_dict(config, execution=False),
                          "upstream": [record.get("digest") for record in upstream_records],
                          "fingerprint": fingerprint}, sort_keys=True, default=str)
    return hashlib.blake2b(payload.encode(), digest_size=16).hexdigest()


def is_up_to_date(folder: ObjectFolder, module, digest: str) -> bool:
    """The stage's layer records ``digest`` and every folder it owns carries the same digest."""
    record = folder.layer_record(module.NAME)
    if not record or record.get("digest") != digest:
        return False
    for relative in output_dirs(module):
        marker = folder.path / relative / DIGEST_FILE
        if marker.exists() and marker.read_text().strip() != digest:
            return False
        if not marker.exists() and (folder.path / relative).exists():
            return False
    return True


def output_dirs(module) -> tuple[str, ...]:
    return tuple(getattr(module, "OUTPUT_DIRS", (f"data/{module.NAME}",)))


def _input_stage(folder: ObjectFolder, upstream: list[str]):
    root = Sdf.Layer.CreateAnonymous(".usda")
    new_layer = Sdf.Layer.CreateAnonymous(".usda")
    root.subLayerPaths = [new_layer.identifier] + [str(folder.layer(s)) for s in reversed(upstream)]
    stage = Usd.Stage.Open(root)
    stage.SetEditTarget(Usd.EditTarget(new_layer))
    return stage, new_layer


def _commit(ctx: StageContext, module, digest: str, record: dict) -> None:
    """Move staged folders into place, then the layer, then rewrite payload and interface."""
    trash = []
    for relative in output_dirs(module):
        final = ctx.folder.path / relative
        staging = ctx._staging.get(relative)
        if staging is None:
            staging = ctx.output_dir(relative)
        (staging / DIGEST_FILE).write_text(digest + "\n")
        if final.exists():
            old = final.with_name(f".old-{final.name}-{os.getpid()}")
            os.replace(final, old)
            trash.append(old)
        final.parent.mkdir(parents=True, exist_ok=True)
        os.replace(staging, final)
    for relative, staged in ctx._staged_files.items():
        if staged.exists():
            os.replace(staged, ctx.folder.path / relative)
    meters_per_unit, up_axis = ctx.metrics
    _set_metrics(ctx.layer, meters_per_unit, up_axis)
    ctx.layer.customLayerData = {"svbrdf": record}
    ctx.layer.documentation = f"svbrdf-pipeline stage '{module.NAME}' (version {getattr(module, 'VERSION', 1)})"
    write_layer_atomically(ctx.layer, ctx.folder.layer(module.NAME))
    write_asset_structure(ctx.folder, meters_per_unit, up_axis)
    for old in trash:
        shutil.rmtree(old, ignore_errors=True)


def stage_metrics(folder: ObjectFolder) -> StageMetrics:
    """metersPerUnit and upAxis of an existing object (from its capture layer)."""
    layer = Sdf.Layer.FindOrOpen(str(folder.layer("capture")))
    if layer is None:
        raise StageError(f"{folder.path}: no capture layer; run `svbrdf ingest` first")
    info = layer.pseudoRoot
    return StageMetrics(float(info.GetInfo("metersPerUnit") or 1.0), str(info.GetInfo("upAxis") or "Z"))


def run_stage(folder: ObjectFolder, name: str, config=None, force: bool = False) -> dict:
    """Run one stage on an object folder (skipped when up to date and not forced).

    Returns
    -------
    dict with ``stage``, ``status`` ("ran", "skipped" or "not applicable"), ``seconds``, ``figures``.
    """
    module = stage_module(name)
    if module is None:
        raise StageError(f"unknown stage {name!r}; stages: {', '.join(available_stages())}")
    config = config if config is not None else module.Config()
    upstream = upstream_stages(folder, name)
    records = [folder.layer_record(s) or {} for s in upstream]
    _remove_stale_staging(folder, module)
    stage, new_layer = _input_stage(folder, upstream)
    ctx = StageContext(folder, name, stage, new_layer, output_dirs(module), module,
                       _metrics=stage_metrics(folder) if folder.layer("capture").is_file() else None)
    try:
        if hasattr(module, "applies") and not module.applies(ctx, config):
            return {"stage": name, "status": "not applicable", "seconds": 0.0, "figures": {}}
        fingerprint = module.fingerprint(ctx, config) if hasattr(module, "fingerprint") else ""
        digest = compute_digest(module, config, records, fingerprint)
        if not force and is_up_to_date(folder, module, digest):
            log.info("%s: up to date (digest %s), skipped; --force redoes it", name, digest[:12])
            return {"stage": name, "status": "skipped", "seconds": 0.0,
                    "figures": (folder.layer_record(name) or {}).get("figures", {})}
        log.info("%s: running", name)
        start = time.perf_counter()
        figures = module.run(ctx, config) or {}
        seconds = time.perf_counter() - start
        record = {"stage": name, "digest": digest, "version": getattr(module, "VERSION", 1),
                  # like the digest, without execution-only fields: the layer does not name the machine
                  "config": json.dumps(config_to_dict(config, execution=False), sort_keys=True),
                  "figures": _plain_figures(figures)}  # no timings: same input, same bytes
        _commit(ctx, module, digest, record)
        log.info("%s: done in %.1f s", name, seconds)
        return {"stage": name, "status": "ran", "seconds": seconds, "figures": figures}
    finally:
        for staging in ctx._staging.values():
            shutil.rmtree(staging, ignore_errors=True)
        for staged in ctx._staged_files.values():
            staged.unlink(missing_ok=True)


def _remove_stale_staging(folder: ObjectFolder, module) -> None:
    """Staging folders left by a killed run of this stage: never trusted, removed before a new run."""
    for relative in output_dirs(module):
        for stale in folder.path.glob(f".staging-{relative.replace('/', '-')}-*"):
            shutil.rmtree(stale, ignore_errors=True)
    for relative in getattr(module, "OUTPUT_FILES", ()):
        for stale in folder.path.glob(f".staging-file-{relative.replace('/', '-')}-*"):
            stale.unlink(missing_ok=True)
    for stale in folder.path.glob(f".{module.NAME}.*.tmp.usda"):
        stale.unlink(missing_ok=True)


def _plain_figures(figures: dict) -> dict:
    """Scalar figures only (USD customLayerData holds plain values)."""
    out = {}
    for key, value in figures.items():
        if isinstance(value, bool) or isinstance(value, str):
            out[key] = value
        elif hasattr(value, "__float__") and not isinstance(value, (list, tuple, dict)):
            number = float(value)
            out[key] = int(number) if float(number).is_integer() and not isinstance(value, float) else number
    return out


def run_pipeline(folder: ObjectFolder, configs: dict | None = None, force: bool = False,
                 stages: list[str] | None = None, on_result=None) -> list[dict]:
    """Run ``stages`` (default: every available stage) in pipeline order.

    ``on_result``, if given, is called with each stage's result (see :func:`run_stage`) as soon
    as that stage is done.
    """
    configs = configs or {}
    results = []
    for name in stages or available_stages():
        results.append(run_stage(folder, name, configs.get(name), force))
        release_freed_memory()  # the next stage starts from what this one still holds
        if on_result is not None:
            on_result(results[-1])
    return results


def release_freed_memory() -> bool:
    """Hand the heap memory freed so far back to the system; False where the C library has no
    ``malloc_trim`` (glibc has it).

    glibc keeps freed blocks in its arenas (one per thread that allocated: numba's, the I/O
    pools'), so a stage's freed arrays stayed resident into the next stage of ``svbrdf run``:
    after the 2048² object's fit stage the process held 0.65 GB, 0.27 GB once trimmed, and the
    asset stage peaks on top of what it inherits (issue 19: a 4 GB bound).
    """
    gc.collect()
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"))
        trim = libc.malloc_trim
    except (OSError, AttributeError, TypeError):
        return False
    trim(0)
    return True
