"""The command line (docs/design.md, Command-line contract): example files, the gather output contract, bad inputs."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from conftest import REPO
from torch_affinity.cli import main
from torch_affinity.io.exr import write_exr

OUT_KEYS = {"irradiance", "variance", "traced", "candidates", "seconds"}
SAMPLERS = ["env", "cosine", "mis", "product", "product-mis", "mis-power"]
RAYS = 32


@pytest.fixture(scope="module")
def example(tmp_path_factory) -> Path:
    """The built-in example scene, small: 4 x 4 points."""
    d = tmp_path_factory.mktemp("example") / "scene"
    assert main(["example", str(d), "--points-per-side", "4"]) == 0
    return d


def gather_args(example: Path, out: Path, *, sampler: str = "env", rays: int = RAYS, seed: int | None = None, with_mesh: bool = True, **paths) -> list[str]:
    args = ["gather", "--env", str(paths.get("env", example / "env.exr"))]
    if with_mesh:
        args += ["--mesh", str(paths.get("mesh", example / "scene.glb"))]
    args += ["--points", str(paths.get("points", example / "points.npz")), "--sampler", sampler, "--rays", str(rays), "--out", str(out)]
    if seed is not None:
        args += ["--seed", str(seed)]
    return args


def load(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def check_output(result: dict[str, np.ndarray], P: int, rays: int = RAYS) -> None:
    assert set(result) == OUT_KEYS
    assert result["irradiance"].shape == (P, 3) and result["irradiance"].dtype == np.float64
    assert result["variance"].shape == (P, 3) and result["variance"].dtype == np.float64
    assert result["traced"].shape == (P,) and result["traced"].dtype == np.int64
    assert result["candidates"].shape == (P,) and result["candidates"].dtype == np.int64
    assert result["seconds"].shape == () and result["seconds"].dtype == np.float64
    for k in OUT_KEYS:
        assert np.isfinite(result[k]).all(), k
    assert (result["candidates"] == rays).all()
    assert (result["traced"] >= 0).all()
    assert (result["irradiance"] >= 0).all() and (result["variance"] >= 0).all()
    assert float(result["seconds"]) >= 0


# --------------------------------------------------------------------------------------------
# example + gather


def test_example_writes_files(example: Path) -> None:
    assert sorted(os.listdir(example)) == ["env.exr", "points.npz", "scene.glb"]
    points = load(example / "points.npz")
    assert set(points) == {"positions", "normals"}
    assert points["positions"].shape == (16, 3) and points["normals"].shape == (16, 3)
    assert points["positions"].dtype == np.float32 and points["normals"].dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(points["normals"], axis=1), 1.0, rtol=1e-6)


@pytest.mark.parametrize("sampler", SAMPLERS)
def test_gather_output_contract(example: Path, tmp_path: Path, sampler: str, capsys) -> None:
    out = tmp_path / "out.npz"
    assert main(gather_args(example, out, sampler=sampler)) == 0
    result = load(out)
    check_output(result, 16)
    assert result["irradiance"].sum() > 0
    assert sorted(os.listdir(tmp_path)) == ["out.npz"]  # no temporary files left
    assert str(out) in capsys.readouterr().out


def test_gather_seed(example: Path, tmp_path: Path) -> None:
    runs = {}
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        out = tmp_path / f"{name}.npz"
        assert main(gather_args(example, out, sampler="mis", seed=seed)) == 0
        runs[name] = load(out)
    for k in ("irradiance", "variance", "traced", "candidates"):
        np.testing.assert_array_equal(runs["a"][k], runs["b"][k])
    assert not np.array_equal(runs["a"]["irradiance"], runs["c"]["irradiance"])
    # The default seed is fixed too.
    d1, d2 = tmp_path / "d1.npz", tmp_path / "d2.npz"
    assert main(gather_args(example, d1)) == 0 and main(gather_args(example, d2)) == 0
    np.testing.assert_array_equal(load(d1)["irradiance"], load(d2)["irradiance"])


def test_gather_without_mesh(example: Path, tmp_path: Path) -> None:
    free, occ = tmp_path / "free.npz", tmp_path / "occ.npz"
    assert main(gather_args(example, free, with_mesh=False, seed=1)) == 0
    assert main(gather_args(example, occ, seed=1)) == 0
    a, b = load(free), load(occ)
    check_output(a, 16)
    # Same seed, same directions: removing the occluders can only add light.
    assert (a["irradiance"] >= b["irradiance"] * (1 - 1e-12) - 1e-12).all()
    assert a["irradiance"].sum() > b["irradiance"].sum()  # the example's points lie in a shadow


def test_gather_options(example: Path, tmp_path: Path) -> None:
    out = tmp_path / "o.npz"
    argv = gather_args(example, out, sampler="mis", rays=8) + [
        "--sequence", "random", "--mis-fraction", "0.3", "--env-up", "y", "--env-rotate", "45", "--threads", "1"]
    assert main(argv) == 0
    check_output(load(out), 16, rays=8)
    # The product mixture takes the fraction too, alone or as the affinity sampler's base.
    for sampler, extra in (
        ("product-mis", []),
        ("affinity", ["--base", "product-mis", "--share", "pilot"]),
        ("affinity", ["--base", "product-mis", "--adapt", "always", "--share", "group", "--cells", "equal-area"]),
    ):
        argv = gather_args(example, out, sampler=sampler, rays=8) + [*extra, "--mis-fraction", "0.8"]
        assert main(argv) == 0
        check_output(load(out), 16, rays=8)


def test_gather_overwrites_existing_output(example: Path, tmp_path: Path) -> None:
    out = tmp_path / "o.npz"
    out.write_bytes(b"old")
    assert main(gather_args(example, out)) == 0
    check_output(load(out), 16)
    assert sorted(os.listdir(tmp_path)) == ["o.npz"]


def test_an_output_is_replaced_on_a_file_system_without_hard_links(example: Path, tmp_path: Path, monkeypatch, capsys) -> None:
    import shutil

    import torch_affinity.cli as cli

    def no_links(src, dst):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(cli.os, "link", no_links)  # (FAT, some network mounts)
    out = tmp_path / "o.npz"
    out.write_bytes(b"old")
    assert main(gather_args(example, out)) == 0
    check_output(load(out), 16)
    assert sorted(os.listdir(tmp_path)) == ["o.npz"]
    # Nor a copy: the error names the output, never a temporary, and the old file stays.
    monkeypatch.setattr(shutil, "copy2", no_links)
    out.write_bytes(b"old")
    assert main(gather_args(example, out)) == 1
    err = capsys.readouterr().err
    assert f"cannot write {out}" in err and ".bak" not in err and "stage" not in err
    assert out.read_bytes() == b"old" and sorted(os.listdir(tmp_path)) == ["o.npz"]


def test_example_other_scene(tmp_path: Path) -> None:
    d = tmp_path / "room"
    assert main(["example", str(d), "--scene", "open_sky", "--points-per-side", "2"]) == 0
    out = tmp_path / "o.npz"
    assert main(gather_args(d, out, rays=4)) == 0
    check_output(load(out), 4, rays=4)


# --------------------------------------------------------------------------------------------
# End to end, in a subprocess


def start_module(*args: str, cwd: Path) -> subprocess.Popen:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.Popen([sys.executable, "-m", "torch_affinity", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd, env=env)


def finish(proc: subprocess.Popen) -> subprocess.CompletedProcess:
    out, err = proc.communicate(timeout=120)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


@pytest.fixture(scope="module")
def subprocess_runs(example: Path, tmp_path_factory) -> dict:
    """Every ``python -m torch_affinity`` run of this module, started in parallel (startup is slow:
    each process imports torch, trimesh and embreex)."""
    root = tmp_path_factory.mktemp("subprocess")
    procs = {
        "help": start_module("--help", cwd=root),
        "gather help": start_module("gather", "--help", cwd=root),
        "gather": start_module(*gather_args(example, root / "o.npz", sampler="mis-power", rays=16), cwd=root),
        # The console script's entry point, with an exit handler of the caller's and a failing command.
        "exit": subprocess.Popen(
            [sys.executable, "-c", "import atexit, sys; atexit.register(print, 'exit handler ran'); "
             "sys.argv = ['torch-affinity', 'gather', '--env', 'missing.exr', '--points', 'p.npz', '--sampler', 'env', '--rays', '4', '--out', 'o.npz']; "
             "from torch_affinity.cli import run; run()"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=root,
            env={**{k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}, "PYTHONPATH": str(REPO)},
        ),
    }
    runs = {name: finish(p) for name, p in procs.items()}
    runs["root"] = root
    return runs


def test_subprocess_end_to_end(subprocess_runs: dict, example: Path, tmp_path: Path) -> None:
    root = subprocess_runs["root"]
    r = subprocess_runs["gather"]
    assert r.returncode == 0, r.stderr
    assert "16 points" in r.stdout
    result = load(root / "o.npz")
    check_output(result, 16, rays=16)
    assert os.listdir(root) == ["o.npz"]
    # The same run in-process gives the same numbers.
    again = tmp_path / "in-process.npz"
    assert main(gather_args(example, again, sampler="mis-power", rays=16)) == 0
    np.testing.assert_array_equal(load(again)["irradiance"], result["irradiance"])


def test_the_command_ends_with_its_status_after_the_exit_handlers(subprocess_runs: dict) -> None:
    # The process skips the interpreter's teardown, not the exit handlers or buffered output
    # (stdout is a pipe here, block-buffered).
    r = subprocess_runs["exit"]
    assert r.returncode == 1, r.stderr
    assert r.stdout == "exit handler ran\n"
    assert r.stderr.startswith("error: ") and "missing.exr" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_a_report_that_cannot_be_written_is_an_error(example: Path, tmp_path: Path) -> None:
    # stdout on a full disk (/dev/full): the lost report is said on stderr, with Python's own
    # status for it (120), not a silent 0.
    env = {**{k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}, "PYTHONPATH": str(REPO)}
    with open("/dev/full", "w") as full:
        r = subprocess.run([sys.executable, "-m", "torch_affinity", *gather_args(example, tmp_path / "o.npz", rays=4)],
                           stdout=full, stderr=subprocess.PIPE, text=True, env=env, timeout=120)
    assert r.returncode == 120 and "cannot write the standard output" in r.stderr, r.stderr


def test_subprocess_help(subprocess_runs: dict) -> None:
    r = subprocess_runs["help"]
    assert r.returncode == 0, r.stderr
    assert "gather" in r.stdout and "example" in r.stdout
    r = subprocess_runs["gather help"]
    assert r.returncode == 0, r.stderr
    for option in ("--env", "--mesh", "--points", "--sampler", "--rays", "--seed", "--out"):
        assert option in r.stdout
    for sampler in SAMPLERS:
        assert sampler in r.stdout


def test_in_process_help(capsys) -> None:
    with pytest.raises(SystemExit) as info:
        main(["gather", "--help"])
    assert info.value.code == 0
    assert "--rays" in capsys.readouterr().out


# --------------------------------------------------------------------------------------------
# Bad inputs: exit 1, a message on stderr, no file at --out, no temporary files


def write_points(path: Path, positions, normals=None, **extra) -> Path:
    arrays = {"positions": np.asarray(positions, np.float32), **extra}
    if normals is not None:
        arrays["normals"] = np.asarray(normals, np.float32)
    np.savez(path, **arrays)
    return path


def up_points(P: int = 4) -> tuple[np.ndarray, np.ndarray]:
    pos = np.zeros((P, 3), np.float32)
    pos[:, 0] = np.arange(P)
    nrm = np.tile(np.float32([0, 0, 1]), (P, 1))
    return pos, nrm


def bad_input(name: str, inputs: Path, example: Path) -> tuple[dict, list[str]]:
    """(paths overriding the example's, expected fragments of the message) of one bad input."""
    pos, nrm = up_points()
    if name == "missing env":
        return {"env": inputs / "no-env.exr"}, ["no-env.exr"]
    if name == "missing mesh":
        return {"mesh": inputs / "no-mesh.glb"}, ["no-mesh.glb", "not found"]
    if name == "missing points":
        return {"points": inputs / "no-points.npz"}, ["no-points.npz", "not found"]
    if name == "points without normals":
        return {"points": write_points(inputs / "p.npz", pos, None, colours=pos)}, ["normals", "p.npz"]
    if name == "positions (P, 2)":
        return {"points": write_points(inputs / "p.npz", pos[:, :2], nrm)}, ["positions", "(P, 3)", "(4, 2)"]
    if name == "zero normal":
        nrm[2] = 0
        return {"points": write_points(inputs / "p.npz", pos, nrm)}, ["normals[2]", "zero length"]
    if name == "NaN normal":
        nrm[1, 1] = np.nan
        return {"points": write_points(inputs / "p.npz", pos, nrm)}, ["normals[1]", "not finite"]
    if name == "NaN position":
        pos[3, 2] = np.inf
        return {"points": write_points(inputs / "p.npz", pos, nrm)}, ["positions[3]", "not finite"]
    if name == "length mismatch":
        return {"points": write_points(inputs / "p.npz", pos, nrm[:3])}, ["differ in length"]
    if name == "points not npz":
        (inputs / "p.npz").write_text("not a zip file")
        return {"points": inputs / "p.npz"}, ["p.npz"]
    if name == "points truncated npz":
        write_points(inputs / "full.npz", pos, nrm)
        (inputs / "p.npz").write_bytes((inputs / "full.npz").read_bytes()[:100])
        return {"points": inputs / "p.npz"}, ["p.npz"]
    if name == "empty mesh name":
        return {"mesh": ""}, ["mesh file not found", "''"]
    if name == "points corrupt compressed npz":
        np.savez_compressed(inputs / "full.npz", positions=pos, normals=nrm)
        data = bytearray((inputs / "full.npz").read_bytes())
        data[60:90] = bytes(30)  # inside the first member's deflated data
        (inputs / "p.npz").write_bytes(bytes(data))
        return {"points": inputs / "p.npz"}, ["p.npz", "not a readable .npz"]
    if name == "env NaN pixel":
        rgb = np.ones((8, 16, 3), np.float32)
        rgb[4, 7, 1] = np.nan
        write_exr(inputs / "nan.exr", {"RGB": rgb})
        return {"env": inputs / "nan.exr"}, ["nan.exr", "NaN", "row 4", "column 7", "channel G"]
    if name == "env negative pixel":
        rgb = np.ones((8, 16, 3), np.float32)
        rgb[0, 0, 0] = -1
        write_exr(inputs / "neg.exr", {"RGB": rgb})
        return {"env": inputs / "neg.exr"}, ["neg.exr", "negative", "row 0", "column 0", "channel R"]
    if name == "env not exr":
        (inputs / "text.exr").write_text("hello")
        return {"env": inputs / "text.exr"}, ["text.exr", "OpenEXR"]
    if name == "empty mesh ply":
        trimesh.Trimesh(vertices=np.random.default_rng(0).random((4, 3)), faces=np.zeros((0, 3), int), process=False).export(inputs / "empty.ply")
        return {"mesh": inputs / "empty.ply"}, ["empty.ply", "empty"]
    if name == "empty mesh obj":
        (inputs / "empty.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
        return {"mesh": inputs / "empty.obj"}, ["empty.obj", "empty"]
    if name == "garbage mesh":
        (inputs / "garbage.ply").write_text("definitely not a mesh\n")
        return {"mesh": inputs / "garbage.ply"}, ["garbage.ply"]
    if name == "degenerate mesh":
        trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]], process=False).export(inputs / "flat.ply")
        return {"mesh": inputs / "flat.ply"}, ["flat.ply", "degenerate"]
    raise AssertionError(name)


