"""Fast CPU rasterizer: numba kernels for binning, compositing and its analytic backward pass.

The projection to 2D is the reference's arithmetic fused into one pass per Gaussian (``_project``, with
``_project_vjp`` its analytic backward to the Gaussians: :func:`project_gaussians`); where the cameras need a
gradient (pose refinement) it stays in PyTorch, whose autograd gives them. The 2D part:

1. ``_bin``: Gaussians in depth order (one stable argsort) are appended to every tile their rectangle covers,
   so each tile list comes out depth-sorted without a per-tile sort.
2. Tiles are handed to the threads one at a time, longest list first (dynamic list scheduling: balanced, also
   when other processes compete for the cores). In the backward pass each thread accumulates into a private
   gradient buffer, summed at the end (no atomics; the summation order, hence the last bits, may vary).
3. ``_forward``: per tile, the Gaussians are gathered into contiguous buffers and binned into the tile's 4x4
   pixel blocks (each block's shortlist: those whose ``alpha >= 1/255`` ellipse's box meets the block, depth order
   kept). Per block, ``exp(-sigma)`` of every shortlisted Gaussian at the 16 pixels is computed first, a
   branch-free loop that the compiler turns into SIMD and pipelines (``exp`` as a polynomial, :func:`_exp_neg`:
   libm's ``exp`` is a call that blocks it); then the pixels are composited front to back with early termination.
   When a backward pass will follow, it also caches, per block, the entries that reach one of its pixels and
   their ``exp(-sigma)`` at each of them (0 where they do not contribute).
4. ``_backward``: walks each block's cached entries back to front, again over the 16 pixels at once, undoing the
   transmittance (``T_i = T_{i+1} / (1 - alpha_i)``) and accumulating gradients of means2d, conics, opacities and
   colours. A pixel an entry does not reach has alpha 0 there, which leaves every sum unchanged.

Arithmetic is float64 inside the kernels. The forward takes every compositing decision (``alpha < 1/255``,
``T <= 1e-4``) and ``fastmath`` is off there, so that the decisions follow the stated arithmetic on every machine;
the backward only reads them from the cache, so it may reassociate, which lets its sums over a block's pixels
vectorise. The kernels are compiled on first use and cached on disk (``cache=True``), so later processes load them
in well under a second.
"""

from __future__ import annotations

import math
import os
from typing import NamedTuple, Optional

import numba
import numpy as np
import torch
from numba import njit, prange
from torch import Tensor

from .backend_torch import ALPHA_MAX, ALPHA_MIN, T_MIN
from .projection import Projection, tile_grid

# Numba's default OpenMP layer leaves its worker threads spinning after each parallel region; on a small CPU they
# then take the cores from torch's own OpenMP pool, and every torch op after a render waits for them
# (docs/benchmarks.md, Mapping). The workqueue layer's workers sleep. A user's NUMBA_THREADING_LAYER still wins.
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "workqueue"

N_FIXED = 8  # gradient slots before the colour channels: d_xy (2), d_conic (3), d_opacity, |d_xy| (2)
# Beyond sigma = log(255 * opacity) + margin alpha is surely < 1/255: a Gaussian's box (hence the block shortlists)
# ends there. The margin keeps the exact alpha test, shared with the reference, the one that decides.
SIGMA_MARGIN = 1e-3
BLOCK = 4  # tiles are walked in BLOCK x BLOCK pixel blocks, each with its own shortlist of the tile's Gaussians


@njit(cache=True)
def blocks_per_row(tile_size: int) -> int:
    """BLOCK x BLOCK pixel blocks in a row of a tile (edge tiles have fewer)."""
    return (tile_size + BLOCK - 1) // BLOCK


@njit(cache=True)
def blocks_per_tile(tile_size: int) -> int:
    """BLOCK x BLOCK pixel blocks in a tile (edge tiles have fewer)."""
    return blocks_per_row(tile_size) ** 2


