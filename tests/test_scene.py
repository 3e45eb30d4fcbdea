"""Embree occluders: loading (.ply/.obj/.glb, multi-part scenes), queries, radiance, errors, offsets."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from torch_affinity.scene import _MIN_CHUNK, DEFAULT_RAY_EPSILON, Scene, offset_origins, unoccludable

DOWN = (0.0, 0.0, -1.0)


def rays(origins, directions) -> tuple[torch.Tensor, torch.Tensor]:
    o = torch.tensor(origins, dtype=torch.float32).reshape(-1, 3)
    d = torch.nn.functional.normalize(torch.tensor(directions, dtype=torch.float32).reshape(-1, 3), dim=1)
    return o, d


def random_rays(n: int, seed: int, spread: float = 2.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays from a box around the origin aimed at random points near it (hits and misses)."""
    g = torch.Generator().manual_seed(seed)
    o = (torch.rand(n, 3, generator=g) * 2 - 1) * 3 * spread
    target = (torch.rand(n, 3, generator=g) * 2 - 1) * spread
    return o, torch.nn.functional.normalize(target - o, dim=1)


def unit_box() -> trimesh.Trimesh:
    return trimesh.creation.box()  # extents 1, centred at the origin


def asymmetric_mesh() -> trimesh.Trimesh:
    """A lumpy, off-centre mesh: a sphere and a box fused, so rays discriminate its placement."""
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.8)
    s.apply_translation([0.3, -0.2, 0.5])
    b = trimesh.creation.box(extents=[1.5, 0.3, 0.4], transform=trimesh.transformations.translation_matrix([-0.6, 0.4, -0.3]))
    return trimesh.util.concatenate([s, b])


# --------------------------------------------------------------------------------------------
# Loading files


@pytest.mark.parametrize("ext", ["ply", "obj", "glb"])
def test_from_file_round_trip(tmp_path, ext: str) -> None:
    mesh = asymmetric_mesh()
    path = tmp_path / f"mesh.{ext}"
    mesh.export(path)
    loaded = Scene.from_file(path, threads=1)
    reference = Scene.from_trimesh(mesh, threads=1)
    assert loaded.n_triangles == reference.n_triangles == len(mesh.faces)
    o, d = random_rays(4000, seed=7)
    a, b = loaded.occluded(o, d), reference.occluded(o, d)
    assert 0.1 < float(b.float().mean()) < 0.9  # the rays discriminate
    assert torch.equal(a, b)


def test_from_file_accepts_str_path(tmp_path) -> None:
    path = tmp_path / "box.ply"
    unit_box().export(path)
    assert Scene.from_file(str(path)).n_triangles == 12


def test_multi_part_glb_applies_node_transforms(tmp_path) -> None:
    # Part A: a box baked at x = -10 (identity node transform).
    a = trimesh.creation.box(extents=[1, 1, 1], transform=trimesh.transformations.translation_matrix([-10, 0, 0]))
    # Part B: a rod along X at the origin in its own frame, placed by its node transform:
    # rotated 90 degrees about Z (so it lies along Y) and moved to (0, 10, 0).
    b = trimesh.creation.box(extents=[4.0, 0.5, 0.5])
    T = trimesh.transformations.translation_matrix([0, 10, 0]) @ trimesh.transformations.rotation_matrix(math.pi / 2, [0, 0, 1])
    scene = trimesh.Scene()
    scene.add_geometry(a)
    scene.add_geometry(b, transform=T)
    path = tmp_path / "parts.glb"
    scene.export(path)

    loaded = Scene.from_file(path, threads=1)
    assert loaded.n_triangles == 24
    assert int(loaded.mesh_ids.max()) == 1  # two parts kept apart
    o, d = rays(
        [
            [-10, 0, 5],  # part A
            [0, 10, 5],  # centre of transformed B
            [0, 11.5, 5],  # along transformed B's length (Y)
            [0, 0, 5],  # where untransformed B would be
            [1.5, 0, 5],  # along untransformed B's length (X)
            [1.5, 10, 5],  # where B would be if only translated, not rotated
        ],
        [DOWN] * 6,
    )
    assert loaded.occluded(o, d).tolist() == [1, 1, 1, 0, 0, 0]
    # Same answers as the in-memory trimesh scene.
    assert torch.equal(Scene.from_trimesh(scene, threads=1).occluded(o, d), loaded.occluded(o, d))


# --------------------------------------------------------------------------------------------
# occluded()


