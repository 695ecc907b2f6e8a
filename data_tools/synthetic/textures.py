"""Procedural albedo: value noise, wood grain, stripes, checkers, tiles, blotches, posters and decals."""

from __future__ import annotations

import colorsys
from typing import Callable, Sequence

import cv2
import numpy as np

from .spec import TEXEL

# ----------------------------------------------------------------------------------------------------
# Procedural textures: every function maps (rng, h, w, palette (K, 3) in [0, 1]) to an (h, w, 3) float32
# chart whose texels are TEXEL metres apart.

Pattern = Callable[[np.random.Generator, int, int, np.ndarray], np.ndarray]

FBM_CELLS = (0.32, 0.16, 0.08, 0.04, 0.02, 0.01)  # metres per noise lattice cell, one per octave
FBM_AMPS = (1.0, 0.8, 0.6, 0.45, 0.3, 0.2)


def _fbm(
    rng: np.random.Generator, h: int, w: int, cells: Sequence[float] = FBM_CELLS, amps: Sequence[float] = FBM_AMPS
) -> np.ndarray:
    """Multi-octave value noise: random lattices bicubically upsampled (randomly offset) and summed.

    Returns:
        (h, w) float32, mean 0.5, roughly in [0, 1].
    """
    out = np.zeros((h, w), np.float32)
    for cell, amp in zip(cells, amps):
        k = max(1, round(cell / TEXEL))
        lattice = rng.random((h // k + 3, w // k + 3), dtype=np.float32)
        up = cv2.resize(lattice, (lattice.shape[1] * k, lattice.shape[0] * k), interpolation=cv2.INTER_CUBIC)
        oy, ox = rng.integers(0, k, 2)
        out += amp * up[k + oy : k + oy + h, k + ox : k + ox + w]  # skip the first cell: resize border effects
    return out / sum(amps)


def _stretch(t: np.ndarray, gain: float) -> np.ndarray:
    """Contrast-stretch noise around 0.5 and clip to [0, 1]."""
    return np.clip((t - 0.5) * gain + 0.5, 0.0, 1.0)


def _lut(palette: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Map t (h, w) in [0, 1] through a piecewise-linear colour ramp over the palette (K, 3) -> (h, w, 3)."""
    grid = np.linspace(0.0, 1.0, 256)
    stops = np.linspace(0.0, 1.0, len(palette))
    table = np.stack([np.interp(grid, stops, palette[:, c]) for c in range(3)], -1).astype(np.float32)
    return table[np.clip(t * 255 + 0.5, 0, 255).astype(np.uint8)]


def _grain(rng: np.random.Generator, h: int, w: int, strength: float = 0.35) -> np.ndarray:
    """(h, w, 1) multiplicative fine-scale modulation around 1, so flat areas still have texture."""
    fine = _fbm(rng, h, w, FBM_CELLS[2:], FBM_AMPS[2:])
    return (1.0 + strength * (fine - 0.5) * 2.0)[..., None]


def _pat_noise(rng: np.random.Generator, h: int, w: int, palette: np.ndarray) -> np.ndarray:
    """Contrasty multi-octave noise through the palette ramp."""
    return _lut(palette, _stretch(_fbm(rng, h, w), 2.6))


def _pat_plaster(rng: np.random.Generator, h: int, w: int, palette: np.ndarray) -> np.ndarray:
    """Softer noise for walls and ceilings."""
    return _lut(palette, _stretch(_fbm(rng, h, w), 2.2)) * _grain(rng, h, w, 0.15)


def _pat_wood(rng: np.random.Generator, h: int, w: int, palette: np.ndarray) -> np.ndarray:
    """Noise-warped grain lines (1.5-5 cm period) along rows or columns."""
    period = rng.uniform(0.015, 0.05) / TEXEL
    along = np.arange(h)[:, None] if rng.random() < 0.5 else np.arange(w)[None, :]  # grain direction
    warp = _fbm(rng, h, w, (0.4, 0.2, 0.08), (1.0, 0.6, 0.3))
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * (along / period + 4.0 * warp))
    return _lut(palette, 0.65 * rings + 0.35 * _stretch(_fbm(rng, h, w), 2.0)) * _grain(rng, h, w, 0.2)


def _cells(rng: np.random.Generator, h: int, w: int, k: int, palette: np.ndarray) -> np.ndarray:
    """(h, w, 3) grid of k x k texel cells, each a random palette colour with random brightness."""
    gh, gw = h // k + 1, w // k + 1
    colours = palette[rng.integers(0, len(palette), (gh, gw))] * rng.uniform(0.75, 1.15, (gh, gw, 1))
    return np.repeat(np.repeat(colours.astype(np.float32), k, 0), k, 1)[:h, :w]


def _pat_checker(rng: np.random.Generator, h: int, w: int, palette: np.ndarray) -> np.ndarray:
    """5-15 cm cells of random palette colours: no two neighbourhoods alike, unlike a true checker."""
    k = max(2, round(rng.uniform(0.05, 0.15) / TEXEL))
    return _cells(rng, h, w, k, palette) * _grain(rng, h, w)


def _pat_tiles(rng: np.random.Generator, h: int, w: int, palette: np.ndarray) -> np.ndarray:
    """25-45 cm tiles, each its own colour and noise, with dark grout."""
    k = max(4, round(rng.uniform(0.25, 0.45) / TEXEL))
    img = _cells(rng, h, w, k, palette) * (0.7 + 0.6 * _fbm(rng, h, w)[..., None])
    grout = (np.arange(h) % k < 2)[:, None] | (np.arange(w) % k < 2)[None, :]
    img[grout] = palette.min(0) * 0.4
    return img


def _pat_stripes(rng: np.random.Generator, h: int, w: int, palette: np.ndarray) -> np.ndarray:
    """Stripes of random widths (0.8-8 cm) and colours: non-periodic."""
    n = h if rng.random() < 0.5 else w
    widths = np.maximum(2, rng.uniform(0.008, 0.08, n // 2 + 1) / TEXEL).astype(int)
    colours = palette[rng.integers(0, len(palette), len(widths))] * rng.uniform(0.8, 1.15, (len(widths), 1))
    line = np.repeat(colours.astype(np.float32), widths, 0)[:n]
    img = np.broadcast_to(line[:, None] if n == h else line[None, :], (h, w, 3))
    return img * _grain(rng, h, w)


def _pat_blotches(rng: np.random.Generator, h: int, w: int, palette: np.ndarray) -> np.ndarray:
    """Noise covered with random ellipses (1-10 cm) of palette colours."""
    img = np.ascontiguousarray(_pat_noise(rng, h, w, palette))
    for _ in range(rng.poisson(60.0 * h * w * TEXEL**2) + 1):
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = tuple(int(a) for a in rng.uniform(0.01, 0.1, 2) / TEXEL)
        colour = tuple(float(c) for c in palette[rng.integers(len(palette))] * rng.uniform(0.6, 1.2))
        cv2.ellipse(img, centre, axes, float(rng.uniform(0, 180)), 0, 360, colour, -1)
    return img


PATTERNS: dict[str, Pattern] = {
    "noise": _pat_noise,
    "plaster": _pat_plaster,
    "wood": _pat_wood,
    "checker": _pat_checker,
    "tiles": _pat_tiles,
    "stripes": _pat_stripes,
    "blotches": _pat_blotches,
}
POSTER_PATTERNS = ("noise", "checker", "stripes", "blotches", "wood")


def _palette(rng: np.random.Generator, hue: float, pale: bool) -> np.ndarray:
    """(4, 3) colours around one hue, dark to bright; pale palettes are for walls and ceilings."""
    sat = rng.uniform(0.1, 0.3) if pale else rng.uniform(0.35, 0.85)
    values = np.sort(rng.uniform(0.55, 0.95, 4)) if pale else np.sort(rng.uniform(0.2, 0.95, 4))
    hues = hue + rng.uniform(-0.06, 0.06, 4)
    sats = np.clip(sat + rng.uniform(-0.15, 0.15, 4), 0.0, 1.0)
    return np.array([colorsys.hsv_to_rgb(h % 1.0, s, v) for h, s, v in zip(hues, sats, values)], np.float32)


def _decals(rng: np.random.Generator, img: np.ndarray, density: float) -> None:
    """Draw random small shapes (discs, boxes, strokes, triangles; 1-8 cm) into a uint8 chart, in place."""
    h, w = img.shape[:2]
    for _ in range(rng.poisson(density * h * w * TEXEL**2)):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        size = max(2, int(rng.uniform(0.01, 0.08) / TEXEL))
        kind = rng.integers(4)
        if kind == 0:
            cv2.circle(img, (x, y), size // 2, colour, -1, cv2.LINE_AA)
        elif kind == 3:
            dx, dy = (rng.uniform(-1, 1, 2) * size).astype(int)
            cv2.line(img, (x, y), (x + int(dx), y + int(dy)), colour, int(rng.integers(2, 5)), cv2.LINE_AA)
        else:
            angles = rng.uniform(0, 2 * np.pi, 3 if kind == 1 else 1)
            if kind == 2:  # rotated rectangle
                angles = angles[0] + np.array([0, 0.5, 1.0, 1.5]) * np.pi
            pts = np.stack([x + size * np.cos(angles), y + size * np.sin(angles)], -1).astype(np.int32)
            cv2.fillPoly(img, [pts], colour, cv2.LINE_AA)


def _posters(rng: np.random.Generator, img: np.ndarray) -> None:
    """Paste 3-6 framed rectangles of unrelated patterns onto a wall chart (rows = height), in place."""
    h, w = img.shape[:2]
    for _ in range(rng.integers(3, 7)):
        ph = min(h - 2, int(rng.uniform(0.3, 0.8) / TEXEL))
        pw = min(w - 2, int(rng.uniform(0.3, 1.0) / TEXEL))
        y = int(np.clip(rng.uniform(0.9, 1.7) / TEXEL, 0, max(0, h - ph - 1)))
        x = int(rng.integers(0, max(1, w - pw)))
        pattern = PATTERNS[POSTER_PATTERNS[rng.integers(len(POSTER_PATTERNS))]]
        poster = pattern(rng, ph, pw, _palette(rng, rng.random(), pale=False))
        poster = np.ascontiguousarray(np.clip(poster * 255, 0, 255).astype(np.uint8))
        _decals(rng, poster, 120.0)
        border = max(2, int(0.015 / TEXEL))
        poster[:border], poster[-border:], poster[:, :border], poster[:, -border:] = 30, 30, 30, 30
        img[y : y + ph, x : x + pw] = poster
