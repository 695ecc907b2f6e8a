"""The trained retrieval model and its index, in ``MAP_DIR/retrieval/``.

- ``model.pt``: the network's state dict and constructor arguments (plain tensors and numbers: ``weights_only``);
- ``index.npz``: ``descriptors`` [S, D] of the submaps (zeros for empty ones), ``empty`` [S] bool,
  ``view_names`` [V], ``view_global`` [V, G] global features of the mapping views and ``membership`` [V, S]
  (which cubes hold each view's camera centre): the global-descriptor ranking;
- ``retrieval.json`` (written last): format version, configuration, resolved segmenter and encoder confs, the
  working image size, training statistics.
"""

from __future__ import annotations

import io as _io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import InputError
from ..io import atomic_write
from .network import DescriptorNetwork

FORMAT_VERSION = 1
RETRIEVAL_DIR, MODEL, INDEX, INFO = "retrieval", "model.pt", "index.npz", "retrieval.json"


@dataclass
class GlobalIndex:
    """Global features of the mapping views and the cubes that hold them (see the module docstring)."""

    view_names: list[str]
    view_global: np.ndarray
    membership: np.ndarray


def write_model(map_dir: str | Path, network: DescriptorNetwork, arguments: dict[str, Any], descriptors: np.ndarray,
                empty: np.ndarray, index: GlobalIndex, info: dict[str, Any]) -> Path:
    """Write model, index and ``retrieval.json`` (``info`` plus the format version); returns the folder."""
    folder = Path(map_dir) / RETRIEVAL_DIR
    buffer = _io.BytesIO()
    torch.save({"arguments": arguments, "state_dict": network.state_dict()}, buffer)
    atomic_write(folder / MODEL, buffer.getvalue())
    buffer = _io.BytesIO()
    np.savez(buffer, descriptors=descriptors.astype(np.float32), empty=empty, view_names=np.array(index.view_names),
             view_global=index.view_global.astype(np.float32), membership=index.membership)
    atomic_write(folder / INDEX, buffer.getvalue())
    atomic_write(folder / INFO, json.dumps({"format_version": FORMAT_VERSION, **info}, indent=1))
    return folder


@dataclass
class RetrievalModel:
    """A trained retrieval model as stored: the descriptor network, the submaps' descriptors [S, D] and which
    submaps have no instances [S], the global index, and ``retrieval.json``'s contents."""

    network: DescriptorNetwork
    descriptors: np.ndarray
    empty: np.ndarray
    index: GlobalIndex
    info: dict[str, Any]


def read_model(map_dir: str | Path, device: str | torch.device = "cpu") -> RetrievalModel | None:
    """The trained model of a map directory, or None when the map has none (no ``retrieval.json``).

    Raises:
        InputError: a model of another format version, or unreadable files.
    """
    folder = Path(map_dir) / RETRIEVAL_DIR
    if not (folder / INFO).is_file():
        return None
    try:
        info = json.loads((folder / INFO).read_text())
    except json.JSONDecodeError as e:
        raise InputError(f"corrupt retrieval model file: {e}", folder / INFO)
    if info.get("format_version") != FORMAT_VERSION:
        raise InputError(f"retrieval model format {info.get('format_version')} is not supported (expected "
                         f"{FORMAT_VERSION}): retrain it", folder / INFO)
    try:
        state = torch.load(folder / MODEL, map_location=device, weights_only=True)
        network = DescriptorNetwork(**state["arguments"]).to(device)
        network.load_state_dict(state["state_dict"])
        with np.load(folder / INDEX) as data:
            descriptors, empty = data["descriptors"], data["empty"]
            index = GlobalIndex(data["view_names"].tolist(), data["view_global"], data["membership"])
    except (OSError, RuntimeError, KeyError, ValueError, TypeError) as e:
        raise InputError(f"cannot read the retrieval model: {e} (retrain it)", folder) from None
    return RetrievalModel(network.eval(), descriptors, empty, index, info)
