"""``sgloc view``: the scene through viser's server API, the page in a real headless browser (system Chromium),
a busy port, Ctrl-C.

``SGLOC_VIEWER_SCREENSHOT=1 pytest tests/test_viewer.py`` also writes the browser's screenshot to
docs/images/viewer.png (the README's picture).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pycolmap
import pytest
import torch

import sgloc_colmap.localize_sfm as localize_sfm
import sgloc_colmap.viewer as viewer
from sgloc_colmap.errors import InputError
from sgloc_colmap.io import rigid_from_matrix, write_image, write_pairs
from sgloc_colmap.mapping import SplatMap
from sgloc_colmap.mapping.gaussians import sh_to_rgb0
from sgloc_colmap.mapping.instances import instance_table
from sgloc_colmap.mapping.ply import params_from_fields, read_ply, write_ply
from sgloc_colmap.mapping.splat_map import record_files
from sgloc_colmap.submaps import build_submaps, load_submaps
from sgloc_colmap.threads import limit_threads
from sgloc_colmap.viewer import serve

from .scenes.room import HEIGHT, NUM_VIEWS, WIDTH, build_map, camera, query

QUERIES = {"seq-a/q0.png": 1.5, "seq-a/q1.png": 3.5}
INTRINSICS = f"PINHOLE {WIDTH} {HEIGHT} 130.0 130.0 {WIDTH / 2} {HEIGHT / 2}"
CHROMIUM, CHROMEDRIVER = shutil.which("chromium") or "/usr/bin/chromium", "/usr/bin/chromedriver"
SCREENSHOT = Path(__file__).resolve().parents[1] / "docs" / "images" / "viewer.png"
MIN_DRAWN = 0.3  # fraction of the canvas the room's splats cover from the initial camera (about 0.6 when drawn)


def add_instances(map_dir: Path) -> int:
    """Label the room's three planes (back wall, left wall, floor: equal thirds of its Gaussians) as instances
    1, 2, 3 in the map's splats and instance table; returns the number of Gaussians."""
    params, _, confidence = params_from_fields(read_ply(map_dir / "splats.ply"), map_dir / "splats.ply")
    n = len(params["means"])
    ids = torch.arange(n) // (n // 3) + 1
    write_ply(map_dir / "splats.ply", params, ids, confidence)
    table = instance_table(params["means"], sh_to_rgb0(params["sh0"][:, 0]), ids)
    (map_dir / "instances.json").write_text(json.dumps(table))
    record_files(map_dir, ["splats.ply", "instances.json"])  # the manifest's digests of the files rewritten
    return n


def add_source(splat_map: SplatMap, folder: Path) -> None:
    """The COLMAP project the map was built from, recorded in map.json: the reference views with a subset of the
    Gaussian centres as 3D points (``folder/sfm``) and the views rendered as its images (``folder/images``)."""
    for i in range(NUM_VIEWS):
        write_image(folder / "images" / f"view_{i:02d}.png", query(splat_map, i)[0])
    model = pycolmap.Reconstruction(splat_map.reference)
    means, colours = splat_map.splats.means.numpy(), (splat_map.colors().numpy() * 255).astype(np.uint8)
    for i in range(0, len(means), 20):
        model.add_point3D(means[i].astype(np.float64), pycolmap.Track(), colours[i])
    (folder / "sfm").mkdir(parents=True)
    model.write_text(folder / "sfm")
    info = json.loads((splat_map.path / "map.json").read_text())
    info["source"] = {"colmap": str(folder / "sfm"), "images": str(folder / "images")}
    (splat_map.path / "map.json").write_text(json.dumps(info))


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> dict:
    """The room with instances, COLMAP points and submaps; two queries localized (coarse only) plus one missing
    image; their ground-truth model."""
    root = tmp_path_factory.mktemp("viewer")
    with limit_threads(1, 1):
        map_dir = build_map(root / "map")
        num_gaussians = add_instances(map_dir)
        splat_map = SplatMap.load(map_dir)
        add_source(splat_map, root / "project")
        build_submaps(map_dir, {"interval": 0.3})
        gt = pycolmap.Reconstruction()
        gt.add_camera_with_trivial_rig(camera())
        for i, (name, position) in enumerate(QUERIES.items(), start=1):
            image, pose = query(splat_map, position)
            write_image(root / "images" / name, image)
            gt.add_image_with_trivial_frame(pycolmap.Image(name=name, keypoints=np.zeros((0, 2)), camera_id=1,
                                                           image_id=i), rigid_from_matrix(pose))
        (root / "gt").mkdir()
        gt.write_text(root / "gt")
        queries = root / "queries.txt"
        queries.write_text("".join(f"{name} {INTRINSICS}\n" for name in [*QUERIES, "seq-a/missing.png"]))
        pairs = root / "pairs.txt"
        write_pairs(pairs, [(name, f"view_{round(p + d):02d}.png") for name, p in QUERIES.items() for d in (0.4, -0.6)]
                    + [("seq-a/missing.png", "view_00.png")])
        results = root / "results.txt"
        localize_sfm.main(map_dir, queries, pairs, None, None, results, images=root / "images", refine="none")
    return {"root": root, "map": map_dir, "results": results, "gt": root / "gt", "queries": queries,
            "images": root / "images", "num_gaussians": num_gaussians}


