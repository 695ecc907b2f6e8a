"""One way to build every stage's conf (sgloc_colmap.conf.build_conf): presets, dicts, types, ranges, renames."""

from __future__ import annotations

import dataclasses

import pytest

from data_tools.rgbd_model import DepthModelConf
from sgloc_colmap.conf import build_conf, parse_assignments
from sgloc_colmap.errors import InputError
from sgloc_colmap.localization import PRESETS, LocalizerConf
from sgloc_colmap.localization import make_conf as localizer_conf
from sgloc_colmap.mapping import make_conf as mapping_conf
from sgloc_colmap.mapping.config import LEARNING_RATES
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
    assert changed == {"max_side", "lambda_depth", "iterations_per_view", "min_iterations"}
    assert (full.max_side, full.densify_grad_threshold, full.lambda_depth) == (768, 1e-4, 2.0)
    assert full.for_views(4) is full  # 1000 iterations whatever the views


def test_the_cpu_presets_size_their_runs_by_the_views_and_lengthen_the_steps_of_a_shorter_run():
    cpu, fast = mapping_conf("cpu"), mapping_conf("cpu-fast")
    changed = {f.name for f in dataclasses.fields(cpu) if getattr(cpu, f.name) != getattr(fast, f.name)}
    assert changed == {"iterations_per_view", "min_iterations", "densify_grad_threshold"}
    assert (cpu.iterations_per_view, cpu.min_iterations, fast.iterations_per_view, fast.min_iterations) == (
        40, 160, 10, 125)
    assert (cpu.densify_grad_threshold, fast.densify_grad_threshold) == (1e-4, 2e-4)

    def schedule(conf, when):
        return [i for i in range(1, conf.iterations + 1) if when(conf, i)]

    whole = cpu.for_views(25)
    assert dataclasses.replace(whole, iterations_per_view=40, min_iterations=160) == cpu  # the rates as given
    assert schedule(whole, type(cpu).densifies_after) == [100, 200, 300, 400, 500]  # not at 600, the phase's end
    assert schedule(whole, type(cpu).resets_opacity_after) == [300]
    # views -> (iterations, densifications), each preset's clamp of its iterations a view to [min, cpu's 1000]
    expected = [
        (cpu, {4: (160, [16, 32, 48, 64, 80]), 10: (400, [40, 80, 120, 160, 200]), 20: (800, [80, 160, 240, 320, 400]),
               43: (1000, None)}),
        (fast, {4: (125, [13, 26, 39, 52, 65]), 12: (125, [13, 26, 39, 52, 65]), 50: (500, [50, 100, 150, 200, 250]),
                43: (430, [43, 86, 129, 172, 215]), 100: (1000, None), 300: (1000, None)})]
    for preset, runs in expected:
        for views, (iterations, densifications) in runs.items():
            run = preset.for_views(views)
            assert run.iterations == iterations and run.for_views(views) == run
            assert schedule(run, type(run).densifies_after) == (densifications
                                                                 or schedule(whole, type(cpu).densifies_after))
            assert len(schedule(run, type(run).resets_opacity_after)) == 1
            for name in LEARNING_RATES:  # as many times longer steps as the run is shorter
                assert getattr(run, name) == pytest.approx(getattr(preset, name) * 1000 / iterations), name
    kept = mapping_conf("cpu", scale_lr_to_run=False).for_views(4)
    assert kept.iterations == 160 and all(getattr(kept, name) == getattr(cpu, name) for name in LEARNING_RATES)
    assert mapping_conf("cpu-fast", iterations=300).for_views(50).iterations == 300  # --iterations: the most
    for field in ({"iterations_per_view": -1}, {"min_iterations": 0}):
        with pytest.raises(InputError, match=next(iter(field))):
            mapping_conf("cpu-fast", **field)


