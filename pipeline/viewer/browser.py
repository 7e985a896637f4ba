"""Drive the viewer page in a headless Chromium (Playwright): screenshots as linear images.

For the tests (the page against the project's renderer) and for pictures of a bundle. Needs the
``playwright`` package (the ``dev`` extra) and a system Chromium (Debian: ``apt-get install
chromium``); Playwright's own browser download is not used. WebGL2 runs on the CPU through
SwiftShader (``--use-angle=swiftshader``), so no GPU is needed.
"""
from __future__ import annotations

import os
import shutil
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .server import start_server, url_of

#: Chromium flags: WebGL2 on the CPU, and screenshots that keep the page's sRGB bytes.
CHROMIUM_ARGS = ("--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
                 "--force-color-profile=srgb")
#: Where a Chromium is looked for (``SVBRDF_CHROMIUM`` wins).
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "chrome")


class BrowserUnavailable(RuntimeError):
    """Playwright or a Chromium is missing (the message says which and how to install it)."""


def chromium_path() -> str:
    """The Chromium executable to drive, or :class:`BrowserUnavailable`."""
    chosen = os.environ.get("SVBRDF_CHROMIUM")
    if chosen:
        if not shutil.which(chosen):
            raise BrowserUnavailable(f"SVBRDF_CHROMIUM={chosen}: no such executable")
        return shutil.which(chosen)
    path = next(filter(None, map(shutil.which, CHROMIUM_NAMES)), None)
    if not path:
        raise BrowserUnavailable("no Chromium found (apt-get install chromium, or set SVBRDF_CHROMIUM)")
    return path


def unavailable_reason() -> str | None:
    """Why the page cannot be driven here (Playwright or Chromium missing), or None."""
    try:
        import playwright  # noqa: F401
        chromium_path()
    except ImportError:
        return "the playwright package is missing (pip install playwright)"
    except BrowserUnavailable as error:
        return str(error)
    return None


#: The page's display encoding, as an OCIO colour space (the sRGB curve on Rec.709 primaries).
DISPLAY_SPACE = "srgb_tx"


class ViewerPage:
    """One page of a served bundle (see :func:`open_viewer`)."""

    def __init__(self, page, url: str):
        self.page = page
        self.url = url

    def goto(self, query: str = "") -> "ViewerPage":
        """Load the page with URL options (``shot=N&exposure=STOPS&mode=...``) and wait for its
        first frame; a page error is raised with the page's message."""
        self.page.goto(f"{self.url}index.html" + (f"?{query}" if query else ""))
        self.page.wait_for_function("document.body.dataset.frames >= 1 || document.body.dataset.error",
                                    timeout=120_000)
        error = self.page.evaluate("document.body.dataset.error")
        if error:
            raise RuntimeError(f"viewer page: {error}")
        return self

    @property
    def frames(self) -> int:
        return int(self.page.evaluate("Number(document.body.dataset.frames || 0)"))

    def wait_for_frame_after(self, frames: int) -> None:
        """Wait until the page has drawn a frame after ``frames``."""
        self.page.wait_for_function(f"Number(document.body.dataset.frames) > {frames}", timeout=60_000)

    def state(self) -> dict:
        """The page's camera, light, exposure and mode (its ``svbrdfViewer.state``)."""
        return self.page.evaluate("JSON.parse(JSON.stringify(window.svbrdfViewer.state))")

    def canvas_png(self) -> bytes:
        """The canvas as PNG bytes, pixel for pixel."""
        return self.page.locator("#view").screenshot()

    def canvas_linear(self) -> np.ndarray:
        """The canvas decoded to the linear working space, ``(h, w, 3) float32``: the page shows
        ``srgb(clip(exposure * radiance, 0, 1))``, so this is the clipped, exposed radiance."""
        import tempfile

        from ..imageio import WORKING_SPACE, read_linear

        with tempfile.TemporaryDirectory(prefix="svbrdf-shot-") as folder:
            path = Path(folder) / "canvas.png"
            path.write_bytes(self.canvas_png())
            return read_linear(path, DISPLAY_SPACE, working_space=WORKING_SPACE)[0]


    def error_against(self, rendering, shot_index: int, exposure: float = 1.0, mode: str = "svbrdf",
                      query: str = "") -> float:
        """The page opened at bundle shot ``shot_index`` against a render of the same camera and
        light (``rendering``: :class:`pipeline.render.renderer.Rendering`): both exposed by
        ``exposure`` times :func:`display_stops`, clipped at 1, compared by the evaluate
        relighting error over the render's coverage."""
        from ..evaluate import relight_error

        exposed = rendering.image * exposure
        stops = display_stops(exposed, rendering.coverage)
        self.goto(f"shot={shot_index}&exposure={stops}&mode={mode}" + (f"&{query}" if query else ""))
        canvas = self.canvas_linear()
        if canvas.shape != exposed.shape:
            raise ValueError(f"canvas {canvas.shape[:2]} is not the render's {exposed.shape[:2]}")
        return relight_error(canvas, np.clip(exposed * 2.0 ** stops, 0.0, 1.0), rendering.coverage)


def display_stops(image: np.ndarray, coverage: np.ndarray, target: float = 0.8) -> float:
    """Exposure stops that put the 99th percentile of the covered pixels of ``image (h, w, 3)``
    at ``target`` of the display's range (little clipping)."""
    return float(np.log2(target / np.percentile(image[coverage].max(axis=1), 99)))


@contextmanager
def open_viewer(bundle: str | Path, viewport: tuple[int, int] = (1400, 1000)):
    """Serve a bundle on a free local port and open it in headless Chromium.

    Yields
    ------
    ViewerPage

    Raises
    ------
    BrowserUnavailable when Playwright or Chromium is missing.
    """
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        raise BrowserUnavailable("the playwright package is missing (pip install playwright)") from None
    executable = chromium_path()
    server = start_server(bundle, 0)
    try:
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch(executable_path=executable, args=list(CHROMIUM_ARGS))
            try:
                page = browser.new_page(viewport={"width": viewport[0], "height": viewport[1]})
                yield ViewerPage(page, url_of(server))
            finally:
                browser.close()
    finally:
        server.shutdown()
