"""Adaptive importance sampling by Russian roulette against an affinity map (Neulander 2010).

Candidates come from any base sampler; those outside the BSDF support are rejected outright;
the others are kept with probability ``a`` chosen from the rays traced before the current round
and weighted by ``1 / a`` when kept. Because ``a`` depends only on earlier rays and the roulette
uniform comes from its own stream, ``E[[kept] / a] = 1`` and every candidate's expected value is
the irradiance: the estimator is unbiased for any acceptance rule that keeps ``a > 0``.

Two acceptance rules:

- ``"paper"``: the paper's map. The rating of a traced ray (default: luminance of the returned
  radiance over the luminance the base predicted) is averaged per pixel of a lat-long pyramid
  with weights ``1 / a``; the finest non-empty pixel gives ``a`` (see
  :class:`~torch_affinity.affinity_map.AffinityMap`).
- ``"efficient"`` (default): the acceptance minimising variance x cost, in the spirit of
  efficiency-aware Russian roulette (Rath et al. 2022). For cells j of a lat-long grid with
  candidate share ``P_j`` and second moment ``M2_j`` of the unweighted values ``u = f / p``,
  ``V(a) C(a)`` with ``V = sum_j P_j M2_j / a_j - E^2`` and ``C = c_cand + c_ray sum_j P_j a_j``
  is stationary at ``a_j = sqrt(M2_j C / (c_ray V))``. Evaluated at the base sampler (a = 1), this
  is ``a_j = sqrt((1 + c_cand / c_ray) M2_j / (M2 - E^2))`` with ``M2 = sum_j P_j M2_j`` the
  point's average second moment and E its irradiance, both estimated without bias from the
  point's own traced rays whatever acceptance they had (so there is no feedback loop through
  the running variance of the adapted estimator, and rejection cannot run away). ``M2_j`` gets a prior of ``prior``
  pseudo-rays of the average, each scaled by the cell's predicted second moment per candidate
  over the point's (``rho_j``, see :func:`_efficient_acceptance`):
  ``(sum_j u^2 + prior M2 rho_j) / (t_j + prior)``, so a cell that has only
  returned darkness is rejected gradually (``a`` falls as ``sqrt(prior / (t_j + prior))``), a cell with
  average returns (what importance sampling aims for) is never rejected, and partly visible
  cells (penumbrae, a sun behind an edge) keep ``a`` near 1, and so does every cell of a point
  whose base estimate already has a low relative variance. A point that has seen only darkness
  so far rejects its cells the same way (``a = sqrt((1 + c) prior / (t_j + prior))``): a sun behind
  a wall is not traced 200 times before the first sky ray through a window comes back.
  A cell holding nearly all of the point's predicted light keeps ``a >= S_j^8`` (``S_j`` its share).
  Acceptance never drops below ``floor``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from ..affinity_map import MIN_AFFINITY, AffinityMap, cleared_map
from ..envmap import EnvironmentMap, luminance
from ..sequences import ROULETTE_STREAM, RandomSequence
from .base import AcceptanceRule, Feedback
from .mixture import MixtureSampler
from .record import DirectionSample

Rating = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

ALL_OF = 1.0 - 1e-9
"""A cell whose ``sum u_pred^2 / a`` is at least this share of the point's holds all of it (the same
sums, accumulated in another order)."""

EFFICIENT_PRIOR = 1.0
"""Default pseudo-rays of the point's average second moment in every cell of the efficient rule.
Measured against 2 and 4 (the earlier default): the same gain in the shadow, clutter, open sky
and the one-pixel sun, more in the rooms at equal traced rays (1.61x -> 1.79x, 1.71x -> 1.96x)
with a better worst decile (1.13 -> 1.17, 1.59 -> 1.78)."""

BRIGHT_CELL = 1.5
"""``rho_j`` (a cell's predicted second moment per candidate over its point's) above which the
cell's prior turns optimistic (see :func:`_efficient_acceptance`)."""

MIN_VISIBLE = 1e-3
"""Smallest visible share of a point's predicted second moment the optimistic prior divides by."""

SETTLE_CANDIDATES = 16
"""Fewest candidates after which a point that has seen no dimmed ray settles (``adapt="auto"``):
a direction set occluded half the time goes unseen by 16 rays with probability 2^-16."""

SAVINGS_CANDIDATES = 64
"""Candidates after which a point whose roulette rejects fewer than :data:`MIN_SAVINGS` of them
(in expectation, ``sum (1 - a) / n``) settles (``adapt="auto"``); at least two rounds, so that
one of them was drawn with a map."""

MIN_SAVINGS = 0.01
"""Fewest expected rejections per candidate that keep a point adapting after
:data:`SAVINGS_CANDIDATES` candidates: below it the map costs more than the rays it saves."""


def luminance_ratio(L: torch.Tensor, Le: torch.Tensor) -> torch.Tensor:
    """Default rating: ``lum(L) / lum(Le)`` of returned ``L`` (N, 3) over predicted ``Le`` (N, 3).

    Where the prediction is zero the rating is 1 if the ray returned light (an emitting
    occluder against a black sky) and 0 otherwise. May exceed 1 (bright occluders). (N,) float64.
    """
    return ratio_of(luminance(L.to(torch.float64)), luminance(Le.to(torch.float64)))


