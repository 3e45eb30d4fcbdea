"""The record every direction sampler returns."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class DirectionSample:
    """Sampled gather directions at N candidates (or N * rays_per_candidate rays).

    Attributes:
        wi: (N, 3) float64 unit world directions.
        pdf: (N,) float64 solid-angle density of the technique that drew ``wi``
            (0 where nothing could be drawn, e.g. an all-black map).
        weight: (N,) float64 Monte Carlo weight of the irradiance kernel,
            ``max(0, n . wi) / pdf`` (times the MIS weight, for multi-technique estimators);
            0 outside the BSDF support: such candidates are counted but never traced.
        Le: (N, 3) float32 radiance the sampler predicts for ``wi``: the unoccluded
            environment radiance in that direction.
        pixel: (N,) int64 flat index ``row * W + col`` of the environment pixel ``wi`` falls
            in (where ``Le`` comes from), or ``None`` for samplers that do not know it.
    """

    wi: torch.Tensor
    pdf: torch.Tensor
    weight: torch.Tensor
    Le: torch.Tensor
    pixel: torch.Tensor | None = None


def cosine_weight(wi: torch.Tensor, n: torch.Tensor, pdf: torch.Tensor) -> torch.Tensor:
    """``max(0, n . wi) / pdf`` (N,) float64, 0 where the cosine or the pdf is not positive."""
    cos = (wi * n).sum(-1)
    ok = (cos > 0) & (pdf > 0)
    return torch.where(ok, cos / torch.where(ok, pdf, torch.ones_like(pdf)), torch.zeros_like(cos))
