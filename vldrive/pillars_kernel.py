"""Dynamic PointPillars as one compiled pass per frame (numba), for the encoder's fast path.

What `PointPillarNet.forward` computes, in three steps: `decorate` buckets each in-range
point into its pillar (float32 arithmetic, truncation) and decorates it with the pillar mean
and the (swapped) pillar centre in one compiled pass per frame; the 9→C→C PointNet runs as
two GEMMs (torch); `scatter` max-pools per pillar and writes the canvas with the original's
clamping of index G onto G-1 (the larger index wins the cell). The torch version of the first
and last steps makes ~30 full passes over the points' arrays (sort, gathers, scatters), which
are memory-bound on this VM: its pillars took 4–6 ms per frame of 20,000 points, half of the
bf16 encoder. (Fusing the PointNet into the compiled loop as well was slower: the per-point
16-wide loops did not vectorise.)

Compiled with ``nogil=True``: the engine's workers and the transports keep running while a
frame's pillars are built. numba is optional: without it (or with ``VLDRIVE_NO_NUMBA=1``) the
fast path uses the torch implementation (`vldrive.fast_encoder.FastPillars`).
"""
from __future__ import annotations

import os

import numpy as np

try:
    if os.environ.get("VLDRIVE_NO_NUMBA"):
        raise ImportError("disabled by VLDRIVE_NO_NUMBA")
    import numba
    AVAILABLE = True
except ImportError:          # pragma: no cover - exercised where numba is absent
    numba = None
    AVAILABLE = False


def _decorate(pts, counts, lo, ppm, grid_size, feats, cells, offsets):
    """Pass 1 of every frame: bucket the in-range points and decorate each.

    pts (B, P, 4) float32, counts (B,) valid rows, lo (4,) float32 = min_x, max_x, min_y,
    max_y, ppm float32 → feats (≥ N, 9) float32 decorated points in frame order (x, y, z, i,
    offsets to the pillar mean, offsets to the swapped pillar centre), cells (≥ N,) int64
    = b·S² + ix·S + iy, offsets (B + 1,) int64: frame b's points are rows
    offsets[b]:offsets[b+1]; returns N."""
    B = pts.shape[0]
    S = grid_size + 1
    min_x, max_x, min_y, max_y = lo[0], lo[1], lo[2], lo[3]
    P = pts.shape[1]
    mean = np.zeros((S * S, 3), np.float32)
    n_in = np.zeros(S * S, np.int64)
    pix = np.empty(P, np.int64)
    piy = np.empty(P, np.int64)
    src = np.empty(P, np.int64)
    touched = np.empty(P, np.int64)
    N = 0
    offsets[0] = 0
    for b in range(B):
        n, n_touched = 0, 0
        for i in range(counts[b]):
            x = pts[b, i, 0]
            y = pts[b, i, 1]
            if not (x >= min_x and x < max_x and y >= min_y and y < max_y):
                continue
            ix = np.int64((x - min_x) * ppm)      # float32 ops, then truncation (x ≥ min)
            iy = np.int64((y - min_y) * ppm)
            k = ix * S + iy
            src[n] = i
            pix[n] = ix
            piy[n] = iy
            cells[N + n] = b * S * S + k
            n += 1
            if n_in[k] == 0:
                touched[n_touched] = k
                n_touched += 1
            n_in[k] += 1
            mean[k, 0] += x
            mean[k, 1] += y
            mean[k, 2] += pts[b, i, 2]
        for t in range(n_touched):                # sums → means, once per pillar
            k = touched[t]
            cnt = np.float32(n_in[k])
            mean[k, 0] = mean[k, 0] / cnt
            mean[k, 1] = mean[k, 1] / cnt
            mean[k, 2] = mean[k, 2] / cnt
        for m in range(n):
            i = src[m]
            k = cells[N + m] - b * S * S
            x = pts[b, i, 0]
            y = pts[b, i, 1]
            z = pts[b, i, 2]
            row = feats[N + m]
            row[0] = x
            row[1] = y
            row[2] = z
            row[3] = pts[b, i, 3]
            row[4] = x - mean[k, 0]
            row[5] = y - mean[k, 1]
            row[6] = z - mean[k, 2]
            # QUIRK of the original: the x-centre comes from iy with min_x, the y-centre
            # from ix with min_y
            row[7] = x - (np.float32(piy[m]) / ppm + min_x)
            row[8] = y - (np.float32(pix[m]) / ppm + min_y)
        for t in range(n_touched):
            k = touched[t]
            n_in[k] = 0
            mean[k, 0] = 0
            mean[k, 1] = 0
            mean[k, 2] = 0
        N += n
        offsets[b + 1] = N
    return N


def _scatter(f, cells, offsets, grid_size, out):
    """Max-pool the PointNet outputs f (N, C) (≥ 0, after the ReLU) per pillar and write the
    canvas out (B, G, G, C) (zeros): canvas[b, G-1-ix, iy] = pillar(b, ix, iy). Frame b's
    points are rows offsets[b]:offsets[b+1]. Index G clamps onto G-1 and, as in the
    original's write in increasing (ix, iy) order, the larger index wins the cell."""
    B = out.shape[0]
    G = grid_size
    S = G + 1
    C = f.shape[1]
    pillar = np.zeros((S * S, C), f.dtype)        # one frame's pillars: stays in cache
    seen = np.zeros(S * S, np.bool_)
    for b in range(B):
        base = b * S * S
        for m in range(offsets[b], offsets[b + 1]):
            k = cells[m] - base
            seen[k] = True
            for c in range(C):
                if f[m, c] > pillar[k, c]:
                    pillar[k, c] = f[m, c]
        for ix in range(S):
            r = G - 1 - ix if ix < G else 0
            for iy in range(S):
                k = ix * S + iy
                if not seen[k]:
                    continue
                col = iy if iy < G else G - 1
                for c in range(C):
                    out[b, r, col, c] = pillar[k, c]
                    pillar[k, c] = 0
                seen[k] = False


if AVAILABLE:
    decorate = numba.njit(nogil=True, cache=True)(_decorate)
    scatter = numba.njit(nogil=True, cache=True)(_scatter)
else:                        # pragma: no cover
    decorate = scatter = None
