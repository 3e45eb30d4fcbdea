"""Closed-form checks of the batched gather with every base sampler (furnace, sphere cap, hot pixel)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

import torch_affinity as ta
from conftest import half_plane_occluder, pixel_cosine_integral, up_points
from torch_affinity import validation
from torch_affinity.scenes import ground_plane, hot_pixel_map
from torch_affinity.testing import assert_unbiased, detectable_relative_bias

SAMPLERS = ("env", "cosine", "mis", "product", "product-mis", "mis-power")


def make_sampler(name: str, env: ta.EnvironmentMap):
    from torch_affinity.samplers import make

    return make(name, env)


@pytest.mark.parametrize("sequence", ["halton", "random"])
@pytest.mark.parametrize("name", SAMPLERS)
def test_furnace(name: str, sequence: str) -> None:
    L = 1.75  # exactly representable in the float32 map
    env = ta.EnvironmentMap.constant(L, 16)
    pos, nrm = up_points(512)
    # Tilted normals too: the furnace must not care about orientation.
    nrm[256:] = torch.nn.functional.normalize(torch.tensor([0.3, -0.8, -0.2]), dim=0)
    r = ta.gather_irradiance(None, pos, nrm, make_sampler(name, env), 64, seed=1, sequence=sequence)
    assert torch.isfinite(r.irradiance).all() and torch.isfinite(r.variance).all()
    assert_unbiased(r.irradiance, math.pi * L, z_max=4.0, what=f"furnace {name}")
    if name == "cosine":
        assert torch.equal(r.variance, torch.zeros_like(r.variance))
        assert torch.allclose(r.irradiance, torch.full_like(r.irradiance, math.pi * L), rtol=1e-12, atol=0)


def test_black_map_gives_zero_with_zero_variance() -> None:
    env = ta.EnvironmentMap(torch.zeros(8, 16, 3))
    pos, nrm = up_points(16)
    for name in SAMPLERS:
        r = ta.gather_irradiance(None, pos, nrm, make_sampler(name, env), 32)
        assert torch.equal(r.irradiance, torch.zeros_like(r.irradiance)), name
        assert torch.equal(r.variance, torch.zeros_like(r.variance)), name


@pytest.fixture(scope="module")
def sphere_cap_scene() -> tuple[ta.Scene, float]:
    R, d = 1.0, 2.0
    sphere = trimesh.creation.icosphere(subdivisions=6, radius=R)
    sphere.apply_translation([0.0, 0.0, d])
    return ta.Scene.from_trimesh(sphere), 1.0 - (R / d) ** 2


@pytest.mark.parametrize("name", SAMPLERS)
def test_sphere_cap_occluder(sphere_cap_scene, name: str) -> None:
    scene, visible = sphere_cap_scene
    L = 2.0
    env = ta.EnvironmentMap.constant(L, 32)
    pos, nrm = up_points(400)
    r = ta.gather_irradiance(scene, pos, nrm, make_sampler(name, env), 256, seed=7)
    ref = math.pi * L * visible
    assert detectable_relative_bias(r.irradiance[:, 0], ref) < 0.01
    assert_unbiased(r.irradiance, ref, z_max=4.0, what=f"sphere cap {name}")


def test_variance_estimate_matches_spread_across_points(sphere_cap_scene) -> None:
    """With i.i.d. numbers the reported variance is an unbiased estimate of the estimator's variance."""
    scene, _ = sphere_cap_scene
    env = ta.EnvironmentMap.constant(1.0, 32)
    pos, nrm = up_points(2000)
    r = ta.gather_irradiance(scene, pos, nrm, ta.EnvironmentSampler(env), 64, seed=3, sequence="random")
    empirical = r.irradiance[:, 0].var()
    reported = r.variance[:, 0].mean()
    # Relative standard error of a sample variance over 2000 estimates is about sqrt(2/1999) ~ 3%.
    assert abs(float(reported / empirical) - 1.0) < 4 * math.sqrt(2 / 1999)


H_HOT, W_HOT, ROW, COL = 8, 16, 2, 4  # pixel covers theta 45..67.5 deg, phi 90..112.5 deg


