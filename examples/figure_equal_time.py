"""Figure 1 of the paper: environment sampler vs. affinity sampler at equal render time.

Renders the built-in ``sphere_shadow`` scene (a sphere over a ground plane under a sky with a
small sun) through a pinhole camera twice: with the environment ("PH") sampler at ``--rays``
candidates per pixel, and with the affinity sampler (default, efficiency-aware rule) at the
candidate budget that takes the same wall time (calibrated: a pilot at the same budget, then two
proportional corrections, each timed after a warm-up). Both are compared with a high-budget
reference (MIS mixture sampler, independent seed). Writes a side-by-side PNG with the numbers.

    python examples/figure_equal_time.py [--out docs/figures/equal_time.png] [--width 160] [--rays 64]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

import torch_affinity as ta  # noqa: E402
from torch_affinity.camera import PinholeCamera  # noqa: E402
from torch_affinity.envmap import luminance  # noqa: E402
from torch_affinity.io.png import to_srgb8  # noqa: E402
from torch_affinity.metrics import relative_luminance_errors  # noqa: E402
from torch_affinity.render import render  # noqa: E402
from torch_affinity.scenes import sphere_shadow  # noqa: E402


def rel_mse(img, ref) -> float:
    """Mean relative squared luminance error over reflecting pixels (as benchmarks/efficiency.py)."""
    m = ref.mask & (ref.albedo.sum(-1) > 0)
    return float(relative_luminance_errors(img.rgb[m], ref.rgb[m]).mean())


def timed(scene, env, cam, sampler, rays: int, seed: int, repeat: int = 2):
    """Best-of-``repeat`` render (the wall times of a shared machine drift)."""
    best = None
    for _ in range(repeat):
        img = render(scene, env, cam, sampler, rays, seed=seed)
        if best is None or img.seconds < best.seconds:
            best = img
    return best


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="docs/figures/equal_time.png")
    p.add_argument("--width", type=int, default=160, help="image width (height = 3/4 of it)")
    p.add_argument("--rays", type=int, default=64, help="candidates per pixel of the environment sampler")
    p.add_argument("--reference", type=int, default=2048, help="candidates per pixel of the reference")
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args(argv)
    t_start = time.perf_counter()

    built = sphere_shadow()
    scene, env = built.scene(), built.env
    W, H = args.width, max(1, args.width * 3 // 4)
    cam = PinholeCamera(position=(3.5, -6.0, 3.2), look_at=(-0.6, -0.3, 0.6), up=(0, 0, 1), fov_deg=40.0, width=W, height=H)
    env_s = ta.EnvironmentSampler(env)
    aff = ta.AffinitySampler(env_s)
    ref_s = ta.MixtureSampler(ta.EnvironmentSampler(env), ta.CosineSampler(env), 0.5)

    print(f"reference: MIS mixture, {args.reference} candidates/pixel, {W}x{H} ...", flush=True)
    ref = render(scene, env, cam, ref_s, args.reference, seed=10_000, sequence="random")
    print(f"  {ref.seconds:.1f} s", flush=True)

    # warm-up (loads the compiled native engine, Embree caches)
    render(scene, env, cam, env_s, args.rays, seed=99)
    render(scene, env, cam, aff, args.rays, seed=99)

    img_env = timed(scene, env, cam, env_s, args.rays, args.seed)
    target = img_env.seconds
    M = args.rays
    tried = []
    for _ in range(3):  # proportional calibration: time is close to linear in the candidate budget
        img_aff = timed(scene, env, cam, aff, M, args.seed)
        tried.append((M, img_aff.seconds))
        if abs(img_aff.seconds / target - 1) < 0.05:
            break
        M = max(1, int(round(M * target / img_aff.seconds)))
    M, _ = min(tried, key=lambda mt: abs(mt[1] - target))
    img_aff = timed(scene, env, cam, aff, M, args.seed)
    print("calibration (candidates, seconds): " + ", ".join(f"({m}, {s:.3f})" for m, s in tried))

    m = img_env.mask & (img_env.albedo.sum(-1) > 0)
    rows = []
    for label, img, budget in (("environment (PH)", img_env, args.rays), ("affinity (efficient)", img_aff, M)):
        rows.append({
            "label": label, "candidates": budget,
            "traced_per_pixel": float(img.traced[m].double().mean()),
            "candidates_per_pixel": float(img.candidates[m].double().mean()),
            "seconds": img.seconds, "rel_mse": rel_mse(img, ref),
        })
    print(f"\n{'sampler':<22} {'cand/px':>8} {'traced/px':>9} {'time s':>7} {'relMSE':>9}")
    for r in rows:
        print(f"{r['label']:<22} {r['candidates_per_pixel']:8.1f} {r['traced_per_pixel']:9.1f} {r['seconds']:7.3f} {r['rel_mse']:9.4g}")
    print(f"relMSE ratio env / affinity at equal time: {rows[0]['rel_mse'] / rows[1]['rel_mse']:.2f}x")

    # one exposure for both panels, from the reference's reflecting pixels
    scale = 0.8 / float(torch.quantile(luminance(ref.rgb[m]).float(), 0.98))
    fig, axes = plt.subplots(1, 2, figsize=(2 * W / 80 + 0.3, H / 80 + 0.75), dpi=100)
    for ax, img, r in zip(axes, (img_env, img_aff), rows):
        ax.imshow(to_srgb8(img.rgb.numpy() * scale), interpolation="nearest")
        ax.set_axis_off()
        ax.set_title(
            f"{r['label']}\n{r['candidates_per_pixel']:.0f} cand/px, {r['traced_per_pixel']:.1f} traced/px\n"
            f"{r['seconds']:.2f} s, relMSE {r['rel_mse']:.3g}", fontsize=8,
        )
    fig.tight_layout(pad=0.3)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    fig.savefig(args.out, bbox_inches="tight", pad_inches=0.05)
    print(f"wrote {args.out} ({os.path.getsize(args.out) / 1024:.0f} KB); total {time.perf_counter() - t_start:.1f} s")
    print("command: python examples/figure_equal_time.py " + " ".join(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    main()
