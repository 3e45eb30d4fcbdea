"""Command line: ``python -m torch_affinity {gather,example,render,...} ...`` (gather: docs/design.md, "Command-line contract").

Every option is checked before any file is read (:mod:`torch_affinity.validation`), options that
do not apply to the chosen sampler, rule or budget are refused, and every command writes its
outputs to temporaries first and renames them into place together: on any failure the old
files are kept. Exit status: 0 ok, 1 bad input, 2 bad usage, 130 interrupted.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import os
import secrets
import shutil
import sys
import time

import numpy as np

from .envmap import EnvironmentMap
from .gather import gather_irradiance
from .io.points import load_points
from .samplers import AffinitySampler
from .samplers.build import BASE_SAMPLERS, MIXTURES, SAMPLERS, make
from .scene import DEFAULT_RAY_EPSILON, Scene
from .validation import (
    MAX_MAP_LEVELS,
    MAX_MAP_RESOLUTION,
    MAX_RAYS,
    MAX_ROUND,
    check_exposure,
    check_float,
    check_int,
    check_max_candidates,
    check_ray_epsilon,
    check_scene_and_sampler,
    check_seed,
    check_threads,
)

MAX_POINTS_PER_SIDE = 1024
"""Largest grid of ``example --points-per-side`` (a million points)."""

__all__ = ["BASE_SAMPLERS", "build_parser", "load_points", "main", "save_npz_atomic"]


# --------------------------------------------------------------------------------------------
# Outputs: temporaries beside their targets, renamed into place together


def _staging_path(path: str) -> str:
    directory, name = os.path.split(os.path.abspath(path))
    return os.path.join(directory, f".{name}.stage-{os.getpid()}-{secrets.token_hex(4)}{os.path.splitext(name)[1]}")


def _set_mode(path: str) -> None:
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)  # mkstemp creates 0600; give the file the usual mode


def commit_outputs(staged: list[tuple[str, str]]) -> None:
    """Rename every ``(temporary, target)`` pair into place, all or none.

    Existing targets are kept as hard-linked backups (copies where the file system has no hard
    links) until every rename succeeded; on a failure
    the replaced targets are restored (or removed if they did not exist) and the temporaries
    deleted. ``OSError`` messages name the target, never a temporary.
    """
    backups: dict[str, str] = {}
    done: list[str] = []
    try:
        for _, target in staged:
            if os.path.isfile(target):
                backup = _staging_path(target) + ".bak"
                try:
                    os.link(target, backup)
                except OSError:  # a file system without hard links (FAT, some network mounts): a copy
                    try:
                        shutil.copy2(target, backup)
                    except OSError as err:
                        with contextlib.suppress(OSError):
                            os.remove(backup)
                        raise OSError(f"cannot write {target}: {err.strerror or err}") from None
                backups[target] = backup
        for tmp, target in staged:
            try:
                os.replace(tmp, target)
            except OSError as err:
                raise OSError(f"cannot write {target}: {err.strerror or err}") from None
            done.append(target)
    except BaseException:
        for target in done:
            with contextlib.suppress(OSError):
                if target in backups:
                    os.replace(backups.pop(target), target)
                else:
                    os.remove(target)
        for tmp, _ in staged:
            with contextlib.suppress(OSError):
                os.remove(tmp)
        raise
    finally:
        for backup in backups.values():
            with contextlib.suppress(OSError):
                os.remove(backup)


def _stage_bytes(path: str, data: bytes) -> str:
    tmp = _staging_path(path)
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
        _set_mode(tmp)
    except OSError as err:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise OSError(f"cannot write {path}: {err.strerror or err}") from None
    return tmp


def _stage_npz(path: str, **arrays: np.ndarray) -> str:
    import io

    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return _stage_bytes(path, buffer.getvalue())


def _stage_with(path: str, write) -> str:
    """Write a file with ``write(tmp_path)`` (an EXR or PNG writer) to a temporary beside ``path``."""
    tmp = _staging_path(path)
    try:
        write(tmp)
    except (RuntimeError, OSError) as err:  # the OpenEXR bindings' write errors are RuntimeErrors
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise OSError(f"cannot write {path}: {getattr(err, 'strerror', None) or err}") from None
    return tmp


def save_npz_atomic(path: str, **arrays: np.ndarray) -> None:
    """Write an ``.npz`` to a temporary file beside ``path`` and rename it into place."""
    commit_outputs([(_stage_npz(path, **arrays), path)])


def _check_output(option: str, path: str, suffix: str) -> None:
    if not path.lower().endswith(suffix):
        raise ValueError(f"{option} must name a {suffix} file, got {path}")
    directory = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(directory):
        raise FileNotFoundError(f"{option}: output directory does not exist: {directory}")
    if os.path.isdir(path):
        raise ValueError(f"{option} is a directory: {path}")
    if not os.access(directory, os.W_OK):
        raise OSError(f"{option}: output directory is not writable: {directory}")


def _refuse_unused(args: argparse.Namespace, options: dict[str, str], reason: str) -> None:
    """Refuse options given on the command line that do not apply (``dest -> --flag``)."""
    for dest, flag in options.items():
        if getattr(args, dest) is not None:
            raise ValueError(f"{flag} does not apply {reason}")


def _load_env(option: str, path: str, up: str, rotate: float) -> EnvironmentMap:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{option}: environment map not found: {path}")
    return EnvironmentMap.from_exr(path, up, rotate)


# --------------------------------------------------------------------------------------------
# gather


def _add_gather(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("gather", help="estimate irradiance at shading points", description="Estimate irradiance at the shading points of POINTS.npz.")
    p.add_argument("--env", required=True, help="RGB equirectangular OpenEXR environment map")
    p.add_argument("--mesh", help="occluder mesh (.ply, .obj, .glb, .gltf, .stl, .off); omit for no occluders")
    p.add_argument("--points", required=True, help=".npz with positions (P,3) and normals (P,3)")
    p.add_argument("--sampler", required=True, choices=SAMPLERS, help="direction sampler")
    p.add_argument("--base", choices=BASE_SAMPLERS, default=None, help="base sampler of 'affinity' (default env)")
    p.add_argument("--rays", required=True, type=int, help=f"candidates per point (traced rays with --budget traced), 1..{MAX_RAYS}")
    p.add_argument("--budget", choices=("candidates", "traced", "predicted"), default="candidates",
                   help="'candidates' (exactly unbiased, default), 'traced' (the paper's rule: draw until N are traced; O(1/N) bias) "
                   "or 'predicted' (about N traced, candidate budget from an independent pilot pass: exactly unbiased)")
    p.add_argument("--max-candidates", type=int, default=None, help="cap on candidates per point with --budget traced or predicted (default 64 x rays)")
    p.add_argument("--rule", choices=("efficient", "paper"), default=None, help="acceptance rule of 'affinity' (default efficient)")
    p.add_argument("--tol", type=float, default=None, help="paper rule: tolerance, a_min = 1/(tol h^2) (default 1)")
    p.add_argument("--levels", type=int, default=None, help=f"paper rule: pyramid levels, 1..{MAX_MAP_LEVELS} (default 5)")
    p.add_argument("--resolution", type=int, default=None, help=f"rows of the finest map level, 1..{MAX_MAP_RESOLUTION} (default 16 paper, 32 efficient)")
    p.add_argument("--round", type=int, default=None, help=f"candidates per point per round, 1..{MAX_ROUND} (default 16)")
    p.add_argument("--prior", type=float, default=None, help="prior weight of cleared map pixels (default 1)")
    p.add_argument("--floor", type=float, default=None, help="efficient rule: lowest acceptance, in (0, 1] (default 0.1)")
    p.add_argument("--candidate-cost", type=float, default=None, help="efficient rule: candidate cost in traced rays (default 0.25)")
    p.add_argument("--cells", choices=("latlong", "equal-area"), default=None,
                   help="efficient rule: map cells, lat-long (default) or of nearly equal solid angle")
    p.add_argument("--share", choices=("none", "group", "pilot"), default=None,
                   help="efficient rule: 'group' lets neighbouring points learn from each other's rays, 'pilot' adds a pilot pass "
                        "of 16 candidates a point that fills the groups' maps first (default none)")
    p.add_argument("--adapt", choices=("auto", "always"), default=None,
                   help="efficient rule: 'auto' (default) settles a point (a = 1 from then on) when nothing occluded its first "
                        "round, when too little of its base is occluded for roulette to pay, or when after 64 candidates its "
                        "roulette has rejected under 1%% of them; 'always' adapts every point to the end")
    p.add_argument("--seed", type=int, default=0, help="seed of every random number (default 0)")
    p.add_argument("--out", required=True, help="output .npz (written atomically)")
    p.add_argument("--sequence", choices=("halton", "random"), default="halton", help="direction numbers (default halton)")
    p.add_argument("--mis-fraction", type=float, default=None,
                   help="probability of the map technique in 'mis' (environment) and 'product-mis' (product), in (0, 1) (default 0.5)")
    p.add_argument("--env-up", choices=("z", "y"), default="z", help="world axis the map's top row faces (default z)")
    p.add_argument("--env-rotate", type=float, default=0.0, help="rotation of the map about its up axis, degrees")
    p.add_argument("--ray-epsilon", type=float, default=DEFAULT_RAY_EPSILON,
                   help=f"absolute floor of the ray-origin offset (default {DEFAULT_RAY_EPSILON:g}; "
                        "the offset is otherwise 64 float32 ulps of the point's coordinates)")
    p.add_argument("--threads", type=int, default=None, help="threads of the engine and of ray tracing (default: all cores)")
    p.add_argument("--engine", choices=("native", "torch"), default=None,
                   help="native (default: the compiled loop) or torch (the tensorized reference engine)")


def _check_gather_options(args: argparse.Namespace) -> None:
    """Every option of ``gather``, before any file is read."""
    check_int("--rays", args.rays, 1, MAX_RAYS)
    check_seed(args.seed, "--seed")
    check_threads(args.threads, "--threads")
    check_ray_epsilon(args.ray_epsilon, "--ray-epsilon")
    check_float("--env-rotate", args.env_rotate)
    if args.budget == "candidates":
        _refuse_unused(args, {"max_candidates": "--max-candidates"}, "to --budget candidates (only to traced and predicted)")
    check_max_candidates(args.max_candidates, "--max-candidates")
    if args.sampler == "mis-power" and args.budget != "candidates":
        raise ValueError(f"--budget {args.budget} needs a sampler with one ray per candidate; mis-power traces two (use --sampler mis)")
    efficient_only = {"floor": "--floor", "candidate_cost": "--candidate-cost", "adapt": "--adapt", "share": "--share", "cells": "--cells"}
    affinity_options = {"base": "--base", "rule": "--rule", "tol": "--tol", "levels": "--levels", "resolution": "--resolution",
                        "round": "--round", "prior": "--prior", **efficient_only}
    if args.sampler != "affinity":
        _refuse_unused(args, affinity_options, f"to --sampler {args.sampler} (only to affinity)")
    elif (args.rule or "efficient") == "efficient":
        _refuse_unused(args, {"tol": "--tol", "levels": "--levels"}, "to the efficient rule (only to --rule paper)")
    else:
        _refuse_unused(args, efficient_only, "to the paper rule (only to --rule efficient)")
    if args.sampler == "affinity":
        if args.round is not None:
            check_int("--round", args.round, 1, MAX_ROUND)
        if args.resolution is not None:
            check_int("--resolution", args.resolution, 1, MAX_MAP_RESOLUTION)
        if args.levels is not None:
            check_int("--levels", args.levels, 1, MAX_MAP_LEVELS)
        for dest, flag, low, high, low_open in (("tol", "--tol", 0.0, 1e12, False), ("prior", "--prior", 0.0, 1e9, args.rule != "paper"),
                                                ("floor", "--floor", 0.0, 1.0, True), ("candidate_cost", "--candidate-cost", 0.0, 1e6, False)):
            if getattr(args, dest) is not None:
                check_float(flag, getattr(args, dest), low, high, low_open=low_open)
    uses_mis = args.sampler in MIXTURES or (args.sampler == "affinity" and args.base in MIXTURES)
    if not uses_mis:
        _refuse_unused(args, {"mis_fraction": "--mis-fraction"}, "without a mixture (--sampler mis or product-mis, or that --base)")
    elif args.mis_fraction is not None:
        check_float("--mis-fraction", args.mis_fraction, 0.0, 1.0, low_open=True, high_open=True)
    if args.engine == "native" and args.sampler == "mis-power":
        raise ValueError("--engine native cannot run --sampler mis-power (two rays a candidate): use --engine torch")
    _check_output("--out", args.out, ".npz")
    _refuse_overwriting_inputs("--out", args.out, {"--points": args.points})


def _refuse_overwriting_inputs(option: str, out: str, inputs: dict[str, object]) -> None:
    """Refuse an output ``option`` that names one of the command's input files (it would replace it)."""
    for name, path in inputs.items():
        if path and os.path.exists(out) and os.path.exists(path) and os.path.samefile(out, path):
            raise ValueError(f"{option} names the {name} input file, which it would replace: {out}")


