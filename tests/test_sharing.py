"""Shared learning (``AffinitySampler(share="group")``): unbiased, grouping changes only the variance,
results independent of threads and native group sizes.

Points of one share group are not independent replicates in general, but their errors are
uncorrelated: a candidate's error has conditional mean 0 given every ray of the earlier rounds
(its acceptance is a function of those, its numbers are its own), so errors of two points, in
the same round or in different ones, have zero covariance. The z-tests over points below are
therefore valid.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

import torch_affinity as ta
from conftest import up_points
from torch_affinity.samplers.affinity import SHARE_PILOT_SEED
from torch_affinity.scenes import open_sky, window_room
from torch_affinity.spatial import share_weights, spatial_order
from torch_affinity.testing import assert_unbiased, detectable_relative_bias

pytestmark = pytest.mark.usefixtures("one_thread")

R_CAP, D_CAP = 1.0, 1.25


def sphere_cap_scene() -> ta.Scene:
    sphere = trimesh.creation.icosphere(subdivisions=6, radius=R_CAP)
    sphere.apply_translation([0.0, 0.0, D_CAP])
    return ta.Scene.from_trimesh(sphere)


def bases(env: ta.EnvironmentMap) -> dict:
    return {
        "env": ta.EnvironmentSampler(env),
        "mis": ta.MixtureSampler(ta.EnvironmentSampler(env), ta.CosineSampler(env), 0.5),
        "product": ta.ProductSampler(env),
        "cosine": ta.CosineSampler(env),
    }


SHARED = dict(share="group", share_size=16, resolution=8, prior=1.0)  # coarse cells, light prior: real rejection


@pytest.mark.parametrize("share", ["group", "pilot"])
@pytest.mark.parametrize("base", ["env", "mis", "product", "cosine"])
def test_sphere_cap_unbiased_with_sharing(base: str, share: str) -> None:
    """A sphere hides a cone above the points: E = pi L (1 - (R / d)^2)."""
    env = ta.EnvironmentMap.constant(1.0, 16)
    P, M = 512, 128
    pos, nrm = up_points(P)
    # (All at the origin, where the closed form holds: the groups share everything; groups of 64
    # learn the cap fast enough that every base rejects over 10% of its rays.)
    sampler = ta.AffinitySampler(bases(env)[base], **{**SHARED, "share": share, "share_size": 64})
    r = ta.gather_irradiance(sphere_cap_scene(), pos, nrm, sampler, M, seed=7)
    exact = math.pi * (1 - (R_CAP / D_CAP) ** 2)
    assert detectable_relative_bias(r.irradiance[:, 0], exact) < 0.01
    assert_unbiased(r.irradiance, exact, z_max=4.0, what=f"sphere cap, {share}, {base}")
    plain = ta.gather_irradiance(sphere_cap_scene(), pos, nrm, bases(env)[base], M, seed=7)
    pilot = 16 if share == "pilot" else 0  # a pilot's rays are counted as traced, not as candidates
    assert r.candidates.sum() == P * M
    assert r.traced.sum() - pilot * P * (plain.traced.sum() / plain.candidates.sum()) < 0.95 * plain.traced.sum()  # real rejection


def thin_wall() -> tuple[ta.Scene, ta.EnvironmentMap, torch.Tensor, torch.Tensor, torch.Tensor]:
    """A thin wall in the plane x = 0 with points 0.05 either side, interleaved along it, under a
    map of radiance 4 towards +x and 1 towards -x: neighbours with opposite visibility.

    A point at x > 0 sees the bright half (the wall hides the dim one): E = 4 pi / 2; a point at
    x < 0 sees only the dim half: E = pi / 2. (Directions over the wall's top, 200 above the
    points, or round its ends, 2000 away, pass within 2.3e-4 rad of the zenith or of the wall's
    direction: their radiance-weighted measure is below 1e-4 of pi / 2, far below what these
    tests resolve.)"""
    wall = trimesh.creation.box(extents=(0.01, 4000.0, 200.0))
    wall.apply_translation((0.0, 0.0, 100.0))
    H = 16
    rgb = torch.ones(H, 2 * H, 3)
    phi = (torch.arange(2 * H) + 0.5) * (2 * math.pi / (2 * H))
    rgb[:, torch.cos(phi) > 0] = 4.0  # columns of +x directions (W divisible by 4: exact halves)
    env = ta.EnvironmentMap(rgb)
    P = 512
    pos = torch.zeros(P, 3)
    side = torch.where(torch.arange(P) % 2 == 0, 1.0, -1.0)
    pos[:, 0] = 0.05 * side
    pos[:, 1] = torch.linspace(-1.0, 1.0, P)
    nrm = torch.tensor([0.0, 0.0, 1.0]).expand(P, 3).clone()
    exact = torch.where(side > 0, 4.0 * math.pi / 2, math.pi / 2).to(torch.float64)
    return ta.Scene.from_trimesh(wall), env, pos, nrm, exact


@pytest.mark.parametrize("share", ["group", "pilot"])
@pytest.mark.parametrize("base", ["env", "mis", "product"])
def test_thin_wall_neighbours_with_opposite_visibility(base: str, share: str) -> None:
    """Built to tempt a biased implementation: a group mixes points on both sides of the wall, so
    each side's acceptance is steered by rays of the other; each side must still be unbiased."""
    scene, env, pos, nrm, exact = thin_wall()
    order = spatial_order(pos, nrm)
    sides = (pos[order, 0] > 0).reshape(-1, 16)
    assert bool((sides.any(1) & ~sides.all(1)).any())  # some share group really holds both sides
    r = ta.gather_irradiance(scene, pos, nrm, ta.AffinitySampler(bases(env)[base], **{**SHARED, "share": share}), 1024, seed=3)
    for name, mask in (("bright side", pos[:, 0] > 0), ("dim side", pos[:, 0] < 0)):
        err = r.irradiance[mask, 0] - exact[mask]
        assert detectable_relative_bias(r.irradiance[mask, 0], float(exact[mask][0])) < 0.01
        assert_unbiased(err, 0.0, z_max=4.0, what=f"thin wall, {name}, {base}, {share}")


