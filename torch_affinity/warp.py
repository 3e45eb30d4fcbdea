"""Stateless warps between the unit square, the sphere and local frames.

Conventions (docs/design.md, Conventions): world up is +Z; a direction is
``omega = (sin t cos p, sin t sin p, cos t)`` with ``t`` (theta) in [0, pi] from +Z
and ``p`` (phi) in [0, 2 pi) from +X towards +Y. pdfs are with respect to solid angle.
"""

from __future__ import annotations

import math

import torch

TWO_PI = 2.0 * math.pi


def direction_to_spherical(wi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Spherical angles of unit directions.

    Args:
        wi: (..., 3) unit directions.

    Returns:
        ``(theta, phi)``, each (...), theta in [0, pi], phi in [0, 2 pi).

    Example:
        >>> theta, phi = direction_to_spherical(torch.tensor([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]))
        >>> theta
        tensor([0.0000, 1.5708])
        >>> phi  # -Y is at phi = 3 pi / 2
        tensor([0.0000, 4.7124])
    """
    theta = torch.acos(wi[..., 2].clamp(-1.0, 1.0))
    phi = torch.atan2(wi[..., 1], wi[..., 0])
    phi = torch.where(phi < 0, phi + TWO_PI, phi)
    # atan2 may round -tiny + 2 pi up to exactly 2 pi.
    phi = torch.where(phi >= TWO_PI, torch.zeros_like(phi), phi)
    return theta, phi


def spherical_to_direction(cos_theta: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
    """Unit direction from ``cos(theta)`` and ``phi`` (both (...)); returns (..., 3).

    Example:
        >>> spherical_to_direction(torch.tensor([0.0, -1.0]), torch.tensor([0.0, 0.0]))
        tensor([[ 1.,  0.,  0.],
                [ 0.,  0., -1.]])
    """
    sin_theta = torch.sqrt((1.0 - cos_theta * cos_theta).clamp_min(0.0))
    return torch.stack((sin_theta * torch.cos(phi), sin_theta * torch.sin(phi), cos_theta), dim=-1)


def square_to_cosine_hemisphere(u: torch.Tensor) -> torch.Tensor:
    """Cosine-weighted direction on the +Z hemisphere (Malley's method, polar map).

    Monotone in ``u[..., 0]`` (radius) so low-discrepancy structure survives.

    Args:
        u: (..., 2) points in [0, 1)^2.

    Returns:
        (..., 3) unit directions with z >= 0; pdf is :func:`cosine_hemisphere_pdf`.

    Example:
        >>> square_to_cosine_hemisphere(torch.tensor([[0.0, 0.0], [0.75, 0.0]], dtype=torch.float64))
        tensor([[0.0000, 0.0000, 1.0000],
                [0.8660, 0.0000, 0.5000]], dtype=torch.float64)
    """
    r = torch.sqrt(u[..., 0])
    phi = TWO_PI * u[..., 1]
    z = torch.sqrt((1.0 - u[..., 0]).clamp_min(0.0))
    return torch.stack((r * torch.cos(phi), r * torch.sin(phi), z), dim=-1)


def cosine_hemisphere_pdf(cos_theta: torch.Tensor) -> torch.Tensor:
    """Solid-angle pdf ``max(cos, 0) / pi`` of :func:`square_to_cosine_hemisphere`; same shape as ``cos_theta``.

    Example:
        >>> cosine_hemisphere_pdf(torch.tensor([1.0, 0.5, -0.5])) * math.pi
        tensor([1.0000, 0.5000, 0.0000])
    """
    return cos_theta.clamp_min(0.0) * (1.0 / math.pi)


def coordinate_frame(n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Two tangents completing unit normals to a right-handed orthonormal frame.

    Branchless construction of Duff et al. 2017 ("Building an Orthonormal Basis, Revisited"),
    exact at n = -Z where the classic Frisvad construction breaks down.

    Args:
        n: (..., 3) unit normals.

    Returns:
        ``(s, t)``, each (..., 3), with ``s x t = n``.

    Example:
        >>> n = torch.tensor([[0.0, 0.0, -1.0]])
        >>> s, t = coordinate_frame(n)
        >>> torch.linalg.cross(s, t)
        tensor([[ 0.,  0., -1.]])
    """
    x, y, z = n.unbind(-1)
    sign = torch.where(z >= 0, torch.ones_like(z), -torch.ones_like(z))
    a = -1.0 / (sign + z)
    b = x * y * a
    s = torch.stack((1.0 + sign * x * x * a, sign * b, -sign * x), dim=-1)
    t = torch.stack((b, sign + y * y * a, -y), dim=-1)
    return s, t


def to_world(local: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """Rotate (..., 3) local directions (+Z = normal) into the frame of (..., 3) normals ``n``."""
    s, t = coordinate_frame(n)
    return local[..., 0:1] * s + local[..., 1:2] * t + local[..., 2:3] * n
