"""``sgloc track`` and the Tracker on the textured room: a rendered trajectory tracked against the map, a jump in
the sequence, frames of another scene, resume after an interrupt, a missing frame; ``sgloc view`` of a tracked
sequence and of a large results file."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pycolmap
import pytest

import sgloc_colmap.track as track_module
from sgloc_colmap.errors import InputError
from sgloc_colmap.evaluate import pose_errors
from sgloc_colmap.io import parse_poses, read_logs, rigid_from_matrix, write_image, write_logs, write_poses
from sgloc_colmap.localization.localizer import Localizer
from sgloc_colmap.localization.records import PoseCandidate
from sgloc_colmap.localization.tracker import LOST, RELOCALIZED, STEPS, TRACKED, Tracker, make_track_conf
from sgloc_colmap.mapping import SplatMap
from sgloc_colmap.submaps import build_submaps
from sgloc_colmap.threads import limit_threads

from .scenes.room import INTRINSICS, NUM_VIEWS, build_map, camera, query
from .test_faults import finish, kill_after_saves, saved, start

CONF = {"execution": {"num_threads": 1}}  # one thread: the tests' cores are shared
GOOD_M, GOOD_DEG = 0.01, 0.3  # the room's frames are renders of the map's own splats: a right pose is this close


@pytest.fixture(autouse=True)
def one_thread():
    with limit_threads(1, 1):
        yield


@pytest.fixture(autouse=True)
def mapping_views_as_candidates(monkeypatch):
    """Retrieval's candidates: every mapping view's pose (the room has six), without its networks, which take
    longer to load than these tests take to run; the filter and the refinement choose among them as ever (also
    where the room's few submaps would make every submap a candidate)."""

    def coarse_candidates(self, image, camera):
        views = sorted(self.map.reference.images.values(), key=lambda im: im.name)
        return ([PoseCandidate(im.cam_from_world(), "global", score=0.0) for im in views],
                {"method": "global", "reason": None, "timings": {}})

    monkeypatch.setattr(Localizer, "coarse_candidates", coarse_candidates)
    monkeypatch.setattr(Localizer, "takes_every_submap", property(lambda self: False))


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> dict:
    """The room's map with its mapping views as source images and submaps (what the global localizer needs), and
    the same room with other textures (another scene seen from the same poses)."""
    root = tmp_path_factory.mktemp("track")
    with limit_threads(1, 1):
        map_dir = build_map(root / "map")
        splat_map = SplatMap.load(map_dir)
        for i in range(NUM_VIEWS):
            write_image(root / "views" / f"view_{i:02d}.png", query(splat_map, i)[0])
        info = json.loads((map_dir / "map.json").read_text())
        info["source"]["images"] = str(root / "views")
        (map_dir / "map.json").write_text(json.dumps(info))
        build_submaps(map_dir, {"interval": 0.3})
        other = SplatMap.load(build_map(root / "other", seed=1))
    return {"root": root, "map": map_dir, "splat_map": splat_map, "other": other}


@pytest.fixture(scope="module")
def tracker(room) -> Tracker:
    return Tracker(room["map"], CONF)


def trajectory(count: int, first: float = 0.2, last: float = 4.8) -> np.ndarray:
    """Fractional view positions of a sweep along the mapping views."""
    return np.linspace(first, last, count)


def errors(out, gt: np.ndarray) -> tuple[float, float]:
    return pose_errors(out.cam_from_world, rigid_from_matrix(gt))


def run(tracker: Tracker, frames: list[tuple[np.ndarray, np.ndarray | None]]) -> list:
    tracker.reset()
    with limit_threads(1, 1):
        return [tracker.track(image, camera()) for image, _ in frames]


def test_a_rendered_trajectory_is_tracked_close_to_the_truth(room, tracker):
    frames = [query(room["splat_map"], p) for p in trajectory(30)]
    outs = run(tracker, frames)
    assert [o.mode for o in outs] == [RELOCALIZED] + [TRACKED] * 29
    assert outs[0].tracking is None and outs[0].retrieval["method"] == "global"  # no prior: the global localizer
    for out, (_, gt) in zip(outs, frames):
        t, r = errors(out, gt)
        assert out.success and out.reason is None and t < GOOD_M and r < GOOD_DEG, (t, r)
        assert set(STEPS) <= set(out.timings) and out.timings["total"] > 0
    tracked = outs[5]
    assert tracked.retrieval["method"] == "tracking" and tracked.timings["relocalization"] == 0.0
    assert tracked.timings["render"] > 0 and tracked.timings["track"] > 0 and tracked.timings["pnp"] > 0
    assert tracked.tracking["flow"] and tracked.tracking["reason"] is None
    assert tracked.num_inliers >= tracker.track_conf.min_inliers
    assert tracked.best.refined is not None and tracked.best.source == "prediction"
    # constant velocity: the prediction of a frame is the last move repeated
    assert errors(type(tracked)(**{**tracked.__dict__, "cam_from_world": rigid_from_matrix(
        tracked.tracking["prediction"])}), frames[5][1])[0] < 0.05


def test_a_jump_is_relocalized(room):
    """30 frames dropped from a sweep: the camera jumps further than the motion model allows (bounds sized to the
    room's slow sweep: the whole sweep moves less than the defaults allow for one frame)."""
    positions = trajectory(60)
    positions = np.concatenate([positions[:20], positions[50:]])
    frames = [query(room["splat_map"], p) for p in positions]
    outs = run(Tracker(room["map"], CONF, {"max_translation": 0.05, "max_rotation": 2.0}), frames)
    for out, (_, gt) in zip(outs, frames):
        t, r = errors(out, gt)
        assert out.success and t < GOOD_M and r < GOOD_DEG, (out.mode, out.reason, t, r)
    assert [o.mode for o in outs[:20]] == [RELOCALIZED] + [TRACKED] * 19
    after = outs[20]
    assert after.mode == RELOCALIZED and "tracking failed: a jump" in after.reason, after.reason
    assert [o.mode for o in outs[21:]] == [TRACKED] * (len(outs) - 21)


def test_frames_of_another_scene_get_no_pose(room, tracker):
    rng = np.random.default_rng(0)
    positions = trajectory(24)
    real = [query(room["splat_map"], p) for p in positions]
    noise = [(rng.random(real[0][0].shape).astype(np.float32), None) for _ in range(2)]
    other = [(query(room["other"], p)[0], None) for p in positions[10:13]]  # the same poses, other textures
    frames = real[:10] + noise + other + real[10:]
    outs = run(tracker, frames)
    inserted = outs[10:15]
    for out in inserted:
        assert not out.success and out.mode == LOST and out.reason, out.reason
    assert "tracking failed" in inserted[0].reason
    for out, (_, gt) in [*zip(outs[:10], real[:10]), *zip(outs[15:], real[10:])]:
        t, r = errors(out, gt)
        assert out.success and t < GOOD_M and r < GOOD_DEG, (out.mode, out.reason, t, r)
    assert outs[15].mode == RELOCALIZED and outs[16].mode == TRACKED  # back on the map: global, then tracking


def test_track_conf_is_checked():
    assert make_track_conf({"rounds": 2}).rounds == 2
    with pytest.raises(InputError, match="motion"):
        make_track_conf({"motion": "spline"})
    with pytest.raises(InputError, match="unknown track option"):
        make_track_conf({"round": 2})


# --- sgloc track -----------------------------------------------------------------------------------------------
def write_sequence(room: dict, folder: Path, positions: np.ndarray, missing: tuple[int, ...] = ()) -> dict:
    """Frames ``frame_XXX.png`` rendered at ``positions`` (those of ``missing`` listed but not written), their query
    list and ground truth."""
    names, gt = [], {}
    for i, position in enumerate(positions):
        name = f"seq/frame_{i:03d}.png"
        image, gt[name] = query(room["splat_map"], position)
        if i not in missing:
            write_image(folder / "images" / name, image)
        names.append(name)
    queries = folder / "queries.txt"
    queries.write_text("".join(f"{name} {INTRINSICS}\n" for name in names))
    return {"images": folder / "images", "queries": queries, "names": names, "gt": gt}


def test_track_writes_hloc_results_and_skips_a_missing_frame(room, tmp_path):
    seq = write_sequence(room, tmp_path, trajectory(10), missing=(4,))
    results = tmp_path / "results.txt"
    logs = track_module.main(room["map"], seq["queries"], seq["images"], results, CONF, {"max_side": 128})
    poses = parse_poses(results)
    assert sorted(poses) == sorted(n.split("/")[-1] for i, n in enumerate(seq["names"]) if i != 4)
    stored = read_logs(results)
    assert stored["track"]["max_side"] == 128 and stored["conf"]["execution"]["num_threads"] == 1
    entries = stored["loc"]
    assert list(entries) == seq["names"]
    assert len({tuple(e) for e in entries.values()}) == 1  # every entry has the same keys
    missing = entries["seq/frame_004.png"]
    assert not missing["success"] and "frame_004.png" in missing["reason"] and missing["mode"] == LOST
    assert [entries[n]["mode"] for n in seq["names"][:4]] == [RELOCALIZED, TRACKED, TRACKED, TRACKED]
    assert entries["seq/frame_005.png"]["mode"] == TRACKED  # a missing frame is no jump
    # tracked at 128 px from the relocalized frame's matches, found at the localizer's 160 px
    assert entries["seq/frame_001.png"]["tracking"]["flow"]
    for name, pose in poses.items():
        t, r = pose_errors(pose, rigid_from_matrix(seq["gt"][f"seq/{name}"]))
        assert t < GOOD_M and r < GOOD_DEG
    assert entries["seq/frame_005.png"]["PnP_ret"]["num_inliers"] > 0
    assert {"load", *STEPS, "total"} <= set(entries["seq/frame_005.png"]["timings"])
    assert logs["loc"].keys() == entries.keys()


def test_resume_after_an_interrupt_starts_with_a_global_localization(room, tmp_path, monkeypatch):
    seq = write_sequence(room, tmp_path, trajectory(10))
    results = tmp_path / "results.txt"
    real, calls = Tracker.track, []

    def interrupted(self, image, camera):
        if len(calls) == 6:
            raise KeyboardInterrupt
        calls.append(1)
        return real(self, image, camera)

    monkeypatch.setattr(Tracker, "track", interrupted)
    with pytest.raises(KeyboardInterrupt):
        track_module.main(room["map"], seq["queries"], seq["images"], results, CONF)
    assert len(parse_poses(results)) == 6  # saved on the way out
    monkeypatch.setattr(Tracker, "track", real)
    # a frame in the middle not saved (as after a save cut short): done again, and the frame after the gap too
    # starts from a global localization, not from the pose before the gap
    poses, logs = parse_poses(results), read_logs(results)
    del poses["frame_002.png"], logs["loc"]["seq/frame_002.png"]
    write_poses(results, poses)
    write_logs(results, logs)
    entries = track_module.main(room["map"], seq["queries"], seq["images"], results, CONF, resume=True)["loc"]
    assert len(parse_poses(results)) == 10
    for name in ("seq/frame_002.png", "seq/frame_006.png"):
        assert entries[name]["mode"] == RELOCALIZED and entries[name]["tracking"] is None, name
    assert [entries[f"seq/frame_{i:03d}.png"]["mode"] for i in (7, 8, 9)] == [TRACKED] * 3


def test_bad_input_is_refused_before_the_map_is_loaded(room, tmp_path, monkeypatch):
    seq = write_sequence(room, tmp_path, trajectory(2))
    monkeypatch.setattr(track_module, "Tracker", lambda *a, **k: pytest.fail("the map was loaded"))
    with pytest.raises(InputError, match="query image folder not found"):
        track_module.main(room["map"], seq["queries"], tmp_path / "nowhere", tmp_path / "r.txt")
    with pytest.raises(InputError, match="not a map directory"):
        track_module.main(tmp_path, seq["queries"], seq["images"], tmp_path / "r.txt")
    with pytest.raises(InputError, match="unknown track option"):
        track_module.main(room["map"], seq["queries"], seq["images"], tmp_path / "r.txt", track={"round": 1})


def test_cli_splits_the_track_fields_from_the_localizers(monkeypatch, tmp_path):
    from sgloc_colmap.cli import main as cli_main

    seen = {}
    monkeypatch.setattr(track_module, "main", lambda *args, **kwargs: seen.update(args=args, kwargs=kwargs))
    assert cli_main(["track", "--map", "m", "--queries", "q.txt", "--images", "i", "--results", "r.txt",
                     "--set", "max_side=320", "--set", "track.rounds=2", "--resume"]) == 0
    _, _, _, _, conf, track = seen["args"]
    assert conf == {"max_side": 320} and track == {"rounds": 2} and seen["kwargs"]["resume"]


# --- sgloc view ------------------------------------------------------------------------------------------------
def test_view_draws_a_tracked_sequence_as_trajectories(room, tmp_path):
    from sgloc_colmap.viewer import serve

    seq = write_sequence(room, tmp_path, trajectory(8))
    results = tmp_path / "results.txt"
    track_module.main(room["map"], seq["queries"], seq["images"], results, CONF)
    gt = pycolmap.Reconstruction()
    gt.add_camera_with_trivial_rig(camera())
    for i, name in enumerate(seq["names"], start=1):
        gt.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=i),
                                        rigid_from_matrix(seq["gt"][name]))
    (tmp_path / "gt").mkdir()
    gt.write_text(tmp_path / "gt")
    server = serve(room["map"], results, tmp_path / "gt", port=0)
    try:
        estimate = server.scene.get_handle_by_name("/trajectory/estimate")
        truth = server.scene.get_handle_by_name("/trajectory/gt")
        # consecutive camera centres, in the sequence's order
        centres = np.array([-seq["gt"][n][:3, :3].T @ seq["gt"][n][:3, 3] for n in seq["names"]])
        assert truth.points.shape == (7, 2, 3) and estimate.points.shape == (7, 2, 3)
        np.testing.assert_allclose(truth.points[:, 0], centres[:-1], atol=1e-5)
        np.testing.assert_allclose(truth.points[:, 1], centres[1:], atol=1e-5)
        np.testing.assert_allclose(estimate.points.reshape(-1, 3), truth.points.reshape(-1, 3), atol=0.01)
    finally:
        server.stop()