def test_localizer_presets_match_by_sift_or_by_disk():
    """The shipped presets: SIFT against the renders, dense SIFT against the photos (their own triangulation),
    thread pools sized to the free cores; pnp+photos-disk matches by DISK + LightGlue and finishes through the
    source model as is."""
    fast, disk = localizer_conf("pnp+photos"), localizer_conf("pnp+photos-disk")
    assert (fast.features, fast.finish_features, fast.pnp.iterations, fast.pnp.pool_rounds, fast.max_side,
            fast.execution.num_threads) == ("sift", "sift-dense", 4, 2, 512, "auto")
    assert fast.finish.from_matcher_round and not localizer_conf("pnp").finish.from_matcher_round
    assert fast.finish.guided_ratio == 0.8 and disk.finish.guided_ratio == 0.9
    assert disk.features == disk.finish_features == "disk+lightglue" and disk.finish.features is None
    assert (disk.photos, disk.candidates.accept_inliers, disk.pnp.iterations, disk.pnp.pool_rounds) == (3, 50, 3, 1)


# Every field of the flat LocalizerConf that the sections replaced, at its default, and each preset's flat fields:
# each preset must resolve to exactly these values, field by field.
FLAT_DEFAULTS = {
    "refine": "pnp", "topk": 10, "every_submap_up_to": None, "retrieval_method": "semantic", "features": "sift",
    "match_max_side": None,
    "max_side": None, "filter": True, "filter_max_side": 128, "min_psnr": 10.0, "psnr_margin": 3.0,
    "refine_dropped": True, "max_refine": 5, "accept_inliers": 20, "accept_psnr_gain": 0.0, "min_inliers": 12,
    "pnp_iterations": 4, "pnp_pool_rounds": 2, "pnp_max_error": 3.0, "max_match_rounds": 2, "pnp_track": True,
    "track_points": 1000, "track_consistency_px": 0.5, "match_exposure": True, "pnp_converged": 0.0001,
    "near_fraction": 0.2, "min_alpha": 0.95, "max_depth_jump": 0.05, "subpixel_px": 1.5, "pnp_icomma_steps": 0,
    "icomma": {"levels": (0.25, 0.5), "steps": (60, 30), "lr_rotation": 0.01, "lr_translation": 0.01,
               "lambda_match": 0.5, "match_every": 15, "match_robust_px": 4.0, "match_converged_px": 1.0,
               "track_max_px": 5.0, "min_matches": 8, "min_improvement": 0.001, "patience": 5},
    "photos": 0, "photo_retrieved": 10, "photo_max_angle": 60.0, "photo_features": "sift-dense",
    "photo_association_px": 0.1, "photo_max_error": 12.0, "photo_max_change": 0.05, "photo_points_only": False,
    "photo_matching": "guided", "photo_guided_px": (24.0, 6.0), "photo_guided_similarity": None,
    "photo_guided_ratio": 0.8, "photo_query_features": "full", "photo_pool_render": True, "photo_fallbacks": 2,
    "photo_fallback_inliers": 25, "photo_disk_cache": True, "render_disk_cache": True, "device": "cpu",
    "backend": None, "num_threads": "auto",
}
FLAT_PRESETS = {
    "pnp": {}, "pnp+icomma": {"pnp_icomma_steps": 20}, "pnp+photos": {"photos": 3, "max_side": 512},
    "pnp+photos-disk": {"features": "disk+lightglue", "accept_inliers": 50, "pnp_iterations": 3,
                        "pnp_pool_rounds": 1, "photos": 3, "photo_features": None, "photo_guided_ratio": 0.9},
    "icomma": {"refine": "icomma"}, "none": {"refine": "none"}, "coarse": {"refine": "none", "filter": False},
    "track": {"track_consistency_px": 1.0},
}


# Fields added to the sections since, which have no flat name: their default, and the presets that set them.
SECTION_FIELDS = {"finish.from_matcher_round": (False, {"pnp+photos": True}), "finish.fallback_max_error": (0.012, {}),
                  "finish.shared_sift": (True, {}), "finish.guided_photo_ratio": (0.9, {"pnp+photos-disk": None}),
                  "finish.noise_bins": (4, {})}


