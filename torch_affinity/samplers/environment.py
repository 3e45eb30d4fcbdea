"""Environment-map importance sampling with two explicit CDFs (the paper's "PH" sampler)."""

from __future__ import annotations

import math

import torch

from ..envmap import EnvironmentMap, luminance
from ..kernels import fit_guide, invert_cdf, kernel
from ..warp import TWO_PI
from .record import DirectionSample


@kernel
def _sample_pixels(
    u: torch.Tensor,
    n: torch.Tensor,
    marginal: torch.Tensor,
    marginal_guide: torch.Tensor,
    conditional: torch.Tensor,
    conditional_guide: torch.Tensor,
    cos_edges: torch.Tensor,
    pixel_pdf: torch.Tensor,
    to_world: torch.Tensor,
    shape: tuple[int, int, int, int, int, int],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Invert both CDFs and place the direction inside its pixel (one fused pass).

    Args:
        u: (N, 2) float64 in [0, 1); n: (N, 3) float64 unit normals.
        marginal: (H + 1,) float64 CDF over rows; conditional: (H * (W + 1),) float64 CDFs
            of the rows end to end; *_guide: their int32 guide tables (G_m + 1, H * (G_c + 1)).
        cos_edges: (H + 1,) float64 cos(theta) of the row edges; pixel_pdf: (H * W,) float64.
        to_world: (9,) float64 row-major rotation from the map frame to the world.
        shape: ``(H, W, G_m, G_c, marginal steps, conditional steps)``.

    Returns:
        ``(wi, pixel, pdf, weight)``: (N, 3) float64 world directions, (N,) int32 flat pixel
        indices, (N,) float64 solid-angle pdf and cosine weight ``max(0, n . wi) / pdf``.
    """
    H, W, Gm, Gc, steps_m, steps_c = shape
    u0, u1 = u[:, 0], u[:, 1]
    row = invert_cdf(marginal, marginal_guide, u0, 0, H, Gm, steps_m)
    c0, c1 = marginal[row], marginal[row + 1]
    f0 = ((u0 - c0) / (c1 - c0).clamp_min(1e-300)).clamp(0.0, 1.0)
    e0 = cos_edges[row]
    cos_t = e0 + f0 * (cos_edges[row + 1] - e0)
    col = invert_cdf(conditional, conditional_guide, u1, row, W, Gc, steps_c)
    d0 = conditional[row * (W + 1) + col]
    d1 = conditional[row * (W + 1) + col + 1]
    f1 = ((u1 - d0) / (d1 - d0).clamp_min(1e-300)).clamp(0.0, 1.0)
    # phi's sine and cosine in float32 (1e-7 error; rays are traced in float32 anyway), theta in
    # float64: sin(theta) from cos(theta) loses precision near the poles.
    phi = ((col + f1) * (TWO_PI / W)).to(torch.float32)
    sin_t = torch.sqrt((1.0 - cos_t * cos_t).clamp_min(0.0))
    a, b, z = sin_t * torch.cos(phi), sin_t * torch.sin(phi), cos_t
    R = to_world
    x = R[0] * a + R[1] * b + R[2] * z
    y = R[3] * a + R[4] * b + R[5] * z
    z = R[6] * a + R[7] * b + R[8] * z
    pixel = row * W + col
    pdf = pixel_pdf[pixel]
    cos = x * n[:, 0] + y * n[:, 1] + z * n[:, 2]
    ok = (cos > 0) & (pdf > 0)
    weight = torch.where(ok, cos / torch.where(ok, pdf, 1.0), 0.0)
    return torch.stack((x, y, z), 1), pixel, pdf, weight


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
        self.conditional = cond  # (H, W + 1)
        m_guide, Gm, steps_m = fit_guide(self.marginal[None])
        c_guide, Gc, steps_c = fit_guide(cond)
        self._tables = (
            self.marginal,
            m_guide.reshape(-1),
            cond.reshape(-1),
            c_guide.reshape(-1),
            self.cos_edges,
            self.pixel_pdf,
            env.to_world.reshape(-1).contiguous(),
            (H, W, Gm, Gc, steps_m, steps_c),
        )

    def sample(self, u: torch.Tensor, n: torch.Tensor) -> DirectionSample:
        """Sample one direction per row of ``u``.

        Pixel (row, col) comes from inverting the marginal and then the row's conditional CDF
        (guide tables make each inversion O(1) expected, with the same result as a binary search
        over the whole CDF); the offset inside the pixel is linear in cos(theta) and phi.

        Args:
            u: (N, 2) float64 points in [0, 1)^2.
            n: (N, 3) float64 unit normals (for the cosine weight only).

        Returns:
            A :class:`DirectionSample` of N directions; ``Le`` is the radiance of the chosen pixel.
        """
        u = u.to(torch.float64).contiguous()
        n = n.to(torch.float64).contiguous()
        wi, pixel, pdf, weight = _sample_pixels(u.shape[0], u, n, *self._tables)
        return DirectionSample(wi, pdf, weight, self.env._flat_rgb.index_select(0, pixel))

    def pdf(self, wi: torch.Tensor, n: torch.Tensor | None = None) -> torch.Tensor:
        """Solid-angle pdf (N,) float64 of world directions (N, 3); ``n`` is unused."""
        return self.pixel_pdf[self.env.pixel_index(wi.to(torch.float64))]
