"""Open Job Description job bundles for a render farm: ``svbrdf batch ... --emit-openjd DIR``.

Open Job Description (OpenJD, ``openjd-model``) is the farm-neutral job format that AWS Deadline
Cloud runs, and ``openjd run`` (``openjd-cli``) runs on one machine. Each object becomes one job
bundle ``DIR/<name>/``: ``template.json``, one step per stage (``svbrdf ingest``, then
``svbrdf <stage> OUT/<name> <options>`` for every later stage, then ``svbrdf report``), each
depending on the one before, and its parameters (the capture, the output folder, the object's
name; the ``svbrdf`` command is a parameter too, as a farm's path to it differs) twice: as
``parameter_values.json`` (a Deadline Cloud job bundle's) and as ``parameters.json`` (a plain
map, ``openjd run template.json -p file://parameters.json --step report --run-dependencies``).

A step's options are the fields in which the batch's configs (preset and options) differ from
the stage's defaults, written as the stage command's own flags and read back through that
command's parser before anything is written: a field that does not come back equal stops the
export (:class:`pipeline.batch.BatchError`), so a farm never runs other settings than the batch
would. Execution-only fields (threads, processes) are left to the farm's machine. The outputs
are then ``svbrdf run``'s, byte for byte, like the batch's.
"""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

#: The template's specification (OpenJD 2023-09, what Deadline Cloud accepts).
SPECIFICATION = "jobtemplate-2023-09"


def stage_flags(stage: str, config, parser=None) -> list[str]:
    """The command-line flags of ``svbrdf <stage>`` that give ``config`` from the stage's defaults.

    ``parser``: the ``svbrdf`` argument parser the flags are read back through (built here when
    None; :func:`job_template` builds it once for all stages).

    Raises
    ------
    BatchError naming the field whose value the flags cannot carry.
    """
    from .batch import BatchError
    from .cli import build_parser
    from .configs import config_from_args
    from .runner import is_execution_field, stage_module

    default = stage_module(stage).Config()
    flags = []
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        if is_execution_field(field) or value == getattr(default, field.name):
            continue
        option = f"--{field.name.replace('_', '-')}"
        if isinstance(value, bool):
            flags.append(option if value else f"--no-{field.name.replace('_', '-')}")
        elif isinstance(value, (tuple, list)):
            flags += [option, ",".join(map(str, value))]
        else:
            flags += [option, str(value)]
    parser = parser or build_parser()
    parsed = config_from_args(type(config), parser.parse_args([stage, "OBJECT", *flags]))
    for field in dataclasses.fields(config):
        if not is_execution_field(field) and getattr(parsed, field.name) != getattr(config, field.name):
            raise BatchError(f"{stage}.{field.name} = {getattr(config, field.name)!r} cannot be written as a flag of "
                             f"'svbrdf {stage}' (it reads back as {getattr(parsed, field.name)!r})")
    return flags


def job_template(configs: dict, stages: list[str]) -> dict:
    """The OpenJD job template of one object: parameters and one step per stage."""
    from .api import INGEST_STAGES
    from .cli import build_parser

    folder = "{{Param.OutputFolder}}/{{Param.ObjectName}}"
    parser = build_parser()

    def step(name: str, args: list[str], after: str | None) -> dict:
        body = {"name": name,
                "script": {"actions": {"onRun": {"command": "{{Param.Svbrdf}}", "args": ["-q", *args]}}}}
        if after:
            body["dependencies"] = [{"dependsOn": after}]
        return body

    steps = [step("ingest", ["ingest", "{{Param.CaptureManifest}}", "-o", "{{Param.OutputFolder}}"], None)]
    for stage in stages:
        if stage not in INGEST_STAGES:
            steps.append(step(stage, [stage, folder, *stage_flags(stage, configs[stage], parser)], steps[-1]["name"]))
    steps.append(step("report", ["report", folder], steps[-1]["name"]))
    return {
        "specificationVersion": SPECIFICATION,
        "name": "svbrdf {{Param.ObjectName}}",
        "parameterDefinitions": [
            {"name": "CaptureManifest", "type": "PATH", "objectType": "FILE", "dataFlow": "IN",
             "description": "The capture manifest (svbrdf-capture/1 JSON)."},
            {"name": "OutputFolder", "type": "PATH", "objectType": "DIRECTORY", "dataFlow": "OUT",
             "description": "The batch's output folder: the object goes to OutputFolder/ObjectName."},
            {"name": "ObjectName", "type": "STRING", "description": "The manifest's object name."},
            {"name": "Svbrdf", "type": "STRING", "default": "svbrdf",
             "description": "The svbrdf command on the farm's machines."},
        ],
        "steps": steps,
    }


def write_bundles(manifests: list[Path], out: Path, folder: Path, preset, overrides: dict,
                  svbrdf: str = "svbrdf") -> list[Path]:
    """One job bundle per capture under ``folder``; returns their folders.

    The template is checked by ``openjd-model`` (its own parser of the specification) before
    it is written; every file is written atomically.
    """
    from openjd.model import decode_job_template

    from .api import stage_configs
    from .runner import available_stages

    configs = stage_configs(preset, **{k: dict(v) for k, v in overrides.items()})
    template = job_template(configs, available_stages())
    decode_job_template(template=template)  # raises on anything the specification refuses
    bundles = []
    from .batch import BatchError

    for manifest in manifests:
        try:
            name = json.loads(Path(manifest).read_text())["name"]
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise BatchError(f"{manifest}: no object name to give its job ({type(error).__name__}: {error})") from None
        bundle = Path(folder) / name
        bundle.mkdir(parents=True, exist_ok=True)
        values = {"CaptureManifest": str(Path(manifest).resolve()), "OutputFolder": str(Path(out).resolve()),
                  "ObjectName": name, "Svbrdf": svbrdf}
        deadline = {"parameterValues": [{"name": k, "value": v} for k, v in values.items()]}
        for file, data in (("template.json", template), ("parameter_values.json", deadline),
                           ("parameters.json", values)):
            temporary = bundle / f".{file}.{os.getpid()}"
            temporary.write_text(json.dumps(data, indent=1))
            os.replace(temporary, bundle / file)
        bundles.append(bundle)
    return bundles
