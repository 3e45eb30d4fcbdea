"""Throughput of the native engine against raw Embree, where a candidate's time goes, thread
scaling, the torch reference's speed, and the start-up a new process pays.

    python benchmarks/throughput.py [--points-per-side 32] [--rays 1024] [--repeat 5] [--json PATH]

On ``sphere_shadow`` (5122 triangles: an icosphere over a two-triangle ground), in one run and as
the best of ``--repeat`` interleaved timings (the machine may be shared; compare ratios within
one run, and read the load average printed with them):

(a) raw OCCLUDED queries on the environment gather's own traced rays: embreex (the torch
    engine's) on one thread and on the Scene's thread pool, and the native engine's own calls of
    Embree from compiled code (``native.embree``) on one thread and on two;
(b) ``gather_irradiance`` with the environment sampler on the native engine (2 threads), and its
    traced-ray rate over (a, pool);
(c) per candidate, on one thread: the numbers alone; the fused draw pass (numbers, base sample,
    support test, and for the affinity sampler acceptance and roulette; appending kept rays), the update pass
    (moments; the rule's maps and statistics), the trace, each in ns and as a fraction of a
    traced ray of (a, one thread), for the environment sampler, the affinity sampler's two rules
    over it, MIS (environment and cosine, 50/50) and the efficient rule over MIS. "accept +
    roulette" and "rule update" are the affinity sampler's passes minus its base's per candidate;
(d) thread scaling 1 -> 2 of the environment and affinity gathers, and the torch engine's time
    on the same work;
(e) a new process: import, first gather (loads the compiled engine from Numba's cache, or
    compiles it on the first run on a machine), second gather;
(f) small gathers (one candidate a point, 16 and all points, on the calling thread): the whole
    call, and of it the compiled loop's passes; the rest is the Python around them (checks,
    tables, sums to estimates).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import torch
from numba import njit

import torch_affinity as ta
from torch_affinity.gather import check_points
from torch_affinity.native import engine as native
from torch_affinity.native import kernels
from torch_affinity.scene import offset_origins
from torch_affinity.scenes import sphere_shadow


def traced_rays(scene, pos, nrm, sampler, rays: int):
    """The origins and directions the environment gather traces (float32 numpy), from its torch engine."""
    pos, nrm = check_points(pos, nrm)
    P = len(pos)
    u = ta.HaltonSequence(2, 0).sample(torch.arange(P), torch.zeros(P, dtype=torch.int64), rays).reshape(-1, 2)
    rec = sampler.sample(u, nrm.repeat_interleave(rays, 0))
    keep = rec.weight > 0
    o = offset_origins(pos, nrm).repeat_interleave(rays, 0)[keep].contiguous().numpy()
    d = rec.wi[keep].to(torch.float32).contiguous().numpy()
    return o, d


def native_trace(scene, o: np.ndarray, d: np.ndarray, threads: int) -> None:
    """OCCLUDED queries of the native loop (its Embree calls from compiled code), split over ``threads``."""
    native = scene.native_embree()
    bounds = np.linspace(0, len(o), threads + 1).astype(np.int64)
    workers = [threading.Thread(target=native.query, args=(o[lo:hi], d[lo:hi])) for lo, hi in zip(bounds[:-1], bounds[1:])]
    for w in workers:
        w.start()
    for w in workers:
        w.join()


def parts(scene, pos, nrm, sampler, rays: int, threads: int) -> dict:
    """Seconds in the draw, trace and update passes of one native gather."""
    p, n = check_points(pos, nrm)
    goal = torch.full((len(p),), rays, dtype=torch.int64)
    timings: dict = {}
    native.run(
        scene, n, offset_origins(p, n), sampler, goal, 64 * goal, traced_budget=False, seed=0, sequence="halton", threads=threads, timings=timings
    )
    return timings


@njit(nogil=True, error_model="numpy")
def _numbers(points: int, rays: int, table: np.ndarray, k0: int, k1: int, kr: int) -> float:
    """The numbers of ``points x rays`` candidates as the draw pass makes them: two Halton
    dimensions (table) shifted per point, and the roulette's hashed uniform."""
    acc = 0.0
    for p in range(points):
        h0, h1, hr = kernels.hash32(p ^ k0), kernels.hash32(p ^ k1), kernels.hash32(p ^ kr)
        s0, s1 = kernels.hash_unit(h0, 0), kernels.hash_unit(h1, 0)
        for c in range(rays):
            acc += kernels.frac_sum(kernels.halton(c, 0, table), s0) + kernels.frac_sum(kernels.halton(c, 1, table), s1) + kernels.hash_unit(hr, c)
    return acc


