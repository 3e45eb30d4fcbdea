"""Bias checks on independent replicate estimates: z-scores against a reference, and test power."""

from __future__ import annotations

import math

import torch

from ._common import f64

__all__ = ["assert_unbiased", "detectable_relative_bias", "z_score"]


def z_score(
    estimate: torch.Tensor, reference: float | torch.Tensor, std_error: torch.Tensor
) -> torch.Tensor:
    """Standard score ``(estimate - reference) / std_error`` in float64.

    Where ``std_error == 0`` the result is 0 if ``estimate == reference``
    and ``+-inf`` otherwise (never NaN unless an input is NaN).

    Args:
        estimate: Tensor of any shape.
        reference: Float or tensor broadcastable against ``estimate``.
        std_error: Non-negative tensor broadcastable against ``estimate``.

    Returns:
        float64 tensor of the broadcast shape.

    Raises:
        RuntimeError: If the shapes do not broadcast.

    Example:
        >>> z_score(torch.tensor([1.1]), 1.0, torch.tensor([0.05]))
        tensor([2.0000], dtype=torch.float64)
    """
    est, ref, se = f64(estimate), f64(reference), f64(std_error)
    diff = est - ref
    z = diff / se
    exact = se == 0
    z = torch.where(exact & (diff == 0), torch.zeros_like(z), z)
    return z


