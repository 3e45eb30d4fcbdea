"""Reliability of the Python API (issue 9): offsets, parameter ranges, emitters, NaN, bad arguments."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from torch_affinity import AffinitySampler, CosineSampler, EnvironmentMap, EnvironmentSampler, MixtureSampler, ProductSampler, Scene, gather_irradiance
from torch_affinity.camera import PinholeCamera
from torch_affinity.render import render
from torch_affinity.scene import offset_origins
from torch_affinity.validation import MAX_COORDINATE


def assert_no_nan(*tensors: torch.Tensor) -> None:
    """No output of a gather or a render may ever hold a NaN."""
    for t in tensors:
        assert not bool(torch.isnan(torch.as_tensor(t)).any()), t


def assert_gather_ok(result) -> None:
    assert_no_nan(result.irradiance, result.variance)
    assert bool((result.variance >= 0).all()) and bool((result.irradiance >= 0).all())


def quad(centre: tuple[float, float, float], half: float) -> trimesh.Trimesh:
    x, y, z = centre
    v = np.array([[x - half, y - half, z], [x + half, y - half, z], [x + half, y + half, z], [x - half, y + half, z]], np.float64)
    return trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)


def up(n: int = 1) -> torch.Tensor:
    return torch.tensor([[0.0, 0.0, 1.0]] * n)


# --------------------------------------------------------------------------------------------
# A1: the ray-origin offset


@pytest.mark.parametrize("magnitude, h", [(1.0, 1e-3), (1e3, 1.0), (1e6, 1e3), (1e3, 0.01), (1e4, 1.0)])
def test_occluder_close_above_a_far_point_is_found(magnitude: float, h: float) -> None:
    """Roofs at 1e-3 |p| at |p| = 1, 1e3, 1e6, and the issue's 0.01 above 1e3 and 1 above 1e4."""
    p = torch.tensor([[magnitude, 0.0, 0.0]], dtype=torch.float64)
    scene = Scene.from_trimesh(quad((magnitude, 0.0, h), 10 * h), threads=1)
    o = offset_origins(p, up())
    assert float(o[0, 2]) < h  # the origin stays below the roof
    assert scene.occluded(o, up()).tolist() == [1]
    # Through the gather: a roof wider than the hemisphere's reach leaves only grazing sky.
    env = EnvironmentMap.constant(1.0)
    roofed = gather_irradiance(Scene.from_trimesh(quad((magnitude, 0.0, h), 1e3 * h), threads=1), p, up(), CosineSampler(env), 64, seed=1)
    assert float(roofed.irradiance.max()) < 0.05 * math.pi
    assert_gather_ok(roofed)


def test_shadow_edge_next_to_a_large_ground_does_not_move() -> None:
    """Points 1e-3 either side of a blocker's edge on a 200-unit ground: shadowed / lit straight up."""
    from torch_affinity.scenes import ground_plane

    blocker = trimesh.creation.box(extents=[1, 1, 1], transform=trimesh.transformations.translation_matrix([0, 0, 0.5 + 1e-3]))
    scene = Scene.from_trimesh([ground_plane(200.0), blocker], threads=1)
    p = torch.tensor([[0.5 - 1e-3, 0.0, 0.0], [0.5 + 1e-3, 0.0, 0.0], [99.0, 0.0, 0.0]])
    sideways = torch.tensor([[0.0, 1.0, 0.0]] * 3)
    o = offset_origins(p, up(3))
    assert scene.occluded(o, up(3)).tolist() == [1, 0, 0]
    assert scene.occluded(o, sideways).tolist() == [0, 0, 0]  # grazing rays do not hit the ground


@pytest.mark.parametrize("coordinate", [1e20, 1e39])
def test_coordinates_beyond_float32_tracing_are_refused(coordinate: float) -> None:
    p = torch.tensor([[0.0, 0.0, 0.0], [coordinate, 0.0, 0.0]], dtype=torch.float64)
    with pytest.raises(ValueError, match=r"positions\[1\].*too far from the origin"):
        gather_irradiance(None, p, up(2), CosineSampler(EnvironmentMap.constant(1.0)), 4)
    assert MAX_COORDINATE < 1.8e19


