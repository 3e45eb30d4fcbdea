"""The two interfaces of sampling: a direction sampler, and an acceptance rule with its feedback."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch

from .record import DirectionSample


@runtime_checkable
class DirectionSampler(Protocol):
    """Draws gather directions: ``dims`` uniforms per candidate, ``rays_per_candidate`` rays each."""

    dims: int
    rays_per_candidate: int

    def sample(self, u: torch.Tensor, n: torch.Tensor) -> DirectionSample:
        """Directions for ``u`` (N, dims) float64 in [0, 1) about unit normals ``n`` (N, 3) float64."""
        ...

    def pdf(self, wi: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        """Solid-angle pdf (N,) float64 of directions ``wi`` (N, 3) about normals ``n`` (N, 3)."""
        ...


@dataclass
class Feedback:
    """The traced rays of one round, as an acceptance rule sees them.

    Attributes:
        slots: (n,) int64 map of each ray (the point's slot in the tile).
        pixels: (levels, n) int64 flat map pixels of each ray (from the rule's ``pixels``).
        a: (n,) float64 acceptance each ray was kept with.
        L: (n, 3) float32 radiance the ray returned (0 behind a black occluder).
        Le: (n, 3) float32 radiance the base sampler predicted (the unoccluded map).
        u, u_pred: (n,) float64 luminance of ``L`` and ``Le`` times the base weight ``cos / p``.
    """

    slots: torch.Tensor
    pixels: torch.Tensor
    a: torch.Tensor
    L: torch.Tensor
    Le: torch.Tensor
    u: torch.Tensor
    u_pred: torch.Tensor


@runtime_checkable
class AcceptanceRule(Protocol):
    """Chooses each candidate's roulette acceptance from the rays of earlier rounds."""

    def start(self, n_slots: int) -> None:
        """Empty state for a tile of ``n_slots`` points."""
        ...

    def pixels(self, slots: torch.Tensor, rec: DirectionSample) -> torch.Tensor:
        """Map pixels (levels, N) int64 of candidates ``rec`` of points ``slots`` (N,)."""
        ...

    def accept(self, slots: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
        """Acceptance (N,) float64 in (0, 1] of candidates at ``pixels`` (levels, N)."""
        ...

    def observe(self, feedback: Feedback) -> None:
        """Learn from a round's traced rays."""
        ...

    def count(self, slots: torch.Tensor, candidates: torch.Tensor, saved: torch.Tensor) -> None:
        """Add the round's counted candidates (A,) int64 of points ``slots`` (A,), and the sums
        (A,) float64 of ``1 - a`` over those of them that met the rule."""
        ...
