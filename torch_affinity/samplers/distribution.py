"""Piecewise-constant 2D distributions over a grid of bins: a marginal CDF over rows and one
conditional CDF per row, inverted in O(1) expected time with cutpoint guide tables (in the
spirit of pbrt-v4's ``PiecewiseConstant2D``)."""

from __future__ import annotations

from dataclasses import dataclass

import torch


def cdf_rows(mass: torch.Tensor) -> torch.Tensor:
    """CDFs (C, B + 1) float64 of non-negative masses (C, B), one per row (rows of zero mass uniform).

    Every entry after a row's last positive bin is exactly 1, so rounding in the cumulative sum
    can never leave a trailing bin of zero mass with a positive width.

    >>> cdf_rows(torch.tensor([[1.0, 0.0, 3.0], [0.0, 0.0, 0.0]], dtype=torch.float64)).tolist()
    [[0.0, 0.25, 0.25, 1.0], [0.0, 0.3333333333333333, 0.6666666666666666, 1.0]]
    """
    B = mass.shape[1]
    filled = torch.where(mass.sum(1, keepdim=True) > 0, mass, torch.ones_like(mass))
    cdf = torch.cat((torch.zeros(mass.shape[0], 1, dtype=torch.float64), torch.cumsum(filled, 1) / filled.sum(1, keepdim=True)), 1)
    last = torch.where(filled > 0, torch.arange(1, B + 1), torch.zeros(B, dtype=torch.int64)).amax(1, keepdim=True)
    return torch.where(torch.arange(B + 1) >= last, torch.ones_like(cdf), cdf)


def guide_table(cdf: torch.Tensor, buckets: int) -> torch.Tensor:
    """Cutpoint guide tables of CDFs, for :func:`invert_cdf`.

    Args:
        cdf: (C, B + 1) float64 rows of non-decreasing CDFs from 0 to 1 (B bins each).
        buckets: guide cells G per CDF.

    Returns:
        (C, G + 1) int32: entry g is the bin ``cdf`` (bins of zero width never) assigns to
        ``g / G``, so the bin of any ``u`` in [g / G, (g + 1) / G) lies in entries g .. g + 1.
    """
    g = torch.arange(buckets + 1, dtype=torch.float64) / buckets
    idx = torch.searchsorted(cdf.contiguous(), g.expand(cdf.shape[0], -1).contiguous(), right=True) - 1
    return idx.clamp_(0, cdf.shape[1] - 2).to(torch.int32)


def guide_steps(guide: torch.Tensor) -> int:
    """Binary-search steps :func:`invert_cdf` needs: ``ceil(log2(widest guide cell range + 1))``."""
    widest = int((guide[:, 1:] - guide[:, :-1]).max()) if guide.shape[1] > 1 else 0
    return widest.bit_length()


def invert_cdf(cdf: torch.Tensor, guide: torch.Tensor, u: torch.Tensor, row: torch.Tensor | int, bins: int, buckets: int, steps: int) -> torch.Tensor:
    """Bin i with ``cdf[i] <= u < cdf[i + 1]`` of one of C CDFs (bins of zero width never).

    The same bin as ``searchsorted(cdf_row, u, right=True) - 1``, in O(1) expected time: the
    guide cell of ``u`` brackets the bin, then a binary search of ``steps`` steps (enough for the
    widest cell, :func:`guide_steps`) finds it. Monotone in ``u``, so low-discrepancy points keep
    their structure.

    Args:
        cdf: (C * (bins + 1),) float64, C CDFs of ``bins`` bins stored end to end.
        guide: (C * (buckets + 1),) int32 guide tables (:func:`guide_table`) end to end;
            ``buckets`` must be a power of two (so ``u * buckets`` is exact).
        u: (N,) float64 in [0, 1).
        row: (N,) int32 CDF of each ``u``, or the int 0 when C = 1.
        bins, buckets, steps: as above.

    Returns:
        (N,) int32 bins in 0 .. bins - 1.
    """
    cell = (u * buckets).to(torch.int32).clamp_(0, buckets - 1) + row * (buckets + 1)
    lo, hi = guide[cell], guide[cell + 1]
    base = row * (bins + 1)
    for _ in range(steps):
        mid = (lo + hi + 1) >> 1
        up = cdf[base + mid] <= u
        lo = torch.where(up, mid, lo)
        hi = torch.where(up, hi, mid - 1)
    return lo