# --------------------------------------------------------------------------------------------
# A2: every float parameter is finite and in range; the acceptance is never NaN


ENV = EnvironmentMap.constant((1.0, 0.5, 0.25))
BAD_SAMPLER_PARAMETERS = [
    ({"prior": math.inf}, "prior"),
    ({"prior": math.nan}, "prior"),
    ({"prior": 0.0}, "prior"),
    ({"rule": "paper", "prior": -1.0}, "prior"),
    ({"rule": "paper", "tol": math.nan}, "tol"),
    ({"rule": "paper", "tol": math.inf}, "tol"),
    ({"floor": 0.0}, "floor"),
    ({"floor": math.nan}, "floor"),
    ({"floor": 1.5}, "floor"),
    ({"candidate_cost": math.inf}, "candidate_cost"),
    ({"candidate_cost": -1.0}, "candidate_cost"),
    ({"round_size": 0}, "round_size"),
    ({"round_size": 2.5}, "round_size"),
    ({"resolution": 0}, "resolution"),
    ({"resolution": 100000}, "resolution"),
    ({"rule": "paper", "levels": 0}, "levels"),
    ({"levels": 3}, "levels"),
    ({"rule": "bogus"}, "rule"),
]


@pytest.mark.parametrize("kwargs, word", BAD_SAMPLER_PARAMETERS, ids=[str(k) for k, _ in BAD_SAMPLER_PARAMETERS])
def test_bad_sampler_parameters_are_refused(kwargs: dict, word: str) -> None:
    with pytest.raises(ValueError, match=word):
        AffinitySampler(EnvironmentSampler(ENV), **kwargs)


@pytest.mark.parametrize("fraction", [math.nan, -0.1, 1.5, math.inf])
def test_bad_mixture_fraction_is_refused(fraction: float) -> None:
    with pytest.raises(ValueError, match="fraction"):
        MixtureSampler(EnvironmentSampler(ENV), CosineSampler(ENV), fraction)


