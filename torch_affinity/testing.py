"""Statistical test helpers for sampling and Monte Carlo estimation code.

This module is public: use it to write your own pytest tests for samplers,
pdfs and estimators. It is pure torch (scipy is not needed), and every
statistic is computed in float64.

Conventions: directions are unit vectors in world space with +Z up,
``omega = (sin t cos p, sin t sin p, cos t)`` with theta ``t`` in ``[0, pi]``
measured from +Z and phi ``p`` in ``[0, 2 pi)`` measured from +X towards +Y.
Pdfs are densities with respect to solid angle.

Three families of helpers:

* :func:`chi2_sphere_test` / :func:`assert_chi2`: a chi-square
  goodness-of-fit test that a direction sampler draws from the distribution
  its pdf claims (in the manner of Mitsuba 3's ``ChiSquareTest``).
* :func:`z_score` / :func:`assert_unbiased` / :func:`detectable_relative_bias`:
  check that independent replicate estimates are consistent with a known
  reference value, and that the test has the power to see a given bias.
* :func:`variance_ratio` / :func:`assert_variance_less`: a one-sided
  (approximate) F-test that one estimator has a lower variance than another.

``docs/testing.md`` explains the statistics behind each helper, how to choose
sample counts for a given power, and the usual pitfalls (i.i.d. numbers for
chi-square, float64 references from the stored float32 data, heavy tails);
``examples/test_my_sampler.py`` is a complete pytest file to copy.

Example:
    >>> import math, torch
    >>> from torch_affinity.testing import chi2_sphere_test, assert_chi2
    >>> gen = torch.Generator().manual_seed(0)
    >>> def sample(n):
    ...     u = torch.rand(n, 2, generator=gen, dtype=torch.float64)
    ...     z = 1 - 2 * u[:, 0]
    ...     r = (1 - z * z).clamp_min(0).sqrt()
    ...     p = 2 * math.pi * u[:, 1]
    ...     return torch.stack([r * p.cos(), r * p.sin(), z], dim=-1)
    >>> def pdf(wi):
    ...     return torch.full(wi.shape[:1], 1 / (4 * math.pi), dtype=wi.dtype)
    >>> assert_chi2(chi2_sphere_test(sample, pdf, n_samples=100_000))
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, NamedTuple

import torch

__all__ = [
    "Chi2Result",
    "chi2_sphere_test",
    "assert_chi2",
    "z_score",
    "assert_unbiased",
    "detectable_relative_bias",
    "VarianceRatio",
    "variance_ratio",
    "assert_variance_less",
]

_F64 = torch.float64
# A cell whose probability mass (fraction of the sphere's total) is at or
# below this is treated as "numerically zero".
_ZERO_MASS = 1e-12
# Tolerance on |norm - 1| for sampled directions.
_UNIT_TOL = 1e-4
# Maximum number of directions passed to ``pdf`` in one call for quadrature.
_PDF_CHUNK = 1 << 20


def _f64(x: float | torch.Tensor) -> torch.Tensor:
    """Detached float64 CPU tensor (Python floats are not rounded to float32)."""
    if isinstance(x, torch.Tensor):
        return x.detach().to(device="cpu", dtype=_F64)
    return torch.as_tensor(x, dtype=_F64)


# ----------------------------------------------------------------------------
# Chi-square test on the sphere
# ----------------------------------------------------------------------------


@dataclass
class Chi2Result:
    """Outcome of :func:`chi2_sphere_test`.

    Cell layout of ``observed`` and ``expected``: row ``i`` covers
    ``cos(theta)`` in ``[1 - 2 (i + 1) / rows, 1 - 2 i / rows]`` (row 0 is at
    the +Z pole, the last row at -Z) and column ``j`` covers phi in
    ``[2 pi j / cols, 2 pi (j + 1) / cols]``. Every cell has solid angle
    ``4 pi / (rows * cols)``.

    Attributes:
        passed: Whether the test passed (no sanity problem and
            ``p_value >= threshold``).
        p_value: Probability of a chi-square statistic at least this large
            if the sampler matched the pdf (NaN if it could not be computed).
        statistic: The chi-square statistic over the pooled groups.
        dof: Degrees of freedom (number of pooled groups - 1).
        threshold: The Sidak-corrected significance level the p-value is
            compared against.
        pdf_integral: Integral of the pdf over the sphere (sum of the cell
            integrals); should be 1.
        message: Human-readable verdict; on failure it names every problem
            found.
        observed: ``(rows, cols)`` float64 tensor of sample counts per cell.
        expected: ``(rows, cols)`` float64 tensor of expected counts per cell
            (``n_samples * integral of pdf over the cell``).
    """

    passed: bool
    p_value: float
    statistic: float
    dof: int
    threshold: float
    pdf_integral: float
    message: str
    observed: torch.Tensor
    expected: torch.Tensor

    def __bool__(self) -> bool:
        """``bool(result)`` is ``result.passed``."""
        return self.passed

    def table(self, max_rows: int = 16, max_cols: int = 16) -> str:
        """Format the observed and expected tables (and residuals) compactly.

        Grids larger than ``max_rows x max_cols`` are shown aggregated into
        blocks of adjacent cells (counts are summed, so the aggregated tables
        are exact). A third table gives the standardized residual
        ``(observed - expected) / sqrt(expected)`` per block; ``.`` marks a
        block with nothing expected and nothing observed, ``!`` a block with
        samples but zero expected count.

        Args:
            max_rows: Maximum number of table rows to print (>= 1).
            max_cols: Maximum number of table columns to print (>= 1).

        Returns:
            A multi-line string.

        Raises:
            ValueError: If ``max_rows`` or ``max_cols`` is < 1.

        Example:
            >>> result = chi2_sphere_test(sample, pdf)  # doctest: +SKIP
            >>> print(result.table(8, 8))  # doctest: +SKIP
        """
        if max_rows < 1 or max_cols < 1:
            raise ValueError("max_rows and max_cols must be >= 1")
        obs = self.observed.to(_F64)
        exp = self.expected.to(_F64)
        rows, cols = obs.shape
        tr, tc = min(rows, max_rows), min(cols, max_cols)
        obs_b = _aggregate(obs, tr, tc)
        exp_b = _aggregate(exp, tr, tc)
        header = (
            f"chi2 tables: {rows}x{cols} cells"
            + (f", shown aggregated to {tr}x{tc} blocks" if (tr, tc) != (rows, cols) else "")
            + "; rows: cos(theta) from +1 (top, +Z) to -1; cols: phi from 0 to 2pi"
        )
        resid_cells = []
        for o, e in zip(obs_b.flatten().tolist(), exp_b.flatten().tolist()):
            if e > 0:
                resid_cells.append(f"{(o - e) / math.sqrt(e):+.1f}")
            elif o > 0:
                resid_cells.append("!")
            else:
                resid_cells.append(".")
        parts = [
            header,
            f"{self.message}",
            "observed:",
            _format_grid([_fmt(v) for v in obs_b.flatten().tolist()], tr, tc),
            "expected:",
            _format_grid([_fmt(v) for v in exp_b.flatten().tolist()], tr, tc),
            "(observed - expected) / sqrt(expected):",
            _format_grid(resid_cells, tr, tc),
        ]
        return "\n".join(parts)


def _aggregate(grid: torch.Tensor, tr: int, tc: int) -> torch.Tensor:
    """Sum a (rows, cols) grid into (tr, tc) blocks of adjacent cells."""
    rows, cols = grid.shape
    ri = torch.arange(rows) * tr // rows
    ci = torch.arange(cols) * tc // cols
    out = torch.zeros(tr, cols, dtype=grid.dtype).index_add_(0, ri, grid)
    return torch.zeros(tc, tr, dtype=grid.dtype).index_add_(0, ci, out.T).T


def _fmt(v: float) -> str:
    if v == 0:
        return "0"
    if not math.isfinite(v):
        return str(v)
    if abs(v) >= 1e5 or abs(v) < 1e-2:
        return f"{v:.2g}"
    if float(v).is_integer():
        return f"{int(v)}"
    return f"{v:.4g}"


def _format_grid(cells: list[str], rows: int, cols: int) -> str:
    width = max(len(c) for c in cells) + 1
    lines = []
    for i in range(rows):
        lines.append("".join(c.rjust(width) for c in cells[i * cols:(i + 1) * cols]))
    return "\n".join(lines)


def _chi2_sf(statistic: float, dof: int) -> float:
    """Chi-square survival function P(X >= statistic), X ~ chi2(dof)."""
    if dof < 1 or math.isnan(statistic):
        return float("nan")
    a = torch.tensor(dof / 2.0, dtype=_F64)
    x = torch.tensor(max(statistic, 0.0) / 2.0, dtype=_F64)
    return float(torch.special.gammaincc(a, x))


def _pool_cells(
    observed: torch.Tensor, expected: torch.Tensor, min_expected: float
) -> tuple[float, int, int]:
    """Mitsuba-style pooling of low-expected cells and the chi2 statistic.

    Cells are visited in order of increasing expected count. Cells with
    expected == 0 and observed == 0 are ignored. Cells with expected below
    ``min_expected`` are accumulated into a pool; if the pool is still below
    ``min_expected`` when the first large cell is reached, that cell (and
    further ones, while needed) are merged into the pool too. Every other
    cell forms its own group.

    Args:
        observed: (k,) float64 counts.
        expected: (k,) float64 expected counts.
        min_expected: Minimum expected count of a group.

    Returns:
        ``(statistic, dof, n_groups)`` with ``dof = n_groups - 1``.
    """
    order = torch.argsort(expected, stable=True)
    obs = observed[order].tolist()
    exp = expected[order].tolist()
    chi2 = 0.0
    groups = 0
    pool_obs = 0.0
    pool_exp = 0.0
    pool_used = False
    for o, e in zip(obs, exp):
        if e == 0.0 and o == 0.0:
            continue
        if e < min_expected or (pool_used and pool_exp < min_expected):
            pool_obs += o
            pool_exp += e
            pool_used = True
        else:
            chi2 += (o - e) ** 2 / e
            groups += 1
    if pool_used:
        if pool_exp > 0:
            chi2 += (pool_obs - pool_exp) ** 2 / pool_exp
        elif pool_obs > 0:
            chi2 = math.inf
        groups += 1
    return chi2, groups - 1, groups


def _cell_quadrature_dirs(rows: int, cols: int, quad: int) -> torch.Tensor:
    """(rows, quad, cols, quad, 3) float64 midpoint quadrature directions."""
    k = (torch.arange(quad, dtype=_F64) + 0.5) / quad
    i = torch.arange(rows, dtype=_F64)
    j = torch.arange(cols, dtype=_F64)
    cos_t = 1.0 - 2.0 * (i[:, None] + k[None, :]) / rows  # (rows, quad)
    phi = 2.0 * math.pi * (j[:, None] + k[None, :]) / cols  # (cols, quad)
    sin_t = (1.0 - cos_t * cos_t).clamp_min(0.0).sqrt()
    shape = (rows, quad, cols, quad)
    x = sin_t[:, :, None, None] * phi.cos()[None, None, :, :]
    y = sin_t[:, :, None, None] * phi.sin()[None, None, :, :]
    z = cos_t[:, :, None, None].expand(shape)
    return torch.stack([x.expand(shape), y.expand(shape), z], dim=-1)


def _eval_pdf(pdf: Callable[[torch.Tensor], torch.Tensor], wi: torch.Tensor) -> torch.Tensor:
    """Evaluate ``pdf`` on (m, 3) directions in chunks; returns (m,) float64."""
    outs = []
    for start in range(0, wi.shape[0], _PDF_CHUNK):
        chunk = wi[start:start + _PDF_CHUNK]
        with torch.no_grad():
            val = pdf(chunk)
        if not isinstance(val, torch.Tensor):
            raise TypeError(f"pdf must return a torch.Tensor, got {type(val).__name__}")
        if tuple(val.shape) != (chunk.shape[0],):
            raise ValueError(
                f"pdf must return shape ({chunk.shape[0]},) for input {tuple(chunk.shape)}, "
                f"got {tuple(val.shape)}"
            )
        outs.append(val.detach().to(device="cpu", dtype=_F64))
    if not outs:
        return torch.zeros(0, dtype=_F64)
    return torch.cat(outs)


def chi2_sphere_test(
    sample: Callable[[int], torch.Tensor],
    pdf: Callable[[torch.Tensor], torch.Tensor],
    n_samples: int = 1_000_000,
    res: tuple[int, int] = (32, 64),
    significance: float = 0.01,
    n_tests: int = 1,
    min_expected: float = 5.0,
    quad: int = 8,
    integral_tol: float = 1e-2,
) -> Chi2Result:
    """Chi-square goodness-of-fit test of a direction sampler against its pdf.

    The sphere is split into ``rows x cols`` cells, equal-width in
    ``cos(theta)`` (rows, row 0 at +Z) and in phi (columns), so every cell
    has solid angle ``4 pi / (rows * cols)``. ``sample(n_samples)`` is
    histogrammed into the cells; the expected count of a cell is
    ``n_samples`` times the integral of ``pdf`` over it, computed with a
    ``quad x quad`` midpoint rule in ``(cos theta, phi)``. Cells are pooled in
    order of increasing expected count until every group expects at least
    ``min_expected`` samples (Mitsuba's scheme), and the statistic is compared
    with a chi-square distribution with ``groups - 1`` degrees of freedom.
    The test fails if ``p < 1 - (1 - significance) ** (1 / n_tests)``
    (Sidak correction for running ``n_tests`` tests).

    Regardless of the p-value, the test also fails (and ``message`` says why)
    if: any sample is not a finite unit vector (``|norm - 1| > 1e-4``); the
    pdf evaluated at any sample is zero, negative or non-finite; any sample
    lands in a cell with (numerically) zero expected count; the pdf is
    negative or non-finite at a quadrature point; the pdf's integral over the
    sphere differs from 1 by more than ``integral_tol``; or fewer than two
    groups remain (``dof < 1``).

    A cell counts as having zero expected count when its probability mass is
    at most 1e-12. Restricted domains (e.g. hemispheres) are supported by the
    pdf returning 0 there: cells with zero expected and zero observed counts
    are ignored.

    The midpoint rule is only as good as ``quad`` for the cell size: for a
    sharply peaked pdf (e.g. a cosine power lobe with exponent 50 on a 16x32
    grid) ``quad=8`` underestimates the integral by a few percent, which
    both trips the integral check and biases the statistic. Raise ``quad``
    or ``res`` until ``pdf_integral`` is close to 1.
    A sample exactly on a ``cos(theta)`` row boundary is binned into the row
    towards +Z, so a sampler that returns ``z == 0`` for a pdf supported on
    ``z >= 0`` is binned into the upper hemisphere (with even ``rows``).

    Args:
        sample: ``sample(n)`` returns an ``(n, 3)`` floating tensor of
            directions.
        pdf: ``pdf(wi)`` maps ``(m, 3)`` directions to an ``(m,)`` tensor of
            solid-angle densities. It is called on the samples (only those
            that are finite unit vectors) and on the quadrature points, in the
            samples' dtype, in chunks of at most 2**20 directions.
        n_samples: Number of samples to draw (>= 1).
        res: ``(rows, cols)`` of the cell grid.
        significance: Significance level of a single test, in ``(0, 1)``.
        n_tests: Number of tests run in total (for the Sidak correction).
        min_expected: Minimum expected count per pooled group.
        quad: Midpoint-rule points per cell and dimension (>= 1).
        integral_tol: Allowed ``|integral of pdf - 1|``.

    Returns:
        A :class:`Chi2Result`; ``observed`` and ``expected`` are
        ``(rows, cols)`` float64 tensors.

    Raises:
        ValueError: On invalid arguments, if ``sample`` does not return an
            ``(n_samples, 3)`` floating tensor, or if ``pdf`` does not return
            an ``(m,)`` tensor.
        TypeError: If ``sample`` or ``pdf`` does not return a tensor.

    Example:
        >>> gen = torch.Generator().manual_seed(1)
        >>> def sample(n):  # cosine-weighted hemisphere around +Z
        ...     u = torch.rand(n, 2, generator=gen, dtype=torch.float64)
        ...     r, p = u[:, 0].sqrt(), 2 * math.pi * u[:, 1]
        ...     z = (1 - u[:, 0]).sqrt()
        ...     return torch.stack([r * p.cos(), r * p.sin(), z], dim=-1)
        >>> def pdf(wi):
        ...     return wi[:, 2].clamp_min(0) / math.pi
        >>> result = chi2_sphere_test(sample, pdf, n_samples=200_000)
        >>> result.passed
        True
    """
    rows, cols = (int(res[0]), int(res[1]))
    if rows < 1 or cols < 1:
        raise ValueError(f"res must be two positive integers, got {res!r}")
    if n_samples < 1:
        raise ValueError(f"n_samples must be >= 1, got {n_samples}")
    if not 0.0 < significance < 1.0:
        raise ValueError(f"significance must be in (0, 1), got {significance}")
    if n_tests < 1:
        raise ValueError(f"n_tests must be >= 1, got {n_tests}")
    if quad < 1:
        raise ValueError(f"quad must be >= 1, got {quad}")

    problems: list[str] = []

    with torch.no_grad():
        samples = sample(n_samples)
    if not isinstance(samples, torch.Tensor):
        raise TypeError(f"sample must return a torch.Tensor, got {type(samples).__name__}")
    if tuple(samples.shape) != (n_samples, 3):
        raise ValueError(
            f"sample({n_samples}) must return shape ({n_samples}, 3), got {tuple(samples.shape)}"
        )
    if not samples.is_floating_point():
        raise ValueError(f"sample must return a floating tensor, got {samples.dtype}")
    eval_dtype = samples.dtype
    device = samples.device
    s64 = samples.detach().to(device="cpu", dtype=_F64)

    # --- sample sanity -------------------------------------------------------
    norm = s64.norm(dim=-1)
    finite = torch.isfinite(s64).all(dim=-1)
    unit = finite & ((norm - 1.0).abs() <= _UNIT_TOL)
    n_nonfinite = int((~finite).sum())
    n_nonunit = int((finite & ~unit).sum())
    if n_nonfinite:
        problems.append(f"{n_nonfinite} of {n_samples} samples are not finite (NaN/inf)")
    if n_nonunit:
        worst = float((norm[finite] - 1.0).abs().max())
        problems.append(
            f"{n_nonunit} of {n_samples} samples are not unit vectors "
            f"(|norm - 1| > {_UNIT_TOL:g}; worst {worst:.3g})"
        )
    valid = s64[unit]

    # --- pdf at the samples -----------------------------------------------------
    if valid.shape[0]:
        pdf_s = _eval_pdf(pdf, samples.detach()[unit.to(device)])
        bad_nf = int((~torch.isfinite(pdf_s)).sum())
        bad_zero = int((pdf_s == 0).sum())
        bad_neg = int((pdf_s < 0).sum())
        if bad_zero:
            problems.append(
                f"pdf is zero at {bad_zero} of {n_samples} samples (the sampler generates "
                "directions that the pdf says are impossible)"
            )
        if bad_neg:
            problems.append(f"pdf is negative at {bad_neg} of {n_samples} samples")
        if bad_nf:
            problems.append(f"pdf is non-finite (NaN/inf) at {bad_nf} of {n_samples} samples")

    # --- histogram ---------------------------------------------------------------
    dirs = valid / valid.norm(dim=-1, keepdim=True) if valid.shape[0] else valid
    z = dirs[:, 2].clamp(-1.0, 1.0)
    # ceil(...) - 1: a value on a row boundary goes to the row towards +Z.
    row = (torch.ceil((1.0 - z) * (rows / 2.0)) - 1.0).clamp(0, rows - 1).long()
    phi = torch.atan2(dirs[:, 1], dirs[:, 0])
    phi = torch.where(phi < 0, phi + 2.0 * math.pi, phi)
    col = torch.floor(phi * (cols / (2.0 * math.pi))).clamp(0, cols - 1).long()
    observed = (
        torch.bincount(row * cols + col, minlength=rows * cols).to(_F64).reshape(rows, cols)
    )

    # --- expected counts by quadrature ------------------------------------------
    qdirs = _cell_quadrature_dirs(rows, cols, quad).reshape(-1, 3)
    qvals = _eval_pdf(pdf, qdirs.to(device=device, dtype=eval_dtype))
    q_nf = int((~torch.isfinite(qvals)).sum())
    q_neg = int((qvals < 0).sum())
    if q_nf:
        problems.append(
            f"pdf is non-finite (NaN/inf) at {q_nf} of {qvals.numel()} quadrature points"
        )
    if q_neg:
        problems.append(f"pdf is negative at {q_neg} of {qvals.numel()} quadrature points")
    cell_solid_angle = 4.0 * math.pi / (rows * cols)
    mass = qvals.reshape(rows, quad, cols, quad).mean(dim=(1, 3)) * cell_solid_angle
    pdf_integral = float(mass.sum())
    if not math.isfinite(pdf_integral) or abs(pdf_integral - 1.0) > integral_tol:
        problems.append(
            f"pdf integrates to {pdf_integral:.6g} over the sphere, not 1 "
            f"(tolerance {integral_tol:g})"
        )
    mass = torch.where(torch.isfinite(mass) & (mass > _ZERO_MASS), mass, torch.zeros_like(mass))
    expected = mass * n_samples

    in_zero = int(observed[expected == 0].sum())
    if in_zero:
        n_cells = int(((expected == 0) & (observed > 0)).sum())
        problems.append(
            f"{in_zero} samples landed in {n_cells} cells whose expected count is zero "
            "(the pdf is zero there)"
        )

    # --- statistic ---------------------------------------------------------------
    statistic, dof, _ = _pool_cells(observed.flatten(), expected.flatten(), min_expected)
    if dof < 1:
        problems.append(f"too few degrees of freedom after pooling (dof={dof})")
    p_value = _chi2_sf(statistic, dof)
    threshold = 1.0 - (1.0 - significance) ** (1.0 / n_tests)

    if problems:
        passed = False
        message = "chi2 test FAILED: " + "; ".join(problems) + (
            f" (chi2={statistic:.6g}, dof={dof}, p={p_value:.3g})"
        )
    elif not (p_value >= threshold):
        passed = False
        message = (
            f"chi2 test FAILED: the samples do not follow the pdf: p-value {p_value:.3g} < "
            f"{threshold:.3g} (chi2={statistic:.6g}, dof={dof}, n_samples={n_samples}, "
            f"n_tests={n_tests})"
        )
    else:
        passed = True
        message = (
            f"chi2 test passed: p-value {p_value:.3g} >= {threshold:.3g} "
            f"(chi2={statistic:.6g}, dof={dof}, n_samples={n_samples})"
        )
    return Chi2Result(
        passed=passed,
        p_value=p_value,
        statistic=statistic,
        dof=dof,
        threshold=threshold,
        pdf_integral=pdf_integral,
        message=message,
        observed=observed,
        expected=expected,
    )


def assert_chi2(result: Chi2Result) -> None:
    """Raise if a :class:`Chi2Result` did not pass.

    Args:
        result: The outcome of :func:`chi2_sphere_test`.

    Raises:
        AssertionError: If ``result.passed`` is false; the message contains
            ``result.message`` followed by ``result.table()``.

    Example:
        >>> assert_chi2(chi2_sphere_test(sample, pdf))  # doctest: +SKIP
    """
    if not result.passed:
        raise AssertionError(f"{result.message}\n{result.table()}")


# ----------------------------------------------------------------------------
# Bias checks on replicate estimates
# ----------------------------------------------------------------------------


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
    est, ref, se = _f64(estimate), _f64(reference), _f64(std_error)
    diff = est - ref
    z = diff / se
    exact = se == 0
    z = torch.where(exact & (diff == 0), torch.zeros_like(z), z)
    return z


def _replicate_stats(
    estimates: torch.Tensor, reference: float | torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
    est = _f64(estimates)
    if est.dim() not in (1, 2):
        raise ValueError(f"estimates must have shape (R,) or (R, C), got {tuple(est.shape)}")
    r = est.shape[0]
    if r < 2:
        raise ValueError(f"need at least 2 replicate estimates, got {r}")
    ref = _f64(reference)
    mean = est.mean(dim=0)
    se = est.std(dim=0, correction=1) / math.sqrt(r)
    ref = torch.broadcast_to(ref, mean.shape)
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
    est = _f64(estimates)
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


# ----------------------------------------------------------------------------
# Variance comparison
# ----------------------------------------------------------------------------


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
    va, vb = _f64(var_a), _f64(var_b)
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
    a, b = _f64(samples_a), _f64(samples_b)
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
