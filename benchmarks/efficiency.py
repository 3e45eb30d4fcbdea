"""Efficiency of the affinity sampler against its base, on scenes the package generates itself.

For each scene, sampler and budget: relative MSE against a high-count reference (the best of
three robust samplers in a pilot, independent random streams; its own variance, estimated from
two halves, is taken off, so that errors below the reference's are still measured without
bias), wall time, traced and candidate counts, the efficiency ``1 / (relMSE x time)``; every
sampler against ``mis`` at equal time, and each adaptive sampler against its base at equal time
and at equal traced rays (``1 / (relMSE x traced)``), with bootstrap confidence intervals over
points, and the distribution over points of that gain (each point's estimated variance x its
traced rays, base over adaptive: the worst decile and the median); also the measured cost of a
candidate relative to a traced ray.

    python benchmarks/efficiency.py --json efficiency.json [--engine native|torch] [--threads N] [--triangles N]
    python benchmarks/efficiency.py --env map.exr --points points.npz [--mesh scene.glb] --budgets 256

With ``--env``, ``--points`` (and ``--mesh``) it measures your own scene instead, read as the
command line's ``gather`` reads it: whether the affinity sampler pays there, and which base.

With ``--triangles N`` every scene's triangles are split (4 ways, on their own planes) until it
has at least N: the same answers (the equal-ray ratios repeat to the digit) with dearer rays, as
in scenes of real detail, where roulette saves more time a rejected candidate.

Times are steady state (each sampler is warmed up once per scene: the first call of a process
loads the compiled native engine from Numba's cache); the first call's time is reported apart.
A sampler's time is the best of its ``--seeds`` + ``--extra-timings`` calls, which are interleaved
with every other sampler's (a shared machine's noise only adds time, and it then falls on all
samplers alike).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import threading
import time

import numpy as np
import torch

import torch_affinity as ta
from torch_affinity.envmap import luminance
from torch_affinity.metrics import relative_luminance_errors, relative_scale
from torch_affinity.scenes import BENCHMARK_SCENES, from_files, subdivided


def samplers(env: ta.EnvironmentMap, candidate_cost: float, product_fraction: float, share_size: int = 16) -> dict:
    env_s, cos_s = ta.EnvironmentSampler(env), ta.CosineSampler(env)
    mis = ta.MixtureSampler(env_s, cos_s, 0.5)
    product = ta.ProductSampler(env)
    product_mis = ta.MixtureSampler(product, cos_s, product_fraction)
    return {
        "env": env_s,
        "mis": mis,
        "affinity(env)": ta.AffinitySampler(env_s, candidate_cost=candidate_cost),
        "affinity(mis)": ta.AffinitySampler(mis, candidate_cost=candidate_cost),
        "paper(env)": ta.AffinitySampler(env_s, rule="paper"),
        "product": product,
        "product-mis": product_mis,
        "affinity(product)": ta.AffinitySampler(product, candidate_cost=candidate_cost),
        "affinity(product-mis)": ta.AffinitySampler(product_mis, candidate_cost=candidate_cost),
        "affinity(env) group": ta.AffinitySampler(env_s, candidate_cost=candidate_cost, share="group", share_size=share_size),
        **_equal_area(env_s, candidate_cost),
        "affinity(env) pilot": ta.AffinitySampler(env_s, candidate_cost=candidate_cost, share="pilot", share_size=share_size),
        "affinity(mis) group": ta.AffinitySampler(mis, candidate_cost=candidate_cost, share="group", share_size=share_size),
        "affinity(product) group": ta.AffinitySampler(product, candidate_cost=candidate_cost, share="group", share_size=share_size),
    }


def _equal_area(env_s: ta.EnvironmentSampler, candidate_cost: float) -> dict:
    """The equal-area sampler, or nothing on a map whose width does not allow its cells (a map of
    yours may have any width: the row is left out, as the command's own gather would refuse it)."""
    try:
        return {"affinity(env) equal-area": ta.AffinitySampler(env_s, candidate_cost=candidate_cost, cells="equal-area")}
    except ValueError:
        return {}


BASE_OF = {
    "affinity(env)": "env", "affinity(mis)": "mis", "paper(env)": "env", "affinity(product)": "product", "affinity(product-mis)": "product-mis",
    "affinity(env) group": "env", "affinity(mis) group": "mis", "affinity(product) group": "product", "affinity(env) equal-area": "env",
    "affinity(env) pilot": "env",
}
"""Each adaptive sampler and its base (ratios at equal time and at equal traced rays)."""


def ray_cost(scene: ta.Scene | None, pos: torch.Tensor, nrm: torch.Tensor, base, rays: int = 256, threads: int = 2) -> tuple[float, float]:
    """Seconds per traced ray of the native engine's own Embree OCCLUDED queries (packets of 8, as
    a gather traces them) on the base sampler's rays, point by point, on ``threads`` threads, and
    the share of those rays that hit an occluder (what roulette could save at best)."""
    if scene is None:
        return 0.0, 0.0
    P = len(pos)
    u = ta.RandomSequence(base.dims, 5).sample(torch.arange(P), torch.zeros(P, dtype=torch.int64), rays).reshape(-1, base.dims)
    n = nrm.to(torch.float64).repeat_interleave(rays, 0)
    rec = base.sample(u, n)
    keep = rec.weight > 0
    o = ta.offset_origins(pos, nrm).repeat_interleave(rays, 0)[keep].numpy()
    d = rec.wi[keep].to(torch.float32).numpy()
    embree = scene.native_embree()
    parts = [(np.ascontiguousarray(a), np.ascontiguousarray(b)) for a, b in zip(np.array_split(o, threads), np.array_split(d, threads))]
    hits: list = [None] * len(parts)  # each worker's answers (OCCLUDED: 0 where a ray hit)

    def query(k: int) -> None:
        hits[k] = embree.query(*parts[k])

    best = float("inf")
    for _ in range(3):
        workers = [threading.Thread(target=query, args=(k,)) for k in range(len(parts))]
        t = time.perf_counter()
        for w in workers:
            w.start()
        for w in workers:
            w.join()
        best = min(best, time.perf_counter() - t)
    occluded = float((np.concatenate(hits) == 0).mean()) if len(o) else 0.0
    return best / max(int(keep.sum()), 1), occluded


def rel_mse(est: torch.Tensor, ref: torch.Tensor, ref_var: torch.Tensor | None = None) -> torch.Tensor:
    """(P,) per-point relative squared error of luminance, regularised for dark points.

    With ``ref_var`` (P,), an unbiased estimate of the variance of the reference's luminance, that
    variance is taken off: ``E[(est - ref)^2] = MSE(est) + Var(ref)`` for an independent reference,
    so the mean stays an unbiased estimate of the relative MSE however precise the estimates are.
    """
    err = relative_luminance_errors(est, ref)
    if ref_var is None:
        return err
    return err - ref_var / relative_scale(luminance(ref.to(torch.float64)))


def reference(scene: ta.Scene | None, pos: torch.Tensor, nrm: torch.Tensor, env: ta.EnvironmentMap, candidates: int) -> tuple[torch.Tensor, torch.Tensor, str]:
    """A reference (P, 3), an unbiased estimate (P,) of its luminance variance from two independent
    halves (``(l1 - l2)^2 / 4``, random streams), and the name of its sampler: of the product, its
    half-and-half mixture with the cosine sampler and ``mis``, the one with the lowest mean
    relative variance in a pilot of 1024 candidates (independent seeds)."""
    cosine = ta.CosineSampler(env)
    options = {
        "product": ta.ProductSampler(env),
        "product-mis": ta.MixtureSampler(ta.ProductSampler(env), cosine, 0.5),
        "mis": ta.MixtureSampler(ta.EnvironmentSampler(env), cosine, 0.5),
    }

    def relative_variance(sampler) -> float:
        r = ta.gather_irradiance(scene, pos, nrm, sampler, 1024, seed=20_000, sequence="random", progress=False)
        lum = luminance(r.irradiance.to(torch.float64))
        return float((luminance(r.variance.to(torch.float64)) / relative_scale(lum)).mean())

    name = min(options, key=lambda k: relative_variance(options[k]))
    halves = [ta.gather_irradiance(scene, pos, nrm, options[name], candidates // 2, seed=10_000 + k, sequence="random", progress=False).irradiance
              for k in (0, 1)]
    l1, l2 = (luminance(h.to(torch.float64)) for h in halves)
    return 0.5 * (halves[0] + halves[1]), 0.25 * (l1 - l2) ** 2, name


def efficiency_ratio(num: torch.Tensor | float, den: torch.Tensor | float) -> torch.Tensor:
    """``num / den`` of two costs (relative MSE x time or traced rays), each an estimate that may
    fall to 0 or below (the reference's variance is taken off the errors): inf where only ``den``
    does (that sampler's error is below what the reference can measure), 0 where only ``num``
    does, NaN where both do (nothing to compare: a black reference, say)."""
    num, den = torch.as_tensor(num, dtype=torch.float64), torch.as_tensor(den, dtype=torch.float64)
    ratio = num / den.clamp_min(1e-300)
    ratio = torch.where(den <= 0, torch.inf, torch.where(num <= 0, 0.0, ratio))
    return torch.where((den <= 0) & (num <= 0), torch.nan, ratio)


def bootstrap_ratio(err_a: torch.Tensor, t_a: float, err_b: torch.Tensor, t_b: float, n: int = 2000, seed: int = 0) -> tuple[float, float]:
    """95% interval of ``(mean err_b * t_b) / (mean err_a * t_a)`` resampling points jointly
    (:func:`efficiency_ratio` of each resample; an end is inf when more than 2.5% of the
    resamples put a's error at or below 0, NaN when there is nothing to compare)."""
    g = torch.Generator().manual_seed(seed)
    idx = torch.randint(0, err_a.numel(), (n, err_a.numel()), generator=g)
    ratio = efficiency_ratio(err_b[idx].mean(1) * t_b, err_a[idx].mean(1) * t_a)
    if torch.isnan(ratio).all():
        return float("nan"), float("nan")
    ratio = ratio[~torch.isnan(ratio)]
    lo, hi = torch.quantile(ratio, torch.tensor([0.025, 0.975], dtype=ratio.dtype), interpolation="nearest")
    return float(lo), float(hi)


def run(args: argparse.Namespace) -> dict:
    results: dict = {"command": "python benchmarks/efficiency.py " + " ".join(args.argv), "load_average_start": os.getloadavg(), "scenes": {}}
    if args.env is not None:  # your own files
        builders = [lambda: from_files(args.env, args.points, args.mesh, args.env_up, args.env_rotate)]
    else:
        builders = [functools.partial(BENCHMARK_SCENES[name], points_per_side=args.points_per_side) for name in args.scenes or BENCHMARK_SCENES]
    for builder in builders:
        built = builder()
        name = built.name
        if args.triangles and built.meshes:  # the same surfaces in more triangles: dearer rays
            built = subdivided(built, args.triangles)
        scene = built.scene()
        pos, nrm = built.positions, built.normals
        ref, ref_var, ref_name = reference(scene, pos, nrm, built.env, args.reference)
        # Cost of a candidate of the affinity sampler relative to one traced ray: the ray cost is
        # the engine's own Embree queries on the base's rays (2 threads, best of 3); the candidate
        # cost is the rest of a gather.
        aff = ta.AffinitySampler(ta.EnvironmentSampler(built.env), candidate_cost=args.candidate_cost)
        c_ray, occluded = ray_cost(scene, pos, nrm, ta.EnvironmentSampler(built.env), threads=args.threads or os.cpu_count() or 1)
        opts = dict(engine=args.engine, threads=args.threads)
        first = ta.gather_irradiance(scene, pos, nrm, aff, 256, seed=1, **opts).seconds  # warm-up (loads the engine)
        wet = min((ta.gather_irradiance(scene, pos, nrm, aff, 256, seed=1, **opts) for _ in range(3)), key=lambda r: r.seconds)
        c_cand = max(wet.seconds - float(wet.traced.sum()) * c_ray, 0.0) / float(wet.candidates.sum())
        table = {"triangles": scene.n_triangles if scene is not None else 0, "reference_sampler": ref_name,
                 "candidate_cost_over_ray": c_cand / c_ray if c_ray > 0 else float("inf"), "first_call_seconds": first,
                 "ns_per_candidate": c_cand * 1e9, "ns_per_ray": c_ray * 1e9, "occluded_share": occluded, "runs": {}}
        for budget in args.budgets:
            row: dict = {}
            chosen = samplers(built.env, args.candidate_cost, args.product_fraction, args.share_size)
            for sampler in chosen.values():
                ta.gather_irradiance(scene, pos, nrm, sampler, budget, seed=99, **opts)  # warm-up
            sums = {label: {"errs": [], "times": [], "traced": 0, "cands": 0, "cost": 0.0} for label in chosen}
            # Seeds outside, samplers inside, and then more timed calls of seed 0: every sampler's
            # calls are spread over the same stretch of the machine's load, and its time is the
            # best of them (the gathers are tens of milliseconds; the machine's noise only adds).
            for seed in range(args.seeds + args.extra_timings):
                for label, sampler in chosen.items():
                    r = ta.gather_irradiance(scene, pos, nrm, sampler, budget, seed=seed if seed < args.seeds else 0, **opts)
                    acc = sums[label]
                    acc["times"].append(r.seconds)
                    if seed >= args.seeds:
                        continue
                    acc["errs"].append(rel_mse(r.irradiance, ref, ref_var))
                    acc["traced"] += int(r.traced.sum())
                    acc["cands"] += int(r.candidates.sum())
                    # Per point: its estimated variance (luminance, of the estimate) x its traced rays.
                    acc["cost"] = acc["cost"] + luminance(r.variance.to(torch.float64)) * r.traced.to(torch.float64)
            for label, acc in sums.items():
                err = torch.stack(acc["errs"]).mean(0)  # (P,)
                row[label] = {
                    "err": err,
                    "variance_x_traced": acc["cost"] / args.seeds,
                    "rel_mse": float(err.mean()),
                    "seconds": min(acc["times"]),
                    "traced_per_point": acc["traced"] / args.seeds / len(pos),
                    "candidates_per_point": acc["cands"] / args.seeds / len(pos),
                }
            for label, base in BASE_OF.items():
                if label not in row:  # (equal-area cells on a map whose width does not allow them)
                    continue
                a, b = row[label], row[base]
                a["efficiency_ratio_equal_time"] = float(efficiency_ratio(b["rel_mse"] * b["seconds"], a["rel_mse"] * a["seconds"]))
                a["ci95_equal_time"] = bootstrap_ratio(a["err"], a["seconds"], b["err"], b["seconds"])
                a["efficiency_ratio_equal_traced"] = float(efficiency_ratio(b["rel_mse"] * b["traced_per_point"], a["rel_mse"] * a["traced_per_point"]))
                a["ci95_equal_traced"] = bootstrap_ratio(a["err"], a["traced_per_point"], b["err"], b["traced_per_point"])
                # The distribution over points of the gain at equal traced rays, from each point's
                # own variance estimate (steadier per point than its squared error): worst decile, median.
                lit = b["variance_x_traced"] > 0
                gain = b["variance_x_traced"][lit] / a["variance_x_traced"][lit].clamp_min(1e-300)
                quantiles = torch.quantile(gain, torch.tensor([0.1, 0.5], dtype=gain.dtype)) if lit.any() else torch.ones(2)
                a["point_gain_equal_traced_p10_p50"] = [float(q) for q in quantiles]
            mis = row["mis"]
            for v in row.values():
                v["vs_mis_equal_time"] = float(efficiency_ratio(mis["rel_mse"] * mis["seconds"], v["rel_mse"] * v["seconds"]))
                v["ci95_vs_mis"] = bootstrap_ratio(v["err"], v["seconds"], mis["err"], mis["seconds"])
            for v in row.values():
                v["efficiency"] = float(efficiency_ratio(1.0, v["rel_mse"] * v["seconds"]))
                del v["err"], v["variance_x_traced"]
            table["runs"][str(budget)] = row
        results["scenes"][name] = table
        print_scene(name, table)
    return results


def times(ratio: float, width: int = 0) -> str:
    """A ratio as ``1.23x`` (``n/a`` when there is nothing to compare)."""
    return ("n/a" if math.isnan(ratio) else f"{ratio:.2f}x").rjust(width)


def interval(lo: float, hi: float) -> str:
    return "[n/a]" if math.isnan(lo) else f"[{lo:.2f}, {hi:.2f}]"


def print_scene(name: str, table: dict) -> None:
    print(
        f"\n== {name}  ({table['triangles']} triangles; affinity sampler: {table['ns_per_candidate']:.0f} ns a candidate besides tracing, "
        f"{table['ns_per_ray']:.0f} ns a traced ray: ratio {table['candidate_cost_over_ray']:.2f}; "
        f"first call {table['first_call_seconds']:.3f} s; reference {table['reference_sampler']}; load {os.getloadavg()[0]:.2f})"
    )
    occluded = table["occluded_share"]
    print(f"   {occluded:.1%} of env's traced rays hit an occluder: rejecting every one of them (and no other) would trace "
          f"{1 / max(1 - occluded, 1e-9):.2f}x fewer rays for the same estimates (compare the @traced column)")
    print(f"{'budget':>6} {'sampler':<21} {'relMSE':>9} {'time s':>7} {'traced':>7} {'cand':>6}  "
          f"{'/mis @time [95% CI]':<23} {'eff/base @time [95% CI]':<26} {'@traced [95% CI]':<24}")
    for budget, row in table["runs"].items():
        for label, v in row.items():
            extra = f"{times(v['vs_mis_equal_time'], 7)} {interval(*v['ci95_vs_mis'])}".ljust(24)
            if "efficiency_ratio_equal_time" in v:
                p10, p50 = v["point_gain_equal_traced_p10_p50"]
                extra += (f"{times(v['efficiency_ratio_equal_time'], 6)} {interval(*v['ci95_equal_time'])}".ljust(26)
                          + f" {times(v['efficiency_ratio_equal_traced'], 6)} {interval(*v['ci95_equal_traced'])}".ljust(24)
                          + f"  points p10 {p10:.2f}x p50 {p50:.2f}x")
            print(f"{budget:>6} {label:<21} {v['rel_mse']:9.3g} {v['seconds']:7.3f} {v['traced_per_point']:7.1f} {v['candidates_per_point']:6.0f}  {extra}")


def main(argv: list[str] | None = None) -> None:
    import sys

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", nargs="+", default=None, choices=list(BENCHMARK_SCENES), help="built-in scenes (default: all)")
    p.add_argument("--env", help="your own scene instead: an RGB equirectangular OpenEXR map (with --points, and --mesh for occluders)")
    p.add_argument("--points", help="with --env: an .npz of positions (P, 3) and normals (P, 3)")
    p.add_argument("--mesh", help="with --env: an occluder mesh file (.ply, .obj, .glb, .gltf, .stl, .off)")
    p.add_argument("--env-up", choices=("z", "y"), default="z", help="with --env: world axis the map's top row faces")
    p.add_argument("--env-rotate", type=float, default=0.0, help="with --env: rotation of the map about its up axis, degrees")
    p.add_argument("--budgets", nargs="+", type=int, default=[64, 256])
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--extra-timings", type=int, default=4, help="timed calls of seed 0 besides the seeds' (a time is the best of all)")
    p.add_argument("--points-per-side", type=int, default=16)
    p.add_argument("--reference", type=int, default=65536, help="candidates per point of the reference")
    p.add_argument("--product-fraction", type=float, default=0.7, help="product share of the product-mis mixture (the rest cosine)")
    p.add_argument("--share-size", type=int, default=16, help="points per share group of the 'group' samplers")
    p.add_argument("--triangles", type=int, default=None,
                   help="split every scene's triangles (4 ways, on their own planes) until it has at least this many: the same answers, dearer rays")
    p.add_argument("--candidate-cost", type=float, default=0.25, help="candidate cost the efficient rule assumes")
    p.add_argument("--engine", choices=["native", "torch"], default=None, help="engine (default: native where it runs)")
    p.add_argument("--threads", type=int, default=None, help="native engine threads (default: the CPU count)")
    p.add_argument("--json", help="write the results here")
    args = p.parse_args(argv)
    if args.env is not None and (args.points is None or args.scenes is not None):
        p.error("--env takes --points (and --mesh for occluders), and no --scenes: it is the scene")
    if args.env is None and (args.points is not None or args.mesh is not None):
        p.error("--points and --mesh describe your own scene: give its --env too")
    args.argv = sys.argv[1:] if argv is None else argv
    start = time.perf_counter()
    results = run(args)
    print(f"\n{time.perf_counter() - start:.0f} s; command: {results['command']}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=1)


if __name__ == "__main__":
    main()
