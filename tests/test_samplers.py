"""Tests of the base direction samplers (environment, cosine, mixture) and the sample generators.

What is checked, and how:

* Chi-square goodness of fit (``chi2_sphere_test``) of every sampler against its *own* ``pdf``,
  with i.i.d. numbers from :class:`RandomSequence` (chi-square assumes independent samples), all
  Sidak-corrected over the ``N_CHI2`` chi-square tests of this file. Every family has negative
  controls (a deliberately wrong pdf at the same sample count must fail) so we know the tests have
  power.
* Randomised-QMC checks with :class:`HaltonSequence`: the per-point Cranley-Patterson shift makes
  each point's sample mean an unbiased estimate, so the replicate means over points must match
  exact expectations (computed independently by Gauss-Legendre quadrature per map pixel).
* Exactness: pdf normalisation, sample/pdf/Le agreement, pole behaviour, monotonicity of the
  warps, the cosine weight, the all-black map, the sequences' contracts.

Quadrature alignment. The harness integrates the pdf over cells equal in cos(theta) with a
midpoint rule, while environment pixels are equal in theta. A pdf jump inside a harness cell
makes the expected counts wrong, so maps with large jumps (sun, hot pixel, zero rows) keep every
large jump on theta in {60, 90, 120} degrees (cos = 0.5, 0, -0.5: harness row edges for 32 rows)
and on phi edges shared with the 64 harness columns; maps with a bright pole row use quad=13
(2/(32*13) = 0.00481 matches the pole row's cos-width 1 - cos(pi/32) = 0.00482 to 0.16%).
Smooth maps have small pixel-to-pixel jumps. All positive tests also pass at 10x the samples.

All randomness comes from the library's sequences or explicit seeds; the global RNG is never used.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import torch_affinity as ta
from torch_affinity import (
    CosineSampler,
    EnvironmentMap,
    EnvironmentSampler,
    HaltonSequence,
    MixtureSampler,
    RandomSequence,
    rotation_to_world,
)
from torch_affinity.sequences import radical_inverse
from torch_affinity.testing import (
    assert_chi2,
    assert_unbiased,
    assert_variance_less,
    chi2_sphere_test,
)
from torch_affinity.warp import direction_to_spherical

F64 = torch.float64
SIGNIFICANCE = 0.01
# Chi-square tests in this file (Sidak family): 7 env maps + 2 cosine + 2 mixture (harness),
# 2 in-pixel uniformity tests and 1 RandomSequence histogram test (own statistic).
N_CHI2 = 14
CHI2_THRESHOLD = 1.0 - (1.0 - SIGNIFICANCE) ** (1.0 / N_CHI2)
N_SAMPLES = 256_000
LUM_W = torch.tensor([0.2126, 0.7152, 0.0722], dtype=F64)  # Rec. 709, written out independently
ZUP = torch.tensor([0.0, 0.0, 1.0], dtype=F64)
ZDOWN = torch.tensor([0.0, 0.0, -1.0], dtype=F64)
TILTED = torch.nn.functional.normalize(torch.tensor([0.3, -0.5, 0.8], dtype=F64), dim=0)
ONE_MINUS = 1.0 - 2.0**-53  # largest float64 below 1
# |norm - 1| allowed for sampled directions: unit to far better than the float32 precision rays are
# traced in (an implementation may evaluate phi's sine and cosine in float32: ~4e-8).
UNIT_TOL = 1e-6


pytestmark = pytest.mark.usefixtures("one_thread")  # intra-op threads only slow these medium-sized ops down


# --------------------------------------------------------------------------------------------
# Maps (float64 builders; EnvironmentMap stores float32)


def _centres(H: int, W: int) -> tuple[torch.Tensor, torch.Tensor]:
    th = (torch.arange(H, dtype=F64) + 0.5) * (math.pi / H)
    ph = (torch.arange(W, dtype=F64) + 0.5) * (2 * math.pi / W)
    return th[:, None].expand(H, W), ph[None, :].expand(H, W)


def _rgb(L: torch.Tensor, tint=(1.0, 0.8, 0.6)) -> torch.Tensor:
    return torch.stack([L * tint[0], L * tint[1], L * tint[2]], -1)


def gradient_sky(H: int = 64, W: int = 128, amp: float = 0.5) -> torch.Tensor:
    """Radiance growing with cos(theta), times a phi variation; smooth (small pixel jumps)."""
    th, ph = _centres(H, W)
    return _rgb((0.2 + (1 + torch.cos(th)) ** 2) * (1 + amp * torch.cos(ph)))


def sun_sky() -> torch.Tensor:
    """A 2x2-pixel sun of 1e4 (theta 60-90 deg, phi 112.5-135 deg) on a dim sky (12x32)."""
    H, W = 12, 32
    _, ph = _centres(H, W)
    band = torch.tensor([1.0] * 4 + [0.7] * 2 + [0.4] * 2 + [0.2] * 4, dtype=F64)[:, None]
    rad = _rgb(band * (1 + 0.3 * torch.cos(ph)))
    rad[4:6, 10:12] = 1e4
    return rad


def pole_map(top: bool, H: int = 32, W: int = 64) -> torch.Tensor:
    """Energy at a pole: only row 0 (or the bottom row) bright, with a phi variation; dim rest."""
    _, ph = _centres(H, W)
    L = torch.ones(H, W, dtype=F64)
    i = 0 if top else H - 1
    L[i] = 1e3 * (1 + 0.5 * torch.cos(ph[i]))
    return _rgb(L)


def hot_pixel_map() -> torch.Tensor:
    """A single hot pixel (theta 90-120 deg, phi 112.5-135 deg); everything else exactly 0."""
    rad = torch.zeros(6, 16, 3, dtype=F64)
    rad[3, 5] = torch.tensor([3.0, 2.0, 1.0], dtype=F64)
    return rad


def zero_rows_map() -> torch.Tensor:
    """Rows of zeros (rows 4-5 and the trailing rows 8-11), plus zero columns (leading, inner, last)."""
    H, W = 12, 32
    _, ph = _centres(H, W)
    L = torch.zeros(H, W, dtype=F64)
    L[0:4] = 2 + torch.cos(ph[0:4])
    L[0:4, [0, 7, 8, 31]] = 0
    L[6:8] = 5 * (1 + 0.5 * torch.sin(ph[6:8]))
    return _rgb(L)


ROT_Y30 = rotation_to_world("y", 30)
# name -> (radiance builder, to_world, harness quad, tolerance on the harness pdf_integral)
MAPS = {
    "gradient": (gradient_sky, None, 8, 5e-4),
    "sun": (sun_sky, None, 8, 1e-9),
    "pole-top": (lambda: pole_map(True), None, 13, 2e-3),
    "pole-bottom": (lambda: pole_map(False), None, 13, 2e-3),
    "hot-pixel": (hot_pixel_map, None, 8, 1e-9),
    "zero-rows": (zero_rows_map, None, 8, 1e-9),
    "rotated": (gradient_sky, ROT_Y30, 8, 5e-4),
}
MAP_NAMES = list(MAPS)
MAP_SEEDS = {name: 1000 + k for k, name in enumerate(MAP_NAMES)}  # one fixed seed per map


def make_env(name: str) -> EnvironmentMap:
    build, rot, _, _ = MAPS[name]
    return EnvironmentMap(build(), rot)


# --------------------------------------------------------------------------------------------
# Numbers and independent references


def random_u(n: int, seed: int, points: int = 64) -> torch.Tensor:
    """(n, 2) i.i.d. uniforms from RandomSequence: ``points`` points x n/points counters."""
    assert n % points == 0
    seq = RandomSequence(2, seed)
    return seq.sample(torch.arange(points), torch.zeros(points, dtype=torch.int64), n // points).reshape(-1, 2)


def expand(n: torch.Tensor, m: int) -> torch.Tensor:
    return n.reshape(1, 3).expand(m, 3)


def ref_lum(env: EnvironmentMap) -> torch.Tensor:
    """(H, W) float64 luminance of the stored (float32) radiance."""
    return env.radiance.to(F64) @ LUM_W


def ref_pixel_solid_angle(H: int, W: int) -> torch.Tensor:
    """(H, 1) exact solid angle of a pixel of each row."""
    t = torch.arange(H + 1, dtype=F64) * (math.pi / H)
    return ((torch.cos(t[:-1]) - torch.cos(t[1:])) * (2 * math.pi / W))[:, None]


def ref_pdf_table(env: EnvironmentMap) -> torch.Tensor:
    """(H, W) solid-angle pdf ``lum / sum(lum * Omega)`` computed from the radiance alone."""
    lum = ref_lum(env)
    return lum / (lum * ref_pixel_solid_angle(env.height, env.width)).sum()


A_VEC = torch.tensor([0.6, -0.3, 0.9], dtype=F64)


def probe_functions(w: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 6): x, y, z, z^2, x y, exp(a . w)."""
    x, y, z = w.unbind(-1)
    return torch.stack([x, y, z, z * z, x * y, torch.exp(w @ A_VEC)], -1)