def test_view_of_a_thousand_queries_is_batched(room, tmp_path):
    """1000 estimates: the worst ones frustums of their own, the others one set of frustum lines and one node of
    clickable axes, not a node each."""
    from sgloc_colmap.viewer import MAX_FRUSTUMS, serve

    names = [f"frame_{i:04d}.png" for i in range(1000)]
    poses, gt = {}, pycolmap.Reconstruction()
    gt.add_camera_with_trivial_rig(camera())
    for i, name in enumerate(names):
        angle = 2 * math.pi * i / len(names)
        truth = np.eye(4)
        truth[:3, 3] = [math.cos(angle), 0.0, math.sin(angle)]
        estimate = truth.copy()
        estimate[0, 3] += 0.001 * (i % 7)
        poses[name] = rigid_from_matrix(estimate)
        gt.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=i + 1),
                                        rigid_from_matrix(truth))
    results = tmp_path / "results.txt"
    write_poses(results, poses)
    (tmp_path / "gt").mkdir()
    gt.write_text(tmp_path / "gt")
    server = serve(room["map"], results, tmp_path / "gt", port=0)
    try:
        scene = server.scene
        rest = 1000 - MAX_FRUSTUMS
        for k in range(MAX_FRUSTUMS):
            assert type(scene.get_handle_by_name(f"/queries/{k}/estimate")).__name__ == "CameraFrustumHandle"
        assert scene.get_handle_by_name(f"/queries/{MAX_FRUSTUMS}/estimate") is None
        assert scene.get_handle_by_name("/queries/batched/estimates").points.shape == (rest * 8, 2, 3)
        assert scene.get_handle_by_name("/queries/batched/gt").points.shape == (rest * 8, 2, 3)
        assert scene.get_handle_by_name("/queries/batched/centres").batched_positions.shape == (rest, 3)
        errors = scene.get_handle_by_name("/queries/errors").points
        assert errors.shape == (1000, 2, 3)
        np.testing.assert_allclose(np.linalg.norm(errors[:, 0] - errors[:, 1], axis=1).max(), 0.006, atol=1e-5)
        assert scene.get_handle_by_name("/trajectory") is None  # no logs: not a tracked sequence
    finally:
        server.stop()