@njit(cache=True)
def _bin(rects: np.ndarray, order: np.ndarray, n_per_cam: int, n_tiles: int, n_cams: int,
         tile_width: int) -> tuple[np.ndarray, np.ndarray]:
    """Tile lists as CSR: ``offsets`` [C*T+1] int64 and ``flat_ids`` [n_isects] int32 (depth order kept)."""
    offsets = np.zeros(n_cams * n_tiles + 1, np.int64)
    for g in order:
        base = (g // n_per_cam) * n_tiles
        for ty in range(rects[g, 1], rects[g, 3]):
            for tx in range(rects[g, 0], rects[g, 2]):
                offsets[base + ty * tile_width + tx + 1] += 1
    for t in range(n_cams * n_tiles):
        offsets[t + 1] += offsets[t]
    cursor = offsets[:-1].copy()
    flat_ids = np.empty(offsets[-1], np.int32)
    for g in order:
        base = (g // n_per_cam) * n_tiles
        for ty in range(rects[g, 1], rects[g, 3]):
            for tx in range(rects[g, 0], rects[g, 2]):
                t = base + ty * tile_width + tx
                flat_ids[cursor[t]] = g
                cursor[t] += 1
    return offsets, flat_ids


@njit(cache=True, inline="always")
def _tile_bounds(t, n_tiles, tile_width, tile_size, width, height):
    """Camera and pixel range [x_start, x_stop) x [y_start, y_stop) of flat tile index t."""
    x_start = (t % n_tiles) % tile_width * tile_size
    y_start = (t % n_tiles) // tile_width * tile_size
    return t // n_tiles, x_start, y_start, min(x_start + tile_size, width), min(y_start + tile_size, height)


# Rows of the per-tile structure-of-arrays buffer filled by ``_gather``.
X, Y, A, B, C, THR, OPACITY = range(7)


@njit(cache=True, inline="always")
def _gather(t, xy, conic, opac, color, offsets, flat_ids):
    """Copy tile t's Gaussians into contiguous float64 buffers.

    Returns ``g`` [7, n] (rows X, Y, conic A, B, C, THR, OPACITY), ``box`` [n, 4] and ``col`` [n, D]. ``THR`` is
    the largest sigma worth an exp() (-1: never visible) and ``box`` the (xmin, xmax, ymin, ymax) bounding box of
    the ellipse ``sigma <= THR``, which holds every pixel the Gaussian can reach.
    """
    s = offsets[t]
    n = offsets[t + 1] - s
    g = np.empty((7, n))
    box = np.empty((n, 4))
    col = np.empty((n, color.shape[1]))
    for j in range(n):
        gid = flat_ids[s + j]
        mx, my = xy[gid, 0], xy[gid, 1]
        a, b, c = conic[gid, 0], conic[gid, 1], conic[gid, 2]
        o = opac[gid]
        thr = math.log(o / ALPHA_MIN) + SIGMA_MARGIN if o >= ALPHA_MIN else -1.0
        g[X, j], g[Y, j], g[A, j], g[B, j], g[C, j], g[THR, j], g[OPACITY, j] = mx, my, a, b, c, thr, o
        det = a * c - b * b
        if thr < 0.0:
            ex, ey = -np.inf, -np.inf
        elif det <= 0.0:  # degenerate conic (round-off): no box, the exact test decides
            ex, ey = np.inf, np.inf
        else:
            ex = math.sqrt(2.0 * thr * c / det) * (1.0 + 1e-6)
            ey = math.sqrt(2.0 * thr * a / det) * (1.0 + 1e-6)
        box[j, 0], box[j, 1], box[j, 2], box[j, 3] = mx - ex, mx + ex, my - ey, my + ey
        for k in range(color.shape[1]):
            col[j, k] = color[gid, k]
    return g, box, col


@njit(cache=True, inline="always")
def _block_span(lo, hi, start, stop):
    """The blocks (indices from the tile's ``start``) whose pixel centres in [start, stop) meet [lo, hi], as
    [first, last + 1). A partial block at the image's edge counts as whole: an entry too many is harmless (the
    exact reach test decides). np.floor / np.ceil stay floats, so infinite bounds clamp before the int cast."""
    n = (stop - start + BLOCK - 1) // BLOCK
    first = max(min(np.ceil((lo - start - (BLOCK - 0.5)) / BLOCK), n), 0.0)
    last = max(min(np.floor((hi - start - 0.5) / BLOCK) + 1.0, n), 0.0)
    return int(first), int(last)


@njit(cache=True, inline="always")
def _block_lists(box, x_start, y_start, x_stop, y_stop, tile_size):
    """Each block's shortlist: the tile entries whose box meets its pixel centres, in depth order (CSR over the
    blocks, row-major with ``blocks_per_row(tile_size)`` blocks a row: ``starts``, ``entries``)."""
    per_row = blocks_per_row(tile_size)
    n = box.shape[0]
    spans = np.empty((n, 4), np.int64)
    starts = np.zeros(per_row * per_row + 1, np.int64)
    for j in range(n):
        x0, x1 = _block_span(box[j, 0], box[j, 1], x_start, x_stop)
        y0, y1 = _block_span(box[j, 2], box[j, 3], y_start, y_stop)
        spans[j, 0], spans[j, 1], spans[j, 2], spans[j, 3] = x0, x1, y0, y1
        for r in range(y0, y1):
            for k in range(x0, x1):
                starts[r * per_row + k + 1] += 1
    for b in range(per_row * per_row):
        starts[b + 1] += starts[b]
    cursor = starts[:-1].copy()
    entries = np.empty(starts[-1], np.int64)
    for j in range(n):
        for r in range(spans[j, 2], spans[j, 3]):
            for k in range(spans[j, 0], spans[j, 1]):
                entries[cursor[r * per_row + k]] = j
                cursor[r * per_row + k] += 1
    return starts, entries


@njit(cache=True, inline="always")
def _exp_neg(sigma):
    """exp(-sigma) for 0 <= sigma <= 6 (alpha >= 1/255 needs sigma <= log(255)): the degree-9 Taylor polynomial of
    exp(-sigma / 16), raised to the 16th power; relative error below 4e-10 there."""
    x = -sigma * 0.0625
    p = 1.0 + x * (1.0 + x * (1.0 / 2.0 + x * (1.0 / 6.0 + x * (1.0 / 24.0 + x * (1.0 / 120.0 + x * (
        1.0 / 720.0 + x * (1.0 / 5040.0 + x * (1.0 / 40320.0 + x * (1.0 / 362880.0)))))))))
    p *= p
    p *= p
    p *= p
    return p * p


@njit(cache=True, inline="always")
def _block_centres(bx, by, fx, fy):
    """Pixel centres of the BLOCK x BLOCK block at (bx, by), row-major; pixels beyond the image's edge included."""
    for p in range(BLOCK * BLOCK):
        fx[p] = bx + p % BLOCK + 0.5
        fy[p] = by + p // BLOCK + 0.5


@njit(parallel=True, cache=True)
def _forward(xy, conic, color, opac, offsets, flat_ids, tile_order, width, height, tile_size, tile_width, n_tiles,
             out_color, out_trans, out_live, out_entry, out_gauss):
    """Composite every tile. With a non-empty cache (``out_live`` [C*T*blocks_per_tile] int32, ``out_entry``
    [n_isects*blocks_per_tile] int32, ``out_gauss`` [n_isects*blocks_per_tile, BLOCK*BLOCK] float32), also store,
    per block, how many of its shortlist entries contribute to a pixel, their tile indices (front to back) and
    their ``exp(-sigma)`` at each of the block's pixels (0 where they do not contribute): what ``_backward`` reads.
    """
    d = color.shape[1]
    npx = BLOCK * BLOCK
    store = out_live.shape[0] > 0
    bpt = blocks_per_tile(tile_size)
    for q in prange(tile_order.shape[0]):
        t = tile_order[q]
        cam, x_start, y_start, x_stop, y_stop = _tile_bounds(t, n_tiles, tile_width, tile_size, width, height)
        g, box, col = _gather(t, xy, conic, opac, color, offsets, flat_ids)
        n = box.shape[0]
        starts, entries = _block_lists(box, x_start, y_start, x_stop, y_stop, tile_size)
        per_row = blocks_per_row(tile_size)
        # per pixel of the block: centre, transmittance, 1 while compositing (0 once stopped), weight, exp(-sigma)
        fx, fy, trans, alive, w, ev = (np.empty(npx), np.empty(npx), np.empty(npx), np.empty(npx), np.empty(npx),
                                       np.empty(npx))
        acc = np.empty((d, npx))
        gauss = np.empty((n, npx))
        cursor = offsets[t] * bpt
        block = t * bpt
        for by in range(y_start, y_stop, BLOCK):
            for bx in range(x_start, x_stop, BLOCK):
                bx_stop = min(bx + BLOCK, x_stop)
                by_stop = min(by + BLOCK, y_stop)
                b0 = ((by - y_start) // BLOCK) * per_row + (bx - x_start) // BLOCK
                blist = entries[starts[b0]:starts[b0 + 1]]
                m = blist.shape[0]
                _block_centres(bx, by, fx, fy)
                trans[:] = 1.0
                alive[:] = 1.0
                acc[:, :] = 0.0
                first = cursor
                # exp(-sigma) of every shortlisted Gaussian at every pixel of the block (0 beyond its reach): no
                # dependency from one Gaussian to the next, so this pipelines; the compositing below is cheap
                for i in range(m):
                    j = blist[i]
                    mx, my, a, b, c, thr = g[X, j], g[Y, j], g[A, j], g[B, j], g[C, j], g[THR, j]
                    for p in range(npx):
                        dx = mx - fx[p]
                        dy = my - fy[p]
                        sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
                        e = _exp_neg(min(max(sigma, 0.0), 6.0))
                        gauss[i, p] = e if (sigma >= 0.0) & (sigma <= thr) else 0.0
                for i in range(m):
                    j = blist[i]
                    o = g[OPACITY, j]
                    for p in range(npx):
                        alpha = min(ALPHA_MAX, o * gauss[i, p])
                        ok = (alpha >= ALPHA_MIN) & (alive[p] > 0.0)
                        tp = trans[p]
                        next_trans = tp * (1.0 - alpha)
                        stop = ok & (next_trans <= T_MIN)
                        alive[p] = 0.0 if stop else alive[p]
                        ok = ok & ~stop
                        w[p] = alpha * tp if ok else 0.0
                        ev[p] = gauss[i, p] if ok else 0.0
                        trans[p] = next_trans if ok else tp
                    hits = 0
                    for p in range(npx):
                        hits += ev[p] > 0.0
                    if hits == 0:  # reaches none of the block's pixels: no colour, no place in the cache
                        continue
                    for ch in range(d):
                        value = col[j, ch]
                        for p in range(npx):
                            acc[ch, p] += w[p] * value
                    if store:
                        out_entry[cursor] = j
                        row = out_gauss[cursor]
                        for p in range(npx):
                            row[p] = ev[p]
                        cursor += 1
                if store:
                    out_live[block] = cursor - first
                block += 1
                for py in range(by, by_stop):
                    for px in range(bx, bx_stop):
                        p = (py - by) * BLOCK + (px - bx)
                        for ch in range(d):
                            out_color[cam, py, px, ch] = acc[ch, p]
                        out_trans[cam, py, px] = trans[p]


@njit(parallel=True, cache=True, fastmath={"reassoc", "contract", "arcp"})
def _backward(xy, conic, color, opac, offsets, flat_ids, tile_order, width, height, tile_size, tile_width, n_tiles,
              out_trans, out_live, out_entry, out_gauss, v_color, v_alpha, absgrad, grads):
    d = color.shape[1]
    npx = BLOCK * BLOCK
    bpt = blocks_per_tile(tile_size)
    for q in prange(tile_order.shape[0]):
        buf = grads[numba.get_thread_id()]  # private to this thread: no atomics needed
        t = tile_order[q]
        cam, x_start, y_start, x_stop, y_stop = _tile_bounds(t, n_tiles, tile_width, tile_size, width, height)
        g, _, col = _gather(t, xy, conic, opac, color, offsets, flat_ids)
        n = g.shape[1]
        local = np.zeros((n, N_FIXED + d))
        # per pixel of the block: centre, transmittance, dL/d(alpha_pix) T_N, behind (the sum over the Gaussians
        # behind the current one of w_j * (c_j . dL/dC)), alpha, 1 / (1 - alpha), weight, c . dL/dC, dL/d(sigma)
        fx, fy, trans, v_a_final, behind = np.empty(npx), np.empty(npx), np.empty(npx), np.empty(npx), np.empty(npx)
        al, inv, w, c_dot, v_sig = np.empty(npx), np.empty(npx), np.empty(npx), np.empty(npx), np.empty(npx)
        vc = np.empty((d, npx))
        cursor = offsets[t] * bpt
        block = t * bpt
        for by in range(y_start, y_stop, BLOCK):
            for bx in range(x_start, x_stop, BLOCK):
                first = cursor
                live = out_live[block]
                cursor += live
                block += 1
                if live == 0:
                    continue
                bx_stop = min(bx + BLOCK, x_stop)
                by_stop = min(by + BLOCK, y_stop)
                _block_centres(bx, by, fx, fy)
                for p in range(npx):  # pixels beyond the image's edge get no gradient
                    px, py = bx + p % BLOCK, by + p // BLOCK
                    inside = (px < bx_stop) & (py < by_stop)
                    trans_final = out_trans[cam, py, px] if inside else 1.0
                    trans[p] = trans_final
                    v_a_final[p] = v_alpha[cam, py, px] * trans_final if inside else 0.0
                    behind[p] = 0.0
                    for ch in range(d):
                        vc[ch, p] = v_color[cam, py, px, ch] if inside else 0.0
                for k in range(first + live - 1, first - 1, -1):
                    j = out_entry[k]
                    o = g[OPACITY, j]
                    ev = out_gauss[k]
                    for p in range(npx):  # a pixel it does not reach has exp(-sigma) 0, so alpha 0: nothing changes
                        alpha = min(ALPHA_MAX, o * np.float64(ev[p]))
                        inv_one_minus = 1.0 / (1.0 - alpha)
                        tp = trans[p] * inv_one_minus
                        trans[p] = tp
                        al[p], inv[p], w[p], c_dot[p] = alpha, inv_one_minus, alpha * tp, 0.0
                    for ch in range(d):
                        value = col[j, ch]
                        s = 0.0
                        for p in range(npx):
                            c_dot[p] += value * vc[ch, p]
                            s += w[p] * vc[ch, p]
                        local[j, N_FIXED + ch] += s
                    mx, my, a, b, c = g[X, j], g[Y, j], g[A, j], g[B, j], g[C, j]
                    # sums over the pixels of v_sigma * (dx, dy, dx^2 / 2, dx dy, dy^2 / 2) and dL/d(opacity); the
                    # gradient of the mean is the conic times the first two, so each pixel needs no more
                    s_dx = s_dy = s_xx = s_xy = s_yy = s_o = 0.0
                    for p in range(npx):
                        # dC/d(alpha) = T c - behind / (1 - alpha); d(alpha_pix)/d(alpha) = T_N / (1 - alpha)
                        v_alpha_j = trans[p] * c_dot[p] + (v_a_final[p] - behind[p]) * inv[p]
                        behind[p] += w[p] * c_dot[p]
                        e = np.float64(ev[p])
                        unclamped = o * e <= ALPHA_MAX  # the clamp kills the gradient, as in the reference
                        v_sigma = -al[p] * v_alpha_j if unclamped else 0.0
                        v_sig[p] = v_sigma
                        dx = mx - fx[p]
                        dy = my - fy[p]
                        s_dx += v_sigma * dx
                        s_dy += v_sigma * dy
                        s_xx += v_sigma * dx * dx
                        s_xy += v_sigma * dx * dy
                        s_yy += v_sigma * dy * dy
                        s_o += e * v_alpha_j if unclamped else 0.0
                    local[j, 0] += a * s_dx + b * s_dy
                    local[j, 1] += b * s_dx + c * s_dy
                    local[j, 2] += 0.5 * s_xx
                    local[j, 3] += s_xy
                    local[j, 4] += 0.5 * s_yy
                    local[j, 5] += s_o
                    if absgrad:  # AbsGS: the per-pixel gradients' absolute values, summed
                        s_ax = s_ay = 0.0
                        for p in range(npx):
                            dx = mx - fx[p]
                            dy = my - fy[p]
                            s_ax += abs(v_sig[p] * (a * dx + b * dy))
                            s_ay += abs(v_sig[p] * (b * dx + c * dy))
                        local[j, 6] += s_ax
                        local[j, 7] += s_ay
        s = offsets[t]
        for j in range(n):
            gid = flat_ids[s + j]
            for c in range(N_FIXED + d):
                buf[gid, c] += local[j, c]


@njit(cache=True)
def _frustum_limits(width, height, fx, fy, cx, cy):
    """The tangents the Jacobian's point is clamped to: 1.3x the field of view, as gsplat / 3DGS."""
    return (cx / fx + 0.3 * (0.5 * width / fx), (width - cx) / fx + 0.3 * (0.5 * width / fx),
            cy / fy + 0.3 * (0.5 * height / fy), (height - cy) / fy + 0.3 * (0.5 * height / fy))


@njit(cache=True)
def _unit_quat(quats, n):
    """Gaussian n's quaternion, normalised (F.normalize's eps), and the inverse of its norm."""
    qw, qx, qy, qz = float(quats[n, 0]), float(quats[n, 1]), float(quats[n, 2]), float(quats[n, 3])
    inv = 1.0 / max(math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz), 1e-12)
    return qw * inv, qx * inv, qy * inv, qz * inv, inv


@njit(cache=True)
def _rotation(qw, qx, qy, qz):
    """R(q) of a unit quaternion, row-major (9 values)."""
    xx, yy, zz, xy, xz, yz = qx * qx, qy * qy, qz * qz, qx * qy, qx * qz, qy * qz
    wx, wy, wz = qw * qx, qw * qy, qw * qz
    return (1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy), 2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
            2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy))


