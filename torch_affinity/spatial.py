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


def _points(positions: torch.Tensor, normals: torch.Tensor, checked: bool) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) float64 arrays of points and unit normals, checked as the gather checks them (the
    compiled loops read ``P`` rows of both, and square the coordinates) unless ``checked``: the
    gather's own, which it checked already (normalising them again could move their last bits)."""
    from .validation import check_points

    if not checked:
        positions, normals = check_points(positions, normals)
    return np.ascontiguousarray(positions.to(torch.float64).numpy()), np.ascontiguousarray(normals.to(torch.float64).numpy())


def spatial_order(positions: torch.Tensor, normals: torch.Tensor, checked: bool = False) -> torch.Tensor:
    """A permutation (P,) int64 putting points of one normal class (a 4 x 4 octahedral bin of the
    world normal) together, in Morton order of position within a class (positions quantised to
    16 bits per axis over the cube that bounds them): consecutive points are near each other and
    face about the same way. Deterministic (a stable sort of the keys, compiled:
    :func:`torch_affinity.native.spatial.order_keys`). ``checked``: the points are
    ``check_points``' output already (float64, unit normals).

    Raises:
        ValueError: points or normals that ``check_points`` refuses (shapes, non-finite values,
            coordinates beyond ``MAX_COORDINATE``, zero normals)."""
    from .native.spatial import order_keys

    keys = order_keys(*_points(positions, normals, checked), NORMAL_CLASSES, POSITION_BITS)
    return torch.from_numpy(np.argsort(keys, kind="stable"))


def share_weights(positions: torch.Tensor, normals: torch.Tensor, size: int, checked: bool = False) -> torch.Tensor:
    """Each point's weight lambda (P,) float64 in [0, 1] of its group's evidence, for groups of
    ``size`` consecutive points: ``max(0, n . n_g)^2 exp(-|x - x_g|^2 / (2 r_g^2))`` with ``n`` the
    point's unit normal, ``n_g`` the group's mean unit normal (normalised), ``x_g`` its centroid and
    ``r_g^2`` its mean squared distance to it, so a point far from its group or facing away from it
    leans on its own rays; 0 in a group of one point (compiled:
    :func:`torch_affinity.native.spatial.share_weights`). ``checked``: as in :func:`spatial_order`.

    Raises:
        ValueError: bad points (as :func:`spatial_order`) or a ``size`` below 1."""
    from .native.spatial import share_weights as weights
    from .validation import check_int

    size = check_int("share group size", size, 1, 1 << 20)
    return torch.from_numpy(weights(*_points(positions, normals, checked), size))