def _replicate_stats(
    estimates: torch.Tensor, reference: float | torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
    est = f64(estimates)
    if est.dim() not in (1, 2):
        raise ValueError(f"estimates must have shape (R,) or (R, C), got {tuple(est.shape)}")
    r = est.shape[0]
    if r < 2:
        raise ValueError(f"need at least 2 replicate estimates, got {r}")
    ref = f64(reference)
    mean = est.mean(dim=0)
    se = est.std(dim=0, correction=1) / math.sqrt(r)
    try:
        ref = torch.broadcast_to(ref, mean.shape)
    except RuntimeError:
        shapes = f"reference of shape {tuple(ref.shape)} does not fit estimates of shape {tuple(est.shape)}"
        raise ValueError(f"{shapes} (a scalar, or one value per column)") from None
    return mean, se, ref, r


def assert_unbiased(
    estimates: torch.Tensor,
    reference: float | torch.Tensor,
    z_max: float = 4.0,
    what: str = "",
    exact_rtol: float = 1e-12,
) -> torch.Tensor:
    """Assert that independent replicate estimates are consistent with a reference.

    Computes the mean of the ``R`` replicates, its standard error
    ``std(ddof=1) / sqrt(R)`` and the z-score per column, and fails if
    ``|z| >= z_max`` in any column.

    A column with (numerically) zero standard error, ``std_error <=
    exact_rtol * |mean|``, is an exact estimator (e.g. a zero-variance
    furnace case): it passes only if its mean equals the reference to within
    ``exact_rtol`` relative, and its returned z-score is 0. (Float64 rounding
    alone makes the standard error of identical replicates ~1e-16 relative
    rather than exactly 0, with a huge z-score.)

    Non-finite estimates always fail. Use :func:`detectable_relative_bias` to
    check that the test is powerful enough to see the bias you care about.

    The replicates must be independent (different seeds); the z-test relies
    on the mean of ``R`` replicates being approximately normal, so use
    ``R >= 20`` or so, more for heavy-tailed estimators.

    Args:
        estimates: ``(R,)`` or ``(R, C)`` tensor (any floating dtype; the
            statistics are float64), ``R >= 2``.
        reference: Float, or tensor broadcastable to ``(C,)``.
        z_max: Failure threshold on ``|z|``. The two-sided false-alarm
            probability per column is ``2 (1 - Phi(z_max))``: 6.3e-5 at 4,
            2.7e-3 at 3; for ``M`` columns/tests at overall level ``alpha``
            use ``Phi^-1(1 - alpha / (2 M))``.
        what: Label prefixed to the failure message.
        exact_rtol: Relative tolerance defining a zero standard error and
            the allowed relative error in that case (loosen it, e.g. to 1e-6,
            for float32 estimators).

    Returns:
        float64 z-scores: a 0-d tensor for ``(R,)`` input, ``(C,)`` otherwise.

    Raises:
        AssertionError: If some column is biased (message gives the mean,
            reference, standard error, z and the relative error), if a column
            has zero standard error but does not match the reference, or if
            any estimate is non-finite.
        ValueError: If ``estimates`` is not 1-D/2-D or has fewer than 2 rows.

    Example:
        >>> gen = torch.Generator().manual_seed(0)
        >>> reps = torch.rand(64, 1000, generator=gen, dtype=torch.float64).mean(1)
        >>> z = assert_unbiased(reps, 0.5, what="mean of U(0,1)")
    """
    mean, se, ref, r = _replicate_stats(estimates, reference)
    z = z_score(mean, ref, se)
    prefix = f"{what}: " if what else ""
    est = f64(estimates)
    if not torch.isfinite(est).all():
        n_bad = int((~torch.isfinite(est)).sum())
        raise AssertionError(f"{prefix}{n_bad} of {est.numel()} estimates are not finite")

    mean_f, se_f, ref_f, z_f = (t.reshape(-1) for t in (mean, se, ref, z))
    failures = []
    for c in range(mean_f.numel()):
        m, s, rf, zc = float(mean_f[c]), float(se_f[c]), float(ref_f[c]), float(z_f[c])
        if rf != 0:
            rel = (m - rf) / abs(rf)
        else:
            rel = 0.0 if m == rf else math.copysign(math.inf, m - rf)
        col = f"[column {c}] " if mean.dim() > 0 else ""
        if s <= exact_rtol * abs(m):
            # Numerically zero standard error: identical replicates up to rounding (summing
            # R equal float64 values already gives a standard error of ~1e-16 relative).
            if not abs(m - rf) <= exact_rtol * abs(rf):
                failures.append(
                    f"{col}zero standard error ({s:.3g}; all {r} replicates are ~{m:.17g}) "
                    f"but the mean differs from the reference {rf:.17g} "
                    f"(relative error {rel:.3g}, tolerance {exact_rtol:g})"
                )
        elif not abs(zc) < z_max:
            failures.append(
                f"{col}mean={m:.8g}, reference={rf:.8g}, std_error={s:.3g}, z={zc:+.2f}, "
                f"relative error={rel:+.3g} (|z| >= {z_max:g}, R={r})"
            )
    if failures:
        shown = failures[:10]
        more = f"\n... and {len(failures) - 10} more columns" if len(failures) > 10 else ""
        raise AssertionError(f"{prefix}estimate is biased:\n" + "\n".join(shown) + more)
    # Exact columns passed; their rounding-level z-scores are meaningless.
    return torch.where(se <= exact_rtol * mean.abs(), torch.zeros_like(z), z)


def detectable_relative_bias(
    estimates: torch.Tensor, reference: float | torch.Tensor, z_max: float = 4.0
) -> float:
    """Smallest relative bias the replicates can detect at ``|z| = z_max``.

    That is ``z_max * std_error / |reference|`` (the worst column for 2-D
    input). Assert e.g. ``detectable_relative_bias(reps, ref) < 0.01`` to
    make sure a passing :func:`assert_unbiased` rules out a 1% bias.

    Args:
        estimates: ``(R,)`` or ``(R, C)`` tensor of replicate estimates,
            ``R >= 2``.
        reference: Float, or tensor broadcastable to ``(C,)``.
        z_max: The z threshold used by :func:`assert_unbiased`.

    Returns:
        A float; ``inf`` if a reference is 0 (with non-zero standard error)
        or the estimates are non-finite, 0 for exact estimators.

    Raises:
        ValueError: If ``estimates`` is not 1-D/2-D or has fewer than 2 rows.

    Example:
        >>> gen = torch.Generator().manual_seed(0)
        >>> reps = torch.rand(64, 1000, generator=gen, dtype=torch.float64).mean(1)
        >>> detectable_relative_bias(reps, 0.5) < 0.01
        True
    """
    _, se, ref, _ = _replicate_stats(estimates, reference)
    rel = z_max * se / ref.abs()
    rel = torch.where(se == 0, torch.zeros_like(rel), rel)
    rel = torch.where(torch.isnan(rel), torch.full_like(rel, math.inf), rel)
    return float(rel.max())