def env_expectation(env: EnvironmentMap, G: int = 4) -> torch.Tensor:
    """E[f(wi)] under the map's piecewise-constant pdf, by G x G Gauss-Legendre per pixel in (theta, phi)."""
    H, W = env.height, env.width
    x, w = (torch.from_numpy(a) for a in np.polynomial.legendre.leggauss(G))
    t_lo = torch.arange(H, dtype=F64)[:, None] * (math.pi / H)
    p_lo = torch.arange(W, dtype=F64)[:, None] * (2 * math.pi / W)
    th = t_lo + (x[None, :] + 1) * (math.pi / (2 * H))  # (H, G)
    ph = p_lo + (x[None, :] + 1) * (math.pi / W)  # (W, G)
    wt = w[None, :] * (math.pi / (2 * H)) * torch.sin(th)  # dtheta * sin(theta)
    wp = w[None, :].expand(W, G) * (math.pi / W)
    st, ct = torch.sin(th)[:, :, None, None], torch.cos(th)[:, :, None, None]
    d = torch.stack(
        [(st * torch.cos(ph)).expand(H, G, W, G), (st * torch.sin(ph)).expand(H, G, W, G), ct.expand(H, G, W, G)], -1
    )
    f = probe_functions(d @ env.to_world.T)  # world directions
    per_pixel = torch.einsum("hg,hgwkf,wk->hwf", wt, f, wp)
    return torch.einsum("hw,hwf->f", ref_pdf_table(env), per_pixel)


def cosine_expectation(n: torch.Tensor, G: int = 32, K: int = 96) -> torch.Tensor:
    """E[f(wi)] under max(0, n . wi) / pi: Gauss-Legendre in theta, trapezoid in phi, own frame."""
    helper = torch.tensor([1.0, 0.0, 0.0], dtype=F64) if abs(float(n[0])) < 0.9 else torch.tensor([0.0, 1.0, 0.0], dtype=F64)
    t1 = torch.nn.functional.normalize(helper - (helper @ n) * n, dim=0)
    t2 = torch.linalg.cross(n, t1)
    x, w = (torch.from_numpy(a) for a in np.polynomial.legendre.leggauss(G))
    th = (x + 1) * (math.pi / 4)
    wt = w * (math.pi / 4) * torch.sin(th) * torch.cos(th) / math.pi
    ph = torch.arange(K, dtype=F64) * (2 * math.pi / K)
    d = (
        (torch.sin(th)[:, None, None] * torch.cos(ph)[None, :, None]) * t1
        + (torch.sin(th)[:, None, None] * torch.sin(ph)[None, :, None]) * t2
        + torch.cos(th)[:, None, None] * n
    )
    return torch.einsum("g,gkf->f", wt, probe_functions(d)) * (2 * math.pi / K)


def chi2_pvalue(observed: torch.Tensor, expected: torch.Tensor) -> float:
    stat = float(((observed - expected) ** 2 / expected).sum())
    dof = observed.numel() - 1
    return float(torch.special.gammaincc(torch.tensor(dof / 2, dtype=F64), torch.tensor(stat / 2, dtype=F64)))


# --------------------------------------------------------------------------------------------
# 1. Chi-square goodness of fit (RandomSequence numbers)


def env_chi2(sampler, pdf, name: str, seed: int, n: int = N_SAMPLES):
    _, _, quad, _ = MAPS[name]

    def sample(m: int) -> torch.Tensor:
        return sampler.sample(random_u(m, seed), expand(ZUP, m)).wi

    return chi2_sphere_test(sample, pdf, n_samples=n, res=(32, 64), n_tests=N_CHI2, quad=quad)


@pytest.mark.parametrize("name", MAP_NAMES)
def test_env_chi2(name: str) -> None:
    sampler = EnvironmentSampler(make_env(name))
    result = env_chi2(sampler, sampler.pdf, name, MAP_SEEDS[name])
    assert_chi2(result)  # includes: every sample a unit vector with pdf > 0, none in zero-pdf cells
    assert abs(result.pdf_integral - 1.0) < MAPS[name][3], result.pdf_integral


def cosine_sample_fn(sampler, n: torch.Tensor, seed: int):
    return lambda m: sampler.sample(random_u(m, seed), expand(n, m)).wi


@pytest.mark.parametrize("normal", ["tilted", "minus-z"])
def test_cosine_chi2(normal: str) -> None:
    n = TILTED if normal == "tilted" else ZDOWN
    sampler = CosineSampler(make_env("gradient"))
    # quad=16: harness cells cut by the tilted horizon whose quadrature points all miss the lit side
    # expect 7e-4 samples in total at this n (0.024 at quad=8), so the zero-expected check is safe.
    result = chi2_sphere_test(
        cosine_sample_fn(sampler, n, 1100 if normal == "tilted" else 1101), lambda w: sampler.pdf(w, expand(n, w.shape[0])),
        n_samples=N_SAMPLES, res=(32, 64), n_tests=N_CHI2, quad=16,
    )
    assert_chi2(result)
    assert abs(result.pdf_integral - 1.0) < 1e-4


