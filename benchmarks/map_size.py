"""Large environment maps: the native engine's base samples drawn in batches against one by one.

    python benchmarks/map_size.py [--heights 64 256 1024 2048] [--skies sun clouds] [--points-per-side 32] [--candidates 256] [--repeat 5] [--json PATH]

A lat-long map of H x 2H pixels keeps the environment sampler's tables (the conditional CDFs,
their guide tables, the pixels' pdfs and radiance: about 40 bytes a pixel) in cache only while it
is small; a larger map's candidates each wait for several cache misses. The engine then draws a
point's candidates in batches of 32, stage by stage (``kernels.draw_batch``), from
``kernels.BATCH_PIXELS`` pixels on (``draw_product_batch`` for the product sampler). For every
sky and map height, in the window room (1024
points, the scene's own occluders), each sampler's gather is timed with the batches and with the
map drawn one by one (the path of a small map), alternating, best of ``--repeat``; the estimates
are identical (asserted). Ratios > 1: the batches are faster. Skies: ``sun``, ``sky_map(H)``, whose
2.5-degree sun holds most of the light (most candidates fall in its few pixels, which stay in
cache); ``clouds``, the same sky without the sun under a log-normal cloud texture (seeded): the
candidates spread over the whole map, as under an overcast or interior light probe.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch

import torch_affinity as ta
from torch_affinity.native import kernels
from torch_affinity.scenes import sky_map, window_room


def sky(kind: str, H: int) -> torch.Tensor:
    """The (H, 2H, 3) float32 map of a sky ``kind`` (see the module's docstring)."""
    if kind == "sun":
        return sky_map(H)
    clouds = torch.exp(0.8 * torch.randn(H, 2 * H, 1, generator=torch.Generator().manual_seed(H)))
    return sky_map(H, sun_radiance=0.0) * clouds


def measure(heights: list[int], skies: list[str], points_per_side: int, candidates: int, repeat: int) -> dict:
    built = window_room(points_per_side=points_per_side)
    scene, pos, nrm = built.scene(), built.positions, built.normals
    results: dict = {"load_average_start": os.getloadavg(), "points": len(pos), "candidates": candidates, "maps": {}}
    default = kernels.BATCH_PIXELS
    try:
        for kind, H in ((kind, H) for kind in skies for H in heights):
            env = ta.EnvironmentMap(sky(kind, H))
            env_s, cos_s = ta.EnvironmentSampler(env), ta.CosineSampler(env)
            mis = ta.MixtureSampler(env_s, cos_s, 0.5)
            product = ta.ProductSampler(env)
            chosen = {
                "env": env_s, "mis": mis, "affinity(env)": ta.AffinitySampler(env_s), "affinity(mis)": ta.AffinitySampler(mis),
                "product": product, "product-mis": ta.MixtureSampler(product, cos_s, 0.5),
            }
            row = {}
            for label, sampler in chosen.items():
                times: dict[str, list[float]] = {"batches": [], "one_by_one": []}
                estimates = {}
                for _ in range(repeat + 1):  # the first round warms up (and compiles)
                    for path, threshold in (("batches", 0), ("one_by_one", 1 << 62)):
                        kernels.BATCH_PIXELS = threshold
                        r = ta.gather_irradiance(scene, pos, nrm, sampler, candidates, seed=0)
                        times[path].append(r.seconds)
                        estimates[path] = r.irradiance
                assert torch.equal(estimates["batches"], estimates["one_by_one"]), "the two paths must give the same estimates"
                best = {path: min(t[1:]) for path, t in times.items()}
                row[label] = {**{f"{path}_seconds": s for path, s in best.items()}, "speedup": best["one_by_one"] / best["batches"]}
            results["maps"][f"{kind} {H}"] = row
            print(f"{kind:6s} {H:5d} x {2 * H:<5d} " + "  ".join(
                f"{label} {1e3 * v['one_by_one_seconds']:.1f} -> {1e3 * v['batches_seconds']:.1f} ms ({v['speedup']:.2f}x)" for label, v in row.items()
            ), flush=True)
    finally:
        kernels.BATCH_PIXELS = default
    results["load_average_end"] = os.getloadavg()
    return results


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--heights", type=int, nargs="+", default=[64, 128, 256, 512, 1024, 2048], help="map heights H (maps of H x 2H)")
    ap.add_argument("--skies", nargs="+", choices=["sun", "clouds"], default=["sun", "clouds"], help="lighting (see above)")
    ap.add_argument("--points-per-side", type=int, default=32, help="shading points: this squared (default 32 -> 1024)")
    ap.add_argument("--candidates", type=int, default=256, help="candidates per point (default 256)")
    ap.add_argument("--repeat", type=int, default=5, help="timed gathers per path; the best counts")
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args(argv)
    print(f"load average {os.getloadavg()[0]:.2f}; window room, {args.points_per_side ** 2} points, {args.candidates} candidates; one by one -> batches")
    start = time.perf_counter()
    r = measure(args.heights, args.skies, args.points_per_side, args.candidates, args.repeat)
    print(f"load average {r['load_average_end'][0]:.2f}; {time.perf_counter() - start:.0f} s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(r, f, indent=2)


if __name__ == "__main__":
    main()