def numbers_ns(points: int, rays: int, repeat: int) -> float:
    """ns per candidate of :func:`_numbers` (best of ``repeat``)."""
    table = np.ascontiguousarray(ta.HaltonSequence(2)._points(rays).numpy())
    _numbers(1, 1, table, 1, 2, 3)
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        _numbers(points, rays, table, 1, 2, 3)
        best = min(best, time.perf_counter() - t)
    return best / (points * rays) * 1e9


def start_up(points_per_side: int, rays: int) -> dict:
    """Import, first and second gather in a fresh interpreter (the compiled engine comes from Numba's cache)."""
    code = f"""
import json, time
t0 = time.perf_counter()
import torch_affinity as ta
from torch_affinity.scenes import sphere_shadow
t1 = time.perf_counter()
b = sphere_shadow(points_per_side={points_per_side}); scene = b.scene()
s = lambda: ta.AffinitySampler(ta.EnvironmentSampler(b.env))
r1 = ta.gather_irradiance(scene, b.positions, b.normals, s(), {rays}, seed=1)
r2 = ta.gather_irradiance(scene, b.positions, b.normals, s(), {rays}, seed=2)
print(json.dumps({{"import": t1 - t0, "first_gather": r1.seconds, "second_gather": r2.seconds}}))
"""
    t = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    result["process"] = time.perf_counter() - t
    result["stderr"] = out.stderr.strip()
    return result


def small_calls(scene, pos, nrm, sampler, repeat: int) -> dict:
    """The whole call of small gathers (one candidate a point, on the calling thread), best of
    ``repeat``, and of it the compiled loop's own passes: what a call costs besides its work."""
    out = {}
    for P in (16, len(pos)):
        p, n = pos[:P], nrm[:P]
        goal = torch.ones(P, dtype=torch.int64)
        p64, unit = check_points(p, n)
        origins = offset_origins(p64, unit)
        call = loop = float("inf")
        for _ in range(repeat):
            t = time.perf_counter()
            ta.gather_irradiance(scene, p, n, sampler, 1, threads=1)
            call = min(call, time.perf_counter() - t)
            t = {}
            native.run(scene, unit, origins, sampler, goal, goal, traced_budget=False, seed=0, sequence="halton", threads=1, timings=t)
            loop = min(loop, sum(t.values()))
        out[str(P)] = {"call_ms": call * 1e3, "loop_ms": loop * 1e3}
    return out