@njit(cache=True)
def _camera_factor(v, r, sx, sy, sz):
    """``W R diag(s)`` (row-major, 9 values): the camera-space covariance factor F, Sigma_cam = F F^T."""
    return (v[0, 0] * r[0] * sx + v[0, 1] * r[3] * sx + v[0, 2] * r[6] * sx,
            v[0, 0] * r[1] * sy + v[0, 1] * r[4] * sy + v[0, 2] * r[7] * sy,
            v[0, 0] * r[2] * sz + v[0, 1] * r[5] * sz + v[0, 2] * r[8] * sz,
            v[1, 0] * r[0] * sx + v[1, 1] * r[3] * sx + v[1, 2] * r[6] * sx,
            v[1, 0] * r[1] * sy + v[1, 1] * r[4] * sy + v[1, 2] * r[7] * sy,
            v[1, 0] * r[2] * sz + v[1, 1] * r[5] * sz + v[1, 2] * r[8] * sz,
            v[2, 0] * r[0] * sx + v[2, 1] * r[3] * sx + v[2, 2] * r[6] * sx,
            v[2, 0] * r[1] * sy + v[2, 1] * r[4] * sy + v[2, 2] * r[7] * sy,
            v[2, 0] * r[2] * sz + v[2, 1] * r[5] * sz + v[2, 2] * r[8] * sz)