def make_mixture(fraction: float) -> MixtureSampler:
    env = make_env("gradient" if fraction == 0.5 else "sun")
    return MixtureSampler(EnvironmentSampler(env), CosineSampler(env), fraction)


@pytest.mark.parametrize("fraction", [0.5, 0.2])
def test_mixture_chi2(fraction: float) -> None:
    mix = make_mixture(fraction)
    result = chi2_sphere_test(
        cosine_sample_fn(mix, TILTED, 1200 if fraction == 0.5 else 1201), lambda w: mix.pdf(w, expand(TILTED, w.shape[0])),
        n_samples=N_SAMPLES, res=(32, 64), n_tests=N_CHI2, quad=8,
    )
    assert_chi2(result)
    assert abs(result.pdf_integral - 1.0) < 5e-4


def _tilt(n: torch.Tensor, deg: float) -> torch.Tensor:
    axis = torch.nn.functional.normalize(torch.linalg.cross(n, ZUP), dim=0)
    a = math.radians(deg)
    return n * math.cos(a) + torch.linalg.cross(axis, n) * math.sin(a)


def _sun_row4_brighter() -> torch.Tensor:
    rad = sun_sky()
    rad[4, 10:12] = 1.1e4
    return rad


def _pole_top_brighter() -> torch.Tensor:
    rad = pole_map(True)
    rad[0] *= 1.1
    return rad


def _negative_case(case: str):
    """(sample(m), wrong pdf, harness quad) for a negative control."""
    if case in ("gradient-vs-amp0.45", "rotated-vs-y20", "sun-vs-brighter-row", "pole-vs-brighter", "hot-vs-neighbour"):
        name, wrong = {
            "gradient-vs-amp0.45": ("gradient", lambda: EnvironmentMap(gradient_sky(amp=0.45))),
            "rotated-vs-y20": ("rotated", lambda: EnvironmentMap(gradient_sky(), rotation_to_world("y", 20))),
            "sun-vs-brighter-row": ("sun", lambda: EnvironmentMap(_sun_row4_brighter())),
            "pole-vs-brighter": ("pole-top", lambda: EnvironmentMap(_pole_top_brighter())),
            "hot-vs-neighbour": ("hot-pixel", lambda: EnvironmentMap(hot_pixel_map().roll(1, 1))),
        }[case]
        sampler = EnvironmentSampler(make_env(name))  # same sampler, seed and grid as test_env_chi2
        return (lambda m: sampler.sample(random_u(m, MAP_SEEDS[name]), expand(ZUP, m)).wi,
                EnvironmentSampler(wrong()).pdf, MAPS[name][2])
    if case == "cosine-vs-normal-3deg":
        sampler = CosineSampler(make_env("gradient"))
        n2 = _tilt(TILTED, 3.0)
        return cosine_sample_fn(sampler, TILTED, 1100), lambda w: sampler.pdf(w, expand(n2, w.shape[0])), 16
    if case == "mixture-vs-fraction0.45":
        mix, wrong = make_mixture(0.5), MixtureSampler(*_mixture_parts(), 0.45)
        return cosine_sample_fn(mix, TILTED, 1200), lambda w: wrong.pdf(w, expand(TILTED, w.shape[0])), 8
    raise KeyError(case)


def _mixture_parts():
    env = make_env("gradient")
    return EnvironmentSampler(env), CosineSampler(env)


NEGATIVE_CASES = [
    "gradient-vs-amp0.45",  # a 10% weaker phi variation
    "rotated-vs-y20",  # the map rotated by 20 instead of 30 degrees
    "sun-vs-brighter-row",  # one of the two sun rows 10% brighter
    "pole-vs-brighter",  # the pole row 10% brighter
    "hot-vs-neighbour",  # the hot pixel one column over: support check must fire
    "cosine-vs-normal-3deg",
    "mixture-vs-fraction0.45",
]


@pytest.mark.parametrize("case", NEGATIVE_CASES)
def test_chi2_negative_control(case: str) -> None:
    """A wrong pdf at the same sample count, grid and Sidak threshold must fail the harness."""
    sample, wrong_pdf, quad = _negative_case(case)
    result = chi2_sphere_test(sample, wrong_pdf, n_samples=N_SAMPLES, res=(32, 64), n_tests=N_CHI2, quad=quad)
    assert not result.passed, result.message
    with pytest.raises(AssertionError):
        assert_chi2(result)
    if case == "hot-vs-neighbour":
        assert "pdf is zero at" in result.message and "expected count is zero" in result.message
    elif case != "cosine-vs-normal-3deg":  # (that one may also trip the support check)
        assert result.p_value < result.threshold / 10, result.message


def _in_pixel_fractions(row: int, col: int, use_theta: bool = False) -> torch.Tensor:
    H, W = 32, 64
    rad = torch.zeros(H, W, 3)
    rad[row, col] = 1.0
    env = EnvironmentMap(rad)
    sampler = EnvironmentSampler(env)
    n = 65_536
    s = sampler.sample(random_u(n, 41 + row), expand(ZUP, n))
    assert torch.equal(env.pixel_index(s.wi), torch.full((n,), row * W + col))
    theta, phi = direction_to_spherical(s.wi)
    t0, t1 = row * math.pi / H, (row + 1) * math.pi / H
    if use_theta:
        f0 = (theta - t0) / (t1 - t0)
    else:
        f0 = (math.cos(t0) - s.wi[:, 2]) / (math.cos(t0) - math.cos(t1))
    f1 = phi * (W / (2 * math.pi)) - col
    return torch.stack([f0, f1], 1)


def _uniform_2d_pvalue(f: torch.Tensor, bins: int = 16) -> float:
    assert bool(((f > -1e-9) & (f < 1 + 1e-9)).all())
    idx = (f.clamp(0, 1 - 1e-12) * bins).long()
    counts = torch.bincount(idx[:, 0] * bins + idx[:, 1], minlength=bins * bins).to(F64)
    return chi2_pvalue(counts, torch.full_like(counts, f.shape[0] / bins**2))


@pytest.mark.parametrize(("row", "col"), [(0, 5), (20, 40)], ids=["pole-pixel", "mid-pixel"])
def test_env_uniform_in_solid_angle_inside_pixel(row: int, col: int) -> None:
    """Inside a pixel the density is uniform in (cos theta, phi); resolves what the harness grid cannot."""
    assert _uniform_2d_pvalue(_in_pixel_fractions(row, col)) >= CHI2_THRESHOLD


def test_env_inside_pixel_negative_control() -> None:
    """At the pole, uniform-in-theta is a very different law: the in-pixel test must reject it."""
    assert _uniform_2d_pvalue(_in_pixel_fractions(0, 5, use_theta=True)) < CHI2_THRESHOLD / 1e6


# --------------------------------------------------------------------------------------------
# 1b. Halton numbers: randomised QMC means of smooth test functions