def test_occluded_known_rays_unit_box() -> None:
    scene = Scene.from_trimesh(unit_box(), threads=1)
    o, d = rays(
        [[0, 0, 5], [0, 0, 5], [2, 0, 5], [0.4, -0.4, 5], [-5, 0.2, 0.1], [-5, 0.2, 0.1], [0, 0, 0], [0, 0, 0.6], [0, 0, 0.6]],
        [DOWN, [0, 0, 1], DOWN, DOWN, [1, 0, 0], [-1, 0, 0], [0.3, 0.5, 0.7], [0, 0, 1], DOWN],
    )
    hit = scene.occluded(o, d)
    assert hit.dtype == torch.int32 and hit.shape == (9,)
    assert hit.tolist() == [1, 0, 0, 1, 1, 0, 1, 0, 1]


def test_occluded_accepts_float64_input() -> None:
    scene = Scene.from_trimesh(unit_box(), threads=1)
    o, d = rays([[0, 0, 5], [2, 0, 5]], [DOWN, DOWN])
    assert scene.occluded(o.double(), d.double()).tolist() == [1, 0]


def test_occluded_empty_input() -> None:
    scene = Scene.from_trimesh(unit_box(), threads=1)
    hit = scene.occluded(torch.zeros(0, 3), torch.zeros(0, 3))
    assert hit.shape == (0,) and hit.dtype == torch.int32
    occ, rad = scene.hit_radiance(torch.zeros(0, 3), torch.zeros(0, 3))
    assert occ.shape == (0,) and occ.dtype == torch.int32
    assert rad.shape == (0, 3) and rad.dtype == torch.float32


@pytest.mark.parametrize("n", [2 * _MIN_CHUNK, 2 * _MIN_CHUNK + 4321])
def test_large_batches_match_single_thread(n: int) -> None:
    mesh = asymmetric_mesh()
    single = Scene.from_trimesh(mesh, threads=1)
    pooled = Scene.from_trimesh(mesh, threads=4)
    assert pooled._pool is not None and single._pool is None
    o, d = random_rays(n, seed=11)
    a, b = single.occluded(o, d), pooled.occluded(o, d)
    assert a.dtype == b.dtype == torch.int32 and b.shape == (n,)
    assert 0.1 < float(a.float().mean()) < 0.9
    assert torch.equal(a, b)
    # The closest-hit query is split the same way.
    emissive = [mesh, trimesh.creation.box(transform=trimesh.transformations.translation_matrix([0, 0, -2.5]))]
    rad = [[1, 2, 3], [4, 5, 6]]
    h1, r1 = Scene.from_trimesh(emissive, rad, threads=1).hit_radiance(o, d)
    h4, r4 = Scene.from_trimesh(emissive, rad, threads=3).hit_radiance(o, d)
    assert torch.equal(h1, h4) and torch.equal(r1, r4)


# --------------------------------------------------------------------------------------------
# hit_radiance()


def two_meshes() -> tuple[trimesh.Trimesh, trimesh.Trimesh]:
    # Different face counts, so a per-mesh (local) primitive id would index the wrong faces.
    a = trimesh.creation.icosphere(subdivisions=2, radius=1.0)  # 320 faces
    a.apply_translation([-3, 0, 0])
    b = trimesh.creation.box(extents=[2, 2, 2], transform=trimesh.transformations.translation_matrix([3, 0, 0]))
    return a, b


@pytest.mark.parametrize("engine", ["native", "torch"])
def test_a_gather_builds_only_its_engines_embree_scene(engine: str) -> None:
    """The native engine queries its own Embree scene and the torch engine embreex's: each is
    built on first use, so a gather builds one BVH (and both engines then agree on the scene)."""
    import torch_affinity as ta

    scene = Scene.from_trimesh(asymmetric_mesh())
    assert scene._native is None and scene._embreex is None
    pos = torch.tensor([[0.0, 0.0, -2.0], [2.0, 0.0, 0.0]])
    nrm = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    env = ta.EnvironmentMap(torch.ones(8, 16, 3))
    r = ta.gather_irradiance(scene, pos, nrm, ta.EnvironmentSampler(env), 64, engine=engine)
    assert (scene._native is not None, scene._embreex is not None) == ((True, False) if engine == "native" else (False, True))
    assert r.traced.sum() > 0 and bool((r.irradiance[0] < r.irradiance[1]).all())  # the first point faces the mesh


