"""One way to build every stage's conf (sgloc_colmap.conf.build_conf): presets, dicts, types, ranges, renames."""

from __future__ import annotations

import dataclasses

import pytest

from data_tools.rgbd_model import DepthModelConf
from sgloc_colmap.conf import build_conf
from sgloc_colmap.errors import InputError
from sgloc_colmap.localization import LocalizerConf
from sgloc_colmap.localization import make_conf as localizer_conf
from sgloc_colmap.mapping import make_conf as mapping_conf
from sgloc_colmap.retrieval import make_retrieval_conf
from sgloc_colmap.segmentation.association import AssociationConf
from sgloc_colmap.submaps import make_submap_conf


def test_every_stage_takes_a_preset_a_dict_or_an_instance():
    assert localizer_conf().refine == "pnp" and localizer_conf("pnp+photos").photos == 3
    conf = localizer_conf({"preset": "icomma", "icomma": {"steps": [10, 5]}}, topk=2)
    assert conf.refine == "icomma" and conf.icomma.steps == (10, 5) and conf.topk == 2  # a JSON list: a tuple
    assert conf.icomma.levels == (0.25, 0.5)  # the nested conf keeps its other fields
    assert localizer_conf(conf, topk=None) == conf  # None overrides keep the given values
    assert mapping_conf({"preset": "cpu", "iterations": 7}).max_side == 384
    assert make_submap_conf("default").side is None and make_submap_conf({"side": 2}).side == 2.0
    assert make_retrieval_conf({"preset": "default", "epochs": 3}).epochs == 3
    assert AssociationConf.from_any({"thresholds": [0.9, 0.5]}).thresholds == (0.9, 0.5)
    assert build_conf(DepthModelConf, None, {"stride": 4}, what="depth model").stride == 4


def test_the_full_resolution_mapping_preset_is_the_cpu_schedule_at_768_px():
    cpu, full = mapping_conf("cpu"), mapping_conf("cpu-full")
    changed = {f.name for f in dataclasses.fields(cpu) if getattr(cpu, f.name) != getattr(full, f.name)}
    assert changed == {"max_side", "densify_grad_threshold", "lambda_depth"}
    assert (full.max_side, full.densify_grad_threshold, full.lambda_depth) == (768, 1e-4, 2.0)


def test_localizer_presets_match_by_sift_or_by_disk():
    """The shipped presets: SIFT against the renders, dense SIFT against the photos (their own triangulation),
    thread pools sized to the free cores; pnp+photos-disk matches by DISK + LightGlue and finishes through the
    source model as is."""
    fast, disk = localizer_conf("pnp+photos"), localizer_conf("pnp+photos-disk")
    assert (fast.features, fast.finish_features, fast.pnp_iterations, fast.pnp_pool_rounds, fast.num_threads) == (
        "sift", "sift-dense", 4, 2, "auto")
    assert fast.photo_guided_ratio == 0.8 and disk.photo_guided_ratio == 0.9
    assert disk.features == disk.finish_features == "disk+lightglue" and disk.photo_features is None
    assert (disk.photos, disk.accept_inliers, disk.pnp_iterations, disk.pnp_pool_rounds) == (3, 50, 3, 1)
    # the finish on the render rounds' keypoints needs their features
    assert localizer_conf("pnp+photos-disk", photo_query_features="working").finish_features == "disk+lightglue"
    assert localizer_conf("pnp+photos", photo_features="sift",
                          photo_query_features="working").finish_features == "sift"
    for features, photo_features in (("disk+lightglue", "sift"), ("sift", "sift-dense")):
        with pytest.raises(InputError, match="photo_query_features='working'"):
            localizer_conf("pnp+photos", features=features, photo_features=photo_features,
                           photo_query_features="working")


@pytest.mark.parametrize("build, message", [
    (lambda: localizer_conf({"topk": "3"}), "localizer option 'topk' expects int, got '3'"),
    (lambda: localizer_conf({"filter": 1}), "'filter' expects bool"),
    (lambda: localizer_conf({"icomma": {"steps": ["a"]}}), "localizer icomma option 'steps'"),
    (lambda: localizer_conf({"icomma": 3}), "'icomma' expects IcommaConf"),
    (lambda: localizer_conf("pnp+photo"), r"unknown localizer preset 'pnp\+photo' \(did you mean 'pnp\+photos'\?\)"),
    (lambda: localizer_conf(["pnp"]), "a preset name, a dict of fields or a LocalizerConf"),
    (lambda: localizer_conf({"near_fraction": 1.0}), r"near_fraction must be in \[0, 1\)"),
    (lambda: localizer_conf({"pnp_pool_rounds": 0}), "pnp_iterations and pnp_pool_rounds must be >= 1"),
    (lambda: mapping_conf("cpu", iterations=2.5), "'iterations' expects int"),
    (lambda: mapping_conf("cpu", densify_until_fraction=1.5), "fractions of the run must be in \\[0, 1\\]"),
    (lambda: mapping_conf("cpu", densify_every_iterations=0), "periods in iterations must be >= 1"),
    (lambda: mapping_conf("cpu", holdout_every=1), r"holdout_every must be 0 \(no held-out views\) or >= 2"),
    (lambda: make_submap_conf({"side": -1}), "submap side must be > 0"),
    (lambda: make_retrieval_conf("fast"), "unknown retrieval preset 'fast'"),
    (lambda: AssociationConf.from_any({"thresholds": [2.0]}), "association thresholds"),
    (lambda: build_conf(DepthModelConf, {"voxel_size": 0}, what="depth model"), "voxel_size"),
])
def test_wrong_types_ranges_and_presets_are_one_input_error(build, message):
    with pytest.raises(InputError, match=message):
        build()


def test_a_float_field_takes_an_int_and_nothing_else_changes_type():
    conf = localizer_conf({"min_psnr": 9})
    assert conf.min_psnr == 9.0 and isinstance(conf.min_psnr, float)
    assert isinstance(localizer_conf({"features": {"preset": "sift"}}).features, dict)
    assert localizer_conf({"match_max_side": None}).match_max_side is None


def test_fields_renamed_for_their_unit_are_still_accepted(caplog):
    conf = mapping_conf("cpu", densify_every=50, identity_from=0.5)
    assert conf.densify_every_iterations == 50 and conf.identity_from_fraction == 0.5
    warnings = [r.message for r in caplog.records if r.levelname == "WARNING"]
    assert "mapping option 'densify_every' is now 'densify_every_iterations'" in warnings
    # schedules of the run say whether they are fractions of it or iteration counts (holdout_every counts images)
    fields = [*LocalizerConf.__dataclass_fields__, *mapping_conf().__dataclass_fields__]
    assert [f for f in fields if f.endswith(("_every", "_from", "_until"))] == ["holdout_every"]