def _sampler_and_reference(kind: str):
    if kind in MAPS:
        env = make_env(kind)
        return EnvironmentSampler(env), ZUP, env_expectation(env)
    if kind == "cosine-tilted":
        return CosineSampler(make_env("gradient")), TILTED, cosine_expectation(TILTED)
    fraction = {"mixture-0.5": 0.5, "mixture-0.2": 0.2}[kind]
    mix = make_mixture(fraction)
    ref = fraction * env_expectation(mix.a.env) + (1 - fraction) * cosine_expectation(TILTED)
    return mix, TILTED, ref


def _replicate_means(sampler, n: torch.Tensor, seq, points: int = 32, count: int = 2048) -> torch.Tensor:
    u = seq.sample(torch.arange(points), torch.zeros(points, dtype=torch.int64), count).reshape(-1, 2)
    s = sampler.sample(u, expand(n, u.shape[0]))
    return probe_functions(s.wi).reshape(points, count, -1).mean(1)


HALTON_KINDS = MAP_NAMES + ["cosine-tilted", "mixture-0.5", "mixture-0.2"]


@pytest.mark.parametrize("kind", HALTON_KINDS)
def test_halton_means_match_exact_expectations(kind: str) -> None:
    sampler, n, ref = _sampler_and_reference(kind)
    est = _replicate_means(sampler, n, HaltonSequence(2, seed=5))
    assert_unbiased(est, ref, z_max=5.0, what=f"Halton means ({kind})")
    # Power: the standard error of every column is far below any bias we care about.
    se = est.std(0) / math.sqrt(est.shape[0])
    assert float(se.max()) < 5e-4, se  # i.e. an absolute bias of 2.5e-3 would give |z| > 5


def test_halton_means_negative_control() -> None:
    """The same Halton estimates compared with the expectations of a 10%-different map must fail."""
    sampler = EnvironmentSampler(make_env("gradient"))
    est = _replicate_means(sampler, ZUP, HaltonSequence(2, seed=5))
    wrong = env_expectation(EnvironmentMap(gradient_sky(amp=0.45)))
    with pytest.raises(AssertionError, match="biased"):
        assert_unbiased(est, wrong, z_max=5.0)


def test_halton_stratification_survives_the_warp() -> None:
    """Monotone warps keep Halton's advantage: RQMC replicates vary far less than MC replicates."""
    sampler = EnvironmentSampler(make_env("gradient"))
    halton = _replicate_means(sampler, ZUP, HaltonSequence(2, seed=6))
    random = _replicate_means(sampler, ZUP, RandomSequence(2, seed=6))
    res = assert_variance_less(halton, random, significance=1e-3, what="Halton vs random replicate means")
    assert bool((res.ratio < 0.1).all()), res.ratio


# --------------------------------------------------------------------------------------------
# 2. Normalisation and the all-black map


def _midpoint_integral(pdf, n_cos: int = 2080, n_phi: int = 128) -> float:
    """Midpoint rule in (cos theta, phi) over the sphere, independent of the harness."""
    c = 1.0 - (torch.arange(n_cos, dtype=F64) + 0.5) * (2.0 / n_cos)
    p = (torch.arange(n_phi, dtype=F64) + 0.5) * (2 * math.pi / n_phi)
    s = torch.sqrt(1 - c * c)[:, None]
    w = torch.stack([(s * torch.cos(p)), (s * torch.sin(p)), c[:, None].expand(n_cos, n_phi)], -1).reshape(-1, 3)
    return float(pdf(w).sum()) * (2.0 / n_cos) * (2 * math.pi / n_phi)


# Tolerance of the (cos theta, phi) midpoint rule: exact (rounding) for aligned jumps, small for
# smooth maps; the pole row's unaligned edge costs ~0.16% of its ~70% mass with n_cos = 2080.
MIDPOINT_TOL = {"gradient": 2e-4, "sun": 1e-9, "pole-top": 2e-3, "pole-bottom": 2e-3,
                "hot-pixel": 1e-9, "zero-rows": 1e-9, "rotated": 5e-4}


@pytest.mark.parametrize("name", MAP_NAMES)
def test_env_pdf_integrates_to_one(name: str) -> None:
    env = make_env(name)
    sampler = EnvironmentSampler(env)
    H, W = env.height, env.width
    # Exact: the pdf is constant per pixel, so sum pdf(pixel centre) * exact pixel solid angle.
    th, ph = _centres(H, W)
    centre = torch.stack([torch.sin(th) * torch.cos(ph), torch.sin(th) * torch.sin(ph), torch.cos(th)], -1)
    centre_world = centre.reshape(-1, 3) @ env.to_world.T
    pdf_c = sampler.pdf(centre_world).reshape(H, W)
    assert torch.allclose(pdf_c, ref_pdf_table(env), rtol=1e-12, atol=0)
    assert abs(float((pdf_c * ref_pixel_solid_angle(H, W)).sum()) - 1.0) < 1e-12
    assert math.isclose(sampler.total, float((ref_lum(env) * ref_pixel_solid_angle(H, W)).sum()), rel_tol=1e-12)
    # Independent fine midpoint quadrature in (cos theta, phi).
    assert abs(_midpoint_integral(sampler.pdf) - 1.0) < MIDPOINT_TOL[name]


@pytest.mark.parametrize("kind", ["cosine-tilted", "cosine-minus-z", "mixture-0.5", "mixture-0.2"])
def test_other_pdfs_integrate_to_one(kind: str) -> None:
    if kind.startswith("cosine"):
        sampler, n = CosineSampler(make_env("gradient")), TILTED if kind == "cosine-tilted" else ZDOWN
    else:
        sampler, n = make_mixture(0.5 if kind == "mixture-0.5" else 0.2), TILTED
    integral = _midpoint_integral(lambda w: sampler.pdf(w, expand(n, w.shape[0])), n_cos=2080, n_phi=512)
    assert abs(integral - 1.0) < 2e-4, integral


def test_black_map_pdf_zero_and_zero_weight() -> None:
    env = EnvironmentMap(torch.zeros(8, 16, 3))
    sampler = EnvironmentSampler(env)
    assert sampler.total == 0.0
    # pdf 0 everywhere: a quadrature grid, the poles, and seams.
    c = 1.0 - (torch.arange(64, dtype=F64) + 0.5) / 32
    p = (torch.arange(128, dtype=F64) + 0.5) * (2 * math.pi / 128)
    s = torch.sqrt(1 - c * c)[:, None]
    grid = torch.stack([s * torch.cos(p), s * torch.sin(p), c[:, None].expand(64, 128)], -1).reshape(-1, 3)
    extra = torch.tensor([[0, 0, 1.0], [0, 0, -1.0], [1.0, 0, 0], [1.0, -1e-17, 0]], dtype=F64)
    assert torch.equal(sampler.pdf(torch.cat([grid, extra])), torch.zeros(grid.shape[0] + 4, dtype=F64))
    n = 4096
    u = torch.cat([random_u(n - 4, 3, points=4), torch.tensor([[0, 0], [ONE_MINUS, ONE_MINUS], [0, ONE_MINUS], [ONE_MINUS, 0]], dtype=F64)])
    for normal in (ZUP, TILTED, ZDOWN):
        r = sampler.sample(u, expand(normal, n))
        assert torch.equal(r.pdf, torch.zeros(n, dtype=F64))
        assert torch.equal(r.weight, torch.zeros(n, dtype=F64))
        assert torch.equal(r.Le, torch.zeros(n, 3))
        assert bool(torch.isfinite(r.wi).all()) and float((r.wi.norm(dim=1) - 1).abs().max()) < UNIT_TOL
    # The mixture falls back to its other technique entirely.
    mix = MixtureSampler(sampler, CosineSampler(env), 0.5)
    assert mix.fraction == 0.0
    r = mix.sample(u, expand(TILTED, n))
    assert torch.allclose(r.pdf, (r.wi @ TILTED).clamp_min(0) / math.pi, rtol=1e-12, atol=1e-15)
    assert abs(_midpoint_integral(lambda w: mix.pdf(w, expand(TILTED, w.shape[0])), 2080, 512) - 1.0) < 2e-4


