"""Batched irradiance gathering at many shading points: the public entry point.

:func:`gather_irradiance` validates its inputs, resolves the budget (the ``"predicted"`` pilot
pass) and runs one of two engines on the same data:

- ``"native"`` (default): :mod:`torch_affinity.native`, the round loop as fused compiled passes
  over fixed groups of points, threads owning groups end to end;
- ``"torch"``: :mod:`torch_affinity.torch_engine`, the tensorized reference.

Both make the same decisions from the same numbers (tests compare them point by point).
"""

from __future__ import annotations

import time

import torch

from .estimator import GatherResult, Moments
from .native import engine as native
from .samplers import AffinitySampler
from .samplers.base import DirectionSampler
from .scene import DEFAULT_RAY_EPSILON, Scene, offset_origins
from .torch_engine import gather_rounds, gather_tiles

PILOT_SEED = 0x5BD1E995
"""Mixed into the seed of the pilot pass of the ``"predicted"`` budget."""

ENGINES = ("native", "torch")
BUDGETS = ("candidates", "traced", "predicted")


def check_points(positions: torch.Tensor, normals: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Validate shading points; return float64 positions and unit normals.

    Args:
        positions: (P, 3) points; normals: (P, 3) normals (normalised here).

    Raises:
        ValueError: wrong shapes, non-finite values or a (near) zero-length normal, naming the
            first bad point.
    """
    positions, normals = torch.as_tensor(positions), torch.as_tensor(normals)
    for name, t in (("positions", positions), ("normals", normals)):
        if t.ndim != 2 or t.shape[1] != 3:
            raise ValueError(f"{name} must have shape (P, 3), got {tuple(t.shape)}")
        if not t.is_floating_point():
            raise ValueError(f"{name} must be floating point, got {t.dtype}")
    if positions.shape[0] != normals.shape[0]:
        raise ValueError(f"positions and normals differ in length: {positions.shape[0]} vs {normals.shape[0]}")
    positions, normals = positions.to(torch.float64), normals.to(torch.float64)
    for name, t in (("positions", positions), ("normals", normals)):
        bad = ~torch.isfinite(t).all(1)
        if bool(bad.any()):
            i = int(torch.nonzero(bad)[0])
            raise ValueError(f"{name}[{i}] is not finite: {t[i].tolist()}")
    length = normals.norm(dim=1)
    bad = length < 1e-12
    if bool(bad.any()):
        i = int(torch.nonzero(bad)[0])
        raise ValueError(f"normals[{i}] has zero length: {normals[i].tolist()}")
    return positions, normals / length[:, None]


def gather_irradiance(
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
    engine: str | None = None,
    threads: int | None = None,
    group_size: int = native.DEFAULT_GROUP,
    tile_rays: int = 1 << 20,
) -> GatherResult:
    """Estimate irradiance at P points from candidates drawn by ``sampler``.

    Candidate i of a point draws ``wi ~ p`` and contributes ``Y_i = L(wi) V(wi) cos / p``;
    candidates outside the BSDF support contribute 0 and are counted but never traced. With an
    :class:`~torch_affinity.samplers.AffinitySampler` a candidate is kept with probability ``a``
    (from the rays of earlier rounds) and weighted by ``1 / a``. Budgets:

    - ``"candidates"``: ``rays`` candidates per point (an int, or a (P,) int tensor fixed before
      the gather); ``sum Y / rays`` is **exactly unbiased**.
    - ``"traced"``: the paper's rule, draw until ``rays`` rays are traced (at most
      ``max_candidates``), divide by the candidate total T. T is a stopping time: a ratio
      estimator, consistent but **biased** by O(1/N) (even with constant acceptance a,
      E[N / T] > a).
    - ``"predicted"``: targets ``rays`` traced rays and stays **exactly unbiased**. A pilot pass
      with ``rays`` candidates per point and an independent seed measures each point's
      acceptance; the main pass then draws a fixed ``ceil(rays / rate)`` candidates per point
      (at most ``max_candidates``). The pilot's rays are not used in the estimate; its time
      counts in ``seconds``.

    Sums are float64 per point, shifted by the first value (a constant integrand has exactly zero
    variance).

    Args:
        scene: occluders, or ``None`` for none.
        positions: (P, 3) shading points.
        normals: (P, 3) normals (normalised here).
        sampler: a base sampler (``sample``/``pdf``, ``dims``, ``rays_per_candidate``) or an
            :class:`~torch_affinity.samplers.AffinitySampler`.
        rays: the budget per point (see above).
        budget: ``"candidates"``, ``"traced"`` or ``"predicted"``.
        max_candidates: candidate cap per point for ``"traced"`` and ``"predicted"`` (default
            ``64 * rays``).
        seed: seed of every random number used.
        sequence: ``"halton"`` (indexed by each point's own candidate counter, shifted per point)
            or ``"random"`` (hashed); results are pure functions of (seed, point, counter).
        ray_epsilon: relative ray-origin offset (see :func:`~torch_affinity.scene.offset_origins`).
        engine: ``"native"`` (the default) or ``"torch"`` (the tensorized reference). Samplers
            the native loop cannot run (multi-ray estimators, user-defined samplers or ratings)
            run on the torch engine by default; asking for ``"native"`` with them is an error.
        threads: native worker threads (default: the CPU count); results do not depend on it.
        group_size: points per native group; results do not depend on it.
        tile_rays: rays per tile of the torch engine.

    Returns:
        A :class:`GatherResult`; ``seconds`` is the wall time of the whole call (compilation and
        pilot passes included).

    Raises:
        ValueError: bad points (see :func:`check_points`), budget, engine or sampler.
    """
    start_time = time.perf_counter()
    positions, normals = check_points(positions, normals)
    if budget not in BUDGETS:
        raise ValueError(f"unknown budget {budget!r}: expected one of {', '.join(BUDGETS)}")
    if engine not in (None, *ENGINES):
        raise ValueError(f"unknown engine {engine!r}: expected 'native' or 'torch'")
    P = positions.shape[0]
    goal = torch.as_tensor(rays, dtype=torch.int64).expand(P).clone() if P else torch.zeros(0, dtype=torch.int64)
    if P and int(goal.min()) < 1:
        raise ValueError(f"rays must be at least 1 per point, got {int(goal.min())}")
    cap = torch.full((P,), int(max_candidates), dtype=torch.int64) if max_candidates else 64 * goal
    options = dict(seed=seed, sequence=sequence, ray_epsilon=ray_epsilon, engine=engine, threads=threads, group_size=group_size, tile_rays=tile_rays)
    if budget == "predicted":
        pilot = gather_irradiance(scene, positions, normals, sampler, goal, **{**options, "seed": seed ^ PILOT_SEED})
        rate = (pilot.traced + 1).to(torch.float64) / (pilot.candidates + 2).to(torch.float64)  # Laplace-smoothed
        main = torch.ceil(goal.to(torch.float64) / rate).to(torch.int64)
        main = torch.minimum(torch.maximum(main, goal), torch.full_like(goal, max_candidates or 64 * int(goal.max()))) if P else goal
        result = gather_irradiance(scene, positions, normals, sampler, main, **options)
        result.seconds = time.perf_counter() - start_time
        return result
    traced_budget = budget == "traced"
    runs_natively = native.supports(sampler)
    if engine == "native" and not runs_natively:
        raise ValueError(f"the native engine cannot run {type(sampler).__name__} (multi-ray, user-defined sampler or rating): use engine='torch'")
    if engine != "torch" and runs_natively:
        origins = offset_origins(positions, normals, ray_epsilon)
        sums = native.run(
            scene, normals, origins, sampler, goal, cap, traced_budget=traced_budget, seed=seed, sequence=sequence, threads=threads, group_size=group_size
        )
        mean, var = Moments.from_sums(sums.count, sums.shift, sums.sum1, sums.sum2).mean_and_variance()
        return GatherResult(mean, var, torch.from_numpy(sums.traced), torch.from_numpy(sums.count), time.perf_counter() - start_time)
    if isinstance(sampler, AffinitySampler) or traced_budget or isinstance(rays, torch.Tensor):
        result = gather_rounds(
            scene, positions, normals, sampler, goal, budget=budget, max_candidates=max_candidates, seed=seed, sequence=sequence, ray_epsilon=ray_epsilon
        )
    else:
        result = gather_tiles(scene, positions, normals, sampler, int(rays), seed=seed, sequence=sequence, ray_epsilon=ray_epsilon, tile_rays=tile_rays)
    result.seconds = time.perf_counter() - start_time
    return result
