"""Visual localization report: query | render at the estimated pose | overlay panels, error CDFs, a top-down
trajectory of ground truth vs estimates. Matplotlib with the Agg backend (no display needed).

The drawing functions are pure: they take images (HxWx3 float in [0, 1]), poses (``pycolmap.Rigid3d``,
cam_from_world) or errors and return an image array or write one PNG. :func:`render_panels` renders a map at
estimated poses; :func:`write_report` writes everything into one folder.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pycolmap  # noqa: E402

from .io import camera_center, write_image  # noqa: E402

if TYPE_CHECKING:
    from .mapping import SplatMap

FIGSIZE, DPI = (6.4, 4.8), 100  # every plot is 640x480 pixels
LABEL_HEIGHT = 22  # pixels of caption above each panel row


@dataclass
class Panel:
    """One query for the panel figure: its image, the render at its estimated pose (same size), a caption."""

    name: str
    query: np.ndarray
    render: np.ndarray
    caption: str = ""


def overlay(query: np.ndarray, render: np.ndarray) -> np.ndarray:
    """Red-cyan anaglyph ``[H, W, 3]``: query luminance in red, render luminance in green and blue; a correct pose
    gives a grey image, a wrong one coloured double edges."""
    if query.shape != render.shape:
        raise ValueError(f"query and render differ in shape: {query.shape} vs {render.shape}")
    weights = np.array([0.299, 0.587, 0.114], np.float32)
    q, r = query @ weights, render @ weights
    return np.clip(np.stack([q, r, r], axis=-1), 0.0, 1.0).astype(np.float32)


def caption_strip(text: str, width: int, height: int = LABEL_HEIGHT) -> np.ndarray:
    """White text on black, ``[height, width, 3]`` float32."""
    strip = np.zeros((height, width, 3), np.uint8)
    cv2.putText(strip, text, (4, height - 7), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return strip.astype(np.float32) / 255.0


def panel_grid(panels: list[Panel]) -> np.ndarray:
    """Rows of query | render | overlay under a caption, ``[sum(H_i + LABEL_HEIGHT), 3 W, 3]`` float32; rows of
    other widths than the first are resized to it."""
    if not panels:
        raise ValueError("no panel to draw")
    width = panels[0].query.shape[1]
    rows = []
    for panel in panels:
        row = np.concatenate([panel.query, panel.render, overlay(panel.query, panel.render)], axis=1)
        if row.shape[1] != 3 * width:
            row = cv2.resize(row, (3 * width, round(row.shape[0] * 3 * width / row.shape[1])),
                             interpolation=cv2.INTER_AREA)
        caption = f"{panel.name}  {panel.caption}".strip() + "   (query | render at estimate | overlay)"
        rows += [caption_strip(caption, 3 * width), np.clip(row, 0.0, 1.0).astype(np.float32)]
    return np.concatenate(rows, axis=0)


def error_cdf_figure(errors: dict[str, tuple[np.ndarray, np.ndarray]], path: str | Path) -> Path:
    """Cumulative distribution of translation (cm) and rotation (deg) errors per method, one 640x480 PNG.

    The x axes are logarithmic, so that coarse poses (decimetres, degrees) and refined ones (millimetres) both
    read; a query without an estimate (error inf) never reaches the curve, which then ends below 1.

    Args:
        errors: {method: (translation errors [N] in metres, rotation errors [N] in degrees)}.
    """
    fig, axes = plt.subplots(1, 2, figsize=FIGSIZE, dpi=DPI)
    for ax, index, unit in ((axes[0], 0, "translation error (cm)"), (axes[1], 1, "rotation error (deg)")):
        scale = 100.0 if index == 0 else 1.0
        finite = np.concatenate([np.asarray(e[index], np.float64)[np.isfinite(e[index])] * scale
                                 for e in errors.values()] or [np.ones(1)])
        low = max(float(finite[finite > 0].min()) / 2 if (finite > 0).any() else 1e-3, 1e-4)
        high = max(float(finite.max()) * 2 if len(finite) else 1.0, low * 10)
        for method, values in errors.items():
            values = np.sort(np.clip(np.asarray(values[index], np.float64) * scale, low, None))
            fraction = np.arange(1, len(values) + 1) / max(len(values), 1)
            ax.step(np.concatenate([[low], values]), np.concatenate([[0.0], fraction]), where="post", label=method)
        ax.set_xscale("log")
        ax.set_xlim(low, high)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel(unit)
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("fraction of queries")
    axes[1].legend(loc="lower right", fontsize=8)
    fig.suptitle("Localization error CDF")
    fig.tight_layout()
    return _save(fig, path)


def top_down_axes(centers: np.ndarray) -> np.ndarray:
    """``[3, 2]`` projection onto the two principal directions of the camera centres ``[N, 3]``: for cameras
    moving around a room or along a facade, the plane of motion, i.e. a top-down view without knowing gravity."""
    centered = centers - centers.mean(axis=0)
    if len(centers) < 3:
        return np.eye(3)[:, :2]
    _, _, vt = np.linalg.svd(centered, full_matrices=False)
    return vt[:2].T


def trajectory_figure(gt: dict[str, pycolmap.Rigid3d], estimates: dict[str, dict[str, pycolmap.Rigid3d]],
                      path: str | Path, mapping: list[pycolmap.Rigid3d] | None = None) -> Path:
    """Top-down plot (principal plane of the GT centres) of GT query centres and each method's estimates, with a
    line from every estimate to its GT; one 640x480 PNG.

    Args:
        gt: {query name: true cam_from_world}; estimates: {method: {query name: estimated cam_from_world}}.
        mapping: poses of the mapping images, drawn in grey for context.
    """
    names = sorted(gt)
    gt_centers = np.array([camera_center(gt[n]) for n in names])
    context = np.array([camera_center(p) for p in mapping]) if mapping else np.zeros((0, 3))
    axes = top_down_axes(np.concatenate([gt_centers, context]) if len(context) else gt_centers)
    origin = gt_centers.mean(axis=0)

    def project(points: np.ndarray) -> np.ndarray:
        return (points - origin) @ axes

    fig, ax = plt.subplots(figsize=FIGSIZE, dpi=DPI)
    if len(context):
        ax.scatter(*project(context).T, s=4, c="0.75", label="mapping images")
    ax.plot(*project(gt_centers).T, "k.-", ms=4, lw=0.8, label="ground truth")
    for (method, poses), color in zip(estimates.items(), plt.rcParams["axes.prop_cycle"].by_key()["color"]):
        shown = [n for n in names if n in poses]
        if not shown:
            continue
        est = project(np.array([camera_center(poses[n]) for n in shown]))
        ref = project(np.array([camera_center(gt[n]) for n in shown]))
        ax.scatter(*est.T, s=18, color=color, marker="x", label=method, zorder=3)
        for a, b in zip(est, ref):
            ax.plot([a[0], b[0]], [a[1], b[1]], color=color, lw=0.5, alpha=0.6)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("principal axis 1 (model units)")
    ax.set_ylabel("principal axis 2")
    ax.legend(fontsize=8)
    ax.set_title("Camera centres, top-down")
    fig.tight_layout()
    return _save(fig, path)


def _save(fig: plt.Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)  # no bbox_inches="tight": the PNG keeps FIGSIZE * DPI pixels
    plt.close(fig)
    return path


def render_panels(splat_map: SplatMap, queries: dict[str, tuple[np.ndarray, pycolmap.Camera]],
                  poses: dict[str, pycolmap.Rigid3d], captions: dict[str, str] | None = None) -> list[Panel]:
    """Render the map at each query's estimated pose with the query's (pinhole) camera.

    Args:
        queries: {name: (image [H, W, 3] float in [0, 1], pinhole camera of that image)}, e.g. from
            ``io.load_image(path, camera, max_side, undistort=True)``.
        poses: {name: estimated cam_from_world}; queries without one are skipped.
    """
    import torch

    panels = []
    for name, (image, camera) in queries.items():
        if name in poses:
            with torch.no_grad():
                rgb = splat_map.render(poses[name], camera, identity=False)["rgb"].cpu().numpy()
            panels.append(Panel(name, image, np.clip(rgb, 0.0, 1.0), (captions or {}).get(name, "")))
    return panels


def write_report(out_dir: str | Path, gt: dict[str, pycolmap.Rigid3d],
                 estimates: dict[str, dict[str, pycolmap.Rigid3d]], errors: dict[str, tuple[np.ndarray, np.ndarray]],
                 panels: list[Panel] | None = None, mapping: list[pycolmap.Rigid3d] | None = None
                 ) -> dict[str, Path]:
    """Write ``panels.png`` (when panels are given), ``error_cdf.png`` and ``trajectory.png`` into ``out_dir``.

    Args:
        gt / estimates / mapping: as :func:`trajectory_figure`; errors: as :func:`error_cdf_figure`.
    Returns:
        {"panels" | "error_cdf" | "trajectory": path}.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = {"error_cdf": error_cdf_figure(errors, out_dir / "error_cdf.png"),
               "trajectory": trajectory_figure(gt, estimates, out_dir / "trajectory.png", mapping)}
    if panels:
        write_image(out_dir / "panels.png", panel_grid(panels))
        written["panels"] = out_dir / "panels.png"
    return written
