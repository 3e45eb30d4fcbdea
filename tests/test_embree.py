"""The native engine's own Embree scene (``native.embree``) against embreex's answers.

The native loop traces with Embree's C API from compiled code; the torch engine and
``Scene.occluded`` / ``Scene.hit_radiance`` go through embreex. Both must answer every ray alike,
hit or miss and which triangle, or the engines would disagree.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch
import trimesh

import torch_affinity as ta
from torch_affinity import scenes
from torch_affinity.native import embree as E
from torch_affinity.native import kernels as K


def random_rays(n: int, seed: int, centre: tuple[float, float, float], spread: float) -> tuple[np.ndarray, np.ndarray]:
    """``n`` rays (float32) from around ``centre`` in uniformly random directions."""
    rng = np.random.default_rng(seed)
    o = (np.asarray(centre) + spread * rng.standard_normal((n, 3))).astype(np.float32)
    d = rng.standard_normal((n, 3))
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    return o, d


def native_trace(scene: ta.Scene, o: np.ndarray, d: np.ndarray, emissive: bool) -> np.ndarray:
    """The native loop's answers (int32): OCCLUDED 0 hit / -1 free, INTERSECT the triangle or -1."""
    return scene.native_embree().query(o, d, closest=emissive)


SCENES = {
    "sphere_shadow": (lambda: scenes.sphere_shadow(points_per_side=4).scene(threads=1), (0.0, 0.0, 1.0), 1.5),
    "window_room": (lambda: scenes.window_room(points_per_side=4).scene(threads=1), (0.0, 0.0, 0.5), 0.6),
    "clutter": (lambda: scenes.clutter(points_per_side=4).scene(threads=1), (0.0, 0.0, 0.3), 2.0),
}


@pytest.mark.parametrize("name", list(SCENES))
def test_native_scene_answers_as_embreex(name: str) -> None:
    """50,003 rays through each scene, from inside, outside and on its surfaces' scale: every
    OCCLUDED answer (packets of 8 rays of different origins, the last one partial) and every
    closest triangle equal embreex's (both outcomes well represented)."""
    make, centre, spread = SCENES[name]
    scene = make()
    o, d = random_rays(50_003, 3, centre, spread)
    occluded = scene.occluded(torch.from_numpy(o), torch.from_numpy(d)).numpy()
    ours = native_trace(scene, o, d, emissive=False)
    np.testing.assert_array_equal(ours, occluded - 1)  # Scene.occluded: 1 hit, 0 free
    assert 0.05 < occluded.mean() < 0.995
    prim = scene._embree.run(o, d, query="INTERSECT")
    np.testing.assert_array_equal(native_trace(scene, o, d, emissive=True), prim)
    np.testing.assert_array_equal(prim >= 0, occluded == 1)


@pytest.mark.parametrize("name", list(SCENES))
def test_closest_hits_and_distances_as_embreex(name: str) -> None:
    """``EmbreeScene.closest_hits`` (the camera's primary rays): embreex's closest triangle and
    hit distance for every ray, ``FAR`` where nothing is hit."""
    make, centre, spread = SCENES[name]
    scene = make()
    o, d = random_rays(20_000, 7, centre, spread)
    out = scene._embree.run(o, d, query="INTERSECT", output=True)
    prim, tfar = scene.native_embree().closest_hits(o, d)
    np.testing.assert_array_equal(prim, out["primID"])
    hit = prim >= 0
    assert 0.05 < hit.mean() < 0.995
    np.testing.assert_array_equal(tfar[hit], out["tfar"][hit])
    assert (tfar[~hit] == K.FAR).all()


def test_closest_triangle_and_rays_that_start_on_a_face() -> None:
    """Two stacked slabs: the nearer one is reported, a ray above both going up hits nothing, and
    a ray starting on a face (tnear 0: it may report that face), a grazing and axis-aligned rays
    give embreex's answers."""
    lower = trimesh.creation.box((2.0, 2.0, 0.01))
    upper = trimesh.creation.box((2.0, 2.0, 0.01))
    upper.apply_translation((0.0, 0.0, 1.0))
    scene = ta.Scene.from_trimesh([lower, upper], threads=1)
    o = np.array([[0.0, 0.0, 3.0], [0.0, 0.0, 1.5], [0.0, 0.0, 1.005], [0.3, 0.2, 0.5], [0.0, 0.0, 0.5], [5.0, 0.0, 0.5]], np.float32)
    d = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 1e-7]], np.float32)
    prim = scene._embree.run(o, d, query="INTERSECT")
    ours = native_trace(scene, o, d, emissive=True)
    np.testing.assert_array_equal(ours, prim)
    assert ours[0] >= len(lower.faces) and ours[1] == -1 and 0 <= ours[4] < len(lower.faces)
    np.testing.assert_array_equal(native_trace(scene, o, d, emissive=False), scene._embree.run(o, d, query="OCCLUDED"))


def test_queries_from_threads_at_once() -> None:
    """Two threads tracing the same scene at the same time get the answers of one."""
    scene = SCENES["sphere_shadow"][0]()
    o, d = random_rays(200_000, 5, (0.0, 0.0, 1.0), 1.5)
    expected = native_trace(scene, o, d, emissive=False)
    results = [None, None]

    def work(k: int) -> None:
        results[k] = native_trace(scene, o, d, emissive=False)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for r in results:
        np.testing.assert_array_equal(r, expected)


def test_no_scene_traces_nothing() -> None:
    """Without occluders (scene 0) every ray is free and no Embree function is called."""
    o, d = random_rays(10, 1, (0.0, 0.0, 0.0), 1.0)
    hit = np.zeros(10, np.int32)
    K.trace_rays(10, o, d, hit, False, 0, E.NO_PACKETS, E.NO_PACKETS, np.zeros(K.RAY_WORDS, np.uint32), None)
    assert (hit == -1).all()


def test_native_scene_is_built_once() -> None:
    """The Scene keeps its native Embree scene for every later gather."""
    scene = SCENES["window_room"][0]()
    assert scene.native_embree() is scene.native_embree()


@pytest.mark.parametrize("step", ["rtcNewDevice", "rtcNewScene", "rtcCommitScene"])
def test_an_interrupted_build_leaves_nothing_to_report(monkeypatch, step: str) -> None:
    """Ctrl-C may land anywhere in a native scene's build (a CLI run interrupted while it
    loads a scene): the half-built object is released without an error of its own (it once
    printed an AttributeError traceback from ``__del__`` at exit)."""
    import gc
    import sys

    real = E.library()

    class Interrupting:  # the real library, but Ctrl-C arrives during one call
        def __getattr__(self, name):
            function = getattr(real, name)
            if name != step:
                return function

            def interrupted(*args):
                function(*args) if step != "rtcNewDevice" else None
                raise KeyboardInterrupt

            return interrupted

    unraisable = []
    monkeypatch.setattr(sys, "unraisablehook", unraisable.append)
    monkeypatch.setattr(E, "library", lambda: Interrupting())
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    with pytest.raises(KeyboardInterrupt):
        E.EmbreeScene(vertices, np.array([[0, 1, 2]], np.int32))
    gc.collect()
    assert unraisable == []
