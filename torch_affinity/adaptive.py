"""The round loop of adaptive gathering: candidates in rounds, Russian roulette, feedback.

Per tile of points and per round, every active point draws ``round_size`` candidates from the base
sampler; all candidates of a round use the acceptance as it was before the round; the round's
traced rays then update the rule's state. Budgets:

- ``"candidates"``: M candidates per point (an int, or a (P,) tensor fixed before the gather).
  ``sum Y / M`` is exactly unbiased.
- ``"traced"``: the paper's rule, draw until N rays are traced (at most ``max_candidates``),
  divide by the candidate total T. T is a stopping time: a ratio estimator, consistent but biased
  by O(1/N) (even with constant acceptance a, E[N / T] > a).
- ``"predicted"``: targets N traced rays and stays exactly unbiased. A pilot pass with N
  candidates per point and an independent seed measures each point's acceptance; the main pass
  then draws a fixed ``M_p = ceil(N / rate_p)`` candidates per point (at most ``max_candidates``).
  ``M_p`` depends only on the pilot's numbers, which are independent of the main pass's, so
  ``E[sum Y / M_p | M_p] = E``. The pilot's rays are not used in the estimate; its time counts.
"""

from __future__ import annotations

import math
import time

import torch

from .envmap import luminance
from .gather import GatherResult, check_points
from .scene import DEFAULT_RAY_EPSILON, Scene, offset_origins
from .sequences import RandomSequence, make_sequence

PILOT_SEED = 0x5BD1E995
"""Mixed into the seed of the pilot pass of the ``"predicted"`` budget."""

ROULETTE_STREAM = 7
"""Stream of the roulette uniforms: independent of every direction dimension (DESIGN.md 4)."""


class _MaskedMoments:
    """Per-point float64 sums of counted candidate values, shifted by the first value."""

    def __init__(self, n: int) -> None:
        self.shift = torch.zeros(n, 3, dtype=torch.float64)
        self.sum = torch.zeros(n, 3, dtype=torch.float64)
        self.sum_sq = torch.zeros(n, 3, dtype=torch.float64)
        self.count = torch.zeros(n, dtype=torch.int64)

    def add(self, rows: torch.Tensor, values: torch.Tensor, counted: torch.Tensor) -> None:
        """Add (R, K, 3) values where ``counted`` (R, K) is set; the first call sets the shift."""
        first = self.count[rows] == 0
        self.shift[rows] = torch.where(first[:, None], values[:, 0], self.shift[rows])
        d = (values - self.shift[rows][:, None]) * counted[..., None]
        self.sum[rows] += d.sum(1)
        self.sum_sq[rows] += (d * d).sum(1)
        self.count[rows] += counted.sum(1)

    def mean_and_variance(self) -> tuple[torch.Tensor, torch.Tensor]:
        m = self.count.to(torch.float64)[:, None]
        mean = torch.where(m > 0, self.shift + self.sum / m.clamp_min(1), torch.zeros_like(self.sum))
        centred = (self.sum_sq - self.sum * self.sum / m.clamp_min(1)).clamp_min(0.0)
        var = torch.where(m > 1, centred / (m - 1).clamp_min(1) / m.clamp_min(1), torch.full_like(self.sum, math.inf))
        return mean, var


