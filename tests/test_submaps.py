"""Submaps: pose sampling at a fixed interval, cube membership, per-submap instances, storage, CLI, bad input.

``make_map`` writes a small map directory without training: a corridor of coloured boxes (labelled Gaussians)
in front of a grey wall, seen by cameras on a line, with images splatted from the same points (also used by
tests/test_retrieval.py).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from sgloc_colmap.errors import InputError
from sgloc_colmap.mapping.splat_map import record_files
from sgloc_colmap.submaps import (
    SubmapConf,
    add_arguments,
    alike_membership,
    assign_to_cubes,
    assign_to_submaps,
    build_submaps,
    camera_extent,
    cube_membership,
    heading_angles,
    load_submaps,
    make_submap_conf,
    run_from_args,
    sample_poses,
    sample_positions,
    sample_submap_views,
    viewing_direction,
)
from sgloc_colmap.submaps.build import in_view
from sgloc_colmap.submaps.storage import SUBMAPS_DIR, SUBMAPS_JSON

from .scenes.corridor import FOCAL, HEIGHT, WIDTH, camera_pose, corridor, make_map


def test_sampling_spacing_and_coverage() -> None:
    rng = np.random.default_rng(1)
    centres = np.cumsum(rng.normal(0, 0.1, (300, 3)), axis=0)
    interval = 0.5
    kept = sample_positions(centres, interval)
    assert kept[0] == 0 and np.all(np.diff(kept) > 0)
    gaps = np.linalg.norm(centres[kept][:, None] - centres[kept][None], axis=-1)
    assert gaps[~np.eye(len(kept), dtype=bool)].min() >= interval  # pairwise at least one interval apart
    nearest = np.linalg.norm(centres[:, None] - centres[kept][None], axis=-1).min(axis=1)
    assert nearest.max() < interval  # every pose within one interval of a sample
    # Cubes of side >= 2 intervals therefore hold every pose.
    assert np.all(assign_to_cubes(centres, centres[kept], 2 * interval) >= 0)
    assert camera_extent(centres) == pytest.approx(np.linalg.norm(centres.max(0) - centres.min(0)))


def test_cube_membership_and_ties() -> None:
    centres = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    points = np.array([[0.5, 0, 0], [0.45, 0.49, -0.5], [0.2, 0, 0], [0.9, 0, 0], [0.0, 0.51, 0], [3.0, 0, 0]])
    inside = cube_membership(points, centres, side=1.0)
    np.testing.assert_array_equal(inside, [[1, 1], [1, 0], [1, 0], [0, 1], [0, 0], [0, 0]])
    # On faces a point is inside; with two cubes the nearest centre wins (exact tie: the first).
    np.testing.assert_array_equal(assign_to_cubes(points, centres, 1.0), [0, 0, 0, 1, -1, -1])
    np.testing.assert_array_equal(assign_to_cubes(np.array([[0.55, 0, 0]]), centres, 1.2), [1])


def headings(yaws_degrees: list[float]) -> np.ndarray:
    """[N, 3] viewing directions of :func:`camera_pose` cameras turned by these yaws."""
    return np.array([viewing_direction(camera_pose(0.0, np.radians(yaw))) for yaw in yaws_degrees])


def test_heading_sampling() -> None:
    directions = headings([0, 30, 90, 180, 200, 70])
    np.testing.assert_allclose(heading_angles(directions[:1], directions), [[0, 30, 90, 180, 160, 70]], atol=1e-6)
    centres = np.zeros((6, 3))
    # At one place: 30 is within 60 degrees of 0, 200 of 180, 70 of 90; 90 and 180 are new headings.
    np.testing.assert_array_equal(sample_poses(centres, directions, 0.5, 60.0), [0, 2, 3])
    np.testing.assert_array_equal(sample_poses(centres, directions, 0.5, None), [0])
    # Far enough apart, a pose is kept whatever its heading.
    centres[1] = [0.6, 0.0, 0.0]
    np.testing.assert_array_equal(sample_poses(centres, directions, 0.5, 60.0), [0, 1, 2, 3])
    # A random walk: every pose has a kept one both within the interval and within the heading interval.
    rng = np.random.default_rng(2)
    centres = np.cumsum(rng.normal(0, 0.1, (200, 3)), axis=0)
    directions = headings(list(np.cumsum(rng.normal(0, 15, 200))))
    kept = sample_poses(centres, directions, 0.5, 45.0)
    near = np.linalg.norm(centres[:, None] - centres[kept][None], axis=-1) < 0.5
    assert np.all((near & (heading_angles(directions, directions[kept]) < 45.0)).any(axis=1))
    assert len(kept) > len(sample_positions(centres, 0.5))


def test_submap_views_from_the_poses_alone() -> None:
    """What a build plans before training: the views sampled as `sgloc submaps` samples them, from poses alone; cameras
    all at one place need an explicit interval, said with the file they come from."""
    poses = np.array([camera_pose(x, yaw) for x, yaw in [(0, 0), (0.2, 0), (1.0, 0), (1.1, np.pi), (2.5, 0)]])
    chosen, interval = sample_submap_views(poses, make_submap_conf({"interval": 0.5}), Path("sparse"))
    np.testing.assert_array_equal(chosen, [0, 2, 3, 4])  # 0.2 m from the first; 1.1 m looks the other way
    assert interval == 0.5
    centres = np.array([[x, 0.0, 0.0] for x in (0, 0.2, 1.0, 1.1, 2.5)])
    directions = np.array([viewing_direction(pose) for pose in poses])
    np.testing.assert_array_equal(chosen, sample_poses(centres, directions, 0.5, 60.0))
    _, interval = sample_submap_views(poses, make_submap_conf(), Path("sparse"))
    assert interval == pytest.approx(camera_extent(centres) / 8)
    with pytest.raises(InputError, match=r"sparse: all mapping cameras are at one place.*--interval"):
        sample_submap_views(poses[[0, 0, 0]], make_submap_conf(), Path("sparse"))


def test_assign_to_submaps_and_alike() -> None:
    submap_centres = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [5.0, 0, 0]])
    submap_directions = headings([0, 90, 180, 0])
    points = np.array([[0.0, 0, 0], [0.15, 0, 0], [0.2, 0, 0], [9.0, 0, 0]])
    directions = headings([80, 170, 0, 0])
    # Nearest heading among the cubes that hold the centre (the cube at x = 5 is not one of them); -1 in none.
    np.testing.assert_array_equal(assign_to_submaps(points, directions, submap_centres, submap_directions, 1.0),
                                  [1, 2, 0, -1])
    # Equal headings: the nearest centre wins.
    twins = np.array([[0.0, 0, 0], [0.3, 0, 0]])
    np.testing.assert_array_equal(assign_to_submaps(np.array([[0.2, 0, 0]]), headings([10]), twins,
                                                    headings([0, 0]), 1.0), [1])
    alike = alike_membership(points, directions, submap_centres, submap_directions, 1.0, 90.0)
    np.testing.assert_array_equal(alike, [[1, 1, 0, 0], [0, 1, 1, 0], [1, 1, 0, 0], [0, 0, 0, 0]])
    np.testing.assert_array_equal(alike_membership(points, directions, submap_centres, submap_directions, 1.0, None),
                                  cube_membership(points, submap_centres, 1.0))


def test_frustum_filter(corridor_map: Path) -> None:
    camera = pycolmap.Camera(model="PINHOLE", width=WIDTH, height=HEIGHT,
                             params=[FOCAL, FOCAL, WIDTH / 2, HEIGHT / 2])
    pose = camera_pose(0.0)
    points = np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [0.7, 1.0, 0.0], [0.0, 1.0, 0.5]])  # ahead, behind, side
    seen, cam = in_view(points, pose, camera)
    np.testing.assert_array_equal(seen, [True, False, False, False])
    np.testing.assert_allclose(cam[0], [0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_array_equal(in_view(points, pose, camera, margin=0.5)[0], [True, False, True, True])
    conf = {"interval": 1.0, "side": 2.0, "context": 3.0, "max_points": 5000, "frustum_margin": 0.0,
            "min_visible_fraction": 0.2}
    filtered = build_submaps(corridor_map, conf)
    unfiltered = build_submaps(corridor_map, {**conf, "frustum_margin": None})
    xyz, _, ids = corridor(np.random.default_rng(0))
    for a, b in zip(filtered, unfiltered):
        assert {i.instance_id for i in a.instances} <= {i.instance_id for i in b.instances}
        view = camera_pose(a.center[0])
        for inst in a.instances:
            assert in_view(inst.points.astype(np.float64), view, camera)[0].all()  # only the Gaussians it sees
            rows = cube_membership(xyz, a.center[None], 3.0)[:, 0] & (ids == inst.instance_id)
            assert inst.num_gaussians >= 0.2 * rows.sum()
    # The camera at x = -4 sees all of box 1 (x -4.5..-4.15), 23 % of box 2 (x -3.5..-2.9) and of the wall in the
    # context cube: with a 30 % minimum, only box 1 stays.
    assert {i.instance_id for i in filtered[0].instances} == {1, 2, 11}
    assert [i.instance_id for i in build_submaps(corridor_map, {**conf, "min_visible_fraction": 0.3})[0].instances] \
        == [1]
    red = next(i for i in filtered[0].instances if i.instance_id == 1)
    assert red.num_gaussians == 900 and len(next(i for i in filtered[0].instances if i.instance_id == 2).points) \
        == 210


def test_heading_aware_submaps(tmp_path: Path) -> None:
    # Two views per place, facing the boxes (+y) and facing away (-y): a submap each, unless sampled by position.
    map_dir = make_map(tmp_path, np.repeat([-1.0, 0.0, 1.0], 2), yaws=np.tile([0.0, np.pi], 3))
    assert len(build_submaps(map_dir, {"interval": 0.9, "heading_interval": None})) == 3
    submaps = build_submaps(map_dir, {"interval": 0.9})
    assert len(submaps) == 6
    for submap in submaps:
        facing = submap.direction[1] > 0.99
        assert facing or submap.direction[1] < -0.99
        assert bool(submap.instances) == facing  # facing away, the camera sees no instance
    assert json.loads((map_dir / SUBMAPS_DIR / SUBMAPS_JSON).read_text())["configuration"]["heading_interval"] == 60.0


def test_build_submaps_instances(corridor_map: Path) -> None:
    submaps = build_submaps(corridor_map, {"interval": 1.0, "side": 2.0, "context": 3.0, "max_points": 32,
                                           "frustum_margin": None})
    centres = np.array([s.center for s in submaps])
    np.testing.assert_allclose(centres[:, 0], np.arange(-4.0, 4.5, 1.0), atol=1e-9)  # every other view (0.5 m)
    assert all(s.side == 2.0 and s.context == 3.0 for s in submaps)
    xyz, rgb, ids = corridor(np.random.default_rng(0))
    xyz = xyz.astype(np.float32).astype(np.float64)  # as the map stores them (wall points lie on cube faces)
    for submap in submaps:
        in_context = cube_membership(xyz, submap.center[None], 3.0)[:, 0]
        expected = {int(i) for i in np.unique(ids[in_context])}
        kept = {inst.instance_id for inst in submap.instances}
        assert kept <= expected and len(expected - kept) <= 2  # only slivers below min_instance_gaussians go
        assert not submap.contains(xyz).any()  # the region cube (side 2) reaches no box (at y >= 1)
        for inst in submap.instances:
            assert 0 < len(inst.points) <= 32 and inst.points.shape == inst.colors.shape == (len(inst.points), 3)
            assert cube_membership(inst.points, submap.center[None], 3.0).all()
            inside = in_context & (ids == inst.instance_id)
            assert inst.num_gaussians == inside.sum()
            np.testing.assert_allclose(inst.mean_color, rgb[inside].mean(0), atol=1e-4)  # float32 SH round trip
            world = xyz[inside].mean(0)
            camera_frame = submap.cam_from_world[:3, :3] @ world + submap.cam_from_world[:3, 3]
            np.testing.assert_allclose(inst.centroid, camera_frame, atol=1e-4)
    # Submap 0 (x = -4) sees the first boxes in front of it: the centroid is ahead (z > 0), to the left/right by x.
    red = next(inst for inst in submaps[0].instances if inst.instance_id == 1)
    assert red.centroid[2] == pytest.approx(1.1, abs=0.05) and red.centroid[0] < 0


def test_storage_round_trip(corridor_map: Path) -> None:
    built = build_submaps(corridor_map, SubmapConf(interval=2.0, side=4.0))
    loaded = load_submaps(corridor_map)
    assert [s.id for s in loaded] == list(range(len(built))) and len(loaded) == 5
    for a, b in zip(built, loaded):
        assert a.image_name == b.image_name and a.side == b.side
        np.testing.assert_allclose(a.cam_from_world, b.cam_from_world, atol=1e-9)
        assert [i.instance_id for i in a.instances] == [i.instance_id for i in b.instances]
        for ia, ib in zip(a.instances, b.instances):
            np.testing.assert_array_equal(ia.points, ib.points)
            np.testing.assert_array_equal(ia.colors, ib.colors)
            assert ia.num_gaussians == ib.num_gaussians
            np.testing.assert_allclose(ia.centroid, ib.centroid)
    info = json.loads((corridor_map / SUBMAPS_DIR / SUBMAPS_JSON).read_text())
    assert info["interval"] == 2.0 and info["side"] == 4.0 and info["configuration"]["max_points"] == 128


def test_default_sizes_from_extent(corridor_map: Path) -> None:
    submaps = build_submaps(corridor_map)
    info = json.loads((corridor_map / SUBMAPS_DIR / SUBMAPS_JSON).read_text())
    assert info["camera_extent"] == pytest.approx(8.0)
    assert info["interval"] == pytest.approx(1.0) and info["side"] == pytest.approx(3.0)
    # The cameras see boxes 1.0-1.2 m away in front of a wall at 1.4 m.
    assert 1.0 < info["median_view_depth"] < 1.4
    assert info["context"] == pytest.approx(max(3.0, 2 * info["median_view_depth"]))
    assert len(submaps) == 9 and submaps[0].context == info["context"]
    wide = build_submaps(corridor_map, {"context_depths": 4.0})
    assert wide[0].context == pytest.approx(4 * info["median_view_depth"])


def test_cli(corridor_map: Path) -> None:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    submaps = run_from_args(parser.parse_args([str(corridor_map), "--interval", "4", "--side", "8.5",
                                               "--context", "9"]))
    assert len(submaps) == 3 and submaps[1].side == 8.5 and submaps[1].context == 9.0
    run_from_args(parser.parse_args([str(corridor_map), "--heading-interval", "-1", "--frustum-margin", "-1"]))
    configuration = json.loads((corridor_map / SUBMAPS_DIR / SUBMAPS_JSON).read_text())["configuration"]
    assert configuration["heading_interval"] is None and configuration["frustum_margin"] is None
    run_from_args(parser.parse_args([str(corridor_map), "--heading-interval", "45", "--frustum-margin", "0.5"]))
    configuration = json.loads((corridor_map / SUBMAPS_DIR / SUBMAPS_JSON).read_text())["configuration"]
    assert configuration["heading_interval"] == 45.0 and configuration["frustum_margin"] == 0.5


def test_bad_input(tmp_path: Path, corridor_map: Path, caplog: pytest.LogCaptureFixture) -> None:
    with pytest.raises(InputError, match="not a map directory"):
        build_submaps(tmp_path)
    with pytest.raises(InputError, match="not a map directory"):
        load_submaps(tmp_path)
    with pytest.raises(InputError, match="unknown submap option"):
        make_submap_conf({"spacing": 1.0})
    with pytest.raises(InputError, match="interval must be > 0"):
        make_submap_conf(interval=-1.0)
    with pytest.raises(InputError, match="heading_interval must be in"):
        make_submap_conf(heading_interval=0.0)
    with pytest.raises(InputError, match="min_visible_fraction"):
        make_submap_conf(min_visible_fraction=1.5)
    # A map without instances: empty submaps, said clearly.
    bare = make_map(tmp_path / "bare", np.array([-1.0, 0.0, 1.0]), with_instances=False)
    submaps = build_submaps(bare, {"interval": 0.9})
    assert len(submaps) == 3 and all(not s.instances for s in submaps)
    assert "no Gaussians with an instance" in caplog.text
    # A truncated point file is detected.
    points = corridor_map / SUBMAPS_DIR / "points.npz"
    build_submaps(corridor_map, {"interval": 2.0})
    np.savez(points, offsets=np.zeros(1, np.int64), xyz=np.zeros((0, 3)), rgb=np.zeros((0, 3)))
    with pytest.raises(InputError, match="points.npz: .* bytes where the map's map.json records"):
        load_submaps(corridor_map)
    record_files(corridor_map, [f"{SUBMAPS_DIR}/points.npz"])  # its digest matches: the content check finds it
    with pytest.raises(InputError, match="do not match"):
        load_submaps(corridor_map)