@pytest.fixture(scope="module")
def server(scene) -> Iterator:
    server = serve(scene["map"], scene["results"], scene["gt"], scene["queries"], scene["images"], port=0)
    yield server
    server.stop()


def test_scene_nodes(scene, server):
    scene_api = server.scene
    splats = scene_api.get_handle_by_name("/map/splats")
    assert type(splats).__name__ == "GaussianSplatHandle" and len(splats.centers) == scene["num_gaussians"]
    for name in ("/map/points", "/map/instances/1/box", "/map/instances/3/label", "/mapping/1", "/mapping/6",
                 "/submaps/0", "/queries/errors"):
        assert scene_api.get_handle_by_name(name) is not None, name
    # worst first: the query without an image has no estimate, then the two estimates with their ground truth
    assert scene_api.get_handle_by_name("/queries/0/estimate") is None
    for k in (1, 2):
        assert type(scene_api.get_handle_by_name(f"/queries/{k}/estimate")).__name__ == "CameraFrustumHandle"
        assert scene_api.get_handle_by_name(f"/queries/{k}/gt") is not None
    assert scene_api.get_handle_by_name("/queries/errors").points.shape == (2, 2, 3)


def test_degrades_on_a_bare_map(tmp_path, caplog):
    bare = serve(build_map(tmp_path / "map"), port=0)
    try:
        for name in ("/map/points", "/map/instances", "/submaps", "/queries"):
            assert bare.scene.get_handle_by_name(name) is None, name
        assert bare.scene.get_handle_by_name("/mapping/1") is not None
    finally:
        bare.stop()
    for note in ("no COLMAP points", "no instances", "no submaps", "no results"):
        assert note in caplog.text, note


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("more_than_topk", [False, True])
def test_asks_for_a_retrieval_model_only_where_the_localizer_ranks_submaps(scene, caplog, monkeypatch,
                                                                          more_than_topk):
    num_submaps = len(load_submaps(scene["map"]))
    # the localizer takes every submap up to its every_submap_limit
    limit = num_submaps - 1 if more_than_topk else num_submaps
    monkeypatch.setattr(viewer, "LocalizerConf", lambda: SimpleNamespace(every_submap_limit=limit))
    server = serve(scene["map"], port=0)
    server.stop()
    assert f"{num_submaps} submaps" in caplog.text
    assert ("no semantic retrieval model" in caplog.text) == more_than_topk


def test_busy_port_is_refused(scene):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(InputError, match=f"127.0.0.1:{port}.*pass another --port"):
            serve(scene["map"], port=port)


