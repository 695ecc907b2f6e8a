"""The localizer's records: a coarse pose as it goes through the stages, and the outcome of one query.

Both become the dicts of a query's logs (``<results>_logs.pkl``) in one place, their ``log()`` methods.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pycolmap

from ..io import as_rigid


def _no_inliers() -> np.ndarray:
    return np.zeros(0, dtype=bool)


@dataclass
class PoseCandidate:
    """One coarse pose of a query and what the filter, the refinement and the photo finish made of it."""

    cam_from_world: pycolmap.Rigid3d  # the coarse pose
    source: str  # retrieval method ("semantic", "global"), "given", "features" or a pairs file's mapping image
    score: float | None = None  # retrieval's ranking score
    submap_id: int | None = None  # the retrieved submap
    psnr: float | None = None  # the filter's render PSNR at the coarse pose (dB)
    kept: bool = True  # by the filter
    refined: pycolmap.Rigid3d | None = None  # the refined pose; None: not refined (see reason)
    num_inliers: int = 0  # PnP inliers of the last round
    inlier_mask: np.ndarray = field(default_factory=_no_inliers)  # bool [M] over the last round's 2D-3D matches
    # pnp: the inlier 2D-3D matches of the render-based refinement's last round (working-frame pixels [K, 2],
    # world points [K, 3]); they stay when the photo finish or a structure-based pose replaces ``refined``
    inlier_matches: tuple[np.ndarray, np.ndarray] | None = None
    match_inliers: int = 0  # inliers of the matcher round, which rank candidates
    num_matches: int = 0  # matches of the matcher round
    iterations: int | None = None  # refinement rounds (pnp) or steps (icomma) run
    matching_rounds: int | None = None  # icomma's matching rounds
    refined_psnr: float | None = None  # render PSNR at the refined pose (dB)
    final_score: float | None = None  # what the choice maximises
    reason: str | None = None  # why it was not refined / accepted
    photos: dict[str, Any] | None = None  # the photo finish's log
    timings: dict[str, float] = field(default_factory=dict)  # seconds per step

    @classmethod
    def from_coarse(cls, item: Any, source: str) -> PoseCandidate:
        """From a coarse pose: a Rigid3d or [4, 4] cam_from_world, a dict with "cam_from_world" (and optional
        "score", "submap_id", "source"), a retrieval Candidate, or a PoseCandidate (copied as a fresh coarse one)."""
        if isinstance(item, dict):
            return cls(as_rigid(item["cam_from_world"]), item.get("source", source), item.get("score"),
                       item.get("submap_id"))
        if isinstance(item, PoseCandidate):
            return cls(item.cam_from_world, item.source, item.score, item.submap_id)
        if hasattr(item, "cam_from_world"):
            return cls(as_rigid(item.cam_from_world), source, getattr(item, "score", None),
                       getattr(item, "submap_id", None))
        return cls(as_rigid(item), source)

    def log(self) -> dict[str, Any]:
        """The entry of the logs' "candidates" list: every field by name."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


@dataclass
class Localization:
    """The outcome of :meth:`Localizer.localize` for one query."""

    cam_from_world: pycolmap.Rigid3d  # the chosen pose (a coarse one when success is False)
    num_inliers: int  # of the chosen refined pose (0 without one)
    inlier_mask: np.ndarray  # bool [M] over the chosen candidate's 2D-3D matches
    candidates: list[PoseCandidate]  # retrieval (or given) order
    chosen: int  # index into candidates
    timings: dict[str, float]  # seconds: "retrieval", "filter", "refine", ["photos",] "total"
    success: bool  # a refined pose was chosen
    reason: str | None  # None, or why the pose is a coarse one
    retrieval: dict[str, Any]  # the coarse stage's "method" and "reason"
    structure: dict[str, Any] | None  # Localizer.check_structure's log; None without a structure-based pose
    threads: int | None = None  # the thread pools' size while localizing it (None: as the caller left them)

    @property
    def best(self) -> PoseCandidate:
        return self.candidates[self.chosen]

    def log(self) -> dict[str, Any]:
        """The localizer's part of a query's logs: the fields by name, candidates as their log entries."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["candidates"] = [c.log() for c in self.candidates]
        return out