def test_grouping_changes_only_the_variance() -> None:
    """The same points, shared in groups of 8 or of 32 (the numbers are keyed by the point, not by
    its place in the order): the paired differences are 0 within their errors."""
    scene, env, pos, nrm, exact = thin_wall()
    sampler = lambda size: ta.AffinitySampler(ta.EnvironmentSampler(env), **{**SHARED, "share_size": size})  # noqa: E731
    a = ta.gather_irradiance(scene, pos, nrm, sampler(8), 128, seed=5)
    b = ta.gather_irradiance(scene, pos, nrm, sampler(32), 128, seed=5)
    assert not torch.equal(a.traced, b.traced)  # the groups did steer differently
    assert_unbiased((a.irradiance - b.irradiance)[:, 0], 0.0, z_max=4.0, what="groups of 8 against groups of 32")


@pytest.mark.parametrize("threads,group", [(1, 16), (1, 40), (2, 48), (3, 1000)])
def test_independent_of_threads_and_native_groups(threads: int, group: int) -> None:
    """Native groups hold whole share groups (a group size not a multiple of 16 is rounded down):
    bit-identical results for any thread count and group size."""
    built = window_room(points_per_side=12)
    scene = built.scene()
    make = lambda: ta.AffinitySampler(ta.EnvironmentSampler(built.env), share="group")  # noqa: E731
    ref = ta.gather_irradiance(scene, built.positions, built.normals, make(), 64, seed=2)
    got = ta.gather_irradiance(scene, built.positions, built.normals, make(), 64, seed=2, threads=threads, group_size=group)
    assert torch.equal(ref.irradiance, got.irradiance) and torch.equal(ref.variance, got.variance)
    assert torch.equal(ref.traced, got.traced) and torch.equal(ref.candidates, got.candidates)


def test_sharing_learns_from_neighbours() -> None:
    """In the window room a point sees the window only now and then; its group's rays tell it early
    which cells are walls: fewer rays are traced than when every point learns alone."""
    built = window_room(points_per_side=16)
    scene = built.scene()
    alone = ta.gather_irradiance(scene, built.positions, built.normals, ta.AffinitySampler(ta.EnvironmentSampler(built.env)), 128, seed=1)
    shared = ta.gather_irradiance(
        scene, built.positions, built.normals, ta.AffinitySampler(ta.EnvironmentSampler(built.env), share="group"), 128, seed=1
    )
    assert shared.traced.sum() < 0.98 * alone.traced.sum()  # measured 0.957


