"""Statistical tests of the adaptive (affinity-map) sampler, run on the native engine.

Every closed form is derived in its builder below. Shading points are identical copies of one
point (the origin, normal +Z unless stated), so the per-point estimates are i.i.d.: each point
gets its own random Halton shift and its own roulette stream, and ``assert_unbiased`` treats the
points as replicates. Every unbiasedness test also asserts that it could see a 1% bias
(``detectable_relative_bias < 0.01``) and, where something is occluded, that the roulette really
rejected candidates (otherwise a roulette bug would go unseen).

Torch runs one intra-op thread here (restored after the module).
"""

from __future__ import annotations

import functools
import math
import zlib
from dataclasses import dataclass

import numpy as np
import pytest
import torch
import trimesh

import torch_affinity as ta
from conftest import HALF_PLANE_SIZE as QUAD_HALF
from conftest import half_plane_occluder, pixel_cosine_integral, up_points
from torch_affinity import affinity_map
from torch_affinity.affinity_map import MIN_AFFINITY
from torch_affinity.samplers.affinity import SAVINGS_CANDIDATES, AffinitySampler, luminance_ratio
from torch_affinity.scenes import ground_plane, hot_pixel_map, one_pixel_sun, open_sky, window_room
from torch_affinity.testing import assert_unbiased, detectable_relative_bias


def gather_adaptive(scene, positions, normals, sampler, rays, tile_points: int | None = None, **kwargs) -> ta.GatherResult:
    """The statistical tests run on the default (native) engine; ``tile_points`` is its group size.
    ``tests/test_engines.py`` checks the torch reference against it."""
    return ta.gather_irradiance(scene, positions, normals, sampler, rays, group_size=tile_points or 128, **kwargs)


# One intra-op thread: on a loaded 2-core machine two OpenMP threads spin-wait for a busy core
# and the same gather runs ~15x slower.
pytestmark = pytest.mark.usefixtures("one_thread")


# ----------------------------------------------------------------------------------------------
# Helpers and closed-form scenes
# ----------------------------------------------------------------------------------------------


def seed_of(*parts) -> int:
    """A fixed seed per test case (stable across runs, unlike ``hash``)."""
    return zlib.crc32("-".join(map(str, parts)).encode()) % 100_000


def quad_leak(psi0_deg: float, psi1_deg: float, height: float = 1.0) -> float:
    """Cosine-weighted solid angle of directions that pass *under* the finite quad's far edges.

    A direction at azimuth ``psi`` from ``m`` and elevation ``beta`` meets the plane at horizontal
    distance ``height cot(beta)`` along ``(cos psi, sin psi)``: inside the quad iff
    ``tan(beta) >= height max(cos psi, |sin psi|) / 100``. The escaping elevations
    ``[0, beta0]`` have cosine-weighted measure ``sin^2(beta0) / 2`` per radian of azimuth.
    (About 1e-4 of pi / 2 for the whole half-plane: included for exactness.)
    """
    psi = np.radians(np.linspace(psi0_deg, psi1_deg, 200_001))
    t = height * np.maximum(np.abs(np.cos(psi)), np.abs(np.sin(psi))) / QUAD_HALF
    f = t * t / (1 + t * t) / 2
    return float(np.sum((f[1:] + f[:-1]) / 2 * np.diff(psi)))


@dataclass
class Case:
    scene: ta.Scene | None
    env: ta.EnvironmentMap
    reference: float
    occluded: bool  # something dark blocks part of what the base samples


R_CAP, D_CAP = 1.0, 1.25  # (R/d)^2 = 0.64: the sphere hides a cone of half-angle 53 degrees
H_HOT, ROW_HOT, COL_HOT, L_HOT = 4, 1, 2, 1e6  # hot pixel: theta 45..90 deg, phi 90..135 deg
VISIBLE_HOT = 0.7


@functools.cache
def cap_sphere() -> trimesh.Trimesh:
    sphere = trimesh.creation.icosphere(subdivisions=6, radius=R_CAP)
    sphere.apply_translation([0.0, 0.0, D_CAP])
    return sphere


@functools.cache
def constant_env(L: float = 1.0) -> ta.EnvironmentMap:
    return ta.EnvironmentMap.constant(L, 16)


@functools.cache
def hot_env() -> ta.EnvironmentMap:
    return ta.EnvironmentMap(hot_pixel_map(H_HOT, ROW_HOT, COL_HOT, L_HOT))


@functools.cache
def case(name: str) -> Case:
    if name == "sphere_cap":
        # A sphere of radius R at height d hides the cone sin(alpha) = R / d around +Z; its
        # cosine-weighted solid angle is pi sin^2(alpha), so E = pi L (1 - (R / d)^2).
        return Case(ta.Scene.from_trimesh(cap_sphere()), constant_env(), math.pi * (1 - (R_CAP / D_CAP) ** 2), True)
    if name == "half_plane":
        # A horizontal half-plane at height 1 covering x > 0 blocks exactly the upward directions
        # with cos(phi) > 0 (but for the horizon sliver under its far edges): half of the
        # hemisphere's cosine-weighted integral pi, so E = L (pi / 2 + leak).
        return Case(ta.Scene.from_trimesh(half_plane_occluder(90.0)), constant_env(), math.pi / 2 + quad_leak(-90.0, 90.0), True)
    if name == "hot_pixel_behind":
        # The occluder's edge cuts the hot pixel's phi range [90, 135] deg at 30% of its width:
        # E = L0 (0.7 * pixel integral + the sliver of the hidden 30% under the quad's far edge).
        W = 2 * H_HOT
        edge = (COL_HOT + 1 - VISIBLE_HOT) * 360.0 / W  # 103.5 deg; m at 13.5 deg
        hidden_psi = (COL_HOT * 360.0 / W - (edge - 90.0), 90.0)  # the hidden part, psi from m
        ref = L_HOT * (VISIBLE_HOT * pixel_cosine_integral(H_HOT, W, ROW_HOT) + quad_leak(*hidden_psi))
        return Case(ta.Scene.from_trimesh([half_plane_occluder(edge), ground_plane()]), hot_env(), ref, True)
    if name == "hot_pixel_in_front":
        # The occluder blocks phi in [-100, 80] deg, the hot pixel is at [90, 135]: unoccluded,
        # E = L0 * pixel integral (the occluder only hides black sky).
        ref = L_HOT * pixel_cosine_integral(H_HOT, 2 * H_HOT, ROW_HOT)
        return Case(ta.Scene.from_trimesh([half_plane_occluder(80.0), ground_plane()]), hot_env(), ref, False)
    if name == "bright_sphere":
        # The sphere of sphere_cap with radiance 5: E = pi L (1 - (R/d)^2) + pi 5 (R/d)^2.
        s2 = (R_CAP / D_CAP) ** 2
        scene = ta.Scene.from_trimesh([cap_sphere()], radiance=np.array([[5.0, 5.0, 5.0]]))
        return Case(scene, constant_env(), math.pi * (1 - s2) + math.pi * 5.0 * s2, False)
    if name == "bright_sphere_and_dark_half_plane":
        # The black half-plane of half_plane (x > 0) and a radiance-5 sphere of radius 0.5 centred
        # at (-1, 0, 1) (entirely at x < 0 and above the horizon, so no ray to it meets the quad).
        # A sphere wholly above the tangent plane has cosine-weighted solid angle
        # pi (r / d)^2 cos(gamma), gamma the angle of its centre from the normal:
        # E = L (pi / 2 + leak) + (5 - L) pi (r / d)^2 cos(gamma).
        r, c = 0.5, np.array([-1.0, 0.0, 1.0])
        sphere = trimesh.creation.icosphere(subdivisions=5, radius=r)
        sphere.apply_translation(c)
        d = float(np.linalg.norm(c))
        ref = math.pi / 2 + quad_leak(-90.0, 90.0) + 4.0 * math.pi * (r / d) ** 2 * (c[2] / d)
        scene = ta.Scene.from_trimesh([half_plane_occluder(90.0), sphere], radiance=np.array([[0.0, 0.0, 0.0], [5.0, 5.0, 5.0]]))
        return Case(scene, constant_env(), ref, True)
    raise KeyError(name)