@njit(cache=True)
def _to_camera(v, means, n):
    """Gaussian n's mean in camera coordinates."""
    px, py, pz = float(means[n, 0]), float(means[n, 1]), float(means[n, 2])
    return (v[0, 0] * px + v[0, 1] * py + v[0, 2] * pz + v[0, 3], v[1, 0] * px + v[1, 1] * py + v[1, 2] * pz + v[1, 3],
            v[2, 0] * px + v[2, 1] * py + v[2, 2] * pz + v[2, 3])


@njit(cache=True)
def _jacobian_rows(f, fx, fy, tx, ty, z):
    """The rows u, w of ``J F`` (J the perspective Jacobian at the clamped tangents), and ``u.u``, ``u.w``, ``w.w``:
    the 2D covariance before the low-pass."""
    us = (fx / z * (f[0] - tx * f[6]), fx / z * (f[1] - tx * f[7]), fx / z * (f[2] - tx * f[8]))
    ws = (fy / z * (f[3] - ty * f[6]), fy / z * (f[4] - ty * f[7]), fy / z * (f[5] - ty * f[8]))
    return (us, ws, us[0] * us[0] + us[1] * us[1] + us[2] * us[2], us[0] * ws[0] + us[1] * ws[1] + us[2] * ws[2],
            ws[0] * ws[0] + ws[1] * ws[1] + ws[2] * ws[2])