@pytest.mark.parametrize("name", SAMPLERS)
def test_hot_pixel_unoccluded(name: str) -> None:
    L0 = 1e6
    env = ta.EnvironmentMap(hot_pixel_map(H_HOT, ROW, COL, L0))
    pos, nrm = up_points(400)
    r = ta.gather_irradiance(ta.Scene.from_trimesh(ground_plane()), pos, nrm, make_sampler(name, env), 128, seed=11)
    ref = L0 * pixel_cosine_integral(H_HOT, W_HOT, ROW)
    assert torch.isfinite(r.irradiance).all()
    assert_unbiased(r.irradiance, ref, z_max=4.0, what=f"hot pixel {name}")


@pytest.mark.parametrize("name", SAMPLERS)
def test_hot_pixel_half_occluded(name: str) -> None:
    L0 = 1e6
    env = ta.EnvironmentMap(hot_pixel_map(H_HOT, ROW, COL, L0))
    fraction = 0.7  # the occluder's edge cuts the pixel's phi range at 30% of its width
    edge = (COL + 1 - fraction) * 360.0 / W_HOT
    scene = ta.Scene.from_trimesh([half_plane_occluder(edge), ground_plane()])
    pos, nrm = up_points(400)
    r = ta.gather_irradiance(scene, pos, nrm, make_sampler(name, env), 256, seed=5)
    ref = fraction * L0 * pixel_cosine_integral(H_HOT, W_HOT, ROW)
    assert_unbiased(r.irradiance, ref, z_max=4.0, what=f"half-occluded hot pixel {name}")


def test_hot_pixel_fully_occluded_is_exactly_zero() -> None:
    env = ta.EnvironmentMap(hot_pixel_map(H_HOT, ROW, COL, 1e6))
    blocker = ground_plane(size=50.0, z=0.5)  # covers every direction above 1 degree of elevation
    pos, nrm = up_points(64)
    r = ta.gather_irradiance(ta.Scene.from_trimesh(blocker), pos, nrm, ta.EnvironmentSampler(env), 64)
    assert torch.equal(r.irradiance, torch.zeros_like(r.irradiance))
    assert torch.equal(r.variance, torch.zeros_like(r.variance))
    assert bool((r.traced == 64).all())  # every candidate was inside the support and traced


def test_rays_below_the_horizon_are_counted_not_traced() -> None:
    env = ta.EnvironmentMap.constant(1.0, 16)
    pos, nrm = up_points(200)
    r = ta.gather_irradiance(None, pos, nrm, ta.EnvironmentSampler(env), 100, seed=2, sequence="random")
    assert bool((r.candidates == 100).all())
    frac = r.traced.sum().item() / r.candidates.sum().item()
    assert abs(frac - 0.5) < 4 * math.sqrt(0.25 / 20000)


