"""Tests for the cost benchmark's pure parts (benchmarks/cost.py): its RedKitchen splits, the seconds it keeps
across runs, its tables and plot."""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks import cost

from .conftest import shared_dataset


def test_splits_take_evenly_spaced_frames_and_the_same_queries():
    shared_dataset("7scenes_redkitchen")
    _, queries, small = cost.split(20, 10)
    _, same_queries, large = cost.split(80, 10)
    frame = lambda name: int(name.split("frame-")[1][:6])  # noqa: E731
    assert queries == same_queries and len(queries) == 10 and all(400 <= frame(n) <= 495 for n in queries)
    assert len(small) == 20 and len(large) == 80 and all(frame(n) <= 395 for n in large)
    assert frame(small[0]) == frame(large[0]) == 0 and frame(small[-1]) == frame(large[-1])
    with pytest.raises(SystemExit, match="holds 80 frames"):  # a larger map than the pseudo ground truth allows
        cost.split(160, 10)


def test_seconds_are_kept_and_read_back_as_cached(tmp_path: Path):
    seconds = cost.Seconds(tmp_path)
    seconds.record({"splats": 12.5, "submaps": 0.5})
    assert seconds.cached == set()
    again = cost.Seconds(tmp_path)
    assert again.values == {"splats": 12.5, "submaps": 0.5} and again.cached == {"splats", "submaps"}
    again.record({"splats": 10.0})  # measured anew in this run: no longer cached
    assert again.cached == {"submaps"} and cost.Seconds(tmp_path).values["splats"] == 10.0


def rows() -> list[dict]:
    build = {"triangulation": 20.0, "splats": 200.0, "submaps": 1.0, "submap renders": 5.0,
             "photo finish reference": 14.0, "hloc reference": 12.0}
    return [{"frames": 20, "submaps": 8, "build": build, "cached": ["triangulation"],
             "queries": {"sgloc pnp": {"s/query": 0.5, "median cm": 0.3, "cached": True},
                         "hloc (exhaustive)": {"s/query": 0.7, "median cm": 0.4}}},
            {"frames": 40, "submaps": 14, "build": {**build, "retrieval model": 60.0}, "cached": [],
             "queries": {"sgloc pnp": {"s/query": 0.6, "median cm": 0.2, "cached": False}}}]


def test_tables_total_the_stages_and_mark_cached_ones(capsys: pytest.CaptureFixture):
    cost.print_tables(rows())
    out = capsys.readouterr().out
    assert "| 20 | 8 | 20 (cached) | 200 | 1 | - | 5 | 14 | 240 | 12 | 20.0x |" in out  # no model: 8 submaps
    assert "| 40 | 14 | 20 | 200 | 1 | 60 | 5 | 14 | 300 | 12 | 25.0x |" in out
    assert "| 20 | 0.50 s, 0.30 cm (cached) | 0.70 s, 0.40 cm |" in out and "| 40 | 0.60 s, 0.20 cm | - |" in out


def test_plot_writes_a_png(tmp_path: Path):
    path = tmp_path / "plots" / "cost.png"
    cost.plot(rows(), path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_strecha_table_gives_each_pair_and_the_ratio_of_the_medians(capsys: pytest.CaptureFixture):
    cost.print_strecha([{"scene": "herzjesu", "images": 4, "sgloc": [25.0, 31.0, 24.0], "hloc": [1.0, 1.25, 2.0]}],
                       ["iterations_per_view=64"])
    out = capsys.readouterr().out
    assert "in turn (`cpu` preset, --set iterations_per_view=64):" in out
    assert ("| herzjesu (4) | 25.0, 31.0, 24.0; median 25.0 | 1.00, 1.25, 2.00; median 1.25 | 20.0x of medians "
            "(25.0 / 1.00 (25x); 31.0 / 1.25 (25x); 24.0 / 2.00 (12x)) |") in out


def test_a_timed_build_runs_in_a_fresh_process_and_reports_its_failure():
    assert cost.fresh_process("import sys, json; print('log line'); print(json.dumps({'argv': sys.argv[1:]}))",
                              "a", "b") == {"argv": ["a", "b"]}
    with pytest.raises(SystemExit, match="a timed build failed"):
        cost.fresh_process("raise ValueError('bad')")


def test_a_timed_build_takes_the_mapping_overrides(mapping_project: dict, tmp_path: Path):
    # an unknown field reaches the mapping's own check, which fails before any training
    with pytest.raises(SystemExit, match="unknown mapping option.*nosuch"):
        cost.fresh_process(cost.SGLOC_BUILD, str(mapping_project["colmap"]), str(mapping_project["images"]),
                           str(tmp_path / "map"), '{"nosuch": 1}')
    assert not (tmp_path / "map" / "splats.ply").exists()
