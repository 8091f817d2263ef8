"""numba's threads for the perception kernels: which layer, and one at a time.

The kernels marked ``parallel=True`` share a plan's work among numba's
threads (``Planner(threads=...)`` sets how many). The threading layer is
``workqueue`` unless the environment names another (NUMBA_THREADING_LAYER):
it is fork-safe (the daemon starts processes; GNU OpenMP is not fork-safe)
and its idle threads sleep, where GNU OpenMP's spin after every parallel
region and, measured on the 2-core cell computer under load, took the other
core from the planning thread (a decision of 89-93 ms instead of 34-41).
workqueue must not be entered from two threads at once, so every parallel
kernel runs inside ``section()``, one process-wide lock: two planners in two
threads take turns in their parallel parts and stay correct.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import numba

__all__ = ["section"]

if not os.environ.get("NUMBA_THREADING_LAYER"):
    numba.config.THREADING_LAYER = "workqueue"

_LOCK = threading.Lock()


@contextmanager
def section() -> Iterator[None]:
    """Hold the process-wide lock around a call of a parallel kernel."""
    with _LOCK:
        yield