def make_base(name: str, env: ta.EnvironmentMap):
    if name == "env":
        return ta.EnvironmentSampler(env)
    if name == "cosine":
        return ta.CosineSampler(env)
    if name == "mixture":
        return ta.MixtureSampler(ta.EnvironmentSampler(env), ta.CosineSampler(env), 0.5)
    raise KeyError(name)


BASES = ("env", "cosine", "mixture")
# Coarse cells (and the default light prior), so that the efficient rule rejects a lot within M
# candidates (the default 32 rows reject little on these simple scenes: that has no power).
EFFICIENT = dict(rule="efficient", resolution=8, prior=1.0)
EFFICIENT_ALWAYS = dict(EFFICIENT, adapt="always")  # rejection to the end: no point settles on its savings
PAPER = dict(rule="paper", tol=100.0, prior=0.5, resolution=16, levels=5)  # aggressive
PAPER_DEFAULT = dict(rule="paper")  # tol 1, prior 1


def rule_kwargs(case_name: str, base: str, rule: str) -> dict:
    if rule == "efficient":
        return EFFICIENT_ALWAYS
    if base == "cosine" and case_name.startswith("hot_pixel"):
        # A cosine sampler on a black map with one hot pixel: the aggressive map rejects the
        # black sky down to 1 / (tol h^2) and the coarse pixels around the hot one with it, so
        # the weights of hot rays reach thousands and a 1% bias would take 1e8 candidates to
        # see. The default tolerance still rejects ~75% of the candidates here (black sky).
        return PAPER_DEFAULT
    return PAPER


def gather(case_obj: Case, sampler, P: int, M: int, seed: int, normal=(0.0, 0.0, 1.0), **kw):
    pos, nrm = up_points(P, normal)
    return gather_adaptive(case_obj.scene, pos, nrm, sampler, M, seed=seed, **kw)


SUPPORT_POINTS = 200


def support_counts(
    env: ta.EnvironmentMap, base: str, P: int, M: int, seed: int, normal=(0.0, 0.0, 1.0), sequence: str = "halton"
) -> torch.Tensor:
    """Candidates inside the BSDF support of the first ``min(P, 200)`` points: the base sampler,
    same seed, nothing traced. Candidates are a pure function of (seed, point id, counter), so
    these are exactly the candidates the same points of a larger gather draw."""
    pos, nrm = up_points(min(P, SUPPORT_POINTS), normal)
    return gather_adaptive(None, pos, nrm, make_base(base, env), M, seed=seed, sequence=sequence).traced


def assert_sane(r, M: int | None = None) -> None:
    assert bool(torch.isfinite(r.irradiance).all()), "non-finite irradiance"
    assert bool((r.irradiance >= 0).all()), "negative irradiance"
    assert not bool(torch.isnan(r.variance).any()), "NaN variance"
    assert bool((r.variance >= 0).all()), "negative variance"
    assert bool((r.traced >= 0).all()) and bool((r.traced <= r.candidates).all())
    if M is not None:
        assert bool((r.candidates == M).all())
        assert bool(torch.isfinite(r.variance).all()) or M == 1


# ----------------------------------------------------------------------------------------------
# A. Unbiasedness, candidate budget: every base x both rules x four closed forms
# ----------------------------------------------------------------------------------------------

M_UNBIASED = 1024
CASES = ("sphere_cap", "half_plane", "hot_pixel_behind", "hot_pixel_in_front")
# Points per case, sized so that a 1% bias is detectable (measured standard errors, ~25% margin).
POINTS = {
    ("sphere_cap", "env", "paper"): 1500,
    ("sphere_cap", "cosine", "paper"): 1800,
    ("sphere_cap", "mixture", "paper"): 1900,
    ("hot_pixel_behind", "cosine", "paper"): 3500,
    ("hot_pixel_behind", "mixture", "paper"): 1300,
    ("hot_pixel_behind", "cosine", "efficient"): 500,
    ("hot_pixel_in_front", "cosine", "paper"): 400,
    ("hot_pixel_in_front", "cosine", "efficient"): 400,
}
MIN_POINTS = 200
TRACED_FRACTION_OF = {("hot_pixel_behind", "cosine", "efficient"): 0.99, ("sphere_cap", "env", "efficient"): 0.99}
"""Cases rejecting less. Hot pixel, cosine base: the rays toward the black sky are not traced by
anyone (their value is known to be 0), so what is left are the hot pixel's, each of which would
carry the whole of the light (rho_j is large): the efficient rule rejects them slowly (0.984
traced). Sphere cap, environment base on a constant map: the hidden cells around the zenith hold
the largest cos / p (rho_j up to 3, above BRIGHT_CELL), so their prior is optimistic (0.980
traced: still about 4,000 rejected candidates)."""
MAX_TRACED_FRACTION = {"efficient": 0.95, "paper": 0.8}  # of the candidates inside the support


def matrix_params():
    """(case, base, rule); the cases with more than ~1M candidates are marked slow (each is still
    only 1-3 s and runs by default)."""
    for case_name in CASES:
        for base in BASES:
            for rule in ("efficient", "paper"):
                heavy = POINTS.get((case_name, base, rule), MIN_POINTS) * M_UNBIASED > 1_000_000
                yield pytest.param(case_name, base, rule, marks=[pytest.mark.slow] if heavy else [], id=f"{case_name}-{base}-{rule}")


@pytest.mark.parametrize("case_name,base,rule", list(matrix_params()))
def test_unbiased_with_candidate_budget(case_name: str, base: str, rule: str) -> None:
    c = case(case_name)
    P, M, seed = POINTS.get((case_name, base, rule), MIN_POINTS), M_UNBIASED, seed_of(case_name, base, rule)
    sampler = AffinitySampler(make_base(base, c.env), **rule_kwargs(case_name, base, rule))
    r = gather(c, sampler, P, M, seed)
    assert_sane(r, M)
    what = f"{case_name}, {base} base, {rule} rule"
    assert detectable_relative_bias(r.irradiance[:, 0], c.reference) < 0.01, what
    assert_unbiased(r.irradiance, c.reference, z_max=4.0, what=what)
    support = support_counts(c.env, base, P, M, seed)
    traced = r.traced[: len(support)]
    assert bool((traced <= support).all())
    fraction = traced.sum().item() / support.sum().item()
    if c.occluded:
        limit = TRACED_FRACTION_OF.get((case_name, base, rule), MAX_TRACED_FRACTION[rule])
        assert fraction < limit, f"{what}: traced {fraction:.3f} of the candidates in the support: no real rejection"


def efficient_a(s2: list[float], t: list[float], predicted: list[float], point_t: float, floor: float = 0.01, visible: float = 1.0) -> torch.Tensor:
    """The efficient rule's acceptance of one candidate in each of a dark point's cells (M2 = var = 1,
    prior 1, cost 1.25): cell sums ``s2`` (sum u^2 / a), ``t`` (sum 1 / a), ``predicted``
    (sum u_pred^2 / a, over a point total of 1), the point's ``sum 1 / a`` and its visible share
    of its predicted second moment."""
    from torch_affinity.samplers.affinity import _efficient_acceptance

    n = len(t)
    f64 = dict(dtype=torch.float64)
    zero = torch.zeros(n, dtype=torch.int64)
    return _efficient_acceptance(
        torch.arange(n), zero, torch.ones(n, dtype=torch.int32), torch.ones(1, dtype=torch.int32), torch.tensor(s2, **f64),
        torch.tensor(t, **f64), torch.ones(n, **f64), torch.full((1,), math.sqrt(1.25), **f64), torch.tensor(predicted, **f64),
        torch.ones(1, **f64), torch.full((1,), point_t, **f64), torch.full((1,), visible, **f64), floor, 1.0,
    )


