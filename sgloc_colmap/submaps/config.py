"""Submap configuration: one typed dataclass; sizes left at None are derived from the scene."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ..conf import make_dataclass_conf
from ..errors import InputError


@dataclass
class SubmapConf:
    interval: float | None = None  # metres between sampled poses (None: camera extent / interval_divisions)
    interval_divisions: float = 8.0  # the camera extent is the diagonal of the camera centres' bounding box
    side: float | None = None  # region cube side in metres (None: side_intervals * interval)
    side_intervals: float = 3.0  # >= 2 puts every mapping camera inside the cube of its nearest sample
    # Instances are gathered in a second, larger cube on the same centre: what a camera sees lies metres away,
    # so a region cube small enough to tell places apart holds almost none of it.
    context: float | None = None  # context cube side in metres (None: context_depths * median view depth)
    context_depths: float = 2.0  # the view depth is the median depth of the Gaussians each sampled camera sees
    min_opacity: float = 0.1  # fainter Gaussians are ignored (floaters)
    min_instance_gaussians: int = 5  # an instance needs this many Gaussians inside a cube to belong to it
    max_points: int = 128  # points per instance point cloud (random subsample of its Gaussians in the cube)
    seed: int = 0

    def validate(self) -> None:
        """Raise InputError for values that cannot work."""
        for name in ("interval", "side", "context"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise InputError(f"submap {name} must be > 0 metres, got {value}")
        if not (self.interval_divisions > 0 and self.side_intervals > 0 and self.context_depths > 0):
            raise InputError("interval_divisions, side_intervals and context_depths must be > 0")
        if self.max_points < 1 or self.min_instance_gaussians < 1:
            raise InputError("max_points and min_instance_gaussians must be >= 1")


def make_submap_conf(conf: SubmapConf | dict[str, Any] | None = None, **overrides: Any) -> SubmapConf:
    """A SubmapConf from None (defaults), a dict of fields or a SubmapConf, plus overrides (None ones ignored)."""
    return make_dataclass_conf(SubmapConf, conf, overrides, "submap")