# --------------------------------------------------------------------------------------------
# 3. Sample-then-pdf agreement


AGREEMENT_MAPS = MAP_NAMES + ["constant"]


@pytest.mark.parametrize("name", AGREEMENT_MAPS)
def test_env_sample_pdf_and_le_agree_with_pdf_and_eval(name: str) -> None:
    env = EnvironmentMap.constant((1.0, 2.0, 0.5), 16) if name == "constant" else make_env(name)
    sampler = EnvironmentSampler(env)
    n = 131_072
    s = sampler.sample(random_u(n, 51), expand(TILTED, n))
    max_mismatch = n // 10_000  # only directions exactly on a pixel boundary may disagree
    pdf_at = sampler.pdf(s.wi)
    assert int((s.pdf != pdf_at).sum()) <= max_mismatch
    assert bool((s.pdf > 0).all()) and bool(torch.isfinite(s.pdf).all())
    # ... and equals luminance(pixel) / total for the pixel the direction lands in.
    pix = env.pixel_index(s.wi)
    lum_over_total = ref_lum(env).reshape(-1)[pix] / sampler.total
    close = torch.isclose(s.pdf, lum_over_total, rtol=1e-12, atol=0)
    assert int((~close).sum()) <= max_mismatch
    independent = torch.isclose(s.pdf, ref_pdf_table(env).reshape(-1)[pix], rtol=1e-12, atol=0)
    assert int((~independent).sum()) <= max_mismatch
    # Le is the radiance of that same pixel.
    same_le = (s.Le == env.eval(s.wi)).all(1)
    assert int((~same_le).sum()) <= max_mismatch
    assert s.Le.dtype == torch.float32 and s.wi.dtype == F64
    # Unit directions; weight = max(0, cos) / pdf.
    assert float((s.wi.norm(dim=1) - 1).abs().max()) < UNIT_TOL
    cos = s.wi @ TILTED  # (atol: the sign of a cosine within rounding of 0 is arbitrary)
    assert torch.allclose(s.weight, cos.clamp_min(0) / s.pdf, rtol=1e-12, atol=1e-10)


@pytest.mark.parametrize("fraction", [0.5, 0.2])
def test_mixture_sample_pdf_agrees_with_pdf(fraction: float) -> None:
    mix = make_mixture(fraction)
    n = 131_072
    s = mix.sample(random_u(n, 61), expand(TILTED, n))
    pdf_at = mix.pdf(s.wi, expand(TILTED, n))
    close = torch.isclose(s.pdf, pdf_at, rtol=1e-12, atol=0)
    assert int((~close).sum()) <= n // 10_000
    assert bool((s.pdf > 0).all())
    # The fraction of draws from the environment technique is the mixing fraction.
    u = random_u(n, 61)
    assert abs(float((u[:, 0] < fraction).double().mean()) - fraction) < 5 * math.sqrt(fraction * (1 - fraction) / n)
    same_le = (s.Le == mix.a.env.eval(s.wi)).all(1)
    assert int((~same_le).sum()) <= n // 10_000
    assert torch.allclose(s.weight, (s.wi @ TILTED).clamp_min(0) / s.pdf, rtol=1e-12, atol=1e-10)


# --------------------------------------------------------------------------------------------
# 4. Poles


def bright_poles_map() -> EnvironmentMap:
    H, W = 16, 32
    _, ph = _centres(H, W)
    L = torch.ones(H, W, dtype=F64)
    L[0] = 100 * (1 + 0.5 * torch.cos(ph[0]))
    L[H - 1] = 50 * (1 + 0.5 * torch.sin(ph[H - 1]))
    return EnvironmentMap(_rgb(L))


def test_env_pdf_finite_at_the_poles() -> None:
    env = bright_poles_map()
    sampler = EnvironmentSampler(env)
    table = ref_pdf_table(env)
    eps = 1e-300
    wi = torch.tensor([[0, 0, 1.0], [0, 0, -1.0], [math.sin(eps), 0, math.cos(eps)], [1e-9, 0, math.sqrt(1 - 1e-18)],
                       [0, 0, 1.0 - 2**-53]], dtype=F64)
    pdf = sampler.pdf(wi)
    assert bool(torch.isfinite(pdf).all()) and bool((pdf > 0).all())
    assert torch.allclose(pdf, torch.stack([table[0, 0], table[-1, 0], table[0, 0], table[0, 0], table[0, 0]]), rtol=1e-12, atol=0)


def test_env_extreme_u_gives_finite_samples_at_the_poles() -> None:
    env = bright_poles_map()
    sampler = EnvironmentSampler(env)
    vals = torch.tensor([0.0, 2.0**-53, 1e-12, 0.5, 1 - 1e-12, ONE_MINUS], dtype=F64)
    u = torch.cartesian_prod(vals, vals)
    m = u.shape[0]
    for normal in (ZUP, ZDOWN, TILTED):
        s = sampler.sample(u, expand(normal, m))
        assert bool(torch.isfinite(s.wi).all()) and float((s.wi.norm(dim=1) - 1).abs().max()) < UNIT_TOL
        assert bool(torch.isfinite(s.pdf).all()) and bool((s.pdf > 0).all())
        assert bool(torch.isfinite(s.weight).all()) and bool((s.weight >= 0).all())
        assert torch.allclose(s.weight, (s.wi @ normal).clamp_min(0) / s.pdf, rtol=1e-12, atol=1e-10)
        # Off the exact poles (where phi, hence the pixel within the row, is undefined) and off the
        # seam u1 -> 1 (see test_bug_env_u1_near_one_leaves_the_chosen_pixel) the returned pdf is
        # that of the pixel the direction lies in.
        inside = ((s.wi[:, 0] != 0) | (s.wi[:, 1] != 0)) & (u[:, 1] < 0.5)
        assert torch.equal(s.pdf[inside], sampler.pdf(s.wi[inside]))
    s = sampler.sample(u, expand(ZDOWN, m))
    top, bottom = u[:, 0] == 0, u[:, 0] == ONE_MINUS
    assert torch.equal(s.wi[top], expand(ZUP, int(top.sum())))  # u0 = 0 is exactly the +Z pole
    assert bool((s.wi[bottom, 2] < -1 + 1e-12).all())  # u0 -> 1 reaches the -Z pole
    table = ref_pdf_table(env)

    def in_row(pdf: torch.Tensor, row: int) -> bool:  # pdf is that of some pixel of this row
        return bool(torch.isclose(pdf[:, None], table[row][None, :], rtol=1e-12, atol=0).any(1).all())

    assert in_row(s.pdf[top], 0) and in_row(s.pdf[bottom], env.height - 1)
    assert bool((s.weight[bottom] > 0).all())  # n = -Z: cos ~ 1, weight ~ 1 / pdf, finite


