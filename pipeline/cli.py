"""The ``svbrdf`` command: parses options into stage configs and calls the runner; no maths here.

::

    svbrdf ingest CAPTURE.json -o OUT          validate the manifest, write OUT/<name>/ (capture + mesh layers)
    svbrdf run CAPTURE.json -o OUT             ingest, then every stage in order (--materials 3, --preset seed ...)
    svbrdf <stage> OUT/<name> [options]        run one stage with any of its options (lumitexels, fit, asset, ...)
    svbrdf inspect OUT/<name>                  shots, lights, mesh, stages done and their key figures
    svbrdf render ASSET --camera ... --light ...   render the asset under a camera and light
    svbrdf evaluate ASSET HELDOUT.json -o DIR  relight under held-out shots, compare with photographs
    svbrdf synth FOLDER [options]              write a synthetic capture with known truth
    svbrdf precompile                          compile the fit's kernels into the user cache (once per install)
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import textwrap
from pathlib import Path

import pipeline  # noqa: F401  (registers the USD plugins before pxr opens anything)

from . import progress
from .commands import add_commands, print_result, short
from .configs import add_config_options, add_field_option, config_from_args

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
#: The stage options of ``svbrdf run``: (stage, field, option, metavar, help). Every other field
#: is an expert knob, set per stage (``svbrdf fit OBJ --projection texture``), by a preset
#: (``--preset``) or from Python (``pipeline.reconstruct(..., fit={...})``).
RUN_OPTIONS = (
    ("fit", "materials", "--materials", "N", "number of materials; None: found from the data"),
    ("fit", "lobes", "--lobes", "K|auto", "Lafortune lobes per BRDF; auto: a second lobe where it helps"),
    ("lumitexels", "density", "--density", "X",
     "texture resolution: texels per best-view pixel (0.5: half as many texels)"),
    ("lumitexels", "workers", "--workers", "N", "processes sampling the shots (the result is the same for any)"),
)


def _ingest(args) -> int:
    from .api import ingest

    interface = ingest(args.capture, args.output, force=args.force, up_axis=args.up_axis,
                       allow_outside_paths=args.allow_outside_paths, on_result=print_result)
    print(f"object: {interface}")
    return 0


def _run(args) -> int:
    from .api import reconstruct

    configs = {}
    for stage, name, *_ in RUN_OPTIONS:
        value = getattr(args, f"{stage}_{name}", None)
        if value is not None:
            configs.setdefault(stage, {})[name] = value
    interface = reconstruct(args.capture, args.output, preset=args.preset, force=args.force, up_axis=args.up_axis,
                            allow_outside_paths=args.allow_outside_paths, on_result=print_result, **configs)
    print(f"object: {interface}")
    return 0


def _one_stage(args) -> int:
    from .runner import ObjectFolder, run_stage, stage_module

    module = stage_module(args.command)
    folder = ObjectFolder(Path(args.object).resolve())
    if not folder.interface.is_file():
        raise FileNotFoundError(f"{folder.path}: not an object folder (no {folder.interface.name}); run `svbrdf ingest` first")
    config = config_from_args(module.Config, args)
    print_result(run_stage(folder, args.command, config, force=args.force))
    return 0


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
        text = ", ".join(f"{k}={short(v)}" for k, v in sorted(figures.items()))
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
    from .presets import PRESETS
    from .runner import available_stages, stage_module

    parser = argparse.ArgumentParser(prog="svbrdf", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    _common(parser, top=True)
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    presets = "\n".join(textwrap.fill(preset.summary, 78, initial_indent=f"  {name:<11} ", subsequent_indent=" " * 14)
                        for name, preset in PRESETS.items())
    for name, handler, help_text in (("ingest", _ingest, "validate a capture manifest and write the object's stage"),
                                     ("run", _run, "ingest, then run every stage in order")):
        epilog = None
        if name == "run":
            epilog = (f"presets (--preset, docs/presets.md):\n{presets}\n\n"
                      "Every stage's other options: svbrdf <stage> --help (svbrdf fit --help, ...);\n"
                      "from Python: pipeline.reconstruct(capture, out, fit={...}).")
        sub = commands.add_parser(name, help=help_text, description=help_text, epilog=epilog,
                                  formatter_class=argparse.RawDescriptionHelpFormatter)
        sub.add_argument("capture", type=Path, help="capture manifest (svbrdf-capture/1 JSON)")
        sub.add_argument("-o", "--output", type=Path, required=True, help="output folder; the object goes to OUTPUT/<name>/")
        sub.add_argument("--force", action="store_true", help="redo stages even when up to date")
        sub.add_argument("--allow-outside-paths", action="store_true",
                         help="accept image/mesh paths that leave the manifest's folder")
        sub.add_argument("--up-axis", choices=("Y", "Z"), default=None, help="stage upAxis metadata (default Z)")
        _common(sub)
        if name == "run":
            sub.add_argument("--preset", choices=tuple(PRESETS), default=None,
                             help="settings for a kind of capture (below); the options given here win over it")
            for stage_name, field_name, option, metavar, text in RUN_OPTIONS:
                add_field_option(sub, stage_module(stage_name).Config, field_name, option=option,
                                 dest=f"{stage_name}_{field_name}", metavar=metavar, help=text)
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
    add_commands(commands, _common)  # render / evaluate / report / synth / demo (pipeline/commands.py)
    return parser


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
