"""Example: statistical tests of a sampler and an estimator with :mod:`torch_affinity.testing`.

Copy this file next to your own tests and replace the samplers. Run it with::

    python -m pytest examples/test_my_sampler.py

It shows the three kinds of test described in ``docs/testing.md``:

1. ``test_sampler_follows_its_pdf``: a chi-square goodness-of-fit test that a direction sampler
   draws from the density its ``pdf`` claims (two maps, Sidak-corrected), plus a negative
   control showing that the test has the power to reject a wrong pdf.
2. ``test_gather_is_unbiased_under_a_sphere_cap``: the irradiance estimate of
   :func:`torch_affinity.gather_irradiance` against a closed form, with z-scores from standard
   errors and a check that the test could have seen a 1% bias.
3. ``test_mis_reduces_variance_under_a_sun``: a one-sided variance-ratio test that MIS
   (environment + cosine) has a lower variance than cosine sampling alone on a sun map.

Every test has a fixed seed, so a run is reproducible; the thresholds come from the statistics
(significance levels and z-scores), not from hand-tuned tolerances.
"""

from __future__ import annotations

import math

import pytest
import torch
import trimesh

import torch_affinity as ta
from torch_affinity.testing import (
    assert_chi2,
    assert_unbiased,
    assert_variance_less,
    chi2_sphere_test,
    detectable_relative_bias,
)

F64 = torch.float64
UP = torch.tensor([0.0, 0.0, 1.0], dtype=F64)


# --------------------------------------------------------------------------------------------
# Maps made in the test (no files): radiance evaluated at the pixel centres of a lat-long map.


def pixel_directions(height: int) -> torch.Tensor:
    """(H, 2H, 3) float64 unit directions of the pixel centres (row 0 at +Z, phi from +X to +Y)."""
    theta = (torch.arange(height, dtype=F64) + 0.5) * math.pi / height
    phi = (torch.arange(2 * height, dtype=F64) + 0.5) * math.pi / height
    t, p = torch.meshgrid(theta, phi, indexing="ij")
    return torch.stack((t.sin() * p.cos(), t.sin() * p.sin(), t.cos()), -1)


def lobe_map(height: int = 16) -> ta.EnvironmentMap:
    """A smooth coloured lobe ``0.2 + 5 max(0, d . s)^8`` over a dim constant."""
    s = torch.nn.functional.normalize(torch.tensor([0.4, -0.5, 0.7], dtype=F64), dim=0)
    lobe = (pixel_directions(height) @ s).clamp_min(0.0) ** 8
    rgb = 0.2 + 5.0 * lobe[..., None] * torch.tensor([1.0, 0.8, 0.6], dtype=F64)
    return ta.EnvironmentMap(rgb)


def sun_map(height: int = 32, radius_deg: float = 8.0, sun: float = 200.0, sky: float = 0.5) -> ta.EnvironmentMap:
    """A constant sky and a disc sun 40 degrees from the zenith, ``sun`` times brighter per pixel."""
    s = torch.tensor([math.sin(math.radians(40)), 0.0, math.cos(math.radians(40))], dtype=F64)
    inside = (pixel_directions(height) @ s) > math.cos(math.radians(radius_deg))
    rgb = torch.full((height, 2 * height, 3), sky, dtype=F64)
    rgb[inside] = sun
    return ta.EnvironmentMap(rgb)


