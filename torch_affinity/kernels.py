"""Fused per-candidate kernels: plain torch functions, compiled with ``torch.compile`` on big batches.

Each kernel is written once, in eager torch, and :class:`Kernel` runs it either as it is or
through the inductor CPU backend (one C++ loop per kernel instead of one pass over memory per
operation). Compilation uses dynamic shapes, so it happens once per kernel and process (plus a
guard per distinct Python ``int`` argument, e.g. a number of search steps), never per tile size.
Small batches (below :data:`MIN_COMPILED_SIZE` rows) always run eagerly: compiling costs
seconds, which a test or a small gather would never win back.

Set ``TORCH_AFFINITY_COMPILE=0`` to run every kernel eagerly. When compilation fails (no C++
compiler, unsupported platform) the kernel warns once and stays eager. Both paths compute the same
numbers up to floating-point rounding (``tests/test_kernels.py``).
"""

from __future__ import annotations

import os
import warnings
from typing import Callable

import torch
import torch._dynamo
import torch.fx.experimental._config

COMPILE_VARIABLE = "TORCH_AFFINITY_COMPILE"
MIN_COMPILED_SIZE = 1 << 12
"""Rows below which a kernel runs eagerly."""
RECOMPILE_LIMIT = 256
"""Compiled specialisations allowed per kernel."""


_INDUCTOR_OPTIONS = {
    # Indirect indices of these kernels are in range by construction (clamped): no bounds checks.
    "assert_indirect_indexing": False,
    # Compile in this process: a pool of compile workers would keep both cores busy for seconds
    # after the first compilation, slowing everything that runs meanwhile.
    "compile_threads": 1,
}


def compile_enabled() -> bool:
    """False when the environment variable ``TORCH_AFFINITY_COMPILE`` is ``0``."""
    return os.environ.get(COMPILE_VARIABLE, "1").strip() != "0"


class Kernel:
    """A pure tensor function, run compiled for batches of at least ``min_size`` rows.

    Call it as ``kernel(rows, *args)``: ``rows`` (the batch size) only chooses the path.

    Args:
        fn: the eager function (tensors and Python scalars in, tensors out).
        min_size: smallest batch run compiled.
    """

    def __init__(self, fn: Callable, min_size: int = MIN_COMPILED_SIZE) -> None:
        self.fn, self.min_size = fn, min_size
        self._compiled: Callable | None = None
        self.failed = False
        self.__doc__, self.__name__ = fn.__doc__, fn.__name__

    def compiled(self) -> Callable:
        """The compiled function (created lazily; compilation itself happens on its first call)."""
        if self._compiled is None:
            self._compiled = torch.compile(self.fn, dynamic=True, fullgraph=True, options=_INDUCTOR_OPTIONS)
        return self._compiled

    def __call__(self, rows: int, *args):
        if rows >= self.min_size and not self.failed and compile_enabled():
            try:
                # No "duck" sizing: equal sizes at the first call (e.g. 1024 points x 1024
                # candidates) would otherwise be assumed equal forever and force a recompile.
                # A specialisation per distinct int argument (search steps, map sizes): many maps in
                # one process must not exhaust dynamo's default limit of 8 and fall back to eager.
                with torch.fx.experimental._config.patch(use_duck_shape=False), torch._dynamo.config.patch(recompile_limit=RECOMPILE_LIMIT):
                    return self.compiled()(*args)
            except Exception as err:  # no compiler, unsupported backend, ...: stay eager
                self.failed = True
                warnings.warn(f"torch.compile failed for {self.__name__}, running it eagerly: {err}", RuntimeWarning, stacklevel=2)
        return self.fn(*args)


def kernel(fn: Callable) -> Kernel:
    """Decorator: ``@kernel def f(...)`` makes ``f(rows, ...)`` a :class:`Kernel`."""
    return Kernel(fn)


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
