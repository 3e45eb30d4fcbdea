"""Compiled loops of :mod:`torch_affinity.spatial`: the sort keys of the spatial order and the
share weights, one pass over the points each (the numpy and torch versions they replaced cost
0.7 ms a 1024-point gather in small array operations, about 5% of a group gather on open sky).

Both compile with ``cache=True`` like the engine's kernels, the first time shared learning runs.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_jit = njit(cache=True, nogil=True, error_model="numpy")


@_jit
def _spread_bits(x):
    """Bits 0..15 of ``x`` moved to bits 0, 3, 6, ..., 45 (two zero bits between)."""
    x = x & 0xFFFF
    x = (x | (x << 16)) & 0x0000FF0000FF
    x = (x | (x << 8)) & 0x00F00F00F00F
    x = (x | (x << 4)) & 0x0C30C30C30C3
    x = (x | (x << 2)) & 0x249249249249
    return x


@_jit
def order_keys(positions, normals, classes, bits):
    """Sort keys (P,) int64: the normal's class, a ``classes x classes`` octahedral bin of the
    normalised normal (``samplers.product.octahedral_bin``), above the Morton code of the position
    quantised to ``bits`` bits per axis over the cube that bounds the points.

    Args:
        positions: (P, 3) float64; normals: (P, 3) float64 (not necessarily unit);
        classes: octahedral bins per side; bits: bits per axis (at most 16).
    """
    P = positions.shape[0]
    keys = np.empty(P, np.int64)
    if P == 0:
        return keys
    lo = np.empty(3)
    hi = np.empty(3)
    for k in range(3):
        lo[k] = positions[0, k]
        hi[k] = positions[0, k]
    for i in range(P):
        for k in range(3):
            v = positions[i, k]
            lo[k] = min(lo[k], v)
            hi[k] = max(hi[k], v)
    extent = max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2])
    scale = float((1 << bits) - 1) / max(extent, 1e-300)
    for i in range(P):
        x, y, z = normals[i, 0], normals[i, 1], normals[i, 2]
        length = max(math.sqrt(x * x + y * y + z * z), 1e-12)
        x, y, z = x / length, y / length, z / length
        s = max(abs(x) + abs(y) + abs(z), 1e-300)
        x, y, z = x / s, y / s, z / s
        u, v = x, y
        if z < 0:  # the lower hemisphere folded into the corners
            u = (1.0 - abs(y)) * (1.0 if x >= 0 else -1.0)
            v = (1.0 - abs(x)) * (1.0 if y >= 0 else -1.0)
        col = min(max(int((u + 1.0) * (0.5 * classes)), 0), classes - 1)
        row = min(max(int((v + 1.0) * (0.5 * classes)), 0), classes - 1)
        code = 0
        for k in range(3):
            q = np.int64(np.rint((positions[i, k] - lo[k]) * scale))
            code |= _spread_bits(q) << k
        keys[i] = ((row * classes + col) << (3 * bits)) | code
    return keys


@_jit
def share_weights(positions, normals, size):
    """``spatial.share_weights`` of points (P, 3) float64 and normals (P, 3) float64 in groups of
    ``size`` consecutive points: (P,) float64."""
    P = positions.shape[0]
    out = np.zeros(P)
    unit = np.empty((P, 3))
    for i in range(P):
        length = max(math.sqrt(normals[i, 0] ** 2 + normals[i, 1] ** 2 + normals[i, 2] ** 2), 1e-12)
        for k in range(3):
            unit[i, k] = normals[i, k] / length
    for g0 in range(0, P, size):
        g1 = min(P, g0 + size)
        count = g1 - g0
        if count < 2:
            continue
        c = np.zeros(3)
        m = np.zeros(3)
        for i in range(g0, g1):
            for k in range(3):
                c[k] += positions[i, k]
                m[k] += unit[i, k]
        ml = max(math.sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2]), 1e-12)
        for k in range(3):
            c[k] /= count
            m[k] /= ml
        r2 = 0.0
        for i in range(g0, g1):  # each point's squared distance to the centroid, for now in out
            out[i] = (positions[i, 0] - c[0]) ** 2 + (positions[i, 1] - c[1]) ** 2 + (positions[i, 2] - c[2]) ** 2
            r2 += out[i]
        r2 /= count
        for i in range(g0, g1):
            facing = max(unit[i, 0] * m[0] + unit[i, 1] * m[1] + unit[i, 2] * m[2], 0.0)
            out[i] = facing * facing * math.exp(-out[i] / max(2.0 * r2, 1e-300))
    return out
