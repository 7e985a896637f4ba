"""The ``svbrdf`` command: parses options into stage configs and calls the runner; no maths here.

::

    svbrdf ingest CAPTURE.json -o OUT          validate the manifest, write OUT/<name>/ (capture + mesh layers)
    svbrdf run CAPTURE.json -o OUT             ingest, then every stage in order (--fit-materials 3 ...)
    svbrdf <stage> OUT/<name> [options]        run one stage (lumitexels, fit, asset, ...)
    svbrdf inspect OUT/<name>                  shots, lights, mesh, stages done and their key figures
    svbrdf render ASSET --camera ... --light ...   render the asset under a camera and light
    svbrdf evaluate ASSET HELDOUT.json -o DIR  relight under held-out shots, compare with photographs
    svbrdf synth FOLDER [options]              write a synthetic capture with known truth
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import pipeline  # noqa: F401  (registers the USD plugins before pxr opens anything)

from . import progress
from .configs import add_config_options, config_from_args

log = logging.getLogger("svbrdf")

#: Errors that are the user's input, reported in one clear message with exit code 2.
EXIT_INPUT_ERROR = 2


def _input_errors():
    from .geometry.mesh import MeshError
    from .imageio import ImageError
    from .manifest import ManifestError
    from .runner import StageError

    return (ManifestError, StageError, MeshError, ImageError, FileNotFoundError, ValueError)


# --------------------------------------------------------------------------- commands
def _ingest(args, stages=("capture", "mesh")) -> int:
    from .manifest import load_manifest
    from .runner import ObjectFolder, run_pipeline
    from .stages import capture as capture_stage

    capture = load_manifest(args.capture, allow_outside_paths=args.allow_outside_paths)
    folder = ObjectFolder(Path(args.output) / capture.name)
    folder.path.mkdir(parents=True, exist_ok=True)
    configs = _stage_configs(args, capture_manifest=capture.path)
    results = run_pipeline(folder, configs, force=args.force, stages=list(stages),
                           metrics=(capture.meters_per_unit, configs["capture"].up_axis))
    _print_results(results)
    print(f"object: {folder.interface}")
    return 0


def _run(args) -> int:
    from .runner import available_stages

    return _ingest(args, stages=available_stages())


def _stage_configs(args, capture_manifest=None) -> dict:
    from .runner import available_stages, stage_module

    configs = {}
    for name in available_stages():
        module = stage_module(name)
        overrides = {}
        if name == "capture":
            overrides = {"manifest": capture_manifest, "allow_outside_paths": args.allow_outside_paths}
            if getattr(args, "up_axis", None):
                overrides["up_axis"] = args.up_axis
        configs[name] = config_from_args(module.Config, args, prefix=f"{name}-", **overrides)
    return configs


def _one_stage(args) -> int:
    from .runner import ObjectFolder, run_stage, stage_module

    module = stage_module(args.command)
    folder = ObjectFolder(Path(args.object).resolve())
    if not folder.interface.is_file():
        raise FileNotFoundError(f"{folder.path}: not an object folder (no {folder.interface.name}); run `svbrdf ingest` first")
    config = config_from_args(module.Config, args)
    _print_results([run_stage(folder, args.command, config, force=args.force)])
    return 0


def _print_results(results: list[dict]) -> None:
    for result in results:
        figures = ", ".join(f"{k}={_short(v)}" for k, v in result["figures"].items() if not isinstance(v, (dict, list)))
        print(f"{result['stage']:>11}: {result['status']:<14} {result['seconds']:7.1f} s  {figures}")


def _short(value) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def _inspect(args) -> int:
    from . import usdio
    from .runner import STAGE_ORDER, ObjectFolder

    folder = ObjectFolder(Path(args.object).resolve())
    stage = folder.open_stage()
    shots = usdio.read_shots(stage)
    mesh = usdio.read_mesh(stage)
    kinds = sorted({shot.light.kind for shot in shots})
    sizes = sorted({(s.camera.width, s.camera.height) for s in shots})
    print(f"object     {folder.name}  ({folder.interface})")
    print(f"shots      {len(shots)}  ({', '.join(f'{w}x{h}' for w, h in sizes)}), "
          f"{sum(bool(s.brackets) for s in shots)} bracketed")
    print(f"lights     {', '.join(kinds)}")
    print(f"mesh       {len(mesh.vertices)} vertices, {len(mesh.faces)} triangles, "
          f"extent {mesh.extent[0].round(4).tolist()} .. {mesh.extent[1].round(4).tolist()}")
    print("stages")
    for name in STAGE_ORDER:
        record = folder.layer_record(name)
        if record is None:
            print(f"  {name:<11} -")
            continue
        figures = record.get("figures", {})
        text = ", ".join(f"{k}={_short(v)}" for k, v in sorted(figures.items()))
        print(f"  {name:<11} done  {text}")
    if args.json:
        print(json.dumps({name: folder.layer_record(name) for name in STAGE_ORDER}, indent=1, default=str))
    return 0


# --------------------------------------------------------------------------- parser
def _common(parser: argparse.ArgumentParser, top: bool = False) -> None:
    # Subcommands accept the flags too; SUPPRESS keeps them from resetting the top-level value.
    default = False if top else argparse.SUPPRESS
    parser.add_argument("--quiet", "-q", action="store_true", default=default, help="only errors and the final summary")
    parser.add_argument("--verbose", "-v", action="store_true", default=default, help="debug logging and tracebacks")


def build_parser() -> argparse.ArgumentParser:
    from .runner import available_stages, stage_module

    parser = argparse.ArgumentParser(prog="svbrdf", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    _common(parser, top=True)
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    for name, handler, help_text in (("ingest", _ingest, "validate a capture manifest and write the object's stage"),
                                     ("run", _run, "ingest, then run every stage in order")):
        sub = commands.add_parser(name, help=help_text, description=help_text)
        sub.add_argument("capture", type=Path, help="capture manifest (svbrdf-capture/1 JSON)")
        sub.add_argument("-o", "--output", type=Path, required=True, help="output folder; the object goes to OUTPUT/<name>/")
        sub.add_argument("--force", action="store_true", help="redo stages even when up to date")
        sub.add_argument("--allow-outside-paths", action="store_true",
                         help="accept image/mesh paths that leave the manifest's folder")
        sub.add_argument("--up-axis", choices=("Y", "Z"), default=None, help="stage upAxis metadata (default Z)")
        _common(sub)
        for stage_name in (["mesh"] if name == "ingest" else available_stages()):
            if stage_name != "capture":
                add_config_options(sub, stage_module(stage_name).Config, prefix=f"{stage_name}-")
        sub.set_defaults(handler=handler)

    for name in available_stages():
        if name == "capture":
            continue
        module = stage_module(name)
        summary = (module.__doc__ or name).strip().splitlines()[0]
        sub = commands.add_parser(name, help=summary, description=module.__doc__,
                                  formatter_class=argparse.RawDescriptionHelpFormatter)
        sub.add_argument("object", type=Path, help="object folder OUT/<name>")
        sub.add_argument("--force", action="store_true", help="redo the stage even when up to date")
        _common(sub)
        add_config_options(sub, module.Config)
        sub.set_defaults(handler=_one_stage)

    sub = commands.add_parser("inspect", help="summarise an object folder")
    sub.add_argument("object", type=Path)
    sub.add_argument("--json", action="store_true", help="also print every stage's record as JSON")
    _common(sub)
    sub.set_defaults(handler=_inspect)
    _add_optional_commands(commands)
    return parser


def _add_optional_commands(commands) -> None:
    """render / evaluate / report / synth / demo (pipeline/commands.py)."""
    from .commands import add_commands

    add_commands(commands, _common)


def _configure_logging(args) -> None:
    level = logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO
    logging.basicConfig(level=level, format="%(levelname)s %(message)s" if args.verbose else "%(message)s",
                        stream=sys.stderr)
    progress.QUIET = bool(args.quiet)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _configure_logging(args)
    try:
        return args.handler(args) or 0
    except _input_errors() as error:
        if args.verbose:
            log.exception("input error")
        print(f"error: {error}", file=sys.stderr)
        return EXIT_INPUT_ERROR
    except KeyboardInterrupt:
        print("interrupted: the last completed stage is intact", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
