"""Thread counts for a block of work (torch's intra-op pool, the numba renderer's, OpenCV's), and the cores that
are free for it.

Three pools that each start one thread per core fight over the cores when another program is busy on them: a
query then takes several times longer than on the idle machine. :class:`FreeCores` measures how many cores other
processes leave to this one, so that a localizer can size its pools to them, query by query.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Iterator

import torch


@contextlib.contextmanager
def limit_threads(torch_threads: int | None, numba_threads: int | None = None,
                  opencv_threads: int | None = None) -> Iterator[None]:
    """Run the block with ``torch_threads`` torch threads, ``numba_threads`` numba threads and ``opencv_threads``
    OpenCV threads (None: unchanged; OpenCV follows numba when not given), restoring them afterwards, also when the
    block raises."""
    import cv2
    import numba

    opencv_threads = numba_threads if opencv_threads is None else opencv_threads
    before = torch.get_num_threads(), numba.get_num_threads(), cv2.getNumThreads()
    if torch_threads is not None:
        torch.set_num_threads(torch_threads)
    if numba_threads is not None:
        numba.set_num_threads(min(numba_threads, numba.config.NUMBA_NUM_THREADS))
    if opencv_threads is not None:
        cv2.setNumThreads(opencv_threads)
    try:
        yield
    finally:
        torch.set_num_threads(before[0])
        numba.set_num_threads(before[1])
        cv2.setNumThreads(before[2])


def usable_cores() -> int:
    """Cores this process may run on: its CPU affinity (which container CPU sets restrict too)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


class FreeCores:
    """The cores other processes leave free, measured over the time since the previous call.

    The system's busy CPU time less this process's own, over the wall time between two calls, is the number of
    cores other work kept busy; what remains of :func:`usable_cores` (at least one) is free. Measuring costs no
    waiting: the first call measures the time since construction.
    """

    def __init__(self) -> None:
        import psutil

        self._psutil, self._process = psutil, psutil.Process()
        self._last = self._sample()

    def _sample(self) -> tuple[float, float, float]:
        system = self._psutil.cpu_times()
        idle = system.idle + getattr(system, "iowait", 0.0)
        own = self._process.cpu_times()
        return time.monotonic(), sum(system) - idle, own.user + own.system

    def __call__(self) -> int:
        """Free cores now (>= 1)."""
        now = self._sample()
        (t0, busy0, own0), (t1, busy1, own1) = self._last, now
        self._last = now
        if t1 - t0 < 0.05:  # too short to tell: assume nothing changed since construction
            return usable_cores()
        others = max(0.0, (busy1 - busy0) - (own1 - own0)) / (t1 - t0)
        total = self._psutil.cpu_count() or usable_cores()
        # other work on cores outside this process's affinity does not take any of its cores
        taken = max(0.0, others - (total - usable_cores()))
        return max(1, usable_cores() - math.floor(taken + 0.5))


def resolve_threads(threads: int | str | None, sample_seconds: float = 0.25) -> int | None:
    """A thread count for one long block of work: ``threads`` as given, or for "auto" the cores that other processes
    leave free over the next ``sample_seconds``."""
    if threads != "auto":
        return threads
    free = FreeCores()
    time.sleep(sample_seconds)
    return free()
