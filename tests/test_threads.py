"""Thread pools sized for a block of work, and the free cores they are sized to."""

from __future__ import annotations

import subprocess
import sys
import time
from types import SimpleNamespace

import cv2
import numba
import pytest
import torch

from sgloc_colmap.errors import InputError
from sgloc_colmap.localization import make_conf
from sgloc_colmap.retrieval import make_retrieval_conf
from sgloc_colmap.threads import FreeCores, limit_threads, resolve_threads, usable_cores


def test_limit_threads_sets_and_restores_every_pool():
    before = torch.get_num_threads(), numba.get_num_threads(), cv2.getNumThreads()
    with limit_threads(1, 1):
        assert (torch.get_num_threads(), numba.get_num_threads(), cv2.getNumThreads()) == (1, 1, 1)
        with limit_threads(None, None, 2):
            assert cv2.getNumThreads() == 2 and torch.get_num_threads() == 1
    assert (torch.get_num_threads(), numba.get_num_threads(), cv2.getNumThreads()) == before
    with pytest.raises(RuntimeError), limit_threads(1, 1):
        raise RuntimeError
    assert (torch.get_num_threads(), numba.get_num_threads(), cv2.getNumThreads()) == before


class FakeClock:
    """System-wide busy CPU seconds, this process's CPU seconds and wall time, advanced by the test."""

    def __init__(self, cores: int):
        self.cores, self.wall, self.busy, self.own = cores, 100.0, 0.0, 0.0

    def advance(self, seconds: float, other_cores: float, own_cores: float) -> None:
        self.wall += seconds
        self.busy += seconds * (other_cores + own_cores)
        self.own += seconds * own_cores


def fake_meter(monkeypatch, clock: FakeClock, affinity: int) -> FreeCores:
    monkeypatch.setattr("sgloc_colmap.threads.usable_cores", lambda: affinity)
    monkeypatch.setattr("sgloc_colmap.threads.time.monotonic", lambda: clock.wall)
    meter = FreeCores()
    meter._psutil = SimpleNamespace(cpu_times=lambda: _Times(clock), cpu_count=lambda: clock.cores)
    meter._process = SimpleNamespace(cpu_times=lambda: SimpleNamespace(user=clock.own, system=0.0))
    meter._last = meter._sample()
    return meter


class _Times(tuple):
    """psutil's cpu_times(): a tuple whose sum is all CPU time, with named idle / iowait fields."""

    def __new__(cls, clock: FakeClock):
        idle = clock.wall * clock.cores - clock.busy
        self = super().__new__(cls, (clock.busy, idle, 0.0))
        self.idle, self.iowait = idle, 0.0
        return self


@pytest.mark.parametrize("cores, affinity, other, own, expected", [
    (2, 2, 0.0, 2.0, 2),  # idle machine: this process's own work does not count against it
    (2, 2, 1.0, 1.0, 1),  # one other busy process: one core left
    (2, 2, 2.0, 0.0, 1),  # both taken: still one thread
    (8, 2, 3.0, 0.0, 2),  # others busy outside this process's two cores
    (8, 4, 5.0, 1.0, 3),  # ... and one of them on its cores
    (4, 4, 0.4, 0.0, 4),  # a mostly idle other process rounds to none
])
def test_free_cores_subtract_what_other_processes_use(monkeypatch, cores, affinity, other, own, expected):
    clock = FakeClock(cores)
    meter = fake_meter(monkeypatch, clock, affinity)
    clock.advance(2.0, other, own)
    assert meter() == expected
    clock.advance(0.01, cores, 0.0)  # too short an interval to tell: all usable cores
    assert meter() == affinity


def test_free_cores_on_this_machine_with_a_busy_neighbour():
    """A real measurement: with a CPU-bound child on a core, at most the other cores are free."""
    meter = FreeCores()
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(1.0)
        free = meter()
    finally:
        busy.kill()
        busy.wait()
    assert 1 <= free <= max(1, usable_cores() - 1)


def test_localizer_conf_takes_auto_threads():
    assert make_conf({"num_threads": "auto"}).num_threads == "auto"
    assert make_conf({"num_threads": 2}).num_threads == 2
    with pytest.raises(InputError, match="num_threads must be an int >= 1, 'auto' or None"):
        make_conf({"num_threads": "all"})


def test_retrieval_training_takes_auto_threads_and_resolves_them_to_the_free_cores():
    assert make_retrieval_conf().num_threads == "auto" and make_retrieval_conf({"num_threads": 1}).num_threads == 1
    with pytest.raises(InputError, match="num_threads must be an int >= 1, 'auto' or None, got 0"):
        make_retrieval_conf({"num_threads": 0})
    assert resolve_threads(3) == 3 and resolve_threads(None) is None
    assert 1 <= resolve_threads("auto", sample_seconds=0.05) <= usable_cores()


def test_localizer_sizes_its_pools_to_the_free_cores(room_map):
    from sgloc_colmap.io import rigid_from_matrix
    from sgloc_colmap.localization import Localizer
    from sgloc_colmap.mapping import SplatMap

    from .scenes.room import camera, query

    image, gt = query(SplatMap.load(room_map), 2.5)
    before = torch.get_num_threads()
    out = Localizer(room_map, {"num_threads": "auto"}).localize(image, camera(), coarse=[rigid_from_matrix(gt)])
    assert out.success and 1 <= out.threads <= usable_cores() and out.log()["threads"] == out.threads
    assert torch.get_num_threads() == before
    one = Localizer(room_map, {"num_threads": 1}).localize(image, camera(), coarse=[rigid_from_matrix(gt)])
    assert one.threads == 1