@pytest.mark.parametrize("engine", ["native", "torch"])
@pytest.mark.parametrize("name", ["cosine", "mis", "affinity-cosine"])
def test_rays_toward_black_pixels_are_counted_not_traced_unless_a_mesh_emits(name: str, engine: str) -> None:
    """A ray toward a black pixel carries nothing whatever it hits when no mesh emits: it counts as
    a candidate of value 0 without being traced, so exactly the rays toward the hot pixel are
    traced (counted here from the sampler's own candidates). With an emitting mesh every ray in
    the support is traced (it may hit the emitter). Both estimates stay unbiased."""
    from torch_affinity.samplers import make

    env = ta.EnvironmentMap(hot_pixel_map(H_HOT, ROW, COL, 1e6))
    sampler = ta.AffinitySampler(ta.CosineSampler(env)) if name == "affinity-cosine" else make(name, env)
    base = sampler.base if name == "affinity-cosine" else sampler
    P, M, seed = 300, 256, 11
    pos, nrm = up_points(P)
    u = ta.HaltonSequence(base.dims, seed).sample(torch.arange(P), torch.zeros(P, dtype=torch.int64), M).reshape(-1, base.dims)
    rec = base.sample(u, nrm.to(torch.float64).repeat_interleave(M, 0))
    lit = ((rec.weight > 0) & (rec.Le > 0).any(1)).reshape(P, M).sum(1)
    inside = (rec.weight > 0).reshape(P, M).sum(1)
    assert bool((lit < inside).all())  # most of the support looks at the black sky
    far = trimesh.creation.box(extents=(0.2, 0.2, 0.2), transform=trimesh.transformations.translation_matrix((0.0, 0.0, -5.0)))
    ref = 1e6 * pixel_cosine_integral(H_HOT, W_HOT, ROW)
    dark = ta.gather_irradiance(ta.Scene.from_trimesh([far]), pos, nrm, sampler, M, seed=seed, engine=engine)
    if name == "affinity-cosine":
        assert bool((dark.traced <= lit).all())
    else:
        assert torch.equal(dark.traced, lit)
    emitting = ta.Scene.from_trimesh([far], radiance=np.array([[1.0, 1.0, 1.0]]))  # below the horizon: never hit
    bright = ta.gather_irradiance(emitting, pos, nrm, sampler, M, seed=seed, engine=engine)
    if name != "affinity-cosine":
        assert torch.equal(bright.traced, inside)
        torch.testing.assert_close(bright.irradiance, dark.irradiance, rtol=1e-12, atol=0)  # the same values, more rays
    for r in (dark, bright):
        assert_unbiased(r.irradiance, ref, z_max=4.0, what=f"black sky, {name}, {engine}")


class TestShadowEdge:
    """Points across a sphere's shadow edge on a 200-unit ground plane, lit by one hot pixel."""

    H, W, row, col = 32, 64, 8, 5

    def setup_method(self) -> None:
        t = (self.row + 0.5) * math.pi / self.H
        p = (self.col + 0.5) * 2 * math.pi / self.W
        self.sun = np.array([math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)])
        sphere = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
        sphere.apply_translation([0.0, 0.0, 2.0])
        self.scene = ta.Scene.from_trimesh([sphere, ground_plane(200.0)])
        self.env = ta.EnvironmentMap(hot_pixel_map(self.H, self.row, self.col, 1e6))
        centre = -2.0 * self.sun[:2] / self.sun[2]  # the shadow centre on the ground
        side = np.array([-self.sun[1], self.sun[0]]) / np.linalg.norm(self.sun[:2])
        s = np.linspace(0.0, 2.0, 101)  # from the shadow's centre to well outside it, sideways
        xy = centre[None] + s[:, None] * side[None]
        self.pos = torch.tensor(np.c_[xy, np.zeros(len(s))], dtype=torch.float32)
        self.nrm = torch.tensor(np.tile([0.0, 0.0, 1.0], (len(s), 1)), dtype=torch.float32)
        self.E0 = 1e6 * self._pixel_cos_integral()

    def _pixel_cos_integral(self) -> float:
        return pixel_cosine_integral(self.H, self.W, self.row)

    def gather(self, eps: float) -> torch.Tensor:
        r = ta.gather_irradiance(self.scene, self.pos, self.nrm, ta.EnvironmentSampler(self.env), 64, seed=9, ray_epsilon=eps)
        return r.irradiance[:, 0]

    def test_no_self_occlusion_and_no_leaks(self) -> None:
        E = self.gather(1e-4)
        assert float(E[0]) == 0.0  # centre of the umbra: no light leaks through the sphere
        assert float(E[-1]) > 0.0
        # Well outside the shadow every ray escapes: the ground must not shadow itself.
        torch.testing.assert_close(E[-20:], torch.full((20,), self.E0, dtype=torch.float64), rtol=1e-2, atol=0)
        assert bool((E >= 0).all()) and bool(torch.isfinite(E).all())

    def test_offset_a_decade_smaller_and_larger_agree(self) -> None:
        base, small, large = self.gather(1e-4), self.gather(1e-5), self.gather(1e-3)
        # Same numbers, same directions: only rays grazing the silhouette could flip.
        assert float((small - base).abs().max()) <= 2 * self.E0 / 64
        assert float((large - base).abs().max()) <= 2 * self.E0 / 64
        assert float((small - base).abs().sum()) <= 2 * self.E0 / 64

    def test_far_from_origin(self) -> None:
        """A lit point 90 units out on the plane: the coordinate-relative offset still avoids self-hits."""
        pos = torch.tensor([[90.0, -70.0, 0.0]])
        r = ta.gather_irradiance(self.scene, pos, self.nrm[:1], ta.EnvironmentSampler(self.env), 256, seed=1)
        torch.testing.assert_close(r.irradiance[0, 0], torch.tensor(self.E0, dtype=torch.float64), rtol=1e-2, atol=0)