TRACK = """
    import sys
    from sgloc_colmap import track
    from sgloc_colmap.localization.localizer import Localizer
    from sgloc_colmap.localization.records import PoseCandidate
    from sgloc_colmap.threads import limit_threads

    def coarse_candidates(self, image, camera):  # as the module's fixture: the mapping views, no networks
        views = sorted(self.map.reference.images.values(), key=lambda im: im.name)
        return ([PoseCandidate(im.cam_from_world(), "global", score=0.0) for im in views],
                {"method": "global", "reason": None, "timings": {}})

    Localizer.coarse_candidates = coarse_candidates
    Localizer.takes_every_submap = property(lambda self: False)
    with limit_threads(1, 1):
        track.main(sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4], {"execution": {"num_threads": 1}},
                   resume=sys.argv[5] == "resume", save_every=0)
"""


@pytest.mark.slow  # four tracking processes
def test_kill_9_mid_sequence_then_resume(room, tmp_path):
    """kill -9 after 2 and 5 saved frames, then --resume: every frame once in the results and logs, the saved
    frames kept as they were, the first frame after each kill localized globally, never from a stale pose."""
    seq = write_sequence(room, tmp_path, trajectory(10))
    results = tmp_path / "results.txt"
    kept: dict[str, dict] = {}
    for kill_at in (2, 5):
        logs = kill_after_saves(start(TRACK, room["map"], seq["queries"], seq["images"], results, "resume"),
                                results, kill_at)
        kept.update({name: entry for name, entry in logs.items() if name not in kept})
    code, out = finish(start(TRACK, room["map"], seq["queries"], seq["images"], results, "resume"))
    assert code == 0, out
    poses, logs = saved(results)
    assert sorted(logs) == seq["names"] and len(poses) == len(seq["names"])
    for name, entry in kept.items():  # localized once: the saved entry is the first run's
        assert logs[name]["timings"] == entry["timings"]
    resumed_at = seq["names"][len(kept)]
    assert logs[resumed_at]["mode"] == RELOCALIZED and logs[resumed_at]["tracking"] is None
    for name in seq["names"]:
        assert pose_errors(rigid_from_matrix(seq["gt"][name]), poses[name.split("/")[-1]])[0] < GOOD_M, name
