"""Batched irradiance gathering at many shading points with a base direction sampler."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from .kernels import kernel
from .scene import DEFAULT_RAY_EPSILON, Scene, offset_origins
from .sequences import make_sequence
from .validation import check_choice, check_int, check_max_candidates, check_points, check_rays, check_ray_epsilon, check_scene_and_sampler, check_seed

PROGRESS_CANDIDATES = 1 << 22
"""Gathers of more candidates than this (about 2 s or more) show a progress bar on stderr."""


def progress_bar(total: int, unit: str, enabled: bool):
    """A tqdm bar on stderr, shown only after 2 s (``enabled`` False: never)."""
    import sys

    from tqdm import tqdm

    return tqdm(total=total, unit=unit, file=sys.stderr, delay=2.0, leave=False, disable=not enabled, desc="gather")


def check_gather_arguments(
    scene, positions, normals, sampler, rays, budget: str, max_candidates, seed, sequence: str, ray_epsilon: float,
) -> tuple[torch.Tensor, torch.Tensor, int | torch.Tensor, int | None]:
    """Validate every argument of a gather (shared by :func:`gather_irradiance` and
    :func:`~torch_affinity.adaptive.gather_adaptive`); returns ``(positions, normals, rays, max_candidates)``."""
    check_scene_and_sampler(scene, sampler)
    positions, normals = check_points(positions, normals)
    rays = check_rays(rays, positions.shape[0])
    check_choice("budget", budget, ("candidates", "traced", "predicted"))
    check_choice("sequence", sequence, ("halton", "random"))
    max_candidates = check_max_candidates(max_candidates)
    if max_candidates is not None and budget == "candidates":
        raise ValueError("max_candidates applies to the 'traced' and 'predicted' budgets only")
    check_seed(seed)
    check_ray_epsilon(ray_epsilon)
    return positions, normals, rays, max_candidates


def check_no_nan(result: "GatherResult") -> "GatherResult":
    """Raise ``RuntimeError`` if an estimate or a variance is NaN (a bug, never a user error)."""
    if bool(torch.isnan(result.irradiance).any()) or bool(torch.isnan(result.variance).any()):
        raise RuntimeError("internal error: the gather produced a NaN estimate; please report it")
    return result


@dataclass
class GatherResult:
    """Per-point irradiance estimates.

    Attributes:
        irradiance: (P, 3) float64 estimate of E per RGB channel.
        variance: (P, 3) float64 estimated variance of each estimate (sample variance of the
            candidates' values / candidates; ``inf`` with a single candidate). With Halton
            numbers this is the conservative i.i.d. formula.
        traced: (P,) int64 rays traced (candidates inside the BSDF support, all rays of the
            candidate for multi-ray estimators).
        candidates: (P,) int64 candidates drawn.
        seconds: wall time of the gather.
    """

    irradiance: torch.Tensor
    variance: torch.Tensor
    traced: torch.Tensor
    candidates: torch.Tensor
    seconds: float


@kernel
def _shifted_sums(values: torch.Tensor, scale: torch.Tensor, shift: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-point sums of ``d`` and ``d * d``, ``d = sum_s values * scale - shift`` per candidate.

    Args:
        values: (R, K, S, 3) float32 or float64 radiance of the S rays of K candidates.
        scale: (R, K, S) float64 weights; shift: (R, 3) float64.

    Returns:
        Two (R, 3) float64 tensors.
    """
    # Channel first: with channel-major values (as the environment sampler's Le) every
    # reduction reads contiguous memory.
    d = (values.permute(3, 0, 1, 2).to(torch.float64) * scale).sum(3) - shift.T[:, :, None]  # (3, R, K)
    return d.sum(2).T, (d * d).sum(2).T


class _Moments:
    """Per-point float64 sums of candidate values, shifted by the first value for stability.

    The shift makes the variance of a constant integrand exactly zero and avoids cancellation.
    """

    def __init__(self, n_points: int) -> None:
        self.shift = torch.zeros(n_points, 3, dtype=torch.float64)
        self.sum = torch.zeros(n_points, 3, dtype=torch.float64)
        self.sum_sq = torch.zeros(n_points, 3, dtype=torch.float64)
        self.count = torch.zeros(n_points, dtype=torch.int64)

    def add(self, rows: torch.Tensor, values: torch.Tensor, scale: torch.Tensor | None = None, counted: torch.Tensor | None = None) -> None:
        """Add the candidate values ``values * scale`` of points ``rows`` (first call sets the shift).

        Args:
            rows: (R,) int64 point ids.
            values: (R, K, 3) candidate values, or (R, K, S, 3) values of S rays per candidate
                (summed per candidate); float32 or float64.
            scale: optional (R, K) or (R, K, S) float64 factors of ``values``.
            counted: optional (R, K) bool: only these candidates count (the first of every
                point's first call must).
        """
        if values.ndim == 3:
            values = values[:, :, None]
            scale = None if scale is None else scale[:, :, None]
        R, K, S = values.shape[:3]
        scale = torch.ones((), dtype=torch.float64).expand(R, K, S) if scale is None else scale.to(torch.float64)
        first_value = (values[:, 0].to(torch.float64) * scale[:, 0, :, None]).sum(1)
        first = self.count[rows] == 0
        self.shift[rows] = torch.where(first[:, None], first_value, self.shift[rows])
        if counted is None or bool(counted.all()):
            s1, s2 = _shifted_sums(R * K * S, values, scale, self.shift[rows])
            self.count[rows] += K
        else:
            d = ((values.to(torch.float64) * scale[..., None]).sum(2) - self.shift[rows][:, None]) * counted[..., None]
            s1, s2 = d.sum(1), (d * d).sum(1)
            self.count[rows] += counted.sum(1)
        self.sum[rows] += s1
        self.sum_sq[rows] += s2

    def mean_and_variance(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-point estimates (P, 3) and the estimated variance of each (``inf`` below 2 candidates)."""
        m = self.count.to(torch.float64)[:, None]
        mean = torch.where(m > 0, self.shift + self.sum / m.clamp_min(1), torch.zeros_like(self.sum))
        centred = (self.sum_sq - self.sum * self.sum / m.clamp_min(1)).clamp_min(0.0)
        var = torch.where(m > 1, centred / (m - 1).clamp_min(1) / m.clamp_min(1), torch.full_like(self.sum, float("inf")))
        return mean, var


def gather_irradiance(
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
    tile_rays: int = 1 << 20,
    progress: bool = True,
) -> GatherResult:
    """Estimate irradiance at P points with ``rays`` candidates each, drawn from a base sampler.

    Candidate i of a point draws ``wi ~ p`` and contributes ``Y_i = L(wi) V(wi) cos / p``
    (``weight`` of the sample record); candidates outside the BSDF support (``weight == 0``)
    contribute 0 and are counted but never traced. The estimate ``sum Y_i / rays`` is
    **unbiased**: every ``Y_i`` has expectation E because each direction is marginally
    distributed as ``p`` (pseudo-random, or Halton shifted by a uniform random offset per point).
    Points are processed in tiles of about ``tile_rays`` rays to bound memory; sums are float64.

    An :class:`~torch_affinity.samplers.AffinitySampler`, a per-point budget tensor or
    ``budget="traced"`` run the round loop of :func:`torch_affinity.adaptive.gather_adaptive`
    (see there for the unbiasedness of each budget).

    Args:
        scene: occluders, or ``None`` for none.
        positions: (P, 3) shading points.
        normals: (P, 3) normals (normalised here).
        sampler: a base sampler (``sample``/``pdf``, ``dims``, ``rays_per_candidate``).
        rays: candidates per point (an int, or a (P,) int tensor fixed before the gather);
            with ``budget="traced"`` the traced rays to reach per point.
        budget: ``"candidates"`` (exactly unbiased) or ``"traced"`` (the paper's rule: a
            ratio estimator with O(1/N) bias).
        max_candidates: cap on candidates per point with ``budget="traced"``.
        seed: seed of every random number used.
        sequence: ``"halton"`` or ``"random"``.
        ray_epsilon: absolute floor of the ray-origin offset (see :func:`~torch_affinity.scene.offset_origins`).
        tile_rays: rays per tile (over points, and over the candidates of a point whose budget
            alone exceeds it): memory stays bounded whatever the budget.
        progress: show a progress bar on stderr when the gather runs longer than about 2 s.

    Returns:
        A :class:`GatherResult`.

    Raises:
        ValueError: bad points (see :func:`~torch_affinity.validation.check_points`), a budget
            that is not an integer in [1, MAX_RAYS], a bad seed, sequence, scene or sampler, or an
            environment-only sampler on a scene with emitting meshes (biased: use ``mis``).
    """
    if budget != "candidates" or isinstance(rays, (torch.Tensor, np.ndarray)) or hasattr(sampler, "rule"):
        from .adaptive import gather_adaptive

        return gather_adaptive(
            scene, positions, normals, sampler, rays, budget=budget, max_candidates=max_candidates,
            seed=seed, sequence=sequence, ray_epsilon=ray_epsilon, progress=progress,
        )
    positions, normals, rays, _ = check_gather_arguments(scene, positions, normals, sampler, rays, budget, max_candidates, seed, sequence, ray_epsilon)
    tile_rays = check_int("tile_rays", tile_rays, 1)
    start_time = time.perf_counter()
    P, M, S = positions.shape[0], int(rays), sampler.rays_per_candidate
    seq = make_sequence(sequence, sampler.dims, seed)
    origins = offset_origins(positions, normals, ray_epsilon)
    moments = _Moments(P)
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
                idx, counts = traced_rays(rec.weight, R)
                o, d = traced_origins(origins[rows], counts), traced_directions(rec.wi, idx)
                Le, weight = shade(scene, idx, o, d, rec.Le, rec.weight)
                moments.add(rows, Le.view(R, m, S, 3), weight.view(R, m, S))
                traced[rows] += counts
                bar.update(R * m)
    mean, var = moments.mean_and_variance()
    return check_no_nan(GatherResult(mean, var, traced, moments.count, time.perf_counter() - start_time))


def traced_rays(weight: torch.Tensor, groups: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """The rays to trace, those of positive weight, and their number in each group.

    Args:
        weight: (N,) float64 Monte Carlo weights.
        groups: the rays form this many equal consecutive groups (e.g. one per point).

    Returns:
        ``(idx, counts)``: (n,) int64 increasing ray indices, (groups,) int64 traced rays per group.
    """
    idx = np.flatnonzero(weight.numpy() > 0)
    bounds = np.searchsorted(idx, np.arange(groups + 1) * (weight.shape[0] // max(groups, 1)))
    return torch.from_numpy(idx), torch.from_numpy(np.diff(bounds))


def traced_origins(origins: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """(n, 3) float32 origins of the traced rays: ``origins`` (R, 3) float32 repeated ``counts`` (R,) times."""
    return torch.from_numpy(np.repeat(origins.numpy(), counts.numpy(), axis=0))


def traced_directions(wi: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(n, 3) float32 directions ``wi[idx]`` of the traced rays; ``wi`` (N, 3), ``idx`` (n,) int64."""
    return torch.from_numpy(np.take(wi.numpy(), idx.numpy(), axis=0).astype(np.float32, copy=False))


def shade(scene: Scene | None, idx: torch.Tensor, origins: torch.Tensor, directions: torch.Tensor, Le: torch.Tensor, weight: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Trace rays ``idx`` and fold their visibility into radiance and weight: value = ``L * w``.

    Updates ``Le`` (emitting occluders) or ``weight`` (black ones) in place and returns both:
    pass tensors the caller owns (a fresh sample record).

    Args:
        scene: occluders or ``None``.
        idx: (n,) int64 indices of the traced rays among N.
        origins: (n, 3) float32 offset origins and directions: (n, 3) unit directions of them.
        Le: (N, 3) float32 predicted environment radiance; weight: (N,) float64 weights.

    Returns:
        ``(L, w)``: (N, 3) float32 and (N,) float64; ``w`` is 0 where a black occluder is hit,
        ``L`` the occluder's radiance where an emitting one is (the inputs when nothing is hit).
    """
    if scene is None or idx.numel() == 0:
        return Le, weight
    if scene.emissive:
        hit, Lhit = scene.hit_radiance(origins, directions)
        hit = np.flatnonzero(hit.numpy())
        Le[idx[hit]] = Lhit[hit]
    else:
        occluded = np.flatnonzero(scene.occluded(origins, directions).numpy())
        weight[idx[occluded]] = 0.0
    return Le, weight