def measure(points_per_side: int, rays: int, affinity_rays: int, repeat: int) -> dict:
    built = sphere_shadow(points_per_side=points_per_side)
    scene = built.scene()
    pos, nrm = built.positions, built.normals
    env = ta.EnvironmentSampler(built.env)
    affinity = ta.AffinitySampler(env)
    paper = ta.AffinitySampler(env, rule="paper")
    mis = ta.MixtureSampler(env, ta.CosineSampler(built.env), 0.5)
    affinity_mis = ta.AffinitySampler(mis)
    P = len(pos)
    ta.gather_irradiance(scene, pos, nrm, affinity, 16)  # loads (or compiles) the native engine
    o, d = traced_rays(scene, pos, nrm, env, rays)
    native_trace(scene, o[:16], d[:16], 1)  # builds the native scene
    runs = {
        "embree_one": lambda: scene._embree.run(o, d, query="OCCLUDED"),
        "embree_pool": lambda: scene._run(o, d, "OCCLUDED"),
        "native_one": lambda: native_trace(scene, o, d, 1),
        "native_two": lambda: native_trace(scene, o, d, 2),
        "env_gather": lambda: ta.gather_irradiance(scene, pos, nrm, env, rays),
        "env_gather_1": lambda: ta.gather_irradiance(scene, pos, nrm, env, rays, threads=1),
        "affinity_1": lambda: ta.gather_irradiance(scene, pos, nrm, affinity, affinity_rays, threads=1),
        "affinity_2": lambda: ta.gather_irradiance(scene, pos, nrm, affinity, affinity_rays, threads=2),
        "affinity_torch": lambda: ta.gather_irradiance(scene, pos, nrm, affinity, affinity_rays, engine="torch"),
        "parts_env": lambda: parts(scene, pos, nrm, env, affinity_rays, 1),
        "parts_efficient": lambda: parts(scene, pos, nrm, affinity, affinity_rays, 1),
        "parts_paper": lambda: parts(scene, pos, nrm, paper, affinity_rays, 1),
        "parts_mis": lambda: parts(scene, pos, nrm, mis, affinity_rays, 1),
        "parts_affinity_mis": lambda: parts(scene, pos, nrm, affinity_mis, affinity_rays, 1),
    }
    best: dict = {}
    last: dict = {}
    for _ in range(repeat):
        for key, fn in runs.items():
            t = time.perf_counter()
            last[key] = fn()
            dt = time.perf_counter() - t
            if key.startswith("parts"):
                best[key] = {k: min(v, best.get(key, {}).get(k, float("inf"))) for k, v in last[key].items()}
            else:
                best[key] = min(dt, best.get(key, float("inf")))
    env_result = last["env_gather"]
    assert int(env_result.traced.sum()) == len(o), "the precomputed rays are not the gather's"
    n_rays = len(o)
    ray_one = best["embree_one"] / n_rays
    candidates = P * affinity_rays
    labels = (
        ("environment", "parts_env"), ("efficient", "parts_efficient"), ("paper", "parts_paper"),
        ("mis", "parts_mis"), ("efficient(mis)", "parts_affinity_mis"),
    )
    per = {k: {part: s / candidates * 1e9 for part, s in best[k].items()} for _, k in labels}
    table = {}
    for label, key in labels:
        p = per[key]
        table[label] = {
            "draw_ns": p["draw"],
            "update_ns": p["update"],
            "trace_ns_per_candidate": p["trace"],
            "candidate_ns": p["draw"] + p["update"],
            "candidate_over_ray": (p["draw"] + p["update"]) / (ray_one * 1e9),
        }
    for label, base in (("efficient", "environment"), ("paper", "environment"), ("efficient(mis)", "mis")):
        table[label]["accept_roulette_ns"] = table[label]["draw_ns"] - table[base]["draw_ns"]
        table[label]["rule_update_ns"] = table[label]["update_ns"] - table[base]["update_ns"]
    return {
        "command": " ".join([os.path.basename(sys.executable), *sys.argv]),
        "load_average": os.getloadavg(),
        "scene": {
            "name": built.name, "triangles": scene.n_triangles, "points": P, "candidates_per_point": rays, "affinity_candidates_per_point": affinity_rays,
        },
        "traced_rays": n_rays,
        "embree_1_thread_rays_per_s": n_rays / best["embree_one"],
        "embree_pool_rays_per_s": n_rays / best["embree_pool"],
        "native_1_thread_rays_per_s": n_rays / best["native_one"],
        "native_2_threads_rays_per_s": n_rays / best["native_two"],
        "env_gather_seconds": best["env_gather"],
        "env_gather_rays_per_s": n_rays / best["env_gather"],
        "env_gather_over_pool": best["embree_pool"] / best["env_gather"],
        "ray_ns_one_thread": ray_one * 1e9,
        "parts": table,
        "affinity_seconds": {"threads_1": best["affinity_1"], "threads_2": best["affinity_2"], "torch_engine": best["affinity_torch"]},
        "thread_scaling": best["affinity_1"] / best["affinity_2"],
        "env_thread_scaling": best["env_gather_1"] / best["env_gather"],
        "native_over_torch": best["affinity_torch"] / best["affinity_2"],
        "numbers_ns": numbers_ns(P, affinity_rays, repeat),
        "small_calls": {"environment": small_calls(scene, pos, nrm, env, 20 * repeat), "efficient": small_calls(scene, pos, nrm, affinity, 20 * repeat)},
        "start_up": start_up(points_per_side, affinity_rays),
    }


