"""Command line: ``python -m torch_affinity {gather,example,render,...} ...`` (gather: docs/design.md, Command-line contract)."""

from __future__ import annotations

import argparse
import os
import sys
import zipfile

import numpy as np
import torch

from .envmap import EnvironmentMap
from .gather import check_points, gather_irradiance
from .io.atomic import atomic_path
from .samplers import AffinitySampler, CosineSampler, EnvironmentSampler, MixtureSampler, PowerMISSampler
from .scene import DEFAULT_RAY_EPSILON, Scene

BASE_SAMPLERS = ("env", "cosine", "mis")


def make_base_sampler(name: str, env: EnvironmentMap, mis_fraction: float = 0.5):
    """The base sampler ``env``, ``cosine`` or ``mis`` (one-sample mixture) for a map."""
    if name == "env":
        return EnvironmentSampler(env)
    if name == "cosine":
        return CosineSampler(env)
    if name == "mis":
        return MixtureSampler(EnvironmentSampler(env), CosineSampler(env), mis_fraction)
    if name == "mis-power":
        return PowerMISSampler(EnvironmentSampler(env), CosineSampler(env))
    raise ValueError(f"unknown sampler {name!r}")


def load_points(path: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Read ``positions`` and ``normals`` (P, 3) from an ``.npz`` file and validate them."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"points file not found: {path}")
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise ValueError(f"{path} is a single array, not an .npz with positions and normals")
        with data:
            missing = [k for k in ("positions", "normals") if k not in data.files]
            if missing:
                raise ValueError(f"{path} lacks array(s) {', '.join(missing)} (has: {', '.join(data.files) or 'none'})")
            positions, normals = data["positions"], data["normals"]
    except (zipfile.BadZipFile, OSError) as err:
        raise ValueError(f"{path} is not a readable .npz file: {err}") from None
    except ValueError as err:
        if "pickle" in str(err):  # numpy's fallback for files that are neither .npz nor .npy
            raise ValueError(f"{path} is not an .npz file") from None
        raise
    try:
        return check_points(torch.from_numpy(np.asarray(positions)), torch.from_numpy(np.asarray(normals)))
    except (ValueError, TypeError) as err:
        raise ValueError(f"{path}: {err}") from None


def save_npz_atomic(path: str, **arrays: np.ndarray) -> None:
    """Write an ``.npz`` atomically (:func:`torch_affinity.io.atomic.atomic_path`)."""
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, **arrays)