@pytest.mark.parametrize("rule, prior", [("efficient", 1e9), ("efficient", 1e-9), ("paper", 1e9), ("paper", 0.0)])
def test_acceptance_is_never_nan(rule: str, prior: float) -> None:
    """Extreme valid priors: the gather's estimates and the rule's acceptance stay finite in (0, 1]."""
    sky = torch.ones(8, 16, 3)
    sky[2, 3] = 500.0
    env = EnvironmentMap(sky)
    sampler = AffinitySampler(EnvironmentSampler(env), rule=rule, prior=prior, round_size=8)
    scene = Scene.from_trimesh(quad((0.0, 0.0, 1.0), 0.5), threads=1)
    p = torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.3, 0.1, 0.0]])
    for engine in ("native", "torch"):  # the torch engine leaves the rule's state for the check below
        assert_gather_ok(gather_irradiance(scene, p, up(3), sampler, 64, seed=3, engine=engine))
    u = torch.rand(300, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    rec = sampler.sample(u, up(3).to(torch.float64).repeat(100, 1))
    _, a = sampler.acceptance(torch.arange(3).repeat(100), rec)
    assert bool(torch.isfinite(a).all()) and bool((a > 0).all()) and bool((a <= 1).all())


# --------------------------------------------------------------------------------------------
# A3: emitting meshes need a hemisphere component


def lamp_scene() -> Scene:
    """A ground point under an emitting quad (radiance 2) covering most of its sky."""
    return Scene.from_trimesh([quad((0.0, 0.0, 0.5), 5.0)], radiance=np.array([[2.0, 2.0, 2.0]]), threads=1)


@pytest.mark.parametrize(
    "make",
    [lambda env: EnvironmentSampler(env), lambda env: AffinitySampler(EnvironmentSampler(env)), lambda env: ProductSampler(env),
     lambda env: AffinitySampler(ProductSampler(env))],
    ids=["env", "affinity-env", "product", "affinity-product"],
)
def test_env_only_sampler_on_emitting_scene_is_refused(make) -> None:
    env = EnvironmentMap.constant(0.0)
    with pytest.raises(ValueError, match="emitting meshes.*'mis'"):
        gather_irradiance(lamp_scene(), torch.zeros(1, 3), up(), make(env), 16)


def test_env_sampler_is_refused_only_where_it_misses_directions() -> None:
    """A map dark in its lower half leaves directions undrawn (refused); a dim map positive everywhere does not."""
    half = torch.full((8, 16, 3), 1e-3)
    half[4:] = 0.0
    with pytest.raises(ValueError, match="black pixels"):
        gather_irradiance(lamp_scene(), torch.zeros(1, 3), up(), EnvironmentSampler(EnvironmentMap(half)), 16)
    dim = EnvironmentMap.constant(1e-3)
    assert_gather_ok(gather_irradiance(lamp_scene(), torch.zeros(1, 3), up(), EnvironmentSampler(dim), 16))
    # The product sampler follows the same rule, and its mixture with the cosine sampler is accepted.
    with pytest.raises(ValueError, match="black pixels"):
        gather_irradiance(lamp_scene(), torch.zeros(1, 3), up(), ProductSampler(EnvironmentMap(half)), 16)
    assert_gather_ok(gather_irradiance(lamp_scene(), torch.zeros(1, 3), up(), ProductSampler(dim), 16))
    mixture = MixtureSampler(ProductSampler(EnvironmentMap(half)), CosineSampler(EnvironmentMap(half)), 0.5)
    assert_gather_ok(gather_irradiance(lamp_scene(), torch.zeros(1, 3), up(), mixture, 16))


def test_emitter_under_black_map_with_the_mixture() -> None:
    """The mixture and cosine sampling agree on the lamp's irradiance (z-score of the difference < 4)."""
    env = EnvironmentMap.constant(0.0)
    p = torch.zeros(2, 3)
    mis = gather_irradiance(lamp_scene(), p, up(2), MixtureSampler(EnvironmentSampler(env), CosineSampler(env)), 2048, seed=5, sequence="random")
    cos = gather_irradiance(lamp_scene(), p, up(2), CosineSampler(env), 2048, seed=6, sequence="random")
    sampler = AffinitySampler(MixtureSampler(EnvironmentSampler(env), CosineSampler(env)))
    aff = gather_irradiance(lamp_scene(), p, up(2), sampler, 2048, seed=7, sequence="random")
    for r in (mis, cos, aff):
        assert_gather_ok(r)
        assert bool((r.irradiance > 1.0).all())
    for r in (mis, aff):
        z = (r.irradiance - cos.irradiance) / (r.variance + cos.variance).sqrt()
        assert float(z.abs().max()) < 4.0, z


# --------------------------------------------------------------------------------------------
# A5: NaN vertices in mesh files


@pytest.mark.parametrize("all_nan", [False, True])
def test_nan_vertices_in_a_mesh_file_are_named(tmp_path, all_nan: bool) -> None:
    path = tmp_path / "nan.obj"
    if all_nan:
        path.write_text("v nan nan nan\nv nan 0 0\nv 0 nan 0\nf 1 2 3\n")
    else:
        path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv nan 0 0\nf 1 2 3\nf 1 2 4\n")
    with pytest.raises(ValueError, match="nan.obj.*non-finite vertex") as info:
        Scene.from_file(path)
    assert "empty" not in str(info.value)


# --------------------------------------------------------------------------------------------
# A7: no NaN in any output: a zero albedo channel with one candidate


def test_render_one_ray_zero_albedo_channel_has_no_nan() -> None:
    scene = Scene.from_trimesh([quad((0.0, 0.0, 0.0), 2.0)], threads=1)
    camera = PinholeCamera((0, -3, 2), (0, 0, 0), (0, 0, 1), 40.0, 6, 4)
    image = render(scene, EnvironmentMap.constant(1.0), camera, EnvironmentSampler(EnvironmentMap.constant(1.0)), 1, np.array([[0.0, 0.5, 1.0]]))
    assert bool(image.mask.any())
    assert_no_nan(image.rgb, image.variance, image.irradiance)
    assert float(image.variance[..., 0].abs().max()) == 0.0  # a black channel is exact
    assert bool(torch.isinf(image.variance[..., 1][image.mask]).all())  # one candidate: unknown variance


# --------------------------------------------------------------------------------------------
# B: memory is bounded by tiling candidates; the round is clamped to the budget; black maps stop


def test_candidate_tiling_gives_the_same_estimates() -> None:
    env = EnvironmentMap(torch.rand(8, 16, 3, generator=torch.Generator().manual_seed(1)))
    scene = Scene.from_trimesh(quad((0.0, 0.0, 1.0), 0.5), threads=1)
    p = torch.tensor([[0.0, 0.0, 0.0], [0.7, 0.2, 0.0]])
    whole = gather_irradiance(scene, p, up(2), EnvironmentSampler(env), 500, seed=2)
    tiled = gather_irradiance(scene, p, up(2), EnvironmentSampler(env), 500, seed=2, tile_rays=37)  # one point exceeds the tile
    torch.testing.assert_close(tiled.irradiance, whole.irradiance, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(tiled.variance, whole.variance, rtol=1e-9, atol=1e-12)
    assert tiled.traced.tolist() == whole.traced.tolist() and tiled.candidates.tolist() == [500, 500]


def test_round_larger_than_the_budget_is_clamped() -> None:
    env = EnvironmentMap(torch.rand(8, 16, 3, generator=torch.Generator().manual_seed(2)))
    p = torch.zeros(2, 3)
    small = gather_irradiance(None, p, up(2), AffinitySampler(EnvironmentSampler(env), round_size=32), 32, seed=4)
    huge = gather_irradiance(None, p, up(2), AffinitySampler(EnvironmentSampler(env), round_size=60000), 32, seed=4)
    torch.testing.assert_close(huge.irradiance, small.irradiance, rtol=0, atol=0)


@pytest.mark.parametrize("budget", ["traced", "predicted"])
def test_black_map_with_traced_budget_stops_at_once(budget: str) -> None:
    env = EnvironmentMap.constant(0.0)
    result = gather_irradiance(None, torch.zeros(3, 3), up(3), AffinitySampler(EnvironmentSampler(env)), 1 << 20, budget=budget)
    assert result.irradiance.abs().max() == 0 and result.variance.abs().max() == 0
    assert result.candidates.tolist() == [0, 0, 0]


def test_budget_upper_bound() -> None:
    with pytest.raises(ValueError, match="rays must be at most"):
        gather_irradiance(None, torch.zeros(1, 3), up(), CosineSampler(ENV), 9223372036854775807)


# --------------------------------------------------------------------------------------------
# C: the Python API refuses what it cannot use


def _gather(**overrides):
    args = dict(scene=None, positions=torch.zeros(2, 3), normals=up(2), sampler=CosineSampler(ENV), rays=4)
    args.update(overrides)
    return gather_irradiance(args.pop("scene"), args.pop("positions"), args.pop("normals"), args.pop("sampler"), args.pop("rays"), **args)


BAD_CALLS = [
    ({"rays": 2.7}, "rays must be an integer"),
    ({"rays": True}, "rays must be an integer"),
    ({"rays": torch.tensor([2.0, 3.0])}, "rays must hold integers"),
    ({"rays": torch.tensor([2, 3, 4])}, r"rays must be an int or a \(2,\) tensor"),
    ({"rays": torch.tensor([2, 0])}, "at least 1 per point"),
    ({"seed": 1.5}, "seed must be an integer"),
    ({"seed": None}, "seed must be an integer"),
    ({"seed": -1}, "seed must be at least 0"),
    ({"sampler": ENV}, "got an EnvironmentMap"),
    ({"sampler": "env"}, "must be a direction sampler"),
    ({"scene": quad((0, 0, 1), 1)}, "trimesh object.*Scene.from_trimesh"),
    ({"positions": torch.zeros(2, 3, device="meta")}, "device meta"),
    ({"budget": "most"}, "budget must be one of"),
    ({"sequence": "sobol"}, "sequence must be one of"),
    ({"max_candidates": 8}, "max_candidates applies to"),
    ({"budget": "traced", "max_candidates": 0}, "max_candidates must be at least 1"),
    ({"ray_epsilon": 1e300}, "ray_epsilon must be <="),
    ({"ray_epsilon": math.nan}, "ray_epsilon must be a finite number"),
]


@pytest.mark.parametrize("overrides, message", BAD_CALLS, ids=[m for _, m in BAD_CALLS])
def test_bad_gather_arguments(overrides: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        _gather(**overrides)


def test_requires_grad_is_detached_with_a_note() -> None:
    from torch_affinity import validation

    validation._warned.discard("requires_grad")
    p = torch.zeros(2, 3, requires_grad=True)
    with pytest.warns(UserWarning, match="requires grad"):
        result = _gather(positions=p)
    assert_gather_ok(result)


def test_big_endian_arrays_are_accepted() -> None:
    p = np.zeros((2, 3), ">f8")
    n = np.tile(np.array([0, 0, 1], ">f4"), (2, 1))
    assert_gather_ok(_gather(positions=p, normals=n))
    env = EnvironmentMap(np.ones((4, 8, 3), ">f4"))
    assert float(env.radiance.min()) == 1.0


def test_scene_arguments() -> None:
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float64)
    with pytest.raises(ValueError, match=r"occluder radiance must have shape \(1, 3\)"):
        Scene(v, [[0, 1, 2]], radiance=np.ones(5))
    with pytest.raises(ValueError, match="outside 0..2"):
        Scene(v, np.array([[0, 1, 2**31 + 1]], np.int64))
    with pytest.raises(ValueError, match="threads must be at least 1"):
        Scene(v, [[0, 1, 2]], threads=-4)
    with pytest.raises(ValueError, match="faces must be integers"):
        Scene(v, np.array([[0, 1, 2.5]]))


def test_constant_map_from_a_list() -> None:
    assert EnvironmentMap.constant([1, 2, 3]).radiance[0, 0].tolist() == [1.0, 2.0, 3.0]
    with pytest.raises(ValueError, match="constant radiance"):
        EnvironmentMap.constant([1, 2])


def test_adaptive_with_mis_power_names_the_budget() -> None:
    from torch_affinity.samplers import PowerMISSampler

    sampler = PowerMISSampler(EnvironmentSampler(ENV), CosineSampler(ENV))
    with pytest.raises(ValueError, match="budget 'traced'.*one ray per candidate"):
        gather_irradiance(None, torch.zeros(1, 3), up(), sampler, 4, budget="traced")


def test_camera_too_large_is_refused_before_allocating() -> None:
    with pytest.raises(ValueError, match="camera width must be at most"):
        PinholeCamera((0, -3, 2), (0, 0, 0), (0, 0, 1), 40.0, 100000, 100000)
    with pytest.raises(ValueError, match="GiB"):
        PinholeCamera((0, -3, 2), (0, 0, 0), (0, 0, 1), 40.0, 30000, 30000)


def test_radiance_stays_with_its_mesh_when_an_empty_mesh_is_dropped() -> None:
    """An empty mesh before an emitting one: the radiance must not slide onto the wrong mesh."""
    empty = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), process=False)
    lamp = quad((0.0, 0.0, 1.0), 0.5)
    scene = Scene.from_trimesh([empty, lamp], radiance=np.array([[0.0, 0.0, 0.0], [7.0, 7.0, 7.0]]))
    hit, L = scene.hit_radiance(torch.tensor([[0.0, 0.0, 0.0]]), torch.tensor([[0.0, 0.0, 1.0]]))
    assert hit.tolist() == [1] and L.tolist() == [[7.0, 7.0, 7.0]]
    with pytest.raises(ValueError, match="2 RGB triples"):
        Scene.from_trimesh([empty, lamp], radiance=np.ones(3))
