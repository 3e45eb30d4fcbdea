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

import contextlib
import threading
import time
import weakref

import torch

from .envmap import luminance
from .estimator import PROGRESS_CANDIDATES, GatherResult, Moments, dark_rays, progress_bar, shade, traced_directions, traced_origins, traced_rays
from .samplers.affinity import SHARE_PILOT_SEED, AffinitySampler, EfficiencyRule
from .samplers.base import DirectionSampler, Feedback
from .samplers.record import DirectionSample
from .scene import DEFAULT_RAY_EPSILON, Scene, offset_origins, unoccludable
from .sequences import make_sequence
from .validation import MAX_ROUND, MEMORY_LIMIT, candidate_caps

_RULE_LOCKS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_RULE_LOCKS_GUARD = threading.Lock()


def _rule_lock(rule: object) -> threading.Lock:
    """The lock of an acceptance rule's state (one per rule, kept as long as the rule lives)."""
    with _RULE_LOCKS_GUARD:
        lock = _RULE_LOCKS.get(rule)
        if lock is None:
            lock = _RULE_LOCKS[rule] = threading.Lock()
        return lock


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
    progress: bool = True,
) -> GatherResult:
    """All ``rays`` candidates of every point at once, in tiles of about ``tile_rays`` rays (over
    points, and over the candidates of a point whose budget alone exceeds it, so memory stays
    bounded whatever the budget): the loop of base samplers under a fixed candidate budget (any
    ``rays_per_candidate``). Args and result as in :func:`~torch_affinity.gather_irradiance`.
    """
    start_time = time.perf_counter()
    P, M, S = positions.shape[0], int(rays), sampler.rays_per_candidate
    seq = make_sequence(sequence, sampler.dims, seed)
    origins = offset_origins(positions, normals, ray_epsilon, scene, native=False)
    moments = Moments(P)
    traced = torch.zeros(P, dtype=torch.int64)
    tile = max(1, tile_rays // (M * S))
    chunk = max(1, min(M, tile_rays // S))  # candidates per point per step (all of them unless one point exceeds the tile)
    with progress_bar(P * M, "candidate", progress and P * M > PROGRESS_CANDIDATES) as bar:
        for p0 in range(0, P, tile):
            rows = torch.arange(p0, min(P, p0 + tile))
            R = len(rows)
            for c0 in range(0, M, chunk):
                m = min(chunk, M - c0)
                u = seq.sample(rows, torch.full_like(rows, c0), m).reshape(-1, sampler.dims)  # (R*m, dims)
                rec = sampler.sample(u, normals[rows, None].expand(R, m, 3).reshape(-1, 3))  # R*m*S rays
                idx, counts = traced_rays(rec.weight, R, dark_rays(scene, rec.Le))
                o, d = traced_origins(origins[rows], counts), traced_directions(rec.wi, idx)
                Le, weight = shade(scene, idx, o, d, rec.Le, rec.weight)
                moments.add(rows, Le.view(R, m, S, 3), weight.view(R, m, S))
                traced[rows] += counts
                bar.update(R * m)
    mean, var = moments.mean_and_variance()
    return GatherResult(mean, var, traced, moments.count, time.perf_counter() - start_time)


def _pilot(
    scene: Scene | None, normals: torch.Tensor, origins: torch.Tensor, sampler: AffinitySampler, rows: torch.Tensor, ids: torch.Tensor | None,
    sequence: str, seed: int, count: int, settled: torch.Tensor | None = None,
) -> torch.Tensor:
    """A pilot for the tile ``rows`` (share="pilot"): ``count`` candidates a point of the base
    sampler from an independent stream, traced; their visibility fills the groups' maps only.
    Points ``settled`` (R,) bool from the start (their whole share group: nothing can occlude
    them) get none: nobody reads their group's map. Returns the rays (R,) int64 it traced per
    point."""
    R = len(rows)
    pid = rows if ids is None else ids[rows]
    u = make_sequence(sequence, sampler.dims, seed ^ SHARE_PILOT_SEED).sample(pid, torch.zeros(R, dtype=torch.int64), count).reshape(-1, sampler.dims)
    rec = sampler.base.sample(u, normals[rows, None].expand(R, count, 3).reshape(-1, 3))
    slots = torch.arange(R).repeat_interleave(count)
    weight = torch.where(rec.weight > 0, rec.weight, 0.0)
    if settled is not None:
        weight = torch.where(settled.repeat_interleave(count), 0.0, weight)
    idx, counts = traced_rays(weight, R, dark_rays(scene, rec.Le))
    L, w = shade(scene, idx, traced_origins(origins[rows], counts), traced_directions(rec.wi, idx), rec.Le.clone(), weight)  # (rec.Le stays the prediction)
    kept = DirectionSample(rec.wi[idx], rec.pdf[idx], rec.weight[idx], rec.Le[idx], None if rec.pixel is None else rec.pixel[idx])
    pixels = sampler.rule.pixels(slots[idx], kept)
    sampler.rule.observe_pilot(slots[idx], pixels, L[idx] * (w[idx] > 0)[:, None], rec.Le[idx])
    return counts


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
    progress: bool = True,
    share_weight: torch.Tensor | None = None,
    ids: torch.Tensor | None = None,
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
        max_candidates: cap on candidates per point for ``"traced"`` (default ``64 * rays``, at
            most ``MAX_RAYS``).
        seed, sequence, ray_epsilon: as in :func:`~torch_affinity.gather_irradiance`.
        tile_points: points whose maps are held at once (default: about 2^16 candidates a round,
            and at most :data:`~torch_affinity.validation.MEMORY_LIMIT` bytes of maps).
        progress: show a progress bar on stderr when the gather runs longer than about 2 s.
        share_weight: (P,) float64 every point's weight of its share group's evidence (a rule
            with shared learning; tiles then hold whole groups).
        ids: (P,) int64 the ids keying each point's numbers (default its index).

    Returns:
        A :class:`~torch_affinity.estimator.GatherResult`.

    Raises:
        ValueError: maps larger than the memory limit (the arguments are checked by
            :func:`~torch_affinity.gather_irradiance`).
    """
    # The rule's state (its maps and statistics) lives on it: two torch gathers of one sampler at
    # once (from two threads) take turns, rather than share it.
    with _rule_lock(sampler.rule) if isinstance(sampler, AffinitySampler) else contextlib.nullcontext():
        P = positions.shape[0]
        target = torch.as_tensor(rays, dtype=torch.int64).expand(P).clone() if P else torch.zeros(0, dtype=torch.int64)
        adaptive = isinstance(sampler, AffinitySampler)
        rule = sampler.rule if adaptive else None
        cap = candidate_caps(target, max_candidates)
        most = (int(target.max()) if budget == "candidates" else int(cap.max())) if P else 1  # candidates any point may draw
        # The round: never more than any point can draw (a larger one only draws uncounted candidates),
        # and at most MAX_ROUND (rounds of a base sampler, a = 1, may be cut freely: same result).
        K = max(1, min(sampler.round_size if adaptive else most, most, MAX_ROUND))
        map_bytes = sampler.map_bytes_per_point() if adaptive else 0
        if map_bytes > MEMORY_LIMIT:
            raise ValueError(
                f"one point's affinity map needs about {map_bytes / 2**30:.1f} GiB, more than the limit of {MEMORY_LIMIT / 2**30:.0f} GiB: lower the resolution"
            )
        default_tile = max(1, (1 << 16) // K)
        if map_bytes:
            default_tile = max(1, min(default_tile, MEMORY_LIMIT // map_bytes))
        tile_points = tile_points or default_tile
        share = getattr(rule, "share", 0)
        if share:  # tiles of whole share groups
            tile_points = max(share, tile_points // share * share)
        start_time = time.perf_counter()
        directions = make_sequence(sequence, sampler.dims, seed)
        origins = offset_origins(positions, normals, ray_epsilon, scene, native=False)
        settles_free = isinstance(rule, EfficiencyRule) and rule.settles_unoccludable
        free = rule.free_to_settle(unoccludable(scene, origins, normals)) if settles_free else None
        moments = Moments(P)
        traced = torch.zeros(P, dtype=torch.int64)
        pilot_rays = torch.zeros(P, dtype=torch.int64) if getattr(rule, "pilot", 0) and share else None
        j = torch.arange(K)
        total = int(target.sum())  # candidates, or traced rays to reach
        with progress_bar(total, "candidate" if budget == "candidates" else "ray", progress and total > PROGRESS_CANDIDATES) as bar:
            for p0 in range(0, P, tile_points):
                rows = torch.arange(p0, min(P, p0 + tile_points))
                R = len(rows)
                if rule is not None:
                    rule.start(R)
                    if share:
                        rule.set_share_weights(share_weight[rows])
                    if free is not None:
                        rule.settle_unoccludable(free[rows])
                pilot_traced = 0
                if rule is not None and share and rule.pilot:
                    pilot_traced = _pilot(scene, normals, origins, sampler, rows, ids, sequence, seed, rule.pilot, None if free is None else free[rows])
                done = torch.zeros(R, dtype=torch.int64)
                n_traced = torch.zeros(R, dtype=torch.int64)
                goal, limit = target[rows], cap[rows]
                active = torch.arange(R)
                while active.numel():
                    A, ra = active.numel(), rows[active]
                    pid = ra if ids is None else ids[ra]  # the ids keying the points' numbers
                    u = directions.sample(pid, done[active], K).reshape(-1, sampler.dims)  # (A*K, dims)
                    rec = sampler.sample(u, normals[ra, None].expand(A, K, 3).reshape(-1, 3))
                    slots = active.repeat_interleave(K)  # (A*K,) map of each candidate
                    if rule is not None:
                        pixels, a = sampler.acceptance(slots, rec)
                        keep = (rec.weight > 0) & sampler.roulette(pid, done[active], K, a, seed)
                    else:
                        a = torch.ones_like(rec.weight)
                        keep = rec.weight > 0
                    dark = dark_rays(scene, rec.Le)
                    if dark is not None:  # value 0 whatever they hit: counted, not traced
                        keep &= ~dark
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
                    if rule is not None:  # 1 - a of the counted candidates that met the rule (in the support, not dark)
                        met = counted & (rec.weight > 0).reshape(A, K) & (True if dark is None else ~dark.reshape(A, K))
                        rule.count(active, counted.sum(1), torch.where(met, 1.0 - a.reshape(A, K), 0.0).sum(1))
                    moments.add(ra, L.view(A, K, 3), w.view(A, K), counted)
                    done[active] += counted.sum(1)
                    n_traced[active] += counts
                    if budget == "candidates":
                        still = done[active] < goal[active]
                    else:
                        still = (n_traced[active] < goal[active]) & (done[active] < limit[active])
                    active = active[still]
                    bar.update(int(counted.sum()) if budget == "candidates" else int(counts.sum()))
                traced[rows] = n_traced + pilot_traced  # the pilot's rays were traced too
                if pilot_rays is not None:
                    pilot_rays[rows] = pilot_traced
        mean, var = moments.mean_and_variance()
        return GatherResult(mean, var, traced, moments.count, time.perf_counter() - start_time, pilot_rays)
