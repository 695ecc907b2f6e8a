"""Tests for the visual localization report (sgloc_colmap/report.py)."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from sgloc_colmap import report
from sgloc_colmap.io import camera_center, read_image, rigid_from_matrix

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def circle_poses(n: int, radius: float = 2.0, noise: float = 0.0, seed: int = 0) -> dict[str, pycolmap.Rigid3d]:
    """Cameras on a horizontal circle (y up), looking at the origin; centres perturbed by ``noise``."""
    rng = np.random.default_rng(seed)
    poses = {}
    for i, angle in enumerate(np.linspace(0, 2 * np.pi, n, endpoint=False)):
        center = np.array([radius * np.cos(angle), 0.0, radius * np.sin(angle)]) + rng.normal(0, noise, 3)
        z = -center / np.linalg.norm(center)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        rot = np.stack([x, np.cross(z, x), z])
        mat = np.eye(4)
        mat[:3, :3], mat[:3, 3] = rot, -rot @ center
        poses[f"q{i:02d}.png"] = rigid_from_matrix(mat)
    return poses


def png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def test_overlay_is_grey_when_aligned_and_coloured_when_not():
    rng = np.random.default_rng(0)
    image = rng.random((20, 30, 3)).astype(np.float32)
    aligned = report.overlay(image, image)
    assert aligned.shape == (20, 30, 3)
    np.testing.assert_allclose(aligned[..., 0], aligned[..., 1], atol=1e-6)
    shifted = report.overlay(image, np.roll(image, 5, axis=1))
    assert np.abs(shifted[..., 0] - shifted[..., 1]).mean() > 0.1
    with pytest.raises(ValueError, match="differ in shape"):
        report.overlay(image, image[:10])


def test_top_down_axes_find_the_plane_of_motion():
    centers = np.array([camera_center(p) for p in circle_poses(12).values()])
    axes = report.top_down_axes(centers)
    assert axes.shape == (3, 2)
    # The circle lies in the x-z plane: the projection drops y.
    assert abs(axes[1]).max() < 1e-6
    np.testing.assert_allclose(axes.T @ axes, np.eye(2), atol=1e-9)


def test_write_report_writes_valid_pngs_of_the_expected_size(tmp_path):
    gt = circle_poses(10)
    estimates = {"pnp": circle_poses(10, noise=0.02, seed=1), "none": circle_poses(10, noise=0.3, seed=2)}
    del estimates["none"]["q03.png"]  # a query without an estimate is left out of the plot
    errors = {"pnp": (np.full(10, 0.02), np.full(10, 0.5)), "none": (np.r_[np.full(9, 0.3), np.inf], np.full(10, 5.0))}
    rng = np.random.default_rng(0)
    panels = [report.Panel(f"q{i}", rng.random((48, 64, 3)).astype(np.float32),
                           rng.random((48, 64, 3)).astype(np.float32), "1.0 cm 0.1 deg") for i in range(3)]
    written = report.write_report(tmp_path / "report", gt, estimates, errors, panels, mapping=list(gt.values()))
    assert set(written) == {"panels", "error_cdf", "trajectory"}
    assert png_size(written["error_cdf"]) == (640, 480)
    assert png_size(written["trajectory"]) == (640, 480)
    assert png_size(written["panels"]) == (3 * 64, 3 * (48 + report.LABEL_HEIGHT))
    grid = read_image(written["panels"])
    # The first row's query is the first panel's query (up to 8-bit rounding).
    top = report.LABEL_HEIGHT
    np.testing.assert_allclose(grid[top:top + 48, :64], panels[0].query, atol=1 / 255 + 1e-6)


def test_panel_grid_resizes_rows_of_another_width():
    a = report.Panel("a", np.zeros((40, 60, 3), np.float32), np.zeros((40, 60, 3), np.float32))
    b = report.Panel("b", np.ones((20, 30, 3), np.float32), np.ones((20, 30, 3), np.float32))
    grid = report.panel_grid([a, b])
    assert grid.shape == (40 + 40 + 2 * report.LABEL_HEIGHT, 180, 3)
    with pytest.raises(ValueError):
        report.panel_grid([])
