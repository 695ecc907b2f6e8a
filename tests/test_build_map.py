"""`sgloc map` end to end: splats, then submaps, then the retrieval model; --resume skips finished stages."""

from __future__ import annotations

import json
import logging
import re
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest

import sgloc_colmap.build_map as build_map
import sgloc_colmap.localize_sfm as localize_sfm
import sgloc_colmap.mapping.trainer as trainer_module
from data_tools import triangulation
from sgloc_colmap.cli import main as cli_main
from sgloc_colmap.errors import InputError
from sgloc_colmap.io import (
    load_image,
    load_reconstruction,
    matrix_from_rigid,
    read_logs,
    registered_images,
    write_image_list,
)
from sgloc_colmap.localization import Localizer
from sgloc_colmap.localization.localizer import EVERY_SUBMAP
from sgloc_colmap.mapping import FORMAT_VERSION
from sgloc_colmap.retrieval import SemanticRetriever
from sgloc_colmap.submaps import load_submaps, make_submap_conf, sample_submap_views

from .scenes.project import FAST, gt_mask_builder

SMALL_RETRIEVAL = {"epochs": 4, "min_steps": 20, "dim": 32, "hidden": 32, "num_points": 8}


@pytest.fixture(scope="module")
def built(mapping_project: dict, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("build_map") / "map"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(trainer_module, "build_instance_masks", gt_mask_builder(mapping_project["gt"]))
        result = build_map.main(mapping_project["colmap"], mapping_project["images"], out, preset="cpu", seed=1,
                                submaps={"interval": 0.5}, retrieval=SMALL_RETRIEVAL, train_retrieval_model=True,
                                **FAST)
    return out, result


def test_map_has_all_stages(built: tuple[Path, dict]) -> None:
    out, result = built
    assert (out / "map.json").is_file() and (out / "submaps" / "submaps.json").is_file()
    assert (out / "retrieval" / "retrieval.json").is_file()
    submaps = load_submaps(out)
    assert len(submaps) == result["num_submaps"] >= 2
    assert result["map"]["training"]["iterations"] == FAST["iterations"]
    assert result["retrieval"]["num_submaps"] == len(submaps)
    assert list(result["seconds"]) == ["splats", "submaps", "retrieval model", "submap renders",
                                       "photo finish reference"]
    assert result["seconds"]["splats"] >= result["map"]["training"]["train_seconds"] > 0
    retriever = SemanticRetriever.load(out)
    assert retriever.unavailable is None  # the model fits these submaps
    # the submaps' renders for the mapping camera: a query taken with it finds its filter and first pnp round ready
    assert result["views"]["views"] == 2 * len(submaps) and result["views"]["rendered"] == result["views"]["views"]
    assert json.loads((out / "cache" / "render_views" / "precomputed.json").read_text()) == result["views"]
    photos = result["photo_features"]  # and every mapping photo's features for the photo finish
    assert photos["photos"] == photos["extracted"] == len(list((out / "cache" / "photo_features").rglob("*.npz")))
    # ... whose 3D points are the mapping poses triangulated with those (dense SIFT) features: each observation of
    # the model is a keypoint the finish extracts
    assert photos["triangulated"]
    (reference,) = (out / "cache" / "photo_reference").iterdir()
    model = pycolmap.Reconstruction(str(reference))
    assert model.num_points3D() > 0 and model.num_reg_images() == len(load_reconstruction(out / "reference").images)
    localizer = Localizer(out)
    photo = next(iter(localizer.reference_photos.images))
    feats = localizer.reference_photos.features(photo, localizer.conf.finish_features, 0.1)
    observed = sum(p.has_point3D() for p in model.images[photo.image_id].points2D)
    assert observed > 0 and (feats.point3D_ids >= 0).sum() == observed


def test_resume_skips_finished_stages(built: tuple[Path, dict], monkeypatch: pytest.MonkeyPatch) -> None:
    out, _ = built
    def fail(*args, **kwargs):
        raise AssertionError("a finished stage ran again")
    for name in ("build_submaps", "train_retrieval"):
        monkeypatch.setattr(build_map, name, fail)
    monkeypatch.setattr(build_map.mapping, "main", fail)
    monkeypatch.setattr(triangulation, "main", fail)  # the photo finish's model too
    result = build_map.main("unused", "unused", out, resume=True)
    assert result["num_submaps"] == len(load_submaps(out)) and result["retrieval"] is None
    views = json.loads((out / "cache" / "render_views" / "precomputed.json").read_text())
    assert result["views"] == views and views["rendered"] == views["views"]  # all on disk: the first record stands
    assert json.loads((out / "map.json").read_text())["format_version"] == FORMAT_VERSION


def test_bad_configuration_fails_before_mapping(mapping_project: dict, tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(build_map.mapping, "main", lambda *a, **k: pytest.fail("mapping ran"))
    with pytest.raises(InputError, match="unknown retrieval option"):
        build_map.main(mapping_project["colmap"], mapping_project["images"], tmp_path / "m", retrieval={"epoch": 3})


def test_cli_reports_bad_input(mapping_project: dict, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    code = cli_main(["map", "--colmap", str(mapping_project["colmap"]), "--images", str(tmp_path / "nowhere"),
                     "--out", str(tmp_path / "map")])
    assert code == 2 and "nowhere" in caplog.text
    assert not (tmp_path / "map" / "map.json").exists()


@pytest.mark.parametrize("name", ["submaps/points.npz", "submaps/submaps.json", "retrieval/model.pt",
                                  "retrieval/index.npz", "retrieval/retrieval.json"])
def test_a_damaged_stage_file_is_named_and_resume_remakes_it(built: tuple[Path, dict], mapping_project: dict,
                                                             tmp_path: Path, name: str) -> None:
    out = tmp_path / "map"
    shutil.copytree(built[0], out)
    path = out / name
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(InputError, match=f"{path}: .*truncated, emptied or replaced.*--resume"):
        SemanticRetriever.load(out)
    if name != "retrieval/model.pt":
        return
    result = build_map.main(mapping_project["colmap"], mapping_project["images"], out, resume=True,
                            retrieval=SMALL_RETRIEVAL, train_retrieval_model=True)
    assert result["retrieval"] is not None and SemanticRetriever.load(out).unavailable is None


def test_the_submaps_views_are_made_at_other_working_resolutions_too(built: tuple[Path, dict],
                                                                      tmp_path: Path) -> None:
    out = tmp_path / "map"
    shutil.copytree(built[0], out)
    localizer = Localizer(out)
    num_submaps = len(localizer.submaps)
    # the test images (64 px) are under pnp+photos' 512: sgloc map made one resolution's views
    assert built[1]["views"]["views"] == 2 * num_submaps
    record = localizer.precompute_views(max_sides=[32])
    assert record == {**record, "views": 4 * num_submaps, "rendered": 2 * num_submaps}
    small = Localizer(out, {"max_side": 32})  # a preset at that resolution finds every view made
    assert small.precompute_views() == record and small.views.misses == 0


def test_a_map_of_few_submaps_trains_no_model_and_localizes_from_every_submap(
        built: tuple[Path, dict], mapping_project: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        caplog: pytest.LogCaptureFixture) -> None:
    out = tmp_path / "map"
    shutil.copytree(built[0], out)
    shutil.rmtree(out / "retrieval")
    monkeypatch.setattr(build_map, "train_retrieval", lambda *a, **k: pytest.fail("trained a model"))
    result = build_map.main(mapping_project["colmap"], mapping_project["images"], out, resume=True)
    assert result["retrieval"] is None and not (out / "retrieval").exists()
    localizer = Localizer(out)
    assert localizer.takes_every_submap
    assert len(localizer.submaps) == result["num_submaps"] <= localizer.conf.every_submap_limit
    name = built[1]["map"]["images"]["train"][0]
    image = load_reconstruction(mapping_project["colmap"]).find_image_with_name(name)
    pixels, camera = load_image(Path(mapping_project["images"]) / name, image.camera)
    out_pose = localizer.localize(pixels, camera)
    assert localizer._retriever is None  # nothing ranked: no retrieval model loaded, no query described
    assert out_pose.retrieval["method"] == EVERY_SUBMAP
    assert len(out_pose.candidates) == len(localizer.submaps)
    assert {c.submap_id for c in out_pose.candidates} == {s.id for s in localizer.submaps}
    psnrs = [c.psnr for c in out_pose.candidates]
    assert psnrs == sorted(psnrs, reverse=True)  # unranked: the filter's order is theirs
    # hloc's call on such a map neither loads a retrieval model nor warns that it has none
    queries = tmp_path / "queries.txt"
    write_image_list(queries, [(name, image.camera)])
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="sgloc_colmap"):
        localize_sfm.main(None, queries, results=tmp_path / "results.txt", map=out, images=mapping_project["images"])
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING and "retrieval model" in r.getMessage()]
    logs = read_logs(tmp_path / "results.txt")["loc"][name]
    assert logs["retrieval"]["method"] == EVERY_SUBMAP and logs["db"]  # the mapping views nearest the candidates
    # more submaps than every_submap_limit (here topk itself) ranks them again (global features: no model)
    ranked = Localizer(out, {"topk": 1, "every_submap_up_to": 0}).localize(pixels, camera)
    assert ranked.retrieval["method"] == "global" and len(ranked.candidates) == 1
    # up to three times topk by default: every submap
    assert Localizer(out, {"topk": max(1, -(-len(localizer.submaps) // 3))}).takes_every_submap


def test_a_build_that_trains_no_model_trains_no_identities(mapping_project: dict, tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch,
                                                           caplog: pytest.LogCaptureFixture) -> None:
    out = tmp_path / "map"
    monkeypatch.setattr(trainer_module, "build_instance_masks", lambda *a, **k: pytest.fail("built instance masks"))
    with caplog.at_level(logging.INFO, logger="sgloc_colmap"):
        result = build_map.main(mapping_project["colmap"], mapping_project["images"], out, preset="cpu", seed=1,
                                submaps={"interval": 0.5}, **FAST)
    # the submaps planned from the poses before training are those the submaps stage cut from the map
    planned = re.search(r"(\d+) submaps planned", caplog.text)
    assert planned and int(planned.group(1)) == result["num_submaps"] == len(load_submaps(out))
    assert result["map"]["configuration"]["identity"] is False and result["map"]["instances"]["count"] == 0
    assert result["retrieval"] is None and all(not s.instances for s in load_submaps(out))
    assert "no Gaussians with an instance" not in caplog.text  # said as what it is, not warned about
    found = Localizer(out).localize(*_first_view(mapping_project, result))  # every submap a candidate, as before
    assert found.retrieval["method"] == EVERY_SUBMAP and len(found.candidates) == result["num_submaps"]
    # a model asked for later needs the identities: said before any work, with what to do
    with pytest.raises(InputError, match=r"without identities.*--overwrite --train-retrieval"):
        build_map.train_retrieval(out, SMALL_RETRIEVAL)


def test_identities_follow_the_retrieval_model_unless_set(mapping_project: dict,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    def trains(train: bool | None = None, limit: int = 30, overrides: dict | None = None, preset=None) -> bool:
        return build_map.trains_identities(mapping_project["colmap"], None, None, preset,
                                           make_submap_conf({"interval": 0.5}), train, limit, overrides or {})
    planned = len(sample_submap_views(  # the mapping images in name order, as the submaps stage samples them
        np.array([matrix_from_rigid(im.cam_from_world())
                  for im in registered_images(load_reconstruction(mapping_project["colmap"]))]),
        make_submap_conf({"interval": 0.5}), Path("model"))[0])
    assert not trains() and not trains(limit=planned) and trains(limit=planned - 1)
    assert trains(True) and not trains(False)
    assert trains(overrides={"identity": True}) and trains(preset={"identity": True})
    assert not trains(True, overrides={"identity": False})
    monkeypatch.setattr(build_map, "load_reconstruction", lambda *a: pytest.fail("read the model"))
    assert trains(True)  # nothing to plan when it is decided


def _first_view(mapping_project: dict, result: dict) -> tuple:
    name = result["map"]["images"]["train"][0]
    image = load_reconstruction(mapping_project["colmap"]).find_image_with_name(name)
    return load_image(Path(mapping_project["images"]) / name, image.camera)
