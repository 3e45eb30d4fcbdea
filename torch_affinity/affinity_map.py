"""The affinity map: per shading point, a pyramid of lat-long textures of weighted ratings.

Storage is batched over ``slots`` (the shading points of a tile) in flat tensors indexed by
``slot * pixels_per_slot + level_offset + row * width + col``, with two float64 channels
``sum(r w)`` and ``sum(w)`` and an int32 epoch per pixel. A pixel whose epoch differs from its
slot's current epoch is *empty*; :meth:`AffinityMap.clear` starts a new batch for some slots with
one increment each, no memset. Levels are finest first, heights ``height, height/2, ...``
(at least 1), widths twice the heights.

Cells. A map built for an environment map (``env``) is laid over that map's own frame: the
cell of a direction at a level of height h is its lat-long cell there. Where the level's cells
are unions of whole pixels (h divides H and 2h divides W) the cell comes from the environment
pixel (i, j) the direction falls in, ``(i h // H, j 2h // W)``: integer arithmetic, no
trigonometry, for candidates whose pixel the sampler already knows; finer levels use the
direction's angles. Without ``env`` the cells are the world-frame lat-long cells of the
direction (``docs/design.md``, "The affinity map").
"""

from __future__ import annotations

import math

import torch

from .envmap import EnvironmentMap
from .warp import TWO_PI, direction_to_spherical

MIN_AFFINITY = 1e-6
"""Hard floor on every acceptance probability: Russian roulette with probability 0 would drop
directions that may carry light (bias); weights ``1/a`` therefore stay at most 1e6."""


def level_heights(height: int, levels: int) -> list[int]:
    """Heights of a pyramid, finest first: ``height, height // 2, ...`` (each at least 1)."""
    if height < 1 or levels < 1:
        raise ValueError(f"affinity map needs height >= 1 and levels >= 1, got {height} and {levels}")
    return [max(1, height >> k) for k in range(levels)]


def level_offsets(heights: list[int]) -> list[int]:
    """First pixel of every level in a point's map (levels of ``2 h^2`` pixels, finest first)."""
    return [sum(2 * h * h for h in heights[:k]) for k in range(len(heights))]


def level_a_min(heights: list[int], tol: float) -> list[float]:
    """The paper's lowest acceptance of every level, ``min(1, 1 / (tol h^2))``."""
    return [1.0 if tol * h * h <= 1.0 else 1.0 / (tol * h * h) for h in heights]