def test_efficient_acceptance_prior_follows_the_predicted_moment_and_guards_a_dominant_cell() -> None:
    """Two cells with the same evidence of darkness (20 rays each, out of 100): the one whose rays
    would carry four times the predicted second moment per candidate keeps a higher acceptance,
    by the square root of its prior's ratio; a cell holding all of the predicted light keeps
    a = 1 however dark it came back (the S^8 guard), while one holding half of it is left to its
    evidence (below 0.25 = 0.5^2, the old guard)."""
    dim, bright = efficient_a([0.0, 0.0], [20.0, 20.0], [0.1, 0.4], 100.0)
    rho_dim, rho_bright = (0.1 * 100 + 1) / 21, (0.4 * 100 + 1) / 21
    assert bright / dim == pytest.approx(math.sqrt(rho_bright / rho_dim), rel=1e-12)
    assert float(dim) == pytest.approx(math.sqrt(1.25 * rho_dim / 21), rel=1e-12)
    whole, half = efficient_a([0.0, 0.0], [100.0, 50.0], [1.0, 0.5], 100.0)
    assert float(whole) == 1.0
    assert float(half) < 0.25 and float(half) == pytest.approx(math.sqrt(1.25 * ((0.5 * 100 + 1) / 51) / 51), rel=1e-12)


def test_efficient_acceptance_prior_turns_optimistic_for_bright_cells() -> None:
    """A point that got back 10% of its predicted second moment: a cell whose rays would carry
    4x its average per candidate (rho = 4) has its prior moved towards fully visible, by
    1 - 1.5 / rho of the way (so a penumbra point keeps tracing a sun it has not seen yet); a cell
    at rho <= 1.5 keeps the point's average visibility (unchanged from visible = 1)."""
    from torch_affinity.samplers.affinity import BRIGHT_CELL

    t, point_t = 20.0, 100.0
    predicted = [(4.0 * (t + 1) - 1) / point_t, (1.2 * (t + 1) - 1) / point_t]  # rho = 4 and 1.2
    bright, dim = efficient_a([0.0, 0.0], [t, t], predicted, point_t, visible=0.1)
    plain_bright, plain_dim = efficient_a([0.0, 0.0], [t, t], predicted, point_t, visible=1.0)
    assert float(dim) == pytest.approx(float(plain_dim), rel=1e-12)
    factor = 1.0 + (1.0 / 0.1 - 1.0) * (1.0 - BRIGHT_CELL / 4.0)
    assert float(bright) == pytest.approx(min(1.0, float(plain_bright) * math.sqrt(factor)), rel=1e-12)
    assert float(bright) > 2.0 * float(plain_bright)


@pytest.mark.parametrize("base", BASES)
@pytest.mark.parametrize("case_name", ["sphere_cap", "hot_pixel_behind"])
def test_default_sampler_unbiased(case_name: str, base: str) -> None:
    """``AffinitySampler(base)`` with every default (efficient rule, 32-row map, round size 16).
    Its rejection is nil or mild at M = 1024 on these simple scenes (a 32 x 64 map, and a hot
    pixel that holds all the predicted light is never rejected much), so rejection is not
    asserted here: the matrix above uses an 8-row map so that it rejects a lot, and
    ``test_fewer_traced_rays_for_the_same_variance`` checks the defaults' rejection in a room."""
    c = case(case_name)
    P, M, seed = MIN_POINTS, M_UNBIASED, seed_of("defaults", case_name, base)
    r = gather(c, AffinitySampler(make_base(base, c.env)), P, M, seed)
    assert_sane(r, M)
    assert detectable_relative_bias(r.irradiance[:, 0], c.reference) < 0.01
    assert_unbiased(r.irradiance, c.reference, z_max=4.0, what=f"defaults, {case_name}, {base}")
    support = support_counts(c.env, base, P, M, seed)
    assert r.traced.sum().item() <= support.sum().item()


# ----------------------------------------------------------------------------------------------
# Ratings above 1 (bright occluders)
# ----------------------------------------------------------------------------------------------


class RecordingRating:
    """The default rating, remembering the largest value it returned."""

    def __init__(self) -> None:
        self.max = 0.0

    def __call__(self, L: torch.Tensor, Le: torch.Tensor) -> torch.Tensor:
        r = luminance_ratio(L, Le)
        if r.numel():
            self.max = max(self.max, float(r.max()))
        return r


@pytest.mark.parametrize("rule", ["efficient", "paper"])
@pytest.mark.parametrize("base", BASES)
@pytest.mark.parametrize("case_name", ["bright_sphere", "bright_sphere_and_dark_half_plane"])
def test_bright_occluder_ratings_above_one_stay_unbiased(case_name: str, base: str, rule: str) -> None:
    c = case(case_name)
    P, M, seed = 300, 512, seed_of("bright", case_name, base, rule)
    rating = RecordingRating()
    kwargs = dict(EFFICIENT) if rule == "efficient" else dict(PAPER, rating=rating)
    r = gather(c, AffinitySampler(make_base(base, c.env), **kwargs), P, M, seed)
    assert_sane(r, M)
    what = f"{case_name}, {base} base, {rule} rule"
    assert detectable_relative_bias(r.irradiance[:, 0], c.reference) < 0.01, what
    assert_unbiased(r.irradiance, c.reference, z_max=4.0, what=what)
    if rule == "paper":
        assert abs(rating.max - 5.0) < 1e-5, f"ratings above 1 never happened ({rating.max})"
    if c.occluded:
        support = support_counts(c.env, base, P, M, seed)
        fraction = r.traced[: len(support)].sum().item() / support.sum().item()
        assert fraction < MAX_TRACED_FRACTION[rule], f"{what}: traced {fraction:.3f}"


# ----------------------------------------------------------------------------------------------
# The 'traced' budget is a biased ratio estimator; the candidate budget is not
# ----------------------------------------------------------------------------------------------


def expected_n_over_t(N: int, q: float, cap: int) -> float:
    """E[N / T] for T the trial of the N-th success of Bernoulli(q) trials (negative binomial).

    (The cap only matters with probability ~ q^N (1 - q)^(cap - N); ignored.)
    """
    return sum(N / t * math.comb(t - 1, N - 1) * q**N * (1 - q) ** (t - N) for t in range(N, cap + 1))


@pytest.mark.parametrize("sequence", ["random", "halton"])
@pytest.mark.parametrize("rule", ["paper_tol0", "efficient"])
def test_traced_budget_is_biased_upward_and_candidate_budget_is_not(rule: str, sequence: str) -> None:
    """EnvironmentSampler on a constant map, normal +Z, no occluder: each candidate is inside the
    support with probability q = 1/2 (rejected outright otherwise) and then has value
    Y = 4 pi L cos(theta), cos(theta) uniform on [0, 1], independent of the count T of candidates
    drawn until N are traced. So E[sum Y / T] = N E[Y | in] E[1 / T] = 2 pi L E[N / T], while
    E = pi L = 2 pi L q: the relative bias is E[N / T] / q - 1 > 0 (Jensen), +12.1% at N = 4.
    With a = 1 ('paper', tol 0) the prediction is exact; the efficient rule is only required to be
    biased upward. The candidate budget with M = N / q = 8 is exactly unbiased on the same setup.

    Random numbers: i.i.d. support indicators, T negative binomial. Halton: dimension 0 (base 2,
    shifted) puts exactly one candidate of every consecutive pair in the upper hemisphere, so
    T is 2N - 1 or 2N with probability 1/2 each (which one depends on the shift modulo 1/2 at a
    scale that leaves the shift modulo 1/8, and with it the supported cosines' sum, uniform):
    E[N / T] = (N / (2N - 1) + 1 / 2) / 2, a +7.1% bias at N = 4.
    """
    L, N, q, P = 1.0, 4, 0.5, 4000
    env = constant_env(L)
    kwargs = dict(rule="paper", tol=0.0) if rule == "paper_tol0" else {}
    pos, nrm = up_points(P)
    sampler = AffinitySampler(ta.EnvironmentSampler(env), **kwargs)
    seed = seed_of("traced", rule, sequence)
    r = gather_adaptive(None, pos, nrm, sampler, N, budget="traced", seed=seed, sequence=sequence)
    assert_sane(r)
    assert bool((r.traced == N).all())
    E = math.pi * L
    est = r.irradiance[:, 0]
    se = est.std().item() / math.sqrt(P)
    z = (est.mean().item() - E) / se
    if sequence == "random":
        n_over_t, mean_t, sd_t = expected_n_over_t(N, q, 64 * N), N / q, math.sqrt(N * (1 - q)) / q
    else:
        n_over_t, mean_t, sd_t = (N / (2 * N - 1) + 0.5) / 2, 2 * N - 0.5, 0.5
    predicted = 2 * math.pi * L * n_over_t
    msg = f"traced budget N={N}: mean {est.mean().item():.5g}, E {E:.5g}, predicted {predicted:.5g}, z {z:+.1f}"
    assert z > 4.0, msg  # one-sided, in the predicted direction
    if rule == "paper_tol0":
        assert abs(r.candidates.double().mean().item() - mean_t) < 4 * sd_t / math.sqrt(P)
        assert abs(est.mean().item() - predicted) < 4 * se, msg
    M = int(N / q)
    c = gather_adaptive(None, pos, nrm, AffinitySampler(ta.EnvironmentSampler(env), **kwargs), M, seed=seed, sequence=sequence)
    assert_sane(c, M)
    assert abs(c.traced.double().mean().item() - N) < 0.1 * N
    assert_unbiased(c.irradiance, E, z_max=4.0, what=f"candidate budget M={M}")


