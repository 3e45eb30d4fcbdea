"""Multiple importance sampling: the one-sample mixture and the two-technique power heuristic."""

from __future__ import annotations

import torch

from .record import DirectionSample, cosine_weight


def check_techniques(a: object, b: object, mixture: str) -> None:
    """Refuse techniques a mixture cannot combine: anything but a one-ray, two-number base
    sampler (``sample``/``pdf``; a power-heuristic pair draws two rays a candidate), and two
    techniques built on different environment maps (each weight would divide one map's light by
    the other's pdf: an estimate of neither).

    Raises:
        ValueError: naming the technique and the problem.
    """
    for name, t in (("first", a), ("second", b)):
        if not (callable(getattr(t, "sample", None)) and callable(getattr(t, "pdf", None))):
            raise ValueError(f"{mixture}'s {name} technique must be a sampler (with sample and pdf), got {type(t).__name__}")
        if getattr(t, "rays_per_candidate", 1) != 1 or getattr(t, "dims", 2) != 2:
            raise ValueError(f"{mixture}'s {name} technique must draw one ray from two numbers, not {type(t).__name__}")
    maps = _maps(a) + _maps(b)
    for other in maps[1:]:
        if other is not maps[0] and not (
            other.radiance.shape == maps[0].radiance.shape and torch.equal(other.radiance, maps[0].radiance) and torch.equal(other.to_world, maps[0].to_world)
        ):
            raise ValueError(f"{mixture}'s techniques are built on different environment maps: build both on the same EnvironmentMap")


def _maps(technique: object) -> list:
    """The environment maps a technique samples with (those of a nested mixture's techniques too)."""
    if getattr(technique, "env", None) is not None:
        return [technique.env]
    return [m for part in ("a", "b") if hasattr(technique, part) for m in _maps(getattr(technique, part))]


