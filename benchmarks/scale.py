"""One call at scale: 10^6 points x 256 candidates with the affinity sampler, wall time and peak memory.

    python benchmarks/scale.py [--points 1000000] [--rays 256] [--sampler affinity|env|mis]

The points are a jittered grid over the 200-unit ground of ``sphere_shadow`` (normals +Z, the
sphere's shadow in the middle). Peak memory is the process's maximum resident set size
(``getrusage``), which includes the interpreter, torch and the scene.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time

import torch

import torch_affinity as ta
from torch_affinity.scenes import sphere_shadow


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--rays", type=int, default=256)
    ap.add_argument("--sampler", choices=["affinity", "env", "mis"], default="affinity")
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args(argv)
    built = sphere_shadow(points_per_side=2)
    scene = built.scene()
    g = torch.Generator().manual_seed(0)
    side = 8.0
    positions = torch.zeros(args.points, 3)
    positions[:, :2] = (torch.rand(args.points, 2, generator=g) - 0.5) * side
    normals = torch.zeros(args.points, 3)
    normals[:, 2] = 1.0
    env = ta.EnvironmentSampler(built.env)
    sampler = {
        "affinity": lambda: ta.AffinitySampler(env),
        "env": lambda: env,
        "mis": lambda: ta.MixtureSampler(env, ta.CosineSampler(built.env)),
    }[args.sampler]()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    t = time.perf_counter()
    r = ta.gather_irradiance(scene, positions, normals, sampler, args.rays, seed=0)
    wall = time.perf_counter() - t
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    out = {
        "points": args.points, "rays": args.rays, "sampler": args.sampler, "seconds": r.seconds, "wall": wall,
        "candidates": int(r.candidates.sum()), "traced": int(r.traced.sum()),
        "ns_per_candidate": r.seconds / max(int(r.candidates.sum()), 1) * 1e9,
        "peak_rss_gib": peak, "rss_before_gather_gib": before, "load_average": os.getloadavg(),
        "finite": bool(torch.isfinite(r.irradiance).all()),
    }
    print(f"{args.points} points x {args.rays} candidates ({args.sampler}): {r.seconds:.1f} s, "
          f"{out['ns_per_candidate']:.0f} ns a candidate, {out['traced']} traced; peak RSS {peak:.2f} GiB "
          f"({before:.2f} GiB before the gather); load {out['load_average'][0]:.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