def gather_adaptive(
    scene: Scene | None,
    positions: torch.Tensor,
    normals: torch.Tensor,
    sampler,
    rays: int | torch.Tensor,
    *,
    budget: str = "candidates",
    max_candidates: int | None = None,
    seed: int = 0,
    sequence: str = "halton",
    ray_epsilon: float = DEFAULT_RAY_EPSILON,
    tile_points: int = 1024,
) -> GatherResult:
    """Gather with an :class:`~torch_affinity.samplers.AffinitySampler` (or a base sampler, a = 1).

    Args:
        scene: occluders or ``None``.
        positions: (P, 3) points; normals: (P, 3) normals.
        sampler: an ``AffinitySampler`` or a base sampler with one ray per candidate.
        rays: ``"candidates"``: candidates per point, an int or a (P,) int tensor;
            ``"traced"``: the traced rays per point to reach.
        budget: ``"candidates"`` (exactly unbiased), ``"traced"`` (ratio estimator, O(1/N) bias)
            or ``"predicted"`` (targets a traced count, exactly unbiased); see the module docstring.
        max_candidates: cap on candidates per point for ``"traced"`` and ``"predicted"``
            (default ``64 * rays``).
        seed, sequence, ray_epsilon: as in :func:`~torch_affinity.gather_irradiance`.
        tile_points: points whose maps are held at once.

    Returns:
        A :class:`~torch_affinity.gather.GatherResult`.

    Raises:
        ValueError: bad points, budget or sampler.
    """
    positions, normals = check_points(positions, normals)
    P = positions.shape[0]
    if budget == "predicted":
        start_time = time.perf_counter()
        goal = torch.as_tensor(rays, dtype=torch.int64)
        pilot = gather_adaptive(scene, positions, normals, sampler, rays, seed=seed ^ PILOT_SEED, sequence=sequence, ray_epsilon=ray_epsilon, tile_points=tile_points)
        rate = (pilot.traced + 1).to(torch.float64) / (pilot.candidates + 2).to(torch.float64)  # Laplace-smoothed
        cap = max_candidates or 64 * int(goal.max()) if P else 1
        budget_p = torch.ceil(goal.to(torch.float64) / rate).to(torch.int64).clamp_(min=goal, max=cap) if P else goal
        result = gather_adaptive(scene, positions, normals, sampler, budget_p, seed=seed, sequence=sequence, ray_epsilon=ray_epsilon, tile_points=tile_points)
        result.seconds = time.perf_counter() - start_time
        return result
    if budget not in ("candidates", "traced"):
        raise ValueError(f"unknown budget {budget!r}: expected 'candidates', 'traced' or 'predicted'")
    target = torch.as_tensor(rays, dtype=torch.int64).expand(P).clone() if P else torch.zeros(0, dtype=torch.int64)
    if P and int(target.min()) < 1:
        raise ValueError(f"rays must be at least 1 per point, got {int(target.min())}")
    if getattr(sampler, "rays_per_candidate", 1) != 1:
        raise ValueError("adaptive gathering needs one ray per candidate")
    rule = getattr(sampler, "rule", None)
    K = (getattr(sampler, "round_size", None) or int(target.max())) if P else 1
    cap = torch.full((P,), max_candidates or 0, dtype=torch.int64) if max_candidates else 64 * target
    start_time = time.perf_counter()
    directions = make_sequence(sequence, sampler.dims, seed)
    roulette = RandomSequence(1, seed, ROULETTE_STREAM)
    origins = offset_origins(positions, normals, ray_epsilon)
    moments = _MaskedMoments(P)
    traced = torch.zeros(P, dtype=torch.int64)
    for p0 in range(0, P, tile_points):
        rows = torch.arange(p0, min(P, p0 + tile_points))
        R = len(rows)
        if rule is not None:
            rule.start(R)
        done = torch.zeros(R, dtype=torch.int64)
        n_traced = torch.zeros(R, dtype=torch.int64)
        goal, limit = target[rows], cap[rows]
        active = torch.arange(R)
        while active.numel():
            ra = rows[active]
            u = directions.sample(ra, done[active], K).reshape(-1, sampler.dims)  # (A*K, dims)
            n = normals[ra].repeat_interleave(K, 0)
            rec = sampler.sample(u, n)
            slots = active.repeat_interleave(K)
            support = rec.weight > 0
            a = torch.ones_like(rec.weight)
            if rule is not None:
                idx = torch.nonzero(support).squeeze(1)
                a[idx] = rule.accept(slots[idx], rec.wi[idx])
            xi = roulette.sample(ra, done[active], K).reshape(-1)
            keep = (support & (xi < a)).reshape(-1, K)  # (A, K)
            j = torch.arange(K)
            if budget == "candidates":
                counted = j[None] < (goal[active] - done[active])[:, None]
            else:
                before = torch.cumsum(keep, 1) - keep.to(torch.int64)  # kept ones earlier in the round
                counted = (before < (goal[active] - n_traced[active])[:, None]) & (j[None] < (limit[active] - done[active])[:, None])
            keep &= counted
            kidx = torch.nonzero(keep.reshape(-1)).squeeze(1)
            L = rec.Le[kidx].to(torch.float64)
            if scene is not None and kidx.numel():
                o, d = origins[ra[kidx // K]], rec.wi[kidx].to(torch.float32)
                if scene.emissive:
                    hit, Lhit = scene.hit_radiance(o, d)
                    L = torch.where(hit[:, None] > 0, Lhit.to(torch.float64), L)
                else:
                    L = L * (1 - scene.occluded(o, d)).to(torch.float64)[:, None]
            unweighted = L * rec.weight[kidx, None]  # f / p
            values = torch.zeros(len(rec.weight), 3, dtype=torch.float64)
            values[kidx] = unweighted / a[kidx, None]
            if rule is not None and kidx.numel():
                rule.observe(slots[kidx], rec.wi[kidx], a[kidx], L, rec.Le[kidx], luminance(unweighted))
            values = values.reshape(-1, K, 3)
            moments.add(ra, values, counted)
            if rule is not None:
                rule.count(active, counted.sum(1))
            done[active] += counted.sum(1)
            n_traced[active] += keep.sum(1)
            if budget == "candidates":
                still = done[active] < goal[active]
            else:
                still = (n_traced[active] < goal[active]) & (done[active] < limit[active])
            active = active[still]
        traced[rows] = n_traced
    mean, var = moments.mean_and_variance()
    return GatherResult(mean, var, traced, moments.count, time.perf_counter() - start_time)