def _split(u0: torch.Tensor, fraction: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Choose technique A where ``u0 < fraction`` and rescale ``u0`` to [0, 1) in both branches."""
    pick_a = u0 < fraction
    rescaled = torch.where(pick_a, u0 / max(fraction, 1e-300), (u0 - fraction) / max(1.0 - fraction, 1e-300))
    return pick_a, rescaled.clamp_(0.0, 1.0 - 2.0**-53)


class MixtureSampler:
    """One-sample MIS: draw from A with probability ``c``, else from B; pdf ``c pA + (1 - c) pB``.

    The weight ``cos / (c pA + (1 - c) pB)`` is the balance heuristic's one-sample estimator, so
    the mixture is itself a base sampler (it composes with the affinity map). Unbiased wherever
    the integrand's support is covered by the support of A or B (with ``c`` strictly between 0
    and 1). A component with nothing to sample (an environment sampler on a black map) is
    given fraction 0.

    Args:
        a: first technique (e.g. :class:`~torch_affinity.samplers.EnvironmentSampler`).
        b: second technique (e.g. :class:`~torch_affinity.samplers.CosineSampler`).
        fraction: probability ``c`` in [0, 1] of drawing from ``a``.
    """

    dims = 2
    rays_per_candidate = 1

    def __init__(self, a, b, fraction: float = 0.5) -> None:
        from ..validation import check_float

        fraction = check_float("mixing fraction", fraction, 0.0, 1.0)
        check_techniques(a, b, "MixtureSampler")
        if getattr(a, "total", 1.0) == 0.0:
            fraction = 0.0
        if getattr(b, "total", 1.0) == 0.0:
            fraction = 1.0
        self.a, self.b, self.fraction = a, b, float(fraction)

    def sample(self, u: torch.Tensor, n: torch.Tensor) -> DirectionSample:
        """Sample one direction per row; ``u`` (N, 2) float64, ``n`` (N, 3) float64."""
        pick_a, u0 = _split(u[:, 0], self.fraction)
        u = torch.stack((u0, u[:, 1]), 1)
        ia, ib = torch.nonzero(pick_a).squeeze(1), torch.nonzero(~pick_a).squeeze(1)
        ra, rb = self.a.sample(u[ia], n[ia]), self.b.sample(u[ib], n[ib])
        wi = torch.empty(u.shape[0], 3, dtype=torch.float64)
        Le = torch.empty(u.shape[0], 3, dtype=torch.float32)
        wi[ia], wi[ib] = ra.wi, rb.wi
        Le[ia], Le[ib] = ra.Le, rb.Le
        pixel = None
        if ra.pixel is not None and rb.pixel is not None:
            pixel = torch.empty(u.shape[0], dtype=torch.int64)
            pixel[ia], pixel[ib] = ra.pixel, rb.pixel
        pdf = torch.empty(u.shape[0], dtype=torch.float64)
        c = self.fraction
        pdf[ia] = c * ra.pdf + (1.0 - c) * self.b.pdf(ra.wi, n[ia])
        pdf[ib] = c * self.a.pdf(rb.wi, n[ib]) + (1.0 - c) * rb.pdf
        return DirectionSample(wi, pdf, cosine_weight(wi, n, pdf), Le, pixel)

    def pdf(self, wi: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        """Mixture solid-angle pdf (N,) float64 of directions (N, 3) about normals (N, 3)."""
        return self.fraction * self.a.pdf(wi, n) + (1.0 - self.fraction) * self.b.pdf(wi, n)


class PowerMISSampler:
    """Classic two-technique MIS with the power heuristic (exponent 2).

    Each candidate draws one direction from A and one from B (two rays, four uniforms). Ray k
    gets weight ``pk cos / (pA^2 + pB^2)`` = ``w_k cos / pk`` with ``w_k = pk^2 / (pA^2 + pB^2)``;
    the candidate's value is the sum over its two rays. Unbiased wherever the integrand's support
    is covered by A or B, since the power weights sum to 1 wherever either pdf is positive.
    Not a base sampler for the affinity map (it returns two rays per candidate).

    Args:
        a: first technique (environment sampler).
        b: second technique (cosine sampler).
    """

    dims = 4
    rays_per_candidate = 2

    def __init__(self, a, b) -> None:
        check_techniques(a, b, "PowerMISSampler")
        self.a, self.b = a, b

    def sample(self, u: torch.Tensor, n: torch.Tensor) -> DirectionSample:
        """Sample two rays per row of ``u`` (N, 4) float64 with normals ``n`` (N, 3) float64.

        Returns:
            A :class:`DirectionSample` of 2N rays, ordered (candidate, technique).
        """
        ra, rb = self.a.sample(u[:, :2], n), self.b.sample(u[:, 2:], n)
        pa_at_b, pb_at_a = self.a.pdf(rb.wi, n), self.b.pdf(ra.wi, n)

        def power_weight(p_own: torch.Tensor, p_other: torch.Tensor, wi: torch.Tensor) -> torch.Tensor:
            denom = p_own * p_own + p_other * p_other
            cos = (wi * n).sum(-1).clamp_min(0.0)
            return torch.where(denom > 0, p_own * cos / torch.where(denom > 0, denom, torch.ones_like(denom)), torch.zeros_like(denom))

        weight = torch.stack((power_weight(ra.pdf, pb_at_a, ra.wi), power_weight(rb.pdf, pa_at_b, rb.wi)), 1)
        return DirectionSample(
            torch.stack((ra.wi, rb.wi), 1).reshape(-1, 3),
            torch.stack((ra.pdf, rb.pdf), 1).reshape(-1),
            weight.reshape(-1),
            torch.stack((ra.Le, rb.Le), 1).reshape(-1, 3),
            None if ra.pixel is None or rb.pixel is None else torch.stack((ra.pixel, rb.pixel), 1).reshape(-1),
        )

    def pdf(self, wi: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        """The two techniques' solid-angle pdfs (N, 2) float64 at directions (N, 3)."""
        return torch.stack((self.a.pdf(wi, n), self.b.pdf(wi, n)), 1)
