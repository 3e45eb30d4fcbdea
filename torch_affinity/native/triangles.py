"""Compiled loops over a scene's triangles: the largest error of their planes as Embree tests
rays against them (:func:`torch_affinity.scene.triangle_errors`), one pass without temporaries
(a 1.3 M-triangle mesh: 8 ms, against 0.5 s in numpy array operations, paid by the first
gather of every new scene). Compiled with ``cache=True`` like the engine's kernels.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, error_model="numpy")
def largest_triangle_error(vertices, faces, ulps):
    """``max`` over the (F, 3) int ``faces`` of (V, 3) float32 ``vertices`` of
    ``ulps * sum_k |n_k| ulp32(range_k)`` (``scene.triangle_errors``; 0 for degenerate ones)."""
    best = 0.0
    up = np.float32(np.inf)
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        ax, ay, az = np.float64(vertices[a, 0]), np.float64(vertices[a, 1]), np.float64(vertices[a, 2])
        bx, by, bz = np.float64(vertices[b, 0]), np.float64(vertices[b, 1]), np.float64(vertices[b, 2])
        cx, cy, cz = np.float64(vertices[c, 0]), np.float64(vertices[c, 1]), np.float64(vertices[c, 2])
        ux, uy, uz = bx - ax, by - ay, bz - az
        vx, vy, vz = cx - ax, cy - ay, cz - az
        nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
        norm = math.sqrt(nx * nx + ny * ny + nz * nz)
        if norm == 0.0:
            continue
        rx = np.float32(max(ax, bx, cx) - min(ax, bx, cx))
        ry = np.float32(max(ay, by, cy) - min(ay, by, cy))
        rz = np.float32(max(az, bz, cz) - min(az, bz, cz))
        e = abs(nx) / norm * np.float64(np.nextafter(rx, up) - rx) + abs(ny) / norm * np.float64(np.nextafter(ry, up) - ry)
        e = ulps * (e + abs(nz) / norm * np.float64(np.nextafter(rz, up) - rz))
        if e > best:
            best = e
    return best
