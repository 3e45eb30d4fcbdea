"""Environment-map importance sampling with two explicit CDFs (the paper's "PH" sampler)."""

from __future__ import annotations

import math

import torch

from ..envmap import EnvironmentMap, luminance
from ..warp import TWO_PI, spherical_to_direction
from .record import DirectionSample, cosine_weight


def _invert_cdf(cdf: torch.Tensor, u: torch.Tensor, offset: torch.Tensor | None = None) -> torch.Tensor:
    """Index i with ``cdf[i] <= u < cdf[i + 1]`` (bins of zero width are never returned).

    ``cdf`` is one sorted float64 sequence; ``offset`` (added to ``u``) selects a segment when
    several CDFs are stored end to end with disjoint value ranges.
    """
    value = u.contiguous() if offset is None else u + offset
    return torch.searchsorted(cdf, value, right=True) - 1


class EnvironmentSampler:
    """Samples directions proportionally to the map's luminance.

    Pixel (i, j) is chosen with probability ``lum_ij * Omega_ij / sum(lum * Omega)`` by
    inverting a marginal CDF over rows and one conditional CDF per row, where
    ``Omega_ij = (cos t_i - cos t_{i+1}) 2 pi / W`` is the pixel's exact solid angle (the
    integral of sin(theta) over the pixel, the exact form of the "luminance x sin(theta)"
    weight). Inside the pixel the direction is uniform in solid angle (linear in cos(theta)
    and phi). The solid-angle pdf is therefore piecewise constant, ``lum_ij / sum(lum Omega)``,
    and finite at the poles: no ``1 / sin(theta)`` singularity. Both inversions are monotone
    in ``u``, so low-discrepancy structure is kept.

    Estimates made with it are unbiased wherever the integrand vanishes outside the map's
    non-black pixels (true for black occluders; with emitting occluders combine it with a
    hemisphere sampler, e.g. :class:`~torch_affinity.samplers.MixtureSampler`). An all-black
    map yields pdf 0 and weight 0 for every candidate: zero irradiance, zero variance.

    Args:
        env: the environment map.
    """

    dims = 2
    rays_per_candidate = 1

    def __init__(self, env: EnvironmentMap) -> None:
        self.env = env
        H, W = env.height, env.width
        self.cos_edges = torch.cos(torch.arange(H + 1, dtype=torch.float64) * (math.pi / H))
        self.cos_edges[0], self.cos_edges[-1] = 1.0, -1.0
        omega_row = (self.cos_edges[:-1] - self.cos_edges[1:]) * (TWO_PI / W)  # (H,)
        lum = luminance(env.radiance.to(torch.float64))  # (H, W)
        mass = lum * omega_row[:, None]  # (H, W)
        row_mass = mass.sum(1)  # (H,)
        self.total = float(row_mass.sum())  # integral of luminance over the sphere
        zero = torch.zeros(1, dtype=torch.float64)
        if self.total > 0:
            self.pixel_pdf = (lum / self.total).reshape(-1)  # (H*W,) solid-angle pdf
            self.marginal = torch.cat((zero, torch.cumsum(row_mass, 0) / self.total))
            self.marginal[-1] = 1.0
        else:
            self.pixel_pdf = torch.zeros(H * W, dtype=torch.float64)
            self.marginal = torch.linspace(0.0, 1.0, H + 1, dtype=torch.float64)
        # One conditional CDF per row; rows of zero mass uniform (never chosen anyway).
        filled = torch.where(row_mass[:, None] > 0, mass, torch.ones_like(mass))
        cond = torch.cumsum(filled, 1) / filled.sum(1, keepdim=True)
        cond = torch.cat((torch.zeros(H, 1, dtype=torch.float64), cond), 1)
        cond[:, -1] = 1.0
        # Rows stored end to end, row i shifted by 2 i so each row's range is disjoint.
        self._row_shift = 2.0
        self.conditional = (cond + self._row_shift * torch.arange(H, dtype=torch.float64)[:, None]).reshape(-1)
        self._cond = cond

    def sample(self, u: torch.Tensor, n: torch.Tensor) -> DirectionSample:
        """Sample one direction per row of ``u``.

        Args:
            u: (N, 2) float64 points in [0, 1)^2.
            n: (N, 3) float64 unit normals (for the cosine weight only).

        Returns:
            A :class:`DirectionSample` of N directions; ``Le`` is the radiance of the chosen pixel.
        """
        H, W = self.env.height, self.env.width
        row = _invert_cdf(self.marginal, u[:, 0]).clamp_(0, H - 1)
        c0, c1 = self.marginal[row], self.marginal[row + 1]
        f0 = ((u[:, 0] - c0) / (c1 - c0).clamp_min(1e-300)).clamp_(0.0, 1.0)
        e0 = self.cos_edges[row]
        cos_t = e0 + f0 * (self.cos_edges[row + 1] - e0)

        flat = _invert_cdf(self.conditional, u[:, 1], self._row_shift * row)
        col = (flat - row * (W + 1)).clamp_(0, W - 1)
        d0 = self._cond[row, col]
        d1 = self._cond[row, col + 1]
        f1 = ((u[:, 1] - d0) / (d1 - d0).clamp_min(1e-300)).clamp_(0.0, 1.0)
        phi = (col + f1) * (TWO_PI / W)

        wi = spherical_to_direction(cos_t, phi) @ self.env.to_world.T
        pixel = row * W + col
        pdf = self.pixel_pdf[pixel]
        return DirectionSample(wi, pdf, cosine_weight(wi, n, pdf), self.env._flat_rgb[pixel])

    def pdf(self, wi: torch.Tensor, n: torch.Tensor | None = None) -> torch.Tensor:
        """Solid-angle pdf (N,) float64 of world directions (N, 3); ``n`` is unused."""
        return self.pixel_pdf[self.env.pixel_index(wi.to(torch.float64))]