# ----------------------------------------------------------------------------------------------
# Efficiency in an occluded scene
# ----------------------------------------------------------------------------------------------


@functools.cache
def room():
    bs = window_room(points_per_side=10, env_height=32)
    return bs, bs.scene()


@pytest.mark.parametrize("base,rule", [("env", "efficient"), ("mixture", "efficient"), ("env", "paper")])
def test_fewer_traced_rays_for_the_same_variance(base: str, rule: str) -> None:
    """window_room (a closed room lit through one window by a sky with a sun): most candidates
    of the base hit the walls. At the same candidate budget the affinity sampler must trace fewer
    rays, and (default, efficient rule) keep the variance: variance x traced rays (1 / efficiency
    at zero candidate cost) and variance x (0.25 M + traced) must drop. Random numbers, so the
    reported per-point variances are unbiased for both samplers. (Over 8 seeds: efficient rule
    traced 0.74-0.78, variance 0.995-1.03 of the base's.)"""
    bs, scene = room()
    M, seed = 1024, seed_of("efficiency", base, rule)
    kwargs = {} if rule == "efficient" else dict(rule="paper")
    r0 = gather_adaptive(scene, bs.positions, bs.normals, make_base(base, bs.env), M, seed=seed, sequence="random")
    sampler = AffinitySampler(make_base(base, bs.env), **kwargs)
    r = gather_adaptive(scene, bs.positions, bs.normals, sampler, M, seed=seed, sequence="random")
    assert_sane(r, M)
    t0, t = r0.traced.sum().item(), r.traced.sum().item()
    v0, v = r0.variance[:, 0].mean().item(), r.variance[:, 0].mean().item()
    traced_ratio, var_ratio = t / t0, v / v0
    eff_ratio = (v * t) / (v0 * t0)
    cost_ratio = (v * (0.25 * M * len(r.traced) + t)) / (v0 * (0.25 * M * len(r.traced) + t0))
    msg = (
        f"{base} base, {rule} rule: traced ratio {traced_ratio:.3f}, variance ratio {var_ratio:.3f}, "
        f"variance x traced ratio {eff_ratio:.3f}, variance x (0.25 M + traced) ratio {cost_ratio:.3f}"
    )
    if rule == "efficient" and base == "env":
        assert traced_ratio < 0.85, msg
        assert var_ratio < 1.05, msg
        assert eff_ratio < 0.85, msg
        assert cost_ratio < 0.9, msg
    elif rule == "efficient":
        # The mixture's cosine half already avoids much of what the walls hide, and its sun cells
        # hold most of the predicted light, so the efficient rule rejects little: fewer rays for
        # the same variance, by a few percent.
        assert traced_ratio < 1.0, msg
        assert var_ratio < 1.05, msg
        assert eff_ratio < 1.0, msg
        assert cost_ratio < 1.0, msg
    else:
        # The paper's map traces ~12% of the rays, and usually wins ~4x in variance x traced
        # rays; but in about one seed in eight a sun ray accepted at a small affinity multiplies
        # the mean variance by ~10 (docs/design.md, Cost model: weights 1 / a around a bright source), so only
        # the traced count is asserted for it.
        assert traced_ratio < 0.25, msg
    # Both are estimates of the same irradiances: per-point differences average to zero.
    assert_unbiased(r.irradiance[:, 0] - r0.irradiance[:, 0], 0.0, z_max=4.0, what=msg)


# ----------------------------------------------------------------------------------------------
# Extremes
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("base", BASES)
@pytest.mark.parametrize(
    "kwargs",
    [dict(rule="paper", tol=0.0), dict(rule="paper", tol=0.0, prior=0.0, levels=1), dict(rule="efficient", floor=1.0)],
    ids=["paper_tol0", "paper_tol0_prior0", "efficient_floor1"],
)
def test_no_rejection_settings_reproduce_the_base_sampler(base: str, kwargs: dict) -> None:
    """tol = 0 (a_min = 1) or floor = 1: a = 1, every candidate in the support is traced, and the
    numbers are the base sampler's (same directions; only the summation order differs)."""
    c = case("sphere_cap")
    P, M, seed = 150, 256, seed_of("tol0", base)
    pos, nrm = up_points(P)
    r = gather_adaptive(c.scene, pos, nrm, AffinitySampler(make_base(base, c.env), **kwargs), M, seed=seed)
    r0 = gather_adaptive(c.scene, pos, nrm, make_base(base, c.env), M, seed=seed)
    assert_sane(r, M)
    assert torch.equal(r.traced, r0.traced)
    assert torch.equal(r.traced[:SUPPORT_POINTS], support_counts(c.env, base, P, M, seed))
    scale = float(r0.irradiance.abs().max())
    torch.testing.assert_close(r.irradiance, r0.irradiance, rtol=1e-12, atol=1e-12 * scale)
    torch.testing.assert_close(r.variance, r0.variance, rtol=1e-9, atol=1e-12 * scale**2)
    # ... and the plain batched gather's.
    g = ta.gather_irradiance(c.scene, pos, nrm, make_base(base, c.env), M, seed=seed)
    torch.testing.assert_close(r.irradiance, g.irradiance, rtol=1e-12, atol=1e-12 * scale)
    assert torch.equal(r.traced, g.traced)


@pytest.mark.parametrize("base", BASES)
@pytest.mark.parametrize("case_name", ["sphere_cap", "hot_pixel_behind"])
def test_huge_tolerance_stays_finite_and_bounded(case_name: str, base: str) -> None:
    """tol = 1e12: a_min ~ 1e-15 is floored at MIN_AFFINITY, weights reach up to 1e6."""
    c = case(case_name)
    P, M, seed = 200, 256, seed_of("huge tol", case_name, base)
    for prior in (1.0, 0.0):
        r = gather(c, AffinitySampler(make_base(base, c.env), rule="paper", tol=1e12, prior=prior), P, M, seed)
        assert_sane(r, M)
        # A value is at most max(f / p) / MIN_AFFINITY; the mean of M of them at most that / M * M.
        bound = c.reference * 1e3 / MIN_AFFINITY
        assert float(r.irradiance.max()) <= bound
        support = support_counts(c.env, base, P, M, seed)
        # (The cosine sampler's black-sky rays are never traced: its hot pixel's rays are left,
        # 30% of them hidden, of which the map rejects 19%.)
        limit = 0.85 if (case_name, base) == ("hot_pixel_behind", "cosine") else 0.8
        assert r.traced[: len(support)].sum().item() < limit * support.sum().item()


@pytest.mark.parametrize("base", BASES)
@pytest.mark.parametrize("rule", ["efficient", "paper"])
def test_one_pixel_maps_and_one_level(base: str, rule: str) -> None:
    c = case("sphere_cap")
    if rule == "efficient":
        kwargs = dict(rule="efficient", resolution=1)
    else:
        kwargs = dict(rule="paper", tol=100.0, prior=0.5, resolution=1, levels=1)
    P, M, seed = 300, 256, seed_of("res1", base, rule)
    r = gather(c, AffinitySampler(make_base(base, c.env), **kwargs), P, M, seed)
    assert_sane(r, M)
    # Two half-sphere pixels of the paper map hold mixed visibility: a ~ 0.6 for every candidate
    # turns the Halton estimate into a Bernoulli one (a 1% bias would need ~2M candidates).
    assert detectable_relative_bias(r.irradiance[:, 0], c.reference) < (0.01 if rule == "efficient" else 0.05)
    assert_unbiased(r.irradiance, c.reference, z_max=4.0, what=f"resolution 1, {base}, {rule}")
    with pytest.raises(ValueError):
        AffinitySampler(make_base(base, c.env), rule="efficient", levels=3)


