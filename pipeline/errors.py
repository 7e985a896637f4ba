"""The error a stage raises when it cannot run; importable without USD (the numeric core uses it).

Each stage has its own subclass (``FitError``, ``LumitexelsError``, ...), raised by its config on
a bad value and by its ``run`` on bad data; ``svbrdf`` prints any of them as one ``error:`` line
and exits with status 2. :mod:`pipeline.runner` re-exports :class:`StageError`.
"""
from __future__ import annotations


class StageError(RuntimeError):
    """A stage that cannot run (missing upstream stage, bad data, bad option); the message says what to do."""
