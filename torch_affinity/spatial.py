"""Spatial order of shading points, and how much each point trusts its group, for shared learning.

With ``AffinitySampler(share="group")`` the gather reorders the points so that consecutive points
are neighbours (:func:`spatial_order`), cuts them into groups of ``share_size``, and lets every
point's acceptance use its group's rays of earlier rounds, weighted by :func:`share_weights`.
"""

from __future__ import annotations

import numpy as np
import torch

NORMAL_CLASSES = 4
"""Octahedral bins per side of the normal classes points are first sorted by (16 classes)."""

POSITION_BITS = 16
"""Bits per axis of the quantised positions of the Morton code."""


def _spread_bits(x: np.ndarray) -> np.ndarray:
    """Bits 0..15 of ``x`` (int64) moved to bits 0, 3, 6, ..., 45 (two zero bits between)."""
    x = x & 0xFFFF
    x = (x | (x << 16)) & 0x0000FF0000FF
    x = (x | (x << 8)) & 0x00F00F00F00F
    x = (x | (x << 4)) & 0x0C30C30C30C3
    x = (x | (x << 2)) & 0x249249249249
    return x


def morton_codes(positions: torch.Tensor) -> torch.Tensor:
    """Morton codes (P,) int64 of positions (P, 3) quantised to 16 bits per axis over the cube
    that bounds them (one scale for the three axes, so that cells are cubes)."""
    p = positions.to(torch.float64).numpy()
    lo = p.min(0)
    extent = float((p.max(0) - lo).max())
    q = np.rint((p - lo) / max(extent, 1e-300) * ((1 << POSITION_BITS) - 1)).astype(np.int64)
    return torch.from_numpy(_spread_bits(q[:, 0]) | (_spread_bits(q[:, 1]) << 1) | (_spread_bits(q[:, 2]) << 2))


def spatial_order(positions: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """A permutation (P,) int64 putting points of one normal class (a 4 x 4 octahedral bin of the
    world normal) together, in Morton order of position within a class: consecutive points are
    near each other and face about the same way. Deterministic (a stable sort of the keys)."""
    from .samplers.product import octahedral_bin

    if positions.shape[0] == 0:
        return torch.zeros(0, dtype=torch.int64)
    n = torch.nn.functional.normalize(normals.to(torch.float64), dim=1)
    key = (octahedral_bin(n, NORMAL_CLASSES).numpy() << (3 * POSITION_BITS)) | morton_codes(positions).numpy()
    return torch.from_numpy(np.argsort(key, kind="stable"))


def share_weights(positions: torch.Tensor, normals: torch.Tensor, size: int) -> torch.Tensor:
    """Each point's weight lambda (P,) float64 in [0, 1] of its group's evidence, for groups of
    ``size`` consecutive points: ``max(0, n . n_g)^2 exp(-|x - x_g|^2 / (2 r_g^2))`` with ``n_g`` the
    group's mean normal, ``x_g`` its centroid and ``r_g^2`` its mean squared distance to it, so a
    point far from its group or facing away from it leans on its own rays."""
    P = positions.shape[0]
    if P == 0:
        return torch.zeros(0, dtype=torch.float64)
    x = positions.to(torch.float64).numpy()
    n = torch.nn.functional.normalize(normals.to(torch.float64), dim=1).numpy()
    group = np.arange(P) // size
    starts = np.arange(0, P, size)
    count = np.bincount(group).astype(np.float64)
    centre = np.add.reduceat(x, starts, axis=0) / count[:, None]
    mean_n = np.add.reduceat(n, starts, axis=0)
    mean_n /= np.maximum(np.sqrt((mean_n * mean_n).sum(1)), 1e-12)[:, None]
    d2 = ((x - centre[group]) ** 2).sum(1)
    r2 = np.bincount(group, weights=d2) / count
    facing = np.maximum((n * mean_n[group]).sum(1), 0.0) ** 2
    near = np.exp(-d2 / np.maximum(2.0 * r2[group], 1e-300))
    return torch.from_numpy(np.where(count[group] > 1, facing * near, 0.0))
