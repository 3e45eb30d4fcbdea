"""Speed / accuracy trade-off: relative MSE against a reference versus wall time, per sampler.

For each built-in scene and sampler, a sweep of candidate budgets; every point of a curve is the
mean per-point relative squared luminance error (``rel_mse`` of benchmarks/efficiency.py) against
a high-count reference (``reference`` of benchmarks/efficiency.py: its own variance is taken
off), averaged over ``--seeds`` runs, at the shortest wall time of those runs (each sampler
warmed up first; the minimum resists the contention of a shared machine). Samplers: ``env``,
``mis`` (one-sample mixture 50/50), ``product``, ``product-mis`` (product and cosine, 50/50),
``affinity(env)`` (efficient rule), ``paper(env)`` (the paper's rule), and sweeps of the paper
rule's ``tol`` {0.5, 1, 4} and both rules' map ``resolution`` {8, 16, 32} (``--samplers`` picks some).

Peer, measured in the same run: Mitsuba 3 estimating the same irradiance at the same points
(same triangles, an ``envmap`` emitter built from the same lat-long radiance, rotated so that its
directions agree with ours) with two-technique MIS (emitter sampling and cosine-hemisphere
sampling, half of the budget each, power heuristic; visibility by ``scene.ray_test``). It runs in
a subprocess (a Dr.Jit backend failure aborts the process): ``llvm_ad_rgb`` vectorised over
points x samples when it works, else ``scalar_rgb`` on a subset of points and small budgets. The
LLVM backend needs libLLVM >= 15 with ``fmaximum`` support (LLVM 15 aborts with "Cannot select
fmaximum"); point ``--llvm`` (or ``DRJIT_LIBLLVM_PATH``) to a recent one. Mitsuba's envmap
filters bilinearly, so the map is upsampled x ``--mitsuba-upsample`` (nearest) before it is
handed over; a one-hot-pixel check prints how close Mitsuba's irradiance then is to ours.

    python benchmarks/tradeoff.py [--scenes sphere_shadow window_room] [--json docs/figures/tradeoff.json] \
        [--png docs/figures/tradeoff.png] [--llvm /path/to/libLLVM.so]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch

import torch_affinity as ta
from torch_affinity.scenes import BUILTIN_SCENES, hot_pixel_map

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from efficiency import reference, rel_mse  # noqa: E402


def samplers(env: ta.EnvironmentMap) -> dict:
    e = ta.EnvironmentSampler(env)
    out = {
        "env": e,
        "mis": ta.MixtureSampler(ta.EnvironmentSampler(env), ta.CosineSampler(env), 0.5),
        "product": ta.ProductSampler(env),
        "product-mis": ta.MixtureSampler(ta.ProductSampler(env), ta.CosineSampler(env), 0.5),
        "affinity(env)": ta.AffinitySampler(e),
        "paper(env)": ta.AffinitySampler(e, rule="paper"),
    }
    for tol in (0.5, 4.0):
        out[f"paper tol={tol:g}"] = ta.AffinitySampler(e, rule="paper", tol=tol)
    for res in (8, 32):
        out[f"paper res={res}"] = ta.AffinitySampler(e, rule="paper", resolution=res)
    for res in (8, 16):
        out[f"affinity res={res}"] = ta.AffinitySampler(e, resolution=res)
    return out


# ---------------------------------------------------------------------------------------------
# Mitsuba 3 peer (runs in a worker subprocess)

def _mitsuba_worker(job_path: str) -> None:
    """Read a job (npz), print one JSON line of results. Imports Mitsuba only here."""
    job = np.load(job_path, allow_pickle=False)
    variant = str(job["variant"])
    import drjit as dr
    import mitsuba as mi

    mi.set_variant(variant)
    # Our map: theta from +Z, phi from +X towards +Y, u = phi / 2 pi. Mitsuba's envmap (local
    # frame): theta from +Y, u = atan2(x, -z) / 2 pi, the mirror image of ours; so flip the
    # columns (u -> 1 - u) and rotate: local = R^T world with local = (-w_y, w_z, -w_x).
    Rt = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])
    M = np.eye(4)
    M[:3, :3] = Rt.T
    up = int(job["upsample"])

    def load(radiance: np.ndarray, ply: str | None):
        img = np.repeat(np.repeat(radiance[:, ::-1], up, 0), up, 1)
        bitmap = mi.Bitmap(np.ascontiguousarray(img, dtype=np.float32))
        d = {"type": "scene", "emitter": {"type": "envmap", "bitmap": bitmap, "to_world": mi.ScalarTransform4f(M)}}
        if ply:
            d["mesh"] = {"type": "ply", "filename": ply}
        return mi.load_dict(d)

    def pos_val(x):
        return dr.select(x > 0, x, 0.0)  # (dr.maximum lowers to fmaximum, which LLVM 15 cannot select)

    def estimate_llvm(scene, p: np.ndarray, n: np.ndarray, S: int, seed: int) -> np.ndarray:
        """(P, 3) MIS irradiance with S/2 emitter + S/2 cosine samples per point (power heuristic)."""
        P, half = len(p), max(1, S // 2)
        N = P * half
        it = dr.zeros(mi.Interaction3f, N)
        it.p = mi.Point3f(*[np.repeat(p[:, k], half).astype(np.float32) for k in range(3)])
        it.n = mi.Normal3f(*[np.repeat(n[:, k], half).astype(np.float32) for k in range(3)])
        it.t = 0.0
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed(seed, N)
        emitter = scene.environment()
        # emitter sampling
        ds, w = scene.sample_emitter_direction(it, sampler.next_2d(), True)
        cos_e = pos_val(dr.dot(it.n, ds.d))
        pb = cos_e / dr.pi
        term_e = w * cos_e * dr.select(ds.pdf > 0, dr.square(ds.pdf) / (dr.square(ds.pdf) + dr.square(pb)), 0.0)
        # cosine-hemisphere (BSDF) sampling
        local = mi.warp.square_to_cosine_hemisphere(sampler.next_2d())
        d = mi.Frame3f(it.n).to_world(local)
        pdf_b = local.z / dr.pi
        visible = ~scene.ray_test(it.spawn_ray(d))
        si = dr.zeros(mi.SurfaceInteraction3f, N)
        si.wi = -d
        L = emitter.eval(si)
        dsb = dr.zeros(mi.DirectionSample3f, N)
        dsb.d = d
        pe = emitter.pdf_direction(it, dsb)
        wb = dr.select(pdf_b > 0, dr.square(pdf_b) / (dr.square(pdf_b) + dr.square(pe)), 0.0)
        term_b = dr.select(visible & (pdf_b > 0), L * dr.pi * wb, 0.0)
        tot = term_e + term_b
        dr.eval(tot)
        arr = np.stack([np.array(tot[k]) for k in range(3)], 1)
        return arr.reshape(P, half, 3).mean(1)

    def estimate_scalar(scene, p: np.ndarray, n: np.ndarray, S: int, seed: int) -> np.ndarray:
        P, half = len(p), max(1, S // 2)
        emitter = scene.environment()
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed(seed)
        out = np.zeros((P, 3))
        for i in range(P):
            it = mi.Interaction3f()
            it.p, it.n, it.t = mi.Point3f(*p[i]), mi.Normal3f(*n[i]), 0.0
            frame = mi.Frame3f(it.n)
            acc = np.zeros(3)
            for _ in range(half):
                ds, w = scene.sample_emitter_direction(it, sampler.next_2d(), True)
                c = max(float(dr.dot(it.n, ds.d)), 0.0)
                if ds.pdf > 0 and c > 0:
                    pb = c / math.pi
                    acc += np.array(w) * c * ds.pdf**2 / (ds.pdf**2 + pb**2)
                local = mi.warp.square_to_cosine_hemisphere(sampler.next_2d())
                if local.z > 0:
                    d = frame.to_world(local)
                    if not scene.ray_test(it.spawn_ray(d)):
                        si = mi.SurfaceInteraction3f()
                        si.wi = -d
                        dsb = mi.DirectionSample3f()
                        dsb.d = d
                        pe, pb = float(emitter.pdf_direction(it, dsb)), float(local.z) / math.pi
                        acc += np.array(emitter.eval(si)) * math.pi * pb**2 / (pb**2 + pe**2)
            out[i] = acc / half
        return out

    estimate = estimate_llvm if variant.startswith("llvm") else estimate_scalar
    result: dict = {"variant": variant, "runs": {}}
    # check: one hot pixel, irradiance at an upward point (ours is exact for a piecewise-constant map)
    H, row, col, value = 32, 8, 5, 1e3
    hot = hot_pixel_map(H, row, col, value).numpy()
    t0, t1 = row * math.pi / H, (row + 1) * math.pi / H
    exact = value * (math.pi / H) * (math.sin(t1) ** 2 - math.sin(t0) ** 2) / 2
    n_check = 200_000 if variant.startswith("llvm") else 4000
    got = estimate(load(hot, None), np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]), n_check, 3)[0, 0]
    result["hot_pixel_check"] = {"exact": exact, "mitsuba": float(got), "rel_diff": float(got / exact - 1), "samples": n_check}
    scene = load(job["env"], str(job["ply"]) if str(job["ply"]) else None)
    p, n = job["positions"].astype(np.float64), job["normals"].astype(np.float64)
    for S in [int(b) for b in job["budgets"]]:
        estimate(scene, p, n, S, 999)  # warm-up (JIT compilation)
        runs = []
        for seed in range(int(job["seeds"])):
            t = time.perf_counter()
            E = estimate(scene, p, n, S, seed)
            runs.append((E.tolist(), time.perf_counter() - t))
        result["runs"][str(S)] = runs
    print("RESULT " + json.dumps(result), flush=True)


def run_mitsuba(args, built, pos: torch.Tensor, nrm: torch.Tensor, tmp: str) -> dict | None:
    """The peer's estimates (or None, printing why)."""
    try:
        import mitsuba  # noqa: F401
    except Exception as err:  # noqa: BLE001
        print(f"[mitsuba] not available ({type(err).__name__}: {err}); skipping the peer")
        return None
    if not torch.allclose(built.env.to_world, torch.eye(3, dtype=torch.float64)):
        print("[mitsuba] maps with a to_world rotation are not handled here; skipping the peer")
        return None
    ply = ""
    if built.meshes:
        import trimesh

        ply = os.path.join(tmp, f"{built.name}.ply")
        trimesh.util.concatenate(built.meshes).export(ply)
    env = os.environ.copy()
    if args.llvm:
        env["DRJIT_LIBLLVM_PATH"] = args.llvm
    for variant, P, budgets in (("llvm_ad_rgb", len(pos), args.budgets), ("scalar_rgb", min(len(pos), 16), [b for b in args.budgets if b <= 64])):
        job = os.path.join(tmp, f"job_{built.name}_{variant}.npz")
        np.savez(job, variant=variant, upsample=args.mitsuba_upsample, env=built.env.radiance.numpy(), ply=ply,
                 positions=pos[:P].numpy(), normals=nrm[:P].numpy(), budgets=np.array(budgets), seeds=args.seeds)
        proc = subprocess.run([sys.executable, os.path.abspath(__file__), "--mitsuba-worker", job],
                              env=env, capture_output=True, text=True, timeout=args.mitsuba_timeout)
        line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")), None)
        if proc.returncode == 0 and line:
            out = json.loads(line[len("RESULT "):])
            out["points"] = P
            if P < len(pos):
                print(f"[mitsuba] {variant} is not vectorised: peer on the first {P} points, budgets {budgets}")
            return out
        err = [ln for ln in (proc.stderr or "").splitlines() if ln.strip() and not ln.startswith(" ")]
        print(f"[mitsuba] variant {variant} failed (exit {proc.returncode}): {' | '.join(err[-3:])[:300]}")
    print("[mitsuba] no usable variant; skipping the peer")
    return None