def _add_gather(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("gather", help="estimate irradiance at shading points", description="Estimate irradiance at the shading points of POINTS.npz.")
    p.add_argument("--env", required=True, help="RGB equirectangular OpenEXR environment map")
    p.add_argument("--mesh", help="occluder mesh (.ply, .obj, .glb); omit for no occluders")
    p.add_argument("--points", required=True, help=".npz with positions (P,3) and normals (P,3)")
    p.add_argument("--sampler", required=True, choices=(*BASE_SAMPLERS, "mis-power", "affinity"), help="direction sampler")
    p.add_argument("--base", choices=BASE_SAMPLERS, default="env", help="base sampler of 'affinity' (default env)")
    p.add_argument("--rays", required=True, type=int, help="candidates per point (traced rays with --budget traced)")
    p.add_argument("--budget", choices=("candidates", "traced", "predicted"), default="candidates",
                   help="'candidates' (exactly unbiased, default), 'traced' (the paper's rule: draw until N are traced; O(1/N) bias) "
                   "or 'predicted' (about N traced, candidate budget from an independent pilot pass: exactly unbiased)")
    p.add_argument("--max-candidates", type=int, default=None, help="cap on candidates per point with --budget traced (default 64 x rays)")
    p.add_argument("--rule", choices=("efficient", "paper"), default="efficient", help="acceptance rule of 'affinity' (default efficient)")
    p.add_argument("--tol", type=float, default=1.0, help="paper rule: tolerance, a_min = 1/(tol h^2) (default 1)")
    p.add_argument("--levels", type=int, default=None, help="paper rule: pyramid levels (default 5)")
    p.add_argument("--resolution", type=int, default=None, help="rows of the finest map level (default 16 paper, 32 efficient)")
    p.add_argument("--round", type=int, default=16, help="candidates per point per round (default 16)")
    p.add_argument("--prior", type=float, default=None, help="prior weight of cleared map pixels (default 1 paper, 4 efficient)")
    p.add_argument("--floor", type=float, default=0.1, help="efficient rule: lowest acceptance (default 0.1)")
    p.add_argument("--candidate-cost", type=float, default=0.25, help="efficient rule: candidate cost in traced rays (default 0.25)")
    p.add_argument("--seed", type=int, default=0, help="seed of every random number (default 0)")
    p.add_argument("--out", required=True, help="output .npz (written atomically)")
    p.add_argument("--sequence", choices=("halton", "random"), default="halton", help="direction numbers (default halton)")
    p.add_argument("--mis-fraction", type=float, default=0.5, help="probability of the environment technique in 'mis' (default 0.5)")
    p.add_argument("--env-up", choices=("z", "y"), default="z", help="world axis the map's top row faces (default z)")
    p.add_argument("--env-rotate", type=float, default=0.0, help="rotation of the map about its up axis, degrees")
    p.add_argument("--ray-epsilon", type=float, default=DEFAULT_RAY_EPSILON, help="relative ray-origin offset")
    p.add_argument("--threads", type=int, default=None, help="ray-tracing threads (default: all cores)")


def _run_gather(args: argparse.Namespace) -> int:
    if args.rays < 1:
        raise ValueError(f"--rays must be at least 1, got {args.rays}")
    if not os.path.isdir(os.path.dirname(os.path.abspath(args.out))):
        raise FileNotFoundError(f"output directory does not exist: {os.path.dirname(os.path.abspath(args.out))}")
    env = EnvironmentMap.from_exr(args.env, args.env_up, args.env_rotate)
    positions, normals = load_points(args.points)
    scene = Scene.from_file(args.mesh, threads=args.threads) if args.mesh else None
    if args.sampler == "affinity":
        sampler = AffinitySampler(
            make_base_sampler(args.base, env, args.mis_fraction), rule=args.rule, resolution=args.resolution,
            levels=args.levels, tol=args.tol, prior=args.prior, round_size=args.round, floor=args.floor,
            candidate_cost=args.candidate_cost,
        )
    else:
        sampler = make_base_sampler(args.sampler, env, args.mis_fraction)
    result = gather_irradiance(
        scene, positions, normals, sampler, args.rays, budget=args.budget, max_candidates=args.max_candidates,
        seed=args.seed, sequence=args.sequence, ray_epsilon=args.ray_epsilon,
    )
    save_npz_atomic(
        args.out,
        irradiance=result.irradiance.numpy(),
        variance=result.variance.numpy(),
        traced=result.traced.numpy(),
        candidates=result.candidates.numpy(),
        seconds=np.float64(result.seconds),
    )
    print(f"{len(positions)} points, {int(result.traced.sum())} rays traced of {int(result.candidates.sum())} candidates "
          f"in {result.seconds:.3f} s -> {args.out}")
    return 0


def _add_example(sub: argparse._SubParsersAction) -> None:
    from .scenes import BUILTIN_SCENES

    p = sub.add_parser("example", help="write a built-in example scene", description="Write env.exr, scene.glb and points.npz of a generated scene to DIR.")
    p.add_argument("dir", help="output directory (created)")
    p.add_argument("--scene", choices=sorted(BUILTIN_SCENES), default="sphere_shadow", help="which scene (default sphere_shadow)")
    p.add_argument("--points-per-side", type=int, default=16, help="shading points per side of the grid")


def _run_example(args: argparse.Namespace) -> int:
    import trimesh

    from .io.exr import write_exr
    from .scenes import BUILTIN_SCENES

    built = BUILTIN_SCENES[args.scene](points_per_side=args.points_per_side)
    os.makedirs(args.dir, exist_ok=True)
    write_exr(os.path.join(args.dir, "env.exr"), {"RGB": built.env.radiance.numpy()})
    trimesh.Scene(built.meshes).export(os.path.join(args.dir, "scene.glb"))
    save_npz_atomic(os.path.join(args.dir, "points.npz"), positions=built.positions.numpy(), normals=built.normals.numpy())
    print(f"wrote {args.scene}: {len(built.positions)} points, {sum(len(m.faces) for m in built.meshes)} triangles -> {args.dir}")
    return 0


def _add_render(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("render", help="render an image of a scene file",
                       description="Render SCENE.toml to one multi-channel OpenEXR image (and an sRGB PNG preview).")
    p.add_argument("scene", help="scene description file (.toml)")
    p.add_argument("--out", required=True, help="output multi-channel .exr (written atomically)")
    p.add_argument("--png", help="8-bit sRGB preview .png of the rgb channels (written atomically)")
    p.add_argument("--exposure", type=float, default=None,
                   help="exposure of the preview in stops (default: automatic, the 97th percentile of the mesh pixels' luminance at 75%%)")
    p.add_argument("--rays", type=int, default=None, help="candidates per pixel (overrides [sampler] rays)")
    p.add_argument("--seed", type=int, default=None, help="seed of every random number (overrides [sampler] seed)")
    p.add_argument("--sampler", choices=(*BASE_SAMPLERS, "mis-power", "affinity"), default=None, help="direction sampler (overrides [sampler] name)")
    p.add_argument("--base", choices=BASE_SAMPLERS, default=None, help="base sampler of 'affinity' (overrides [sampler] base)")


def _run_render(args: argparse.Namespace) -> int:
    import dataclasses
    import math

    from .io.png import auto_exposure, encode_png, to_srgb8, write_bytes_atomic
    from .render import render, write_image_exr
    from .scenefile import load_scene_file

    if args.rays is not None and args.rays < 1:
        raise ValueError(f"--rays must be at least 1, got {args.rays}")
    if args.exposure is not None and not math.isfinite(args.exposure):
        raise ValueError(f"--exposure must be finite, got {args.exposure}")
    outputs = [args.out] + ([args.png] if args.png else [])
    for path in outputs:
        if not os.path.isdir(os.path.dirname(os.path.abspath(path))):
            raise FileNotFoundError(f"output directory does not exist: {os.path.dirname(os.path.abspath(path))}")
    if args.png and os.path.abspath(args.png) == os.path.abspath(args.out):
        raise ValueError(f"--png and --out name the same file: {args.out}")
    description = load_scene_file(args.scene)
    overrides = {"rays": args.rays, "seed": args.seed, "name": args.sampler, "base": args.base}
    settings = dataclasses.replace(description.sampler, **{k: v for k, v in overrides.items() if v is not None})
    image = render(
        description.scene, description.env, description.camera, settings.build(description.env), settings.rays,
        description.albedo, seed=settings.seed, budget=settings.budget,
    )
    exposure = auto_exposure(image.rgb, image.mask) if args.exposure is None else args.exposure
    preview = encode_png(to_srgb8(image.rgb, exposure)) if args.png else None  # before anything is written
    try:
        write_image_exr(args.out, image, description.settings(settings))
    except RuntimeError as err:  # the OpenEXR bindings' write errors
        raise OSError(f"cannot write {args.out}: {err}") from None
    if preview is not None:
        try:
            write_bytes_atomic(args.png, preview)
        except BaseException:
            os.remove(args.out)  # no half-finished run: the image goes with its preview
            raise
    pixels = int(image.mask.sum())
    print(
        f"{image.width}x{image.height} image, {pixels} pixels on meshes, {int(image.traced.sum())} rays traced of "
        f"{int(image.candidates.sum())} candidates in {image.seconds:.3f} s -> {args.out}" + (f", {args.png}" if args.png else "")
    )
    return 0


def _add_generate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("generate", help="render a training dataset of noisy inputs and targets",
                       description="Render noisy low-budget images and high-budget targets of every view in JOBS (.toml or .json), "
                       "resumably, with a manifest.json.")
    p.add_argument("jobs", help="job file (.toml or .json): scene files and their views")
    p.add_argument("--out", required=True, help="output directory (created; an interrupted run resumes in it)")
    p.add_argument("--noisy", type=int, nargs="+", default=[16, 64], help="candidates per pixel of the noisy inputs (default 16 64)")
    p.add_argument("--target", type=int, default=1024, help="candidates per pixel of the targets (default 1024)")
    p.add_argument("--seed", type=int, default=0, help="base seed; each image's seed is derived from it (default 0)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address tcp://host:port (default: render in this process)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _run_generate(args: argparse.Namespace) -> int:
    from .dataset import generate_dataset, load_jobs

    jobs = load_jobs(args.jobs)
    manifest = generate_dataset(
        jobs, args.out, noisy_rays=args.noisy, target_rays=args.target, seed=args.seed, scheduler=args.scheduler,
        progress=not args.no_progress,
    )
    print(f"{len(manifest.items)} images ({manifest.rendered} rendered, {len(manifest.items) - manifest.rendered} already done) -> {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m torch_affinity", description="Unbiased batched irradiance estimation with adaptive importance sampling.")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_gather(sub)
    _add_example(sub)
    _add_render(sub)
    _add_generate(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (0 ok, 1 bad input, 2 bad usage)."""
    args = build_parser().parse_args(argv)
    try:
        return {"gather": _run_gather, "example": _run_example, "render": _run_render, "generate": _run_generate}[args.command](args)
    except (ValueError, FileNotFoundError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
