"""Thread caps of a generation worker: each of ``N`` workers on ``C`` cores gets ``C // N`` threads.

A worker renders with OSMesa's llvmpipe, which starts one rasteriser thread per core unless
``LP_NUM_THREADS`` says otherwise, and numpy / SciPy / OpenCV bring their own pools (OpenMP,
OpenBLAS, OpenCV's). Left alone, one worker spreads over every core and two workers fight for
them. The pools read their size when their library loads (llvmpipe when the first GL context
is created), so the caps go into the environment of a worker process before it starts
(:func:`worker_environment`, inherited by ``spawn`` children) and OpenCV's pool is set from
inside it (:func:`apply_caps`).
"""
from __future__ import annotations

import contextlib
import os

#: Environment variables that size a library's thread pool in a worker process.
THREAD_ENV = ("LP_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
              "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS")


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity, else ``os.cpu_count()``)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def worker_share(workers: int, cores: int | None = None) -> int:
    """Threads per worker: ``cores // workers``, at least 1."""
    return max(1, (available_cores() if cores is None else int(cores)) // max(1, int(workers)))


@contextlib.contextmanager
def worker_environment(threads: int):
    """Within the block, ``os.environ`` caps every pool of :data:`THREAD_ENV` at ``threads``
    (processes started in it inherit that); restored afterwards."""
    saved = {k: os.environ.get(k) for k in THREAD_ENV}
    os.environ.update({k: str(int(threads)) for k in THREAD_ENV})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def apply_caps(threads: int) -> None:
    """Cap this process's pools at ``threads``: the environment (read by llvmpipe when the first
    GL context is made, and by BLAS / OpenMP where they are not loaded yet) and OpenCV's pool."""
    import cv2

    for k in THREAD_ENV:
        os.environ[k] = str(int(threads))
    cv2.setNumThreads(int(threads))


def thread_limits() -> dict[str, int | None]:
    """This process's thread caps: each variable of :data:`THREAD_ENV` (None where unset) and
    ``cv2`` (OpenCV's pool size)."""
    import cv2

    out: dict[str, int | None] = {k: (int(os.environ[k]) if os.environ.get(k, "").isdigit() else None)
                                  for k in THREAD_ENV}
    out["cv2"] = int(cv2.getNumThreads())
    return out