def upward_irradiance(env: ta.EnvironmentMap) -> torch.Tensor:
    """(3,) float64 exact irradiance at a point with normal +Z and nothing around it.

    The map is piecewise constant, so ``E = sum_ij L_ij * integral of cos(theta) over pixel ij``,
    and for a pixel of the upper hemisphere that integral is
    ``(2 pi / W) (sin^2 t1 - sin^2 t0) / 2`` (rows ``t0..t1``; with an even height no row
    straddles the horizon). The radiance is the map's *stored* float32 values, not the float64
    values it was built from: the sampler sees the stored ones, and a reference built from the
    others can differ by ~1e-7 relative, which a test with many samples can detect.
    """
    H, W = env.height, env.width
    t = torch.arange(H // 2 + 1, dtype=F64) * math.pi / H
    per_row = (2 * math.pi / W) * (t[1:].sin() ** 2 - t[:-1].sin() ** 2) / 2  # (H/2,)
    return (env.radiance[: H // 2].to(F64) * per_row[:, None, None]).sum((0, 1))


def iid_uniforms(n: int, seed: int, points: int = 64) -> torch.Tensor:
    """(n, 2) float64 i.i.d. uniforms from the counter-based RandomSequence.

    Chi-square assumes independent samples: never feed it Halton (low-discrepancy) points, whose
    histogram is *too* even and gives p-values near 1 that hide errors, or whose structure can
    alias with the grid.
    """
    assert n % points == 0
    seq = ta.RandomSequence(2, seed=seed)
    return seq.sample(torch.arange(points), torch.zeros(points, dtype=torch.int64), n // points).reshape(-1, 2)


# --------------------------------------------------------------------------------------------
# 1. Chi-square: does the sampler draw from its own pdf?

MAPS = {"lobe": lobe_map, "sun": sun_map}
# The number of chi-square tests in this file that must all pass: the Sidak correction keeps the
# probability of a false alarm in the whole family at SIGNIFICANCE.
N_CHI2 = len(MAPS)
SIGNIFICANCE = 0.01
N_SAMPLES = 256_000


def env_chi2(sampler: ta.EnvironmentSampler, pdf, seed: int):
    def sample(n: int) -> torch.Tensor:
        return sampler.sample(iid_uniforms(n, seed), UP.expand(n, 3)).wi

    # quad=16: the map's pdf is piecewise constant on map pixels whose edges (equal in theta) cut
    # the harness cells (equal in cos theta); 16 x 16 midpoint points per cell integrate it finely.
    return chi2_sphere_test(
        sample, pdf, n_samples=N_SAMPLES, res=(32, 64), significance=SIGNIFICANCE, n_tests=N_CHI2, quad=16
    )


@pytest.mark.parametrize("name", list(MAPS))
def test_sampler_follows_its_pdf(name: str) -> None:
    sampler = ta.EnvironmentSampler(MAPS[name]())
    result = env_chi2(sampler, sampler.pdf, seed=10 + list(MAPS).index(name))
    # Fails on p < Sidak threshold, and also on any sample with pdf 0, any sample in a cell of zero
    # expected count, non-unit samples, or a pdf that does not integrate to 1 (within 1e-2, the
    # sharp sun's quadrature error is ~3e-3); the message is followed by the observed / expected /
    # residual tables.
    assert_chi2(result)


def test_chi2_rejects_a_wrong_pdf() -> None:
    """Negative control: the same samples against a slightly different pdf must fail.

    Without such a control a chi-square test that always passes (too few samples, a grid too
    coarse to see the error) looks exactly like a correct sampler.
    """
    sampler = ta.EnvironmentSampler(lobe_map())
    # Claim a lobe that is 10% dimmer (different lobe-to-constant ratio), renormalised.
    dimmer = ta.EnvironmentSampler(ta.EnvironmentMap(0.9 * lobe_map().radiance + 0.02))
    result = env_chi2(sampler, dimmer.pdf, seed=12)
    assert not result.passed, result.message
    assert result.p_value < 1e-6


# --------------------------------------------------------------------------------------------
# 2. Unbiasedness against a closed form


@pytest.fixture(scope="module")
def sphere_cap() -> tuple[ta.Scene, float]:
    """A unit sphere centred 2 above the origin: it hides the cone of half-angle asin(1/2).

    Under a constant map L, a point at the origin with normal +Z receives
    ``E = pi L (1 - sin^2(half-angle)) = pi L (1 - (R / d)^2)``. The icosphere (6 subdivisions)
    is inscribed in the sphere; its silhouette is smaller by < 1e-4 relative, which changes E by
    less than 1e-4 relative, far below what the test can detect (checked below).
    """
    R, d = 1.0, 2.0
    sphere = trimesh.creation.icosphere(subdivisions=6, radius=R)
    sphere.apply_translation([0.0, 0.0, d])
    return ta.Scene.from_trimesh(sphere), 1.0 - (R / d) ** 2


@pytest.mark.parametrize("sampler_name", ["env", "mis"])
def test_gather_is_unbiased_under_a_sphere_cap(sphere_cap, sampler_name: str) -> None:
    scene, visible = sphere_cap
    L = 2.0
    env = ta.EnvironmentMap.constant(L, 32)
    env_sampler = ta.EnvironmentSampler(env)
    sampler = env_sampler if sampler_name == "env" else ta.MixtureSampler(env_sampler, ta.CosineSampler(env), 0.5)
    P = 400  # replicates: every point gets its own independent random numbers
    positions = torch.zeros(P, 3)
    normals = UP.expand(P, 3).clone()
    result = ta.gather_irradiance(scene, positions, normals, sampler, rays=256, seed=7)
    reference = math.pi * L * visible
    # Power first: with these counts a relative bias of 1% would give |z| >= 4.
    assert detectable_relative_bias(result.irradiance, reference, z_max=4.0) < 0.01
    # Then the test: mean over the 400 points, standard error std / sqrt(400), |z| < 4 per channel.
    assert_unbiased(result.irradiance, reference, z_max=4.0, what=f"sphere cap, {sampler_name}")


# --------------------------------------------------------------------------------------------
# 3. Variance reduction


def test_mis_reduces_variance_under_a_sun() -> None:
    """MIS (environment + cosine) against cosine sampling alone, under an 8-degree sun.

    The samples compared are the per-point estimates (each a mean of 256 candidates), one per
    point: independent, and close enough to normal for the normal approximation of the log
    variance ratio. Raw single-ray values would not be (most cosine rays miss the sun, a few hit
    it: a heavy tail), and the approximate F-test would then be anti-conservative.
    ``sequence="random"`` compares the two sampling densities alone, without the stratification
    of the default Halton numbers.
    """
    env = sun_map()
    cosine = ta.CosineSampler(env)
    mis = ta.MixtureSampler(ta.EnvironmentSampler(env), cosine, 0.5)
    P = 1000
    positions = torch.zeros(P, 3)
    normals = UP.expand(P, 3).clone()
    a = ta.gather_irradiance(None, positions, normals, mis, rays=256, seed=1, sequence="random")
    b = ta.gather_irradiance(None, positions, normals, cosine, rays=256, seed=2, sequence="random")
    # A variance comparison means something only between estimators of the same quantity.
    reference = upward_irradiance(env)
    assert_unbiased(a.irradiance, reference, what="MIS under the sun")
    assert_unbiased(b.irradiance, reference, what="cosine under the sun")
    res = assert_variance_less(a.irradiance, b.irradiance, significance=1e-3, what="MIS vs cosine")
    # The result carries the measured ratio per channel: MIS is many times better here.
    assert bool((res.ratio < 0.5).all()), res.ratio