def print_report(r: dict) -> None:
    s = r["scene"]
    print(f"command: {r['command']}   (load average {', '.join(f'{x:.2f}' for x in r['load_average'])})")
    print(f"scene {s['name']}: {s['triangles']} triangles, {s['points']} points; environment gather {s['candidates_per_point']} candidates "
          f"({r['traced_rays']} traced rays), affinity gathers {s['affinity_candidates_per_point']}")
    print(f"\n{'measurement':44s} {'M rays/s':>9s} {'vs pool':>8s}")
    for name, rate in (
        ("(a) embree OCCLUDED, 1 thread", r["embree_1_thread_rays_per_s"]),
        ("(a) embree OCCLUDED, Scene pool", r["embree_pool_rays_per_s"]),
        ("(a) native Embree calls, 1 thread", r["native_1_thread_rays_per_s"]),
        ("(a) native Embree calls, 2 threads", r["native_2_threads_rays_per_s"]),
        (f"(b) native environment gather ({r['env_gather_seconds']:.3f} s)", r["env_gather_rays_per_s"]),
    ):
        print(f"{name:44s} {rate / 1e6:9.2f} {rate / r['embree_pool_rays_per_s']:8.1%}")
    print(f"\n(c) ns per candidate, one thread (a traced ray: {r['ray_ns_one_thread']:.1f} ns); "
          f"of the draw, the numbers (2 Halton dimensions and the roulette's hash): {r['numbers_ns']:.1f} ns")
    print(f"{'sampler':14s} {'draw':>7s} {'update':>7s} {'accept+roulette':>16s} {'rule update':>12s} {'candidate':>10s} {'/ ray':>6s} {'trace':>7s}")
    for label, v in r["parts"].items():
        ar = f"{v['accept_roulette_ns']:16.1f}" if "accept_roulette_ns" in v else f"{'':16s}"
        ru = f"{v['rule_update_ns']:12.1f}" if "rule_update_ns" in v else f"{'':12s}"
        print(f"{label:14s} {v['draw_ns']:7.1f} {v['update_ns']:7.1f} {ar} {ru} {v['candidate_ns']:10.1f} "
              f"{v['candidate_over_ray']:6.2f} {v['trace_ns_per_candidate']:7.1f}")
    a = r["affinity_seconds"]
    print(f"\n(d) affinity gather: 1 thread {a['threads_1']:.3f} s, 2 threads {a['threads_2']:.3f} s (scaling {r['thread_scaling']:.2f}x; "
          f"environment gather {r['env_thread_scaling']:.2f}x); "
          f"torch engine {a['torch_engine']:.3f} s (native {r['native_over_torch']:.1f}x faster)")
    for label, calls in r["small_calls"].items():
        print(f"(f) {label} gather of one candidate a point, the whole call (of it the compiled loop): "
              + ", ".join(f"{P} points {v['call_ms']:.2f} ms ({v['loop_ms']:.2f} ms)" for P, v in calls.items()))
    u = r["start_up"]
    print(f"(e) new process: import {u['import']:.2f} s, first gather {u['first_gather']:.3f} s, second {u['second_gather']:.3f} s, "
          f"whole process {u['process']:.2f} s" + (f"; stderr: {u['stderr']}" if u["stderr"] else ""))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points-per-side", type=int, default=32, help="shading points: this squared (default 32 -> 1024)")
    ap.add_argument("--rays", type=int, default=1024, help="candidates per point of the environment gather (default 1024)")
    ap.add_argument("--affinity-rays", type=int, default=256, help="candidates per point of the affinity gathers (default 256)")
    ap.add_argument("--repeat", type=int, default=5, help="timings per measurement; the best counts")
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args(argv)
    r = measure(args.points_per_side, args.rays, args.affinity_rays, args.repeat)
    print_report(r)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(r, f, indent=2)


if __name__ == "__main__":
    main()