@njit(cache=True)
def _column_vjp(v, u, w, f2, g00, g01, g11, fx, fy, tx, ty, z):
    """One column of ``J F`` (entries u, w; F's third row f2) back to that column of ``M = R diag(s)`` (3 values)
    and its shares of the tangents' and the depth's gradients."""
    gu = 2.0 * u * g00 + w * g01
    gw = 2.0 * w * g11 + u * g01
    gf0, gf1, gf2 = gu * fx / z, gw * fy / z, -(gu * fx * tx + gw * fy * ty) / z
    return (v[0, 0] * gf0 + v[1, 0] * gf1 + v[2, 0] * gf2, v[0, 1] * gf0 + v[1, 1] * gf1 + v[2, 1] * gf2,
            v[0, 2] * gf0 + v[1, 2] * gf1 + v[2, 2] * gf2, -gu * fx / z * f2, -gw * fy / z * f2,
            -(gu * u + gw * w) / z)


@njit(parallel=True, cache=True)
def _project(means, quats, scales, viewmats, Ks, width, height, near_plane, far_plane, eps2d, radius_clip,
             out_xy, out_conic, out_depth, out_radii, out_comp):
    """:func:`sgloc_colmap.render.projection.project_gaussians` per Gaussian, in float64; culled entries stay 0."""
    for cam in range(viewmats.shape[0]):
        v = viewmats[cam].astype(np.float64)
        fx, fy, cx, cy = float(Ks[cam, 0, 0]), float(Ks[cam, 1, 1]), float(Ks[cam, 0, 2]), float(Ks[cam, 1, 2])
        lim_x_neg, lim_x_pos, lim_y_neg, lim_y_pos = _frustum_limits(width, height, fx, fy, cx, cy)
        for n in prange(means.shape[0]):
            x, y, z = _to_camera(v, means, n)
            out_depth[cam, n] = z
            if not (near_plane < z < far_plane):
                continue
            qw, qx, qy, qz, _ = _unit_quat(quats, n)
            f = _camera_factor(v, _rotation(qw, qx, qy, qz), float(scales[n, 0]), float(scales[n, 1]),
                               float(scales[n, 2]))
            tx = min(max(x / z, -lim_x_neg), lim_x_pos)
            ty = min(max(y / z, -lim_y_neg), lim_y_pos)
            _, _, c00, c01, c11 = _jacobian_rows(f, fx, fy, tx, ty, z)
            det_orig = c00 * c11 - c01 * c01
            c00 += eps2d
            c11 += eps2d
            det = c00 * c11 - c01 * c01
            mx, my = fx * x / z + cx, fy * y / z + cy
            b = 0.5 * (c00 + c11)
            radius = math.ceil(3.0 * math.sqrt(max(b + math.sqrt(max(b * b - det, 0.01)), 0.0)))
            if not (det > 0 and radius > radius_clip and mx + radius > 0 and mx - radius < width
                    and my + radius > 0 and my - radius < height):
                continue
            out_xy[cam, n, 0], out_xy[cam, n, 1] = mx, my
            out_conic[cam, n, 0], out_conic[cam, n, 1], out_conic[cam, n, 2] = c11 / det, -c01 / det, c00 / det
            out_radii[cam, n] = radius
            out_comp[cam, n] = math.sqrt(max(det_orig / det, 0.0))