# ---------------------------------------------------------------------------------------------

def run(args) -> dict:
    results: dict = {"command": "python benchmarks/tradeoff.py " + " ".join(args.argv), "threads": torch.get_num_threads(), "scenes": {}}
    tmp = tempfile.mkdtemp(prefix="tradeoff_")
    for name in args.scenes:
        built = BUILTIN_SCENES[name](points_per_side=args.points_per_side)
        scene, pos, nrm = built.scene(), built.positions, built.normals
        ref, ref_var, _ = reference(scene, pos, nrm, built.env, args.reference)
        table: dict = {}
        chosen = samplers(built.env)
        for label, sampler in ((k, v) for k, v in chosen.items() if not args.samplers or k in args.samplers):
            curve = []
            for budget in args.budgets:
                ta.gather_irradiance(scene, pos, nrm, sampler, budget, seed=99)  # warm-up (compilation per shape)
                errs, secs, traced = [], [], 0
                for seed in range(args.seeds):
                    r = ta.gather_irradiance(scene, pos, nrm, sampler, budget, seed=seed)
                    errs.append(float(rel_mse(r.irradiance, ref, ref_var).mean()))
                    secs.append(r.seconds)
                    traced += int(r.traced.sum())
                curve.append({"budget": budget, "rel_mse": float(np.mean(errs)), "seconds": min(secs), "traced_per_point": traced / args.seeds / len(pos)})
            table[label] = curve
            print(f"  {name}: {label} done", flush=True)
        peer = None if args.no_mitsuba else run_mitsuba(args, built, pos, nrm, tmp)
        if peer is not None:
            P = peer["points"]
            curve = []
            for b, runs in peer["runs"].items():
                errs = [float(rel_mse(torch.tensor(E, dtype=torch.float64), ref[:P], ref_var[:P]).mean()) for E, _ in runs]
                curve.append({"budget": int(b), "rel_mse": float(np.mean(errs)), "seconds": float(min(s for _, s in runs)), "traced_per_point": float(b)})
            table[f"mitsuba {peer['variant']} MIS" + (f" ({P} points)" if P < len(pos) else "")] = curve
            results.setdefault("mitsuba", {})[name] = {"variant": peer["variant"], "points": P, "hot_pixel_check": peer["hot_pixel_check"]}
            hp = peer["hot_pixel_check"]
            print(f"[mitsuba] hot-pixel check: exact {hp['exact']:.4f}, mitsuba {hp['mitsuba']:.4f} ({100 * hp['rel_diff']:+.2f}%, {hp['samples']} samples)")
        results["scenes"][name] = table
        print_table(name, table)
    return results