def test_a_gather_on_arrays_does_not_import_trimesh() -> None:
    """trimesh (and the SciPy it loads, 0.9 s) is imported only to read or merge meshes: a new
    process that builds a Scene from arrays and gathers never imports it."""
    import subprocess
    import sys

    code = (
        "import sys, numpy as np, torch, torch_affinity as ta\n"
        "v = np.array([[-1, -1, 1], [1, -1, 1], [0, 1, 1]], np.float32); f = np.array([[0, 1, 2]])\n"
        "env = ta.EnvironmentMap(torch.ones(8, 16, 3))\n"
        "r = ta.gather_irradiance(ta.Scene(v, f), torch.zeros(4, 3), torch.tensor([[0.0, 0.0, 1.0]]).expand(4, 3), ta.EnvironmentSampler(env), 32)\n"
        "assert (r.irradiance < torch.pi).all() and 'trimesh' not in sys.modules, sorted(m for m in sys.modules if 'trimesh' in m)\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr


def test_hit_radiance_two_meshes() -> None:
    a, b = two_meshes()
    scene = Scene.from_trimesh([a, b], radiance=[[1, 2, 3], [0, 0, 0]], threads=1)
    assert scene.emissive
    o, d = rays([[-3, 0, 5], [3, 0, 5], [0, 0, 5]], [DOWN] * 3)
    occ, rad = scene.hit_radiance(o, d)
    assert occ.dtype == torch.int32 and rad.dtype == torch.float32 and rad.shape == (3, 3)
    assert occ.tolist() == [1, 1, 0]
    assert rad.tolist() == [[1, 2, 3], [0, 0, 0], [0, 0, 0]]
    assert torch.equal(occ, scene.occluded(o, d))


def test_hit_radiance_second_mesh_every_face() -> None:
    """Rays from all around each mesh hit all its faces; each returns that mesh's radiance."""
    a, b = two_meshes()
    scene = Scene.from_trimesh([a, b], radiance=[[1, 2, 3], [4, 5, 6]], threads=1)
    g = torch.Generator().manual_seed(3)
    for mesh, expected in ((a, [1, 2, 3]), (b, [4, 5, 6])):
        centre = torch.tensor(mesh.centroid, dtype=torch.float32)
        d = torch.nn.functional.normalize(torch.randn(3000, 3, generator=g), dim=1)
        o = centre - 2.5 * d
        occ, rad = scene.hit_radiance(o, d)
        assert occ.all()
        assert torch.equal(rad, torch.tensor(expected, dtype=torch.float32).expand(3000, 3))
        # The rays hit (nearly) every face of this mesh, not just a few.
        prim = scene._embree.run(o.numpy(), d.numpy(), query="INTERSECT")
        assert len(np.unique(prim)) > 0.9 * len(mesh.faces)


def test_hit_radiance_closest_hit_wins() -> None:
    a, b = two_meshes()
    scene = Scene.from_trimesh([a, b], radiance=[[1, 0, 0], [0, 1, 0]], threads=1)
    o, d = rays([[-10, 0, 0], [10, 0, 0]], [[1, 0, 0], [-1, 0, 0]])
    occ, rad = scene.hit_radiance(o, d)
    assert occ.tolist() == [1, 1]
    assert rad.tolist() == [[1, 0, 0], [0, 1, 0]]


def test_black_scene_is_not_emissive() -> None:
    scene = Scene.from_trimesh(list(two_meshes()), threads=1)
    assert not scene.emissive
    assert scene.radiance.shape == (2, 3) and not scene.radiance.any()


def test_trimesh_scene_radiance_order_is_dump_order() -> None:
    a, b = two_meshes()
    ts = trimesh.Scene()
    ts.add_geometry(a, node_name="a", geom_name="a")
    ts.add_geometry(b, node_name="b", geom_name="b")
    scene = Scene.from_trimesh(ts, radiance=[[1, 2, 3], [4, 5, 6]], threads=1)
    dumped = ts.dump()
    o = torch.tensor(np.stack([m.centroid for m in dumped]) + [0, 0, 5], dtype=torch.float32)
    _, rad = scene.hit_radiance(o, torch.tensor([DOWN, DOWN]))
    assert rad.tolist() == [[1, 2, 3], [4, 5, 6]]


# --------------------------------------------------------------------------------------------
# Errors


def test_empty_meshes_rejected() -> None:
    with pytest.raises(ValueError, match="empty"):
        Scene.from_trimesh(trimesh.Trimesh())
    with pytest.raises(ValueError, match="empty"):
        Scene.from_trimesh(trimesh.Trimesh(vertices=np.random.default_rng(0).random((5, 3)), faces=np.zeros((0, 3), int), process=False))
    with pytest.raises(ValueError, match="empty"):
        Scene.from_trimesh([])
    with pytest.raises(ValueError, match="empty"):
        Scene(np.zeros((3, 3)), np.zeros((0, 3), int))


def test_degenerate_rejected() -> None:
    v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2], [3, 3, 1], [0, 0, 0]])
    with pytest.raises(ValueError, match="degenerate"):
        Scene(v, f)
    with pytest.raises(ValueError, match="degenerate"):
        Scene.from_trimesh(trimesh.Trimesh(v, f, process=False))
    # One good triangle among degenerate ones is enough, wherever it is (the test goes in chunks).
    Scene(v, np.concatenate([f, [[0, 1, 3]]]), threads=1)
    many = np.tile(f, (3000, 1))  # 9000 degenerate faces: more than two chunks
    with pytest.raises(ValueError, match="degenerate"):
        Scene(v, many)
    Scene(v, np.concatenate([many, [[0, 1, 3]]]), threads=1)