@functools.cache
def closed_box() -> ta.Scene:
    return ta.Scene.from_trimesh(trimesh.creation.box(extents=(2.0, 2.0, 2.0)))


@pytest.mark.parametrize("base", BASES)
@pytest.mark.parametrize("rule", ["efficient", "paper"])
def test_all_rays_occluded_gives_exactly_zero(base: str, rule: str) -> None:
    env = constant_env(3.0)
    P, M, seed = 64, 256, seed_of("box", base, rule)
    pos, nrm = up_points(P, (0.3, -0.2, 0.9))
    kwargs = EFFICIENT if rule == "efficient" else PAPER
    r = gather_adaptive(closed_box(), pos, nrm, AffinitySampler(make_base(base, env), **kwargs), M, seed=seed)
    assert torch.equal(r.irradiance, torch.zeros_like(r.irradiance))
    assert torch.equal(r.variance, torch.zeros_like(r.variance))
    assert bool((r.candidates == M).all()) and bool((r.traced > 0).all())
    support = support_counts(env, base, P, M, seed, normal=(0.3, -0.2, 0.9))
    if rule == "paper":  # every rating is 0: the map rejects almost everything after round 1
        assert r.traced[: len(support)].sum().item() < 0.3 * support.sum().item()


@pytest.mark.parametrize("base", BASES)
def test_open_sky_rejects_almost_nothing(base: str) -> None:
    """No occluder above the points: every rating is exactly 1, so the paper map never rejects
    (traced == candidates in the support, exactly, even with the aggressive setting) and the
    estimate equals the base sampler's; the efficient rule rejects little."""
    bs = open_sky(points_per_side=8, env_height=32)
    scene = bs.scene()
    M, seed = 256, seed_of("open sky", base)
    r0 = gather_adaptive(scene, bs.positions, bs.normals, make_base(base, bs.env), M, seed=seed)
    r = gather_adaptive(scene, bs.positions, bs.normals, AffinitySampler(make_base(base, bs.env), **PAPER), M, seed=seed)
    assert_sane(r, M)
    assert torch.equal(r.traced, r0.traced)
    torch.testing.assert_close(r.irradiance, r0.irradiance, rtol=1e-12, atol=0)
    # The efficient rule's points see no dimmed ray in their first round and settle (adapt="auto"):
    # a = 1 throughout, exactly the base's rays and estimate; adapting to the end rejects a little.
    e = gather_adaptive(scene, bs.positions, bs.normals, AffinitySampler(make_base(base, bs.env)), M, seed=seed)
    assert_sane(e, M)
    assert torch.equal(e.traced, r0.traced)
    torch.testing.assert_close(e.irradiance, r0.irradiance, rtol=1e-12, atol=0)
    always = gather_adaptive(scene, bs.positions, bs.normals, AffinitySampler(make_base(base, bs.env), adapt="always"), M, seed=seed)
    assert_sane(always, M)
    fraction = always.traced.sum().item() / r0.traced.sum().item()
    assert 0.9 < fraction, f"efficient rule traced {fraction:.3f} of the candidates in the support under an open sky"
    assert_unbiased(always.irradiance[:, 0] - r0.irradiance[:, 0], 0.0, z_max=4.0, what="open sky, efficient vs base")


