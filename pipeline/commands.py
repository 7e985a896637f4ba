"""The ``svbrdf`` commands beyond the stages: render, evaluate, export, view, synth, report and demo.

Thin: each parses its options and calls one library function. Also the one-line print of a
stage's result that every command running stages uses (:func:`print_result`). Imports nothing
of :mod:`pipeline.cli` (which imports this module).
"""
from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import numpy as np

from . import progress
from .configs import add_config_options, config_from_args
from .presets import PRESETS
from .synth import SynthConfig

log = logging.getLogger("svbrdf")


def print_result(result: dict) -> None:
    """One line per stage run: name, status, seconds and its scalar figures."""
    figures = ", ".join(f"{k}={short(v)}" for k, v in result["figures"].items() if not isinstance(v, (dict, list)))
    print(f"{result['stage']:>11}: {result['status']:<14} {result['seconds']:7.1f} s  {figures}", flush=True)


def short(value) -> str:
    """A figure for a one-line summary (floats to 4 significant digits)."""
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def _asset_file(path: Path) -> Path:
    """An object folder ``OUT/<name>`` or its ``<name>.usda``/``.usdz`` -> the USD file."""
    path = Path(path)
    if path.is_dir():
        candidate = path / f"{path.name}.usda"
        if not candidate.is_file():
            raise FileNotFoundError(f"{path}: no {candidate.name}; pass the asset's USD file")
        return candidate
    if not path.is_file():
        raise FileNotFoundError(f"{path}: asset not found")
    return path


# --------------------------------------------------------------------------- render
def _light_option(text: str, intensity: str | None):
    """``point:x,y,z`` or ``directional:x,y,z`` (+ ``--intensity r,g,b``) -> Light."""
    from .manifest import Light

    kind, _, values = text.partition(":")
    numbers = np.array([float(x) for x in values.split(",")])
    if kind not in ("point", "directional") or numbers.shape != (3,):
        raise ValueError(f"--light: expected point:x,y,z or directional:x,y,z, got {text!r}")
    power = np.array([float(x) for x in intensity.split(",")]) if intensity else np.ones(3)
    if power.shape == (1,):
        power = np.repeat(power, 3)
    if kind == "point":
        return Light("point", power, position=numbers)
    return Light("directional", power, direction=numbers / np.linalg.norm(numbers))


def _camera_file(path: Path):
    """A JSON file holding one manifest-v1 ``camera`` object -> Camera (validated like a manifest)."""
    from .manifest import ManifestError, Checker, parse_camera

    check = Checker(Path(path))
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: cannot read camera JSON: {error}") from None
    camera = parse_camera(check, data.get("camera", data) if isinstance(data, dict) else data, "camera.")
    if check.problems:
        raise ManifestError(check.problems)
    return camera


def _camera_and_light(args):
    """The camera from ``--camera FILE`` or ``--manifest M --shot N``; the light from ``--light``
    or, with ``--manifest``, that shot's."""
    from .manifest import load_manifest

    shot = None
    if args.manifest is not None:
        capture = load_manifest(args.manifest, check_images=False)
        if not 0 <= args.shot < len(capture.shots):
            raise ValueError(f"{capture.path}: --shot {args.shot} out of range (0..{len(capture.shots) - 1})")
        shot = capture.shots[args.shot]
    if args.camera is not None:
        camera = _camera_file(args.camera)
    elif shot is not None:
        camera = shot.camera
    else:
        raise ValueError("render: give --camera CAMERA.json or --manifest FILE --shot N")
    if args.light:
        light = _light_option(args.light, args.intensity)
    elif shot is not None:
        light = shot.light
    else:
        raise ValueError("render: give --light point:x,y,z or directional:x,y,z (or --manifest with a shot)")
    return camera, light


def _render(args) -> int:
    from .imageio import write_image
    from .render.renderer import render

    camera, light = _camera_and_light(args)
    result = render(_asset_file(args.asset), camera, light, supersampling=args.supersampling)
    write_image(args.output, result.image, "float")
    print(f"wrote {args.output} ({camera.width}x{camera.height}, {result.rays} rays, {result.seconds:.1f} s)")
    return 0


