"""Figure 2 of the paper: a sphere's shadow at 64, 128, 256 and 512 rays per pixel.

The built-in ``sphere_shadow`` scene rendered with the affinity sampler over the environment
sampler, ``rule="paper"`` (the paper's map: 16 x 32 finest level, 5 levels, tol 1) by default.
Budgets are candidates per pixel (the unbiased default budget; the traced count is printed).
Under each panel, for one pixel in the penumbra (picked on the 512 render: ground irradiance
about half of the lit ground's): its affinity map (finest level; each pixel is
``map.affinity`` at the pixel-centre direction, i.e. the value a candidate there would be
accepted with after the gather, coarser levels filling empty pixels as in the query) from a
gather at that single point with the same settings, and that gather's candidates in
(phi, theta) (red: occluded, green: unoccluded; candidates outside the hemisphere omitted).

    python examples/figure_sphere_shadow.py [--out docs/figures/sphere_shadow.png] [--rule paper]
"""

from __future__ import annotations

import argparse
import math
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
from torch_affinity.render import render  # noqa: E402
from torch_affinity.scenes import sphere_shadow  # noqa: E402
from torch_affinity.sequences import make_sequence  # noqa: E402
from torch_affinity.warp import direction_to_spherical  # noqa: E402

BUDGETS = (64, 128, 256, 512)


def make_sampler(env: ta.EnvironmentMap, rule: str) -> ta.AffinitySampler:
    return ta.AffinitySampler(ta.EnvironmentSampler(env), rule=rule)


def pick_penumbra(img) -> tuple[int, int]:
    """(row, col) of a ground pixel whose irradiance is closest to half the lit ground's,
    preferring pixels near the shadow's centre column."""
    ground = img.mask & (img.position[..., 2].abs() < 1e-3)
    E = luminance(img.irradiance.reshape(-1, 3)).reshape(img.height, img.width)
    lit = float(torch.quantile(E[ground].float(), 0.9))
    shadow = ground & (E < 0.2 * lit)
    rr, cc = torch.nonzero(shadow, as_tuple=True)
    r0, c0 = float(rr.double().mean()), float(cc.double().mean())
    rows, cols = torch.meshgrid(torch.arange(img.height), torch.arange(img.width), indexing="ij")
    score = (E / lit - 0.5).abs() + 0.01 * ((rows - r0) ** 2 + (cols - c0) ** 2).sqrt()
    score = torch.where(ground & (E > 0.3 * lit) & (E < 0.7 * lit), score, torch.full_like(score, math.inf))
    k = int(torch.argmin(score))
    return k // img.width, k % img.width