class AffinityMap:
    """Batched affinity pyramids for ``n_slots`` shading points.

    Args:
        n_slots: number of points held at once (a tile).
        height: rows of the finest level (its width is ``2 * height``).
        levels: number of levels.
        tol: the paper's tolerance; a pixel of a level of height h never rejects below
            ``a_min = min(1, 1 / (tol h^2))`` (tol 0: no rejection at all).
        prior: weight of the average of 1 that every cleared pixel starts with.
        extra_channels: further float64 sums per pixel (``extra``, (C, pixels)), cleared and
            updated with the two others (an acceptance rule's own statistics).
        env: the environment map whose frame (and pixels) the cells are laid over, or ``None``
            for world-frame lat-long cells.
        equal_area: rows of nearly equal solid angle made of whole pixel rows
            (:func:`cell_tables`) instead of lat-long rows; needs ``env``, with a width that is a
            multiple of twice every level's height.

    Raises:
        ValueError: negative or non-finite ``tol``/``prior``, or bad sizes.
    """

    def __init__(
        self, n_slots: int, height: int = 16, levels: int = 5, tol: float = 1.0, prior: float = 1.0, extra_channels: int = 0,
        env: EnvironmentMap | None = None, equal_area: bool = False,
    ) -> None:
        if not (math.isfinite(tol) and tol >= 0):
            raise ValueError(f"tol must be finite and >= 0, got {tol}")
        if not (math.isfinite(prior) and prior >= 0):
            raise ValueError(f"prior must be finite and >= 0, got {prior}")
        self.heights = level_heights(height, levels)
        self.offsets = level_offsets(self.heights)
        self.pixels_per_slot = sum(2 * h * h for h in self.heights)
        self.a_min = level_a_min(self.heights, tol)
        self.tol, self.prior = float(tol), float(prior)
        self.n_slots = int(n_slots)
        size = self.n_slots * self.pixels_per_slot
        self.sum_rw = torch.zeros(size, dtype=torch.float64)
        self.sum_w = torch.zeros(size, dtype=torch.float64)
        self.extra = torch.zeros(extra_channels, size, dtype=torch.float64)
        self.epoch = torch.zeros(size, dtype=torch.int32)
        self.current = torch.ones(self.n_slots, dtype=torch.int32)  # every pixel starts empty
        self.env = env
        self.equal_area = bool(equal_area)
        if equal_area and (env is None or any(env.width % (2 * h) for h in self.heights)):
            raise ValueError("equal-area cells need an environment map whose width is a multiple of twice the map resolution")
        if env is not None:
            self.row_cells, self.col_cells, self.nested = cell_tables(self.heights, (env.height, env.width), equal_area)

    def clear(self, slots: torch.Tensor | None = None) -> None:
        """Empty the maps of ``slots`` (default all) for a new batch: one epoch increment each."""
        if slots is None:
            self.current += 1
        else:
            self.current[slots] += 1

    def pixels(self, slots: torch.Tensor, wi: torch.Tensor, env_pixel: torch.Tensor | None = None) -> torch.Tensor:
        """Flat pixel indices (levels, N) int64 in maps ``slots`` (N,) of directions ``wi`` (N, 3),
        which fall in environment pixels ``env_pixel`` (N,) int64 (if known; see the module
        docstring)."""
        base = slots.to(torch.int64) * self.pixels_per_slot
        out = []
        angles = None
        for k, (h, off) in enumerate(zip(self.heights, self.offsets)):
            if self.env is not None and (env_pixel is not None or self.equal_area) and self.nested[k]:
                W = self.env.width
                if env_pixel is None:  # equal-area rows exist as unions of pixel rows only
                    env_pixel = self.env.pixel_index(wi)
                cell = self.row_cells[k][env_pixel // W] * (2 * h) + self.col_cells[k][env_pixel % W]
            else:
                if angles is None:
                    angles = direction_to_spherical(wi if self.env is None else self.env.to_map(wi))
                theta, phi = angles
                row = (theta * (h / math.pi)).long().clamp_(0, h - 1)
                col = (phi * (2 * h / TWO_PI)).long().clamp_(0, 2 * h - 1)
                cell = row * (2 * h) + col
            out.append(base + off + cell)
        return torch.stack(out)

    def affinity(self, slots: torch.Tensor, wi: torch.Tensor, pixels: torch.Tensor | None = None) -> torch.Tensor:
        """The paper's acceptance probability (N,) float64 at ``wi`` (N, 3) (or at ``pixels``
        (levels, N) from :meth:`pixels`) for maps ``slots`` (N,).

        Finest level first, the first non-empty pixel gives ``a_t = (sum(r w) + prior) /
        (sum(w) + prior)`` clamped to 1, rescaled to ``a_min + a_t (1 - a_min)``; 1 where every
        level is empty. Never below :data:`MIN_AFFINITY`.
        """
        pix = self.pixels(slots, wi) if pixels is None else pixels
        current = self.current[slots]
        a = torch.ones(slots.shape[0], dtype=torch.float64)
        found = torch.zeros(slots.shape[0], dtype=torch.bool)
        for level in range(len(self.heights)):
            p = pix[level]
            here = (self.epoch[p] == current) & ~found
            a_t = ((self.sum_rw[p] + self.prior) / (self.sum_w[p] + self.prior).clamp_min(1e-300)).clamp_(max=1.0)
            a_min = self.a_min[level]
            a = torch.where(here, a_min + a_t * (1.0 - a_min), a)
            found |= here
        return a.clamp_(min=MIN_AFFINITY)

    def update(
        self, slots: torch.Tensor, wi: torch.Tensor, r: torch.Tensor, w: torch.Tensor,
        pixels: torch.Tensor | None = None, extra: torch.Tensor | None = None,
    ) -> None:
        """Add ``r w`` and ``w`` to the pixel of ``wi`` at every level (one ``index_add_`` each channel).

        Args:
            slots: (N,) maps; wi: (N, 3) directions of traced rays (unused with ``pixels``); r: (N,) non-negative
                ratings (may exceed 1); w: (N,) weights, ``1 / a`` of each ray's acceptance.
            pixels: (levels, N) indices from :meth:`pixels`, if already known.
            extra: (extra_channels, N) float64 values added to the extra channels.
        """
        if r.shape[0] == 0:
            return
        pix = (self.pixels(slots, wi) if pixels is None else pixels).reshape(-1)  # (levels*N,)
        current = self.current[slots].repeat(len(self.heights))
        stale = self.epoch[pix] != current
        if bool(stale.any()):
            p = pix[stale]
            self.sum_rw[p] = 0.0
            self.sum_w[p] = 0.0
            self.extra[:, p] = 0.0
            self.epoch[p] = current[stale]
        w = w.to(torch.float64).repeat(len(self.heights))
        self.sum_rw.index_add_(0, pix, r.to(torch.float64).repeat(len(self.heights)) * w)
        self.sum_w.index_add_(0, pix, w)
        if extra is not None:
            for channel, values in zip(self.extra, extra.to(torch.float64)):
                channel.index_add_(0, pix, values.repeat(len(self.heights)))


def cell_tables(
    heights: list[int], env_shape: tuple[int, int], equal_area: bool = False
) -> tuple[list[torch.Tensor], list[torch.Tensor], list[bool]]:
    """Per level, the cell row of every environment row, the cell column of every column, and
    whether the level's cells are unions of whole pixels (h divides H and 2h divides W).

    With ``equal_area`` a pixel row goes to the row of an h-row cylindrical equal-area grid (rows
    uniform in cos(theta)) that holds its centre, ``floor((1 - cos theta_i) h / 2)``: cells of
    nearly equal solid angle that are still unions of whole pixel rows (so a one-pixel sun never
    straddles two cells); such rows are always nested.

    Returns:
        ``(rows, cols, nested)``: lists of (H,) and (W,) int64 tensors ``i h // H`` (or the
        equal-area rows) and ``j 2h // W``, and of bools.
    """
    H, W = env_shape
    i, j = torch.arange(H, dtype=torch.int64), torch.arange(W, dtype=torch.int64)
    cols = [j * (2 * h) // W for h in heights]
    if equal_area:
        centre = torch.cos((i.to(torch.float64) + 0.5) * (math.pi / H))
        rows = [((1.0 - centre) * (h / 2)).long().clamp_(0, h - 1) for h in heights]
        return rows, cols, [W % (2 * h) == 0 for h in heights]
    return [i * h // H for h in heights], cols, [H % h == 0 and W % (2 * h) == 0 for h in heights]


def cleared_map(
    previous: AffinityMap | None, n_slots: int, height: int, levels: int, tol: float, prior: float, extra_channels: int = 0,
    env: EnvironmentMap | None = None, equal_area: bool = False,
) -> AffinityMap:
    """An empty map for ``n_slots`` points: ``previous`` cleared by an epoch bump when it is big
    enough (no allocation, no memset), else a new one."""
    if previous is not None and previous.n_slots >= n_slots:
        previous.clear()
        return previous
    return AffinityMap(n_slots, height, levels, tol, prior, extra_channels, env, equal_area)
