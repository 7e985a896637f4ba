"""Regenerate ``plugins/usd`` (``plugInfo.json``, ``generatedSchema.usda``) from ``schema.usda``.

Usage::

    .venv/bin/python usd_schemas/generate.py            # rewrite plugins/usd
    .venv/bin/python usd_schemas/generate.py --out DIR  # write elsewhere (the test compares)
    .venv/bin/python usd_schemas/generate.py --check    # exit 1 when plugins/usd is stale

The schema is codeless (``skipCodeGeneration``), so ``usdGenSchema`` (shipped inside usd-core,
needs jinja2) only writes the two registry files. It always runs into a fresh temporary folder:
``usdGenSchema`` merges into an existing ``plugInfo.json``, which would make the output depend
on what was there before. The template's ``@PLUG_INFO_*@`` placeholders are then replaced so
the folder is a self-contained resource plugin: no library, resources in the folder itself.
"""
from __future__ import annotations

import argparse
import filecmp
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
SCHEMA = HERE / "schema.usda"
PLUGIN_DIR = HERE.parent / "plugins" / "usd"
OUTPUTS = ("plugInfo.json", "generatedSchema.usda")
PLACEHOLDERS = {
    "@PLUG_INFO_LIBRARY_PATH@": "",  # codeless: no shared library
    "@PLUG_INFO_RESOURCE_PATH@": ".",  # generatedSchema.usda sits next to plugInfo.json
    "@PLUG_INFO_ROOT@": ".",
}


def generate(out_dir: str | Path, schema: str | Path = SCHEMA) -> list[Path]:
    """Run ``usdGenSchema`` on ``schema`` and write the plugin files into ``out_dir``.

    Returns
    -------
    The written files (``plugInfo.json``, ``generatedSchema.usda``).

    Raises
    ------
    RuntimeError with usdGenSchema's output when it fails.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # The plugin being regenerated must not already be registered in the generator process.
    env = {k: v for k, v in os.environ.items() if k != "PXR_PLUGINPATH_NAME"}
    with tempfile.TemporaryDirectory() as scratch:
        result = subprocess.run([sys.executable, "-m", "pxr.Usd.usdGenSchema", str(schema), scratch],
                                capture_output=True, text=True, env=env)
        if result.returncode != 0 or not all((Path(scratch) / name).is_file() for name in OUTPUTS):
            raise RuntimeError(f"usdGenSchema failed ({result.returncode}):\n{result.stdout}\n{result.stderr}")
        plug_info = (Path(scratch) / "plugInfo.json").read_text()
        for placeholder, value in PLACEHOLDERS.items():
            plug_info = plug_info.replace(placeholder, value)
        if not plug_info.endswith("\n"):
            plug_info += "\n"
        written = [out_dir / "plugInfo.json", out_dir / "generatedSchema.usda"]
        written[0].write_text(plug_info)
        shutil.copyfile(Path(scratch) / "generatedSchema.usda", written[1])
    return written


def is_current(plugin_dir: str | Path = PLUGIN_DIR, schema: str | Path = SCHEMA) -> bool:
    """Whether ``plugin_dir`` holds exactly what :func:`generate` writes for ``schema``."""
    with tempfile.TemporaryDirectory() as fresh:
        generate(fresh, schema)
        return all((Path(plugin_dir) / name).is_file()
                   and filecmp.cmp(Path(fresh) / name, Path(plugin_dir) / name, shallow=False)
                   for name in OUTPUTS)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=PLUGIN_DIR, help="output folder (default plugins/usd)")
    parser.add_argument("--check", action="store_true", help="only compare; exit 1 when stale")
    args = parser.parse_args(argv)
    if args.check:
        current = is_current(args.out)
        print(f"{args.out}: {'up to date' if current else 'STALE: run usd_schemas/generate.py'}")
        return 0 if current else 1
    for path in generate(args.out):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