def test_nan_vertex_rejected() -> None:
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [np.nan, 0, 0]], float)
    f = np.array([[0, 1, 2], [1, 2, 3]])
    with pytest.raises(ValueError, match="non-finite"):
        Scene(v, f)
    with pytest.raises(ValueError, match="non-finite"):
        Scene.from_trimesh(trimesh.Trimesh(v, f, process=False))
    v[3, 0] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        Scene(v, f)


def test_bad_faces_and_shapes_rejected() -> None:
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    with pytest.raises(ValueError, match="outside"):
        Scene(v, np.array([[0, 1, 3]]))
    with pytest.raises(ValueError, match="outside"):
        Scene(v, np.array([[0, 1, -1]]))
    with pytest.raises(ValueError, match=r"\(V, 3\)"):
        Scene(v[:, :2], np.array([[0, 1, 2]]))


def test_missing_file(tmp_path) -> None:
    path = tmp_path / "nope" / "missing.glb"
    with pytest.raises(FileNotFoundError, match="missing.glb") as info:
        Scene.from_file(path)
    assert str(path) in str(info.value)


def test_garbage_ply(tmp_path) -> None:
    path = tmp_path / "garbage.ply"
    path.write_text("this is not a ply file\n1 2 3\n")
    with pytest.raises(ValueError) as info:
        Scene.from_file(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("ext", ["ply", "obj"])
def test_file_without_faces(tmp_path, ext: str) -> None:
    path = tmp_path / f"points.{ext}"
    if ext == "ply":
        trimesh.Trimesh(vertices=np.random.default_rng(1).random((5, 3)), faces=np.zeros((0, 3), int), process=False).export(path)
    else:
        path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(ValueError, match="empty") as info:
        Scene.from_file(path)
    assert str(path) in str(info.value)


def test_bad_occluder_radiance() -> None:
    a, b = two_meshes()
    with pytest.raises(ValueError, match="radiance"):
        Scene.from_trimesh([a, b], radiance=[[1, 2, 3], [0, -0.5, 0]])
    with pytest.raises(ValueError, match="radiance"):
        Scene.from_trimesh([a, b], radiance=[[1, 2, 3], [0, np.nan, 0]])
    with pytest.raises(ValueError, match="radiance"):
        Scene.from_trimesh([a, b], radiance=[[1, 2, 3], [0, np.inf, 0]])
    with pytest.raises(ValueError, match="radiance"):
        Scene.from_trimesh([a, b], radiance=[[1, 2, 3]])  # one triple for two meshes


def test_what_is_not_a_mesh_is_named() -> None:
    a, b = two_meshes()
    with pytest.raises(ValueError, match=r"geometry\[1\] is a str, not a trimesh.Trimesh"):
        Scene.from_trimesh([a, "x"])
    with pytest.raises(ValueError, match="occluder radiance must be numbers"):
        Scene.from_trimesh([a, b], radiance=["a", "b", "c", "d", "e", "f"])
    with pytest.raises(ValueError, match=r"mesh_ids must number the meshes from 0, below 320 \(the faces"):
        Scene(a.vertices, a.faces, mesh_ids=np.full(len(a.faces), 10**12))  # (not a 10 TiB radiance table)
    # More meshes than faces (some of them empty) with a radiance row each are fine.
    ids = np.zeros(len(a.faces), np.int64)
    ids[-1] = 400
    assert Scene(a.vertices, a.faces, mesh_ids=ids, radiance=np.zeros((401, 3))).emissive is False


def test_file_negative_radiance(tmp_path) -> None:
    path = tmp_path / "box.obj"
    unit_box().export(path)
    with pytest.raises(ValueError, match="radiance"):
        Scene.from_file(path, radiance=[[-1, 0, 0]])


# --------------------------------------------------------------------------------------------
# offset_origins


def test_offset_scales_with_own_coordinates() -> None:
    p = torch.tensor([[0.1, 0.2, 0.0], [100.0, 0.0, 0.0], [-3.0, 100.0, 2.0], [0.5, -0.5, 0.25], [0.0, 0.0, -250.0]])
    n = torch.tensor([[0.0, 0.0, 1.0]] * 4 + [[1.0, 0.0, 0.0]])
    o = offset_origins(p, n)
    assert o.dtype == torch.float32 and o.shape == (5, 3)
    offset = (o.double() - p.double()).norm(dim=1)
    # max(floor, 64 ulps of float32 max|p|): ulp(0.2) = 2^-25, ulp(100) = 2^-17, ulp(250) = 2^-16.
    expected = torch.tensor([max(DEFAULT_RAY_EPSILON, 64 * 2.0**-25), 64 * 2.0**-17, 64 * 2.0**-17, DEFAULT_RAY_EPSILON, 64 * 2.0**-16], dtype=torch.float64)
    torch.testing.assert_close(offset, expected, rtol=1e-2, atol=0)
    # Along the normal.
    torch.testing.assert_close((o.double() - p.double()) / offset[:, None], n.double(), rtol=1e-3, atol=1e-3)


def test_offset_custom_epsilon_and_float64_input() -> None:
    p = torch.tensor([[100.0, 0.0, 0.0]], dtype=torch.float64)
    n = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    o = offset_origins(p, n, epsilon=1e-1)  # the absolute floor exceeds 64 ulps of 100
    assert o.dtype == torch.float32
    assert float(o[0, 2]) == pytest.approx(0.1, rel=1e-6)
    assert float(o[0, 0]) == 100.0


def test_offset_shadow_edge_near_origin_with_large_ground() -> None:
    """A 200-unit ground does not push shadow rays near the origin far off the surface."""
    from torch_affinity.scenes import ground_plane

    blocker = trimesh.creation.box(extents=[1, 1, 1], transform=trimesh.transformations.translation_matrix([0, 0, 0.5 + 2e-3]))
    scene = Scene.from_trimesh([ground_plane(200.0), blocker], threads=1)
    p = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [50.0, 50.0, 0.0]])
    n = torch.tensor([[0.0, 0.0, 1.0]] * 3)
    d = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    o = offset_origins(p, n)
    # Straight up under the blocker: occluded; sideways just above the ground (z = 1e-4,
    # below the blocker's bottom at 2e-3) and up from far away: free. Not hitting the ground.
    assert scene.occluded(o, d).tolist() == [1, 0, 0]