# --------------------------------------------------------------------------- evaluate / report
def _evaluate(args) -> int:
    from .evaluate import evaluate_asset

    result = evaluate_asset(_asset_file(args.asset), args.heldout, args.output, supersampling=args.supersampling,
                            progress=not progress.QUIET, renders=args.renders, model=args.model)
    for shot in result["shots"]:
        print(f"{shot['shot']}: relighting error {shot['relight_error']:.4f}, PSNR {shot['psnr']:.1f} dB")
    print(f"mean relighting error {result['mean_relight_error']:.4f}  ({Path(args.output) / 'evaluate.json'})")
    return 0


def _report(args) -> int:
    from .report import write_report

    print(f"wrote {write_report(args.object, args.evaluation)}")
    return 0


# --------------------------------------------------------------------------- synth
def _synth(args) -> int:
    from .synth import write_capture

    config = config_from_args(SynthConfig, args)
    config.validate()
    manifest = write_capture(args.folder, config)
    print(f"wrote {manifest}" + (f" and {manifest.parent / 'heldout.json'}" if config.heldout else ""))
    return 0


def _import_colmap(args) -> int:
    from .acquisition.colmap_io import read_colmap

    return _write_import(args, lambda lights, transform: read_colmap(
        args.source, args.images, args.mesh, lights, args.output, name=args.name, mesh_from_model=transform,
        light_intensity=args.light_intensity, color_space=args.color_space))


def _import_metashape(args) -> int:
    from .acquisition.metashape_io import read_metashape

    return _write_import(args, lambda lights, transform: read_metashape(
        args.source, args.images, args.mesh, lights, args.output, name=args.name, mesh_from_world=transform,
        light_intensity=args.light_intensity, color_space=args.color_space, chunk_label=args.chunk))


def _write_import(args, read) -> int:
    """Lights and transform from the options, ``read(lights, transform) -> ImportedCapture``,
    then the manifest written only once it passes ingest's checks (nothing half-written)."""
    import json
    import os

    from .acquisition.colmap_io import CaptureImportError, attach_masks, load_lights
    from .manifest import load_manifest

    lights = (load_lights(args.lights) if args.lights else {"*": {"flash": list(args.flash)}} if args.flash
              else {"*": {"position": list(args.light_position)}})
    transform = None
    if args.transform:
        try:
            transform = json.loads(args.transform.read_text())
        except (OSError, json.JSONDecodeError) as error:
            raise CaptureImportError(f"{args.transform}: cannot read the transform ({error})") from error
    imported = read(lights, transform)
    for name, reason in imported.skipped:
        log.warning("import: skipped %s: %s", name, reason)
    if args.masks:
        for name in attach_masks(imported, args.masks, args.images, args.output):
            log.warning("import: no mask for %s in %s (the shot stays unmasked)", name, args.masks)
    temporary = args.output.with_name(f".{args.output.name}.{os.getpid()}")
    temporary.parent.mkdir(parents=True, exist_ok=True)
    temporary.write_text(json.dumps(imported.manifest, indent=1))
    try:
        load_manifest(temporary, allow_outside_paths=args.allow_outside_paths)
    except BaseException:
        temporary.unlink()
        raise
    os.replace(temporary, args.output)
    print(f"wrote {args.output}: {len(imported.manifest['shots'])} shots, {len(imported.skipped)} skipped")
    return 0