BAD_INPUTS = [
    "missing env",
    "missing mesh",
    "missing points",
    "points without normals",
    "positions (P, 2)",
    "zero normal",
    "NaN normal",
    "NaN position",
    "length mismatch",
    "points not npz",
    "points truncated npz",
    "points corrupt compressed npz",
    "empty mesh name",
    "env NaN pixel",
    "env negative pixel",
    "env not exr",
    "empty mesh ply",
    "empty mesh obj",
    "garbage mesh",
    "degenerate mesh",
]


@pytest.mark.parametrize("old_output", [False, True], ids=["fresh", "existing-out"])
@pytest.mark.parametrize("name", BAD_INPUTS)
def test_bad_input(example: Path, tmp_path: Path, capsys, name: str, old_output: bool) -> None:
    inputs, outdir = tmp_path / "in", tmp_path / "out"
    inputs.mkdir()
    outdir.mkdir()
    out = outdir / "result.npz"
    if old_output:
        out.write_bytes(b"previous result")
    paths, fragments = bad_input(name, inputs, example)
    assert main(gather_args(example, out, **paths)) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ")
    for fragment in fragments:
        assert fragment in err, (fragment, err)
    if old_output:
        assert out.read_bytes() == b"previous result"
        assert os.listdir(outdir) == ["result.npz"]
    else:
        assert os.listdir(outdir) == []


