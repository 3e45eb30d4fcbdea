"""Cosine-weighted hemisphere sampling: the Lambertian receiver's own sampler."""

from __future__ import annotations

import math

import torch

from ..envmap import EnvironmentMap, check_environment_map
from ..warp import cosine_hemisphere_pdf, square_to_cosine_hemisphere, to_world
from .record import DirectionSample


class CosineSampler:
    """Draws ``wi`` with density ``max(0, n . wi) / pi`` about each candidate's normal.

    The weight ``cos / pdf`` is exactly ``pi``: under a constant map with no occluders every
    candidate returns ``pi L`` and the estimate has zero variance. Unbiased for any integrand
    supported on the upper hemisphere (the irradiance integrand always is).

    Args:
        env: the environment map whose radiance the sampler predicts for its directions.
    """

    dims = 2
    rays_per_candidate = 1

    def __init__(self, env: EnvironmentMap) -> None:
        self.env = check_environment_map(env, "CosineSampler")

    def sample(self, u: torch.Tensor, n: torch.Tensor) -> DirectionSample:
        """Sample one direction per row.

        Args:
            u: (N, 2) float64 points in [0, 1)^2.
            n: (N, 3) float64 unit normals.

        Returns:
            A :class:`DirectionSample` of N directions.
        """
        local = square_to_cosine_hemisphere(u)
        wi = to_world(local, n)
        cos = local[:, 2]
        pdf = cosine_hemisphere_pdf(cos)
        weight = torch.where(cos > 0, torch.full_like(cos, math.pi), torch.zeros_like(cos))
        pixel = self.env.pixel_index(wi)
        return DirectionSample(wi, pdf, weight, self.env._flat_rgb[pixel], pixel)

    def pdf(self, wi: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        """Solid-angle pdf (N,) float64 of world directions (N, 3) about normals (N, 3)."""
        return cosine_hemisphere_pdf((wi * n).sum(-1))