def test_spatial_order_and_weights() -> None:
    g = torch.Generator().manual_seed(0)
    pos = torch.rand(200, 3, generator=g)
    nrm = torch.nn.functional.normalize(torch.randn(200, 3, generator=g), dim=1)
    order = spatial_order(pos, nrm)
    assert torch.equal(torch.sort(order).values, torch.arange(200))  # a permutation
    assert torch.equal(order, spatial_order(pos, nrm))  # deterministic
    up = torch.tensor([0.0, 0.0, 1.0]).expand(200, 3)
    o = spatial_order(pos, up)  # one normal class: Morton order of position alone
    step = (pos[o[1:]] - pos[o[:-1]]).norm(dim=1).mean()
    assert step < 0.5 * (pos[1:] - pos[:-1]).norm(dim=1).mean()  # neighbours, not random pairs
    w = share_weights(pos[order], nrm[order], 16)
    assert w.shape == (200,) and bool(((w >= 0) & (w <= 1)).all())
    # A point facing away from its group gets no weight; a lone point (a group of one) neither.
    flipped = nrm[order].clone()
    flipped[0] = -flipped[1:16].mean(0)
    assert share_weights(pos[order], flipped, 16)[0] == 0.0
    assert share_weights(pos[:1], nrm[:1], 16)[0] == 0.0


def test_share_weights_follow_their_formula() -> None:
    """The compiled weights against the formula written out per group in torch, for groups of
    16 and a last group of 8, normals of any length."""
    g = torch.Generator().manual_seed(1)
    pos = torch.rand(40, 3, generator=g, dtype=torch.float64) * 3.0
    nrm = torch.randn(40, 3, generator=g, dtype=torch.float64) * 2.0 + torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64)
    expected = torch.zeros(40, dtype=torch.float64)
    for g0 in range(0, 40, 16):
        x, n = pos[g0:g0 + 16], torch.nn.functional.normalize(nrm[g0:g0 + 16], dim=1)
        mean_n = torch.nn.functional.normalize(n.sum(0), dim=0)
        d2 = ((x - x.mean(0)) ** 2).sum(1)
        expected[g0:g0 + 16] = (n @ mean_n).clamp_min(0.0) ** 2 * torch.exp(-d2 / (2.0 * d2.mean()))
    torch.testing.assert_close(share_weights(pos, nrm, 16), expected, rtol=1e-12, atol=0.0)
    assert share_weights(pos, nrm, 16).std() > 0.1  # the weights differ: the test can tell
    up, down = (torch.tensor([0.0, 0.0, z], dtype=torch.float64) for z in (1.0, -1.0))
    assert torch.equal(spatial_order(pos, up.expand(40, 3)), spatial_order(pos, down.expand(40, 3)))  # one class each: one Morton order
    mixed = torch.where((torch.arange(40) % 2 == 0)[:, None], up, down)
    o = spatial_order(pos, mixed)
    assert bool((mixed[o[:20], 2] == mixed[o[0], 2]).all())  # a normal class together, before the other


def test_sharing_is_refused_for_the_paper_rule() -> None:
    env = ta.EnvironmentMap.constant(1.0, 8)
    with pytest.raises(ValueError, match="efficient rule"):
        ta.AffinitySampler(ta.EnvironmentSampler(env), rule="paper", share="group")
    with pytest.raises(ValueError, match="share"):
        ta.AffinitySampler(ta.EnvironmentSampler(env), share="cache")
    with pytest.raises(ValueError, match="pilot_candidates"):
        ta.AffinitySampler(ta.EnvironmentSampler(env), share="pilot", pilot_candidates=0)


def test_pilot_rays_teach_the_group_and_are_counted() -> None:
    """The pilot's rays are traced (counted in ``traced``), not candidates, and fill the groups'
    maps before the first round: in the window room the first round already rejects walls, so
    the main pass traces fewer rays than with groups alone."""
    built = window_room(points_per_side=16)
    scene = built.scene()
    make = lambda share: ta.AffinitySampler(ta.EnvironmentSampler(built.env), share=share)  # noqa: E731
    group = ta.gather_irradiance(scene, built.positions, built.normals, make("group"), 64, seed=1)
    pilot = ta.gather_irradiance(scene, built.positions, built.normals, make("pilot"), 64, seed=1)
    assert torch.equal(pilot.candidates, group.candidates)
    # The pilot draws the base sampler's first 16 candidates of the seed seed ^ SHARE_PILOT_SEED.
    alone = ta.gather_irradiance(scene, built.positions, built.normals, ta.EnvironmentSampler(built.env), 16, seed=1 ^ SHARE_PILOT_SEED)
    assert torch.equal(pilot.pilot_traced, alone.traced)  # (counted in traced, reported apart)
    main = pilot.traced - alone.traced  # the main pass's rays, per point
    assert bool((main >= 0).all()) and bool((main <= pilot.candidates).all())
    assert main.sum() < group.traced.sum()
    # Under an open sky nothing can occlude any point: every share group settles from the start
    # and draws no pilot (nobody would read its map); exactly the base's rays and estimates.
    sky = open_sky(points_per_side=8, env_height=32)
    sky_scene, env_s = sky.scene(), ta.EnvironmentSampler(sky.env)
    got = ta.gather_irradiance(sky_scene, sky.positions, sky.normals, ta.AffinitySampler(env_s, share="pilot"), 64, seed=1)
    base = ta.gather_irradiance(sky_scene, sky.positions, sky.normals, env_s, 64, seed=1)
    assert torch.equal(got.traced, base.traced) and torch.equal(got.candidates, base.candidates)
    assert not got.pilot_traced.any() and torch.equal(got.irradiance, base.irradiance)