def _batch(args) -> int:
    from .batch import BatchOptions, run_batch

    overrides = {}
    lobes = int(args.lobes) if args.lobes and args.lobes.isdigit() else args.lobes
    for stage, name, value in (("fit", "materials", args.materials), ("fit", "lobes", lobes),
                               ("lumitexels", "density", args.density)):
        if value is not None:
            overrides.setdefault(stage, {})[name] = value
    if args.emit_openjd:
        from .batch import find_captures
        from .openjd import write_bundles

        bundles = write_bundles(find_captures(args.captures), args.output, args.emit_openjd, args.preset, overrides,
                                svbrdf=args.openjd_svbrdf)
        print(f"wrote {len(bundles)} OpenJD job bundles under {args.emit_openjd} "
              f"(run one: openjd run {bundles[0] / 'template.json'} -p file://{bundles[0] / 'parameters.json'} "
              "--step report --run-dependencies)")
        return 0
    options = BatchOptions(scheduler=args.scheduler, workers=args.workers, threads_per_worker=args.threads_per_worker,
                           memory_limit=args.memory_limit, preset=args.preset, overrides=overrides,
                           verbose=bool(args.verbose))
    summary = run_batch(args.captures, args.output, options)
    for item in summary["objects"]:
        if item["status"] != "ok":
            print(f"failed: {item['name'] or Path(item['manifest']).parent.name}: {item['error']}", file=sys.stderr)
    print(f"batch: {len(summary['objects']) - summary['failed']} of {len(summary['objects'])} objects done in "
          f"{summary['seconds']:.0f} s; {args.output / 'index.html'}")
    return 1 if summary["failed"] else 0


def _precompile(args) -> int:
    from .precompile import precompile

    from ._numba_cache import cache_root

    seconds = precompile()
    print(f"compiled the fit's kernels in {seconds:.1f} s (cache: {cache_root()})")
    return 0


# --------------------------------------------------------------------------- demo
#: The demo's synthetic capture (``svbrdf demo``, ``make demo``): 32 views (9 samples per
#: lumitexel; the former 20 views of 192^2 gave 5.8 and relit at 0.203 with the defaults).
DEMO_CAPTURE = SynthConfig(shape="blob", shots=32, heldout=8, width=160, height=160, materials=3)
#: Fit options the demo turns on beyond the defaults: energy conservation (off by default
#: because the shared synthetic truths exceed albedo 1, see docs/stages.md; this capture's
#: library materials do not). Dead lobes are revived by default now (without: 1.19, one shot
#: with a firefly at 9.3, the lobe dead in the blue channel).
DEMO_FIT = {"conserve_energy": True}


def run_demo(out: Path, force: bool = False, synth_config=None, materials: int | None = None) -> dict:
    """The main job, end to end, on a capture made here: synth -> reconstruct -> evaluate -> report.

    Returns
    -------
    dict with ``asset``, ``report``, ``evaluation`` paths and the figures.
    """
    from .api import reconstruct
    from .evaluate import evaluate_asset
    from .report import write_report
    from .synth import write_capture

    out = Path(out).resolve()
    config = synth_config or DEMO_CAPTURE
    capture_dir = out / "capture"
    manifest = capture_dir / "capture.json"
    if force or not manifest.is_file():
        log.info("demo: writing a synthetic capture to %s", capture_dir)
        manifest = write_capture(capture_dir, config)
    asset = reconstruct(manifest, out / "assets", force=force, on_result=print_result,
                        fit={**DEMO_FIT, **({"materials": materials} if materials else {})})
    evaluation = evaluate_asset(asset, capture_dir / "heldout.json", out / "evaluation", progress=not progress.QUIET)
    report = write_report(asset.parent, out / "evaluation")
    return {"asset": asset, "report": report, "evaluation": out / "evaluation" / "evaluate.json",
            "mean_relight_error": evaluation["mean_relight_error"]}


def _demo(args) -> int:
    result = run_demo(args.output, force=args.force, materials=args.materials)
    print(f"\nasset:       {result['asset']}")
    print(f"report:      {result['report']}")
    print(f"evaluation:  {result['evaluation']}  (mean relighting error {result['mean_relight_error']:.4f})")
    return 0


