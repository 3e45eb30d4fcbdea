"""Environment-map importance sampling with two explicit CDFs (the paper's "PH" sampler)."""

from __future__ import annotations

import torch

from ..envmap import EnvironmentMap, check_environment_map, luminance, row_cos_edges
from ..warp import TWO_PI
from .distribution import Distribution2D
from .record import DirectionSample

INSIDE = 1.0 - 2.0**-32
"""Largest offset inside a pixel: a direction at offset 1 would round onto the next pixel's edge.
Moves at most 2^-32 of a pixel's probability by less than its width: no measurable bias."""


def pixel_mass(env: EnvironmentMap) -> tuple[torch.Tensor, torch.Tensor]:
    """Luminance and its mass ``lum x Omega`` per pixel, both (H, W) float64, with ``Omega`` the
    pixel's exact solid angle (the integral of sin(theta) over it)."""
    H, W = env.height, env.width
    edges = row_cos_edges(H)
    lum = luminance(env.radiance.to(torch.float64))
    return lum, lum * ((edges[:-1] - edges[1:]) * (TWO_PI / W))[:, None]


def _choose_pixels(
    u: torch.Tensor, dist: Distribution2D, cos_edges: torch.Tensor, pixel_pdf: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Invert the marginal and the chosen row's conditional CDF; place the point in the pixel.

    Args:
        u: (N, 2) float64 in [0, 1).
        dist: the pixel distribution; cos_edges: (H + 1,) float64 cos(theta) of the row edges;
            pixel_pdf: (H * W,) float64 solid-angle pdf per pixel.

    Returns:
        ``(cos_theta, phi, pixel, pdf)``: (N,) float64 map-frame angles (uniform in solid angle
        inside the pixel), (N,) int32 flat pixel index, (N,) float64 solid-angle pdf.
    """
    H, W = dist.rows, dist.cols
    u0, u1 = u[:, 0], u[:, 1]
    marginal, conditional = dist.marginal, dist.conditional
    row = dist.row(u0)
    c0, c1 = marginal[row], marginal[row + 1]
    # The bottom row may reach the pole: no row lies beyond it.
    f0 = ((u0 - c0) / (c1 - c0).clamp_min(1e-300)).clamp(0.0, 1.0).clamp(max=torch.where(row == H - 1, 1.0, INSIDE))
    e0 = cos_edges[row]
    cos_t = e0 + f0 * (cos_edges[row + 1] - e0)
    col = dist.col(u1, row)
    d0 = conditional[row * (W + 1) + col]
    d1 = conditional[row * (W + 1) + col + 1]
    f1 = ((u1 - d0) / (d1 - d0).clamp_min(1e-300)).clamp(0.0, INSIDE)
    pixel = row * W + col
    return cos_t, (col + f1) * (TWO_PI / W), pixel, pixel_pdf[pixel]


def _directions(cos_t: torch.Tensor, phi: torch.Tensor, pdf: torch.Tensor, n: torch.Tensor, to_world: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """World directions and cosine weights.

    Args:
        cos_t, phi: (N,) float64 map-frame angles; pdf: (N,) float64 solid-angle pdf.
        n: (N, 3) float64 unit normals; to_world: (9,) float64 row-major map-to-world rotation.

    Returns:
        ``(wi, weight)``: (N, 3) float64 unit directions, (N,) float64 ``max(0, n . wi) / pdf``
        (0 where the cosine or the pdf is not positive).
    """
    sin_t = torch.sqrt((1.0 - cos_t * cos_t).clamp_min(0.0))
    a, b, c = sin_t * torch.cos(phi), sin_t * torch.sin(phi), cos_t
    R = to_world
    x = R[0] * a + R[1] * b + R[2] * c
    y = R[3] * a + R[4] * b + R[5] * c
    z = R[6] * a + R[7] * b + R[8] * c
    cos = x * n[:, 0] + y * n[:, 1] + z * n[:, 2]
    ok = (cos > 0) & (pdf > 0)
    return torch.stack((x, y, z), 1), torch.where(ok, cos / torch.where(ok, pdf, 1.0), 0.0)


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
        self.env = check_environment_map(env, "EnvironmentSampler")
        H, W = env.height, env.width
        self.cos_edges = row_cos_edges(H)
        lum, mass = pixel_mass(env)
        self.distribution = Distribution2D.from_mass(mass)
        self.total = self.distribution.total  # integral of luminance over the sphere
        self.pixel_pdf = (lum / self.total).reshape(-1) if self.total > 0 else torch.zeros(H * W, dtype=torch.float64)
        self.to_world = env.to_world.reshape(-1).contiguous()  # (9,) row-major
        self._rgb_channels = env._flat_rgb.T.contiguous()  # (3, H*W): Le is gathered channel-major

    def sample(self, u: torch.Tensor, n: torch.Tensor) -> DirectionSample:
        """Sample one direction per row of ``u``.

        Pixel (row, col) comes from inverting the marginal and then the row's conditional CDF
        (guide tables make each inversion O(1) expected, with the same result as a binary search
        over the whole CDF); the offset inside the pixel is linear in cos(theta) and phi.

        Args:
            u: (N, 2) float64 points in [0, 1)^2.
            n: (N, 3) float64 unit normals (for the cosine weight only).

        Returns:
            A :class:`DirectionSample` of N directions; ``Le`` is the radiance of the chosen pixel
            (a channel-major view: per-point sums over candidates then read contiguous memory).
        """
        u = u.to(torch.float64).contiguous()
        n = n.to(torch.float64).contiguous()
        cos_t, phi, pixel, pdf = _choose_pixels(u, self.distribution, self.cos_edges, self.pixel_pdf)
        wi, weight = _directions(cos_t, phi, pdf, n, self.to_world)
        return DirectionSample(wi, pdf, weight, self._rgb_channels.index_select(1, pixel).T, pixel.to(torch.int64))

    def pdf(self, wi: torch.Tensor, n: torch.Tensor | None = None) -> torch.Tensor:
        """Solid-angle pdf (N,) float64 of world directions (N, 3); ``n`` is unused."""
        return self.pixel_pdf[self.env.pixel_index(wi.to(torch.float64))]
