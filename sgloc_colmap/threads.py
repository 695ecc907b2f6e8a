"""Thread counts for a block of work: torch's intra-op pool and, optionally, the numba renderer's."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch


@contextlib.contextmanager
def limit_threads(torch_threads: int | None, numba_threads: int | None = None) -> Iterator[None]:
    """Run the block with ``torch_threads`` torch threads and ``numba_threads`` numba threads (None: unchanged),
    restoring both afterwards, also when the block raises."""
    import numba

    before = torch.get_num_threads(), numba.get_num_threads()
    if torch_threads is not None:
        torch.set_num_threads(torch_threads)
    if numba_threads is not None:
        numba.set_num_threads(min(numba_threads, numba.config.NUMBA_NUM_THREADS))
    try:
        yield
    finally:
        torch.set_num_threads(before[0])
        numba.set_num_threads(before[1])
