"""Reliability of the command line (issue 9): refused options, clear messages, atomic outputs, Ctrl-C."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from conftest import REPO, cli_fails, interrupted_cli
from torch_affinity.cli import commit_outputs, main


@pytest.fixture(scope="module")
def example(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("rel-example") / "scene"
    assert main(["example", str(d), "--points-per-side", "2"]) == 0
    return d


def gather(example: Path, out: Path, *extra: str, sampler: str = "affinity", rays: str = "8", **paths) -> list[str]:
    return ["gather", "--env", str(paths.get("env", example / "env.exr")), "--mesh", str(paths.get("mesh", example / "scene.glb")),
            "--points", str(paths.get("points", example / "points.npz")), "--sampler", sampler, "--rays", rays, "--out", str(out), *extra]


fails = cli_fails


def assert_nothing_at(path: Path) -> None:
    directory = path.parent
    assert not path.exists()
    assert [f for f in os.listdir(directory) if f.startswith(".")] == []  # no temporaries


BAD_OPTIONS = [
    (["--prior", "inf"], ["--prior", "finite"]),
    (["--prior", "nan"], ["--prior"]),
    (["--floor", "0"], ["--floor"]),
    (["--candidate-cost", "inf"], ["--candidate-cost"]),
    (["--round", "0"], ["--round"]),
    (["--round", "100000"], ["--round", "at most"]),
    (["--resolution", "0"], ["--resolution", "at least 1"]),
    (["--resolution", "100000"], ["--resolution", "at most"]),
    (["--rule", "paper", "--levels", "0"], ["--levels"]),
    (["--tol", "2"], ["--tol", "efficient rule"]),
    (["--levels", "3"], ["--levels", "efficient rule"]),
    (["--rule", "paper", "--floor", "0.5"], ["--floor", "paper rule"]),
    (["--rule", "paper", "--adapt", "auto"], ["--adapt", "paper rule"]),
    (["--rule", "paper", "--share", "group"], ["--share", "paper rule"]),
    (["--rule", "paper", "--cells", "equal-area"], ["--cells", "paper rule"]),
    (["--mis-fraction", "0.3"], ["--mis-fraction", "mis"]),
    (["--base", "mis", "--mis-fraction", "1"], ["--mis-fraction"]),
    (["--base", "product", "--mis-fraction", "0.5"], ["--mis-fraction", "product-mis"]),
    (["--base", "product-mis", "--mis-fraction", "0"], ["--mis-fraction"]),
    (["--max-candidates", "-1", "--budget", "traced"], ["--max-candidates", "at least 1"]),
    (["--max-candidates", "0", "--budget", "traced"], ["--max-candidates", "at least 1"]),
    (["--max-candidates", "10"], ["--max-candidates", "--budget candidates"]),
    (["--ray-epsilon", "1e300"], ["--ray-epsilon"]),
    (["--threads", "-4"], ["--threads"]),
    (["--threads", "0"], ["--threads"]),
    (["--seed", "-1"], ["--seed"]),
    (["--env-rotate", "inf"], ["--env-rotate"]),
]


@pytest.mark.parametrize("extra, fragments", BAD_OPTIONS, ids=[" ".join(e) for e, _ in BAD_OPTIONS])
def test_bad_gather_options(example: Path, tmp_path: Path, capsys, extra: list[str], fragments: list[str]) -> None:
    out = tmp_path / "o.npz"
    fails(gather(example, out, *extra), capsys, *fragments)
    assert_nothing_at(out)


@pytest.mark.parametrize("rays", ["99999999999999999999", "1000000000", "0", "-2"])
def test_bad_rays(example: Path, tmp_path: Path, capsys, rays: str) -> None:
    out = tmp_path / "o.npz"
    fails(gather(example, out, rays=rays), capsys, "--rays")
    assert_nothing_at(out)


def test_options_of_other_samplers_are_refused(example: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "o.npz"
    fails(gather(example, out, "--round", "8", sampler="env"), capsys, "--round", "--sampler env")
    fails(gather(example, out, "--budget", "traced", sampler="mis-power"), capsys, "--budget traced", "mis-power")
    fails(gather(example, tmp_path / "o.txt"), capsys, "--out", ".npz")
    assert os.listdir(tmp_path) == []


def test_negative_float_option_values(example: Path, tmp_path: Path, capsys) -> None:
    """``--opt -1e10`` and ``--opt=-1e10`` are the same, and range-checked, not taken for options."""
    out = tmp_path / "o.npz"
    a = fails(gather(example, out, "--env-rotate", "-1e400"), capsys, "--env-rotate")
    b = fails(gather(example, out, "--env-rotate=-1e400"), capsys, "--env-rotate")
    assert a == b
    assert main(gather(example, out, "--env-rotate", "-1e1", sampler="env")) == 0


# --------------------------------------------------------------------------------------------
# Input files: messages that name the problem


def test_points_files(example: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "out" / "o.npz"
    out.parent.mkdir()
    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    fails(gather(example, out, points=empty), capsys, "empty.npz", "empty (0 bytes)")
    pickled = tmp_path / "pickled.npz"
    pickled.write_bytes(pickle.dumps({"positions": [1, 2, 3]}))
    fails(gather(example, out, points=pickled), capsys, "pickled.npz", "pickled")
    big = tmp_path / "big.npz"
    np.savez(big, positions=np.zeros((2, 3), ">f4"), normals=np.tile(np.array([0, 0, 1], ">f8"), (2, 1)))
    assert main(gather(example, out, points=big, sampler="env")) == 0  # big-endian arrays are fine
    far = tmp_path / "far.npz"
    np.savez(far, positions=np.array([[0, 0, 0], [0, 0, 3e38]], np.float32), normals=np.tile(np.float32([0, 0, 1]), (2, 1)))
    out.unlink()
    fails(gather(example, out, points=far), capsys, "far.npz", "positions[1]", "too far")
    assert_nothing_at(out)


def test_map_files(example: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "out" / "o.npz"
    out.parent.mkdir()
    fails(gather(example, out, env=tmp_path / "gone.exr"), capsys, "--env", "environment map not found", "gone.exr")
    data = (example / "env.exr").read_bytes()
    (tmp_path / "cut.exr").write_bytes(data[: len(data) // 2])
    fails(gather(example, out, env=tmp_path / "cut.exr"), capsys, "cut.exr", "truncated or corrupt")
    assert_nothing_at(out)


def test_a_corrupt_map_leaves_stdout_to_the_results(example: Path, tmp_path: Path) -> None:
    # The OpenEXR binding prints its warning about a corrupt chunk to sys.stdout: a pipeline
    # reading gather's output got "Warning: Exception raised reading pixel data...". It goes
    # into the error, on stderr.
    data = (example / "env.exr").read_bytes()
    (tmp_path / "cut.exr").write_bytes(data[: len(data) // 2])
    out = tmp_path / "o.npz"
    env = {**{k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}, "PYTHONPATH": str(REPO)}
    done = subprocess.run([sys.executable, "-m", "torch_affinity", *gather(example, out, env=tmp_path / "cut.exr")],
                          capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 1 and done.stdout == "", (done.stdout, done.stderr)
    assert "truncated or corrupt" in done.stderr and "cut.exr" in done.stderr and "Exception raised reading pixel data" in done.stderr
    # A good map's read writes nothing, and the reader's stdout is its own again, after reads
    # from several threads at once too (each puts back the stream it found).
    script = (f"import threading; from torch_affinity.io.exr import read_exr\n"
              f"ts = [threading.Thread(target=lambda: [read_exr({str(example / 'env.exr')!r}) for _ in range(50)]) for _ in range(4)]\n"
              "[t.start() for t in ts]; [t.join() for t in ts]; print('read')")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=120)
    assert (done.returncode, done.stdout) == (0, "read\n") and "Warning" not in done.stderr, (done.stdout, done.stderr)


def test_mesh_files(example: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "out" / "o.npz"
    out.parent.mkdir()
    (tmp_path / "x.xyz").write_text("1 2 3\n")
    fails(gather(example, out, mesh=tmp_path / "x.xyz"), capsys, "x.xyz", "unsupported mesh format '.xyz'", ".ply")
    (tmp_path / "e.glb").write_bytes(b"")
    fails(gather(example, out, mesh=tmp_path / "e.glb"), capsys, "e.glb", "empty")
    nan_mesh = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [np.nan, 0, 0]], [[0, 1, 2], [0, 1, 3]], process=False)
    (tmp_path / "nan.ply").write_bytes(nan_mesh.export(file_type="ply"))
    fails(gather(example, out, mesh=tmp_path / "nan.ply"), capsys, "nan.ply", "non-finite vertex")
    assert_nothing_at(out)


# --------------------------------------------------------------------------------------------
# example


@pytest.mark.parametrize("n", ["0", "-2", "100000"])
def test_example_points_per_side(tmp_path: Path, capsys, n: str) -> None:
    fails(["example", str(tmp_path / "d"), "--points-per-side", n], capsys, "--points-per-side")
    assert os.listdir(tmp_path) == []


def test_example_into_an_unusable_directory(tmp_path: Path, capsys) -> None:
    (tmp_path / "file").write_text("x")
    fails(["example", str(tmp_path / "file" / "d")], capsys, "cannot create the output directory", str(tmp_path / "file" / "d"))
    fails(["example", str(tmp_path / "file")], capsys, "is a file")


def test_example_is_atomic(tmp_path: Path, capsys) -> None:
    """A failure renaming one file keeps every old file: scene.glb is in the way as a directory."""
    d = tmp_path / "d"
    d.mkdir()
    (d / "env.exr").write_bytes(b"old env")
    (d / "scene.glb").mkdir()
    fails(["example", str(d), "--points-per-side", "2"], capsys, "scene.glb")
    assert (d / "env.exr").read_bytes() == b"old env"
    assert sorted(os.listdir(d)) == ["env.exr", "scene.glb"]
    os.rmdir(d / "scene.glb")
    assert main(["example", str(d), "--points-per-side", "2"]) == 0
    assert sorted(os.listdir(d)) == ["env.exr", "points.npz", "scene.glb"]


def test_commit_outputs_restores_every_old_file(tmp_path: Path) -> None:
    (tmp_path / "a.exr").write_bytes(b"old a")
    (tmp_path / "new.exr").write_bytes(b"staged a")
    (tmp_path / "b.png").mkdir()  # cannot be replaced by a file
    (tmp_path / "new.png").write_bytes(b"staged b")
    with pytest.raises(OSError, match=r"cannot write .*b\.png"):
        commit_outputs([(str(tmp_path / "new.exr"), str(tmp_path / "a.exr")), (str(tmp_path / "new.png"), str(tmp_path / "b.png"))])
    assert (tmp_path / "a.exr").read_bytes() == b"old a"
    assert sorted(os.listdir(tmp_path)) == ["a.exr", "b.png"]


# --------------------------------------------------------------------------------------------
# Ctrl-C


def test_ctrl_c_during_gather_exits_130(example: Path, tmp_path: Path) -> None:
    out = tmp_path / "o.npz"
    interrupted_cli(gather(example, out, sampler="env", rays=str(1 << 24)))
    assert os.listdir(tmp_path) == []


def test_ctrl_c_stops_every_native_worker(tmp_path: Path) -> None:
    """Several groups of points on two worker threads, each group minutes of work: Ctrl-C stops them
    all at their next round (``interrupted_cli`` waits at most 60 s), exit 130, nothing written."""
    from torch_affinity.cli import main

    assert main(["example", str(tmp_path / "demo"), "--points-per-side", "24"]) == 0  # 576 points: 5 groups
    demo, out = tmp_path / "demo", tmp_path / "o.npz"
    interrupted_cli(["gather", "--env", str(demo / "env.exr"), "--mesh", str(demo / "scene.glb"), "--points", str(demo / "points.npz"),
                     "--sampler", "affinity", "--rays", str(1 << 24), "--threads", "2", "--out", str(out)])
    assert not out.exists()
