"""The torch engine: the tensorized reference implementation of both loops.

- :func:`gather_tiles`: base samplers under a fixed candidate budget, all candidates of a tile
  of points at once (also the only loop of multi-ray estimators such as
  :class:`~torch_affinity.samplers.PowerMISSampler`).
- :func:`gather_rounds`: the round loop of adaptive gathering. Per tile of points and per
  round, every active point draws ``round_size`` candidates from the base sampler; all
  candidates of a round use the acceptance as it was before the round; the round's traced
  rays then update the rule's state.

Every operation is a whole-tensor pass; the native engine (:mod:`torch_affinity.native`) runs
the same arithmetic as fused loops and is checked against this one.
"""

from __future__ import annotations

import time

import torch

from .envmap import luminance
from .estimator import GatherResult, Moments, shade, traced_directions, traced_origins, traced_rays
from .samplers.base import DirectionSampler, Feedback
from .scene import DEFAULT_RAY_EPSILON, Scene, offset_origins
from .sequences import make_sequence


def gather_tiles(
    scene: Scene | None,
    positions: torch.Tensor,
    normals: torch.Tensor,
    sampler: DirectionSampler,
    rays: int,
    *,
    seed: int = 0,
    sequence: str = "halton",
    ray_epsilon: float = DEFAULT_RAY_EPSILON,
    tile_rays: int = 1 << 20,
) -> GatherResult:
    """All ``rays`` candidates of every point at once, in tiles of about ``tile_rays`` rays: the
    loop of base samplers under a fixed candidate budget (any ``rays_per_candidate``).

    Args and result as in :func:`~torch_affinity.gather_irradiance`.
    """
    start_time = time.perf_counter()
    P, M, S = positions.shape[0], int(rays), sampler.rays_per_candidate
    seq = make_sequence(sequence, sampler.dims, seed)
    origins = offset_origins(positions, normals, ray_epsilon)
    moments = Moments(P)
    traced = torch.zeros(P, dtype=torch.int64)
    tile = max(1, tile_rays // (M * S))
    for p0 in range(0, P, tile):
        rows = torch.arange(p0, min(P, p0 + tile))
        R = len(rows)
        u = seq.sample(rows, torch.zeros_like(rows), M).reshape(-1, sampler.dims)  # (R*M, dims)
        rec = sampler.sample(u, normals[rows, None].expand(R, M, 3).reshape(-1, 3))  # R*M*S rays
        idx, counts = traced_rays(rec.weight, R)
        o, d = traced_origins(origins[rows], counts), traced_directions(rec.wi, idx)
        Le, weight = shade(scene, idx, o, d, rec.Le, rec.weight)
        moments.add(rows, Le.view(R, M, S, 3), weight.view(R, M, S))
        traced[rows] = counts
    mean, var = moments.mean_and_variance()
    return GatherResult(mean, var, traced, moments.count, time.perf_counter() - start_time)


def gather_rounds(
    scene: Scene | None,
    positions: torch.Tensor,
    normals: torch.Tensor,
    sampler: DirectionSampler,
    rays: int | torch.Tensor,
    *,
    budget: str = "candidates",
    max_candidates: int | None = None,
    seed: int = 0,
    sequence: str = "halton",
    ray_epsilon: float = DEFAULT_RAY_EPSILON,
    tile_points: int | None = None,
) -> GatherResult:
    """The round loop: gather with an :class:`~torch_affinity.samplers.AffinitySampler` (or a
    base sampler, a = 1) in rounds of the sampler's ``round_size`` candidates per point.

    Args:
        scene: occluders or ``None``.
        positions: (P, 3) points; normals: (P, 3) normals.
        sampler: an ``AffinitySampler`` or a base sampler with one ray per candidate.
        rays: ``"candidates"``: candidates per point, an int or a (P,) int tensor;
            ``"traced"``: the traced rays per point to reach.
        budget: ``"candidates"`` (exactly unbiased) or ``"traced"`` (ratio estimator, O(1/N)
            bias); see :func:`~torch_affinity.gather_irradiance`.
        max_candidates: cap on candidates per point for ``"traced"`` (default ``64 * rays``).
        seed, sequence, ray_epsilon: as in :func:`~torch_affinity.gather_irradiance`.
        tile_points: points whose maps are held at once (default: about 2^16 candidates a round).

    Returns:
        A :class:`~torch_affinity.gather.GatherResult`.

    Raises:
        ValueError: bad points, budget or sampler.
    """
    P = positions.shape[0]
    if budget not in ("candidates", "traced"):
        raise ValueError(f"unknown budget {budget!r}: expected 'candidates' or 'traced'")
    target = torch.as_tensor(rays, dtype=torch.int64).expand(P).clone() if P else torch.zeros(0, dtype=torch.int64)
    if P and int(target.min()) < 1:
        raise ValueError(f"rays must be at least 1 per point, got {int(target.min())}")
    if getattr(sampler, "rays_per_candidate", 1) != 1:
        raise ValueError("adaptive gathering needs one ray per candidate")
    rule = getattr(sampler, "rule", None)
    K = (getattr(sampler, "round_size", None) or int(target.max())) if P else 1
    tile_points = tile_points or max(1, (1 << 16) // K)
    cap = torch.full((P,), max_candidates or 0, dtype=torch.int64) if max_candidates else 64 * target
    start_time = time.perf_counter()
    directions = make_sequence(sequence, sampler.dims, seed)
    origins = offset_origins(positions, normals, ray_epsilon)
    moments = Moments(P)
    traced = torch.zeros(P, dtype=torch.int64)
    j = torch.arange(K)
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
            A, ra = active.numel(), rows[active]
            u = directions.sample(ra, done[active], K).reshape(-1, sampler.dims)  # (A*K, dims)
            rec = sampler.sample(u, normals[ra, None].expand(A, K, 3).reshape(-1, 3))
            slots = active.repeat_interleave(K)  # (A*K,) map of each candidate
            if rule is not None:
                pixels, a = sampler.acceptance(slots, rec)
                keep = (rec.weight > 0) & sampler.roulette(ra, done[active], K, a, seed)
            else:
                a = torch.ones_like(rec.weight)
                keep = rec.weight > 0
            keep = keep.reshape(A, K)
            if budget == "candidates":
                counted = j[None] < (goal[active] - done[active])[:, None]
            else:  # stop at the goal-th traced ray, and at the cap
                before = torch.cumsum(keep, 1) - keep.to(torch.int64)  # kept ones earlier in the round
                counted = (before < (goal[active] - n_traced[active])[:, None]) & (j[None] < (limit[active] - done[active])[:, None])
            keep &= counted
            weight = torch.where(keep.reshape(-1), rec.weight / a, 0.0)  # (A*K,) roulette-weighted
            idx, counts = traced_rays(weight, A)
            Le_predicted = rec.Le[idx]
            L, w = shade(scene, idx, traced_origins(origins[ra], counts), traced_directions(rec.wi, idx), rec.Le, weight)
            if rule is not None and idx.numel():
                returned = L[idx] * (w[idx] > 0)[:, None]  # radiance the traced rays brought back
                base_weight = rec.weight[idx]
                rule.observe(Feedback(
                    slots[idx], pixels[:, idx], a[idx], returned, Le_predicted,
                    luminance(returned.to(torch.float64)) * base_weight, luminance(Le_predicted.to(torch.float64)) * base_weight,
                ))
            if rule is not None:
                rule.count(active, counted.sum(1))
            moments.add(ra, L.view(A, K, 3), w.view(A, K), counted)
            done[active] += counted.sum(1)
            n_traced[active] += counts
            if budget == "candidates":
                still = done[active] < goal[active]
            else:
                still = (n_traced[active] < goal[active]) & (done[active] < limit[active])
            active = active[still]
        traced[rows] = n_traced
    mean, var = moments.mean_and_variance()
    return GatherResult(mean, var, traced, moments.count, time.perf_counter() - start_time)
