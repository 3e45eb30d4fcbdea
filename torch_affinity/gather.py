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

from .estimator import PROGRESS_CANDIDATES, GatherResult, Moments, check_no_nan, progress_bar
from .native import engine as native
from .samplers import AffinitySampler
from .samplers.base import DirectionSampler
from .scene import DEFAULT_RAY_EPSILON, Scene, offset_origins
from .spatial import share_weights, spatial_order
from .torch_engine import gather_rounds, gather_tiles
from .validation import (
    candidate_caps,
    check_choice,
    check_int,
    check_max_candidates,
    check_points,
    check_ray_epsilon,
    check_rays,
    check_scene_and_sampler,
    check_seed,
    check_threads,
)

PILOT_SEED = 0x5BD1E995
"""Mixed into the seed of the pilot pass of the ``"predicted"`` budget."""

ENGINES = ("native", "torch")
BUDGETS = ("candidates", "traced", "predicted")


def check_gather_arguments(
    scene: Scene | None, positions: torch.Tensor, normals: torch.Tensor, sampler: DirectionSampler, rays: int | torch.Tensor,
    budget: str, max_candidates: int | None, seed: int, sequence: str, ray_epsilon: float, engine: str | None,
    threads: int | None, group_size: int, tile_rays: int,
) -> tuple[torch.Tensor, torch.Tensor, int | torch.Tensor, int | None, int | None]:
    """Validate every argument of :func:`gather_irradiance` (:mod:`torch_affinity.validation`).

    Returns:
        ``(positions, normals, rays, max_candidates, threads)``: (P, 3) float64 points and unit
        normals, the budget (an int or a (P,) int64 tensor), and the checked options.
    """
    check_scene_and_sampler(scene, sampler)
    positions, normals = check_points(positions, normals)
    rays = check_rays(rays, positions.shape[0])
    check_choice("budget", budget, BUDGETS)
    check_choice("sequence", sequence, ("halton", "random"))
    if engine is not None:
        check_choice("engine", engine, ENGINES)
    max_candidates = check_max_candidates(max_candidates)
    if max_candidates is not None and budget == "candidates":
        raise ValueError("max_candidates applies to the 'traced' and 'predicted' budgets only")
    check_seed(seed)
    check_ray_epsilon(ray_epsilon)
    check_int("group_size", group_size, 1)
    check_int("tile_rays", tile_rays, 1)
    return positions, normals, rays, max_candidates, check_threads(threads)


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
    progress: bool = True,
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
      with ``rays`` candidates per point (at most ``max_candidates``) and an independent seed measures each point's
      acceptance; the main pass then draws a fixed ``ceil(rays / rate)`` candidates per point
      (at most ``max_candidates``). The pilot's rays are not used in the estimate; its time
      counts in ``seconds``.

    Sums are float64 per point, shifted by the first value (a constant integrand has exactly zero
    variance).

    With an affinity sampler that shares learning (``share="group"`` or ``"pilot"``) the points are
    run in a spatial order (:func:`~torch_affinity.spatial.spatial_order`) and the results put
    back in the order given; each point keeps the numbers of its own index, and a pilot's rays
    are counted in ``traced`` (its time in ``seconds``).

    Args:
        scene: occluders, or ``None`` for none.
        positions: (P, 3) shading points.
        normals: (P, 3) normals (normalised here).
        sampler: a base sampler (``sample``/``pdf``, ``dims``, ``rays_per_candidate``) or an
            :class:`~torch_affinity.samplers.AffinitySampler`.
        rays: the budget per point (see above).
        budget: ``"candidates"``, ``"traced"`` or ``"predicted"``.
        max_candidates: candidate cap per point for ``"traced"`` and ``"predicted"`` (default
            ``64 * rays``, at most ``MAX_RAYS``, as a cap given).
        seed: seed of every random number used.
        sequence: ``"halton"`` (indexed by each point's own candidate counter, shifted per point)
            or ``"random"`` (hashed); results are pure functions of (seed, point, counter).
        ray_epsilon: absolute floor of the ray-origin offset (see :func:`~torch_affinity.scene.offset_origins`).
        engine: ``"native"`` (the default) or ``"torch"`` (the tensorized reference). Samplers
            the native loop cannot run (multi-ray estimators, user-defined samplers or ratings)
            run on the torch engine by default; asking for ``"native"`` with them is an error.
        threads: native worker threads (default: the CPU count); results do not depend on it.
        group_size: most points per native group (fewer when their maps would not stay in
            cache); results do not depend on it.
        tile_rays: rays per tile of the torch engine (over points, and over the candidates of a
            point whose budget alone exceeds it).
        progress: show a progress bar on stderr when the gather runs longer than about 2 s.

    Returns:
        A :class:`GatherResult`; ``seconds`` is the wall time of the whole call (compilation and
        pilot passes included).

    Raises:
        ValueError: bad points (see :func:`~torch_affinity.validation.check_points`), a budget that
            is not an integer in [1, MAX_RAYS], a bad seed, sequence, engine, scene or sampler, or
            an environment-only sampler on a scene with emitting meshes (biased: use ``mis``).
    """
    start_time = time.perf_counter()
    positions, normals, rays, max_candidates, threads = check_gather_arguments(
        scene, positions, normals, sampler, rays, budget, max_candidates, seed, sequence, ray_epsilon, engine, threads, group_size, tile_rays
    )
    P = positions.shape[0]
    goal = torch.as_tensor(rays, dtype=torch.int64).expand(P).clone() if P else torch.zeros(0, dtype=torch.int64)
    cap = candidate_caps(goal, max_candidates)
    base = sampler.base if isinstance(sampler, AffinitySampler) else sampler
    if budget != "candidates" and getattr(base, "total", None) == 0.0:  # nothing to draw: E = 0 exactly
        zeros = torch.zeros(P, 3, dtype=torch.float64)
        empty = torch.zeros(P, dtype=torch.int64)
        return GatherResult(zeros, zeros.clone(), empty, empty.clone(), time.perf_counter() - start_time)
    options = dict(
        seed=seed, sequence=sequence, ray_epsilon=ray_epsilon, engine=engine, threads=threads, group_size=group_size, tile_rays=tile_rays, progress=progress
    )
    if budget == "predicted":
        # (A pilot of ``rays`` candidates a point, or of its cap when that is lower: never more
        # candidates than the main pass may draw.)
        pilot = gather_irradiance(scene, positions, normals, sampler, torch.minimum(goal, cap), **{**options, "seed": seed ^ PILOT_SEED})
        own = pilot.traced if pilot.pilot_traced is None else pilot.traced - pilot.pilot_traced  # (a share pilot's rays are not its candidates')
        rate = (own + 1).to(torch.float64) / (pilot.candidates + 2).to(torch.float64)  # Laplace-smoothed
        main = torch.ceil(goal.to(torch.float64) / rate).to(torch.int64)
        main = torch.minimum(torch.maximum(main, goal), cap) if P else goal  # (each point's own cap, as for "traced")
        result = gather_irradiance(scene, positions, normals, sampler, main, **options)
        result.seconds = time.perf_counter() - start_time
        return result
    if isinstance(sampler, AffinitySampler) and sampler.share != "none":
        # Shared learning: neighbours next to each other, then the gather in that order. (The
        # permutations use index_select: advanced indexing runs an OpenMP region whose threads
        # then spin for milliseconds, on the cores the native workers are about to use.)
        order = spatial_order(positions, normals, checked=True)
        sorted_positions, sorted_normals = positions.index_select(0, order), normals.index_select(0, order)
        result = _gather_ordered(
            scene, sorted_positions, sorted_normals, sampler, goal.index_select(0, order), cap.index_select(0, order),
            share_weights(sorted_positions, sorted_normals, sampler.rule.share, checked=True),
            ids=order, uniform=None, budget=budget, max_candidates=max_candidates, **options,
        )
        inverse = torch.empty_like(order)
        inverse.index_copy_(0, order, torch.arange(P))
        back = [t.index_select(0, inverse) for t in (result.irradiance, result.variance, result.traced, result.candidates)]
        result = GatherResult(*back, 0.0, None if result.pilot_traced is None else result.pilot_traced.index_select(0, inverse))
    else:
        uniform = None if isinstance(rays, torch.Tensor) else int(rays)
        result = _gather_ordered(
            scene, positions, normals, sampler, goal, cap, None, ids=None, uniform=uniform, budget=budget, max_candidates=max_candidates, **options
        )
    result.seconds = time.perf_counter() - start_time
    return check_no_nan(result)


def _gather_ordered(
    scene: Scene | None, positions: torch.Tensor, normals: torch.Tensor, sampler: DirectionSampler, goal: torch.Tensor, cap: torch.Tensor,
    share_weight: torch.Tensor | None, *, ids: torch.Tensor | None, uniform: int | None, budget: str, max_candidates: int | None, seed: int, sequence: str,
    ray_epsilon: float, engine: str | None, threads: int | None, group_size: int, tile_rays: int | None, progress: bool,
) -> GatherResult:
    """The gather of checked arguments on the chosen engine (points in the order given;
    ``ids``: the points' original indices, which key their numbers; ``uniform``: the one budget of
    every point, None for per-point budgets)."""
    traced_budget = budget == "traced"
    runs_natively = native.supports(sampler)
    if engine == "native" and not runs_natively:
        raise ValueError(
            f"the native engine cannot run {type(sampler).__name__}: it runs the environment, product and cosine samplers and their "
            "one-sample mixtures of one map with the map technique first and the cosine sampler second, bare or under an AffinitySampler "
            "on its base's map with the default rating (not multi-ray estimators, user-defined samplers or ratings); use engine='torch'"
        )
    if engine != "torch" and runs_natively:
        origins = offset_origins(positions, normals, ray_epsilon, scene)
        total = int(goal.sum())
        with progress_bar(total, "ray" if traced_budget else "candidate", progress and total > PROGRESS_CANDIDATES) as bar:
            sums = native.run(
                scene, normals, origins, sampler, goal, cap, traced_budget=traced_budget, seed=seed, sequence=sequence, threads=threads,
                group_size=group_size, progress=bar.update, share_weight=share_weight, ids=ids,
            )
        mean, var = Moments.from_sums(sums.count, sums.shift, sums.sum1, sums.sum2).mean_and_variance()
        pilot = None if sums.pilot is None else torch.from_numpy(sums.pilot)
        result = GatherResult(mean, var, torch.from_numpy(sums.traced), torch.from_numpy(sums.count), 0.0, pilot)
    elif isinstance(sampler, AffinitySampler) or traced_budget or uniform is None:
        if sampler.rays_per_candidate != 1:
            raise ValueError(f"budget {budget!r} (and per-point budgets) need a sampler with one ray per candidate, not mis-power")
        result = gather_rounds(
            scene, positions, normals, sampler, goal, budget=budget, max_candidates=max_candidates, seed=seed, sequence=sequence,
            ray_epsilon=ray_epsilon, progress=progress, share_weight=share_weight, ids=ids,
        )
    else:
        result = gather_tiles(
            scene, positions, normals, sampler, uniform, seed=seed, sequence=sequence, ray_epsilon=ray_epsilon, tile_rays=tile_rays, progress=progress,
        )
    return result
