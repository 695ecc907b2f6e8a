"""Batch localization on Ray workers: the same results and logs as one process, workers that die, resume, and the
errors and flags of ``--workers``."""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap
import pytest

import sgloc_colmap.localize_sfm as localize_sfm
from sgloc_colmap import distributed
from sgloc_colmap.errors import InputError
from sgloc_colmap.io import parse_poses, read_logs
from sgloc_colmap.mapping import SplatMap
from sgloc_colmap.threads import limit_threads

from .scenes.room import INTRINSICS, write_queries

ray = pytest.importorskip("ray")

QUERIES = {"seq-a/q0.png": 1.5, "seq-a/q1.png": 2.5, "seq-a/q2.png": 3.5}


class DyingWorker(distributed.LocalizeWorker):
    """A worker whose process exits on a query for which it can take a ticket (``die-<query>-<k>`` files next to
    the image folder; removing a file is atomic, so each ticket kills one worker)."""

    def localize(self, name: str, camera: pycolmap.Camera) -> tuple[Any, dict]:
        for ticket in sorted(self.setup.image_dir.parent.glob(f"die-{name.replace('/', '_')}-*")):
            try:
                ticket.unlink()
            except FileNotFoundError:  # another worker took it
                continue
            os._exit(1)
        return super().localize(name, camera)


@pytest.fixture(autouse=True)
def one_thread():
    with limit_threads(1, 1):  # as each of 2 workers on 2 cores: the same arithmetic
        yield


@pytest.fixture(scope="module")
def scene(tmp_path_factory, room_map) -> dict:
    root = tmp_path_factory.mktemp("ray_batch")
    map_dir = room_map
    written = write_queries(SplatMap.load(map_dir), root, QUERIES)
    queries, pairs = written["queries"], written["pairs"]
    results = root / "one_process.txt"
    with limit_threads(1, 1):
        logs = localize_sfm.main(map_dir, queries, pairs, None, None, results, images=root / "images")
    return {"root": root, "map": map_dir, "queries": queries, "pairs": pairs, "logs": logs,
            "poses": parse_poses(results)}


@pytest.fixture(scope="module")
def ray_instance():
    """One local Ray instance for the tests that use it (the localization joins it)."""
    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def run(scene: dict, results: Path, images: Path | None = None, **kwargs) -> dict:
    kwargs.setdefault("queries", scene["queries"])
    return localize_sfm.main(scene["map"], kwargs.pop("queries"), scene["pairs"], None, None, results,
                             images=images or scene["root"] / "images", **kwargs)


def images_with_tickets(scene: dict, folder: Path, tickets: dict[str, int]) -> Path:
    """A copy of the query images, with ``tickets[query]`` workers set to die on that query."""
    shutil.copytree(scene["root"] / "images", folder / "images")
    for name, count in tickets.items():
        for k in range(count):
            (folder / f"die-{name.replace('/', '_')}-{k}").touch()
    return folder / "images"


def assert_same(a: Any, b: Any, where: str = "") -> None:
    """Equal logs, poses and arrays to 1e-9, timings and thread counts aside (they are measured, not computed:
    ``num_threads="auto"`` takes the cores free at each query)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b), where
        for key in a:
            if key not in ("timings", "threads"):
                assert_same(a[key], b[key], f"{where}/{key}")
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, pycolmap.Rigid3d):
        np.testing.assert_allclose(a.matrix(), b.matrix(), rtol=0, atol=1e-9, err_msg=where)
    elif isinstance(a, pycolmap.Camera):
        assert (a.model, a.width, a.height) == (b.model, b.width, b.height), where
        np.testing.assert_allclose(a.params, b.params, rtol=0, atol=1e-9, err_msg=where)
    elif isinstance(a, (np.ndarray, float)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9, err_msg=where)
    else:
        assert a == b, where


@pytest.mark.slow
def test_workers_write_what_one_process_writes(scene, tmp_path):
    """Without a Ray instance the batch starts a local one (and stops it)."""
    results = tmp_path / "results.txt"
    logs = run(scene, results, workers=2, save_every=0)
    assert_same(scene["logs"], logs)
    assert_same(scene["logs"], read_logs(results))
    poses = parse_poses(results)
    assert list(poses) == list(scene["poses"])
    assert_same(scene["poses"], poses)
    assert results.read_text() == (scene["root"] / "one_process.txt").read_text()


@pytest.mark.slow
def test_resume_with_a_worker_that_dies(scene, tmp_path, monkeypatch, ray_instance):
    first = tmp_path / "first.txt"
    first.write_text(f"seq-a/q0.png {INTRINSICS}\n")
    results = tmp_path / "results.txt"
    images = images_with_tickets(scene, tmp_path, {"seq-a/q1.png": 1})
    run(scene, results, images, queries=first)
    monkeypatch.setattr(distributed, "LocalizeWorker", DyingWorker)
    logs = run(scene, results, images, workers=2, resume=True)
    assert not list(tmp_path.glob("die-*"))  # a worker did die, and its query was localized on another one
    assert_same(scene["logs"]["loc"], logs["loc"])
    assert_same(scene["poses"], parse_poses(results))


@pytest.mark.slow
def test_a_query_whose_workers_die_twice_is_logged_as_failed(scene, tmp_path, monkeypatch, ray_instance):
    results = tmp_path / "results.txt"
    images = images_with_tickets(scene, tmp_path, {"seq-a/q1.png": 2})
    monkeypatch.setattr(distributed, "LocalizeWorker", DyingWorker)
    logs = run(scene, results, images, workers=2)["loc"]
    assert list(logs) == list(QUERIES)
    assert not logs["seq-a/q1.png"]["success"] and logs["seq-a/q1.png"]["PnP_ret"] is None
    assert "not localized: its worker died 2 times" in logs["seq-a/q1.png"]["reason"]
    assert_same({n: scene["logs"]["loc"][n] for n in ("seq-a/q0.png", "seq-a/q2.png")},
                {n: logs[n] for n in ("seq-a/q0.png", "seq-a/q2.png")})
    assert list(parse_poses(results)) == ["q0.png", "q2.png"]


def test_workers_need_ray_and_a_count(scene, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if not installed
    with pytest.raises(InputError, match=r"pip install sgloc_colmap\[ray\]"):
        run(scene, tmp_path / "results.txt", workers=2)
    with pytest.raises(InputError, match="workers must be at least 1"):
        run(scene, tmp_path / "results.txt", workers=0)
    assert not (tmp_path / "results.txt").exists()


def test_cli_worker_flags_reach_main(monkeypatch):
    received = {}
    monkeypatch.setattr(localize_sfm, "main", lambda *args, **kwargs: received.update(kwargs))
    parser = argparse.ArgumentParser()
    localize_sfm.add_arguments(parser)
    base = ["--map", "m", "--queries", "q.txt", "--images", "im", "--results", "r.txt"]
    localize_sfm.run_from_args(parser.parse_args(base + ["--workers", "3", "--ray-address", "10.0.0.1:6379"]))
    assert received["workers"] == 3 and received["ray_address"] == "10.0.0.1:6379"
    localize_sfm.run_from_args(parser.parse_args(base))
    assert received["workers"] == 1 and received["ray_address"] is None
