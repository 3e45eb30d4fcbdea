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

import time

import torch

from .envmap import luminance
from .gather import (
    PROGRESS_CANDIDATES, GatherResult, _Moments, check_gather_arguments, check_no_nan, progress_bar, shade, traced_directions,
    traced_origins, traced_rays,
)
from .scene import DEFAULT_RAY_EPSILON, Scene, offset_origins
from .sequences import RandomSequence, make_sequence
from .validation import MAX_ROUND, MEMORY_LIMIT, check_int

PILOT_SEED = 0x5BD1E995
"""Mixed into the seed of the pilot pass of the ``"predicted"`` budget."""

ROULETTE_STREAM = 7
"""Stream of the roulette uniforms: independent of every direction dimension (DESIGN.md 4)."""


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
    tile_points: int | None = None,
    progress: bool = True,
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
        tile_points: points whose maps are held at once (default: about 2^16 candidates a round,
            and at most :data:`~torch_affinity.validation.MEMORY_LIMIT` bytes of maps).
        progress: show a progress bar on stderr when the gather runs longer than about 2 s.

    Returns:
        A :class:`~torch_affinity.gather.GatherResult`. With ``"traced"`` or ``"predicted"``
        and a base sampler of zero total mass (an environment sampler on a black map) nothing
        is drawn: every estimate is exactly 0 with variance 0, and 0 candidates are reported.

    Raises:
        ValueError: bad points, budget or sampler (see :func:`~torch_affinity.gather.check_gather_arguments`),
            a sampler with more than one ray per candidate, or maps larger than the memory limit.
    """
    positions, normals, rays, max_candidates = check_gather_arguments(
        scene, positions, normals, sampler, rays, budget, max_candidates, seed, sequence, ray_epsilon)
    if getattr(sampler, "rays_per_candidate", 1) != 1:
        raise ValueError(f"budget {budget!r} (and per-point budgets) need a sampler with one ray per candidate, not mis-power")
    if tile_points is not None:
        tile_points = check_int("tile_points", tile_points, 1)
    P = positions.shape[0]
    base = getattr(sampler, "base", sampler)
    if budget != "candidates" and getattr(base, "total", None) == 0.0:  # nothing to draw: E = 0 exactly
        zeros = torch.zeros(P, 3, dtype=torch.float64)
        return GatherResult(zeros, zeros.clone(), torch.zeros(P, dtype=torch.int64), torch.zeros(P, dtype=torch.int64), 0.0)
    if budget == "predicted":
        start_time = time.perf_counter()
        goal = torch.as_tensor(rays, dtype=torch.int64)
        pilot = gather_adaptive(scene, positions, normals, sampler, rays, seed=seed ^ PILOT_SEED, sequence=sequence, ray_epsilon=ray_epsilon, tile_points=tile_points, progress=progress)
        rate = (pilot.traced + 1).to(torch.float64) / (pilot.candidates + 2).to(torch.float64)  # Laplace-smoothed
        cap = min(max_candidates or 64 * int(goal.max()), 1 << 24) if P else 1
        budget_p = torch.ceil(goal.to(torch.float64) / rate).to(torch.int64).clamp_(min=goal, max=cap) if P else goal
        result = gather_adaptive(scene, positions, normals, sampler, budget_p, seed=seed, sequence=sequence, ray_epsilon=ray_epsilon, tile_points=tile_points, progress=progress)
        result.seconds = time.perf_counter() - start_time
        return result
    target = torch.as_tensor(rays, dtype=torch.int64).expand(P).clone() if P else torch.zeros(0, dtype=torch.int64)
    rule = getattr(sampler, "rule", None)
    cap = torch.full((P,), max_candidates or 0, dtype=torch.int64) if max_candidates else 64 * target
    most = (int(target.max()) if budget == "candidates" else int(cap.max())) if P else 1  # candidates any point may draw
    # The round: never more than any point can draw (a larger one only draws uncounted candidates),
    # and at most MAX_ROUND (rounds of a base sampler, a = 1, may be cut freely: same result).
    K = max(1, min(getattr(sampler, "round_size", None) or most, most, MAX_ROUND))
    map_bytes = sampler.map_bytes_per_point() if hasattr(sampler, "map_bytes_per_point") else 0
    if map_bytes > MEMORY_LIMIT:
        raise ValueError(f"one point's affinity map needs about {map_bytes / 2**30:.1f} GiB, more than the limit of {MEMORY_LIMIT / 2**30:.0f} GiB: lower the resolution")
    default_tile = max(1, (1 << 16) // K)
    if map_bytes:
        default_tile = max(1, min(default_tile, MEMORY_LIMIT // map_bytes))
    tile_points = tile_points or default_tile
    start_time = time.perf_counter()
    directions = make_sequence(sequence, sampler.dims, seed)
    roulette = RandomSequence(1, seed, ROULETTE_STREAM)
    origins = offset_origins(positions, normals, ray_epsilon)
    moments = _Moments(P)
    traced = torch.zeros(P, dtype=torch.int64)
    j = torch.arange(K)
    total = int(target.sum())  # candidates, or traced rays to reach
    bar = progress_bar(total, "candidate" if budget == "candidates" else "ray", progress and total > PROGRESS_CANDIDATES)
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
            a = rule.accept(slots, rec.wi) if rule is not None else torch.ones_like(rec.weight)
            if rule is not None and not bool(((a > 0) & (a <= 1)).all()):  # also catches NaN
                raise RuntimeError("internal error: an acceptance probability is not in (0, 1]; please report it")
            xi = roulette.sample(ra, done[active], K).reshape(-1)
            keep = ((rec.weight > 0) & (xi < a)).reshape(A, K)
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
                rule.observe(
                    slots[idx], rec.wi[idx], a[idx], returned, Le_predicted,
                    luminance(returned.to(torch.float64)) * base_weight, luminance(Le_predicted.to(torch.float64)) * base_weight,
                )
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
            bar.update(int(counted.sum()) if budget == "candidates" else int(counts.sum()))
        traced[rows] = n_traced
    bar.close()
    mean, var = moments.mean_and_variance()
    return check_no_nan(GatherResult(mean, var, traced, moments.count, time.perf_counter() - start_time))
