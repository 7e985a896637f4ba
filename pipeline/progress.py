"""Progress reporting: a tqdm bar on a terminal, plain log lines elsewhere (CI logs, files)."""
from __future__ import annotations

import logging
import sys

log = logging.getLogger("svbrdf")

#: Set by the CLI: ``--quiet`` hides progress entirely.
QUIET = False


class _LineProgress:
    """tqdm's interface (``update``, ``close``, context manager) printing a line every 10 %."""

    def __init__(self, total: int, desc: str):
        self.total, self.desc, self.done, self._next = max(int(total), 1), desc, 0, 0.1

    def update(self, n: int = 1) -> None:
        self.done += n
        if self.done / self.total >= self._next - 1e-9 and self._next <= 1.0 + 1e-9:
            # one line per update, however many 10 % steps it crossed
            log.info("%s: %d%% (%d/%d)", self.desc, min(100, int(100 * self.done / self.total)), self.done, self.total)
            while self.done / self.total >= self._next - 1e-9:
                self._next += 0.1

    def set_postfix_str(self, text: str) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class _Silent(_LineProgress):
    def update(self, n: int = 1) -> None:
        self.done += n


def progress(total: int, desc: str, enabled: bool = True):
    """A progress reporter for ``total`` units of work: ``with progress(n, "shots") as bar: bar.update()``."""
    if QUIET or not enabled:
        return _Silent(total, desc)
    if sys.stderr.isatty():
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, unit="", leave=False, dynamic_ncols=True)
    return _LineProgress(total, desc)
