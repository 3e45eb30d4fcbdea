"""Compiled loops over a scene's triangles: the error of each triangle's plane as Embree tests
rays against it (:func:`torch_affinity.scene.triangle_errors`), one pass without temporaries
(a 1.3 M-triangle sphere: 34 ms, against 0.62 s in numpy array operations, paid by the first
gather of every new scene). Compiled with ``cache=True`` like the engine's kernels.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, error_model="numpy")
def triangle_errors(vertices, faces, ulps, out):
    """``out[f] = ulps * sum_k |n_k| ulp32(range_k)`` for each of the (F, 3) int ``faces`` of the
    (V, 3) float ``vertices`` (their coordinates as float32; 0 for a degenerate triangle);
    ``out``: (F,) float64 (``scene.triangle_errors``)."""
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
            out[f] = 0.0
            continue
        rx = np.float32(max(ax, bx, cx) - min(ax, bx, cx))
        ry = np.float32(max(ay, by, cy) - min(ay, by, cy))
        rz = np.float32(max(az, bz, cz) - min(az, bz, cz))
        e = abs(nx) / norm * np.float64(np.nextafter(rx, up) - rx) + abs(ny) / norm * np.float64(np.nextafter(ry, up) - ry)
        out[f] = ulps * (e + abs(nz) / norm * np.float64(np.nextafter(rz, up) - rz))
