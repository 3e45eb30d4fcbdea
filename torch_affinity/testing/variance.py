"""Variance comparison: an approximate one-sided F-test that one estimator has the lower variance."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from ._common import f64

__all__ = ["VarianceRatio", "assert_variance_less", "variance_ratio"]


class VarianceRatio(NamedTuple):
    """Result of :func:`variance_ratio` (float64 tensors, broadcast shape).

    Attributes:
        ratio: ``var_a / var_b``.
        z: ``(log var_a - log var_b) / sqrt(2 / (n_a - 1) + 2 / (n_b - 1))``.
        p_value: One-sided p-value ``Phi(z)`` for H0 ``Var(a) >= Var(b)``
            against H1 ``Var(a) < Var(b)``; small values support H1.
    """

    ratio: torch.Tensor
    z: torch.Tensor
    p_value: torch.Tensor


def variance_ratio(
    var_a: torch.Tensor, var_b: torch.Tensor, n_a: int, n_b: int
) -> VarianceRatio:
    """Approximate one-sided F-test on two sample variances.

    The exact test compares ``F = s_a^2 / s_b^2`` with an F distribution,
    whose cdf (a regularized incomplete beta function) is not in torch.
    Instead this uses the large-sample normal approximation of the log
    variance ratio: for normal data ``log s^2`` has variance about
    ``2 / (n - 1)``, so ``z = (log s_a^2 - log s_b^2) /
    sqrt(2 / (n_a - 1) + 2 / (n_b - 1))`` and ``p = Phi(z)``. It is accurate
    for roughly normal samples and ``n`` of a few hundred or more. For
    heavy-tailed samples (typical of Monte Carlo integrands) the variance of
    ``log s^2`` is larger (about ``(kurtosis - 1) / n``) and the test becomes
    anti-conservative: batch the samples into means of many samples first
    (the batch means are close to normal) and compare the variances of the
    batch means.

    Zero variances are handled exactly: ``var_a == 0 < var_b`` gives
    ``z = -inf, p = 0``; ``var_b == 0`` gives ``p = 1``.

    Args:
        var_a: Sample variance(s) (ddof=1) of ``a``, any shape.
        var_b: Sample variance(s) of ``b``, broadcastable against ``var_a``.
        n_a: Number of samples behind ``var_a`` (>= 2).
        n_b: Number of samples behind ``var_b`` (>= 2).

    Returns:
        A :class:`VarianceRatio` of float64 tensors.

    Raises:
        ValueError: If ``n_a`` or ``n_b`` is < 2.

    Example:
        >>> res = variance_ratio(torch.tensor(1.0), torch.tensor(1.5), 1000, 1000)
        >>> bool(res.p_value < 1e-3)
        True
    """
    if n_a < 2 or n_b < 2:
        raise ValueError(f"need n_a, n_b >= 2, got {n_a}, {n_b}")
    va, vb = f64(var_a), f64(var_b)
    va, vb = torch.broadcast_tensors(va, vb)
    ratio = va / vb
    scale = math.sqrt(2.0 / (n_a - 1) + 2.0 / (n_b - 1))
    z = (torch.log(va) - torch.log(vb)) / scale
    # var_b == 0: a cannot have a smaller variance (also covers 0 / 0).
    z = torch.where(vb == 0, torch.full_like(z, math.inf), z)
    p = torch.special.ndtr(z)
    return VarianceRatio(ratio=ratio, z=z, p_value=p)


def assert_variance_less(
    samples_a: torch.Tensor,
    samples_b: torch.Tensor,
    significance: float = 1e-3,
    what: str = "",
) -> VarianceRatio:
    """Assert that ``Var(a) < Var(b)`` with a one-sided approximate F-test.

    Uses :func:`variance_ratio` (normal approximation on the log variance
    ratio) on the ddof=1 sample variances along dim 0, and fails unless
    ``p < significance``. Valid for roughly normal samples; for
    heavy-tailed samples pass batch means (e.g. ``x.reshape(-1, 100).mean(1)``)
    instead of raw samples.

    Args:
        samples_a: ``(n_a,)`` or ``(n_a, C)`` tensor of independent samples.
        samples_b: ``(n_b,)`` or ``(n_b, C)`` tensor of independent samples.
        significance: One-sided significance level, in ``(0, 1)``.
        what: Label prefixed to the failure message.

    Returns:
        The :class:`VarianceRatio` (per column for 2-D input).

    Raises:
        AssertionError: If the variance of ``a`` is not significantly smaller
            than that of ``b`` in every column (message gives both
            variances, the ratio, z and p), or if a sample is non-finite.
        ValueError: If a tensor has fewer than 2 samples, is not 1-D/2-D, or
            ``significance`` is not in ``(0, 1)``.

    Example:
        >>> gen = torch.Generator().manual_seed(0)
        >>> a = torch.randn(10_000, generator=gen, dtype=torch.float64)
        >>> b = 1.2 * torch.randn(10_000, generator=gen, dtype=torch.float64)
        >>> _ = assert_variance_less(a, b)
    """
    if not 0.0 < significance < 1.0:
        raise ValueError(f"significance must be in (0, 1), got {significance}")
    a, b = f64(samples_a), f64(samples_b)
    for name, t in (("samples_a", a), ("samples_b", b)):
        if t.dim() not in (1, 2) or t.shape[0] < 2:
            raise ValueError(
                f"{name} must have shape (n,) or (n, C) with n >= 2, got {tuple(t.shape)}"
            )
    prefix = f"{what}: " if what else ""
    if not (torch.isfinite(a).all() and torch.isfinite(b).all()):
        raise AssertionError(f"{prefix}non-finite samples")
    va = a.var(dim=0, correction=1)
    vb = b.var(dim=0, correction=1)
    res = variance_ratio(va, vb, a.shape[0], b.shape[0])
    bad = ~(res.p_value < significance)
    if bool(bad.any()):
        lines = []
        flat = [t.reshape(-1) for t in (va, vb, res.ratio, res.z, res.p_value, bad)]
        multi = res.p_value.dim() > 0
        for c in range(flat[0].numel()):
            if bool(flat[5][c]):
                col = f"[column {c}] " if multi else ""
                lines.append(
                    f"{col}var_a={float(flat[0][c]):.6g} (n={a.shape[0]}), "
                    f"var_b={float(flat[1][c]):.6g} (n={b.shape[0]}), "
                    f"ratio={float(flat[2][c]):.4g}, z={float(flat[3][c]):+.2f}, "
                    f"p={float(flat[4][c]):.3g} >= {significance:g}"
                )
        more = f"\n... and {len(lines) - 10} more columns" if len(lines) > 10 else ""
        raise AssertionError(
            f"{prefix}variance of a is not significantly less than variance of b:\n"
            + "\n".join(lines[:10]) + more
        )
    return res
