"""The native engine against the torch reference: same decisions, same estimates.

Both engines draw the same numbers (pure functions of seed, point and counter) and repeat the
same arithmetic, so every point must get the same traced and candidate counts and estimates
equal to 1e-9 relative (the only difference is the order of float64 sums). Decisions could
differ only where a roulette uniform or a cosine lands within one rounding of its threshold
(probability ~1e-16 per candidate): none does on these seeds. Results must not depend on the
native group size or thread count at all.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

import torch_affinity as ta
from conftest import cli_fails
from torch_affinity import scenes
from torch_affinity.native import engine as native

RTOL = 1e-9


def samplers(env: ta.EnvironmentMap) -> dict:
    env_s, cos_s = ta.EnvironmentSampler(env), ta.CosineSampler(env)
    return {
        "env": lambda: ta.EnvironmentSampler(env),
        "cosine": lambda: ta.CosineSampler(env),
        "mis": lambda: ta.MixtureSampler(env_s, cos_s, 0.5),
        "efficient(env)": lambda: ta.AffinitySampler(ta.EnvironmentSampler(env)),
        "efficient(mis)": lambda: ta.AffinitySampler(ta.MixtureSampler(env_s, cos_s, 0.3)),
        "efficient(cosine)": lambda: ta.AffinitySampler(ta.CosineSampler(env), prior=1.0, floor=0.02),  # rarely rejects
        "paper(cosine)": lambda: ta.AffinitySampler(ta.CosineSampler(env), rule="paper", tol=2.0),
        "paper(env)": lambda: ta.AffinitySampler(ta.EnvironmentSampler(env), rule="paper"),
        "paper(mis)": lambda: ta.AffinitySampler(ta.MixtureSampler(env_s, cos_s), rule="paper", tol=4.0, round_size=8),
        "product": lambda: ta.ProductSampler(env),
        "product coarse": lambda: ta.ProductSampler(env, bins=4, cells=2),
        "product+cosine": lambda: ta.MixtureSampler(ta.ProductSampler(env), cos_s, 0.7),
        "efficient(product)": lambda: ta.AffinitySampler(ta.ProductSampler(env)),
        "efficient(env) group": lambda: ta.AffinitySampler(ta.EnvironmentSampler(env), share="group", share_size=8),
        "efficient(product) pilot": lambda: ta.AffinitySampler(ta.ProductSampler(env), share="pilot", share_size=8, pilot_candidates=12),
        "efficient(env) equal-area": lambda: ta.AffinitySampler(ta.EnvironmentSampler(env), cells="equal-area", resolution=8),
        "efficient(mis) equal-area group": lambda: ta.AffinitySampler(ta.MixtureSampler(env_s, cos_s, 0.5), cells="equal-area", share="group", resolution=4),
        "efficient(mis) group": lambda: ta.AffinitySampler(ta.MixtureSampler(env_s, cos_s, 0.5), share="group", resolution=8, prior=1.0),
        "paper(product+cosine)": lambda: ta.AffinitySampler(ta.MixtureSampler(ta.ProductSampler(env, bins=8), cos_s, 0.8), rule="paper"),
    }


def assert_same(a: ta.GatherResult, b: ta.GatherResult) -> None:
    assert torch.equal(a.candidates, b.candidates)
    assert torch.equal(a.traced, b.traced)
    torch.testing.assert_close(a.irradiance, b.irradiance, rtol=RTOL, atol=0)
    finite = torch.isfinite(b.variance)
    assert torch.equal(finite, torch.isfinite(a.variance))
    # Variances come from sums of squares minus a square: compare at the scale of the sums.
    scale = (b.irradiance.abs() ** 2 + b.variance.where(finite, 0.0)).clamp_min(1e-300)
    assert bool((((a.variance - b.variance).where(finite, 0.0).abs() / scale) < RTOL).all())
    assert not torch.isnan(a.irradiance).any() and not torch.isnan(a.variance).any()


@pytest.fixture(autouse=True)
def threads_even_for_small_gathers(monkeypatch) -> None:
    """These gathers are small; they still run on the worker threads they ask for (the serial
    shortcut for small gathers has its own test), so the thread tests keep their power."""
    monkeypatch.setattr(native, "SERIAL_CANDIDATES", 0)


@pytest.fixture(scope="module")
def room() -> scenes.BuiltinScene:
    return scenes.window_room(points_per_side=10)


@pytest.fixture(scope="module")
def shadow() -> scenes.BuiltinScene:
    return scenes.sphere_shadow(points_per_side=10)


@pytest.mark.parametrize("name", list(samplers(ta.EnvironmentMap.constant(1.0))))
@pytest.mark.parametrize("sequence", ["halton", "random"])
@pytest.mark.parametrize("budget", ["candidates", "traced"])
def test_native_equals_torch(room, shadow, name: str, sequence: str, budget: str) -> None:
    traced = traced_base = 0
    for built in (room, shadow):
        scene = built.scene()
        make = samplers(built.env)[name]
        kw = dict(seed=11, sequence=sequence, budget=budget)
        a = ta.gather_irradiance(scene, built.positions, built.normals, make(), 48, engine="native", **kw)
        b = ta.gather_irradiance(scene, built.positions, built.normals, make(), 48, engine="torch", **kw)
        assert_same(a, b)
        if name.startswith(("efficient(env", "efficient(mis", "paper")) and budget == "candidates":
            traced += int(a.traced.sum())
            traced_base += int(ta.gather_irradiance(scene, built.positions, built.normals, make().base, 48, **kw).traced.sum())
    if traced_base:
        assert traced < traced_base  # the roulette really rejected


def test_emitting_occluders_and_rotated_maps_agree() -> None:
    """Closest-hit queries (an emitting mesh) and a rotated map take other code paths."""
    env = ta.EnvironmentMap(scenes.sky_map(16), ta.rotation_to_world("y", 30.0))
    lamp = trimesh.creation.box(extents=(1.0, 1.0, 0.1))
    lamp.apply_translation((0.0, 0.0, 2.0))
    scene = ta.Scene.from_trimesh([lamp], radiance=np.array([[5.0, 4.0, 3.0]]))
    g = torch.Generator().manual_seed(3)
    pos = torch.rand(50, 3, generator=g) - 0.5
    pos[:, 2] = 0.0
    nrm = torch.nn.functional.normalize(torch.randn(50, 3, generator=g), dim=1)
    for make in samplers(env).values():
        assert_same(
            ta.gather_irradiance(scene, pos, nrm, make(), 40, seed=2, engine="native"),
            ta.gather_irradiance(scene, pos, nrm, make(), 40, seed=2, engine="torch"),
        )


def test_a_pilot_that_sees_an_emitting_mesh_agrees() -> None:
    """The pilot's rays that hit the lamp of the two-window room: their visibility is what came
    back against what the map predicted, in both engines (the reference once overwrote the
    prediction with the lamp's radiance, so those rays read as fully visible)."""
    built = scenes.two_window_room(points_per_side=12)
    scene = built.scene()
    env_s, cos_s = ta.EnvironmentSampler(built.env), ta.CosineSampler(built.env)
    for base in (ta.MixtureSampler(env_s, cos_s, 0.5), cos_s):
        runs = [ta.gather_irradiance(scene, built.positions, built.normals, ta.AffinitySampler(base, share="pilot"), 48, seed=9, engine=engine)
                for engine in ("native", "torch")]
        assert_same(*runs)


@pytest.mark.parametrize("sequence", ["halton", "random"])
def test_samples_drawn_in_batches_agree(room, shadow, monkeypatch, sequence: str) -> None:
    """Every map drawn in batches (``kernels.draw_batch``, a large map's path): the same
    decisions and estimates as the reference, for every sampler."""
    monkeypatch.setattr(native.K, "BATCH_PIXELS", 1)
    for built in (room, shadow):
        scene = built.scene()
        for budget in ("candidates", "traced"):
            for make in samplers(built.env).values():
                kw = dict(seed=5, sequence=sequence, budget=budget)
                a = ta.gather_irradiance(scene, built.positions, built.normals, make(), 40, engine="native", **kw)
                assert_same(a, ta.gather_irradiance(scene, built.positions, built.normals, make(), 40, engine="torch", **kw))


def test_a_large_rotated_map_with_black_pixels_agrees(room) -> None:
    """A map of more than ``kernels.BATCH_PIXELS`` pixels (drawn in batches, by the environment
    and the product samplers), rotated, with a black patch (rays toward it are counted untraced)."""
    rgb = scenes.sky_map(160)
    rgb[20:40, 50:90] = 0.0
    env = ta.EnvironmentMap(rgb, ta.rotation_to_world("y", 47.0))
    assert env.height * env.width > native.K.BATCH_PIXELS
    scene = room.scene()
    env_s, cos_s = ta.EnvironmentSampler(env), ta.CosineSampler(env)
    group_mis = ta.AffinitySampler(ta.MixtureSampler(env_s, cos_s, 0.5), share="group")
    product = ta.ProductSampler(env)
    for sampler in (env_s, ta.MixtureSampler(env_s, cos_s, 0.4), ta.AffinitySampler(env_s), group_mis, product, ta.MixtureSampler(product, cos_s, 0.6)):
        kw = dict(seed=8, budget="traced")
        a = ta.gather_irradiance(scene, room.positions, room.normals, sampler, 48, engine="native", **kw)
        assert_same(a, ta.gather_irradiance(scene, room.positions, room.normals, sampler, 48, engine="torch", **kw))


def test_compilation_is_announced_for_new_kinds_of_gather_only(room, monkeypatch, capsys) -> None:
    """The compiled loop's arguments of a gather: known types (in Numba's cache once the gather
    ran) get no message, types it was never compiled for (a float where a counter goes) get one."""
    announce, seen = native._announce_compilation, []
    monkeypatch.setattr(native, "_announce_compilation", seen.append)
    ta.gather_irradiance(room.scene(), room.positions, room.normals, ta.EnvironmentSampler(room.env), 8, seed=0, engine="native")
    capsys.readouterr()
    monkeypatch.setattr(native, "_announced", set())
    announce(seen[0])
    assert "compiling" not in capsys.readouterr().err
    monkeypatch.setattr(native, "_announced", set())
    announce((1.5,) + seen[0][1:])
    assert "compiling the native engine" in capsys.readouterr().err


def test_a_rule_changed_after_a_gather_is_the_rule_that_runs(room) -> None:
    """The native description of a rule is built once for each set of its parameters (its cell
    tables cost about 0.1 ms a gather): a sampler whose rule is changed after a gather runs the
    changed rule, exactly as a sampler built with it does, and the unchanged one runs as before."""
    scene, p, n = room.scene(), room.positions, room.normals

    def gather(sampler: ta.AffinitySampler) -> ta.GatherResult:
        return ta.gather_irradiance(scene, p, n, sampler, 64, seed=3)

    changed = ta.AffinitySampler(ta.EnvironmentSampler(room.env))
    results = [gather(changed)]
    for name, value in (("floor", 0.5), ("prior", 2.0)):
        setattr(changed.rule, name, value)
        results.append(gather(changed))
        assert not torch.equal(results[-2].traced, results[-1].traced), name  # (each change matters here)
    assert_same(results[-1], gather(ta.AffinitySampler(ta.EnvironmentSampler(room.env), floor=0.5, prior=2.0)))
    assert_same(results[0], gather(ta.AffinitySampler(ta.EnvironmentSampler(room.env))))


@pytest.mark.parametrize("engine", ["native", "torch"])
def test_points_nothing_can_occlude_settle_before_their_first_round(room, monkeypatch, engine: str) -> None:
    """With settling, a point whose rays nothing can occlude never adapts: flag every point of the
    room (falsely: walls occlude most rays) and the affinity sampler traces exactly its base's
    rays, with sharing too; adapt="always" ignores the flag. With sharing, a point settles only if
    every point of its share group is flagged: flag all but one point of each group of 8 and
    nothing changes."""
    from torch_affinity import torch_engine

    scene, p, n, env = room.scene(), room.positions, room.normals, room.env

    def gather(sampler) -> ta.GatherResult:
        return ta.gather_irradiance(scene, p, n, sampler, 64, seed=4, engine=engine)

    honest = {k: gather(s) for k, s in (("auto", ta.AffinitySampler(ta.EnvironmentSampler(env))),
                                          ("group", ta.AffinitySampler(ta.EnvironmentSampler(env), share="group", share_size=8)),
                                          ("always", ta.AffinitySampler(ta.EnvironmentSampler(env), adapt="always")))}
    def everything_free(scene, origins: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
        return torch.ones(origins.shape[0], dtype=torch.bool)

    monkeypatch.setattr(native, "unoccludable", everything_free)
    monkeypatch.setattr(torch_engine, "unoccludable", everything_free)
    base = gather(ta.EnvironmentSampler(env))
    assert int(honest["auto"].traced.sum()) < 0.8 * int(base.traced.sum())  # (it adapts when honest)
    for sampler in (ta.AffinitySampler(ta.EnvironmentSampler(env)), ta.AffinitySampler(ta.EnvironmentSampler(env), share="group", share_size=8)):
        flagged = gather(sampler)
        assert torch.equal(flagged.traced, base.traced) and torch.equal(flagged.candidates, base.candidates)
        torch.testing.assert_close(flagged.irradiance, base.irradiance, rtol=1e-12, atol=0)
    again = gather(ta.AffinitySampler(ta.EnvironmentSampler(env), adapt="always"))
    assert torch.equal(again.traced, honest["always"].traced) and torch.equal(again.irradiance, honest["always"].irradiance)

    def all_but_one_of_each_eight(scene, origins: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
        return torch.arange(origins.shape[0]) % 8 != 3  # (in the gather's order: the spatial order's groups)

    monkeypatch.setattr(native, "unoccludable", all_but_one_of_each_eight)
    monkeypatch.setattr(torch_engine, "unoccludable", all_but_one_of_each_eight)
    again = gather(ta.AffinitySampler(ta.EnvironmentSampler(env), share="group", share_size=8))
    assert torch.equal(again.traced, honest["group"].traced) and torch.equal(again.irradiance, honest["group"].irradiance)


@pytest.fixture(scope="module")
def clutter() -> scenes.BuiltinScene:
    return scenes.clutter(points_per_side=12)


@pytest.mark.parametrize("threads,group", [(1, 1), (1, 7), (2, 3), (2, 128), (3, 1000)])
@pytest.mark.parametrize("case", ["room efficient(mis)", "clutter efficient(env)", "clutter group of 5"])
def test_independent_of_threads_and_groups(room, clutter, case: str, threads: int, group: int) -> None:
    # In clutter some groups settle entirely and draw the base's larger rounds, at a point that
    # depends on which points share the group: the sums must not depend on the rounds.
    built = room if case.startswith("room") else clutter
    scene = built.scene()
    env = built.env
    make = {"room efficient(mis)": samplers(env)["efficient(mis)"], "clutter efficient(env)": samplers(env)["efficient(env)"],
            "clutter group of 5": lambda: ta.AffinitySampler(ta.EnvironmentSampler(env), share="group", share_size=5)}[case]
    ref = ta.gather_irradiance(scene, built.positions, built.normals, make(), 40, seed=11)
    got = ta.gather_irradiance(scene, built.positions, built.normals, make(), 40, seed=11, threads=threads, group_size=group)
    assert torch.equal(ref.irradiance, got.irradiance) and torch.equal(ref.variance, got.variance)
    assert torch.equal(ref.traced, got.traced) and torch.equal(ref.candidates, got.candidates)


def test_gathers_from_two_threads_at_once(room, shadow) -> None:
    """The native engine's worker threads are started once and shared: two gathers called at
    the same time from two threads (each on two workers) give what each gives alone."""
    import threading

    jobs = {
        "room": (room.scene(), room.positions, room.normals, samplers(room.env)["efficient(mis)"]),
        "shadow": (shadow.scene(), shadow.positions, shadow.normals, samplers(shadow.env)["efficient(env)"]),
    }
    alone = {k: ta.gather_irradiance(sc, p, n, make(), 96, seed=5, threads=2, group_size=8) for k, (sc, p, n, make) in jobs.items()}
    together: dict = {}
    start = threading.Barrier(len(jobs))

    def run(key: str) -> None:
        sc, p, n, make = jobs[key]
        sampler = make()
        start.wait()
        together[key] = ta.gather_irradiance(sc, p, n, sampler, 96, seed=5, threads=2, group_size=8)

    callers = [threading.Thread(target=run, args=(k,)) for k in jobs]
    for t in callers:
        t.start()
    for t in callers:
        t.join()
    for key in jobs:
        assert torch.equal(alone[key].irradiance, together[key].irradiance) and torch.equal(alone[key].traced, together[key].traced), key


@pytest.mark.parametrize("engine", ["native", "torch"])
def test_one_sampler_in_gathers_from_several_threads_at_once(shadow, engine: str) -> None:
    """One affinity sampler used by four gathers at once, of different point counts: each gives
    what it gives alone (the torch engine keeps its rule's state on the rule: they take turns)."""
    from concurrent.futures import ThreadPoolExecutor

    scene = shadow.scene()
    sampler = ta.AffinitySampler(ta.EnvironmentSampler(shadow.env))

    def job(k: int) -> ta.GatherResult:
        P = 100 if k % 2 else 37
        return ta.gather_irradiance(scene, shadow.positions[:P], shadow.normals[:P], sampler, 64, seed=k, engine=engine, threads=1)

    alone = [job(k) for k in range(4)]
    with ThreadPoolExecutor(4) as pool:
        together = list(pool.map(job, range(4)))
    for a, b in zip(alone, together):
        assert torch.equal(a.irradiance, b.irradiance) and torch.equal(a.traced, b.traced)


def test_worker_pools_are_kept_for_a_few_thread_counts(room) -> None:
    """Gathers on many thread counts give the same answers, and only the last
    ``KEPT_POOLS`` counts keep their worker threads."""
    scene, make = room.scene(), samplers(room.env)["env"]
    ref = ta.gather_irradiance(scene, room.positions, room.normals, make(), 32, seed=1, threads=2)
    for threads in (3, 4, 5, 6, 7, 2):
        r = ta.gather_irradiance(scene, room.positions, room.normals, make(), 32, seed=1, threads=threads)
        assert torch.equal(r.irradiance, ref.irradiance) and torch.equal(r.traced, ref.traced), threads
    assert len(native._pools) <= native.KEPT_POOLS and 2 in native._pools


def test_kept_workspaces_give_the_same_results(room, shadow) -> None:
    """The native engine keeps its group workspaces (maps, ray buffers) between gathers: a
    gather after others of the same and of other shapes (sharing, another map, another scene)
    is bit-identical to the first, and a settled group's base passes (the rule switched off)
    give the torch engine's answers."""
    scene = room.scene()
    made = samplers(room.env)
    first = ta.gather_irradiance(scene, room.positions, room.normals, made["efficient(env)"](), 128, seed=9)
    ta.gather_irradiance(shadow.scene(), shadow.positions, shadow.normals, samplers(shadow.env)["efficient(env)"](), 64, seed=3)
    for other in ("paper(env)", "env", "efficient(mis)", "efficient(env)"):  # the last two: the same workspace shape
        ta.gather_irradiance(scene, room.positions, room.normals, made[other](), 128, seed=3)
    again = ta.gather_irradiance(scene, room.positions, room.normals, made["efficient(env)"](), 128, seed=9)
    assert torch.equal(first.irradiance, again.irradiance) and torch.equal(first.variance, again.variance)
    assert torch.equal(first.traced, again.traced)
    sky = scenes.open_sky(points_per_side=8, env_height=32)
    sampler = ta.AffinitySampler(ta.EnvironmentSampler(sky.env))  # every point settles after its first round
    native_r = ta.gather_irradiance(sky.scene(), sky.positions, sky.normals, sampler, 256, seed=2, engine="native")
    assert_same(native_r, ta.gather_irradiance(sky.scene(), sky.positions, sky.normals, sampler, 256, seed=2, engine="torch"))


def test_alternating_samplers_keep_their_workspaces(room, monkeypatch) -> None:
    """Gathers that alternate between samplers of four workspace shapes (no rule, the efficient
    rule, shared learning, another map) make each workspace once and then reuse it, within the
    byte budget of the kept ones; the least recently used shape is the one let go."""
    scene, made = room.scene(), samplers(room.env)
    names = ("env", "efficient(env)", "efficient(env) group", "efficient(env) equal-area")
    for name in names:  # every shape made once
        ta.gather_irradiance(scene, room.positions, room.normals, made[name](), 64, seed=1, threads=1)
    created = []
    original = native._Workspace.__init__

    def counting(self, *shape):
        created.append(shape)
        original(self, *shape)

    monkeypatch.setattr(native._Workspace, "__init__", counting)
    for _ in range(3):
        for name in names:
            ta.gather_irradiance(scene, room.positions, room.normals, made[name](), 64, seed=1, threads=1)
    assert created == []
    assert 0 < native._kept_bytes <= native.KEPT_WORKSPACES_TOTAL
    monkeypatch.setattr(native, "KEPT_WORKSPACES_TOTAL", 1)  # room for the newest shape only
    ta.gather_irradiance(scene, room.positions, room.normals, made["env"](), 64, seed=1, threads=1)
    assert len(native._free_workspaces) == 1
    assert native._kept_bytes == sum(w.nbytes for kept in native._free_workspaces.values() for w in kept)


def test_a_worker_keeps_its_workspace_for_all_of_its_tasks(room, monkeypatch) -> None:
    """A gather cut into many tasks takes one workspace per worker thread, not one per task (a
    task in another thread's workspace would find its buffers in another core's cache), and
    gives them all back."""
    taken = []
    take = native._take_workspace

    def counting(shape):
        taken.append(shape)
        return take(shape)

    monkeypatch.setattr(native, "_take_workspace", counting)
    monkeypatch.setattr(native, "TASK_CANDIDATES", 1)  # a task per group
    sampler = ta.AffinitySampler(ta.EnvironmentSampler(room.env))
    kept = sum(len(v) for v in native._free_workspaces.values())
    r = ta.gather_irradiance(room.scene(), room.positions, room.normals, sampler, 64, seed=1, threads=2, group_size=8)
    assert len(room.positions) // 8 >= 8 and 1 <= len(taken) <= 2
    assert sum(len(v) for v in native._free_workspaces.values()) >= kept  # given back
    assert_same(r, ta.gather_irradiance(room.scene(), room.positions, room.normals, sampler, 64, seed=1, threads=1, group_size=8))


def test_small_gathers_run_on_the_calling_thread(room, monkeypatch) -> None:
    """A gather of at most ``SERIAL_CANDIDATES`` candidates (budgets summed, or caps with a traced
    budget) runs on the calling thread whatever ``threads`` says (handing tasks to the pool costs
    more than a second thread saves there), one more candidate on the pool; the same results."""
    monkeypatch.setattr(native, "SERIAL_CANDIDATES", 1 << 13)
    pooled = []
    run_tasks = native._run_tasks
    monkeypatch.setattr(native, "_run_tasks", lambda *a: (pooled.append(1), run_tasks(*a)))
    scene, sampler = room.scene(), ta.AffinitySampler(ta.EnvironmentSampler(room.env))
    P = len(room.positions)
    rays = torch.full((P,), (1 << 13) // P, dtype=torch.int64)
    rays[: (1 << 13) - int(rays.sum())] += 1  # exactly SERIAL_CANDIDATES in all
    serial = ta.gather_irradiance(scene, room.positions, room.normals, sampler, rays, seed=5, threads=2)
    assert int(serial.candidates.sum()) == 1 << 13 and not pooled
    rays[0] += 1
    pool = ta.gather_irradiance(scene, room.positions, room.normals, sampler, rays, seed=5, threads=2)
    assert pooled == [1]
    same = ta.gather_irradiance(scene, room.positions, room.normals, sampler, rays, seed=5, threads=1)
    assert_same(pool, same)
    traced = ta.gather_irradiance(scene, room.positions, room.normals, sampler, 8, budget="traced", max_candidates=(1 << 13) // P + 1, seed=5, threads=2)
    assert pooled == [1, 1] and int(traced.traced.sum()) <= 8 * P  # caps of 82 a point: 8200 > 8192


def _lines(a: np.ndarray) -> range:
    """The cache lines an array's bytes span."""
    start = a.ctypes.data
    return range(start // native.CACHE_LINE, (start + max(a.nbytes, 1) - 1) // native.CACHE_LINE + 1)


def test_loop_arrays_own_their_cache_lines(room, monkeypatch) -> None:
    """The arrays the compiled loop writes (per point: sums, counts; per thread: the workspace)
    and the per-point arrays it reads each start on a cache line and share none with another:
    which of them the allocator put side by side once decided whether two threads slowed each
    other down."""
    P = 1000  # (P, 3) float32 rows end inside a line
    seen: list[np.ndarray] = []
    run_groups, give_back = native.K.run_groups, native._give_back

    def recording(*args):
        seen.extend(a for a in args if isinstance(a, np.ndarray) and a.ndim and a.shape[0] == P)
        return run_groups(*args)

    def keeping(shape, ws):
        seen.extend(a for a in vars(ws).values() if isinstance(a, np.ndarray))
        give_back(shape, ws)

    monkeypatch.setattr(native.K, "run_groups", recording)
    monkeypatch.setattr(native, "_give_back", keeping)
    sampler = ta.AffinitySampler(ta.EnvironmentSampler(room.env), share="group")
    positions = torch.rand(P, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 0.5
    normals = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(P, 3).contiguous()
    ta.gather_irradiance(room.scene(), positions, normals, sampler, 32, seed=1, threads=2)
    arrays = list({id(a): a for a in seen}.values())
    assert len(arrays) >= 40  # per point: normals, origins, budgets, ids, weights, sums; two workspaces
    owner: dict[int, int] = {}
    for a in arrays:
        # A view of a padded byte buffer of its own (so not aligned by the allocator's luck).
        assert a.base is not None and a.base.dtype == np.uint8 and a.base.nbytes >= a.nbytes + native.CACHE_LINE, a.shape
        assert a.ctypes.data % native.CACHE_LINE == 0, a.shape
        for line in _lines(a):
            assert owner.setdefault(line, id(a)) == id(a), f"an array {a.shape} shares a cache line with another"
    copy = native._private_copy(positions[:7], np.float32)
    assert copy.ctypes.data % native.CACHE_LINE == 0 and np.array_equal(copy, positions[:7].numpy().astype(np.float32))
    assert not native._private((3, 5), np.int64).any()


def test_per_point_budgets_and_predicted(room) -> None:
    scene = room.scene()
    budgets = torch.arange(len(room.positions)) % 37 + 1
    for budget, rays in (("candidates", budgets), ("predicted", 24)):
        for make in (samplers(room.env)["efficient(env)"], samplers(room.env)["env"]):
            a = ta.gather_irradiance(scene, room.positions, room.normals, make(), rays, budget=budget, seed=8)
            b = ta.gather_irradiance(scene, room.positions, room.normals, make(), rays, budget=budget, seed=8, engine="torch")
            assert_same(a, b)
    assert torch.equal(a.candidates, a.candidates.clamp_min(24))


EXTREMES = {
    "tol 0": dict(rule="paper", tol=0.0),
    "tol 1e12": dict(rule="paper", tol=1e12),
    "resolution 1": dict(rule="paper", resolution=1, levels=1),
    "efficient resolution 1": dict(resolution=1),
    "round 1": dict(round_size=1),
    "round 10x budget": dict(round_size=320),
}


@pytest.mark.parametrize("name", list(EXTREMES))
def test_extremes_agree(shadow, name: str) -> None:
    scene = shadow.scene()
    make = lambda: ta.AffinitySampler(ta.EnvironmentSampler(shadow.env), **EXTREMES[name])  # noqa: E731
    assert_same(
        ta.gather_irradiance(scene, shadow.positions, shadow.normals, make(), 32, seed=1),
        ta.gather_irradiance(scene, shadow.positions, shadow.normals, make(), 32, seed=1, engine="torch"),
    )


def test_one_pixel_sun_grazing_normals_and_tiny_batches() -> None:
    built = scenes.one_pixel_sun(points_per_side=4)
    scene = built.scene()
    tilt = 1e-7
    grazing = torch.tensor([[math.sqrt(1 - tilt**2), 0.0, tilt], [0.0, -1.0, 1e-12], [0.0, 0.0, -1.0]])
    cases = [
        (built.positions, built.normals),
        (torch.zeros(3, 3), grazing),
        (built.positions[:1], built.normals[:1]),
        (built.positions[:0], built.normals[:0]),
    ]
    for pos, nrm in cases:
        for make in samplers(built.env).values():
            for rays in (1, 17):
                a = ta.gather_irradiance(scene, pos, nrm, make(), rays, seed=5)
                b = ta.gather_irradiance(scene, pos, nrm, make(), rays, seed=5, engine="torch")
                assert_same(a, b)


def test_closed_box_is_exactly_dark() -> None:
    box = trimesh.creation.box(extents=(4.0, 4.0, 4.0))
    box.invert()  # normals inwards: rays from inside hit it either way
    scene = ta.Scene.from_trimesh([box])
    env = ta.EnvironmentMap(scenes.sky_map(16))
    pos = torch.zeros(8, 3)
    nrm = torch.nn.functional.normalize(torch.randn(8, 3, generator=torch.Generator().manual_seed(0)), dim=1)
    for make in samplers(env).values():
        r = ta.gather_irradiance(scene, pos, nrm, make(), 64, seed=0)
        assert torch.equal(r.irradiance, torch.zeros_like(r.irradiance))
        assert torch.equal(r.variance, torch.zeros_like(r.variance))


def test_engine_choice() -> None:
    env = ta.EnvironmentMap.constant(1.0)
    pos, nrm = torch.zeros(2, 3), torch.tensor([[0.0, 0.0, 1.0]] * 2)
    power = ta.PowerMISSampler(ta.EnvironmentSampler(env), ta.CosineSampler(env))
    assert not native.supports(power)
    r = ta.gather_irradiance(None, pos, nrm, power, 8)  # runs on the torch engine by default
    assert torch.equal(r.candidates, torch.full((2,), 8))
    with pytest.raises(ValueError, match="native engine cannot run PowerMISSampler"):
        ta.gather_irradiance(None, pos, nrm, power, 8, engine="native")
    # A one-sample mixture with the cosine sampler first is none of "multi-ray, user-defined
    # sampler or rating" (the message before): it says which mixtures the loop runs.
    with pytest.raises(ValueError, match="native engine cannot run MixtureSampler: .* of one map with the map technique first and the cosine sampler second"):
        ta.gather_irradiance(None, pos, nrm, ta.MixtureSampler(ta.CosineSampler(env), ta.ProductSampler(env), 0.5), 8, engine="native")
    with pytest.raises(ValueError, match="engine must be one of .native., .torch., got .gpu."):
        ta.gather_irradiance(None, pos, nrm, ta.CosineSampler(env), 8, engine="gpu")
    custom = ta.AffinitySampler(ta.EnvironmentSampler(env), rule="paper", rating=lambda L, Le: torch.ones(L.shape[0], dtype=torch.float64))
    assert not native.supports(custom)
    assert native.supports(ta.AffinitySampler(ta.MixtureSampler(ta.EnvironmentSampler(env), ta.CosineSampler(env))))


def test_counters_beyond_int32_match_the_reference() -> None:
    """Counters past 2^31 (a point's 2^31-th candidate, or 2^31 candidates in all): the native
    numbers are the torch sequences' numbers (int64 arithmetic throughout, no wrap)."""
    from torch_affinity.native import kernels
    from torch_affinity.sequences import hash32, hash_uniform, radical_inverse, stream_key

    counters = torch.tensor([0, 1, 2**31 - 1, 2**31, 2**31 + 12345, 2**40 + 7], dtype=torch.int64)
    table = np.zeros((0, 2))
    for dim, base in ((0, 2), (1, 3)):
        want = radical_inverse(counters, base).numpy()
        got = np.array([kernels.halton(int(c), dim, table) for c in counters])
        assert np.array_equal(got, want)
    point = torch.tensor([3])
    want = hash_uniform(5, 8, point, counters, 0).numpy()
    key = stream_key(5, 8, 0)
    h = int(hash32(point ^ key))
    got = np.array([kernels.hash_unit(h, int(c)) for c in counters])
    assert np.array_equal(got, want)


def test_the_compiled_azimuth_turn_matches_libm() -> None:
    """The cosine sampler's azimuth: ``kernels.turn_cos_sin(u)`` is ``(cos, sin)(2 pi u)`` to 1e-15
    everywhere in [0, 1) (torch's own argument ``2 pi u`` is rounded to 7e-16), quadrant and octant
    edges and the last float below 1 included, and exact at the quadrants' starts."""
    from torch_affinity.native import kernels

    edges = [k / 8 + e for k in range(8) for e in (0.0, 2.0**-52, -(2.0**-53))]
    u = np.concatenate((np.clip(edges, 0.0, 1.0 - 2.0**-53), np.random.default_rng(4).random(20000)))
    got = np.array([kernels.turn_cos_sin(float(x)) for x in u])
    phi = torch.tensor(u, dtype=torch.float64) * (2 * math.pi)
    want = torch.stack((torch.cos(phi), torch.sin(phi)), 1).numpy()
    assert np.abs(got - want).max() < 1e-15
    assert [kernels.turn_cos_sin(x) for x in (0.0, 0.25, 0.5, 0.75)] == [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)]


def test_cli_engine_option(tmp_path, capsys) -> None:
    """``gather --engine torch`` and the default native engine write the same counts, and the
    option is read (the native engine refuses mis-power, in the command's terms)."""
    from torch_affinity.cli import main

    assert main(["example", str(tmp_path / "demo"), "--points-per-side", "4"]) == 0
    demo = tmp_path / "demo"
    outs = {}
    for engine in ("native", "torch"):
        out = tmp_path / f"{engine}.npz"
        argv = ["gather", "--env", str(demo / "env.exr"), "--mesh", str(demo / "scene.glb"), "--points", str(demo / "points.npz"),
                "--sampler", "affinity", "--rays", "32", "--engine", engine, "--threads", "1", "--out", str(out)]
        assert main(argv) == 0
        outs[engine] = np.load(out)
    assert np.array_equal(outs["native"]["traced"], outs["torch"]["traced"])
    cli_fails(["gather", "--env", str(demo / "env.exr"), "--points", str(demo / "points.npz"), "--sampler", "mis-power", "--rays", "4",
               "--engine", "native", "--out", str(tmp_path / "p.npz")], capsys, "--engine native cannot run --sampler mis-power")
    np.testing.assert_allclose(outs["native"]["irradiance"], outs["torch"]["irradiance"], rtol=RTOL, atol=0)


def test_big_maps_shrink_the_native_groups() -> None:
    """A 1024-row map is 64 MB a point: the native engine holds only a few of them per thread and
    still gives the reference's answer."""
    env = ta.EnvironmentMap(scenes.sky_map(16))
    pos = torch.zeros(6, 3)
    nrm = torch.tensor([[0.0, 0.0, 1.0]] * 6)
    make = lambda: ta.AffinitySampler(ta.EnvironmentSampler(env), resolution=1024)  # noqa: E731
    assert_same(ta.gather_irradiance(None, pos, nrm, make(), 8, seed=1), ta.gather_irradiance(None, pos, nrm, make(), 8, seed=1, engine="torch"))
    pixels = 2 * 1024 * 1024
    group, round_size = native.work_sizes(128, 10**6, 256, 16, pixels)
    assert group * pixels * 32 <= native.MAP_BYTES_PER_THREAD and group >= 1 and round_size == 16
    assert native.work_sizes(128, 10**6, 256, 16, 2 * 32 * 32) == (16, 16)  # the default map: 16 points' maps stay in cache
    assert native.work_sizes(128, 10**6, 256, 16, 2 * 128 * 128) == (native.MIN_GROUP, 16)
    assert native.work_sizes(128, 10**6, 256, None, 1) == (128, 128)  # no rule: about 16k rays a round
    group, round_size = native.work_sizes(128, 10**6, 10**6, 1 << 16, 1)
    assert group * round_size <= native.BUFFER_RAYS
    with pytest.raises(ValueError, match="more than the limit"):
        native.work_sizes(128, 10, 8, 16, (4 << 30) // 32 + 1)


def test_kernel_constants_are_the_references() -> None:
    """The compiled kernels keep their own copies of the reference's constants (Numba's cache would
    not see a change in another module): they must stay equal."""
    from torch_affinity.affinity_map import MIN_AFFINITY
    from torch_affinity.envmap import LUMINANCE_WEIGHTS
    from torch_affinity.native import kernels
    from torch_affinity.samplers.affinity import ALL_OF, BRIGHT_CELL, DARK_ACCEPTANCE, GROUP_DARK_ACCEPTANCE, LIT_REACH, MIN_VISIBLE, SHARE_KAPPA
    from torch_affinity.samplers.environment import INSIDE
    from torch_affinity.warp import TWO_PI

    assert (kernels.MIN_AFFINITY, kernels.INSIDE, kernels.TWO_PI) == (MIN_AFFINITY, INSIDE, TWO_PI)
    assert (kernels.ALL_OF, kernels.BRIGHT_CELL, kernels.MIN_VISIBLE, kernels.SHARE_KAPPA) == (ALL_OF, BRIGHT_CELL, MIN_VISIBLE, SHARE_KAPPA)
    assert (kernels.DARK_ACCEPTANCE, kernels.GROUP_DARK_ACCEPTANCE, kernels.LIT_REACH) == (DARK_ACCEPTANCE, GROUP_DARK_ACCEPTANCE, LIT_REACH)
    assert (kernels.LUM_R, kernels.LUM_G, kernels.LUM_B) == LUMINANCE_WEIGHTS
    assert kernels.MIX_TOP == 1.0 - 2.0**-53  # samplers.mixture._split's clamp


@pytest.mark.slow
def test_warmup_compiles_every_kind_of_gather(room, monkeypatch, capsys) -> None:
    """After ``python -m torch_affinity warmup``, no gather of any sampler, rule, budget or map
    size and no render compiles a version of the native engine it did not make (a kind missing
    from ``warmup.KINDS`` would)."""
    from torch_affinity.cli import main
    from torch_affinity.native import kernels
    from torch_affinity.native.warmup import KINDS

    assert main(["warmup"]) == 0
    out = capsys.readouterr().out
    assert out.count(" s\n") == len(KINDS) + 1 and "compiled for every kind of gather" in out  # (a line a kind, the ray queries)
    compiled = {f: set(f.signatures) for f in (kernels.run_groups, kernels.draw_round, kernels.update_round, kernels.trace_rays)}
    env = room.env
    big = ta.EnvironmentMap(torch.rand(256, 512, 3, generator=torch.Generator().manual_seed(0)))
    cosine = ta.CosineSampler(env)
    samplers = [
        ta.EnvironmentSampler(env), cosine, ta.MixtureSampler(ta.EnvironmentSampler(env), cosine, 0.5),
        ta.ProductSampler(env), ta.MixtureSampler(ta.ProductSampler(env), cosine, 0.5),
        ta.AffinitySampler(ta.EnvironmentSampler(env), rule="paper"), ta.AffinitySampler(cosine, share="pilot"),
        ta.AffinitySampler(ta.MixtureSampler(ta.ProductSampler(env), cosine, 0.5), share="group", cells="equal-area"),
        ta.AffinitySampler(ta.ProductSampler(big), share="group"), ta.MixtureSampler(ta.EnvironmentSampler(big), ta.CosineSampler(big), 0.5),
    ]
    p, n = room.positions[:40], room.normals[:40]
    for sampler in samplers:
        for budget in ("candidates", "traced"):
            ta.gather_irradiance(room.scene(), p, n, sampler, 8, budget=budget, seed=0, engine="native", progress=False)
    room.scene().closest_hits(np.zeros((2, 3), np.float32), np.tile(np.float32([0, 0, 1]), (2, 1)))
    assert {f: set(f.signatures) for f in compiled} == compiled