def leaf_paths(conf, prefix: str = ""):
    for f in dataclasses.fields(conf):
        value = getattr(conf, f.name)
        if dataclasses.is_dataclass(value) and f.name != "icomma":
            yield from leaf_paths(value, f"{prefix}{f.name}.")
        else:
            yield prefix + f.name


def resolved(conf: LocalizerConf, path: str):
    for part in path.split("."):
        conf = getattr(conf, part)
    return dataclasses.asdict(conf) if dataclasses.is_dataclass(conf) else conf


@pytest.mark.parametrize("preset", sorted(FLAT_PRESETS))
def test_every_preset_resolves_to_its_flat_values(preset, caplog):
    assert set(FLAT_PRESETS) == set(PRESETS)
    conf = localizer_conf(preset)
    flat = {**FLAT_DEFAULTS, **FLAT_PRESETS[preset]}
    kept = {name: value for name, value in flat.items() if name not in LocalizerConf.removed}
    assert all(flat[name] == value for name, value in LocalizerConf.removed.items())  # the behaviour that remains
    for name, value in kept.items():
        assert resolved(conf, LocalizerConf.renamed.get(name, name)) == value, name
    added = {path: presets.get(preset, default) for path, (default, presets) in SECTION_FIELDS.items()}
    assert all(resolved(conf, path) == value for path, value in added.items())
    # every field of the sections is one of the flat ones or an added one (icomma compared whole)
    assert set(leaf_paths(conf)) == {LocalizerConf.renamed.get(name, name) for name in kept} | set(added)
    # the flat names still build the same conf (the added fields set by their sections), each with a warning
    caplog.clear()
    sections = {}
    for path, value in added.items():
        section, leaf = path.split(".")
        sections.setdefault(section, {})[leaf] = value
    assert localizer_conf({**flat, **sections}) == conf
    assert localizer_conf({"preset": preset, **FLAT_PRESETS[preset]}) == conf
    warned = [r.message for r in caplog.records if r.levelname == "WARNING"]
    assert "localizer option 'pnp_iterations' is now 'pnp.iterations'" in warned
    assert "localizer option 'pnp_track' was removed; its value True is the default, ignored" in warned


def test_flat_names_work_everywhere_a_user_gives_them(caplog):
    """A dict, keyword overrides, a nested preset dict and --set items with the flat names; reading a flat name
    gives its new place's value; a removed option with another value than its default is an error."""
    conf = localizer_conf({"preset": "pnp+photos", "min_psnr": 8, "photo_max_error": 6.0}, pnp_iterations=2,
                          photos=2, topk=3)
    assert (conf.filter.min_psnr, conf.finish.max_error, conf.pnp.iterations, conf.photos, conf.topk) == (
        8.0, 6.0, 2, 2, 3)
    assert localizer_conf(conf, pnp_iterations=5).pnp.iterations == 5  # on an instance too
    assert localizer_conf({"pnp": {"iterations": 5}}, pnp_iterations=3).pnp.iterations == 3  # the override wins
    assert localizer_conf({"pnp_iterations": 5}, pnp={"iterations": 3}).pnp.iterations == 3
    assert localizer_conf({"filter": False}).filter.enabled is False
    assert localizer_conf(parse_assignments(["num_threads=2", "pnp.converged=0"])).execution.num_threads == 2
    assert conf.min_psnr == 8.0 and conf.photo_max_error == 6.0  # the old attribute names read the new fields
    warned = [r.message for r in caplog.records if r.levelname == "WARNING"]
    assert "localizer option 'min_psnr' is now 'filter.min_psnr'" in warned
    assert "localizer option 'filter' is now 'filter.enabled'" in warned
    with pytest.raises(AttributeError):
        conf.no_such_field  # noqa: B018
    for name, value in (("pnp_track", False), ("photo_query_features", "working"), ("refine_dropped", False)):
        with pytest.raises(InputError, match=f"localizer option '{name}' was removed"):
            localizer_conf({name: value})
    with pytest.raises(InputError, match=r"'photo_max_eror' \(did you mean 'finish.max_error'\?\)"):
        localizer_conf({"photo_max_eror": 3})
    with pytest.raises(InputError, match=r"unknown localizer pnp option\(s\): 'iteration' \(did you mean"):
        localizer_conf(parse_assignments(["pnp.iteration=3"]))


