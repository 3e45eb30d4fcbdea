"""Chi-square goodness-of-fit test of a direction sampler against its pdf, on the sphere.

The test has three steps, as Mitsuba 3's ``ChiSquareTest`` does, each usable on its own:

1. :func:`sphere_histogram`: sample counts per cell of an equal-area ``(rows, cols)`` grid;
2. :func:`sphere_expected_counts`: the pdf integrated over every cell (midpoint quadrature);
3. :func:`chi2_verdict`: pooling of low-expected cells, the statistic, the Sidak-corrected verdict.

:func:`chi2_sphere_test` runs all three (plus sanity checks of the samples and of the pdf at them);
:func:`assert_chi2` turns a failed :class:`Chi2Result` into an ``AssertionError`` with both tables.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from ._common import F64

__all__ = [
    "Chi2Result",
    "assert_chi2",
    "chi2_sphere_test",
    "chi2_verdict",
    "sphere_expected_counts",
    "sphere_histogram",
]

# A cell whose probability mass (fraction of the sphere's total) is at or
# below this is treated as "numerically zero".
_ZERO_MASS = 1e-12
# Tolerance on |norm - 1| for sampled directions.
_UNIT_TOL = 1e-4
# Maximum number of directions passed to ``pdf`` in one call for quadrature.
_PDF_CHUNK = 1 << 20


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
        obs = self.observed.to(F64)
        exp = self.expected.to(F64)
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
    a = torch.tensor(dof / 2.0, dtype=F64)
    x = torch.tensor(max(statistic, 0.0) / 2.0, dtype=F64)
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
    k = (torch.arange(quad, dtype=F64) + 0.5) / quad
    i = torch.arange(rows, dtype=F64)
    j = torch.arange(cols, dtype=F64)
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
        outs.append(val.detach().to(device="cpu", dtype=F64))
    if not outs:
        return torch.zeros(0, dtype=F64)
    return torch.cat(outs)


def _draw_samples(sample: Callable[[int], torch.Tensor], n_samples: int) -> torch.Tensor:
    """Call ``sample(n_samples)`` and check it returned an ``(n_samples, 3)`` floating tensor."""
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
    return samples


def _sample_problems(
    samples: torch.Tensor, pdf: Callable[[torch.Tensor], torch.Tensor]
) -> tuple[torch.Tensor, list[str]]:
    """Sanity of the samples and of the pdf at them.

    Args:
        samples: ``(n, 3)`` floating tensor as returned by the sampler.
        pdf: the pdf under test (called on the finite unit samples, in their dtype and device).

    Returns:
        ``(unit, problems)``: an ``(n,)`` bool CPU mask of the finite unit vectors, and one message
        per problem found (not finite, not unit, pdf zero / negative / non-finite at a sample).
    """
    n_samples = samples.shape[0]
    problems: list[str] = []
    s64 = samples.detach().to(device="cpu", dtype=F64)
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
    if bool(unit.any()):
        pdf_s = _eval_pdf(pdf, samples.detach()[unit.to(samples.device)])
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
    return unit, problems


def sphere_histogram(directions: torch.Tensor, res: tuple[int, int] = (32, 64)) -> torch.Tensor:
    """Count directions per cell of the equal-area sphere grid of :class:`Chi2Result`.

    Row ``i`` covers ``cos(theta)`` in ``[1 - 2 (i + 1) / rows, 1 - 2 i / rows]`` (row 0 at +Z),
    column ``j`` covers phi in ``[2 pi j / cols, 2 pi (j + 1) / cols]``. A direction exactly on a
    row boundary goes to the row towards +Z.

    Args:
        directions: ``(n, 3)`` floating tensor of finite, non-zero vectors (normalised here).
        res: ``(rows, cols)`` of the grid.

    Returns:
        ``(rows, cols)`` float64 CPU tensor of counts.

    Example:
        >>> sphere_histogram(torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]), (2, 2))
        tensor([[2., 0.],
                [0., 0.]], dtype=torch.float64)
    """
    rows, cols = (int(res[0]), int(res[1]))
    valid = directions.detach().to(device="cpu", dtype=F64)
    dirs = valid / valid.norm(dim=-1, keepdim=True) if valid.shape[0] else valid
    z = dirs[:, 2].clamp(-1.0, 1.0)
    # ceil(...) - 1: a value on a row boundary goes to the row towards +Z.
    row = (torch.ceil((1.0 - z) * (rows / 2.0)) - 1.0).clamp(0, rows - 1).long()
    phi = torch.atan2(dirs[:, 1], dirs[:, 0])
    phi = torch.where(phi < 0, phi + 2.0 * math.pi, phi)
    col = torch.floor(phi * (cols / (2.0 * math.pi))).clamp(0, cols - 1).long()
    return torch.bincount(row * cols + col, minlength=rows * cols).to(F64).reshape(rows, cols)


def sphere_expected_counts(
    pdf: Callable[[torch.Tensor], torch.Tensor],
    n_samples: int,
    res: tuple[int, int] = (32, 64),
    quad: int = 8,
    integral_tol: float = 1e-2,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str = "cpu",
) -> tuple[torch.Tensor, float, list[str]]:
    """Expected sample counts per cell: ``n_samples`` times the pdf's integral over the cell.

    The integral is a ``quad x quad`` midpoint rule in ``(cos theta, phi)`` over each cell of the
    grid of :func:`sphere_histogram`. Cells with a probability mass of at most 1e-12 (or a
    non-finite one) expect exactly 0.

    Args:
        pdf: ``pdf(wi)`` maps ``(m, 3)`` directions to an ``(m,)`` tensor of solid-angle densities.
        n_samples: number of samples the counts are for (>= 1).
        res: ``(rows, cols)`` of the grid.
        quad: midpoint-rule points per cell and dimension (>= 1).
        integral_tol: allowed ``|integral of pdf - 1|``.
        dtype, device: of the quadrature directions passed to ``pdf`` (the samples' dtype and device).

    Returns:
        ``(expected, pdf_integral, problems)``: ``(rows, cols)`` float64 CPU expected counts, the
        pdf's integral over the sphere, and one message per problem (pdf non-finite or negative at
        a quadrature point, integral away from 1).

    Raises:
        TypeError, ValueError: ``pdf`` does not return an ``(m,)`` tensor.
    """
    rows, cols = (int(res[0]), int(res[1]))
    problems: list[str] = []
    qdirs = _cell_quadrature_dirs(rows, cols, quad).reshape(-1, 3)
    qvals = _eval_pdf(pdf, qdirs.to(device=device, dtype=dtype))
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
    return mass * n_samples, pdf_integral, problems


def chi2_verdict(
    observed: torch.Tensor,
    expected: torch.Tensor,
    pdf_integral: float = 1.0,
    problems: Sequence[str] = (),
    significance: float = 0.01,
    n_tests: int = 1,
    min_expected: float = 5.0,
) -> Chi2Result:
    """Pool the cells, compute the statistic and decide.

    Cells are pooled in order of increasing expected count until every group expects at least
    ``min_expected`` samples (Mitsuba's scheme); the statistic is compared with a chi-square
    distribution with ``groups - 1`` degrees of freedom, and the test fails if
    ``p < 1 - (1 - significance) ** (1 / n_tests)`` (Sidak correction). It also fails, whatever
    the p-value, if ``problems`` is not empty, if samples landed in cells that expect none, or if
    fewer than two groups remain.

    Args:
        observed: ``(rows, cols)`` float64 counts (:func:`sphere_histogram`).
        expected: ``(rows, cols)`` float64 expected counts (:func:`sphere_expected_counts`).
        pdf_integral: the pdf's integral over the sphere (reported in the result).
        problems: messages of problems found in the earlier steps, in order.
        significance: significance level of a single test, in ``(0, 1)``.
        n_tests: number of tests run in total (for the Sidak correction).
        min_expected: minimum expected count per pooled group.

    Returns:
        A :class:`Chi2Result` holding ``observed`` and ``expected``.
    """
    problems = list(problems)
    n_samples = int(observed.sum())  # only reported when every sample was valid
    in_zero = int(observed[expected == 0].sum())
    if in_zero:
        n_cells = int(((expected == 0) & (observed > 0)).sum())
        problems.append(
            f"{in_zero} samples landed in {n_cells} cells whose expected count is zero "
            "(the pdf is zero there)"
        )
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

    samples = _draw_samples(sample, n_samples)
    unit, problems = _sample_problems(samples, pdf)
    observed = sphere_histogram(samples.detach().to(device="cpu", dtype=F64)[unit], (rows, cols))
    expected, pdf_integral, pdf_problems = sphere_expected_counts(
        pdf, n_samples, (rows, cols), quad, integral_tol, samples.dtype, samples.device
    )
    return chi2_verdict(
        observed, expected, pdf_integral, problems + pdf_problems, significance, n_tests, min_expected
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