def test_two_window_room_lamp_and_windows() -> None:
    """The benchmark's emitting scene: the lamp lights the floor below it (an estimate well above
    the same room's with a black lamp, by more than its error), and both windows let light in."""
    from torch_affinity.scenes import BENCHMARK_SCENES, two_window_room

    assert "two_window_room" in BENCHMARK_SCENES
    built = two_window_room(points_per_side=8)
    scene = built.scene()
    assert scene.emissive
    sampler = ta.MixtureSampler(ta.EnvironmentSampler(built.env), ta.CosineSampler(built.env), 0.5)
    lit = ta.gather_irradiance(scene, built.positions, built.normals, sampler, 8192, seed=1)
    dark = ta.gather_irradiance(ta.Scene.from_trimesh(built.meshes), built.positions, built.normals, sampler, 8192, seed=1)
    below = built.positions[:, :2].norm(dim=1) < 0.5  # under the 1 x 1 lamp
    assert below.any()
    gap = lit.irradiance[below, 0] - dark.irradiance[below, 0]
    assert bool((gap > 4 * (lit.variance[below, 0] + dark.variance[below, 0]).sqrt()).all())
    # Light from both sides: points near each window's wall see it (the -X window faces away from the sun).
    east, west = built.positions[:, 0] > 2.0, built.positions[:, 0] < -2.0
    assert dark.irradiance[east, 0].mean() > 0 and dark.irradiance[west, 0].mean() > 0


def test_black_cells_without_light_near_are_rejected() -> None:
    """A cell where the point's own ray came back black is accepted at most at DARK_ACCEPTANCE, and
    one where only another point of its group saw black at most at GROUP_DARK_ACCEPTANCE, unless a
    ray of the group returned light within LIT_REACH cells (rows stop at the poles, columns wrap);
    everywhere else the rule's own acceptance holds."""
    from torch_affinity.samplers.affinity import DARK_ACCEPTANCE, GROUP_DARK_ACCEPTANCE, LIT_REACH
    from torch_affinity.samplers.base import Feedback

    assert LIT_REACH == 2  # the cells below are placed for a reach of 2
    env = ta.EnvironmentMap(torch.ones(8, 16, 3))
    rule = ta.AffinitySampler(ta.EnvironmentSampler(env), share="group", share_size=2, resolution=4, adapt="always").rule
    rule.start(4)  # two groups: slots 0, 1 and 2, 3
    rule.set_share_weights(torch.ones(4))
    pps, cols = rule.map.pixels_per_slot, 8
    cell = lambda slot, row, col: slot * pps + row * cols + col  # noqa: E731
    black = [(0, 2, 0), (0, 1, 4), (0, 3, 3), (1, 0, 2), (2, 2, 0), (1, 3, 6)]
    lit = [(1, 2, 6), (1, 0, 4), (3, 3, 3)]  # slot 1 lights (2, 6..7, 0..1) and rows 0-2 around column 4
    rays = black + lit
    slots = torch.tensor([r[0] for r in rays])
    pixels = torch.tensor([[cell(*r) for r in rays]])
    L = torch.tensor([[0.0] * 3] * len(black) + [[1.0] * 3] * len(lit))
    Le = torch.ones(len(rays), 3)
    u = L[:, 0].to(torch.float64)
    rule.observe(Feedback(slots, pixels, torch.ones(len(rays), dtype=torch.float64), L, Le, u, torch.ones(len(rays), dtype=torch.float64)))
    rule.count(torch.arange(4), torch.full((4,), 16), torch.zeros(4, dtype=torch.float64))
    # (0, 2, 0): black, lit 2 columns away across the seam; (0, 1, 4): lit 1 row away; (0, 3, 3):
    # black, the light 3 rows or 3 columns away; (1, 0, 2): its own group's light 2 columns away;
    # (2, 2, 0): black in the other group, where slot 1's light does not count; (0, 1, 1): never
    # black; (3, 2, 0): black for slot 2 of its group, not for itself; (1, 3, 6) and (0, 3, 6):
    # black for slot 1 (so for its group), lit 1 row away at (2, 6).
    ask = [(0, 2, 0), (0, 1, 4), (0, 3, 3), (1, 0, 2), (2, 2, 0), (0, 1, 1), (3, 2, 0), (1, 3, 6), (0, 3, 6)]
    kinds = ["rule", "rule", "own", "rule", "own", "rule", "group", "rule", "rule"]
    ask_slots, ask_cells = torch.tensor([q[0] for q in ask]), torch.tensor([[cell(*q) for q in ask]])
    a = rule.accept(ask_slots, ask_cells)
    rule.black.zero_()
    rule.group_black.zero_()
    plain = rule.accept(ask_slots, ask_cells)  # the rule's own acceptance
    assert bool((plain > GROUP_DARK_ACCEPTANCE).all())  # so that every cap below shows
    caps = {"rule": 1.0, "own": DARK_ACCEPTANCE, "group": GROUP_DARK_ACCEPTANCE}
    for q, kind, got, own in zip(ask, kinds, a.tolist(), plain.tolist()):
        assert got == min(own, caps[kind]), (q, kind, got, own)