@njit(parallel=True, cache=True)
def _project_vjp(means, quats, scales, viewmats, Ks, width, height, eps2d, radii, v_xy, v_conic, v_depth, v_comp,
                 g_means, g_quats, g_scales):
    """The gradients of :func:`_project`'s outputs to the Gaussians (the cameras held fixed), summed over the
    cameras into ``g_means`` [N, 3], ``g_quats`` [N, 4] and ``g_scales`` [N, 3]. As the autograd of the reference:
    a culled Gaussian gets its depth's gradient alone, and a clamped tangent passes none."""
    for cam in range(viewmats.shape[0]):
        v = viewmats[cam].astype(np.float64)
        fx, fy, cx, cy = float(Ks[cam, 0, 0]), float(Ks[cam, 1, 1]), float(Ks[cam, 0, 2]), float(Ks[cam, 1, 2])
        lim_x_neg, lim_x_pos, lim_y_neg, lim_y_pos = _frustum_limits(width, height, fx, fy, cx, cy)
        for n in prange(means.shape[0]):
            gx, gy, gz = 0.0, 0.0, float(v_depth[cam, n])
            if radii[cam, n] > 0:
                x, y, z = _to_camera(v, means, n)
                qw, qx, qy, qz, inv_norm = _unit_quat(quats, n)
                sx, sy, sz = float(scales[n, 0]), float(scales[n, 1]), float(scales[n, 2])
                r = _rotation(qw, qx, qy, qz)
                f = _camera_factor(v, r, sx, sy, sz)
                tx_raw, ty_raw = x / z, y / z
                tx = min(max(tx_raw, -lim_x_neg), lim_x_pos)
                ty = min(max(ty_raw, -lim_y_neg), lim_y_pos)
                us, ws, c00, c01, c11 = _jacobian_rows(f, fx, fy, tx, ty, z)
                det_orig = c00 * c11 - c01 * c01
                c00 += eps2d
                c11 += eps2d
                det = c00 * c11 - c01 * c01
                # conic = (c11, -c01, c00) / det
                ga, gb, gc = float(v_conic[cam, n, 0]), float(v_conic[cam, n, 1]), float(v_conic[cam, n, 2])
                g_det = -(ga * c11 - gb * c01 + gc * c00) / (det * det)
                g00, g11, g01 = gc / det, ga / det, -gb / det
                ratio = det_orig / det
                if ratio > 0.0:  # compensation sqrt(det_orig / det), clamped at 0 as the reference
                    g_ratio = float(v_comp[cam, n]) * 0.5 / math.sqrt(ratio)
                    g_orig = g_ratio / det
                    g_det -= g_ratio * ratio / det
                    g00 += g_orig * (c11 - eps2d)
                    g11 += g_orig * (c00 - eps2d)
                    g01 -= 2.0 * g_orig * c01
                g00 += g_det * c11
                g11 += g_det * c00
                g01 -= 2.0 * g_det * c01
                # the columns of J F back to those of M (a*, b*, c*), the tangents and the depth
                a0, a1, a2, g_tx, g_ty, g_z = _column_vjp(v, us[0], ws[0], f[6], g00, g01, g11, fx, fy, tx, ty, z)
                b0, b1, b2, h_tx, h_ty, h_z = _column_vjp(v, us[1], ws[1], f[7], g00, g01, g11, fx, fy, tx, ty, z)
                c0, c1, c2, k_tx, k_ty, k_z = _column_vjp(v, us[2], ws[2], f[8], g00, g01, g11, fx, fy, tx, ty, z)
                g_tx, g_ty, gz = g_tx + h_tx + k_tx, g_ty + h_ty + k_ty, gz + g_z + h_z + k_z
                if -lim_x_neg <= tx_raw <= lim_x_pos:
                    gx += g_tx / z
                    gz -= g_tx * tx_raw / z
                if -lim_y_neg <= ty_raw <= lim_y_pos:
                    gy += g_ty / z
                    gz -= g_ty * ty_raw / z
                gmx, gmy = float(v_xy[cam, n, 0]), float(v_xy[cam, n, 1])
                gx += gmx * fx / z
                gy += gmy * fy / z
                gz -= (gmx * fx * x + gmy * fy * y) / (z * z)
                # M = R diag(s)
                g_scales[n, 0] += a0 * r[0] + a1 * r[3] + a2 * r[6]
                g_scales[n, 1] += b0 * r[1] + b1 * r[4] + b2 * r[7]
                g_scales[n, 2] += c0 * r[2] + c1 * r[5] + c2 * r[8]
                g00r, g01r, g02r = a0 * sx, b0 * sy, c0 * sz  # R's gradient, row-major
                g10r, g11r, g12r = a1 * sx, b1 * sy, c1 * sz
                g20r, g21r, g22r = a2 * sx, b2 * sy, c2 * sz
                # R(q) of the unit quaternion, then the normalisation
                gqw = 2.0 * (-qz * g01r + qy * g02r + qz * g10r - qx * g12r - qy * g20r + qx * g21r)
                gqx = 2.0 * (qy * g01r + qz * g02r + qy * g10r - 2 * qx * g11r - qw * g12r + qz * g20r + qw * g21r
                             - 2 * qx * g22r)
                gqy = 2.0 * (-2 * qy * g00r + qx * g01r + qw * g02r + qx * g10r + qz * g12r - qw * g20r + qz * g21r
                             - 2 * qy * g22r)
                gqz = 2.0 * (-2 * qz * g00r - qw * g01r + qx * g02r + qw * g10r - 2 * qz * g11r + qy * g12r
                             + qx * g20r + qy * g21r)
                dot = qw * gqw + qx * gqx + qy * gqy + qz * gqz
                g_quats[n, 0] += (gqw - qw * dot) * inv_norm
                g_quats[n, 1] += (gqx - qx * dot) * inv_norm
                g_quats[n, 2] += (gqy - qy * dot) * inv_norm
                g_quats[n, 3] += (gqz - qz * dot) * inv_norm
            for i in range(3):  # means_c = W p + t
                g_means[n, i] += v[0, i] * gx + v[1, i] * gy + v[2, i] * gz


