"""numba options shared by the package's kernels (``@njit`` everywhere goes through these).

``prange_only()`` is the ``parallel`` option of every parallel kernel: only its ``prange`` loop
runs in parallel. With ``parallel=True`` numba also turns every ``np.zeros``, ``.sum()``,
slice assignment and array expression of the kernel into a parallel loop of its own, each
outlined and compiled as a separate gufunc. The kernels' allocations and block sums are tiny,
so that bought nothing at run time and cost most of the cold start: ``_combo_kernel`` alone
took 18 s to compile (issue 19). Heavy loop bodies live in serial ``@njit`` helpers that the
``prange`` loop calls, so the outlined parallel body stays small.
"""
from __future__ import annotations

from numba.core.cpu import ParallelOptions


def prange_only() -> ParallelOptions:
    """numba's ``parallel=`` option that parallelises ``prange`` loops and nothing else.

    An options object, not the dict numba also takes: numba pops the keys of a dict as it
    reads them, so the dispatcher's copy was left empty after its first compilation, and
    ``{}`` means "everything on" (every later specialisation compiled as with
    ``parallel=True``, and the kernel no longer looked parallel to its options)."""
    return ParallelOptions(dict(prange=True, comprehension=False, reduction=False, inplace_binop=False,
                                setitem=False, numpy=False, stencil=False, fusion=False))
