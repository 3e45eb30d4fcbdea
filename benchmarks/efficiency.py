"""Efficiency of the affinity sampler against its base, on scenes the package generates itself.

For each scene, sampler and budget: relative MSE against a high-count reference (mixture
sampler, independent seed), wall time, traced and candidate counts, the efficiency
``1 / (relMSE x time)`` and the ratio affinity / base at equal time, with a bootstrap confidence
interval over points; also the ratio at equal traced rays, ``1 / (relMSE x traced)``, and the
measured cost of a candidate relative to a traced ray.

    python benchmarks/efficiency.py --json efficiency.json
"""

from __future__ import annotations

import argparse
import json
import time

import torch

import torch_affinity as ta
from torch_affinity.scenes import BUILTIN_SCENES


def samplers(env: ta.EnvironmentMap, candidate_cost: float) -> dict:
    env_s = ta.EnvironmentSampler(env)
    mis = ta.MixtureSampler(ta.EnvironmentSampler(env), ta.CosineSampler(env), 0.5)
    return {
        "env": env_s,
        "mis": mis,
        "affinity(env)": ta.AffinitySampler(env_s, candidate_cost=candidate_cost),
        "affinity(mis)": ta.AffinitySampler(mis, candidate_cost=candidate_cost),
        "paper(env)": ta.AffinitySampler(env_s, rule="paper"),
    }


BASE_OF = {"affinity(env)": "env", "affinity(mis)": "mis", "paper(env)": "env"}


def rel_mse(est: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """(P,) per-point relative squared error of luminance, regularised for dark points."""
    e, r = ta.envmap.luminance(est), ta.envmap.luminance(ref)
    return (e - r) ** 2 / (r * r + 1e-2 * float((r * r).mean()))


def bootstrap_ratio(err_a: torch.Tensor, t_a: float, err_b: torch.Tensor, t_b: float, n: int = 2000, seed: int = 0) -> tuple[float, float]:
    """95% interval of ``(mean err_b * t_b) / (mean err_a * t_a)`` resampling points jointly."""
    g = torch.Generator().manual_seed(seed)
    idx = torch.randint(0, err_a.numel(), (n, err_a.numel()), generator=g)
    ratio = (err_b[idx].mean(1) * t_b) / (err_a[idx].mean(1) * t_a).clamp_min(1e-300)
    lo, hi = torch.quantile(ratio, torch.tensor([0.025, 0.975], dtype=ratio.dtype))
    return float(lo), float(hi)


def run(args: argparse.Namespace) -> dict:
    results: dict = {"command": "python benchmarks/efficiency.py " + " ".join(args.argv), "scenes": {}}
    for name in args.scenes:
        built = BUILTIN_SCENES[name](points_per_side=args.points_per_side)
        scene = built.scene()
        pos, nrm = built.positions, built.normals
        ref_sampler = ta.MixtureSampler(ta.EnvironmentSampler(built.env), ta.CosineSampler(built.env), 0.5)
        ref = ta.gather_irradiance(scene, pos, nrm, ref_sampler, args.reference, seed=10_000, sequence="random").irradiance
        # Cost of a candidate vs a traced ray for the affinity sampler: without and with tracing.
        aff = ta.AffinitySampler(ta.EnvironmentSampler(built.env), candidate_cost=args.candidate_cost)
        dry = ta.gather_irradiance(None, pos, nrm, aff, 256, seed=1)
        wet = ta.gather_irradiance(scene, pos, nrm, aff, 256, seed=1)
        c_cand = dry.seconds / float(dry.candidates.sum())
        c_ray = max(wet.seconds - dry.seconds, 1e-12) / float(wet.traced.sum())
        table = {"candidate_cost_over_ray": c_cand / c_ray, "runs": {}}
        for budget in args.budgets:
            row: dict = {}
            for label, sampler in samplers(built.env, args.candidate_cost).items():
                errs, secs, traced, cands = [], 0.0, 0, 0
                for seed in range(args.seeds):
                    r = ta.gather_irradiance(scene, pos, nrm, sampler, budget, seed=seed)
                    errs.append(rel_mse(r.irradiance, ref))
                    secs += r.seconds
                    traced += int(r.traced.sum())
                    cands += int(r.candidates.sum())
                err = torch.stack(errs).mean(0)  # (P,)
                row[label] = {
                    "err": err,
                    "rel_mse": float(err.mean()),
                    "seconds": secs / args.seeds,
                    "traced_per_point": traced / args.seeds / len(pos),
                    "candidates_per_point": cands / args.seeds / len(pos),
                }
            for label, base in BASE_OF.items():
                a, b = row[label], row[base]
                a["efficiency_ratio_equal_time"] = (b["rel_mse"] * b["seconds"]) / (a["rel_mse"] * a["seconds"])
                a["ci95_equal_time"] = bootstrap_ratio(a["err"], a["seconds"], b["err"], b["seconds"])
                a["efficiency_ratio_equal_traced"] = (b["rel_mse"] * b["traced_per_point"]) / (a["rel_mse"] * a["traced_per_point"])
                a["ci95_equal_traced"] = bootstrap_ratio(a["err"], a["traced_per_point"], b["err"], b["traced_per_point"])
            for v in row.values():
                v["efficiency"] = 1.0 / (v["rel_mse"] * v["seconds"])
                del v["err"]
            table["runs"][str(budget)] = row
        results["scenes"][name] = table
        print_scene(name, table)
    return results


def print_scene(name: str, table: dict) -> None:
    print(f"\n== {name}  (candidate cost / ray cost of the affinity sampler: {table['candidate_cost_over_ray']:.2f})")
    print(f"{'budget':>6} {'sampler':<14} {'relMSE':>9} {'time s':>7} {'traced':>7} {'cand':>6}  {'eff/base @time [95% CI]':<26} {'@traced [95% CI]':<24}")
    for budget, row in table["runs"].items():
        for label, v in row.items():
            extra = ""
            if "efficiency_ratio_equal_time" in v:
                lo, hi = v["ci95_equal_time"]
                lo2, hi2 = v["ci95_equal_traced"]
                extra = f"{v['efficiency_ratio_equal_time']:5.2f}x [{lo:.2f}, {hi:.2f}]".ljust(26) + f" {v['efficiency_ratio_equal_traced']:5.2f}x [{lo2:.2f}, {hi2:.2f}]"
            print(f"{budget:>6} {label:<14} {v['rel_mse']:9.3g} {v['seconds']:7.3f} {v['traced_per_point']:7.1f} {v['candidates_per_point']:6.0f}  {extra}")


def main(argv: list[str] | None = None) -> None:
    import sys

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", nargs="+", default=list(BUILTIN_SCENES), choices=list(BUILTIN_SCENES))
    p.add_argument("--budgets", nargs="+", type=int, default=[64, 256])
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--points-per-side", type=int, default=16)
    p.add_argument("--reference", type=int, default=16384, help="candidates per point of the reference")
    p.add_argument("--candidate-cost", type=float, default=0.25, help="candidate cost the efficient rule assumes")
    p.add_argument("--json", help="write the results here")
    args = p.parse_args(argv)
    args.argv = sys.argv[1:] if argv is None else argv
    start = time.perf_counter()
    results = run(args)
    print(f"\n{time.perf_counter() - start:.0f} s; command: {results['command']}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=1)


if __name__ == "__main__":
    main()