def point_inset(scene, env, pos, nrm, rule: str, rays: int, seed: int):
    """Affinity map (h, 2h) of the finest level and the candidates of a one-point gather."""
    sampler = make_sampler(env, rule)
    P, N = pos.reshape(1, 3).float(), nrm.reshape(1, 3).float()
    # The torch engine keeps the point's map in the sampler's rule (the native one keeps maps per
    # thread); both make the same decisions.
    result = ta.gather_irradiance(scene, P, N, sampler, rays, seed=seed, engine="torch")
    amap = sampler.rule.map
    h = amap.heights[0]
    theta = (torch.arange(h, dtype=torch.float64) + 0.5) * math.pi / h
    phi = (torch.arange(2 * h, dtype=torch.float64) + 0.5) * math.pi / h
    t, p = torch.meshgrid(theta, phi, indexing="ij")
    wi = torch.stack((t.sin() * p.cos(), t.sin() * p.sin(), t.cos()), -1).reshape(-1, 3)
    if rule == "paper":
        a = amap.affinity(torch.zeros(len(wi), dtype=torch.int64), wi).reshape(h, 2 * h)
    else:
        a = sampler.rule.accept(torch.zeros(len(wi), dtype=torch.int64), wi).reshape(h, 2 * h)
    # the same candidates the gather drew: same sequence, same point index (0), same counters
    u = make_sequence("halton", sampler.dims, seed).sample(torch.zeros(1, dtype=torch.int64), torch.zeros(1, dtype=torch.int64), rays).reshape(-1, sampler.dims)
    rec = sampler.base.sample(u, N.to(torch.float64).expand(rays, 3))
    keep = rec.weight > 0
    wi_c = rec.wi[keep]
    occ = scene.occluded(ta.offset_origins(P, N).expand(len(wi_c), 3).contiguous(), wi_c.to(torch.float32).contiguous()).bool()
    th, ph = direction_to_spherical(wi_c.to(torch.float64))
    return a.numpy(), th.numpy(), ph.numpy(), occ.numpy(), result


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="docs/figures/sphere_shadow.png")
    p.add_argument("--width", type=int, default=128, help="panel width (height = 3/4 of it)")
    p.add_argument("--rule", choices=("paper", "efficient"), default="paper")
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args(argv)
    t_start = time.perf_counter()

    built = sphere_shadow()
    scene, env = built.scene(), built.env
    W, H = args.width, max(1, args.width * 3 // 4)
    cam = PinholeCamera(position=(1.5, -5.0, 4.5), look_at=(-0.8, -0.45, 0.4), up=(0, 0, 1), fov_deg=38.0, width=W, height=H)
    render(scene, env, cam, make_sampler(env, args.rule), 16, seed=99)  # warm-up (compilation)
    images = {}
    for n in BUDGETS:
        images[n] = render(scene, env, cam, make_sampler(env, args.rule), n, seed=args.seed)
    row, col = pick_penumbra(images[BUDGETS[-1]])
    pos, nrm = images[BUDGETS[-1]].position[row, col], images[BUDGETS[-1]].normal[row, col]
    print(f"rule={args.rule}; penumbra pixel (row {row}, col {col}) at {[round(float(x), 3) for x in pos]}")

    m = images[BUDGETS[-1]].mask & (images[BUDGETS[-1]].albedo.sum(-1) > 0)
    E_ref = luminance(images[BUDGETS[-1]].rgb[m])
    scale = 0.8 / float(torch.quantile(E_ref.float(), 0.98))
    fig = plt.figure(figsize=(2.2 * len(BUDGETS), 3.0), dpi=110)
    gs = fig.add_gridspec(2, 2 * len(BUDGETS), height_ratios=(H / W * 2, 1.0), hspace=0.45, wspace=0.08)
    print(f"{'rays':>5} {'traced/px':>9} {'time s':>7}  point: {'traced':>6} {'cand':>5} {'affinity min':>12}")
    for k, n in enumerate(BUDGETS):
        img = images[n]
        ax = fig.add_subplot(gs[0, 2 * k : 2 * k + 2])
        ax.imshow(to_srgb8(img.rgb.numpy() * scale), interpolation="nearest")
        ax.plot([col], [row], marker="s", ms=5, mfc="none", mec="yellow", mew=1.0)
        ax.set_axis_off()
        ax.set_title(f"{n} rays/px ({float(img.traced[m].double().mean()):.0f} traced)\n{img.seconds:.2f} s", fontsize=7)
        a, th, ph, occ, res = point_inset(scene, env, pos, nrm, args.rule, n, args.seed)
        ax_a = fig.add_subplot(gs[1, 2 * k])
        ax_a.imshow(a, cmap="gray", vmin=0, vmax=1, extent=(0, 2 * math.pi, math.pi, 0), aspect="auto", interpolation="nearest")
        ax_a.set_ylim(math.pi / 2 + 0.05, 0)  # the upper hemisphere (normal +Z)
        ax_a.set_title(f"affinity\nmin {a.min():.2f}", fontsize=6)
        ax_s = fig.add_subplot(gs[1, 2 * k + 1])
        ax_s.set_facecolor("black")
        ax_s.scatter(ph[~occ], th[~occ], s=1.5, c="lime", linewidths=0)
        ax_s.scatter(ph[occ], th[occ], s=1.5, c="red", linewidths=0)
        ax_s.set_xlim(0, 2 * math.pi)
        ax_s.set_ylim(math.pi / 2 + 0.05, 0)  # the upper hemisphere (normal +Z)
        ax_s.set_title(f"rays: {int(res.candidates[0])} cand\n{int(res.traced[0])} traced", fontsize=6)
        for axx in (ax_a, ax_s):
            axx.set_xticks([])
            axx.set_yticks([])
        print(f"{n:>5} {float(img.traced[m].double().mean()):9.1f} {img.seconds:7.2f}  "
              f"point: {int(res.traced[0]):>6} {int(res.candidates[0]):>5} {a.min():12.3f}")
    fig.suptitle(f"sphere shadow, affinity sampler (rule={args.rule}) over the environment sampler; insets: yellow pixel, (phi, theta)", fontsize=7, y=1.04)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    fig.savefig(args.out, bbox_inches="tight", pad_inches=0.05)
    print(f"wrote {args.out} ({os.path.getsize(args.out) / 1024:.0f} KB); total {time.perf_counter() - t_start:.1f} s")
    print("command: python examples/figure_sphere_shadow.py " + " ".join(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    main()
