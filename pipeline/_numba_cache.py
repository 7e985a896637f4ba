"""Where numba keeps the package's compiled kernels: a user cache folder, keyed by content.

numba's default for ``@njit(cache=True)`` is the ``__pycache__`` next to each source file, in
a subfolder named after the hash of its absolute path. A fresh clone (or a second checkout, or
a new venv with an editable install elsewhere) therefore starts with nothing and compiles
every kernel again: on the demo that was most of the fit stage (issue 19). This locator puts
the cache under the user's cache folder (``$XDG_CACHE_HOME/svbrdf-pipeline/numba``, i.e.
``~/.cache/...`` on Linux), keyed by what decides whether a compiled kernel is still valid:

- the numba version (folder name) and, inside numba's own index, the Python version, the CPU
  and the function's bytecode;
- the *contents* of every module of the package that defines kernels (the source stamp), not
  a path or an mtime. One stamp for all of them: a kernel inlines the kernels it calls from
  other modules, which numba's per-file stamp does not see (an edited ``lafortune.py`` left
  ``fitting.py``'s cached kernels stale).

So a clone of the same commit reuses the kernels another clone compiled, and any edit of a
kernel module recompiles them all. ``pipeline/__init__.py`` installs it (``LOCATORS``) through
``NUMBA_CACHE_LOCATOR_CLASSES``, before numba is imported, unless the user has set that or
``NUMBA_CACHE_DIR``; functions outside the package fall through to numba's own locators.
numba before 0.68 ignores the variable (and stamps by mtime): the kernels then stay in
``__pycache__`` as before.
"""
from __future__ import annotations

import functools
import hashlib
from pathlib import Path

import numba
from numba.core.caching import _CacheLocator, _SourceFileBackedLocatorMixin
from numba.misc.appdirs import AppDirs

PACKAGE_DIR = Path(__file__).resolve().parent


def cache_root() -> Path:
    """The folder of this numba version's cache of the package's kernels."""
    base = Path(AppDirs(appname="svbrdf-pipeline", appauthor=False).user_cache_dir)
    return base / "numba" / numba.__version__


@functools.lru_cache(maxsize=None)
def kernel_sources_digest(package_dir: Path = PACKAGE_DIR) -> str:
    """sha256 over the path (relative to the package) and contents of every module of the
    package that defines kernels (mentions ``njit``): neither where the package is nor its
    files' times enter. Computed once per process."""
    digest = hashlib.sha256()
    for path in sorted(Path(package_dir).rglob("*.py")):
        data = path.read_bytes()
        if b"njit" in data and path.name != Path(__file__).name:
            digest.update(path.relative_to(package_dir).as_posix().encode() + b"\0")
            digest.update(hashlib.sha256(data).digest())
    return digest.hexdigest()


class PackageCacheLocator(_SourceFileBackedLocatorMixin, _CacheLocator):
    """numba cache locator for the package's kernels (see the module docstring)."""

    def __init__(self, py_func, py_file):
        self._py_file = py_file
        self._lineno = py_func.__code__.co_firstlineno
        relative = Path(py_file).resolve().parent.relative_to(PACKAGE_DIR)
        self._cache_path = str(cache_root().joinpath("pipeline", *relative.parts))

    def get_cache_path(self):
        return self._cache_path

    def get_source_stamp(self):
        return kernel_sources_digest()

    @classmethod
    def from_function(cls, py_func, py_file):
        """A locator for a function of this package whose cache folder is writable, else None
        (numba then tries its own locators)."""
        try:
            Path(py_file).resolve().relative_to(PACKAGE_DIR)
        except (ValueError, OSError):
            return None
        return super().from_function(py_func, py_file)