class _ProjectGaussians(torch.autograd.Function):
    """:func:`_project` with :func:`_project_vjp` as its backward (gradients to the Gaussians only)."""

    @staticmethod
    def forward(ctx, means: Tensor, quats: Tensor, scales: Tensor, viewmats: Tensor, Ks: Tensor, width: int,
                height: int, near_plane: float, far_plane: float, eps2d: float,
                radius_clip: float) -> tuple[Tensor, ...]:
        c, n = viewmats.shape[0], means.shape[0]
        dtype = means.dtype
        arrays = [t.detach().contiguous().numpy() for t in (means, quats, scales, viewmats, Ks)]
        xy, conic = torch.zeros(c, n, 2, dtype=dtype), torch.zeros(c, n, 3, dtype=dtype)
        depth, comp = torch.zeros(c, n, dtype=dtype), torch.zeros(c, n, dtype=dtype)
        radii = torch.zeros(c, n, dtype=torch.int32)
        _project(*arrays, width, height, float(near_plane), float(far_plane), float(eps2d), float(radius_clip),
                 xy.numpy(), conic.numpy(), depth.numpy(), radii.numpy(), comp.numpy())
        ctx.mark_non_differentiable(radii)
        if any(ctx.needs_input_grad[:3]):
            ctx.save_for_backward(means, quats, scales, viewmats, Ks, radii)
            ctx.image = (width, height, float(eps2d))
        return xy, conic, depth, radii, comp

    @staticmethod
    def backward(ctx, v_xy: Tensor, v_conic: Tensor, v_depth: Tensor, _v_radii: Tensor, v_comp: Tensor):
        means, quats, scales, viewmats, Ks, radii = ctx.saved_tensors
        arrays = [t.detach().contiguous().numpy() for t in (means, quats, scales, viewmats, Ks)]
        grads = [np.zeros(t.shape) for t in (means, quats, scales)]
        _project_vjp(*arrays, *ctx.image, radii.numpy(),
                     *(g.detach().contiguous().numpy() for g in (v_xy, v_conic, v_depth, v_comp)), *grads)
        g_means, g_quats, g_scales = (torch.from_numpy(g).to(means.dtype) for g in grads)
        return g_means, g_quats, g_scales, None, None, None, None, None, None, None, None


def project_gaussians(means: Tensor, quats: Tensor, scales: Tensor, viewmats: Tensor, Ks: Tensor, width: int,
                      height: int, near_plane: float = 0.01, far_plane: float = 1e10, eps2d: float = 0.3,
                      radius_clip: float = 0.0, compensate: bool = False) -> Projection:
    """:func:`sgloc_colmap.render.projection.project_gaussians` fused into one pass per Gaussian, differentiable
    w.r.t. means, quats and scales, not the cameras (same arguments, shapes and culling; float64 inside, so values
    differ from the float32 reference by its round-off)."""
    if torch.is_grad_enabled() and (viewmats.requires_grad or Ks.requires_grad):
        raise ValueError("backend_cpu.project_gaussians gives no gradient to viewmats or Ks: project with "
                         "sgloc_colmap.render.projection.project_gaussians")
    xy, conic, depth, radii, comp = _ProjectGaussians.apply(means, quats, scales, viewmats, Ks, width, height,
                                                            near_plane, far_plane, eps2d, radius_clip)
    cam_centres = torch.linalg.inv(viewmats.detach())[:, :3, 3]
    return Projection(means2d=xy, conics=conic, depths=depth, radii=radii, cam_centres=cam_centres,
                      compensations=comp if compensate else None)


class _Tiles(NamedTuple):
    """Binning and schedule, in the argument order the kernels take after the Gaussian arrays."""

    offsets: np.ndarray  # [C*T+1] int64
    flat_ids: np.ndarray  # [n_isects] int32
    tile_order: np.ndarray  # [n_nonempty_tiles] int64, most Gaussians first
    width: int
    height: int
    tile_size: int
    tile_width: int
    n_tiles: int  # per camera


