"""``sgloc demo`` end to end at a small scale: the generated room, ``sgloc map``'s stages, localization, the
report, and a second run that redoes nothing."""

import json

import pytest

from sgloc_colmap import demo
from sgloc_colmap.localization import LocalizerConf
from sgloc_colmap.submaps import load_submaps

pytestmark = pytest.mark.slow


def test_demo_runs_sgloc_map_stage_by_stage_and_a_second_run_redoes_nothing(tmp_path):
    out = tmp_path / "demo"
    summary = demo.main(out, num_queries=2, iterations=30, every=15, modes=("none", "pnp+photos"))
    seconds = summary["seconds"]
    stages = ["splats", "submaps", "retrieval model", "submap renders", "photo finish reference"]
    assert [name for name in seconds if name.startswith("sgloc map")] == [f"sgloc map: {s}" for s in stages]
    assert "sgloc map" not in seconds  # the stages in place of their sum
    # a map of few submaps trains no retrieval model: the localizer takes every submap
    assert len(load_submaps(out / "map")) <= LocalizerConf().every_submap_limit
    assert not (out / "map" / "retrieval" / "retrieval.json").exists()
    assert seconds["sgloc map: retrieval model"] < 1.0
    assert json.loads((out / "demo.json").read_text())["recommended"] == "pnp+photos"
    metrics = summary["modes"]["pnp+photos"]["metrics"]
    assert (metrics["num_images"], metrics["num_localized"]) == (2, 2)
    assert all((out / "report" / f).is_file() for f in ("panels.png", "error_cdf.png", "trajectory.png"))

    again = demo.main(out, num_queries=2, iterations=30, every=15, modes=("none", "pnp+photos"))["seconds"]
    assert "generate the synthetic room" not in again and "convert (7-Scenes layout -> COLMAP)" not in again
    assert again["sgloc map: splats"] < 5.0 and again["sgloc map: photo finish reference"] < 5.0