def print_table(name: str, table: dict) -> None:
    print(f"\n== {name}")
    print(f"{'sampler':<28} {'budget':>6} {'relMSE':>10} {'time s':>8} {'traced':>7} {'relMSE x s':>10}")
    for label, curve in table.items():
        for c in curve:
            print(f"{label:<28} {c['budget']:>6} {c['rel_mse']:10.4g} {c['seconds']:8.4f} {c['traced_per_point']:7.1f} {c['rel_mse'] * c['seconds']:10.3g}")


def plot(results: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = results["scenes"]
    fig, axes = plt.subplots(1, len(scenes), figsize=(5.2 * len(scenes), 4.2), dpi=100, squeeze=False)
    colors = plt.get_cmap("tab10").colors
    for ax, (name, table) in zip(axes[0], scenes.items()):
        for k, (label, curve) in enumerate(table.items()):
            style = "-o" if "=" not in label else ":."
            color = colors[k % len(colors)]
            if label.startswith("mitsuba"):
                style, color = "--s", "black"
            ax.loglog([c["seconds"] for c in curve], [c["rel_mse"] for c in curve], style, color=color, ms=3, lw=1.2 if "=" not in label else 0.9, label=label)
        ax.set_xlabel("wall time per gather (s)")
        ax.set_ylabel("relative MSE")
        ax.set_title(f"{name} ({results.get('points', '?')} points; budgets {results.get('budgets')})", fontsize=8)
        ax.grid(True, which="both", lw=0.3, alpha=0.5)
        ax.legend(fontsize=6)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--mitsuba-worker"]:
        _mitsuba_worker(argv[1])
        return
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", nargs="+", default=["sphere_shadow", "window_room"], choices=list(BUILTIN_SCENES))
    p.add_argument("--budgets", nargs="+", type=int, default=[16, 32, 64, 128, 256, 512])
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--points-per-side", type=int, default=16)
    p.add_argument("--reference", type=int, default=65536, help="candidates per point of the reference")
    p.add_argument("--samplers", nargs="+", default=None, help="only these of our samplers (default all)")
    p.add_argument("--json", default="docs/figures/tradeoff.json")
    p.add_argument("--png", default="docs/figures/tradeoff.png")
    p.add_argument("--no-mitsuba", action="store_true", help="skip the Mitsuba 3 peer")
    p.add_argument("--llvm", default=os.environ.get("DRJIT_LIBLLVM_PATH"), help="libLLVM for Dr.Jit's LLVM backend")
    p.add_argument("--mitsuba-upsample", type=int, default=8, help="nearest upsampling of the map for Mitsuba's bilinear envmap")
    p.add_argument("--mitsuba-timeout", type=float, default=600)
    args = p.parse_args(argv)
    args.argv = argv
    t = time.perf_counter()
    results = run(args)
    results["points"] = args.points_per_side ** 2
    results["budgets"] = args.budgets
    results["total_seconds"] = time.perf_counter() - t
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    if args.png:
        plot(results, args.png)
    print(f"\nwrote {args.json} and {args.png}; total {results['total_seconds']:.0f} s")
    print("command:", results["command"])


if __name__ == "__main__":
    main()