class _Rasterize2D(torch.autograd.Function):
    """Composite binned 2D Gaussians with the numba kernels; analytic backward."""

    @staticmethod
    def forward(ctx, means2d: Tensor, conics: Tensor, colors: Tensor, opacities: Tensor, tiles: _Tiles,
                absgrad: Optional[Tensor]) -> tuple[Tensor, Tensor]:
        c, n, d = colors.shape
        width, height = tiles.width, tiles.height
        arrays = _as_numpy(means2d, conics, colors, opacities)
        out_color = np.zeros((c, height, width, d), arrays[2].dtype)
        out_trans = np.ones((c, height, width))
        # without a backward pass to follow (no input needs a gradient), nothing is cached
        store = any(ctx.needs_input_grad[:4])
        blocks = blocks_per_tile(tiles.tile_size)
        entries = tiles.offsets[-1] * blocks if store else 0
        cache = (np.empty(len(tiles.offsets) * blocks if store else 0, np.int32), np.empty(entries, np.int32),
                 np.empty((entries, BLOCK * BLOCK), np.float32))
        with numba.parallel_chunksize(1):
            _forward(*arrays, *tiles, out_color, out_trans, *cache)
        if store:
            ctx.save_for_backward(means2d, conics, colors, opacities)
            ctx.tiles, ctx.absgrad = tiles, absgrad
            ctx.pixels = (out_trans, *cache)
        alphas = torch.from_numpy(1.0 - out_trans).to(colors.dtype)[..., None]
        return torch.from_numpy(out_color), alphas

    @staticmethod
    def backward(ctx, v_color: Optional[Tensor], v_alpha: Optional[Tensor]):
        means2d, conics, colors, opacities = ctx.saved_tensors
        c, n, d = colors.shape
        width, height = ctx.tiles.width, ctx.tiles.height
        if v_color is None:
            v_color = colors.new_zeros(c, height, width, d)
        if v_alpha is None:
            v_alpha = colors.new_zeros(c, height, width, 1)
        arrays = _as_numpy(means2d, conics, colors, opacities)
        grads = np.zeros((numba.get_num_threads(), c * n, N_FIXED + d), arrays[2].dtype)
        with numba.parallel_chunksize(1):
            _backward(*arrays, *ctx.tiles, *ctx.pixels, v_color.detach().contiguous().numpy(),
                      v_alpha.detach()[..., 0].contiguous().numpy(), ctx.absgrad is not None, grads)
        g = torch.from_numpy(grads.sum(0))
        if ctx.absgrad is not None:
            ctx.absgrad += g[:, 6:8].reshape(c, n, 2)
        return (g[:, 0:2].reshape(c, n, 2), g[:, 2:5].reshape(c, n, 3), g[:, N_FIXED:].reshape(c, n, d),
                g[:, 5].reshape(c, n), None, None)


def _as_numpy(means2d: Tensor, conics: Tensor, colors: Tensor, opacities: Tensor) -> tuple[np.ndarray, ...]:
    """Contiguous [C*N, k] (or [C*N]) numpy views of the kernels' inputs."""
    c, n, _ = colors.shape
    flat = [t.detach().reshape(c * n, t.shape[-1]) for t in (means2d, conics, colors)]
    return tuple(t.contiguous().numpy() for t in (*flat, opacities.detach().reshape(c * n)))


def rasterize_2d(
    means2d: Tensor,
    conics: Tensor,
    colors: Tensor,
    opacities: Tensor,
    rects: Tensor,
    depths: Tensor,
    width: int,
    height: int,
    tile_size: int,
    absgrad: Optional[Tensor] = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Bin and composite 2D Gaussians with the numba kernels (same contract as ``backend_torch.rasterize_2d``).

    Args:
        means2d: [C, N, 2]; conics: [C, N, 3]; colors: [C, N, D]; opacities: [C, N] (CPU tensors).
        rects: [C, N, 4] tile rectangles; depths: [C, N] sort keys.
        width, height, tile_size: image size and tile edge in pixels.
        absgrad: optional zeros [C, N, 2]; the backward pass adds per-pixel absolute means2d gradients into it.

    Returns:
        [C, H, W, D] accumulated colours, [C, H, W, 1] alphas (no background), ``offsets`` [C * T + 1] and
        ``flatten_ids`` [n_isects].
    """
    c, n, _ = colors.shape
    tile_width, tile_height = tile_grid(width, height, tile_size)
    n_tiles = tile_width * tile_height
    rects_np = rects.reshape(-1, 4).numpy()
    depths_np = depths.detach().reshape(-1).numpy()
    visible = np.flatnonzero((rects_np[:, 2] > rects_np[:, 0]) & (rects_np[:, 3] > rects_np[:, 1]))
    order = visible[np.argsort(depths_np[visible], kind="stable")]
    offsets, flat_ids = _bin(rects_np, order, n, n_tiles, c, tile_width)
    costs = np.diff(offsets)
    nonempty = np.flatnonzero(costs)
    tile_order = nonempty[np.argsort(-costs[nonempty], kind="stable")]
    tiles = _Tiles(offsets, flat_ids, tile_order, width, height, tile_size, tile_width, n_tiles)
    color_out, alpha_out = _Rasterize2D.apply(means2d, conics, colors, opacities, tiles, absgrad)
    return color_out, alpha_out, torch.from_numpy(offsets), torch.from_numpy(flat_ids.astype(np.int64))