@pytest.mark.parametrize("engine", ["native", "torch"])
@pytest.mark.parametrize("size,degrees", [(1000.0, 45.0), (200.0, 30.0), (1000.0, 0.0)])
def test_points_near_the_origin_of_a_large_tilted_triangle_do_not_hit_it(engine: str, size: float, degrees: float) -> None:
    """Under a constant sky with nothing above, cosine sampling gives exactly pi at every point
    of a triangle. The plane of a triangle of thousands of units tilted off the axes is known to
    ulps of its extent, not of the point's coordinates: without the triangle's own error in the
    offset, 204 of 256 points near the origin hit their own triangle (a mean of 0.64, not pi)."""
    t = math.radians(degrees)
    axis = np.array([math.sin(t) * 0.6, math.sin(t) * 0.8, math.cos(t)])
    u = np.cross(axis, [0.3, 0.1, 0.9])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    V = np.array([-size * u - size * v, 2 * size * u - size * v, -size * u + 2 * size * v], np.float32).astype(np.float64)
    n = np.cross(V[1] - V[0], V[2] - V[0])
    n /= np.linalg.norm(n)
    rng = np.random.default_rng(0)
    Q = rng.uniform(-1, 1, (256, 1)) * u + rng.uniform(-1, 1, (256, 1)) * v
    Q -= ((Q - V[0]) @ n)[:, None] * n  # on the (float32) triangle's plane
    r = ta.gather_irradiance(ta.Scene(V, np.array([[0, 1, 2]])), torch.from_numpy(Q), torch.from_numpy(np.tile(n, (256, 1))),
                             ta.CosineSampler(ta.EnvironmentMap.constant(1.0, 16)), 64, engine=engine)
    torch.testing.assert_close(r.irradiance, torch.full((256, 3), math.pi, dtype=torch.float64), rtol=1e-12, atol=0)


def test_triangle_errors_follow_tilt_and_extent() -> None:
    from torch_affinity.scene import OFFSET_ULPS, triangle_errors

    flat = np.array([[-1e3, -1e3, 5.0], [1e3, -1e3, 5.0], [0.0, 1e3, 5.0]], np.float32)  # normal to z: exact
    small = np.array([[0, 0, 0], [1e-3, 0, 1e-3], [0, 1e-3, 0]], np.float32)  # tilted but small
    tilted = np.array([[0, 0, 0], [2e3, 0, 2e3], [0, 2e3, 0]], np.float32)  # 45 degrees about y, large
    errors = triangle_errors(np.concatenate([flat, small, tilted]), np.arange(9).reshape(3, 3))
    assert errors[0] < 1e-40 and errors[1] < 1e-7  # (a point's own offset is at least 1e-5)
    ulp = float(np.spacing(np.float32(2e3)))
    assert errors[2] == pytest.approx(OFFSET_ULPS * 2 * ulp / math.sqrt(2), rel=1e-6)
    # The scene's largest is the largest of these.
    sphere = trimesh.creation.icosphere(subdivisions=3)
    sphere.apply_transform(trimesh.transformations.rotation_matrix(0.3, (1, 1, 0)))
    scene = ta.Scene.from_trimesh([sphere, trimesh.Trimesh(tilted, [[0, 1, 2]])])
    assert scene.largest_triangle_error == pytest.approx(float(triangle_errors(scene.vertices, scene.faces).max()), rel=1e-12)