def test_the_native_engine_with_a_two_ray_sampler_is_refused_in_the_commands_terms(example: Path, tmp_path: Path, capsys) -> None:
    assert main([*gather_args(example, tmp_path / "o.npz", sampler="mis-power"), "--engine", "native"]) == 1
    assert "--engine native cannot run --sampler mis-power" in capsys.readouterr().err and not os.listdir(tmp_path)


def test_out_naming_the_points_file_is_refused(example: Path, tmp_path: Path, capsys) -> None:
    points = tmp_path / "points.npz"
    points.write_bytes((example / "points.npz").read_bytes())
    assert main(gather_args(example, points, points=points)) == 1
    assert "--out names the --points input file" in capsys.readouterr().err
    assert points.read_bytes() == (example / "points.npz").read_bytes()


@pytest.mark.parametrize("rays", [0, -3])
def test_bad_rays(example: Path, tmp_path: Path, capsys, rays: int) -> None:
    out = tmp_path / "o.npz"
    out.write_bytes(b"keep")
    assert main(gather_args(example, out, rays=rays)) == 1
    err = capsys.readouterr().err
    assert "--rays" in err and str(rays) in err
    assert out.read_bytes() == b"keep" and os.listdir(tmp_path) == ["o.npz"]


def test_out_in_missing_directory(example: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "nowhere" / "o.npz"
    assert main(gather_args(example, out)) == 1
    err = capsys.readouterr().err
    assert "does not exist" in err and str(tmp_path / "nowhere") in err
    assert os.listdir(tmp_path) == []


def test_out_is_a_directory(example: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "dir.npz"
    out.mkdir()
    assert main(gather_args(example, out, rays=2)) == 1
    assert "error:" in capsys.readouterr().err
    assert os.listdir(tmp_path) == ["dir.npz"] and os.listdir(out) == []  # temp file removed


@pytest.mark.parametrize(
    "argv",
    [
        ["--sampler", "bogus"],
        ["--rays", "many"],
        ["--sequence", "sobol"],
        ["--env-up", "x"],
    ],
)
def test_usage_errors_exit_2(example: Path, tmp_path: Path, capsys, argv: list[str]) -> None:
    out = tmp_path / "o.npz"
    base = gather_args(example, out)
    for flag, value in zip(argv[::2], argv[1::2]):
        if flag in base:
            base[base.index(flag) + 1] = value
        else:
            base += [flag, value]
    with pytest.raises(SystemExit) as info:
        main(base)
    assert info.value.code == 2
    assert argv[1] in capsys.readouterr().err
    assert os.listdir(tmp_path) == []


def test_missing_required_option_exit_2(example: Path, tmp_path: Path, capsys) -> None:
    argv = gather_args(example, tmp_path / "o.npz")
    i = argv.index("--rays")
    del argv[i : i + 2]
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2 and "--rays" in capsys.readouterr().err


def test_points_file_is_npy(example: Path, tmp_path: Path, capsys) -> None:
    path = tmp_path / "points.npz"
    with open(path, "wb") as fh:
        np.save(fh, np.zeros((4, 3), np.float32))
    out = tmp_path / "o.npz"
    assert main(gather_args(example, out, points=path)) == 1
    assert "points.npz" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("epsilon", ["nan", "-0.001"])
def test_bad_ray_epsilon_rejected(example: Path, tmp_path: Path, capsys, epsilon: str) -> None:
    out = tmp_path / "o.npz"
    assert main(gather_args(example, out) + ["--ray-epsilon", epsilon]) == 1
    assert "epsilon" in capsys.readouterr().err
    assert not out.exists()


def test_output_respects_umask(example: Path, tmp_path: Path) -> None:
    old = os.umask(0o022)
    try:
        out = tmp_path / "o.npz"
        assert main(gather_args(example, out, rays=2)) == 0
        assert (out.stat().st_mode & 0o777) == 0o644
    finally:
        os.umask(old)
