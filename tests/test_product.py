"""Tests of the product sampler (``ProductSampler``: map radiance times the receiver's cosine,
``torch_affinity/samplers/product.py``), alone and in every composition the engines run.

What is checked, and how:

1. Chi-square goodness of fit of ``sample`` against its own ``pdf`` (i.i.d. numbers from
   :class:`RandomSequence`), for normals at the poles, random, grazing, on octahedral bin corners,
   edges and the outer fold, under a sky with a small bright sun and under a rotated sky. The
   pdf is constant over each map pixel (test 2 checks it), so the expected count of every cell
   of the harness grid (equal in cos(theta) and phi, not aligned with the pixels) is computed
   *exactly* from the pixel pdfs and the exact overlaps of cells and pixels (a midpoint rule
   cannot resolve the sun's edges). Histograms are taken in the map frame. Cells are pooled
   (Mitsuba's scheme, ``chi2_verdict``). Three more chi-square tests per case check that the
   samples' offsets inside their pixels are uniform in (cos(theta), phi), which the harness grid
   cannot resolve. All are Sidak-corrected over ``N_CHI2``.
2. Normalisation by Gauss-Legendre quadrature per map pixel, and a black map (pdf 0 exactly).
3. Support: pdf > 0 wherever ``n . w > 0`` and the luminance is positive (and 0 where it is 0), on
   pixel centres, nudged pixel corners and edge midpoints, and on rings of directions just above
   each normal's horizon; normals random, on bin edges and corners, and grazing.
4. The furnace: bounded weights (``L w <= Z_b``), unbiasedness, and the measured per-sample
   relative variance below :meth:`ProductSampler.variance_bound` (itself below 0.6).
5. Unbiasedness of every composition on closed forms (native engine), z < 4 with a detectable
   bias below 1%.
6. Normals straddling bin edges (1e-9 on either side) under a non-constant map with a closed-form
   irradiance, one z-score per point.
7. The native and the torch engines agree on normals exactly on bin boundaries.

All randomness comes from fixed seeds; the global RNG is never used. Torch runs one intra-op
thread here (restored after the module).
"""

from __future__ import annotations

import functools
import math
import zlib

import numpy as np
import pytest
import torch
import trimesh

import torch_affinity as ta
from conftest import HALF_PLANE_SIZE, half_plane_occluder, pixel_cosine_integral, up_points
from torch_affinity import AffinitySampler, CosineSampler, EnvironmentMap, MixtureSampler, ProductSampler, RandomSequence
from torch_affinity.samplers.product import DEFAULT_BINS, DEFAULT_CELLS, octahedral_bin, octahedral_encode
from torch_affinity.scenes import sky_map
from torch_affinity.testing import assert_chi2, assert_unbiased, chi2_verdict, detectable_relative_bias, sphere_histogram

pytestmark = pytest.mark.usefixtures("one_thread")

F64 = torch.float64
LUM_W = torch.tensor([0.2126, 0.7152, 0.0722], dtype=F64)  # Rec. 709, written out independently
ROT = ta.rotation_to_world("y", 30.0)
UNIT_TOL = 1e-6
# Relative slack of the weight bound L w <= Z_b: the pdf is a product of CDF differences, each
# exact to ~1e-16 of the CDF, i.e. to 1e-16 / width relative (widths of sampled cells >~ 1e-7).
WEIGHT_BOUND_RTOL = 1e-9


def seed_of(*parts) -> int:
    """A fixed seed per test case (stable across runs, unlike ``hash``)."""
    return zlib.crc32("-".join(map(str, parts)).encode()) % 100_000


def unit(v) -> torch.Tensor:
    v = torch.as_tensor(v, dtype=F64)
    return v / v.norm(dim=-1, keepdim=True)


def decode(u, v) -> torch.Tensor:
    """Octahedral (u, v) to unit vectors, written out independently of the library: the square's
    diamond ``|u| + |v| <= 1`` is the upper hemisphere, its four corners fold onto the lower one."""
    u, v = torch.as_tensor(u, dtype=F64).reshape(-1), torch.as_tensor(v, dtype=F64).reshape(-1)
    z = 1.0 - u.abs() - v.abs()
    su, sv = torch.where(u >= 0, 1.0, -1.0).to(F64), torch.where(v >= 0, 1.0, -1.0).to(F64)
    x = torch.where(z < 0, (1.0 - v.abs()) * su, u)
    y = torch.where(z < 0, (1.0 - u.abs()) * sv, v)
    return unit(torch.stack((x, y, z), 1))


def lum(rgb: torch.Tensor) -> torch.Tensor:
    return rgb.to(F64) @ LUM_W


