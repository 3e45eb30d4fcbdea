"""Statistical test helpers for sampling and Monte Carlo estimation code.

This module is public: use it to write your own pytest tests for samplers,
pdfs and estimators. It is pure torch (scipy is not needed), and every
statistic is computed in float64.

Conventions: directions are unit vectors in world space with +Z up,
``omega = (sin t cos p, sin t sin p, cos t)`` with theta ``t`` in ``[0, pi]``
measured from +Z and phi ``p`` in ``[0, 2 pi)`` measured from +X towards +Y.
Pdfs are densities with respect to solid angle.

Three families of helpers, one module each
(:mod:`~torch_affinity.testing.chi2`, :mod:`~torch_affinity.testing.replicates`,
:mod:`~torch_affinity.testing.variance`):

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

from .chi2 import (
    Chi2Result,
    _chi2_sf,  # noqa: F401 (private, imported by the tests)
    _pool_cells,  # noqa: F401 (private, imported by the tests)
    assert_chi2,
    chi2_sphere_test,
    chi2_verdict,
    sphere_expected_counts,
    sphere_histogram,
)
from .replicates import assert_unbiased, detectable_relative_bias, z_score
from .variance import VarianceRatio, assert_variance_less, variance_ratio

__all__ = [
    "Chi2Result",
    "chi2_sphere_test",
    "assert_chi2",
    "sphere_histogram",
    "sphere_expected_counts",
    "chi2_verdict",
    "z_score",
    "assert_unbiased",
    "detectable_relative_bias",
    "VarianceRatio",
    "variance_ratio",
    "assert_variance_less",
]
