"""Limit OpenBLAS threads of numpy/scipy for the duration of a block (process-local, restored after).

The SfM problems here are many small dense operations (120 x 120 solves, 3 x 3 blocks); with several
processes on two cores, OpenBLAS thread hand-offs cost far more than the arithmetic (measured: 35 s vs 4 s
mapping on synthetic-forward). This does what threadpoolctl does, for the OpenBLAS builds bundled with
numpy and scipy, without a new dependency; where the symbols are absent it does nothing.
"""

from __future__ import annotations

import ctypes
from contextlib import contextmanager

_SETTERS = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads", "openblas_set_num_threads64_",
            "openblas_set_num_threads")
_GETTERS = ("scipy_openblas_get_num_threads64_", "scipy_openblas_get_num_threads", "openblas_get_num_threads64_",
            "openblas_get_num_threads")


def _openblas_libs() -> list:
    libs = []
    try:
        with open("/proc/self/maps") as fh:
            paths = sorted({ln.split()[-1] for ln in fh if "openblas" in ln.lower() and ln.strip().endswith(".so")})
    except OSError:
        return libs
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        get = next((getattr(lib, g) for g in _GETTERS if hasattr(lib, g)), None)
        put = next((getattr(lib, s) for s in _SETTERS if hasattr(lib, s)), None)
        if get is not None and put is not None:
            libs.append((get, put))
    return libs


@contextmanager
def blas_threads(n: int):
    """Run the block with at most n OpenBLAS threads (n <= 0: unchanged)."""
    if n <= 0:
        yield
        return
    import numpy  # noqa: F401  (load the libraries before looking for them)
    import scipy.linalg  # noqa: F401

    libs = _openblas_libs()
    old = [get() for get, _ in libs]
    try:
        for _, put in libs:
            put(int(n))
        yield
    finally:
        for (_, put), k in zip(libs, old):
            put(int(k))