def fit_guide(cdf: torch.Tensor, target_steps: int = 2, max_buckets: int = 1 << 12) -> tuple[torch.Tensor, int, int]:
    """The smallest power-of-two guide (at least one cell per bin, at most ``max_buckets``) whose
    search needs at most ``target_steps`` steps (or the largest tried).

    Args:
        cdf: (C, B + 1) float64 CDFs.

    Returns:
        ``(guide, buckets, steps)``: (C, buckets + 1) int32 table, G, binary-search steps.
    """
    buckets = 1 << max(0, cdf.shape[1] - 2).bit_length()
    while True:
        guide = guide_table(cdf, buckets)
        steps = guide_steps(guide)
        if steps <= target_steps or buckets >= max_buckets:
            return guide, buckets, steps
        buckets *= 2


@dataclass(frozen=True)
class Distribution2D:
    """A distribution over the bins (row, col) of a rows x cols grid, proportional to ``mass``.

    Attributes:
        rows, cols: grid size H, W.
        marginal: (H + 1,) float64 CDF over rows; conditional: (H * (W + 1),) float64, one CDF
            per row end to end (rows of zero mass uniform).
        marginal_guide: (G_m + 1,) int32; conditional_guide: (H * (G_c + 1),) int32 guide
            tables; marginal_buckets, conditional_buckets: G_m, G_c (powers of two);
            marginal_steps, conditional_steps: binary-search steps after the guide.
        total: the sum of ``mass``.
    """

    rows: int
    cols: int
    marginal: torch.Tensor
    conditional: torch.Tensor
    marginal_guide: torch.Tensor
    conditional_guide: torch.Tensor
    marginal_buckets: int
    conditional_buckets: int
    marginal_steps: int
    conditional_steps: int
    total: float

    @classmethod
    def from_mass(cls, mass: torch.Tensor) -> Distribution2D:
        """Tables of the non-negative (H, W) float64 ``mass`` (uniform when it is all zero)."""
        mass = mass.to(torch.float64)
        H, W = mass.shape
        row_mass = mass.sum(1)
        marginal = cdf_rows(row_mass[None])[0]
        conditional = cdf_rows(mass)
        m_guide, Gm, steps_m = fit_guide(marginal[None])
        c_guide, Gc, steps_c = fit_guide(conditional)
        return cls(
            H, W, marginal, conditional.reshape(-1).contiguous(), m_guide.reshape(-1).contiguous(), c_guide.reshape(-1).contiguous(),
            Gm, Gc, steps_m, steps_c, float(row_mass.sum()),
        )

    def row(self, u: torch.Tensor) -> torch.Tensor:
        """Row (N,) int32 of ``u`` (N,) float64 in [0, 1) under the marginal."""
        return invert_cdf(self.marginal, self.marginal_guide, u, 0, self.rows, self.marginal_buckets, self.marginal_steps)

    def col(self, u: torch.Tensor, row: torch.Tensor) -> torch.Tensor:
        """Column (N,) int32 of ``u`` (N,) float64 under the conditional of ``row`` (N,) int32."""
        return invert_cdf(self.conditional, self.conditional_guide, u, row, self.cols, self.conditional_buckets, self.conditional_steps)

    def shape(self) -> tuple[int, int, int, int, int, int]:
        """``(H, W, G_m, G_c, marginal steps, conditional steps)``."""
        return (self.rows, self.cols, self.marginal_buckets, self.conditional_buckets, self.marginal_steps, self.conditional_steps)