def ratio_of(got: torch.Tensor, want: torch.Tensor) -> torch.Tensor:
    """``got / want`` (N,) float64 of luminances, 1 where only ``want`` is 0 and light came back, 0
    where neither carries light (:func:`luminance_ratio`)."""
    return torch.where(want > 0, got / torch.where(want > 0, want, torch.ones_like(want)), (got > 0).to(torch.float64))


class PaperRule:
    """The paper's acceptance: the affinity map's value at the candidate's direction.

    Args:
        height, levels, tol, prior: the pyramid (see :class:`~torch_affinity.affinity_map.AffinityMap`).
        rating: rating of a traced ray ``(L, Le) -> r``.
        env: the environment map whose frame and pixels the cells are laid over, or ``None``.
    """

    def __init__(self, height: int, levels: int, tol: float, prior: float, rating: Rating, env: EnvironmentMap | None = None) -> None:
        self.height, self.levels, self.tol, self.prior, self.rating = height, levels, tol, prior, rating
        self.env = env
        self.map: AffinityMap | None = None

    def start(self, n_slots: int) -> None:
        """Empty maps for a tile of ``n_slots`` points (reused across tiles: an epoch bump)."""
        self.map = cleared_map(self.map, n_slots, self.height, self.levels, self.tol, self.prior, env=self.env)

    def pixels(self, slots: torch.Tensor, rec: DirectionSample) -> torch.Tensor:
        """Map pixels (levels, N) int64 of candidates ``rec`` of points ``slots`` (N,)."""
        return self.map.pixels(slots, rec.wi, rec.pixel)

    def accept(self, slots: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
        """Acceptance (N,) float64 of candidates at ``pixels`` (levels, N) of points ``slots`` (N,)."""
        return self.map.affinity(slots, None, pixels)

    def observe(self, feedback: Feedback) -> None:
        """Rate the traced rays (returned against predicted radiance) into the map, weights ``1 / a``."""
        r = self.rating(feedback.L, feedback.Le)
        if not isinstance(r, torch.Tensor) or r.shape != feedback.L.shape[:1]:
            got = tuple(r.shape) if isinstance(r, torch.Tensor) else type(r).__name__
            raise ValueError(f"rating must return a ({feedback.L.shape[0]},) tensor, one rating a ray, got {got}")
        if bool((r < 0).any()) or not bool(torch.isfinite(r).all()):
            raise ValueError("ratings must be finite and non-negative")
        self.map.update(feedback.slots, None, r, 1.0 / feedback.a, feedback.pixels)

    def count(self, slots: torch.Tensor, candidates: torch.Tensor, saved: torch.Tensor) -> None:
        """The paper's rule keeps no per-point statistics."""


def _efficient_acceptance(
    pix: torch.Tensor,
    slot: torch.Tensor,
    epoch: torch.Tensor,
    current: torch.Tensor,
    sum_u2: torch.Tensor,
    sum_w: torch.Tensor,
    prior_m2: torch.Tensor,
    scale: torch.Tensor,
    predicted_u2: torch.Tensor,
    inv_predicted: torch.Tensor,
    total_w: torch.Tensor,
    visible: torch.Tensor,
    floor: float,
    prior: float,
) -> torch.Tensor:
    """``a = clamp(max(scale sqrt(M2_j), S_j^8), floor, 1)`` per candidate.

    ``M2_j = (sum u^2 / a + prior M2 rho_j) / (sum 1 / a + prior)`` is the cell's second moment
    with a prior of ``prior`` pseudo-rays, each the point's average second moment ``M2`` scaled by
    ``rho_j = (S_j T + prior) / (t_j + prior)``, the cell's predicted second moment per candidate
    over the point's (shrunk to 1 by ``prior`` pseudo-rays): ``S_j`` is the cell's share of the
    second moment the base predicts for the point (the rays' unoccluded values), ``t_j`` its
    ``sum 1 / a`` and ``T`` the point's. A cell whose rays would be bright if they came back
    (a sun under a cosine or MIS base) is rejected more slowly than a dim one with the same
    evidence of darkness. The prior assumes the cell is as visible as the point is on average
    (``v``, the share of its predicted second moment that came back); for a cell brighter than
    :data:`BRIGHT_CELL` times the average it moves towards fully visible,
    ``rho_j (1 + (1 / v - 1) clamp(1 - BRIGHT_CELL / rho_j, 0, 1))``: a point at the sun's
    penumbra that has not yet seen the sun keeps tracing it (rejecting such a cell's one lit
    ray would cost the most), while under an environment sampler (``rho_j`` near 1 everywhere)
    nothing changes. A cell expected to hold nearly all the light is never rejected much,
    ``a >= S_j^8``: when one cell holds all the variance V(a) C(a) falls monotonically up to
    a = 1, whatever it has returned so far (a one-pixel sun that a point has not yet seen past
    an edge); the 8th power leaves cells holding a part of it (the few cells of a disc sun, 0.2-0.5 each)
    to their evidence.

    Args:
        pix: (N,) int64 map cell of each candidate; slot: (N,) int64 map of each candidate.
        epoch, sum_u2, sum_w: (slots * 2 h^2,) one-level map channels (``sum u^2 / a``,
            ``sum 1 / a`` of the traced rays per cell); current: (slots,) int32.
        predicted_u2: (slots * 2 h^2,) ``sum u_pred^2 / a`` per cell, ``u_pred`` the value the ray
            would have had unoccluded; inv_predicted: (slots,) ``1 / sum u_pred^2 / a`` per point;
            total_w: (slots,) ``sum 1 / a`` per point; visible: (slots,) ``v`` per point, in
            ``[MIN_VISIBLE, 1]``.
        prior_m2: (N,) float64 ``prior * M2`` of each candidate's point (times its group factor);
            scale: (slots,) float64 ``sqrt(cost / var)`` (0: no roulette).
        floor, prior: the rule's parameters.

    Returns:
        (N,) float64 acceptance (1 where ``scale`` is 0).
    """
    filled = epoch[pix] == current[slot]
    s2 = torch.where(filled, sum_u2[pix], 0.0)
    t = torch.where(filled, sum_w[pix], 0.0)  # estimated candidates in the cell
    k = scale[slot]
    share = torch.where(filled, predicted_u2[pix], 0.0) * inv_predicted[slot]  # of the predicted M2
    rho = (share * total_w[slot] + prior) / (t + prior)
    rho = rho * (1.0 + (1.0 / visible[slot] - 1.0) * (1.0 - BRIGHT_CELL / rho).clamp(0.0, 1.0))
    guard = share * share
    guard = guard * guard
    guard = guard * guard  # S_j^8
    a = torch.maximum(k * torch.sqrt((s2 + prior_m2 * rho) / (t + prior)), guard).clamp(floor, 1.0)
    return torch.where(k > 0, a, 1.0)


SHARE_PILOT_SEED = 0x27D4EB2F
"""Mixed into the seed of a pilot's numbers (``share="pilot"``): independent of the gather's."""

SHARE_KAPPA = 4.0
"""Pseudo-rays of the group's mean visibility in every cell of its map (shrinks the group factor
to 1). Measured against 1 (the earlier default) once the black and lit marks had come in, equal
traced rays, 1024 points, 4 seeds, 256 candidates: the room 2.48x -> 2.55x, the two-window room
2.84x -> 2.89x, clutter 1.20x -> 1.23x, the shadow 1.12x (over MIS 1.58x -> 1.66x, 1.59x -> 1.71x,
clutter 0.98x -> 1.01x); 8 and 16 read the same to 0.01, no factor at all (the marks alone) lost
the room's worst decile (1.21 -> 1.09)."""

DARK_ACCEPTANCE = 0.02
"""Acceptance at most of a cell in which a point's own ray came back black while no ray of its
group returned light within :data:`LIT_REACH` cells of it (``share="group"`` or ``"pilot"``)."""

GROUP_DARK_ACCEPTANCE = 0.5
"""Acceptance at most of a cell in which a ray of another point of the group (and none of the
point's own) came back black while no ray of the group returned light within :data:`LIT_REACH`
cells of it: a neighbour's wall may be the point's window, so it is rejected mildly."""

LIT_REACH = 2
"""Cells (rows and columns, columns wrapping around) around a cell in which a group ray returned
light that keep the rule's own acceptance, black rays of the point there notwithstanding."""


def group_factor(sum_vw: torch.Tensor, sum_w: torch.Tensor, vbar: torch.Tensor, lam: torch.Tensor) -> torch.Tensor:
    """The factor of a point's prior second moment in a cell from its group's rays: the cell's
    visibility over the group's mean ``vbar``, each group ray counted ``lam`` times and shrunk to
    1 by ``kappa`` pseudo-rays, ``(lam sum v / a + kappa vbar) / ((lam sum 1 / a + kappa) vbar)``
    (all (N,) float64; lam 0: factor 1)."""
    return (lam * sum_vw + SHARE_KAPPA * vbar) / ((lam * sum_w + SHARE_KAPPA) * vbar)


class EfficiencyRule:
    """Variance x cost optimal acceptance per cell, with a pseudo-ray prior (module docstring)."""

    def __init__(
        self, height: int, floor: float, candidate_cost: float, prior: float, env: EnvironmentMap | None = None, settle_after: int | None = None,
        share: int = 0, equal_area: bool = False, pilot: int = 0, savings_after: int | None = None, min_savings: float = MIN_SAVINGS,
    ) -> None:
        from ..validation import check_float

        floor = check_float("floor", floor, 0.0, 1.0, low_open=True)
        candidate_cost = check_float("candidate_cost", candidate_cost, 0.0)
        prior = check_float("prior (efficient rule)", prior, 0.0, low_open=True)
        self.height, self.floor, self.prior = height, float(floor), float(prior)
        self.cost = 1.0 + float(candidate_cost)  # of a traced candidate, in rays
        self.env = env
        self.settle_after = settle_after  # None: never settle
        self.savings_after = savings_after  # None: never settle on savings
        self.min_savings = float(min_savings)
        self.share = int(share)  # points per share group (0: each point learns alone)
        self.equal_area = bool(equal_area)
        self.pilot = int(pilot)  # pilot candidates per point filling the group maps first (0: none)
        self.group_map: AffinityMap | None = None  # per group and cell: sum v / a, sum 1 / a
        self.share_weight = torch.zeros(0, dtype=torch.float64)
        self.map: AffinityMap | None = None  # per cell: sum u^2 / a, sum 1 / a, sum u_pred^2 / a

    def start(self, n_slots: int) -> None:
        """Empty one-level maps holding ``sum u^2`` and the traced count per cell (reused across
        tiles), and zeroed per-point running sums of ``u / a``, ``u^2 / a`` and of candidates."""
        self.map = cleared_map(self.map, n_slots, self.height, 1, 0.0, 0.0, extra_channels=1, env=self.env, equal_area=self.equal_area)
        self.m2_predicted = torch.zeros(n_slots, dtype=torch.float64)
        self.e_sum = torch.zeros(n_slots, dtype=torch.float64)
        self.m2_sum = torch.zeros(n_slots, dtype=torch.float64)
        self.n = torch.zeros(n_slots, dtype=torch.float64)
        self.inv_a = torch.zeros(n_slots, dtype=torch.float64)  # sum 1 / a: the traced rays' estimate of the candidates
        self.dimmed = torch.zeros(n_slots, dtype=torch.float64)  # traced rays that returned less than predicted
        self.visible = torch.zeros(n_slots, dtype=torch.float64)  # sum v / a of the visibility v = min(1, returned / predicted)
        self.settled = torch.zeros(n_slots, dtype=torch.bool)
        self.saved = torch.zeros(n_slots, dtype=torch.float64)  # sum 1 - a: expected rejections
        self._round = (torch.zeros(0, dtype=torch.int64), torch.zeros(1, 0, dtype=torch.int64))  # this round's learning rays: slots, cells
        if self.share:
            groups = -(-n_slots // self.share)
            self.group_map = cleared_map(self.group_map, groups, self.height, 1, 0.0, 0.0, env=self.env, equal_area=self.equal_area)
            self.group_total = torch.zeros(groups, 2, dtype=torch.float64)
            pps = self.map.pixels_per_slot
            self.black = torch.zeros(n_slots * pps, dtype=torch.bool)  # cells where the point's own ray came back black
            self.lit_near = torch.zeros(groups * pps, dtype=torch.bool)  # cells within LIT_REACH of a group ray that returned light
            self.group_black = torch.zeros(groups * pps, dtype=torch.bool)  # cells where a ray of the group came back black

    @property
    def settles_unoccludable(self) -> bool:
        """Whether points whose rays nothing can occlude settle before their first round
        (:meth:`settle_unoccludable`, of the points :meth:`free_to_settle` picks): with
        ``adapt="auto"``."""
        return self.settle_after is not None

    def free_to_settle(self, free: torch.Tensor) -> torch.Tensor:
        """Of the points (P,) bool, in the gather's order, whose rays nothing can occlude, those
        that settle before their first round: all of them without sharing; with sharing, those
        whose whole share group (``share`` consecutive points) is such, as a point's rays also
        teach its group (a group of them alone would settle at its first check all the same:
        no ray of it can come back dimmed, and its acceptance is 1 until then)."""
        if not self.share or not free.numel():
            return free
        group = torch.arange(free.numel()) // self.share
        occludable = torch.zeros(int(group[-1]) + 1, dtype=torch.int64).index_add_(0, group, (~free).to(torch.int64))
        return free & (occludable[group] == 0)

    def settle_unoccludable(self, free: torch.Tensor) -> None:
        """Settle, before their first round, the slots (n_slots,) bool whose rays nothing can
        occlude (:func:`~torch_affinity.scene.unoccludable`; only where
        :attr:`settles_unoccludable`): none of their rays can come back dimmed, so their first
        check would settle them and their acceptance is 1 until then (nothing learnt yet). The
        estimates are the same; their rays just skip the map."""
        self.settled |= free

    def observe_pilot(self, slots: torch.Tensor, pixels: torch.Tensor, returned: torch.Tensor, predicted: torch.Tensor) -> None:
        """Add the visibility of pilot rays (a = 1) of points ``slots`` (N,) in cells ``pixels``
        (1, N) to their groups' maps: returned and predicted radiance (N, 3)."""
        if slots.numel():
            got, want = luminance(returned.to(torch.float64)), luminance(predicted.to(torch.float64))
            v = ratio_of(got, want).clamp(max=1.0)
            self._add_to_groups(slots, pixels[0], v, torch.ones_like(v), got, want)

    def _mark_lit(self, groups: torch.Tensor, gpix: torch.Tensor) -> None:
        """Mark the cells within :data:`LIT_REACH` of cells ``gpix`` (N,) of ``groups`` (N,) (rays
        that returned light) in the groups' maps; rows stop at the poles, columns wrap."""
        if not groups.numel():
            return
        h, pps = self.height, self.map.pixels_per_slot
        local = gpix - groups * pps
        row, col = local // (2 * h), local % (2 * h)
        reach = torch.arange(-LIT_REACH, LIT_REACH + 1)
        rows = row[:, None, None] + reach[None, :, None]
        cols = (col[:, None, None] + reach[None, None, :]) % (2 * h)
        inside = ((rows >= 0) & (rows < h)).expand(-1, -1, len(reach))
        near = groups[:, None, None] * pps + rows * (2 * h) + cols
        self.lit_near[near[inside]] = True

    def _add_to_groups(
        self, slots: torch.Tensor, pix: torch.Tensor, v: torch.Tensor, w: torch.Tensor, got: torch.Tensor, want: torch.Tensor
    ) -> None:
        """Add rays (N,) of ``slots`` in cells ``pix`` to their groups' maps: visibility ``v`` with
        weight ``w``, and the black and lit marks from their returned and predicted luminance
        ``got`` and ``want`` (all (N,))."""
        groups, gpix = self._group_pixels(slots, pix)
        self.group_map.update(groups, None, v, w, gpix[None])
        self.group_total.index_add_(0, groups, torch.stack((v * w, w), 1))
        self.group_black[gpix[(got <= 0) & (want > 0)]] = True
        self._mark_lit(groups[got > 0], gpix[got > 0])

    def set_share_weights(self, weights: torch.Tensor) -> None:
        """Every slot's weight lambda (n_slots,) float64 of its group's evidence (for the tile
        :meth:`start` opened; slot s is in group ``s // share``)."""
        self.share_weight = weights.to(torch.float64)

    def pixels(self, slots: torch.Tensor, rec: DirectionSample) -> torch.Tensor:
        """Map cells (1, N) int64 of candidates ``rec`` of points ``slots`` (N,)."""
        return self.map.pixels(slots, rec.wi, rec.pixel)

    def accept(self, slots: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
        """Acceptance (N,) float64 of candidates at ``pixels`` (1, N) of points ``slots`` (N,)."""
        n = self.n.clamp_min(1.0)
        m2 = self.m2_sum / n  # the base's second moment per candidate, per point
        var = m2 - (self.e_sum / n) ** 2  # the base's variance per candidate
        # A point that has seen only darkness: every cell's sum is 0 and any m2 = var > 0 gives
        # a = sqrt(cost prior / (t_j + prior)): cells rejected as they keep returning nothing.
        dark = (m2 <= 0) & (self.n > 0)
        m2 = torch.where(dark, 1.0, m2)
        var = torch.where(dark, 1.0, var)
        scale = torch.where((var > 0) & ~self.settled, (self.cost / var.clamp_min(1e-300)).sqrt(), torch.zeros_like(var))
        m = self.map
        predicted = self.m2_predicted.clamp_min(1e-300)
        prior_m2 = (self.prior * m2)[slots]
        if self.share:
            groups, gpix = self._group_pixels(slots, pixels[0])
            prior_m2 = prior_m2 * self._group_factor(slots, groups, gpix)
        a = _efficient_acceptance(
            pixels[0], slots, m.epoch, m.current, m.sum_rw, m.sum_w,
            prior_m2, scale, m.extra[0], 1.0 / predicted, self.inv_a,
            (self.m2_sum / predicted).clamp(MIN_VISIBLE, 1.0), self.floor, self.prior,
        )
        if self.share:  # black here, and no light of the group near: at most DARK_ACCEPTANCE
            unlit = ~self.lit_near[gpix] & (scale[slots] > 0)
            a = torch.where(unlit & self.group_black[gpix], a.clamp(max=GROUP_DARK_ACCEPTANCE), a)
            a = torch.where(unlit & self.black[pixels[0]], a.clamp(max=DARK_ACCEPTANCE), a)
        return a

    def _group_pixels(self, slots: torch.Tensor, pix: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Groups (N,) and their maps' cells (N,) of candidates in cells ``pix`` (N,) of ``slots`` (N,)."""
        groups = slots // self.share
        pps = self.map.pixels_per_slot
        return groups, groups * pps + (pix - slots * pps)

    def _group_factor(self, slots: torch.Tensor, groups: torch.Tensor, gpix: torch.Tensor) -> torch.Tensor:
        """The group factor (N,) of every candidate of ``slots`` (N,), in cells ``gpix`` (N,) of
        the maps of ``groups`` (N,) (:meth:`_group_pixels`; :func:`group_factor`)."""
        total = self.group_total[groups]
        lam = self.share_weight[slots]
        lam = torch.where((lam > 0) & (total[:, 1] > 0) & (total[:, 0] > 0), lam, 0.0)
        vbar = torch.where(lam > 0, total[:, 0] / torch.where(lam > 0, total[:, 1], 1.0), 1.0)
        g = self.group_map
        filled = g.epoch[gpix] == g.current[groups]
        return group_factor(torch.where(filled, g.sum_rw[gpix], 0.0), torch.where(filled, g.sum_w[gpix], 0.0), vbar, lam)

    def observe(self, feedback: Feedback) -> None:
        """Add the traced rays' unweighted luminance values ``u``, ``u_pred`` (``f / p``, returned
        and unoccluded) to their cells and to the point's sums, weighted by ``1 / a``, and count
        the rays that returned less than predicted (dimmed); settled points learn nothing more."""
        learning = ~self.settled[feedback.slots]
        slots, a, u, u_pred = feedback.slots[learning], feedback.a[learning], feedback.u[learning], feedback.u_pred[learning]
        got, want = luminance(feedback.L[learning].to(torch.float64)), luminance(feedback.Le[learning].to(torch.float64))
        self.dimmed.index_add_(0, slots, (got < want).to(torch.float64))
        self._round = (slots, feedback.pixels[:, learning])
        w = 1.0 / a
        v = ratio_of(got, want).clamp(max=1.0)
        self.visible.index_add_(0, slots, torch.where(want > 0, v, 1.0) * w)  # nothing predicted: nothing occluded
        self.map.update(slots, None, u * u, w, feedback.pixels[:, learning], extra=(u_pred * u_pred * w)[None])
        if self.share and slots.numel():
            pix = feedback.pixels[0, learning]
            self._add_to_groups(slots, pix, v, w, got, want)
            self.black[pix[(got <= 0) & (want > 0)]] = True
        self.e_sum.index_add_(0, slots, u / a)
        self.m2_sum.index_add_(0, slots, u * u / a)
        self.m2_predicted.index_add_(0, slots, u_pred * u_pred / a)
        self.inv_a.index_add_(0, slots, w)

    def count(self, slots: torch.Tensor, candidates: torch.Tensor, saved: torch.Tensor) -> None:
        """Add the round's counted candidates (A,) and their sums ``saved`` (A,) float64 of
        ``1 - a`` (over those that met the rule) of points ``slots`` (A,), and settle the points
        that reach ``settle_after`` candidates without a dimmed ray, or with every ray of the
        round in a cell holding all of their predicted second moment, or, from then on, whose
        rays show less of their base's candidates occluded than a candidate costs (roulette
        could not pay for its map), or, from ``savings_after`` candidates on, whose roulette
        rejects fewer than ``min_savings`` of their candidates: a = 1 for them from then on."""
        before = self.n[slots].clone()
        self.n[slots] += candidates.to(torch.float64)
        self.saved[slots] += saved
        round_slots, round_pixels = self._round
        self._round = (round_slots[:0], round_pixels[:, :0])
        if self.settle_after is None:
            return
        n, inv_a = self.n[slots], self.inv_a[slots]
        cheap = (n >= self.settle_after) & (inv_a > 0) & (inv_a - self.visible[slots] < (self.cost - 1.0) * inv_a)
        if self.savings_after is not None:
            cheap |= (n >= self.savings_after) & (self.saved[slots] < self.min_savings * n)
        self.settled[slots] |= cheap
        # The settle check, once, in the round a point reaches settle_after candidates: it settles
        # if no ray has been dimmed, or if every ray of the round fell in a cell holding all of
        # the point's predicted second moment (acceptance 1 whatever it returns: a one-pixel sun).
        check = torch.zeros_like(self.settled)
        check[slots] = ~self.settled[slots] & (self.n[slots] >= self.settle_after) & (before < self.settle_after)
        test = check[round_slots] & (self.dimmed[round_slots] > 0)
        whole = self.map.extra[0][round_pixels[0, test]] >= ALL_OF * self.m2_predicted[round_slots[test]]
        check[round_slots[test][~whole]] = False
        self.settled |= check


def environment_of(base) -> EnvironmentMap | None:
    """The environment map whose pixels ``base``'s samples report (``DirectionSample.pixel``),
    or ``None`` when it reports none or mixes two maps."""
    if isinstance(base, MixtureSampler):
        a, b = environment_of(base.a), environment_of(base.b)
        return a if a is b else None
    env = getattr(base, "env", None)
    return env if isinstance(env, EnvironmentMap) else None


class AffinitySampler:
    """Wraps a base sampler with Russian roulette against an adaptive affinity map.

    Used through :func:`torch_affinity.gather_irradiance`; unbiased for every rule and budget
    ``"candidates"`` (see the module docstring); the ``"traced"`` budget is a ratio estimator.

    Args:
        base: a base sampler with ``rays_per_candidate == 1`` (environment, cosine, mixture).
        rule: ``"efficient"`` (default) or ``"paper"``.
        resolution: rows of the finest map level (columns are twice as many).
        levels: pyramid levels (``"paper"`` rule only).
        tol: the paper's tolerance (``"paper"`` only; default 1); 0 disables rejection.
        prior: ``"paper"``: weight of the cleared pixels' average of 1 (default 1);
            ``"efficient"``: pseudo-rays of the point's average second moment in every cell
            (default :data:`EFFICIENT_PRIOR`, 1).
        round_size: candidates per point per round; the map is updated between rounds.
        rating: rating of a traced ray ``(L, Le) -> r`` (``"paper"`` only); default
            :func:`luminance_ratio`.
        floor: lowest acceptance of the ``"efficient"`` rule (default 0.1).
        candidate_cost: cost of a candidate relative to a traced ray (``"efficient"`` only;
            default 0.25). An option of one rule given with the other is an error.
        adapt: ``"auto"`` (default): with the ``"efficient"`` rule, a point *settles* after its
            first :data:`SETTLE_CANDIDATES` candidates (or its first round, if larger) when none of
            its rays returned less than the base predicted (nothing occluded them), or when all of
            that round's rays fell in one cell holding all of its predicted light (a one-pixel sun),
            or, at the end of any later round, when its rays show less of the base's candidates
            occluded than ``candidate_cost`` (``sum (1 - v) / a < candidate_cost sum 1 / a``, v the
            visibility of a traced ray: roulette could not save enough rays to pay for the map),
            or, from :data:`SAVINGS_CANDIDATES` candidates (and two rounds) on, when its roulette
            has rejected fewer than :data:`MIN_SAVINGS` of its candidates in expectation (``sum (1 - a) / n``):
            it keeps a = 1 for the rest of its candidates and pays no map cost, and a group of
            points that have all settled runs in the base sampler's rounds. Without sharing, a
            point whose rays nothing can occlude (the whole scene behind the plane of its ray
            origin: :func:`~torch_affinity.scene.unoccludable`) settles before its first round:
            the same estimates, without the first round's map work. The decision depends
            on earlier rounds only, so the estimate stays unbiased. ``"always"``: every point
            adapts to the end (the ``"paper"`` rule always does).
        share: ``"none"`` (default): every point learns from its own rays; ``"group"``: points are
            ordered spatially (:func:`~torch_affinity.spatial.spatial_order`) and cut into groups of
            ``share_size``; the acceptance of a point in a round also uses its group's rays of the
            earlier rounds (their visibility per map cell), weighted by the point's similarity to
            the group (:func:`~torch_affinity.spatial.share_weights`) and handed over to the point's
            own rays as they accumulate; a cell where the point's own ray came back black, with no
            ray of the group that returned light within :data:`LIT_REACH` cells, is accepted at
            most at :data:`DARK_ACCEPTANCE` (at most :data:`GROUP_DARK_ACCEPTANCE` where only
            another point's ray did). Still unbiased (earlier rounds only). ``"pilot"``: the
            same, with the group maps first filled by a pilot: ``pilot_candidates`` candidates a
            point from an independent stream, traced before the rounds and not counted in the
            estimate (so unbiased too), whose time counts in the gather's. ``"efficient"`` only.
        share_size: points per share group.
        cells: the efficient rule's cells: ``"latlong"`` (default) or ``"equal-area"`` (rows of
            nearly equal solid angle made of whole pixel rows, none crowded at the poles; see
            :func:`~torch_affinity.affinity_map.cell_tables`; the map's width must be a multiple of
            ``2 * resolution``).
        pilot_candidates: candidates a point of the pilot (``share="pilot"``); its rays count in
            the result's ``traced``, not in ``candidates``.

    Raises:
        ValueError: unknown rule or out-of-range parameters.
    """

    def __init__(
        self,
        base,
        rule: str = "efficient",
        resolution: int | None = None,
        levels: int | None = None,
        tol: float | None = None,
        prior: float | None = None,
        round_size: int = 16,
        rating: Rating | None = None,
        floor: float | None = None,
        candidate_cost: float | None = None,
        adapt: str = "auto",
        share: str = "none",
        share_size: int = 16,
        cells: str = "latlong",
        pilot_candidates: int = 16,
    ) -> None:
        from ..validation import MAX_MAP_LEVELS, MAX_MAP_RESOLUTION, MAX_ROUND, check_choice, check_float, check_int

        if not hasattr(base, "sample") or not hasattr(base, "dims"):
            raise ValueError(f"the affinity sampler's base must be a direction sampler, got {type(base).__name__}")
        if getattr(base, "rays_per_candidate", 1) != 1:
            raise ValueError("the affinity sampler needs a base sampler with one ray per candidate (not mis-power)")
        rule = check_choice("rule", rule, ("efficient", "paper"))
        adapt = check_choice("adapt", adapt, ("auto", "always"))
        share = check_choice("share", share, ("none", "group", "pilot"))
        pilot_candidates = check_int("pilot_candidates", pilot_candidates, 1, MAX_ROUND)
        share_size = check_int("share_size", share_size, 1, 1024)
        cells = check_choice("cells", cells, ("latlong", "equal-area"))
        round_size = check_int("round_size", round_size, 1, MAX_ROUND)
        if resolution is not None:
            resolution = check_int("resolution", resolution, 1, MAX_MAP_RESOLUTION)
        if levels is not None:
            levels = check_int("levels", levels, 1, MAX_MAP_LEVELS)
        # Each rule's own options are refused with the other (they would be ignored).
        given = {"tol": tol, "rating": rating} if rule == "efficient" else {"floor": floor, "candidate_cost": candidate_cost}
        for name, value in given.items():
            if value is not None:
                raise ValueError(f"{name} applies to the {'paper' if rule == 'efficient' else 'efficient'} rule only, not to rule={rule!r}")
        if rating is not None and not callable(rating):
            raise ValueError(f"rating must be a function (L, Le) -> (N,) ratings, got {type(rating).__name__}")
        tol = check_float("tol", 1.0 if tol is None else tol, 0.0, 1e12)
        floor = check_float("floor", 0.1 if floor is None else floor, 0.0, 1.0, low_open=True)
        candidate_cost = check_float("candidate_cost", 0.25 if candidate_cost is None else candidate_cost, 0.0, 1e6)
        if prior is not None:
            prior = check_float("prior", prior, 0.0, 1e9, low_open=rule == "efficient")
        self.base, self.rule_name, self.round_size, self.adapt, self.share = base, rule, int(round_size), adapt, share
        self.dims, self.rays_per_candidate = base.dims, 1
        env = environment_of(base)
        if rule == "paper" and (share != "none" or cells != "latlong"):
            raise ValueError("share and cells apply to the efficient rule only (the paper's map is a lat-long pyramid)")
        if rule == "paper":
            self.rule: AcceptanceRule = PaperRule(resolution or 16, levels or 5, tol, 1.0 if prior is None else prior, rating or luminance_ratio, env)
        else:
            if levels not in (None, 1):
                raise ValueError(f"levels applies to the paper rule only: the efficient rule uses one map level, got levels={levels}")
            settle_after = max(self.round_size, SETTLE_CANDIDATES) if adapt == "auto" else None
            # The savings check waits for a round drawn with a map: a point's first round is all
            # a = 1 (nothing learnt yet), so with rounds of SAVINGS_CANDIDATES or more it would
            # find no savings and settle every point before any could reject.
            savings_after = max(SAVINGS_CANDIDATES, 2 * self.round_size) if adapt == "auto" else None
            if cells == "equal-area" and (env is None or env.width % (2 * (resolution or 32))):
                raise ValueError(
                    "cells='equal-area' needs a base that reports environment pixels and a map whose width is a multiple of "
                    f"2 x resolution ({2 * (resolution or 32)}), got {'none' if env is None else env.width}"
                )
            self.rule = EfficiencyRule(
                resolution or 32, floor, candidate_cost, EFFICIENT_PRIOR if prior is None else prior, env, settle_after, share_size if share != "none" else 0,
                cells == "equal-area", pilot_candidates if share == "pilot" else 0, savings_after,
            )
        self.resolution = self.rule.height

    def map_bytes_per_point(self) -> int:
        """Bytes of one point's affinity map (every level, every channel)."""
        levels = getattr(self.rule, "levels", 1)
        channels = 2 * 8 + 4 + (8 if isinstance(self.rule, EfficiencyRule) else 0)  # sums, epoch, extra
        return sum(2 * max(1, self.rule.height >> k) ** 2 for k in range(levels)) * channels + 64

    def sample(self, u: torch.Tensor, n: torch.Tensor) -> DirectionSample:
        """The base sampler's candidates (:meth:`acceptance` and :meth:`roulette` then decide)."""
        return self.base.sample(u, n)

    def acceptance(self, slots: torch.Tensor, rec: DirectionSample) -> tuple[torch.Tensor, torch.Tensor]:
        """The rule's map pixels (levels, N) int64 and acceptance (N,) float64 in (0, 1] of
        candidates ``rec`` of the points in ``slots`` (N,), from the rays of earlier rounds."""
        pixels = self.rule.pixels(slots, rec)
        a = self.rule.accept(slots, pixels)
        if not bool(((a > 0) & (a <= 1)).all()):  # also catches NaN
            raise RuntimeError("internal error: an acceptance probability is not in (0, 1]; please report it")
        return pixels, a

    def roulette(self, points: torch.Tensor, start: torch.Tensor, count: int, a: torch.Tensor, seed: int) -> torch.Tensor:
        """Which candidates survive the roulette: ``xi < a`` with ``xi`` from the sampler's own
        hashed stream (:data:`~torch_affinity.sequences.ROULETTE_STREAM`), indexed like the
        directions by (seed, point, counter) and independent of them.

        Args:
            points: (A,) int64 point ids; start: (A,) int64 first candidate counter of each;
            count: candidates per point; a: (A * count,) float64 acceptances; seed: the gather's seed.

        Returns:
            (A * count,) bool.
        """
        return RandomSequence(1, seed, ROULETTE_STREAM).sample(points, start, count).reshape(-1) < a

    def pdf(self, wi: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        """The base sampler's candidate pdf (N,) float64."""
        return self.base.pdf(wi, n)


__all__ = ["MIN_SAVINGS", "SAVINGS_CANDIDATES", "SETTLE_CANDIDATES", "AffinitySampler", "EfficiencyRule", "MIN_AFFINITY", "PaperRule", "luminance_ratio"]