@pytest.mark.parametrize(
    "positions,normals,message",
    [
        (torch.zeros(3, 2), torch.ones(3, 3), "shape"),
        (torch.zeros(3, 3), torch.ones(2, 3), "length"),
        (torch.zeros(3, 3), torch.tensor([[0.0, 0, 1], [0, 0, 0], [0, 0, 1]]), "normals\\[1\\] has zero length"),
        (torch.zeros(3, 3), torch.tensor([[0.0, 0, 1], [0, 0, 1], [float("nan"), 0, 1]]), "normals\\[2\\] is not finite"),
        (torch.tensor([[0.0, 0, 0], [float("inf"), 0, 0]]), torch.ones(2, 3), "positions\\[1\\] is not finite"),
        (np.float64(0.0), torch.ones(1, 3), r"positions must have shape \(P, 3\), got \(\)"),  # (reported as (1,) before)
        (np.zeros((1, 3), np.longdouble), torch.ones(1, 3), f"positions has dtype {np.dtype(np.longdouble)}, which torch cannot hold"),
    ],
)
def test_bad_points_are_named(positions, normals, message) -> None:
    env = ta.EnvironmentMap.constant(1.0, 4)
    with pytest.raises(ValueError, match=message):
        ta.gather_irradiance(None, positions, normals, ta.CosineSampler(env), 4)


def test_normals_of_any_length_are_their_directions() -> None:
    # A normal's squared length may overflow (1e155) or underflow (1e-160): it is still a
    # direction, and the gather is the one of the same directions at unit length, to the bit.
    env = ta.EnvironmentMap(hot_pixel_map(8, 2, 4, 10.0) + 0.5)
    unit = torch.tensor([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [1.0, 1.0, 1.0], [0.0, -1.0, 0.0]], dtype=torch.float64)
    scaled = unit * torch.tensor([[1e155], [1e-160], [1e-100], [1e300]], dtype=torch.float64)
    pos = torch.zeros(4, 3, dtype=torch.float64)
    for sampler in (ta.EnvironmentSampler(env), ta.AffinitySampler(ta.MixtureSampler(ta.EnvironmentSampler(env), ta.CosineSampler(env), 0.5))):
        a = ta.gather_irradiance(None, pos, unit, sampler, 64, seed=2)
        b = ta.gather_irradiance(None, pos, scaled, sampler, 64, seed=2)
        assert torch.equal(a.irradiance, b.irradiance) and torch.equal(a.traced, b.traced)
        assert bool((b.irradiance[:, 0] > 0).all())


@pytest.mark.parametrize("engine", ["native", "torch"])
def test_the_default_candidate_cap_is_at_most_the_largest_budget(monkeypatch, engine: str) -> None:
    # Light only below the horizon: a traced budget is never met, and the gather stops at its cap,
    # 64 x rays but no more than MAX_RAYS (as a cap given must be), not after hours.
    monkeypatch.setattr(validation, "MAX_RAYS", 4096)
    rgb = torch.zeros(8, 16, 3)
    rgb[6:] = 1.0
    r = ta.gather_irradiance(None, torch.zeros(2, 3), torch.tensor([[0.0, 0, 1], [0, 0, 1]]), ta.EnvironmentSampler(ta.EnvironmentMap(rgb)), 1024,
                             budget="traced", engine=engine)
    assert r.candidates.tolist() == [4096, 4096] and r.traced.tolist() == [0, 0]


def test_tiling_does_not_change_results() -> None:
    env = ta.EnvironmentMap(hot_pixel_map(8, 2, 4, 10.0) + 0.5)
    pos, nrm = up_points(37)
    nrm[::2] = torch.tensor([0.6, 0.0, 0.8])
    for name in SAMPLERS:
        a = ta.gather_irradiance(None, pos, nrm, make_sampler(name, env), 48, seed=4)
        b = ta.gather_irradiance(None, pos, nrm, make_sampler(name, env), 48, seed=4, tile_rays=100)
        torch.testing.assert_close(a.irradiance, b.irradiance, rtol=1e-12, atol=0)
        assert torch.equal(a.traced, b.traced)