# --------------------------------------------------------------------------------------------
# 5. Monotonicity (Halton stratification survives the warp)


def _probe_grid(breaks: torch.Tensor, n: int = 20_001) -> torch.Tensor:
    """A uniform grid on [0, 1) plus every CDF breakpoint and its float64 neighbours."""
    b = breaks[(breaks > 0) & (breaks < 1)]
    probes = torch.cat([
        torch.linspace(0, 1, n, dtype=F64)[:-1], b,
        torch.nextafter(b, torch.zeros_like(b)), torch.nextafter(b, torch.ones_like(b)),
        torch.tensor([ONE_MINUS], dtype=F64),
    ])
    return torch.sort(probes).values


MONOTONE_MAPS = ["gradient", "sun", "pole-top", "hot-pixel", "zero-rows"]


@pytest.mark.parametrize("name", MONOTONE_MAPS)
def test_env_theta_non_decreasing_in_u0(name: str) -> None:
    env = make_env(name)
    sampler = EnvironmentSampler(env)
    row_mass = (ref_lum(env) * ref_pixel_solid_angle(env.height, env.width)).sum(1)
    u0 = _probe_grid(torch.cumsum(row_mass, 0) / row_mass.sum())
    for u1 in (0.0, 0.37, 1 - 1e-9):
        u = torch.stack([u0, torch.full_like(u0, u1)], 1)
        z = sampler.sample(u, expand(ZUP, u.shape[0])).wi[:, 2]  # identity rotation: z = cos(theta)
        assert bool((z[1:] <= z[:-1]).all()), f"cos(theta) increases somewhere for u1={u1}"
        theta = torch.acos(z)
        assert bool((theta[1:] >= theta[:-1]).all())