# --------------------------------------------------------------------------- export
#: ``svbrdf export`` formats -> (function of pipeline.exports.packages, what it writes).
EXPORT_FORMATS = {"usd": ("export_usd", "OUT/<name>.usdc + OUT/maps/ (the published asset, all three looks, self-contained)"),
                  "mitsuba": ("export_mitsuba", "OUT/<name>.xml + one scene per shot, the exact SVBRDF (plugins/mitsuba)"),
                  "mtlx": ("export_mtlx", "OUT/<name>.mtlx (OpenPBR Surface on the preview maps) + OUT/maps/"),
                  "usdz": ("export_arkit_usdz", "OUT/<name>_arkit.usdz (ARKit: UsdPreviewSurface, 8-bit PNG)"),
                  "gltf": ("export_gltf", "OUT/<name>.glb (glTF 2.0 metallic-roughness, KHR_materials_ior/specular)")}


def _export(args) -> int:
    from .exports import packages

    function, _ = EXPORT_FORMATS[args.format]
    options = {"shots": args.shots, "spp": args.spp} if args.format == "mitsuba" else {}
    if args.shots is not None and not options:
        raise ValueError(f"--shots is for the mitsuba export, not {args.format}")
    path = getattr(packages, function)(_asset_file(args.asset), args.output, **options)
    print(f"wrote {path}")
    return 0


# --------------------------------------------------------------------------- view
def _view(args) -> int:
    import tempfile
    import time

    from .viewer.bundle import shots_from_manifest, write_bundle
    from .viewer.server import start_server, url_of

    asset = _asset_file(args.asset)
    shots = [shot for manifest in args.shots or () for shot in shots_from_manifest(manifest)]
    if args.static is not None:
        page = write_bundle(asset, args.static, shots)
        print(f"wrote {page} (serve the folder with any web server; the page reads its files over HTTP)")
        return 0
    with tempfile.TemporaryDirectory(prefix="svbrdf-view-") as folder:
        write_bundle(asset, folder, shots)
        try:
            server = start_server(folder, args.port, args.host)
        except OSError as error:  # the address is taken: an input error (--port), one line
            raise ValueError(str(error)) from None
        print(f"viewer of {asset} at {url_of(server)}  (Ctrl-C to stop)", flush=True)
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            print("stopped")
        finally:
            server.shutdown()
    return 0