def test_ctrl_c_stops_with_one_line(scene):
    port = free_port()
    # Ctrl-C as at a terminal: a test run started in the background (a shell's `cmd &`) hands its children an
    # ignored SIGINT, which Python then never turns into KeyboardInterrupt
    process = subprocess.Popen([sys.executable, "-m", "sgloc_colmap.cli", "view", str(scene["map"]), "--port",
                                str(port)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        lines = []
        for line in process.stdout:  # until the URL is printed
            lines.append(line)
            if f"http://127.0.0.1:{port}" in line:
                break
        assert process.poll() is None, "".join(lines)
        process.send_signal(signal.SIGINT)
        rest, _ = process.communicate(timeout=90)  # seconds on a loaded machine; the stop itself is bounded at 10 s
    finally:
        process.kill()
        process.wait()
    assert process.returncode == 130, rest
    assert "Traceback" not in rest
    assert [line for line in rest.splitlines() if "sgloc_colmap" in line] == [
        next(line for line in rest.splitlines() if "interrupted" in line)]


def wait_for(condition: Callable[[], object], timeout: float, what: str,
             accept: Callable[[object], bool] = bool) -> object:
    """``condition()``'s first accepted value within ``timeout`` s; a browser command that times out (the
    software renderer busy with a frame on a loaded machine) counts as not yet."""
    from selenium.common.exceptions import TimeoutException

    deadline, last = time.monotonic() + timeout, None
    while time.monotonic() < deadline:
        try:
            value = last = condition()
        except TimeoutException as e:
            last = e.msg
            continue
        if accept(value):
            return value
        time.sleep(0.25)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what} (last: {last})")


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    if not (Path(CHROMIUM).is_file() and Path(CHROMEDRIVER).is_file()):
        pytest.skip(f"needs the system Chromium ({CHROMIUM}) and chromedriver ({CHROMEDRIVER}): "
                    "apt-get install chromium chromium-driver")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    # the software renderer's frame time grows with the pixels: a small window, unless the picture is wanted
    size = "1000,680" if os.environ.get("SGLOC_VIEWER_SCREENSHOT") else "720,480"
    for argument in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", f"--window-size={size}",
                     "--use-angle=swiftshader", "--enable-unsafe-swiftshader"):  # WebGL on the CPU
        options.add_argument(argument)
    options.add_argument(f"--user-data-dir={tmp_path_factory.mktemp('chromium')}")  # not left behind in /tmp
    driver = webdriver.Chrome(options=options, service=Service(CHROMEDRIVER))
    driver.set_page_load_timeout(60)
    yield driver
    driver.quit()


def drawn_fraction(browser) -> float:
    """Fraction of the left third of a screenshot (the GUI panel floats at the right) that differs from viser's
    white background."""
    import cv2

    image = cv2.imdecode(np.frombuffer(browser.get_screenshot_as_png(), np.uint8), cv2.IMREAD_COLOR)
    left = image[:, : image.shape[1] // 3].astype(int)
    return float((np.abs(left - 255).sum(axis=2) > 30).mean())


@pytest.mark.slow
def test_page_draws_the_splats_and_opens_a_query_panel(server, browser):
    from selenium.webdriver.common.by import By

    wait_for(lambda: browser.get(f"http://127.0.0.1:{server.get_port()}/") or True, 60, "the page")
    wait_for(lambda: browser.find_elements(By.TAG_NAME, "canvas") and server.get_clients(), 30,
             "the page's canvas and its connection")
    # viser's notice that WebGL runs in software (here, by design) would hide part of the view
    wait_for(lambda: browser.execute_script(
        "document.querySelectorAll('[class*=Notification-root]').forEach(e => e.remove()); return true"), 30,
        "the notices to go")
    # the software renderer compiles its shaders, then draws a frame in a second or two; seconds more each on a
    # busy 2-core machine: patient screenshots
    fraction = wait_for(lambda: drawn_fraction(browser), 240, f"splats over {MIN_DRAWN:.0%} of the view",
                        accept=lambda f: f > MIN_DRAWN)
    assert fraction > MIN_DRAWN

    button = wait_for(lambda: browser.find_elements(By.XPATH, "//button[contains(., 'seq-a/q0.png')]"), 10,
                      "the query list")[0]
    wait_for(lambda: browser.execute_script("arguments[0].scrollIntoView(); arguments[0].click(); return true",
                                            button), 30, "the click on the query")
    heading = wait_for(lambda: browser.find_elements(By.XPATH, "//h3[contains(., 'seq-a/q0.png')]"), 30,
                       "the query's panel")[0]
    assert " cm, " in heading.text
    image = wait_for(lambda: "reason:" in browser.page_source and browser.find_elements(By.XPATH, "//img[@src]"),
                     30, "the query | render | overlay image")[-1]
    assert server.scene.get_handle_by_name("/selected/candidates/0") is not None
    if os.environ.get("SGLOC_VIEWER_SCREENSHOT"):
        SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
        wait_for(lambda: browser.execute_script("arguments[0].scrollIntoView({block: 'end'}); return true", image),
                 30, "the panel image in view")
        wait_for(lambda: browser.save_screenshot(str(SCREENSHOT)), 180, "the screenshot")
