"""Throughput of the gather against raw Embree occlusion queries, and where the gather's time goes.

    python benchmarks/throughput.py [--points-per-side 32] [--rays 1024] [--repeat 5] [--json PATH]

On ``sphere_shadow`` (5122 triangles: an icosphere over a two-triangle ground) it measures, in one
run and as the best of ``--repeat`` timings each (the machine may be shared; ratios within one run
are what to compare):

(a) raw embreex OCCLUDED queries on precomputed rays, the same offset origins and directions the
    gather traces: one thread (``scene._embree.run``) and the Scene's thread pool;
(b) a full ``gather_irradiance`` with the environment sampler, and the ratio (b) / (a, pool);
(c) the cost of drawing one candidate (sequence + ``sampler.sample``) relative to tracing one ray.

It then times the gather's stages one by one on the same tiles (sequence, sampling, compaction,
trace, accumulation), checking that the staged run reproduces the gather's estimate exactly.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

from torch_affinity import EnvironmentSampler, gather_irradiance
from torch_affinity.estimator import Moments as _Moments
from torch_affinity.estimator import shade, traced_directions, traced_origins, traced_rays
from torch_affinity.gather import check_points
from torch_affinity.scene import DEFAULT_RAY_EPSILON, offset_origins
from torch_affinity.scenes import sphere_shadow
from torch_affinity.sequences import make_sequence


def best_of(repeat: int, fn) -> tuple[float, object]:
    """Smallest wall time of ``repeat`` calls of ``fn`` and the last result."""
    times, result = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return min(times), result


class StagedGather:
    """The gather's tile loop (:func:`~torch_affinity.gather.gather_irradiance`), stage by stage.

    Stage times are summed over tiles; :meth:`run` returns the estimate so it can be compared
    with the real gather's.
    """

    STAGES = ("sequence", "sampling", "compaction", "trace", "accumulation")

    def __init__(self, scene, positions, normals, sampler, rays: int, tile_rays: int = 1 << 20) -> None:
        self.scene, self.sampler, self.M = scene, sampler, rays
        self.positions, self.normals = check_points(positions, normals)
        self.origins = offset_origins(self.positions, self.normals, DEFAULT_RAY_EPSILON)
        self.tile = max(1, tile_rays // (rays * sampler.rays_per_candidate))

    def run(self) -> tuple[dict[str, float], torch.Tensor, torch.Tensor]:
        """One staged gather: ``(seconds per stage, irradiance (P, 3), traced (P,))``."""
        P, M, S, sampler = self.positions.shape[0], self.M, self.sampler.rays_per_candidate, self.sampler
        seconds = dict.fromkeys(self.STAGES, 0.0)
        seq = make_sequence("halton", sampler.dims, 0)
        moments, traced = _Moments(P), torch.zeros(P, dtype=torch.int64)

        def timed(stage, fn, *args):
            t0 = time.perf_counter()
            out = fn(*args)
            seconds[stage] += time.perf_counter() - t0
            return out

        for p0 in range(0, P, self.tile):
            rows = torch.arange(p0, min(P, p0 + self.tile))
            R = len(rows)
            u = timed("sequence", lambda: seq.sample(rows, torch.zeros_like(rows), M).reshape(-1, sampler.dims))  # noqa: B023 (timed calls it now)
            rec = timed("sampling", lambda: sampler.sample(u, self.normals[rows, None].expand(R, M, 3).reshape(-1, 3)))  # noqa: B023 (timed calls it now)
            idx, counts = timed("compaction", traced_rays, rec.weight, R)
            o, d = timed("compaction", lambda: (traced_origins(self.origins[rows], counts), traced_directions(rec.wi, idx)))  # noqa: B023 (timed calls it now)
            Le, weight = timed("trace", shade, self.scene, idx, o, d, rec.Le, rec.weight)
            timed("accumulation", moments.add, rows, Le.view(R, M, S, 3), weight.view(R, M, S))
            traced[rows] = counts
        return seconds, moments.mean_and_variance()[0], traced


def traced_ray_arrays(staged: StagedGather) -> tuple[np.ndarray, np.ndarray]:
    """The (n, 3) float32 origins and directions the gather traces, all tiles concatenated."""
    P, M, sampler = staged.positions.shape[0], staged.M, staged.sampler
    seq = make_sequence("halton", sampler.dims, 0)
    rows = torch.arange(P)
    u = seq.sample(rows, torch.zeros_like(rows), M).reshape(-1, sampler.dims)
    rec = sampler.sample(u, staged.normals.repeat_interleave(M, 0))
    idx, counts = traced_rays(rec.weight, P)
    return traced_origins(staged.origins, counts).numpy(), traced_directions(rec.wi, idx).numpy()


def measure(points_per_side: int, rays: int, repeat: int, tile_rays: int) -> dict:
    built = sphere_shadow(points_per_side=points_per_side)
    scene = built.scene()
    sampler = EnvironmentSampler(built.env)
    P = built.positions.shape[0]
    candidates = P * rays
    staged = StagedGather(scene, built.positions, built.normals, sampler, rays, tile_rays)

    # Warm-up: compiles the kernels (their one-off cost is reported, not timed below).
    t0 = time.perf_counter()
    gather_irradiance(scene, built.positions, built.normals, sampler, rays, tile_rays=tile_rays)
    first_call = time.perf_counter() - t0

    o, d = traced_ray_arrays(staged)
    n_rays = len(o)
    # Interleaved repeats: each measurement gets its chance at a quiet moment of a shared machine.
    runs = {
        "one": lambda: scene._embree.run(o, d, query="OCCLUDED"),
        "pool": lambda: scene._run(o, d, "OCCLUDED"),
        "gather": lambda: gather_irradiance(scene, built.positions, built.normals, sampler, rays, tile_rays=tile_rays),
        "staged": staged.run,
    }
    best, last = dict.fromkeys(runs, float("inf")), {}
    stages = dict.fromkeys(StagedGather.STAGES, float("inf"))
    for _ in range(repeat):
        for key, fn in runs.items():
            t, last[key] = best_of(1, fn)
            best[key] = min(best[key], t)
        stages = {k: min(v, last["staged"][0][k]) for k, v in stages.items()}
    t_one, t_pool, t_gather, result = best["one"], best["pool"], best["gather"], last["gather"]
    assert int(result.traced.sum()) == n_rays, "the precomputed rays are not the gather's"
    _, E_staged, traced_staged = last["staged"]
    assert torch.equal(E_staged, result.irradiance) and torch.equal(traced_staged, result.traced), "staged gather differs"

    per_candidate = (stages["sequence"] + stages["sampling"]) / candidates
    per_ray_pool = t_pool / n_rays
    return {
        "command": " ".join([os.path.basename(sys.executable), *sys.argv]),
        "scene": {"name": built.name, "triangles": scene.n_triangles, "points": P, "candidates_per_point": rays},
        "threads": {"torch": torch.get_num_threads(), "embree_pool": scene.threads},
        "compiled": False,
        "first_call_seconds": first_call,
        "candidates": candidates,
        "traced_rays": n_rays,
        "embree_1_thread_rays_per_s": n_rays / t_one,
        "embree_pool_rays_per_s": n_rays / t_pool,
        "gather_seconds": t_gather,
        "gather_traced_rays_per_s": n_rays / t_gather,
        "gather_over_pool": (n_rays / t_gather) / (n_rays / t_pool),
        "candidate_over_ray": per_candidate / per_ray_pool,
        "stage_ns_per_candidate": {k: v / candidates * 1e9 for k, v in stages.items()},
        "stage_seconds_total": sum(stages.values()),
    }


def print_report(r: dict) -> None:
    print(f"command: {r['command']}")
    s = r["scene"]
    print(f"scene {s['name']}: {s['triangles']} triangles, {s['points']} points x {s['candidates_per_point']} candidates "
          f"= {r['candidates']} candidates, {r['traced_rays']} traced rays; torch threads {r['threads']['torch']}, "
          f"embree pool {r['threads']['embree_pool']}, compiled kernels {r['compiled']}")
    print(f"first gather (includes compiling): {r['first_call_seconds']:.2f} s")
    print()
    print(f"{'measurement':42s} {'M rays/s':>9s} {'vs pool':>8s}")
    rows = [
        ("(a) embree OCCLUDED, 1 thread", r["embree_1_thread_rays_per_s"]),
        ("(a) embree OCCLUDED, Scene pool", r["embree_pool_rays_per_s"]),
        (f"(b) gather_irradiance ({r['gather_seconds']:.3f} s)", r["gather_traced_rays_per_s"]),
    ]
    for name, rate in rows:
        print(f"{name:42s} {rate / 1e6:9.2f} {rate / r['embree_pool_rays_per_s']:8.1%}")
    print(f"candidate cost / ray cost (sequence + sample per candidate / pooled trace per ray): {r['candidate_over_ray']:.2f}")
    print()
    print("gather stages (ns per candidate, staged run, best of repeats):")
    total = sum(r["stage_ns_per_candidate"].values())
    for k, v in r["stage_ns_per_candidate"].items():
        print(f"  {k:14s} {v:7.1f}  {v / total:6.1%}")
    print(f"  {'total':14s} {total:7.1f}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points-per-side", type=int, default=32, help="shading points: this squared (default 32 -> 1024)")
    ap.add_argument("--rays", type=int, default=1024, help="candidates per point (default 1024)")
    ap.add_argument("--repeat", type=int, default=5, help="timings per measurement; the best counts")
    ap.add_argument("--tile-rays", type=int, default=None, help="the gather's tile size (default: its own)")
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args(argv)
    tile = args.tile_rays or gather_irradiance.__kwdefaults__["tile_rays"]
    r = measure(args.points_per_side, args.rays, args.repeat, tile)
    print_report(r)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(r, f, indent=2)


if __name__ == "__main__":
    main()