@pytest.mark.parametrize("engine", ["native", "torch"])
def test_settling_is_per_point_and_keeps_adapting_where_occluded(engine: str) -> None:
    """Points above a half-plane occluder (half their sky dimmed) keep adapting and reject; points
    beside it, under an open sky, settle and trace every candidate in the support, in the same gather.
    Settled or not, every estimate is unbiased (z against the exact answers). (A map of 4 rows:
    its dark cells see enough rays to be rejected before ``SAVINGS_CANDIDATES``; at 8 rows they
    do not, and the points settle on their savings, as the next test checks.)"""
    c = case("half_plane")
    P, M, seed = 256, 256, seed_of("settle", engine)
    pos, nrm = up_points(P)
    pos[P // 2:, 2] += 2.0  # above the half-plane (at height 1): nothing occludes them
    sampler = AffinitySampler(ta.EnvironmentSampler(c.env), **dict(EFFICIENT, resolution=4))
    r = gather_adaptive(c.scene, pos, nrm, sampler, M, seed=seed, engine=engine)
    base = gather_adaptive(c.scene, pos, nrm, ta.EnvironmentSampler(c.env), M, seed=seed, engine=engine)
    assert_sane(r, M)
    free = slice(P // 2, P)
    assert torch.equal(r.traced[free], base.traced[free])  # settled: the base's rays
    torch.testing.assert_close(r.irradiance[free], base.irradiance[free], rtol=1e-12, atol=0)
    shaded = slice(0, P // 2)
    assert r.traced[shaded].sum() < MAX_TRACED_FRACTION["efficient"] * base.traced[shaded].sum()  # still adapting: real rejection
    exact = torch.full((P,), math.pi, dtype=torch.float64)
    exact[shaded] = c.reference
    assert_unbiased(r.irradiance[:, 0] - exact, 0.0, z_max=4.0, what=f"settle, {engine}")


def test_points_whose_roulette_saves_little_settle() -> None:
    """Under the half-plane with a constant sky the base's relative variance is low, so in a map
    of 16 rows a dark cell is rejected only after a few rays of its own: by ``SAVINGS_CANDIDATES``
    the rule has rejected under ``MIN_SAVINGS`` of the candidates in expectation. With
    ``adapt="auto"`` every point settles there (a = 1, no map cost) and traces every later
    candidate in the support; ``adapt="always"`` keeps rejecting, slowly. Both unbiased, and the
    native engine makes the same decisions as the torch reference (the same rays and estimates)."""
    c = case("half_plane")
    P, M, seed = 256, 256, seed_of("savings")
    pos, nrm = up_points(P)
    base = gather_adaptive(c.scene, pos, nrm, ta.EnvironmentSampler(c.env), M, seed=seed)
    rejected = {}
    for adapt in ("auto", "always"):
        sampler = AffinitySampler(ta.EnvironmentSampler(c.env), adapt=adapt, **dict(EFFICIENT, resolution=16))
        reference = gather_adaptive(c.scene, pos, nrm, sampler, M, seed=seed, engine="torch")
        settled = sampler.rule.settled.double().mean().item()  # one tile: the rule's state is every point's
        assert settled == (1.0 if adapt == "auto" else 0.0), (adapt, settled)
        r = gather_adaptive(c.scene, pos, nrm, sampler, M, seed=seed)
        assert_sane(r, M)
        assert torch.equal(r.traced, reference.traced), adapt
        torch.testing.assert_close(r.irradiance, reference.irradiance, rtol=1e-12, atol=0)
        assert_unbiased(r.irradiance[:, 0], c.reference, z_max=4.0, what=f"savings, {adapt}")
        rejected[adapt] = (base.traced.sum() - r.traced.sum()).item()
    assert rejected["always"] > 0.005 * base.traced.sum().item()  # the rule does reject, slowly
    assert rejected["auto"] < 0.1 * rejected["always"], rejected


@pytest.mark.parametrize("engine", ["native", "torch"])
def test_points_with_little_occlusion_settle_and_stay_unbiased(engine: str) -> None:
    """A small sphere hides 20% of the environment sampler's candidates in the support: less than
    a candidate costs (0.25 of a ray), so roulette cannot pay for its map and the default points
    settle, tracing (nearly) all of the base's rays, while ``adapt="always"`` rejects. Both stay
    unbiased against E = pi L (1 - (r / d)^2)."""
    share = 0.2  # 1 - cos(alpha) of the hidden cone over the hemisphere's solid angle
    sin2 = 1.0 - (1.0 - share) ** 2
    d = 2.0
    sphere = trimesh.creation.icosphere(subdivisions=6, radius=d * math.sqrt(sin2))
    sphere.apply_translation([0.0, 0.0, d])
    scene, env = ta.Scene.from_trimesh(sphere), constant_env()
    exact = math.pi * (1.0 - sin2)
    P, M, seed = 400, 256, seed_of("little occlusion", engine)
    pos, nrm = up_points(P)
    base = gather_adaptive(scene, pos, nrm, ta.EnvironmentSampler(env), M, seed=seed, engine=engine)
    kw = dict(rule="efficient", resolution=8)
    default = gather_adaptive(scene, pos, nrm, AffinitySampler(ta.EnvironmentSampler(env), **kw), M, seed=seed, engine=engine)
    always = gather_adaptive(scene, pos, nrm, AffinitySampler(ta.EnvironmentSampler(env), adapt="always", **kw), M, seed=seed, engine=engine)
    for r, what in ((default, "default"), (always, "always")):
        assert_sane(r, M)
        assert_unbiased(r.irradiance[:, 0], exact, z_max=4.0, what=f"little occlusion, {what}, {engine}")

    def as_base(r: ta.GatherResult) -> float:
        """Share of the points whose estimate is the base's (a = 1 for every candidate)."""
        same = (r.traced == base.traced) & ((r.irradiance[:, 0] - base.irradiance[:, 0]).abs() <= 1e-12 * base.irradiance[:, 0])
        return same.double().mean().item()

    assert as_base(default) > 0.8  # settled after their first round
    assert as_base(always) < 0.2  # adapting to the end rejects, or weights kept rays by 1 / a


@pytest.mark.parametrize("base", ["env", "mixture"])
@pytest.mark.parametrize("rule", ["efficient", "paper"])
def test_one_pixel_sun_of_1e6_behind_a_sphere(base: str, rule: str) -> None:
    bs = one_pixel_sun(points_per_side=12, env_height=32, value=1e6)
    scene = bs.scene()
    M, seed = 256, seed_of("sun", base, rule)
    kwargs = {} if rule == "efficient" else PAPER
    r0 = gather_adaptive(scene, bs.positions, bs.normals, make_base(base, bs.env), M, seed=seed)
    r = gather_adaptive(scene, bs.positions, bs.normals, AffinitySampler(make_base(base, bs.env), **kwargs), M, seed=seed)
    assert_sane(r, M)
    assert bool(torch.isfinite(r.variance).all())
    lit = r0.irradiance[:, 0] > 0
    assert 0 < int(lit.sum()) < len(lit)  # the points straddle the shadow's edge
    # The affinity sampler traces a subset of the base's candidates (same directions): where
    # none of the base's returned light, none of its can.
    assert bool((r.irradiance[~lit] == 0).all())
    assert_unbiased(r.irradiance[:, 0] - r0.irradiance[:, 0], 0.0, z_max=4.0, what=f"one-pixel sun, {base}, {rule}")
    if rule == "paper":
        assert r.traced.sum().item() < 0.9 * r0.traced.sum().item()


@pytest.mark.parametrize("base", BASES)
@pytest.mark.parametrize("rule", ["efficient", "paper"])
def test_grazing_normals(base: str, rule: str) -> None:
    """Normal (1, 0, 1e-4) normalised, elevation beta = 1e-4 rad. Without occluders E = pi L; on a
    ground plane (lower hemisphere hidden) the sky-view formula gives E = pi L (1 + sin beta) / 2."""
    L = 2.0
    env = constant_env(L)
    normal = (1.0, 0.0, 1e-4)
    beta = math.atan2(1e-4, 1.0)
    P, M, seed = 300, 256, seed_of("grazing", base, rule)
    kwargs = EFFICIENT if rule == "efficient" else PAPER
    pos, nrm = up_points(P, normal)
    free = gather_adaptive(None, pos, nrm, AffinitySampler(make_base(base, env), **kwargs), M, seed=seed)
    assert_sane(free, M)
    assert_unbiased(free.irradiance, math.pi * L, z_max=4.0, what=f"grazing, no occluder, {base}, {rule}")
    ground = ta.Scene.from_trimesh(ground_plane())
    r = gather_adaptive(ground, pos, nrm, AffinitySampler(make_base(base, env), **kwargs), M, seed=seed)
    assert_sane(r, M)
    ref = math.pi * L * (1 + math.sin(beta)) / 2
    assert detectable_relative_bias(r.irradiance[:, 0], ref) < 0.01
    assert_unbiased(r.irradiance, ref, z_max=4.0, what=f"grazing, ground plane, {base}, {rule}")


def zero_rating(L: torch.Tensor, Le: torch.Tensor) -> torch.Tensor:
    return torch.zeros(L.shape[0], dtype=torch.float64)


# Constant acceptance 1/2 destroys the Halton stratification (each candidate becomes a coin flip
# times 2 f / p): these points make a 1% bias detectable.
ZERO_RATING_CASES = [("hot_pixel_behind", "env", 2600), ("sphere_cap", "cosine", 3800)]


@pytest.mark.parametrize("case_name,base,P", ZERO_RATING_CASES)
def test_zero_ratings_with_prior_zero_reject_down_to_a_min(case_name: str, base: str, P: int) -> None:
    """Every rating 0 and prior 0: a_t = 0, so after the first round a = a_min = 1 / (tol h^2)
    everywhere (one level of height 1, tol 2: a = 1/2), an acceptance unrelated to the integrand;
    the estimator must stay unbiased, and the traced count must follow a = 1/2."""
    c = case(case_name)
    M, K, seed = 256, 16, seed_of("zero ratings", case_name, base)
    kwargs = dict(rule="paper", tol=2.0, prior=0.0, resolution=1, levels=1, rating=zero_rating, round_size=K)
    sampler = AffinitySampler(make_base(base, c.env), **kwargs)
    r = gather(c, sampler, P, M, seed)
    assert_sane(r, M)
    assert detectable_relative_bias(r.irradiance[:, 0], c.reference) < 0.01
    assert_unbiased(r.irradiance, c.reference, z_max=4.0, what=f"zero ratings, {case_name}, {base}")
    assert_traced_follows(r, c.env, base, P, M, K, seed, 0.5)


def assert_traced_follows(r, env, base: str, P: int, M: int, K: int, seed: int, a: float) -> None:
    """Traced = every supported candidate of the first round + Binomial(rest, a)."""
    support = support_counts(env, base, P, M, seed)
    first = support_counts(env, base, P, K, seed)  # the first round's candidates, all kept
    n = support.sum().item() - first.sum().item()
    expected = first.sum().item() + a * n
    got = r.traced[: len(support)].sum().item()
    assert abs(got - expected) < 4 * math.sqrt(n * a * (1 - a)) + 1, (got, expected)


def test_zero_ratings_min_affinity_floor_keeps_it_unbiased(monkeypatch) -> None:
    """tol = 1e12 makes a_min ~ 1e-12 on the map's one level: the acceptance is the MIN_AFFINITY
    floor alone. Without a floor the later rounds would be rejected with probability ~1 and the
    estimate would shrink to the first round's share (16 / 256): biased. The real floor (1e-6)
    needs ~1e7 candidates per accepted ray to average out, so for the statistical check the
    floor is raised to 1/2 here (``affinity_map.MIN_AFFINITY`` is read at query time); the real
    floor is checked for its exact value and finiteness in the next test."""
    case_name, base, P = ZERO_RATING_CASES[0]
    c = case(case_name)
    M, K, seed = 256, 16, seed_of("floor", base)
    kwargs = dict(rule="paper", tol=1e12, prior=0.0, resolution=1, levels=1, rating=zero_rating, round_size=K)
    monkeypatch.setattr(affinity_map, "MIN_AFFINITY", 0.5)
    probe = affinity_map.AffinityMap(1, 1, 1, tol=1e12, prior=0.0)
    one, d = torch.zeros(1, dtype=torch.int64), torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    probe.update(one, d, torch.zeros(1, dtype=torch.float64), torch.ones(1, dtype=torch.float64))
    assert float(probe.affinity(one, d)) == 0.5, "AffinityMap no longer reads MIN_AFFINITY at query time: update this test"
    r = gather(c, AffinitySampler(make_base(base, c.env), **kwargs), P, M, seed)
    assert_sane(r, M)
    assert detectable_relative_bias(r.irradiance[:, 0], c.reference) < 0.01
    assert_unbiased(r.irradiance, c.reference, z_max=4.0, what=f"raised floor, {case_name}, {base}")
    assert_traced_follows(r, c.env, base, P, M, K, seed, 0.5)


@pytest.mark.parametrize("base", BASES)
def test_zero_ratings_real_floor_is_finite(base: str) -> None:
    c = case("sphere_cap")
    P, M, K, seed = 100, 256, 16, seed_of("real floor", base)
    kwargs = dict(rule="paper", tol=1e12, prior=0.0, resolution=1, levels=1, rating=zero_rating, round_size=K)
    r = gather(c, AffinitySampler(make_base(base, c.env), **kwargs), P, M, seed)
    assert_sane(r, M)
    # Only the first round is traced (but for ~1e-6 of the rest), with weights up to 1e6.
    first = support_counts(c.env, base, P, K, seed)
    assert first.sum().item() <= r.traced.sum().item() <= first.sum().item() + 2
    assert float(r.irradiance.max()) <= 4 * math.pi * c.env.radiance.max().item() / MIN_AFFINITY


@pytest.mark.parametrize("base", ["env", "mixture"])
@pytest.mark.parametrize("rule", ["efficient", "paper"])
def test_round_sizes(base: str, rule: str) -> None:
    """round_size 1 (the map learns after every candidate) and a round larger than the budget.

    (The aggressive paper setting is unstable with tiny rounds: after one dark ray a whole coarse
    pixel drops to a ~ 1/3, later rays carry weights 1/a into it, and the variance grows ~30x;
    unbiased, but a 1% bias would take millions of candidates to see. The default tolerance is
    used for round size 1.)"""
    c = case("half_plane")
    P, M, seed = 300, 256, seed_of("rounds", base, rule)
    kwargs = dict(EFFICIENT_ALWAYS) if rule == "efficient" else dict(PAPER_DEFAULT)  # (at 8 rows the points would settle on their savings)
    one = gather(c, AffinitySampler(make_base(base, c.env), round_size=1, **kwargs), P, M, seed)
    assert_sane(one, M)
    assert detectable_relative_bias(one.irradiance[:, 0], c.reference) < 0.01
    assert_unbiased(one.irradiance, c.reference, z_max=4.0, what=f"round size 1, {base}, {rule}")
    support = support_counts(c.env, base, P, M, seed)
    limit = 0.97 if rule == "efficient" else MAX_TRACED_FRACTION[rule]
    assert one.traced[: len(support)].sum().item() < limit * support.sum().item()
    # A round larger than the budget: a single round, nothing learnt yet, so a = 1: the base.
    kwargs = dict(EFFICIENT) if rule == "efficient" else dict(PAPER)
    big = gather(c, AffinitySampler(make_base(base, c.env), round_size=10 * M, **kwargs), P, M, seed)
    base_r = gather(c, make_base(base, c.env), P, M, seed)
    assert_sane(big, M)
    assert torch.equal(big.traced, base_r.traced)
    torch.testing.assert_close(big.irradiance, base_r.irradiance, rtol=1e-12, atol=0)


def test_rounds_of_the_savings_count_or_more_still_adapt() -> None:
    """With rounds of :data:`SAVINGS_CANDIDATES` candidates or more, a point's first round is all
    a = 1 (nothing learnt yet): the savings check waits for a second round, drawn with a map,
    instead of settling every point at once. On the window room's floor (its walls black) rounds
    of 64 and 128 reject like rounds of 16 (over a third of the base's rays saved), the engines
    make the same decisions, and the estimate stays unbiased against a 2^20-candidate ``mis``
    reference (64 replicates of one point)."""
    from torch_affinity.scenes import window_room

    built = window_room(points_per_side=2)
    scene, R, M = built.scene(), 64, 512
    pos = torch.tensor([[0.7, -0.4, 0.0]]).expand(R, 3).contiguous()
    nrm = torch.tensor([[0.0, 0.0, 1.0]]).expand(R, 3).contiguous()
    env_s = ta.EnvironmentSampler(built.env)
    mis = ta.MixtureSampler(env_s, ta.CosineSampler(built.env), 0.5)
    ref = ta.gather_irradiance(scene, pos[:1], nrm[:1], mis, 1 << 20, seed=seed_of("big rounds ref")).irradiance[0, 0].item()
    seed = seed_of("big rounds")
    base = gather_adaptive(scene, pos, nrm, env_s, M, seed=seed)
    for round_size in (16, 64, 128):
        sampler = AffinitySampler(env_s, round_size=round_size)
        assert sampler.rule.savings_after == max(SAVINGS_CANDIDATES, 2 * round_size)
        r = gather_adaptive(scene, pos, nrm, sampler, M, seed=seed)
        assert torch.equal(r.traced, gather_adaptive(scene, pos, nrm, sampler, M, seed=seed, engine="torch").traced), round_size
        assert_sane(r, M)
        assert r.traced.sum().item() < 0.65 * base.traced.sum().item(), round_size
        assert_unbiased(r.irradiance[:, 0], ref, z_max=4.0, what=f"rounds of {round_size}")


SEQUENCE_POINTS = {("halton", "efficient"): 200, ("halton", "paper"): 300, ("random", "efficient"): 700, ("random", "paper"): 2000}


@pytest.mark.parametrize("sequence", ["halton", "random"])
@pytest.mark.parametrize("rule", ["efficient", "paper"])
def test_halton_and_random_sequences_both_unbiased(sequence: str, rule: str) -> None:
    """The roulette uniforms come from their own pseudo-random stream, so Halton directions
    (whose consecutive values are strongly dependent) keep the estimator unbiased. (Every base
    with Halton numbers is covered by the matrix above; this pairs them on one setup.)"""
    c = case("hot_pixel_behind")
    P, M, seed = SEQUENCE_POINTS[sequence, rule], 512, seed_of("sequence", sequence, rule)
    kwargs = EFFICIENT_ALWAYS if rule == "efficient" else PAPER
    r = gather(c, AffinitySampler(make_base("env", c.env), **kwargs), P, M, seed, sequence=sequence)
    assert_sane(r, M)
    what = f"{sequence}, {rule}"
    assert detectable_relative_bias(r.irradiance[:, 0], c.reference) < 0.01, what
    assert_unbiased(r.irradiance, c.reference, z_max=4.0, what=what)
    support = support_counts(c.env, "env", P, M, seed, sequence=sequence)
    assert r.traced[: len(support)].sum().item() < MAX_TRACED_FRACTION[rule] * support.sum().item()


@pytest.mark.parametrize("rule", ["efficient", "paper"])
def test_reported_variance_matches_the_spread_across_points(rule: str) -> None:
    """With random numbers the candidates' values are martingale differences around E, so the
    sample variance / M is an unbiased estimate of each estimate's variance, roulette included."""
    c = case("sphere_cap")
    P, M = 3000, 64
    kwargs = dict(rule="efficient", resolution=4) if rule == "efficient" else dict(rule="paper", tol=4.0, prior=0.5, resolution=4, levels=2)
    r = gather(c, AffinitySampler(make_base("env", c.env), round_size=8, **kwargs), P, M, seed_of("variance", rule), sequence="random")
    assert_sane(r, M)
    e = r.irradiance[:, 0]
    empirical = e.var().item()
    reported = r.variance[:, 0].mean().item()
    # Standard error of a sample variance: sqrt((kurtosis - 1) / P) relative.
    centred = e - e.mean()
    kurt = (centred**4).mean().item() / (centred**2).mean().item() ** 2
    assert abs(reported / empirical - 1) < 4 * math.sqrt((kurt - 1) / P), (reported, empirical, kurt)


def test_deterministic_for_a_seed() -> None:
    c = case("half_plane")
    s = lambda: AffinitySampler(make_base("mixture", c.env), **PAPER)  # noqa: E731
    a = gather(c, s(), 50, 128, 3)
    b = gather(c, s(), 50, 128, 3)
    d = gather(c, s(), 50, 128, 4)
    assert torch.equal(a.irradiance, b.irradiance) and torch.equal(a.traced, b.traced)
    assert not torch.equal(a.irradiance, d.irradiance)


# ----------------------------------------------------------------------------------------------
# Bookkeeping: tiles, per-point budgets, caps, parameters
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kwargs", [EFFICIENT, PAPER], ids=["efficient", "paper"])
def test_points_do_not_share_maps(kwargs: dict) -> None:
    """Each point's map and statistics are its own: gathering points one per tile, or mixed with
    others of different normals in one tile, gives the same numbers."""
    c = case("half_plane")
    gen = torch.Generator().manual_seed(11)
    P = 40
    nrm = torch.randn(P, 3, generator=gen)
    nrm[::2] = torch.tensor([0.0, 0.0, 1.0])
    nrm = torch.nn.functional.normalize(nrm, dim=1)
    pos = torch.zeros(P, 3)
    s = lambda: AffinitySampler(make_base("mixture", c.env), **kwargs)  # noqa: E731
    together = gather_adaptive(c.scene, pos, nrm, s(), 128, seed=2)
    alone = gather_adaptive(c.scene, pos, nrm, s(), 128, seed=2, tile_points=1)
    torch.testing.assert_close(together.irradiance, alone.irradiance, rtol=1e-12, atol=0)
    assert torch.equal(together.traced, alone.traced)
    assert together.traced.sum().item() < 0.9 * together.candidates.sum().item()


def test_per_point_candidate_budgets() -> None:
    """A (P,) tensor of candidate budgets, fixed before the gather: each point draws exactly its
    own M_p, and sum Y / M_p stays unbiased."""
    c = case("half_plane")
    P = 600
    gen = torch.Generator().manual_seed(12)
    M = torch.randint(64, 512, (P,), generator=gen)
    pos, nrm = up_points(P)
    for kwargs in (EFFICIENT, PAPER):
        sampler = AffinitySampler(make_base("env", c.env), **kwargs)
        r = gather_adaptive(c.scene, pos, nrm, sampler, M, seed=seed_of("per point", kwargs["rule"]))
        assert_sane(r)
        assert torch.equal(r.candidates, M)
        assert detectable_relative_bias(r.irradiance[:, 0], c.reference) < 0.01
        assert_unbiased(r.irradiance, c.reference, z_max=4.0, what=f"per-point budgets, {kwargs['rule']}")


@pytest.mark.parametrize("kwargs", [EFFICIENT, PAPER], ids=["efficient", "paper"])
def test_traced_budget_stops_at_the_candidate_cap(kwargs: dict) -> None:
    """The traced budget stops at max_candidates, and at 64 N by default, with exact zeros where
    nothing can be seen."""
    P = 16
    pos, nrm = up_points(P)
    # Inside a closed box with a cap below the target: every point stops at the cap.
    sampler = AffinitySampler(make_base("cosine", constant_env()), **kwargs)
    r = gather_adaptive(closed_box(), pos, nrm, sampler, 200, budget="traced", max_candidates=100, seed=3)
    assert bool((r.candidates == 100).all()) and bool((r.traced <= 100).all())
    assert torch.equal(r.irradiance, torch.zeros_like(r.irradiance))
    assert torch.equal(r.variance, torch.zeros_like(r.variance))
    # A map lit only below the horizon: the environment sampler never draws inside the support.
    env = ta.EnvironmentMap(hot_pixel_map(8, 7, 3, 10.0))
    N = 4
    r = gather_adaptive(None, pos, nrm, AffinitySampler(make_base("env", env), **kwargs), N, budget="traced", seed=3)
    assert bool((r.candidates == 64 * N).all()) and bool((r.traced == 0).all())
    assert torch.equal(r.irradiance, torch.zeros_like(r.irradiance))
    assert torch.equal(r.variance, torch.zeros_like(r.variance))


def test_a_single_candidate() -> None:
    c = case("sphere_cap")
    pos, nrm = up_points(32)
    for kwargs in (EFFICIENT, PAPER):
        r = gather_adaptive(c.scene, pos, nrm, AffinitySampler(make_base("env", c.env), **kwargs), 1, seed=1)
        assert bool(torch.isfinite(r.irradiance).all()) and bool((r.irradiance >= 0).all())
        assert bool((r.candidates == 1).all())
        assert bool(torch.isinf(r.variance).all())  # one value: no variance estimate


@pytest.mark.parametrize("value", [-1.0, float("nan"), float("inf")])
def test_bad_ratings_are_refused(value: float) -> None:
    c = case("half_plane")
    pos, nrm = up_points(4)
    rating = lambda L, Le: torch.full((L.shape[0],), value, dtype=torch.float64)  # noqa: E731
    with pytest.raises(ValueError, match="rating"):
        gather_adaptive(c.scene, pos, nrm, AffinitySampler(make_base("env", c.env), rule="paper", rating=rating), 64, seed=1)


@pytest.mark.parametrize(
    "shape_of",
    [lambda L: torch.ones(L.shape[0], 1, dtype=torch.float64), lambda L: True, lambda L: [1.0] * L.shape[0]],
    ids=["(N, 1)", "a bool", "a list"],
)
def test_ratings_of_the_wrong_shape_are_refused(shape_of) -> None:
    c = case("half_plane")
    pos, nrm = up_points(4)
    with pytest.raises(ValueError, match=r"rating must return a \(\d+,\) tensor"):
        gather_adaptive(c.scene, pos, nrm, AffinitySampler(make_base("env", c.env), rule="paper", rating=lambda L, Le: shape_of(L)), 64, seed=1)


@pytest.mark.parametrize(
    "kwargs,message",
    [
        (dict(tol=2.0), "tol applies to the paper rule only"),
        (dict(rating=lambda L, Le: L[:, 0]), "rating applies to the paper rule only"),
        (dict(rule="paper", floor=0.2), "floor applies to the efficient rule only"),
        (dict(rule="paper", candidate_cost=1.0), "candidate_cost applies to the efficient rule only"),
        (dict(rule="paper", rating="luminance"), "rating must be a function"),
    ],
)
def test_an_option_of_the_other_rule_is_refused(kwargs: dict, message: str) -> None:
    # (It would be ignored: the efficient rule has no tolerance or rating, the paper's no floor or cost.)
    with pytest.raises(ValueError, match=message):
        AffinitySampler(make_base("env", constant_env()), **kwargs)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(rule="nope"),
        dict(round_size=0),
        dict(rule="paper", tol=-1.0),
        dict(rule="paper", tol=float("nan")),
        dict(floor=0.0),
        dict(floor=1.5),
        dict(candidate_cost=-0.1),
        dict(prior=0.0),
        dict(levels=2),
    ],
)
def test_bad_parameters_are_refused(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        AffinitySampler(make_base("env", constant_env()), **kwargs).rule.start(1)


def test_bad_budgets_are_refused() -> None:
    c = case("half_plane")
    pos, nrm = up_points(4)
    s = AffinitySampler(make_base("env", c.env))
    with pytest.raises(ValueError):
        gather_adaptive(c.scene, pos, nrm, s, 0)
    with pytest.raises(ValueError):
        gather_adaptive(c.scene, pos, nrm, s, 16, budget="nope")
    with pytest.raises(ValueError):
        gather_adaptive(c.scene, pos, nrm, ta.PowerMISSampler(ta.EnvironmentSampler(c.env), ta.CosineSampler(c.env)), 16, budget="traced")


@pytest.mark.parametrize("budget", ["candidates", "traced"])
def test_public_entry_point_routes_to_the_round_loop(budget: str) -> None:
    """``ta.gather_irradiance`` with an ``AffinitySampler`` is the adaptive gather on both engines."""
    c = case("half_plane")
    pos, nrm = up_points(64)
    s = lambda: ta.AffinitySampler(make_base("mixture", c.env), **PAPER)  # noqa: E731
    a = ta.gather_irradiance(c.scene, pos, nrm, s(), 96, budget=budget, seed=5)
    b = ta.gather_irradiance(c.scene, pos, nrm, s(), 96, budget=budget, seed=5, engine="torch")
    torch.testing.assert_close(a.irradiance, b.irradiance, rtol=1e-9, atol=0)
    assert torch.equal(a.traced, b.traced) and torch.equal(a.candidates, b.candidates)
