"""What both engines share: the result record, float64 per-point moments, and the traced rays
(compaction, origins, directions, shading by the scene's answers)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .scene import Scene

PROGRESS_CANDIDATES = 1 << 22
"""Gathers of more candidates than this (about 2 s or more) show a progress bar on stderr."""


class _NoBar:
    """What :func:`progress_bar` returns when disabled: a context whose ``update`` does nothing."""

    def __enter__(self) -> _NoBar:
        return self

    def __exit__(self, *exc) -> None:
        return None

    def update(self, n: int = 1) -> None:
        return None


def progress_bar(total: int, unit: str, enabled: bool):
    """A tqdm bar on stderr, shown only after 2 s (``enabled`` False: never, and no tqdm is made)."""
    if not enabled:
        return _NoBar()
    import sys

    from tqdm import tqdm

    return tqdm(total=total, unit=unit, file=sys.stderr, delay=2.0, leave=False, desc="gather")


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
        seconds: wall time of the whole gather call (compilation and pilot passes included).
        pilot_traced: (P,) int64 the rays of a ``share="pilot"`` sampler's pilot, counted in
            ``traced`` too (``None`` without one).
    """

    irradiance: torch.Tensor
    variance: torch.Tensor
    traced: torch.Tensor
    candidates: torch.Tensor
    seconds: float
    pilot_traced: torch.Tensor | None = None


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


class Moments:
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
            s1, s2 = _shifted_sums(values, scale, self.shift[rows])
            self.count[rows] += K
        else:
            d = ((values.to(torch.float64) * scale[..., None]).sum(2) - self.shift[rows][:, None]) * counted[..., None]
            s1, s2 = d.sum(1), (d * d).sum(1)
            self.count[rows] += counted.sum(1)
        self.sum[rows] += s1
        self.sum_sq[rows] += s2

    @classmethod
    def from_sums(cls, count, shift, sum_, sum_sq) -> Moments:
        """Moments from the native engine's (P,) int64 counts and (P, 3) float64 sums (numpy)."""
        m = cls.__new__(cls)  # (no empty tensors to throw away)
        m.count, m.shift, m.sum, m.sum_sq = (torch.from_numpy(a) for a in (count, shift, sum_, sum_sq))
        return m

    def mean_and_variance(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-point estimates (P, 3) and the estimated variance of each (``inf`` below 2 candidates)."""
        # (numpy: the same IEEE operations as torch's, at a fifth of the call overhead)
        count = self.count.numpy()
        m = np.maximum(count, 1).astype(np.float64)[:, None]
        total = self.sum.numpy()
        mean = self.shift.numpy() + total / m
        mean[count == 0] = 0.0
        centred = np.maximum(self.sum_sq.numpy() - total * total / m, 0.0)
        var = centred / np.maximum(m - 1, 1) / m
        var[count <= 1] = np.inf
        return torch.from_numpy(mean), torch.from_numpy(var)


def dark_rays(scene: Scene | None, Le: torch.Tensor) -> torch.Tensor | None:
    """Rays (N,) bool whose value is 0 whatever they hit: toward a black pixel (``Le`` (N, 3) all
    zero) in a scene without emitting meshes. They count as candidates of value 0 and are not
    traced (the estimate is the same). ``None`` when every ray may carry light (an emitting mesh)."""
    if scene is not None and scene.emissive:
        return None
    return (Le == 0).all(1)


def traced_rays(weight: torch.Tensor, groups: int = 1, dark: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The rays to trace, those of positive weight (and not ``dark``), and their number in each group.

    Args:
        weight: (N,) float64 Monte Carlo weights.
        groups: the rays form this many equal consecutive groups (e.g. one per point).
        dark: (N,) bool rays known to carry nothing (:func:`dark_rays`), or ``None``.

    Returns:
        ``(idx, counts)``: (n,) int64 increasing ray indices, (groups,) int64 traced rays per group.
    """
    mask = weight.numpy() > 0
    if dark is not None:
        mask &= ~dark.numpy()
    idx = np.flatnonzero(mask)
    bounds = np.searchsorted(idx, np.arange(groups + 1) * (weight.shape[0] // max(groups, 1)))
    return torch.from_numpy(idx), torch.from_numpy(np.diff(bounds))


def traced_origins(origins: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """(n, 3) float32 origins of the traced rays: ``origins`` (R, 3) float32 repeated ``counts`` (R,) times."""
    return torch.from_numpy(np.repeat(origins.numpy(), counts.numpy(), axis=0))


def traced_directions(wi: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(n, 3) float32 directions ``wi[idx]`` of the traced rays; ``wi`` (N, 3), ``idx`` (n,) int64."""
    return torch.from_numpy(np.take(wi.numpy(), idx.numpy(), axis=0).astype(np.float32, copy=False))


def shade(
    scene: Scene | None, idx: torch.Tensor, origins: torch.Tensor, directions: torch.Tensor, Le: torch.Tensor, weight: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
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


def check_no_nan(result: GatherResult) -> GatherResult:
    """Raise ``RuntimeError`` if an estimate or a variance is NaN (a bug, never a user error)."""
    if np.isnan(result.irradiance.numpy()).any() or np.isnan(result.variance.numpy()).any():
        raise RuntimeError("internal error: the gather produced a NaN estimate; please report it")
    return result
