"""Tests for torch_affinity.testing (the public statistical test helpers)."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torch_affinity.testing import (
    Chi2Result,
    _chi2_sf,
    _pool_cells,
    assert_chi2,
    assert_unbiased,
    assert_variance_less,
    chi2_sphere_test,
    detectable_relative_bias,
    variance_ratio,
    z_score,
)

INV_4PI = 1.0 / (4.0 * math.pi)


def test_module_imports_without_scipy():
    code = "import sys; sys.modules['scipy'] = None; import torch_affinity.testing"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parents[1])


# ----------------------------------------------------------------------------
# Samplers and pdfs (all randomness from explicit generators)
# ----------------------------------------------------------------------------


def _dirs(z: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
    r = (1.0 - z * z).clamp_min(0.0).sqrt()
    return torch.stack([r * phi.cos(), r * phi.sin(), z], dim=-1)


def uniform_sphere_sampler(seed: int, dtype: torch.dtype = torch.float32):
    gen = torch.Generator().manual_seed(seed)

    def sample(n: int) -> torch.Tensor:
        u = torch.rand(n, 2, generator=gen, dtype=dtype)
        return _dirs(1.0 - 2.0 * u[:, 0], 2.0 * math.pi * u[:, 1])

    return sample


def cosine_hemisphere_sampler(seed: int, dtype: torch.dtype = torch.float32):
    gen = torch.Generator().manual_seed(seed)

    def sample(n: int) -> torch.Tensor:
        u = torch.rand(n, 2, generator=gen, dtype=dtype)
        return _dirs((1.0 - u[:, 0]).sqrt(), 2.0 * math.pi * u[:, 1])

    return sample


def uniform_pdf(wi: torch.Tensor) -> torch.Tensor:
    return torch.full(wi.shape[:1], INV_4PI, dtype=wi.dtype)


def cosine_pdf(wi: torch.Tensor) -> torch.Tensor:
    return wi[:, 2].clamp_min(0.0) / math.pi


# ----------------------------------------------------------------------------
# chi2_sphere_test
# ----------------------------------------------------------------------------


def test_uniform_sphere_passes():
    result = chi2_sphere_test(uniform_sphere_sampler(1), uniform_pdf, n_samples=400_000)
    assert isinstance(result, Chi2Result)
    assert_chi2(result)
    assert result.passed
    assert result.p_value >= result.threshold == pytest.approx(0.01)
    assert result.dof == 32 * 64 - 1  # every cell expects ~195 samples: no pooling
    assert result.pdf_integral == pytest.approx(1.0, abs=1e-6)
    assert result.observed.shape == result.expected.shape == (32, 64)
    assert result.observed.dtype == result.expected.dtype == torch.float64
    assert result.observed.sum() == 400_000
    assert result.expected.sum().item() == pytest.approx(400_000, rel=1e-6)
    assert "passed" in result.message


def test_cosine_hemisphere_passes_and_lower_cells_are_ignored():
    result = chi2_sphere_test(cosine_hemisphere_sampler(2), cosine_pdf, n_samples=400_000)
    assert_chi2(result)
    # The lower hemisphere (rows 16..31) has expected == observed == 0 and is ignored.
    assert torch.all(result.expected[16:] == 0)
    assert torch.all(result.observed[16:] == 0)
    assert result.dof < 16 * 64
    assert result.pdf_integral == pytest.approx(1.0, abs=1e-6)  # cos is linear in cos(theta)


def test_float64_sampler_and_default_sample_count_pass():
    result = chi2_sphere_test(cosine_hemisphere_sampler(3, torch.float64), cosine_pdf)
    assert_chi2(result)
    assert result.observed.sum() == 1_000_000


def test_wrong_pdf_fails():
    def wrong_pdf(wi: torch.Tensor) -> torch.Tensor:
        return (1.0 + 0.3 * wi[:, 2]) * INV_4PI  # normalized, but not the sampler's density

    result = chi2_sphere_test(uniform_sphere_sampler(4), wrong_pdf, n_samples=200_000)
    assert not result.passed
    assert result.pdf_integral == pytest.approx(1.0, abs=1e-6)  # fails on the statistic alone
    assert result.p_value < result.threshold
    assert "do not follow the pdf" in result.message
    with pytest.raises(AssertionError, match="do not follow the pdf") as info:
        assert_chi2(result)
    assert "observed:" in str(info.value) and "expected:" in str(info.value)


def test_samples_where_pdf_is_zero_fail():
    # Uniform-sphere samples but a (normalized) hemisphere pdf: half the samples are "impossible".
    def hemi_pdf(wi: torch.Tensor) -> torch.Tensor:
        return (wi[:, 2] > 0).to(wi.dtype) / (2.0 * math.pi)

    result = chi2_sphere_test(uniform_sphere_sampler(5), hemi_pdf, n_samples=50_000)
    assert not result.passed
    assert result.pdf_integral == pytest.approx(1.0, abs=1e-6)
    assert "pdf is zero at" in result.message
    assert "expected count is zero" in result.message


def test_few_samples_in_zero_cells_fail_even_if_p_value_is_fine():
    # A cosine sampler that occasionally leaks a direction below the horizon.
    base = cosine_hemisphere_sampler(6)

    def leaky(n: int) -> torch.Tensor:
        s = base(n)
        s[:3, 2] = -s[:3, 2]
        return s

    result = chi2_sphere_test(leaky, cosine_pdf, n_samples=100_000)
    assert not result.passed
    assert "pdf is zero at 3 of 100000 samples" in result.message
    assert "3 samples landed in" in result.message


def test_pdf_not_integrating_to_one_fails():
    def pdf(wi: torch.Tensor) -> torch.Tensor:
        return 1.05 * uniform_pdf(wi)

    result = chi2_sphere_test(uniform_sphere_sampler(7), pdf, n_samples=20_000, res=(16, 32))
    assert not result.passed
    assert result.pdf_integral == pytest.approx(1.05, rel=1e-6)
    assert "integrates to 1.05" in result.message
    # Within a looser tolerance the same pdf is accepted on this small sample.
    relaxed = chi2_sphere_test(
        uniform_sphere_sampler(7), pdf, n_samples=20_000, res=(16, 32), integral_tol=0.1
    )
    assert "integrates" not in relaxed.message


def test_non_unit_and_non_finite_samples_fail():
    base = uniform_sphere_sampler(8)

    def bad(n: int) -> torch.Tensor:
        s = base(n)
        s[0] *= 1.01
        s[1, 0] = float("nan")
        return s

    result = chi2_sphere_test(bad, uniform_pdf, n_samples=20_000, res=(8, 16))
    assert not result.passed
    assert "1 of 20000 samples are not unit vectors" in result.message
    assert "1 of 20000 samples are not finite" in result.message
    assert result.observed.sum() == 20_000 - 2


def test_non_finite_or_negative_pdf_fails():
    def nan_pdf(wi: torch.Tensor) -> torch.Tensor:
        out = uniform_pdf(wi)
        out[wi[:, 0] > 0.999] = float("nan")
        return out

    result = chi2_sphere_test(uniform_sphere_sampler(9), nan_pdf, n_samples=20_000, res=(8, 16))
    assert not result.passed
    assert "non-finite" in result.message

    def neg_pdf(wi: torch.Tensor) -> torch.Tensor:
        return uniform_pdf(wi) * torch.where(wi[:, 2] > 0.9, -1.0, 1.0)

    result = chi2_sphere_test(uniform_sphere_sampler(9), neg_pdf, n_samples=20_000, res=(8, 16))
    assert not result.passed
    assert "negative" in result.message


def test_sidak_threshold():
    result = chi2_sphere_test(
        uniform_sphere_sampler(10), uniform_pdf, n_samples=10_000, res=(8, 16), n_tests=5
    )
    assert result.threshold == pytest.approx(1 - 0.99 ** (1 / 5))
    assert result.threshold < 0.01


def test_p_value_matches_scipy():
    stats = pytest.importorskip("scipy.stats")
    cases = [(0.5, 1), (3.84, 1), (10.0, 3), (120.0, 100), (40.0, 7),
             (2100.0, 2047), (1900.0, 2047), (2500.0, 2047)]
    for stat, dof in cases:
        assert _chi2_sf(stat, dof) == pytest.approx(stats.chi2.sf(stat, dof), rel=1e-8)
    result = chi2_sphere_test(
        uniform_sphere_sampler(11), uniform_pdf, n_samples=50_000, res=(8, 16)
    )
    assert result.p_value == pytest.approx(stats.chi2.sf(result.statistic, result.dof), rel=1e-8)


def test_statistic_matches_scipy_chisquare_without_pooling():
    stats = pytest.importorskip("scipy.stats")
    result = chi2_sphere_test(
        uniform_sphere_sampler(12), uniform_pdf, n_samples=50_000, res=(8, 16)
    )
    obs = result.observed.flatten().numpy()
    exp = result.expected.flatten().numpy()
    ref = stats.chisquare(obs, exp * obs.sum() / exp.sum())
    assert result.dof == obs.size - 1
    assert result.statistic == pytest.approx(ref.statistic, rel=1e-5)


def test_pooling_follows_mitsuba():
    obs = torch.tensor([0.0, 1.0, 2.0, 3.0, 9.0, 11.0, 0.0], dtype=torch.float64)
    exp = torch.tensor([0.0, 1.0, 1.5, 1.0, 10.0, 10.0, 0.5], dtype=torch.float64)
    # Sorted by expected: (0,0) ignored; pool {0.5, 1, 1 , 1.5} -> exp 4.0 < 5, so the next cell
    # (exp 10, obs 9 or 11) is merged too; the last cell stands alone.
    stat, dof, groups = _pool_cells(obs, exp, 5.0)
    order_obs = obs[torch.argsort(exp, stable=True)]
    pooled_obs = float(order_obs[1:6].sum())
    last_obs = float(order_obs[6])
    expected_stat = (pooled_obs - 14.0) ** 2 / 14.0 + (last_obs - 10.0) ** 2 / 10.0
    assert groups == 2 and dof == 1
    assert stat == pytest.approx(expected_stat)
    # Nothing to pool.
    two = torch.tensor([5.0, 5.0], dtype=torch.float64)
    stat, dof, groups = _pool_cells(torch.tensor([4.0, 6.0], dtype=torch.float64), two, 5.0)
    assert (stat, dof, groups) == (pytest.approx(0.4), 1, 2)


def test_too_few_cells_fail():
    result = chi2_sphere_test(uniform_sphere_sampler(13), uniform_pdf, n_samples=10, res=(2, 2))
    assert not result.passed
    assert "degrees of freedom" in result.message


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="must return shape"):
        chi2_sphere_test(lambda n: torch.zeros(n, 2), uniform_pdf, n_samples=10)
    with pytest.raises(ValueError, match="pdf must return shape"):
        chi2_sphere_test(uniform_sphere_sampler(0), lambda w: uniform_pdf(w)[:, None], n_samples=10)
    with pytest.raises(ValueError):
        chi2_sphere_test(uniform_sphere_sampler(0), uniform_pdf, res=(0, 4))


def test_table_is_compact():
    result = chi2_sphere_test(uniform_sphere_sampler(14), uniform_pdf, n_samples=10_000)
    text = result.table()
    lines = text.splitlines()
    assert "aggregated to 16x16" in lines[0]
    assert len(lines) == 3 + 3 * 16 + 2
    assert max(len(line) for line in lines[3:]) < 200
    full = result.table(max_rows=64, max_cols=64)
    assert "aggregated" not in full.splitlines()[0]


# ----------------------------------------------------------------------------
# assert_unbiased / z_score / detectable_relative_bias
# ----------------------------------------------------------------------------


def _replicates(seed: int, r: int = 100, n: int = 1000, bias: float = 1.0) -> torch.Tensor:
    """R independent estimates of E[Exp(1)] = 1, each the mean of n samples."""
    gen = torch.Generator().manual_seed(seed)
    x = -torch.log1p(-torch.rand(r, n, generator=gen, dtype=torch.float64))
    return bias * x.mean(dim=1)


def test_z_score():
    z = z_score(torch.tensor([1.2, 1.0, 0.5]), 1.0, torch.tensor([0.1, 0.0, 0.0]))
    assert z.dtype == torch.float64
    assert z[0].item() == pytest.approx(2.0, rel=1e-6)
    assert z[1].item() == 0.0
    assert z[2].item() == -math.inf


def test_unbiased_replicates_pass():
    reps = _replicates(20)
    z = assert_unbiased(reps, 1.0, what="exp mean")
    assert z.shape == () and abs(z.item()) < 4
    # The test has the power to detect a 2% bias.
    assert detectable_relative_bias(reps, 1.0) < 0.02


def test_biased_replicates_fail():
    reps = _replicates(21, bias=1.05)
    with pytest.raises(AssertionError) as info:
        assert_unbiased(reps, 1.0, what="biased exp mean")
    msg = str(info.value)
    assert msg.startswith("biased exp mean:")
    for key in ("mean=", "reference=1", "std_error=", "z=", "relative error=+0.0"):
        assert key in msg


def test_multi_column_replicates():
    good = _replicates(22)
    bad = _replicates(23, bias=1.05)
    reps = torch.stack([good, 2.0 * good, bad], dim=1)  # (R, 3)
    ref = torch.tensor([1.0, 2.0, 1.0])
    with pytest.raises(AssertionError, match=r"\[column 2\]") as info:
        assert_unbiased(reps, ref)
    assert "[column 0]" not in str(info.value)
    z = assert_unbiased(reps[:, :2], ref[:2])
    assert z.shape == (2,)
    assert detectable_relative_bias(reps, ref) < 0.02


def test_zero_variance_path():
    exact = torch.full((16,), 0.75, dtype=torch.float64)
    z = assert_unbiased(exact, 0.75, what="furnace")
    assert z.item() == 0.0
    assert detectable_relative_bias(exact, 0.75) == 0.0
    with pytest.raises(AssertionError, match="zero standard error"):
        assert_unbiased(exact, 0.7500001, what="furnace")
    # float32 rounding of a zero-variance estimator: needs a looser exact_rtol.
    f32 = torch.full((16,), 0.1, dtype=torch.float32)
    with pytest.raises(AssertionError, match="zero standard error"):
        assert_unbiased(f32, 0.1)
    assert_unbiased(f32, 0.1, exact_rtol=1e-6)
    # Rounding in the float64 mean/std of identical replicates must not look like a bias
    # (for R = 1000 copies of 0.7 the mean is off by 1 ulp and the std is ~1e-16, z ~ -30).
    for value in (0.1, 0.7, 1 / 3, 2.2):
        for r in (7, 33, 1000):
            z = assert_unbiased(torch.full((r,), value, dtype=torch.float64), value)
            assert z.item() == 0.0


def test_unbiased_rejects_bad_input():
    with pytest.raises(AssertionError, match="not finite"):
        assert_unbiased(torch.tensor([1.0, float("nan"), 1.0]), 1.0)
    with pytest.raises(ValueError):
        assert_unbiased(torch.tensor([1.0]), 1.0)


# ----------------------------------------------------------------------------
# variance_ratio / assert_variance_less
# ----------------------------------------------------------------------------


def test_assert_variance_less():
    gen = torch.Generator().manual_seed(30)
    a = torch.randn(20_000, generator=gen, dtype=torch.float64)
    b = 1.1 * torch.randn(20_000, generator=gen, dtype=torch.float64)
    res = assert_variance_less(a, b, what="a vs b")
    assert res.ratio.item() == pytest.approx(1 / 1.21, rel=0.05)
    assert res.p_value.item() < 1e-3
    with pytest.raises(AssertionError, match="not significantly less"):
        assert_variance_less(b, a)
    c = torch.randn(20_000, generator=gen, dtype=torch.float64)
    with pytest.raises(AssertionError, match="not significantly less"):
        assert_variance_less(a, c)  # equal variances


def test_variance_ratio_zero_variance_and_columns():
    res = variance_ratio(torch.tensor([0.0, 1.0, 0.0]), torch.tensor([1.0, 0.0, 0.0]), 10, 10)
    assert res.p_value.tolist() == [0.0, 1.0, 1.0]
    gen = torch.Generator().manual_seed(31)
    a = torch.randn(5000, 2, generator=gen, dtype=torch.float64)
    b = torch.randn(5000, 2, generator=gen, dtype=torch.float64) * torch.tensor([1.5, 1.0])
    with pytest.raises(AssertionError, match=r"\[column 1\]"):
        assert_variance_less(a, b)


def test_variance_ratio_matches_exact_f_test():
    stats = pytest.importorskip("scipy.stats")
    cases = [(0.9, 2000, 2000), (0.8, 500, 1000), (1.1, 3000, 1000), (0.95, 200, 200)]
    for ratio, n_a, n_b in cases:
        res = variance_ratio(ratio, 1.0, n_a, n_b)
        exact = stats.f.cdf(ratio, n_a - 1, n_b - 1)
        # Normal approximation of log F: the z-scores agree closely for large n.
        assert res.z.item() == pytest.approx(stats.norm.ppf(exact), abs=0.06)
        assert res.p_value.item() == pytest.approx(exact, rel=0.2)


def test_a_reference_that_does_not_fit_the_estimates_is_named() -> None:
    # torch's "expand(torch.DoubleTensor{[3]}, size=[])" before.
    with pytest.raises(ValueError, match=r"reference of shape \(3,\) does not fit estimates of shape \(50,\)"):
        assert_unbiased(torch.rand(50, generator=torch.Generator().manual_seed(0)), torch.tensor([0.5, 0.5, 0.5]))