def random_u(n: int, seed: int, points: int = 64) -> torch.Tensor:
    """(n, 2) i.i.d. uniforms from RandomSequence: ``points`` points x n/points counters."""
    assert n % points == 0
    seq = RandomSequence(2, seed)
    return seq.sample(torch.arange(points), torch.zeros(points, dtype=torch.int64), n // points).reshape(-1, 2)


def pixel_grid(H: int, W: int, f: float = 0.5, g: float = 0.5) -> torch.Tensor:
    """(H, W, 3) map-frame directions at offsets (f, g) of every pixel (theta, phi)."""
    th = (torch.arange(H, dtype=F64) + f) * (math.pi / H)
    ph = (torch.arange(W, dtype=F64) + g) * (2 * math.pi / W)
    t, p = th[:, None].expand(H, W), ph[None, :].expand(H, W)
    return torch.stack((torch.sin(t) * torch.cos(p), torch.sin(t) * torch.sin(p), torch.cos(t)), -1)


def cos_edges(H: int) -> torch.Tensor:
    c = torch.cos(torch.arange(H + 1, dtype=F64) * (math.pi / H))
    c[0], c[-1] = 1.0, -1.0
    return c


def pixel_solid_angle(H: int, W: int) -> torch.Tensor:
    """(H, 1) exact solid angle of a pixel of each row."""
    c = cos_edges(H)
    return ((c[:-1] - c[1:]) * (2 * math.pi / W))[:, None]


def pixel_pdf(sampler: ProductSampler, n: torch.Tensor) -> torch.Tensor:
    """(H, W) the sampler's pdf at every pixel centre for the world normal ``n`` (3,)."""
    env = sampler.env
    w = pixel_grid(env.height, env.width).reshape(-1, 3) @ env.to_world.T
    return sampler.pdf(w, n.reshape(1, 3).expand(w.shape[0], 3)).reshape(env.height, env.width)


# --------------------------------------------------------------------------------------------
# Maps


@functools.cache
def sky_env() -> EnvironmentMap:
    """64 x 128 sky, a 2.5-degree sun of 2000 (4 pixels, 87% of a sun-facing point's irradiance)."""
    return EnvironmentMap(sky_map(64))


@functools.cache
def rotated_env() -> EnvironmentMap:
    """96 x 192 sky placed +Y-up and spun 30 degrees: the default 64 x 128 coarse cells hold 1 or
    2 pixel rows and columns (uneven blocks)."""
    return EnvironmentMap(sky_map(96), ROT)


@functools.cache
def constant_env() -> EnvironmentMap:
    """Constant 1.5, 64 x 128 pixels: large enough for the default tables' coarse cells."""
    return EnvironmentMap.constant(1.5, 64)


def masked_sky(rotated: bool = False) -> EnvironmentMap:
    """The sky with a black ground (rows 32..63) and a black wedge (columns 40..55): cells of
    zero mass and luminance edges at the horizon."""
    rad = sky_map(64).clone()
    rad[32:] = 0.0
    rad[:, 40:56] = 0.0
    return EnvironmentMap(rad, ROT if rotated else None)


MASKED = {False: functools.cache(lambda: masked_sky(False)), True: functools.cache(lambda: masked_sky(True))}

# The octant map: L(w) = C_Z [w_z > 0] + C_X [w_x > 0] + C_Y [w_y > 0] (one octant black), edges on
# pixel edges (H even, W a multiple of 4), dyadic values (exact in float32). Each indicator is a
# hemisphere, whose clipped cosine integral is pi (1 + n_i) / 2 (max(0, t) = (t + |t|) / 2, the
# integral of n . w over the half z > 0 is pi n_z, that of |n . w| is half its sphere's 2 pi), so
# E(m) = pi / 2 * sum_i C_i (1 + m_i) for the map-frame normal m: exact for any normal.
C_X, C_Y, C_Z = 1.0, 2.0, 4.0
TINT = (1.0, 0.75, 0.5)
OCTANT_H = 32


@functools.cache
def octant_env() -> EnvironmentMap:
    H, W = OCTANT_H, 2 * OCTANT_H
    d = pixel_grid(H, W)
    L = C_X * (d[..., 0] > 0) + C_Y * (d[..., 1] > 0) + C_Z * (d[..., 2] > 0)
    return EnvironmentMap(L[..., None].to(F64) * torch.tensor(TINT, dtype=F64), ROT)


def octant_irradiance(m: torch.Tensor) -> torch.Tensor:
    """(P,) exact irradiance (red channel, tint 1) for map-frame unit normals ``m`` (P, 3)."""
    return (math.pi / 2) * (C_X * (1 + m[:, 0]) + C_Y * (1 + m[:, 1]) + C_Z * (1 + m[:, 2]))


# --------------------------------------------------------------------------------------------
# Normals (map frame; world normals are ``to_world @ m``)

SUN = unit([0.5, 0.3, 0.8])  # sky_map's sun direction


def grid_edges(bins: int) -> torch.Tensor:
    """(bins + 1,) octahedral bin edges, as the library's tables place them (exact in float64 for
    a power of two; for an odd grid a normal "on" an edge lies in either bin, within rounding)."""
    return torch.linspace(-1.0, 1.0, bins + 1, dtype=F64)


def _tilt_towards(n: torch.Tensor, target: torch.Tensor, deg: float) -> torch.Tensor:
    t = unit(target - (target @ n) * n)
    a = math.radians(deg)
    return unit(n * math.cos(a) + t * math.sin(a))


def chi2_normals(bins: int) -> dict[str, torch.Tensor]:
    """Map-frame normals, those on bin boundaries for a ``bins`` x ``bins`` grid."""
    e = grid_edges(bins)
    g = torch.Generator().manual_seed(7)
    perp = unit(torch.linalg.cross(SUN, torch.tensor([0.0, 0.0, 1.0], dtype=F64)))
    d = e[(3 * bins) // 4]
    return {
        "+z": torch.tensor([0.0, 0.0, 1.0], dtype=F64),
        "-z": torch.tensor([0.0, 0.0, -1.0], dtype=F64),
        "random": unit(torch.randn(3, generator=g, dtype=F64)),
        "grazing-x": unit([1.0, 0.0, 0.02]),
        "grazing-sun": _tilt_towards(perp, -SUN, 1.0),  # the sun's centre 1 degree below the horizon: its disc cut
        "corner": decode(e[(5 * bins) // 8], e[bins // 4])[0],  # four bins meet
        "u-edge": decode(e[(11 * bins) // 16], 0.2)[0],
        "v-edge-lower": decode(0.9, e[(3 * bins) // 16])[0],  # |u| + |v| > 1: a lower-hemisphere bin edge
        "diamond": decode(d, 1.0 - d)[0],  # on the fold z = 0 and on a u edge
        "axis": decode(0.0, 0.3)[0],  # x = 0: inside the middle column of an odd grid, on an edge of an even one
        "fold": decode(1.0, 0.3)[0],  # the square's outer edge: y = 0, z < 0
    }


CHI2_NORMALS = chi2_normals(DEFAULT_BINS)
CHI2_CASES = (
    [("sky", name) for name in CHI2_NORMALS]
    + [("rotated", name) for name in CHI2_NORMALS]
    + [("sky-even", name) for name in ("+z", "corner", "fold", "grazing-sun")]
    + [("sky-coarse", name) for name in ("+z", "corner", "grazing-sun")]
)
CHI2_TABLES = {"sky": (DEFAULT_BINS, DEFAULT_CELLS), "rotated": (DEFAULT_BINS, DEFAULT_CELLS), "sky-even": (16, 32), "sky-coarse": (4, 5)}
SIGNIFICANCE = 0.01
N_CHI2 = 4 * len(CHI2_CASES)  # the Sidak family: every chi-square test of this file (four per case)
CHI2_SAMPLES = 200_000
CHI2_RES = (40, 72)  # cos(theta) rows and phi columns; their edges cut the map's pixels


def chi2_sampler(map_name: str) -> ProductSampler:
    """The default tables on the 64-row sky (one-pixel cells) and on the rotated 96-row sky (cells
    of 1 or 2 pixels); an even grid with 2 x 2-pixel cells; a coarse grid of 13 x 13-pixel cells."""
    env = rotated_env() if map_name == "rotated" else sky_env()
    return ProductSampler(env, *CHI2_TABLES[map_name])


def exact_cell_masses(table: torch.Tensor, rows: int, cols: int) -> torch.Tensor:
    """(rows, cols) probability of every harness cell (``sphere_histogram``'s grid) under the
    piecewise-constant (H, W) solid-angle pdf ``table`` of the map frame: sum over pixels of
    pdf x |cos(theta) overlap| x |phi overlap|, exact."""
    H, W = table.shape
    hc = 1.0 - 2.0 * torch.arange(rows + 1, dtype=F64) / rows  # decreasing
    pc = cos_edges(H)
    a = (torch.minimum(hc[:-1, None], pc[None, :-1]) - torch.maximum(hc[1:, None], pc[None, 1:])).clamp_min(0.0)
    hp = torch.arange(cols + 1, dtype=F64) * (2 * math.pi / cols)
    pp = torch.arange(W + 1, dtype=F64) * (2 * math.pi / W)
    b = (torch.minimum(hp[1:, None], pp[None, 1:]) - torch.maximum(hp[:-1, None], pp[None, :-1])).clamp_min(0.0)
    return a @ table @ b.T


def in_pixel_offsets(env: EnvironmentMap, wi: torch.Tensor) -> torch.Tensor:
    """(N, 2) offsets of world directions in their map pixels: (cos(theta) from the pixel's top
    edge, phi from its left edge), as fractions of the pixel."""
    m = env.to_map(wi)
    pix = env.pixel_index(wi)
    row, col = pix // env.width, pix % env.width
    c = cos_edges(env.height)
    f0 = (c[row] - m[:, 2]) / (c[row] - c[row + 1])
    phi = torch.atan2(m[:, 1], m[:, 0]) % (2 * math.pi)
    f1 = phi * (env.width / (2 * math.pi)) - col
    return torch.stack([f0, f1], 1)


def check_samples(sampler: ProductSampler, s, n: torch.Tensor) -> None:
    """Exactness of one batch of samples about world normals ``n`` (N, 3): unit directions, pdf
    positive and equal to ``pdf`` (but for directions on a pixel edge), the cosine weight, the
    radiance of the pixel, and the bounded weight ``lum(Le) w <= Z_b`` (any map, module docstring)."""
    N = n.shape[0]
    assert bool(torch.isfinite(s.wi).all()) and float((s.wi.norm(dim=1) - 1).abs().max()) < UNIT_TOL
    assert bool(torch.isfinite(s.pdf).all()) and bool((s.pdf > 0).all()), "a sample with pdf 0"
    assert int((s.pdf != sampler.pdf(s.wi, n)).sum()) <= N // 10_000
    assert int((~(s.Le == sampler.env.eval(s.wi)).all(1)).sum()) <= N // 10_000
    cos = (s.wi * n).sum(1)
    assert torch.allclose(s.weight, cos.clamp_min(0) / s.pdf, rtol=1e-12, atol=1e-10)
    Z = sampler.tables.bin_total[sampler.bin(n)]
    excess = float((lum(s.Le) * s.weight / Z).max()) - 1.0
    assert excess <= WEIGHT_BOUND_RTOL, f"a weight exceeds Z_b / L by {excess:.3g} relative"


# --------------------------------------------------------------------------------------------
# 1. Chi-square goodness of fit


@pytest.mark.parametrize("map_name,normal", CHI2_CASES, ids=[f"{a}-{b}" for a, b in CHI2_CASES])
def test_chi2_sample_matches_pdf(map_name: str, normal: str) -> None:
    sampler = chi2_sampler(map_name)
    env = sampler.env
    n = env.to_world @ chi2_normals(sampler.tables.bins)[normal]
    N = CHI2_SAMPLES
    nn = n.reshape(1, 3).expand(N, 3)
    s = sampler.sample(random_u(N, seed_of("chi2", map_name, normal)), nn)
    check_samples(sampler, s, nn)
    observed = sphere_histogram(env.to_map(s.wi), CHI2_RES)
    mass = exact_cell_masses(pixel_pdf(sampler, n), *CHI2_RES)
    integral = float(mass.sum())
    assert abs(integral - 1.0) < 1e-12, integral
    mass = torch.where(mass > 1e-12, mass, 0.0)  # as sphere_expected_counts: numerically zero cells
    result = chi2_verdict(observed, mass * N, integral, significance=SIGNIFICANCE, n_tests=N_CHI2)
    assert_chi2(result)  # includes: no sample in a cell of zero probability
    # Inside its pixel every sample is uniform in (cos(theta), phi), whatever the pixel's
    # probability, so the offsets of all samples in their pixels are uniform on the unit square
    # (what the harness grid, coarser than the pixels, cannot resolve).
    # Three tests: each offset's marginal (16 bins; a uniform-in-theta warp changes the density
    # across a mid-latitude pixel by ~5%) and the joint law (8 x 8: a coupling of the two).
    f = in_pixel_offsets(env, s.wi)
    assert bool(((f > -1e-9) & (f < 1 + 1e-9)).all())
    for bins_0, bins_1 in ((16, 1), (1, 16), (8, 8)):
        i0, i1 = (f[:, 0].clamp(0.0, 1.0 - 1e-12) * bins_0).long(), (f[:, 1].clamp(0.0, 1.0 - 1e-12) * bins_1).long()
        counts = torch.bincount(i0 * bins_1 + i1, minlength=bins_0 * bins_1).to(F64).reshape(bins_0, bins_1)
        verdict = chi2_verdict(counts, torch.full_like(counts, N / (bins_0 * bins_1)), significance=SIGNIFICANCE, n_tests=N_CHI2)
        assert_chi2(verdict)


# --------------------------------------------------------------------------------------------
# 2. Normalisation and the black map


@functools.cache
def integral_normals() -> torch.Tensor:
    g = torch.Generator().manual_seed(21)
    return torch.cat([torch.stack(list(CHI2_NORMALS.values())), unit(torch.randn(8, 3, generator=g, dtype=F64))])


def hot_env() -> EnvironmentMap:
    rad = torch.zeros(32, 64, 3)
    rad[12, 20] = torch.tensor([3.0, 2.0, 1.0])
    return EnvironmentMap(rad)


@pytest.mark.parametrize("map_name", ["sky", "rotated", "octant", "hot-pixel"])
def test_pdf_integrates_to_one(map_name: str) -> None:
    """The pdf is constant over each pixel and integrates to 1 for every normal.

    Quadrature: 3 x 3 Gauss-Legendre points per pixel in (theta, phi) with the weight sin(theta),
    the pdf evaluated at the points themselves (for a normal that sees nothing of the hot pixel,
    Z_b = 0 and the pdf is 0 everywhere). A constant pdf per pixel makes the phi rule exact
    and leaves the error of the 3-point rule for sin(theta) over a row of height h = pi / H,
    h^7 sin(xi) / 2016000, i.e. about h^6 / 2e6 relative (5e-13 for H = 32); the tolerance 1e-10
    covers that and the rounding of a 1e5-term sum."""
    env = {"sky": sky_env, "rotated": rotated_env, "octant": octant_env, "hot-pixel": hot_env}[map_name]()
    sampler = ProductSampler(env)
    H, W, G = env.height, env.width, 3
    x, w = (torch.from_numpy(a) for a in np.polynomial.legendre.leggauss(G))
    th = torch.arange(H, dtype=F64)[:, None] * (math.pi / H) + (x[None, :] + 1) * (math.pi / (2 * H))  # (H, G)
    ph = torch.arange(W, dtype=F64)[:, None] * (2 * math.pi / W) + (x[None, :] + 1) * (math.pi / W)  # (W, G)
    wt = w[None, :] * (math.pi / (2 * H)) * torch.sin(th)
    wp = w[None, :].expand(W, G) * (math.pi / W)
    st, ct = torch.sin(th)[:, :, None, None], torch.cos(th)[:, :, None, None]
    shape = (H, G, W, G)
    d = torch.stack([(st * torch.cos(ph)).expand(shape), (st * torch.sin(ph)).expand(shape), ct.expand(shape)], -1)
    dirs = d.reshape(-1, 3) @ env.to_world.T
    omega = pixel_solid_angle(H, W)
    checked = 0
    for m in integral_normals():
        n = env.to_world @ m
        pdf = sampler.pdf(dirs, n.reshape(1, 3).expand(dirs.shape[0], 3)).reshape(shape)
        centre = pixel_pdf(sampler, n)
        assert torch.equal(pdf, centre[:, None, :, None].expand(shape)), "the pdf varies inside a pixel"
        assert bool((pdf >= 0).all()) and bool(torch.isfinite(pdf).all())
        gl = float(torch.einsum("hg,hgwk,wk->", wt, pdf, wp))
        # A bin of Z_b = 0 (the hot pixel entirely behind every normal of the bin) has pdf 0.
        total = 1.0 if float(sampler.tables.bin_total[sampler.bin(n[None])]) > 0 else 0.0
        assert abs(gl - total) < 1e-10, (m.tolist(), gl)
        assert abs(float((centre * omega).sum()) - total) < 1e-12
        checked += total == 1.0
    assert checked >= len(integral_normals()) // 2


def test_black_map_pdf_zero_and_zero_weight() -> None:
    env = EnvironmentMap(torch.zeros(16, 32, 3))
    sampler = ProductSampler(env)
    assert sampler.total == 0.0 and torch.equal(sampler.tables.bin_total, torch.zeros_like(sampler.tables.bin_total))
    g = torch.Generator().manual_seed(31)
    normals = torch.cat([torch.stack(list(CHI2_NORMALS.values())), unit(torch.randn(16, 3, generator=g, dtype=F64))])
    grid = pixel_grid(64, 128).reshape(-1, 3)
    extra = torch.tensor([[0, 0, 1.0], [0, 0, -1.0], [1.0, 0, 0], [1.0, -1e-17, 0]], dtype=F64)
    dirs = torch.cat([grid, extra])
    N = 4096
    for n in normals:
        assert torch.equal(sampler.pdf(dirs, n.expand(dirs.shape[0], 3)), torch.zeros(dirs.shape[0], dtype=F64))
        s = sampler.sample(random_u(N, 32), n.expand(N, 3))
        assert torch.equal(s.pdf, torch.zeros(N, dtype=F64)) and torch.equal(s.weight, torch.zeros(N, dtype=F64))
        assert torch.equal(s.Le, torch.zeros(N, 3))
        assert bool(torch.isfinite(s.wi).all()) and float((s.wi.norm(dim=1) - 1).abs().max()) < UNIT_TOL
    # A mixture gives the product technique fraction 0; the gather is exactly 0.
    assert MixtureSampler(sampler, CosineSampler(env), 0.5).fraction == 0.0
    pos, nrm = up_points(8)
    r = ta.gather_irradiance(None, pos, nrm, sampler, 64, seed=1)
    assert torch.equal(r.irradiance, torch.zeros(8, 3, dtype=r.irradiance.dtype))


# --------------------------------------------------------------------------------------------
# 3. Support


NUDGE = 1e-6  # of a pixel: corners and edge midpoints moved inside the pixel
OFFSETS = [(0.5, 0.5), (NUDGE, NUDGE), (NUDGE, 1 - NUDGE), (1 - NUDGE, NUDGE), (1 - NUDGE, 1 - NUDGE),
           (NUDGE, 0.5), (1 - NUDGE, 0.5), (0.5, NUDGE), (0.5, 1 - NUDGE)]


def support_normals(bins: int, seed: int) -> torch.Tensor:
    """Map-frame normals: random; on u edges, v edges and corners of the ``bins`` grid; on the
    lines where the octahedral map changes face (the axes u = 0 and v = 0, the diamond
    |u| + |v| = 1, the square's outer edge) and where they meet (+-X, +-Y, +-Z); grazing: nearly -Z
    (the masked map's lit sky only within 1e-2 .. 1e-8 rad of its horizon) and perpendicular to
    the sun (tilted 1e-4 degree away)."""
    g = torch.Generator().manual_seed(seed)
    e = grid_edges(bins)
    k = lambda m: e[torch.randint(0, bins + 1, (m,), generator=g)]  # noqa: E731
    r = lambda m: torch.rand(m, generator=g, dtype=F64) * 2 - 1  # noqa: E731
    psi = torch.rand(8, generator=g, dtype=F64) * 2 * math.pi
    tilt = torch.tensor([1e-2, 1e-4, 1e-6, 1e-8] * 2, dtype=F64)
    down = unit(torch.stack([tilt * torch.cos(psi), tilt * torch.sin(psi), -torch.ones(8, dtype=F64)], 1))
    perp = unit(torch.linalg.cross(SUN.expand(4, 3), unit(torch.randn(4, 3, generator=g, dtype=F64))))
    sun_grazing = torch.stack([_tilt_towards(p, -SUN, 1e-4) for p in perp])
    t = torch.rand(4, generator=g, dtype=F64)
    sign = torch.tensor([1.0, -1.0, 1.0, -1.0], dtype=F64)
    meets = torch.tensor([[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [-1, -1], [1, -1]], dtype=F64)
    return torch.cat([
        unit(torch.randn(16, 3, generator=g, dtype=F64)),
        decode(k(12), r(12)), decode(r(12), k(12)), decode(k(8), k(8)),
        decode(torch.zeros(4, dtype=F64), r(4)), decode(r(4), torch.zeros(4, dtype=F64)),  # the axes
        decode(t * sign, (1 - t) * sign.flip(0)), decode(sign, r(4)),  # the diamond, the outer edge
        decode(meets[:, 0], meets[:, 1]),
        down, perp, sun_grazing,
    ])


SUPPORT_CASES = [(False, DEFAULT_BINS, DEFAULT_CELLS), (True, DEFAULT_BINS, DEFAULT_CELLS), (False, 16, 32), (False, 33, 64), (False, 4, 5)]


@pytest.mark.parametrize("rotated,bins,cells", SUPPORT_CASES, ids=["default", "rotated", "even-16-32", "fine-33-64", "coarse-4-5"])
def test_support_covers_the_integrand(rotated: bool, bins: int, cells: int) -> None:
    env = MASKED[rotated]()
    sampler = ProductSampler(env, bins, cells)
    H, W = env.height, env.width
    m_dirs = torch.stack([pixel_grid(H, W, f, g) for f, g in OFFSETS], 2).reshape(-1, 3)  # (H * W * 9, 3)
    dirs = m_dirs @ env.to_world.T
    pixel_lum = lum(env.radiance).reshape(H, W, 1).expand(H, W, len(OFFSETS)).reshape(-1)  # the intended pixel's
    assert torch.equal(env.pixel_index(dirs), torch.arange(H * W).repeat_interleave(len(OFFSETS)))
    normals = support_normals(bins, seed_of("support", rotated, bins, cells)) @ env.to_world.T
    ring = torch.arange(720, dtype=F64) * (2 * math.pi / 720)
    grazing = torch.tensor([1e-3, 1e-7, 1e-11], dtype=F64)
    checked = near = 0
    for n in normals:
        pdf = sampler.pdf(dirs, n.expand(dirs.shape[0], 3))
        need = ((dirs @ n) > 0) & (pixel_lum > 0)
        bad = need & ~(pdf > 0)
        assert not bool(bad.any()), f"pdf 0 at {int(bad.sum())} directions with n . w > 0 and luminance > 0 (n={n.tolist()})"
        assert bool((pdf[pixel_lum == 0] == 0).all()), "pdf positive on a black pixel"
        # Directions 1e-3 .. 1e-11 rad above the normal's horizon, all around it.
        t1 = unit(torch.linalg.cross(n, torch.tensor([0.6, -0.48, 0.64], dtype=F64)))
        t2 = torch.linalg.cross(n, t1)
        t = torch.cos(ring)[:, None] * t1 + torch.sin(ring)[:, None] * t2
        w = unit((torch.cos(grazing)[:, None, None] * t[None] + torch.sin(grazing)[:, None, None] * n).reshape(-1, 3))
        pw = sampler.pdf(w, n.expand(w.shape[0], 3))
        need_w = ((w @ n) > 0) & (lum(env.eval(w)) > 0)
        assert bool((pw[need_w] > 0).all()), f"pdf 0 just above the horizon of n={n.tolist()}"
        checked += int(need.sum()) + int(need_w.sum())
        near += int((need & ((dirs @ n) < 1e-3)).sum()) + int(need_w.sum())
    assert checked > 500_000 and near > 50_000, (checked, near)  # of which within 1e-3 of a horizon


def test_support_grazing_a_single_hot_pixel() -> None:
    """One lit pixel; normals that see only a corner or an edge midpoint of it, n . w = 1e-2 ..
    1e-13: the pdf there must be positive, and every sample lands in the hot pixel."""
    env = hot_env()
    sampler = ProductSampler(env)
    H, W = env.height, env.width
    hot = 12 * W + 20
    w = torch.stack([pixel_grid(H, W, f, g)[12, 20] for f, g in OFFSETS[1:]])  # (8, 3)
    assert torch.equal(env.pixel_index(w), torch.full((8,), hot))
    gen = torch.Generator().manual_seed(41)
    normals, targets = [], []
    for eps in (1e-2, 1e-5, 1e-9, 1e-13):
        t = torch.randn(8, 16, 3, generator=gen, dtype=F64)
        t = unit(t - (t * w[:, None, :]).sum(2, keepdim=True) * w[:, None, :])
        normals.append(unit(t + eps * w[:, None, :]).reshape(-1, 3))
        targets.append(w[:, None, :].expand(8, 16, 3).reshape(-1, 3))
    n, tw = torch.cat(normals), torch.cat(targets)
    keep = (n * tw).sum(1) > 0
    assert int(keep.sum()) > 0.95 * n.shape[0]
    n, tw = n[keep], tw[keep]
    assert bool((sampler.pdf(tw, n) > 0).all())
    N = n.shape[0] * 64
    nn = n.repeat_interleave(64, 0)
    s = sampler.sample(random_u(N, 42, points=n.shape[0]), nn)
    assert bool((s.pdf > 0).all()) and torch.equal(env.pixel_index(s.wi), torch.full((N,), hot))
    assert torch.equal(s.pdf, sampler.pdf(s.wi, nn))


# --------------------------------------------------------------------------------------------
# 4. The furnace


FURNACE_L = 1.5
E_FURNACE = math.pi * FURNACE_L
# Measured (default tables, 17 x 17 bins, 64 x 128 cells): over all 289 bins the bound Z_b / E - 1
# is 0.193 (the +Z bin) .. 0.470. The per-sample relative variance of the 17 normals below
# (N = 102400) is 0.040 (+Z, bound 0.193) .. 0.167 (u-edge, bound 0.465): 0.21 .. 0.36 of its
# bin's bound; the largest L w / Z_b seen is 1 - 3e-8.
BOUND_MAX = 0.6


def test_furnace_bounded_weights_unbiased_and_variance_below_the_bound() -> None:
    """Constant map, no scene, default tables: Z_b >= E = pi L for every bin and the bound
    Z_b / E - 1 below 0.6; for 17 normals (poles, random, grazing, bin boundaries) every sample's
    L w <= Z_b, the mean unbiased (z < 4, 100 replicates of 1024 samples, a 1% bias detectable),
    the per-sample relative variance below ``variance_bound``; and the gather (native engine) unbiased."""
    env = constant_env()
    sampler = ProductSampler(env)
    t = sampler.tables
    assert (t.bins, t.cell_rows, t.cell_cols) == (DEFAULT_BINS, DEFAULT_CELLS, 2 * DEFAULT_CELLS)  # the default tables
    bound = t.bin_total / E_FURNACE - 1.0
    # Z_b >= E: the lobes bound the cosine of every normal of the bin.
    assert float(bound.min()) > -1e-12 and float(bound.max()) < BOUND_MAX, (float(bound.min()), float(bound.max()))
    g = torch.Generator().manual_seed(51)
    normals = torch.cat([torch.stack(list(CHI2_NORMALS.values())), unit(torch.randn(6, 3, generator=g, dtype=F64))])
    assert torch.allclose(sampler.variance_bound(normals, torch.full((len(normals),), E_FURNACE, dtype=F64)),
                          bound[octahedral_bin(normals, DEFAULT_BINS)], rtol=0, atol=1e-15)
    N, R = 102_400, 100
    for i, n in enumerate(normals):
        nn = n.expand(N, 3)
        s = sampler.sample(random_u(N, seed_of("furnace", i)), nn)
        check_samples(sampler, s, nn)
        x = lum(s.Le) * s.weight
        Z = float(t.bin_total[sampler.bin(n[None])])
        assert float(x.max()) <= Z * (1 + WEIGHT_BOUND_RTOL)
        what = f"furnace, n={[round(v, 3) for v in n.tolist()]}"
        reps = x.reshape(R, N // R).mean(1)
        assert detectable_relative_bias(reps, E_FURNACE) < 0.01, what
        assert_unbiased(reps, E_FURNACE, z_max=4.0, what=what)
        # Per-sample relative variance against the bound, with 4 standard errors of a sample
        # variance (sqrt((m4 - var^2) / N)) as the margin.
        c = x - x.mean()
        var, m4 = float((c * c).mean()), float((c**4).mean())
        se = math.sqrt(max(m4 - var * var, 0.0) / N)
        b = float(sampler.variance_bound(n[None], torch.tensor([E_FURNACE], dtype=F64)))
        assert var / E_FURNACE**2 < b + 4 * se / E_FURNACE**2, (what, var / E_FURNACE**2, b)
        assert b < BOUND_MAX
    # Through the gather (native engine): unbiased per point, at +Z and at a bin corner.
    for name in ("+z", "corner"):
        pos, nrm = up_points(200, tuple(CHI2_NORMALS[name].tolist()))
        r = ta.gather_irradiance(None, pos, nrm, sampler, 256, seed=seed_of("furnace gather", name))
        assert detectable_relative_bias(r.irradiance[:, 0], E_FURNACE) < 0.01
        assert_unbiased(r.irradiance, E_FURNACE, z_max=4.0, what=f"furnace gather, {name}")
        n64 = unit(nrm[:1].to(F64))  # as the gather normalises it
        assert float(r.irradiance.max()) <= float(t.bin_total[sampler.bin(n64)]) * (1 + WEIGHT_BOUND_RTOL)  # a mean of values <= Z_b


# --------------------------------------------------------------------------------------------
# 5. Unbiasedness of every composition on closed forms


R_CAP, D_CAP = 1.0, 1.25  # (R/d)^2 = 0.64: the sphere hides a cone of half-angle 53 degrees


def quad_leak(psi0_deg: float, psi1_deg: float, height: float = 1.0) -> float:
    """Cosine-weighted solid angle of directions that pass *under* the finite quad's far edges
    (as in test_affinity_sampler): elevations below atan(height max(cos psi, |sin psi|) / 100)
    at azimuth psi from the quad's normal-side axis, sin^2(beta0) / 2 per radian."""
    psi = np.radians(np.linspace(psi0_deg, psi1_deg, 200_001))
    t = height * np.maximum(np.abs(np.cos(psi)), np.abs(np.sin(psi))) / HALF_PLANE_SIZE
    f = t * t / (1 + t * t) / 2
    return float(np.sum((f[1:] + f[:-1]) / 2 * np.diff(psi)))


@functools.cache
def closed_form(name: str) -> tuple[ta.Scene | None, EnvironmentMap, float, tuple[float, float, float]]:
    """(scene, map, exact irradiance (red), normal) of a closed-form case."""
    if name == "sphere_cap":
        # A sphere of radius R at height d hides the cone sin(alpha) = R / d around +Z, of
        # cosine-weighted solid angle pi sin^2(alpha): E = pi L (1 - (R / d)^2).
        sphere = trimesh.creation.icosphere(subdivisions=6, radius=R_CAP)
        sphere.apply_translation([0.0, 0.0, D_CAP])
        return ta.Scene.from_trimesh(sphere), constant_env(), E_FURNACE * (1 - (R_CAP / D_CAP) ** 2), (0.0, 0.0, 1.0)
    if name == "half_plane":
        # The half-plane at height 1 over x > 0 blocks the upward directions with cos(phi) > 0
        # (but for the sliver under its far edges): E = L (pi / 2 + leak).
        return ta.Scene.from_trimesh(half_plane_occluder(90.0)), constant_env(), FURNACE_L * (math.pi / 2 + quad_leak(-90.0, 90.0)), (0.0, 0.0, 1.0)
    if name == "octant":
        # No scene, the rotated octant map, a normal on a bin corner (map frame): E = octant_irradiance.
        m = decode(0.25, -0.5)
        env = octant_env()
        return None, env, float(octant_irradiance(m)[0]), tuple((env.to_world @ m[0]).tolist())
    if name == "hot_pixel":
        # A single hot pixel, no occluder, normal +Z: E = L0 * pixel integral (conftest).
        env = EnvironmentMap(ta.scenes.hot_pixel_map(8, 2, 5, 1e3))
        return None, env, 1e3 * pixel_cosine_integral(8, 16, 2), (0.0, 0.0, 1.0)
    raise KeyError(name)


def closed_form_tint(name: str) -> tuple[float, float, float]:
    """The per-channel factor of a case's reference (its map's colour)."""
    return TINT if name == "octant" else (1.0, 1.0, 1.0)


def composition(kind: str, env: EnvironmentMap):
    if kind == "product":
        return ProductSampler(env)
    if kind == "product+cosine":
        return MixtureSampler(ProductSampler(env), CosineSampler(env), 0.5)
    if kind == "efficient(product)":
        return AffinitySampler(ProductSampler(env))
    if kind == "paper(product)":
        return AffinitySampler(ProductSampler(env), rule="paper")
    if kind == "efficient(product+cosine)":
        return AffinitySampler(MixtureSampler(ProductSampler(env), CosineSampler(env), 0.7))
    raise KeyError(kind)


COMPOSITIONS = ["product", "product+cosine", "efficient(product)", "paper(product)", "efficient(product+cosine)"]
CLOSED_FORMS = ["sphere_cap", "half_plane", "octant", "hot_pixel"]
M_UNBIASED = 512
# Points per case, sized so that a 1% bias is detectable (measured standard errors, >= 40% margin;
# Halton numbers: most cases see ~0.1%).
POINTS = {("sphere_cap", "paper(product)"): 800}
MIN_POINTS = 200


@pytest.mark.parametrize("case_name", CLOSED_FORMS)
@pytest.mark.parametrize("kind", COMPOSITIONS)
def test_compositions_unbiased_on_closed_forms(kind: str, case_name: str) -> None:
    """Every composition on the native engine (the default), Halton numbers: z < 4 per case and a
    detectable bias below 1%. The paper rule must really reject behind the black occluders (its
    roulette is exercised); the efficient rule's defaults barely reject on these simple scenes."""
    scene, env, ref, normal = closed_form(case_name)
    pos, nrm = up_points(POINTS.get((case_name, kind), MIN_POINTS), normal)
    r = ta.gather_irradiance(scene, pos, nrm, composition(kind, env), M_UNBIASED, seed=seed_of("composition", kind, case_name))
    assert bool(torch.isfinite(r.irradiance).all()) and bool((r.irradiance >= 0).all())
    assert bool((r.candidates == M_UNBIASED).all()) and bool((r.traced <= r.candidates).all())
    what = f"{kind}, {case_name}"
    assert detectable_relative_bias(r.irradiance[:, 0], ref) < 0.01, what
    assert_unbiased(r.irradiance, ref * torch.tensor(closed_form_tint(case_name), dtype=F64), z_max=4.0, what=what)
    if kind == "paper(product)" and scene is not None:
        assert int(r.traced.sum()) < 0.8 * int(r.candidates.sum()), f"{what}: no real rejection"


# --------------------------------------------------------------------------------------------
# 6. Normals straddling bin edges


STRADDLE = 1e-9


def straddling_pairs(seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(2 K, 3) map-frame normals in pairs (2 i, 2 i + 1) 1e-9 on either side of a line of the
    octahedral square, and (2 K,) the kind of line: 0 an inner u edge of the bins, 1 an inner v
    edge, 2 the square's outer edge (|u| = 1: y = 0, z < 0, where the two sides are the mirrored
    rows v and -v), 3 an axis (u = 0 or v = 0: bin edges of an even grid, inside the middle bins of
    an odd one), 4 the diamond |u| + |v| = 1 (z = 0, across bins)."""
    g = torch.Generator().manual_seed(seed)
    e = grid_edges(DEFAULT_BINS)
    k = lambda m: e[torch.randint(1, DEFAULT_BINS, (m,), generator=g)]  # noqa: E731 (inner edges)
    r = lambda m: torch.rand(m, generator=g, dtype=F64) * 1.98 - 0.99  # noqa: E731
    pm = lambda m: torch.where(torch.rand(m, generator=g) < 0.5, -1.0, 1.0).to(F64)  # noqa: E731
    sides = torch.tensor([-STRADDLE, STRADDLE], dtype=F64)
    twice = lambda x: x.repeat_interleave(2)  # noqa: E731
    across = lambda x: (x[:, None] + sides).reshape(-1)  # noqa: E731
    ue, uv = k(40), r(40)
    ve, vu = k(40), r(40)
    fu, fv = pm(20) * (1 - STRADDLE), torch.rand(20, generator=g, dtype=F64) * 0.98 + 0.01
    au, av = r(10), r(10)  # 5 pairs across u = 0, 5 across v = 0
    dt, ds, dv = torch.rand(10, generator=g, dtype=F64) * 0.98 + 0.01, pm(10), pm(10)  # across |u| + |v| = 1
    u = torch.cat([across(ue), twice(vu), twice(fu), across(torch.zeros(5, dtype=F64)), twice(au[5:]), twice(dt * ds) + sides.repeat(10) * twice(ds)])
    v = torch.cat([twice(uv), across(ve), (fv[:, None] * torch.tensor([1.0, -1.0], dtype=F64)).reshape(-1),
                   twice(av[:5]), across(torch.zeros(5, dtype=F64)), twice((1 - dt) * dv)])
    kind = torch.cat([torch.full((n,), float(i)) for i, n in enumerate((80, 80, 40, 20, 20))]).to(torch.int64)
    return decode(u, v), kind


def test_bin_boundary_stress_against_a_closed_form() -> None:
    """240 points in pairs straddling bin edges (u and v edges, and the outer edge, where the
    neighbours on the sphere are mirrored rows of the square) and the face folds (axes, diamond),
    under the rotated octant map (non-constant, one octant black) whose exact irradiance is known
    for every normal. One z-score per point from its own reported variance (random numbers: an
    honest Monte Carlo variance): every |z| below the Sidak threshold of P tests at 1e-3, the mean
    z within 4 / sqrt(P) of 0, and the pooled relative error at z < 4 with a detectable bias
    below 1%."""
    env = octant_env()
    sampler = ProductSampler(env)
    m, kind = straddling_pairs(61)
    P = m.shape[0]
    n = m @ env.to_world.T
    bins = sampler.bin(n)
    # The construction: each pair of kind 0 to 2 straddles a bin edge, in the two bins adjacent across it.
    N = DEFAULT_BINS
    b0, b1, k2 = bins[0::2], bins[1::2], kind[0::2]
    assert bool(((b1 - b0)[k2 == 0] == 1).all()) and bool(((b1 - b0)[k2 == 1] == N).all())
    assert bool(((b0 % N == b1 % N) & ((b0 // N) + (b1 // N) == N - 1))[k2 == 2].all())
    uu, vv = octahedral_encode(m)
    e = grid_edges(N)
    near = torch.minimum((uu[:, None] - e).abs().amin(1), (vv[:, None] - e).abs().amin(1))
    assert float(near[kind <= 2].max()) < 2 * STRADDLE
    assert float(torch.minimum(uu.abs(), vv.abs())[kind == 3].max()) < 2 * STRADDLE
    assert float((m[kind == 4, 2]).abs().max()) < 2 * STRADDLE and bool(((m[0::2, 2] * m[1::2, 2]) < 0)[k2 == 4].all())
    ref = octant_irradiance(m)
    M = 1024
    r = ta.gather_irradiance(None, torch.zeros(P, 3), n, sampler, M, seed=seed_of("stress"), sequence="random")
    est, var = r.irradiance[:, 0].to(F64), r.variance[:, 0].to(F64)
    assert bool((var > 0).all())
    z = (est - ref) / var.sqrt()
    alpha = 1e-3
    z_max = float(torch.special.ndtri(torch.tensor(1 - (1 - (1 - alpha) ** (1 / P)) / 2, dtype=F64)))  # 4.60 for P = 240
    worst = int(z.abs().argmax())
    assert float(z.abs().max()) < z_max, (worst, float(z[worst]), m[worst].tolist(), float(est[worst]), float(ref[worst]))
    assert abs(float(z.mean())) < 4 / math.sqrt(P), float(z.mean())
    pooled = float((est - ref).sum() / ref.sum())
    pooled_se = float(var.sum().sqrt() / ref.sum())
    assert 4 * pooled_se < 0.01, pooled_se
    assert abs(pooled) < 4 * pooled_se, (pooled, pooled_se)


# --------------------------------------------------------------------------------------------
# 7. Both engines assign the same bins


def test_native_and_torch_engines_agree_on_bin_boundaries() -> None:
    """Normals exactly on bin corners and edges, the axes, the diamond and the outer edge, under
    the rotated octant map with the half-plane occluder: same candidates, traced counts and
    estimates (the bins come from one function, so an engine that rebinned its own way, or
    another normal's rounding, would differ here)."""
    env = octant_env()
    e = grid_edges(DEFAULT_BINS)
    g = torch.Generator().manual_seed(71)
    k = lambda m: e[torch.randint(0, DEFAULT_BINS + 1, (m,), generator=g)]  # noqa: E731
    r = lambda m: torch.rand(m, generator=g, dtype=F64) * 2 - 1  # noqa: E731
    t = torch.rand(8, generator=g, dtype=F64)
    m = torch.cat([decode(k(24), k(24)), decode(k(16), r(16)), decode(r(16), k(16)), decode(torch.zeros(4, dtype=F64), r(4)),
                   decode(t, 1 - t), decode(torch.ones(4, dtype=F64), r(4))])
    n = m @ env.to_world.T
    pos = torch.zeros(n.shape[0], 3)
    scene = ta.Scene.from_trimesh(half_plane_occluder(30.0))
    for kind in ("product", "efficient(product+cosine)"):
        a = ta.gather_irradiance(scene, pos, n, composition(kind, env), 64, seed=7, engine="native")
        b = ta.gather_irradiance(scene, pos, n, composition(kind, env), 64, seed=7, engine="torch")
        assert torch.equal(a.candidates, b.candidates) and torch.equal(a.traced, b.traced), kind
        torch.testing.assert_close(a.irradiance, b.irradiance, rtol=1e-9, atol=0)
        assert 0 < int(a.traced.sum()) < int(a.candidates.sum())