def test_component_registries_name_the_closest_preset_and_option():
    from sgloc_colmap.features.conf import make_conf as feature_conf
    from sgloc_colmap.retrieval.encoders import resolve_encoder_conf
    from sgloc_colmap.segmentation.segmenters import make_conf as segmenter_conf

    with pytest.raises(InputError, match=r"unknown feature preset 'disk\+lightgluee' \(did you mean "
                                         r"'disk\+lightglue'\?\); valid: aliked\+lightglue, disk\+lightglue"):
        feature_conf("disk+lightgluee")
    with pytest.raises(InputError, match=r"unknown feature extractor 'sfit' \(did you mean 'sift'\?\)"):
        feature_conf({"extractor": {"name": "sfit"}})
    with pytest.raises(InputError, match=r"'extractors' \(did you mean 'extractor'\?\)"):
        feature_conf({"extractors": {}})
    with pytest.raises(InputError, match=r"unknown segmenter preset 'slc' \(did you mean 'slic'\?\); valid: "
                                         r"felzenszwalb, sam, slic"):
        segmenter_conf("slc")
    with pytest.raises(InputError, match=r"unknown segmenter 'felzenszwalb' option\(s\): 'scael' \(did you mean "
                                         r"'scale'\?\)"):
        segmenter_conf({"name": "felzenszwalb", "scael": 3})
    assert segmenter_conf({"name": "slic", "n_segments": 9})["n_segments"] == 9
    assert segmenter_conf() == segmenter_conf("felzenszwalb")
    with pytest.raises(InputError, match="unknown instance encoder"):
        resolve_encoder_conf("dsk")


@pytest.mark.parametrize("build, message", [
    (lambda: localizer_conf({"topk": "3"}), "localizer option 'topk' expects int, got '3'"),
    (lambda: localizer_conf({"filter": 1}), "'enabled' expects bool"),
    (lambda: localizer_conf({"pnp": {"iterations": "3"}}), "localizer pnp option 'iterations' expects int"),
    (lambda: localizer_conf({"icomma": {"steps": ["a"]}}), "localizer icomma option 'steps'"),
    (lambda: localizer_conf({"icomma": 3}), "'icomma' expects IcommaConf"),
    (lambda: localizer_conf("pnp+photo"), r"unknown localizer preset 'pnp\+photo' \(did you mean 'pnp\+photos'\?\)"),
    (lambda: localizer_conf(["pnp"]), "a preset name, a dict of fields or a LocalizerConf"),
    (lambda: localizer_conf({"render": {"near_fraction": 1.0}}), r"render.near_fraction must be in \[0, 1\)"),
    (lambda: localizer_conf({"pnp": {"pool_rounds": 0}}), "pnp.iterations and pnp.pool_rounds must be >= 1"),
    (lambda: localizer_conf({"every_submap_up_to": -1}), "every_submap_up_to must be >= 0 or None"),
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


def test_every_submap_is_a_candidate_up_to_three_times_topk_and_never_fewer_than_topk():
    assert localizer_conf({"topk": 10}).every_submap_limit == 30
    assert localizer_conf({"topk": 10, "every_submap_up_to": 0}).every_submap_limit == 10
    assert localizer_conf({"topk": 10, "every_submap_up_to": 35}).every_submap_limit == 35


def test_a_float_field_takes_an_int_and_nothing_else_changes_type():
    conf = localizer_conf({"filter": {"min_psnr": 9}})
    assert conf.filter.min_psnr == 9.0 and isinstance(conf.filter.min_psnr, float)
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
