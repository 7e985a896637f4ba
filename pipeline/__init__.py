"""svbrdf-pipeline: photographs of a real object -> a USD asset with a spatially varying BRDF.

Importing the package registers the project's USD plugins (the ``LafortuneSVBRDFAPI`` schema).
This must happen before anything opens a USD stage: plugins registered after the schema
registry has been built are silently ignored, so this module does it first and nothing else.

The library's entry point is :func:`pipeline.reconstruct` (a manifest in, the asset out; what
``svbrdf run`` does), imported lazily.
"""
from __future__ import annotations

import os
from pathlib import Path

__version__ = "0.1.0"

# numba tries TBB first; the `tbb` wheel that comes with the dependencies is older than numba
# accepts, so every run printed a NumbaWarning before falling back to OpenMP. Ask for OpenMP
# first (thread-safe, like TBB); a user's own setting wins. Read when numba is first imported.
os.environ.setdefault("NUMBA_THREADING_LAYER_PRIORITY", "omp tbb workqueue")

# Compiled kernels go to a user cache folder keyed by the kernels' source contents, so a fresh
# clone of a commit reuses what another clone compiled (pipeline/_numba_cache.py). Not when
# the user chose a numba cache; also read when numba is first imported.
if not (os.environ.get("NUMBA_CACHE_DIR") or os.environ.get("NUMBA_CACHE_LOCATOR_CLASSES")):
    os.environ["NUMBA_CACHE_LOCATOR_CLASSES"] = (
        "pipeline._numba_cache.PackageCacheLocator,"  # then numba's own, in numba's order
        "UserProvidedCacheLocator,InTreeCacheLocator,UserWideCacheLocator,IPythonCacheLocator,ZipCacheLocator")


def _plugin_dirs() -> list[Path]:
    """Where ``plugins/usd`` is: inside an installed wheel, or at the top of a checkout."""
    here = Path(__file__).resolve().parent
    return [here / "_plugins" / "usd", here.parent / "plugins" / "usd"]


def _register_usd_plugins() -> Path | None:
    from pxr import Plug

    for folder in _plugin_dirs():
        if (folder / "plugInfo.json").is_file():
            Plug.Registry().RegisterPlugins([str(folder)])
            return folder
    return None


USD_PLUGIN_DIR = _register_usd_plugins()


def __getattr__(name: str):
    """``pipeline.reconstruct`` (:func:`pipeline.api.reconstruct`), imported on first use so that
    ``import pipeline`` stays light (it only registers the plugins)."""
    if name == "reconstruct":
        from .api import reconstruct

        return reconstruct
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