# --------------------------------------------------------------------------- registration
def add_commands(commands, common) -> None:
    """Register render, evaluate, export, view, report, synth, precompile and demo on the ``svbrdf`` parser."""
    sub = commands.add_parser("render", help="render an asset under a camera and light (linear EXR)")
    sub.add_argument("asset", type=Path, help="the asset's USD file or object folder")
    sub.add_argument("--camera", type=Path, help="JSON file with a manifest-v1 camera object (width, height, fx, fy, cx, cy, world_to_camera)")
    sub.add_argument("--manifest", type=Path, help="a manifest v1 whose shot gives the camera (and light)")
    sub.add_argument("--shot", type=int, default=0, help="shot index in --manifest (default 0)")
    sub.add_argument("--light", help="override the light: point:x,y,z or directional:x,y,z (towards the light)")
    sub.add_argument("--intensity", help="light intensity r,g,b (or one number) with --light (default 1)")
    sub.add_argument("--supersampling", type=int, default=2, help="k x k samples per pixel (default 2)")
    sub.add_argument("-o", "--output", type=Path, default=Path("render.exr"), help="output EXR (default render.exr)")
    common(sub)
    sub.set_defaults(handler=_render)

    sub = commands.add_parser("evaluate", help="relight an asset under every shot of a manifest and compare")
    sub.add_argument("asset", type=Path, help="the asset's USD file or object folder")
    sub.add_argument("heldout", type=Path, help="manifest v1 of the photographs to reproduce")
    sub.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    sub.add_argument("--supersampling", type=int, default=2, help="k x k samples per pixel (default 2)")
    sub.add_argument("--renders", type=Path,
                     help="score another renderer's images instead (DIR/<image stem>.exr, e.g. tools/blender_check)")
    sub.add_argument("--model", choices=("svbrdf", "preview"), default="svbrdf",
                     help="render the full SVBRDF (default) or its UsdPreviewSurface fallback as GGX")
    common(sub)
    sub.set_defaults(handler=_evaluate)

    sub = commands.add_parser("export", help="export an asset for other renderers (docs/exports.md)")
    sub.add_argument("format", choices=sorted(EXPORT_FORMATS),
                     help="; ".join(f"{k}: {v[1]}" for k, v in sorted(EXPORT_FORMATS.items())))
    sub.add_argument("asset", type=Path, help="the asset's USD file or object folder")
    sub.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    sub.add_argument("--shots", type=Path,
                     help="mitsuba: a manifest v1 whose cameras and lights to write (default: the capture's)")
    sub.add_argument("--spp", type=int, default=64, help="mitsuba: samples per pixel of the shot scenes (default 64)")
    common(sub)
    sub.set_defaults(handler=_export)

    sub = commands.add_parser("view", help="relight the asset's own SVBRDF in a web browser (WebGL2)",
                              description="Serve (or write, with --static) a page that evaluates the asset's "
                                          "Lafortune SVBRDF per pixel under a light you move (docs/viewer.md).")
    sub.add_argument("asset", type=Path, help="the asset's USD file or object folder")
    sub.add_argument("--port", type=int, default=8000, help="port on --host to serve on (default 8000; 0: any free port)")
    sub.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1: this machine only)")
    sub.add_argument("--static", type=Path, metavar="OUT_DIR",
                     help="write the page and its files to OUT_DIR and exit (to publish on any web server)")
    sub.add_argument("--shots", type=Path, action="append", metavar="MANIFEST",
                     help="a manifest v1 (e.g. heldout.json) whose cameras and lights the page can jump to; repeatable")
    common(sub)
    sub.set_defaults(handler=_view)

    sub = commands.add_parser("report", help="write OUT/<name>/report.html (figures, maps, relighting)")
    sub.add_argument("object", type=Path, help="object folder OUT/<name>")
    sub.add_argument("--evaluation", type=Path, help="an evaluate output folder to include")
    common(sub)
    sub.set_defaults(handler=_report)

    sub = commands.add_parser("synth", help="write a synthetic capture (manifest v1) with known truth")
    sub.add_argument("folder", type=Path, help="output capture folder")
    common(sub)
    add_config_options(sub, SynthConfig)
    sub.set_defaults(handler=_synth)

    sub = commands.add_parser("import", help="write a capture manifest from another tool's cameras (COLMAP, Metashape)")
    tools = sub.add_subparsers(dest="tool", required=True, metavar="TOOL")
    colmap = tools.add_parser("colmap", help="a COLMAP sparse model (cameras/images .bin or .txt)",
                              description="Cameras of a COLMAP sparse model as a capture manifest v1 "
                                          "(pipeline/acquisition/colmap_io.py). Images without a pose, a file "
                                          "or a light are listed and skipped.")
    colmap.add_argument("source", type=Path, help="the sparse model folder (e.g. sparse/0)")
    colmap.add_argument("--transform", type=Path,
                        help="JSON mesh_from_model similarity: a 4x4 matrix or {scale, rotation, translation}")
    metashape = tools.add_parser("metashape", help="an Agisoft Metashape camera XML export",
                                 description="Cameras of a Metashape camera XML (File > Export Cameras) as a "
                                             "capture manifest v1 (pipeline/acquisition/metashape_io.py). The "
                                             "chunk transform is applied: the mesh is in Metashape's world frame "
                                             "unless --transform says otherwise. Disabled and unaligned cameras "
                                             "are listed and skipped.")
    metashape.add_argument("source", type=Path, help="the cameras XML")
    metashape.add_argument("--transform", type=Path,
                           help="JSON mesh_from_world similarity: a 4x4 matrix or {scale, rotation, translation}")
    metashape.add_argument("--chunk", help="the chunk's label when the file holds several (default: the first)")
    for tool, handler in ((colmap, _import_colmap), (metashape, _import_metashape)):
        tool.add_argument("--images", type=Path, required=True, help="folder of the photographs")
        tool.add_argument("--mesh", type=Path, required=True, help="the object's mesh (PLY or OBJ)")
        tool.add_argument("--masks", type=Path,
                          help="folder of object masks, <image name>.png (COLMAP's convention) or <image stem>.png")
        light = tool.add_mutually_exclusive_group(required=True)
        light.add_argument("--lights", type=Path,
                           help="JSON {image name: light object} or a manifest v1 whose shots give them, by image file name")
        light.add_argument("--light-position", type=float, nargs=3, metavar=("X", "Y", "Z"),
                           help="one point light for every shot, in the mesh's frame")
        light.add_argument("--flash", type=float, nargs=3, metavar=("DX", "DY", "DZ"),
                           help="a flash on the camera for every shot: its offset in the camera frame "
                                "(+x right, +y down, +z forward; world units)")
        tool.add_argument("--light-intensity", type=float, nargs=3, default=(1.0, 1.0, 1.0), metavar=("R", "G", "B"),
                          help="the manifest's light_intensity (default 1 1 1)")
        tool.add_argument("--name", help="object name (default: the mesh file's stem)")
        tool.add_argument("--color-space", default="lin_rec709", help="OCIO colour space of the images (default lin_rec709)")
        tool.add_argument("-o", "--output", type=Path, required=True, help="the manifest to write (capture.json)")
        tool.add_argument("--allow-outside-paths", action="store_true",
                          help="accept images and a mesh outside the manifest's folder (ingest then needs it too)")
        common(tool)
        tool.set_defaults(handler=handler)

    sub = commands.add_parser("batch", help="many captures as one Dask job: resumable, failures isolated",
                              description="Run every capture through the pipeline on a Dask cluster (a LocalCluster "
                                          "unless --scheduler); OUT/batch.json and OUT/index.html summarise. "
                                          "Workers of a remote scheduler must see OUT and the captures at the same paths.")
    sub.add_argument("captures", type=Path, nargs="+",
                     help="capture manifests, folders with capture.json, or folders of such folders")
    sub.add_argument("-o", "--output", type=Path, required=True, help="output folder: OUT/<name>/ per object")
    sub.add_argument("--scheduler", help="a running Dask scheduler (tcp://HOST:8786); default: a LocalCluster")
    sub.add_argument("--workers", type=int, help="LocalCluster worker processes (default: one per core)")
    sub.add_argument("--threads-per-worker", type=int, default=1, help="threads per worker (default 1)")
    sub.add_argument("--memory-limit", default="auto", help="LocalCluster memory per worker, Dask syntax (\"4GB\"; default auto: the machine's "
                          "memory shared out); a worker's stage process killed above Dask's distributed.worker.memory.terminate share of it (95%% by default) is retried once, "
                          "then its object reported. A remote scheduler's workers keep their own limits")
    sub.add_argument("--emit-openjd", type=Path, metavar="DIR",
                     help="write one Open Job Description job bundle per object under DIR (a farm runs them, "
                          "e.g. Deadline Cloud; openjd run locally) instead of running the batch")
    sub.add_argument("--openjd-svbrdf", default="svbrdf", metavar="COMMAND",
                     help="the svbrdf command the bundles call on the farm's machines (default: svbrdf)")
    sub.add_argument("--preset", choices=tuple(PRESETS), help="a preset for every object")
    sub.add_argument("--materials", type=int, help="fit materials for every object (default: automatic)")
    sub.add_argument("--lobes", help="fit lobes for every object (1, 2 or auto)")
    sub.add_argument("--density", type=float, help="lumitexel density for every object")
    common(sub)
    sub.set_defaults(handler=_batch)

    sub = commands.add_parser("precompile", help="compile the fit's numba kernels into the user cache "
                                                  "(make venv runs it; pipeline/precompile.py)")
    common(sub)
    sub.set_defaults(handler=_precompile)

    sub = commands.add_parser("demo", help="the main job on a synthetic capture: synth -> run -> evaluate -> report")
    sub.add_argument("output", type=Path, nargs="?", default=Path("out"), help="output folder (default out)")
    sub.add_argument("--force", action="store_true", help="redo everything")
    sub.add_argument("--materials", type=int, default=None, help="|M| for the fit (default: automatic)")
    common(sub)
    sub.set_defaults(handler=_demo)