def _run_gather(args: argparse.Namespace) -> int:
    _check_gather_options(args)
    env = _load_env("--env", args.env, args.env_up, args.env_rotate)
    positions, normals = load_points(args.points)
    scene = Scene.from_file(args.mesh, threads=args.threads) if args.mesh is not None else None  # (an empty name is a missing file)
    fraction = 0.5 if args.mis_fraction is None else args.mis_fraction
    if args.sampler == "affinity":
        options = {"rule": args.rule, "resolution": args.resolution, "levels": args.levels, "tol": args.tol, "prior": args.prior,
                   "round_size": args.round, "floor": args.floor, "candidate_cost": args.candidate_cost, "adapt": args.adapt, "share": args.share,
                   "cells": args.cells}
        sampler = AffinitySampler(make(args.base or "env", env, fraction), **{k: v for k, v in options.items() if v is not None})
    else:
        sampler = make(args.sampler, env, fraction)
    result = gather_irradiance(
        scene, positions, normals, sampler, args.rays, budget=args.budget, max_candidates=args.max_candidates,
        seed=args.seed, sequence=args.sequence, ray_epsilon=args.ray_epsilon, engine=args.engine, threads=args.threads,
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


# --------------------------------------------------------------------------------------------
# example


def _add_example(sub: argparse._SubParsersAction) -> None:
    from .scenes import BUILTIN_SCENES

    p = sub.add_parser("example", help="write a built-in example scene", description="Write env.exr, scene.glb and points.npz of a generated scene to DIR.")
    p.add_argument("dir", help="output directory (created)")
    p.add_argument("--scene", choices=sorted(BUILTIN_SCENES), default="sphere_shadow", help="which scene (default sphere_shadow)")
    p.add_argument("--points-per-side", type=int, default=16, help=f"shading points per side of the grid, 1..{MAX_POINTS_PER_SIDE} (default 16)")


def _run_example(args: argparse.Namespace) -> int:
    import trimesh

    from .io.exr import write_exr
    from .scenes import BUILTIN_SCENES

    check_int("--points-per-side", args.points_per_side, 1, MAX_POINTS_PER_SIDE)
    if os.path.exists(args.dir) and not os.path.isdir(args.dir):
        raise ValueError(f"output directory is a file: {args.dir}")
    built = BUILTIN_SCENES[args.scene](points_per_side=args.points_per_side)
    glb = trimesh.Scene(built.meshes).export(file_type="glb")
    try:
        os.makedirs(args.dir, exist_ok=True)
    except OSError as err:
        raise OSError(f"cannot create the output directory {args.dir}: {err.strerror or err}") from None
    if not os.access(args.dir, os.W_OK):
        raise OSError(f"output directory is not writable: {args.dir}")
    paths = {name: os.path.join(args.dir, name) for name in ("env.exr", "scene.glb", "points.npz")}
    staged: list[tuple[str, str]] = []
    try:
        staged.append((_stage_with(paths["env.exr"], lambda tmp: write_exr(tmp, {"RGB": built.env.radiance.numpy()})), paths["env.exr"]))
        staged.append((_stage_bytes(paths["scene.glb"], glb), paths["scene.glb"]))
        staged.append((_stage_npz(paths["points.npz"], positions=built.positions.numpy(), normals=built.normals.numpy()), paths["points.npz"]))
    except BaseException:
        for tmp, _ in staged:
            with contextlib.suppress(OSError):
                os.remove(tmp)
        raise
    commit_outputs(staged)
    print(f"wrote {args.scene}: {len(built.positions)} points, {sum(len(m.faces) for m in built.meshes)} triangles -> {args.dir}")
    return 0


# --------------------------------------------------------------------------------------------
# render


def _add_render(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("render", help="render an image of a scene file",
                       description="Render SCENE.toml to one multi-channel OpenEXR image (and an sRGB PNG preview).")
    p.add_argument("scene", help="scene description file (.toml)")
    p.add_argument("--out", required=True, help="output multi-channel .exr (written atomically)")
    p.add_argument("--png", help="8-bit sRGB preview .png of the rgb channels (written atomically, with --out)")
    p.add_argument("--exposure", type=float, default=None,
                   help="exposure of the --png preview in stops (default: automatic, the 97th percentile of the mesh pixels' luminance at 75%%)")
    p.add_argument("--rays", type=int, default=None, help="candidates per pixel (overrides [sampler] rays)")
    p.add_argument("--seed", type=int, default=None, help="seed of every random number (overrides [sampler] seed)")
    p.add_argument("--sampler", choices=SAMPLERS, default=None, help="direction sampler (overrides [sampler] name)")
    p.add_argument("--base", choices=BASE_SAMPLERS, default=None, help="base sampler of 'affinity' (overrides [sampler] base)")


def _run_render(args: argparse.Namespace) -> int:
    import dataclasses

    from .io import png
    from .io.png import auto_exposure, encode_png, to_srgb8
    from .render import render, write_image_exr
    from .scenefile import load_scene_file

    if args.rays is not None:
        check_int("--rays", args.rays, 1, MAX_RAYS)
    if args.seed is not None:
        check_seed(args.seed, "--seed")
    if args.png is None:
        _refuse_unused(args, {"exposure": "--exposure"}, "without --png (it sets the preview's exposure)")
    exposure = None if args.exposure is None else check_exposure(args.exposure, "--exposure")
    if args.png and os.path.abspath(args.png) == os.path.abspath(args.out):
        raise ValueError(f"--png and --out name the same file: {args.out}")
    _check_output("--out", args.out, ".exr")
    if args.png:
        _check_output("--png", args.png, ".png")
    description = load_scene_file(args.scene)
    inputs = {"scene": args.scene, "environment map": description.environment_file, **{f"mesh {m}": m for m in description.mesh_files}}
    for option, path in (("--out", args.out), ("--png", args.png)):
        if path:
            _refuse_overwriting_inputs(option, path, inputs)
    overrides = {"rays": args.rays, "seed": args.seed, "name": args.sampler, "base": args.base}
    settings = dataclasses.replace(description.sampler, **{k: v for k, v in overrides.items() if v is not None})
    if args.base is not None and settings.name != "affinity":
        raise ValueError(f"--base does not apply to the sampler {settings.name!r} (only to affinity)")
    sampler = settings.build(description.env)
    try:
        check_scene_and_sampler(description.scene, sampler)
    except ValueError as err:
        base = f" with base {settings.base!r}" if settings.name == "affinity" else ""
        raise ValueError(f"{args.scene}: sampler {settings.name!r}{base}: {err}") from None
    image = render(
        description.scene, description.env, description.camera, sampler, settings.rays,
        description.albedo, seed=settings.seed, budget=settings.budget,
    )
    if exposure is None:
        exposure = auto_exposure(image.rgb, image.mask)
    preview = encode_png(to_srgb8(image.rgb, exposure)) if args.png else None  # before anything is written
    staged = [(_stage_with(args.out, lambda tmp: write_image_exr(tmp, image, description.settings(settings))), args.out)]
    if preview is not None:
        try:
            staged.append((_stage_with(args.png, lambda tmp: png.write_bytes_atomic(tmp, preview)), args.png))
        except BaseException:
            os.remove(staged[0][0])
            raise
    commit_outputs(staged)
    pixels = int(image.mask.sum())
    print(
        f"{image.width}x{image.height} image, {pixels} pixels on meshes, {int(image.traced.sum())} rays traced of "
        f"{int(image.candidates.sum())} candidates in {image.seconds:.3f} s -> {args.out}" + (f", {args.png}" if args.png else "")
    )
    return 0


# --------------------------------------------------------------------------------------------
# generate


def _add_generate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("generate", help="render a training dataset of noisy inputs and targets",
                       description="Render noisy low-budget images and high-budget targets of every view in JOBS (.toml or .json), "
                       "resumably, with a manifest.json.")
    p.add_argument("jobs", help="job file (.toml or .json): scene files and their views")
    p.add_argument("--out", required=True, help="output directory (created; an interrupted run resumes in it)")
    p.add_argument("--noisy", type=int, nargs="+", default=[16, 64], help="candidates per pixel of the noisy inputs (default 16 64)")
    p.add_argument("--target", type=int, default=1024, help="candidates per pixel of the targets, above every --noisy (default 1024)")
    p.add_argument("--seed", type=int, default=0, help="base seed; each image's seed is derived from it (default 0)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address tcp://host:port or tls://host:port (default: render in this process)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _run_generate(args: argparse.Namespace) -> int:
    from .dataset import generate_dataset, load_jobs

    for rays in args.noisy:
        check_int("--noisy", rays, 1, MAX_RAYS)
    check_int("--target", args.target, 1, MAX_RAYS)
    if args.target <= max(args.noisy):
        raise ValueError(f"--target ({args.target}) must exceed every --noisy budget (largest {max(args.noisy)}): the target is the high-budget image")
    check_seed(args.seed, "--seed")
    jobs = load_jobs(args.jobs)
    manifest = generate_dataset(
        jobs, args.out, noisy_rays=args.noisy, target_rays=args.target, seed=args.seed, scheduler=args.scheduler,
        progress=not args.no_progress,
    )
    removed = f", {len(manifest.removed)} outdated removed" if manifest.removed else ""
    print(f"{len(manifest.items)} images ({manifest.rendered} rendered, {len(manifest.items) - manifest.rendered} already done{removed}) -> {args.out}")
    return 0


# --------------------------------------------------------------------------------------------
# warmup


def _add_warmup(sub: argparse._SubParsersAction) -> None:
    sub.add_parser(
        "warmup", help="compile the native engine for every kind of gather now",
        description="Compile the native engine for every kind of gather now (a few minutes, once per machine and install: the versions are "
                    "cached beside the package), so that no later gather, render or Dask worker waits 20-30 s for its kind. "
                    "Run it after installing, or in a container image's build.",
    )


def _run_warmup(args: argparse.Namespace) -> int:
    from .native.warmup import compile_all

    start = time.perf_counter()
    compile_all(lambda line: print(line, flush=True))
    print(f"the native engine is compiled for every kind of gather ({time.perf_counter() - start:.1f} s)")
    return 0


# --------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m torch_affinity", description="Unbiased batched irradiance estimation with adaptive importance sampling.")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_gather(sub)
    _add_example(sub)
    _add_render(sub)
    _add_generate(sub)
    _add_warmup(sub)
    return parser


def _join_negative_numbers(parser: argparse.ArgumentParser, argv: list[str]) -> list[str]:
    """``--opt -1e10`` as ``--opt=-1e10`` for numeric options: argparse takes ``-1e10`` for an option."""
    numeric: set[str] = set()
    subparsers = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    for sub in subparsers:
        for p in sub.choices.values():
            for action in p._actions:
                if action.type in (int, float) and action.nargs is None:  # (a list option's values stay apart: --noisy -8 16)
                    numeric.update(o for o in action.option_strings if o.startswith("--"))
    out: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg in numeric and i + 1 < len(argv) and argv[i + 1].startswith("-"):
            try:
                float(argv[i + 1])
            except ValueError:
                pass
            else:
                out.append(f"{arg}={argv[i + 1]}")
                i += 2
                continue
        out.append(arg)
        i += 1
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (0 ok, 1 bad input, 2 bad usage, 130 interrupted)."""
    parser = build_parser()
    args = parser.parse_args(_join_negative_numbers(parser, list(sys.argv[1:] if argv is None else argv)))
    try:
        commands = {"gather": _run_gather, "example": _run_example, "render": _run_render, "generate": _run_generate, "warmup": _run_warmup}
        return commands[args.command](args)
    except KeyboardInterrupt:  # (only generate keeps what it finished; the others write all or nothing)
        what = {"generate": "rerun the same command to resume", "warmup": "the versions compiled so far are cached"}.get(args.command, "nothing was written")
        print(f"interrupted; {what}", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError, OSError, RuntimeError, MemoryError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1


def run() -> None:
    """The ``torch-affinity`` command and ``python -m torch_affinity``: :func:`main`, then the
    end of the process.

    A finished command has written and closed every file, so the process skips the interpreter's
    own teardown (freeing its modules: about 0.6 s with torch's, a fifth of a small gather's
    whole call): the exit handlers still run (``atexit``), the standard streams are flushed, and
    the process ends with :func:`main`'s status (120, as Python's own exit gives, if stdout could
    not be written, a closed pipe aside). A command that raises (``--help``, bad usage) exits the
    usual way.
    """
    status = main()
    atexit._run_exitfuncs()
    try:
        sys.stdout.flush()
    except BrokenPipeError:  # the reader left (| head): nothing more to say
        pass
    except (OSError, ValueError) as err:  # (a full disk): the report was lost, as Python's own exit would say
        with contextlib.suppress(OSError, ValueError):
            print(f"error: cannot write the standard output: {err}", file=sys.stderr)
        status = status or 120
    with contextlib.suppress(OSError, ValueError):
        sys.stderr.flush()
    os._exit(status)
