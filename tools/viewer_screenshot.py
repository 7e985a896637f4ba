#!/usr/bin/env python3
"""A picture of the browser viewer (the README's): the page of an asset in headless Chromium.

    python tools/viewer_screenshot.py ASSET OUT.png [--shots heldout.json] [--query "shot=24&mode=split"]

Writes the bundle to a temporary folder, opens it as ``svbrdf view`` would serve it, and saves a
screenshot of the whole page (canvas and controls). Needs playwright and a Chromium
(pipeline/viewer/browser.py).
"""
import argparse
import tempfile
from pathlib import Path

import pipeline  # noqa: F401  (registers the USD schema)
from pipeline.viewer.browser import open_viewer
from pipeline.viewer.bundle import shots_from_manifest, write_bundle


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("asset", type=Path)
    parser.add_argument("output", type=Path)
    parser.add_argument("--shots", type=Path, help="a manifest whose shots the page can jump to")
    parser.add_argument("--query", default="", help="page URL options (shot=N&exposure=STOPS&mode=...)")
    parser.add_argument("--size", type=int, nargs=2, default=(860, 560), metavar=("W", "H"), help="browser viewport")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="svbrdf-view-") as folder:
        write_bundle(args.asset, folder, shots_from_manifest(args.shots) if args.shots else [])
        with open_viewer(folder, viewport=tuple(args.size)) as page:
            page.goto(args.query)
            page.page.screenshot(path=str(args.output))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