def test_a_subdivided_scene_is_the_same_scene_with_dearer_rays() -> None:
    """``scenes.subdivided`` (the efficiency benchmark's ``--triangles``): every triangle split into
    4^k on its own plane, so the same points, light and occlusion (every one of 50,000 rays from
    its points gets the same answer), and the same estimate to the bit for a seed; bad counts
    are refused."""
    from torch_affinity.scenes import BuiltinScene, subdivided, window_room

    plain = window_room(points_per_side=8)
    fine = subdivided(plain, 16 * 108 - 5)  # the room's 108 triangles, split twice
    assert sum(len(m.faces) for m in fine.meshes) == 16 * sum(len(m.faces) for m in plain.meshes) == 16 * 108
    assert fine.env is plain.env and torch.equal(plain.positions, fine.positions)
    for coarse, split in zip(plain.meshes, fine.meshes):  # on the same surfaces, covering them
        assert abs(split.area - coarse.area) < 1e-9 * coarse.area
        # (boxes: a vertex within the bounds and on the plane of a face is on the surface)
        plane = np.abs(split.vertices @ coarse.face_normals.T - (coarse.face_normals * coarse.triangles[:, 0]).sum(1)).min(1)
        assert plane.max() < 1e-12 and (split.bounds == coarse.bounds).all()
    a, b = plain.scene(), fine.scene()
    g = torch.Generator().manual_seed(3)
    origins = plain.positions[torch.randint(len(plain.positions), (50_000,), generator=g)] + torch.tensor([0.0, 0.0, 1e-3])
    directions = torch.nn.functional.normalize(torch.randn(50_000, 3, generator=g), dim=1)
    directions[:, 2] = directions[:, 2].abs()
    assert torch.equal(a.occluded(origins, directions), b.occluded(origins, directions))
    sampler = ta.AffinitySampler(ta.EnvironmentSampler(plain.env))
    r_plain = ta.gather_irradiance(a, plain.positions, plain.normals, sampler, 256, seed=2)
    r_fine = ta.gather_irradiance(b, fine.positions, fine.normals, sampler, 256, seed=2)
    assert torch.equal(r_plain.irradiance, r_fine.irradiance) and torch.equal(r_plain.traced, r_fine.traced)
    assert sum(len(m.faces) for m in subdivided(plain, 1).meshes) == 108  # enough already: unchanged
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="triangles must be a positive int"):
            subdivided(plain, bad)
    with pytest.raises(ValueError, match="has no mesh"):
        subdivided(BuiltinScene("empty", [], plain.env, plain.positions, plain.normals), 10)


def test_the_spatial_functions_check_their_points() -> None:
    # (The compiled loops read P rows of both arrays: mismatched or bad inputs read out of bounds.)
    from torch_affinity.spatial import share_weights, spatial_order

    up = torch.tensor([[0.0, 0.0, 1.0]])
    for positions, normals, message in ((torch.zeros(3, 3), up.repeat(2, 1), "differ in length"), (torch.zeros(3, 2), torch.zeros(3, 2), r"\(P, 3\)"),
                                        (torch.full((3, 3), float("nan")), up.repeat(3, 1), "not finite")):
        with pytest.raises(ValueError, match=message):
            spatial_order(positions, normals)
        with pytest.raises(ValueError, match=message):
            share_weights(positions, normals, 4)
    with pytest.raises(ValueError, match="share group size must be at least 1"):
        share_weights(torch.zeros(3, 3), up.repeat(3, 1), 0)