# --------------------------------------------------------------------------------------------
# unoccludable


def test_unoccludable_points_are_those_with_the_scene_behind_them() -> None:
    """A point is flagged when the whole scene lies behind the plane through its ray origin, and
    then no ray into its hemisphere hits anything (checked with Embree on many directions)."""
    ground = trimesh.creation.box(extents=(4.0, 4.0, 0.2))
    ground.apply_translation((0.0, 0.0, -0.1))  # top face at z = 0
    block = trimesh.creation.box(extents=(0.5, 0.5, 0.5))
    block.apply_translation((1.0, 1.0, 0.25))  # top face at z = 0.5
    scene = Scene.from_trimesh([ground, block])
    p = torch.tensor([[1.0, 1.0, 0.5], [-1.0, -1.0, 0.0], [-1.0, -1.0, -0.2], [1.0, 1.0, 0.5], [1.0, 2.0, 0.0]], dtype=torch.float64)
    n = torch.tensor([[0, 0, 1], [0, 0, 1], [0, 0, -1], [0.6, 0, 0.8], [0, 1, 0]], dtype=torch.float64)
    o = offset_origins(p, n)
    # On the block's top, up: free. On the ground, up: the block is above. Under the ground: free.
    # On the block's top, tilted: the ground's far edge is above its plane. On the ground's edge facing out: free.
    assert unoccludable(scene, o, n).tolist() == [True, False, True, False, True]
    assert unoccludable(None, o, n).all()
    # Every ray into a flagged point's hemisphere escapes.
    g = torch.Generator().manual_seed(3)
    d = torch.nn.functional.normalize(torch.randn(4096, 3, generator=g, dtype=torch.float64), dim=1)
    for i in torch.nonzero(unoccludable(scene, o, n)).flatten().tolist():
        up = d * torch.sign(d @ n[i]).clamp_min(0)[:, None]
        up = up[(up @ n[i]) > 0]
        assert not scene.occluded(o[i].expand(len(up), 3).contiguous(), up.to(torch.float32)).any(), i