@pytest.mark.parametrize("name", MONOTONE_MAPS)
def test_env_phi_non_decreasing_in_u1_within_a_row(name: str) -> None:
    env = make_env(name)
    sampler = EnvironmentSampler(env)
    H, W = env.height, env.width
    mass = ref_lum(env) * ref_pixel_solid_angle(H, W)
    row_cdf = torch.cat([torch.zeros(1, dtype=F64), torch.cumsum(mass.sum(1), 0) / mass.sum()])
    for row in torch.nonzero(mass.sum(1) > 0).flatten().tolist():
        u0 = float((row_cdf[row] + row_cdf[row + 1]) / 2)
        u1 = _probe_grid(torch.cumsum(mass[row], 0) / mass[row].sum(), n=4001)
        u = torch.stack([torch.full_like(u1, u0), u1], 1)
        wi = sampler.sample(u, expand(ZUP, u.shape[0])).wi
        assert bool((env.pixel_index(wi) // W == row).all())
        _, phi = direction_to_spherical(wi)
        # The last column's right edge is phi = 2 pi, which direction_to_spherical wraps to ~0.
        phi = torch.where((phi < 1e-3) & (u1 > 0.5), phi + 2 * math.pi, phi)
        assert bool((phi[1:] >= phi[:-1]).all()), f"phi decreases somewhere in row {row}"


# --------------------------------------------------------------------------------------------
# 6. Sequences


SEQUENCES = {"halton": HaltonSequence, "random": RandomSequence}


@pytest.mark.parametrize("kind", list(SEQUENCES))
def test_sequence_values_in_unit_interval(kind: str) -> None:
    seq = SEQUENCES[kind](3, seed=7)
    points = torch.tensor([0, 1, 2, 17, 1000, 123456, 2**31 - 1], dtype=torch.int64)
    start = torch.tensor([0, 5, 100, 0, 4096, 77, 2**12], dtype=torch.int64)
    u = seq.sample(points, start, 2048)
    assert u.shape == (7, 2048, 3) and u.dtype == F64
    assert bool((u >= 0).all()) and bool((u < 1).all())
    if kind == "random":
        big = seq.sample(points, torch.full((7,), 2**40, dtype=torch.int64), 64)
        assert bool((big >= 0).all()) and bool((big < 1).all())


@pytest.mark.parametrize("kind", list(SEQUENCES))
def test_sequence_deterministic_per_seed_and_differs_across_seeds(kind: str) -> None:
    cls = SEQUENCES[kind]
    points, start = torch.arange(20), torch.arange(20) * 3
    a = cls(2, seed=1).sample(points, start, 256)
    b = cls(2, seed=1).sample(points, start, 256)
    assert torch.equal(a, b)
    # Seeds that differ in any bit (also above the 32nd: 1 + 2^32, 1 + 2^62) differ; random
    # streams of two seeds show no strong correlation (Halton's of one point are the same points
    # shifted: correlated through 2 x 20 shifts, so the bound for independent numbers is kept to
    # the pair it was set for).
    for other in (2, 1 + 2**32, 1 + 2**62, 2**63 - 1):
        c = cls(2, seed=other).sample(points, start, 256)
        assert float((a == c).double().mean()) < 1e-3
        if kind == "random" or other == 2:
            r = torch.corrcoef(torch.stack([a.flatten(), c.flatten()]))[0, 1]
            assert abs(float(r)) < 5 / math.sqrt(a.numel())


@pytest.mark.parametrize("kind", list(SEQUENCES))
def test_sequence_point_results_independent_of_batch(kind: str) -> None:
    seq = SEQUENCES[kind](3, seed=9)
    all10 = seq.sample(torch.arange(10), torch.zeros(10, dtype=torch.int64), 6)
    alone = SEQUENCES[kind](3, seed=9).sample(torch.tensor([5]), torch.tensor([0]), 6)
    assert torch.equal(all10[5], alone[0])
    # Start offsets: columns 3..4 of a count-5 draw are the count-2 draw from start 3.
    pts = torch.tensor([4, 0, 9])
    full = seq.sample(pts, torch.zeros(3, dtype=torch.int64), 5)
    part = seq.sample(pts, torch.full((3,), 3, dtype=torch.int64), 2)
    assert torch.equal(part, full[:, 3:5])
    # Mixed per-point starts, permuted points: each row depends only on (point, start).
    mixed = seq.sample(torch.tensor([3, 9, 1]), torch.tensor([0, 7, 2]), 4)
    for i, (p, s0) in enumerate([(3, 0), (9, 7), (1, 2)]):
        assert torch.equal(mixed[i], seq.sample(torch.tensor([p]), torch.tensor([s0]), 4)[0])
        assert torch.equal(mixed[i], seq.sample(torch.tensor([p]), torch.tensor([0]), s0 + 4)[0, s0:])


RI2 = [0, 1 / 2, 1 / 4, 3 / 4, 1 / 8, 5 / 8, 3 / 8, 7 / 8, 1 / 16]
RI3 = [0, 1 / 3, 2 / 3, 1 / 9, 4 / 9, 7 / 9, 2 / 9, 5 / 9, 8 / 9]
RI5 = [0, 1 / 5, 2 / 5, 3 / 5, 4 / 5, 1 / 25, 6 / 25, 11 / 25, 16 / 25]


def test_halton_unshifted_values_are_radical_inverses() -> None:
    idx = torch.arange(9)
    assert radical_inverse(idx, 2).tolist() == RI2  # exact in binary
    assert torch.allclose(radical_inverse(idx, 3), torch.tensor(RI3, dtype=F64), rtol=0, atol=1e-15)
    # Through the public sampler: index 0 is 0 unshifted, so subtracting the value at index 0
    # (mod 1) undoes the per-point shift.
    seq = HaltonSequence(3, seed=4)
    u = seq.sample(torch.tensor([0, 6, 31]), torch.zeros(3, dtype=torch.int64), 9)
    ref = torch.tensor([RI2, RI3, RI5], dtype=F64).T  # (9, 3)
    d = (u - u[:, :1, :]) - ref
    d = d - torch.round(d)  # circular distance on [0, 1)
    assert float(d.abs().max()) < 1e-12


def test_stream_keys_are_the_tensor_hash_of_their_index() -> None:
    """``stream_key`` hashes in Python integers what ``hash32`` hashes in int64 tensors (seeds
    of any size and sign, every stream and dimension; a seed's bits above the 32nd add a hash of
    their own, so seeds below 2^32 keep the keys of earlier releases), and its known values do
    not move."""
    from torch_affinity.sequences import _MASK32, hash32, stream_key

    gen = torch.Generator().manual_seed(0)
    seeds = torch.randint(-(2**40), 2**40, (300,), generator=gen).tolist() + [0, 1, -1, 2**31 - 1, 2**32 - 1, 2**62]
    for seed in seeds:
        high = int(hash32(torch.tensor((seed >> 32) * 0x27D4EB2F & _MASK32))) if seed >> 32 > 0 else 0
        for stream in range(9):
            for dim in range(3):
                index = (seed * 0x9E3779B1 + stream * 0x85EBCA77 + dim * 0xC2B2AE3D + high) & _MASK32
                assert stream_key(seed, stream, dim) == int(hash32(torch.tensor(index))), (seed, stream, dim)
    assert [stream_key(0, 0, 0), stream_key(1, 0, 1), stream_key(7, 8, 0), stream_key(123456789, 1, 1)] == [0, 789638696, 972738599, 846943751]


def test_halton_per_point_shifts_differ_and_are_uniform() -> None:
    seq = HaltonSequence(2, seed=3)
    P = 4096
    shift = seq.sample(torch.arange(P), torch.zeros(P, dtype=torch.int64), 1)[:, 0, :]  # index 0 = shift
    assert torch.unique(shift[:, 0]).numel() == P and torch.unique(shift[:, 1]).numel() == P
    assert not torch.equal(shift[:, 0], shift[:, 1])
    for d in range(2):
        z = (float(shift[:, d].mean()) - 0.5) / math.sqrt(1 / 12 / P)
        assert abs(z) < 5
    # A fixed Halton index across points is then uniform too (each shifted point is marginally U(0,1)).
    u7 = seq.sample(torch.arange(P), torch.full((P,), 7, dtype=torch.int64), 1)[:, 0, 0]
    assert abs((float(u7.mean()) - 0.5) / math.sqrt(1 / 12 / P)) < 5


def test_random_sequence_uniform_2d_histogram() -> None:
    seq = RandomSequence(3, seed=12)
    u = seq.sample(torch.arange(16), torch.zeros(16, dtype=torch.int64), 16_384).reshape(-1, 3)
    bins = 32
    idx = (u[:, :2] * bins).long()
    counts = torch.bincount(idx[:, 0] * bins + idx[:, 1], minlength=bins * bins).to(F64)
    assert chi2_pvalue(counts, torch.full_like(counts, u.shape[0] / bins**2)) >= CHI2_THRESHOLD


def test_random_sequence_histogram_negative_control() -> None:
    """The same histogram test rejects a slightly non-uniform law (u -> u^1.02)."""
    u = RandomSequence(2, seed=12).sample(torch.arange(16), torch.zeros(16, dtype=torch.int64), 16_384).reshape(-1, 2)
    u = u.clone()
    u[:, 0] = u[:, 0] ** 1.02
    bins = 32
    idx = (u * bins).long()
    counts = torch.bincount(idx[:, 0] * bins + idx[:, 1], minlength=bins * bins).to(F64)
    assert chi2_pvalue(counts, torch.full_like(counts, u.shape[0] / bins**2)) < CHI2_THRESHOLD


def test_random_sequence_moments_and_correlations() -> None:
    seq = RandomSequence(3, seed=13)
    P, C = 64, 4096
    u = seq.sample(torch.arange(P), torch.zeros(P, dtype=torch.int64), C)  # (P, C, 3)
    flat = u.reshape(-1, 3)
    N = flat.shape[0]
    z_mean = (flat.mean(0) - 0.5) / math.sqrt(1 / 12 / N)
    z_var = (flat.var(0) - 1 / 12) / math.sqrt(1 / 180 / N)
    assert float(z_mean.abs().max()) < 5 and float(z_var.abs().max()) < 5
    lim = 5 / math.sqrt(N)
    corr = torch.corrcoef(flat.T)  # between dimensions
    assert float((corr - torch.eye(3, dtype=F64)).abs().max()) < lim
    lag1 = torch.corrcoef(torch.stack([u[:, :-1, 0].flatten(), u[:, 1:, 0].flatten()]))[0, 1]  # consecutive counters
    assert abs(float(lag1)) < lim
    nb = torch.corrcoef(torch.stack([u[:-1, :, 0].flatten(), u[1:, :, 0].flatten()]))[0, 1]  # neighbouring points
    assert abs(float(nb)) < lim
    other = RandomSequence(3, seed=13, stream=1).sample(torch.arange(P), torch.zeros(P, dtype=torch.int64), C)
    st = torch.corrcoef(torch.stack([u[..., 0].flatten(), other[..., 0].flatten()]))[0, 1]  # another stream
    assert abs(float(st)) < lim and not torch.equal(u, other)
    # 32-bit resolution, as documented.
    assert torch.equal(flat * 2.0**32, torch.floor(flat * 2.0**32))


# --------------------------------------------------------------------------------------------
# 7. Weight exactness


def test_cosine_weight_is_exactly_pi() -> None:
    env = make_env("gradient")
    sampler = CosineSampler(env)
    g = torch.Generator().manual_seed(71)
    normals = torch.cat([
        torch.nn.functional.normalize(torch.randn(4096, 3, generator=g, dtype=F64), dim=1),
        torch.tensor([[0, 0, 1.0], [0, 0, -1.0], [1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0], [1e-9, 0, -1.0]], dtype=F64),
    ])
    normals = torch.nn.functional.normalize(normals, dim=1)
    m = normals.shape[0]
    u = torch.rand(m, 2, generator=g, dtype=F64)
    u[-6:] = torch.tensor([[0, 0], [ONE_MINUS, 0.5], [0.5, ONE_MINUS], [ONE_MINUS, ONE_MINUS], [0, 0.25], [ONE_MINUS, 0]], dtype=F64)
    s = sampler.sample(u, normals)
    assert torch.equal(s.weight, torch.full((m,), math.pi, dtype=F64))
    cos = (s.wi * normals).sum(1)
    assert bool((cos > 0).all()) and float((s.wi.norm(dim=1) - 1).abs().max()) < UNIT_TOL
    assert torch.allclose(s.pdf, cos / math.pi, rtol=1e-9, atol=1e-15)
    assert torch.allclose(sampler.pdf(s.wi, normals), s.pdf, rtol=1e-9, atol=1e-15)
    assert torch.equal(s.Le, env.eval(s.wi))


def test_env_weight_on_constant_map_is_cos_over_pdf() -> None:
    env = EnvironmentMap.constant(1.5, 16)
    sampler = EnvironmentSampler(env)
    n = 65_536
    for normal in (ZUP, TILTED, ZDOWN):
        s = sampler.sample(random_u(n, 81), expand(normal, n))
        assert torch.allclose(s.pdf, torch.full((n,), 1 / (4 * math.pi), dtype=F64), rtol=1e-12, atol=0)
        cos = s.wi @ normal
        expected = torch.where(cos > 0, cos / s.pdf, torch.zeros_like(cos))
        assert torch.allclose(s.weight, expected, rtol=1e-12, atol=0)
        assert torch.allclose(s.weight, 4 * math.pi * cos.clamp_min(0), rtol=1e-12, atol=1e-300)
        assert torch.equal(s.weight[cos <= 0], torch.zeros(int((cos <= 0).sum()), dtype=F64))


# --------------------------------------------------------------------------------------------
# Edge cases of the CDF inversion at u -> 1 (once bugs, now regression tests)


def test_env_u1_near_one_stays_in_the_chosen_pixel() -> None:
    env = EnvironmentMap(hot_pixel_map())  # hot pixel (3, 5) of 6 x 16, everything else black
    sampler = EnvironmentSampler(env)
    s = sampler.sample(torch.tensor([[0.5, ONE_MINUS]], dtype=F64), expand(ZUP, 1))
    assert float(s.pdf) > 0 and torch.equal(s.Le[0], torch.tensor([3.0, 2.0, 1.0]))  # the hot pixel was chosen
    assert int(env.pixel_index(s.wi)) == 3 * 16 + 5  # ... but the direction must lie in it
    assert torch.equal(sampler.pdf(s.wi), s.pdf)


def _trailing_black_rows_map() -> torch.Tensor:
    H, W = 25, 50
    th, _ = _centres(H, W)
    rad = _rgb(1 + torch.cos(th)).to(torch.float32)
    rad[12:] = 0  # rows 12..24 black
    return rad


def test_env_u0_near_one_with_trailing_black_rows() -> None:
    env = EnvironmentMap(_trailing_black_rows_map())
    sampler = EnvironmentSampler(env)
    # Row 11 lies just above the horizon (theta 79-86 deg): a +Z normal sees it.
    s = sampler.sample(torch.tensor([[ONE_MINUS, 0.5]], dtype=F64), expand(ZUP, 1))
    assert int(env.pixel_index(s.wi)) // env.width == 11  # the last non-black row
    assert float(s.pdf) > 0 and float(s.weight) > 0


def test_env_u1_near_one_with_trailing_black_pixels() -> None:
    H, W = 4, 18
    _, ph = _centres(H, W)
    L = torch.ones(H, W, dtype=F64)
    L[0] = 1 + 0.5 * torch.cos(ph[0])
    L[0, W // 2:] = 0
    env = EnvironmentMap(_rgb(L, (1.0, 1.0, 1.0)))
    sampler = EnvironmentSampler(env)
    s = sampler.sample(torch.tensor([[0.01, ONE_MINUS]], dtype=F64), expand(ZUP, 1))
    assert int(env.pixel_index(s.wi)) // W == 0  # row 0 was chosen ...
    assert float(s.pdf) > 0 and bool((s.Le > 0).all())  # ... and a non-black pixel in it


def test_bug_float64_map_overflowing_float32() -> None:
    rad = torch.ones(4, 8, 3, dtype=F64)
    rad[1, 2, 0] = 1e39
    try:
        sampler = EnvironmentSampler(EnvironmentMap(rad))
    except ValueError:
        return
    s = sampler.sample(random_u(64, 1), expand(ZUP, 64))
    assert math.isfinite(sampler.total)
    assert bool(torch.isfinite(s.pdf).all()) and bool(torch.isfinite(sampler.pdf(s.wi)).all())


def test_a_mixture_refuses_techniques_it_cannot_combine() -> None:
    one, three = ta.EnvironmentMap.constant(1.0, 8), ta.EnvironmentMap.constant(3.0, 8)
    for mixture in (lambda a, b: ta.MixtureSampler(a, b, 0.5), ta.PowerMISSampler):
        with pytest.raises(ValueError, match="different environment maps"):
            mixture(ta.EnvironmentSampler(one), ta.CosineSampler(three))
        with pytest.raises(ValueError, match="second technique must be a sampler"):
            mixture(ta.EnvironmentSampler(one), None)
        with pytest.raises(ValueError, match="first technique must draw one ray"):
            mixture(ta.PowerMISSampler(ta.EnvironmentSampler(one), ta.CosineSampler(one)), ta.CosineSampler(one))
        with pytest.raises(ValueError, match="different environment maps"):  # (also inside a nested mixture)
            mixture(ta.MixtureSampler(ta.EnvironmentSampler(one), ta.CosineSampler(one)), ta.CosineSampler(three))
        # Two maps of the same light are the same map.
        mixture(ta.EnvironmentSampler(one), ta.CosineSampler(ta.EnvironmentMap.constant(1.0, 8)))


@pytest.mark.parametrize("make", [ta.EnvironmentSampler, ta.CosineSampler, ta.ProductSampler])
def test_a_sampler_needs_an_environment_map(make) -> None:
    with pytest.raises(ValueError, match=f"{make.__name__} needs an EnvironmentMap, got NoneType"):
        make(None)
    with pytest.raises(ValueError, match=r"got Tensor \(wrap the radiance"):
        make(torch.ones(4, 8, 3))
