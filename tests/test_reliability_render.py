"""Reliability of render, scene files and generate (issue 9): emitters, NaN, limits, atomicity, resume."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import trimesh

from conftest import cli_fails, interrupted_cli
from torch_affinity.cli import main
from torch_affinity.io.exr import read_exr, read_exr_header, write_exr
from torch_affinity.scenefile import load_scene_file

SCENE = """\
[environment]
file = "{env}"

[[mesh]]
file = "ground.ply"
albedo = {albedo}
{lamp}
[camera]
position = [0, -3, 2]
look_at = [0, 0, 0]
fov = 50
width = {width}
height = 6

[sampler]
{sampler}
"""

LAMP = """
[[mesh]]
file = "lamp.ply"
radiance = {radiance}
"""


@pytest.fixture(scope="module")
def assets(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("rel-render")
    write_exr(d / "sky.exr", {"RGB": np.ones((8, 16, 3), np.float32)})
    write_exr(d / "black.exr", {"RGB": np.zeros((8, 16, 3), np.float32)})
    v = np.array([[-3, -3, 0], [3, -3, 0], [3, 3, 0], [-3, 3, 0]], float)
    trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False).export(d / "ground.ply")
    lamp = v * [0.3, 0.3, 0] + [0, 0, 1.0]
    trimesh.Trimesh(lamp, [[0, 2, 1], [0, 3, 2]], process=False).export(d / "lamp.ply")
    return d


def scene_file(d: Path, name: str, *, env: str = "sky.exr", albedo: str = "[0.5, 0.5, 0.5]", lamp: str | None = None,
               width: int = 8, sampler: str = "rays = 4") -> Path:
    text = SCENE.format(env=env, albedo=albedo, lamp="" if lamp is None else LAMP.format(radiance=lamp), width=width, sampler=sampler)
    path = d / name
    path.write_text(text)
    return path


fails = cli_fails


def assert_exr_has_no_nan(path: Path) -> None:
    for name, channel in read_exr(path).items():
        assert not np.isnan(channel).any(), name


# --------------------------------------------------------------------------------------------
# A3: emitting meshes


def test_emitter_under_a_black_map_lights_the_ground_by_default(assets: Path, tmp_path: Path, capsys) -> None:
    path = scene_file(assets, "lamp-default.toml", env="black.exr", lamp="[4, 4, 4]")
    assert load_scene_file(path).sampler.base == "mis"
    out = tmp_path / "img.exr"
    assert main(["render", str(path), "--out", str(out), "--rays", "16"]) == 0
    channels = read_exr(out)
    lit = channels["irradiance.G"][channels["candidates"] > 0]
    assert lit.size and (lit > 0).mean() > 0.5  # exactly 0 everywhere with the env base
    assert read_exr_header(out)["torch_affinity.base"] == "mis"
    assert_exr_has_no_nan(out)


@pytest.mark.parametrize("sampler, cli", [('name = "env"', []), ('base = "env"', []), ("", ["--sampler", "env"])])
def test_env_only_sampler_on_an_emitting_scene_is_refused(assets: Path, tmp_path: Path, capsys, sampler: str, cli: list[str]) -> None:
    path = scene_file(assets, "lamp-env.toml", env="black.exr", lamp="[4, 4, 4]", sampler=sampler)
    out = tmp_path / "img.exr"
    fails(["render", str(path), "--out", str(out), *cli], capsys, "emitting meshes", "'mis'")
    assert os.listdir(tmp_path) == []


# --------------------------------------------------------------------------------------------
# A7 and the render's limits


def test_one_ray_with_a_zero_albedo_channel_writes_no_nan(assets: Path, tmp_path: Path) -> None:
    path = scene_file(assets, "black-red.toml", albedo="[0, 0.5, 1]")
    out = tmp_path / "img.exr"
    assert main(["render", str(path), "--out", str(out), "--rays", "1", "--sampler", "env"]) == 0
    assert_exr_has_no_nan(out)
    assert (read_exr(out)["variance.R"] == 0).all()


SCENE_ERRORS = [
    ({"sampler": "rays = 9223372036854775807"}, ["bad.toml", "sampler.rays must be at most"]),
    ({"sampler": "seed = 1.5"}, ["bad.toml", "sampler.seed must be an integer"]),
    ({"width": 100000}, ["bad.toml", "camera width must be at most"]),
    ({"lamp": "[1e300, 1, 1]"}, ["bad.toml", "mesh[1].radiance", "float32"]),
    ({"sampler": 'name = "mis-power"\nbudget = "traced"'}, ["bad.toml", "sampler.budget", "mis-power"]),
    ({"sampler": 'name = "cosine"\nrule = "paper"'}, ["bad.toml", "sampler.rule", "does not apply"]),
]


@pytest.mark.parametrize("fields, fragments", SCENE_ERRORS, ids=[f[-1] for _, f in SCENE_ERRORS])
def test_scene_file_errors_name_the_file_and_field(assets: Path, tmp_path: Path, capsys, fields: dict, fragments: list[str]) -> None:
    path = scene_file(assets, "bad.toml", **fields)
    out = tmp_path / "img.exr"
    fails(["render", str(path), "--out", str(out)], capsys, *fragments)
    assert os.listdir(tmp_path) == []


RENDER_OPTIONS = [
    (["--png", "p.png", "--exposure", "5000"], ["--exposure", "<= 64"]),
    (["--png", "p.png", "--exposure", "-1e10"], ["--exposure", ">= -64"]),
    (["--png", "p.png", "--exposure=-1e10"], ["--exposure", ">= -64"]),
    (["--exposure", "1"], ["--exposure", "without --png"]),
    (["--rays", "1000000000"], ["--rays", "at most"]),
    (["--seed", "-3"], ["--seed"]),
    (["--sampler", "cosine", "--base", "mis"], ["--base", "only to affinity"]),
]


@pytest.mark.parametrize("extra, fragments", RENDER_OPTIONS, ids=[" ".join(e) for e, _ in RENDER_OPTIONS])
def test_bad_render_options(assets: Path, tmp_path: Path, capsys, extra: list[str], fragments: list[str]) -> None:
    path = scene_file(assets, "good.toml")
    extra = [str(tmp_path / a) if a.endswith(".png") else a for a in extra]
    fails(["render", str(path), "--out", str(tmp_path / "img.exr"), *extra], capsys, *fragments)
    assert os.listdir(tmp_path) == []


def test_render_output_names(assets: Path, tmp_path: Path, capsys) -> None:
    path = scene_file(assets, "good.toml")
    fails(["render", str(path), "--out", str(tmp_path / "x.png")], capsys, "--out must name a .exr file")
    fails(["render", str(path), "--out", str(tmp_path / "x.exr"), "--png", str(tmp_path / "x.jpg")], capsys, "--png must name a .png file")
    assert os.listdir(tmp_path) == []


def test_render_keeps_the_old_image_when_the_preview_cannot_be_written(assets: Path, tmp_path: Path, capsys) -> None:
    path = scene_file(assets, "good.toml")
    out = tmp_path / "img.exr"
    out.write_bytes(b"old image")
    (tmp_path / "p.png").mkdir()
    fails(["render", str(path), "--out", str(out), "--png", str(tmp_path / "p.png")], capsys, "--png", "p.png")
    assert out.read_bytes() == b"old image"
    assert sorted(os.listdir(tmp_path)) == ["img.exr", "p.png"]


# --------------------------------------------------------------------------------------------
# generate: resume keyed on content, stale outputs, nothing written before the first item


def jobs_file(d: Path, scene: str) -> Path:
    path = d / "jobs.json"
    path.write_text(json.dumps({"job": [{"scene": scene, "name": "s"}]}))
    return path


def generate(jobs: Path, out: Path, *extra: str) -> int:
    return main(["generate", str(jobs), "--out", str(out), "--noisy", "1", "2", "--target", "4", "--no-progress", *extra])


def test_resume_rebuilds_items_of_an_edited_scene(tmp_path: Path, assets: Path, capsys) -> None:
    for name in ("sky.exr", "ground.ply"):
        (tmp_path / name).write_bytes((assets / name).read_bytes())
    path = scene_file(tmp_path, "a.toml", sampler='name = "env"')
    jobs, out = jobs_file(tmp_path, "a.toml"), tmp_path / "data"
    assert generate(jobs, out) == 0
    assert "3 rendered, 0 already done" in capsys.readouterr().out
    assert generate(jobs, out) == 0
    assert "0 rendered, 3 already done" in capsys.readouterr().out
    before = (out / "s" / "default" / "target.exr").read_bytes()
    scene_file(tmp_path, "a.toml", sampler='name = "env"', albedo="[0.1, 0.2, 0.3]")  # edited albedo
    assert generate(jobs, out) == 0
    assert "3 rendered, 0 already done" in capsys.readouterr().out
    assert (out / "s" / "default" / "target.exr").read_bytes() != before
    sky = np.ones((8, 16, 3), np.float32)
    sky[2] = 9.0
    write_exr(tmp_path / "sky.exr", {"RGB": sky})  # changed map, same scene file
    assert generate(jobs, out) == 0
    assert "3 rendered, 0 already done" in capsys.readouterr().out
    assert path.is_file()


def test_changed_noisy_budgets_remove_outdated_files(tmp_path: Path, assets: Path, capsys) -> None:
    for name in ("sky.exr", "ground.ply"):
        (tmp_path / name).write_bytes((assets / name).read_bytes())
    scene_file(tmp_path, "a.toml", sampler='name = "env"')
    jobs, out = jobs_file(tmp_path, "a.toml"), tmp_path / "data"
    assert generate(jobs, out) == 0
    capsys.readouterr()
    assert main(["generate", str(jobs), "--out", str(out), "--noisy", "2", "--target", "4", "--no-progress"]) == 0
    assert "1 outdated removed" in capsys.readouterr().out
    assert sorted(os.listdir(out / "s" / "default")) == ["noisy_2.exr", "target.exr"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert [e["path"] for e in manifest["items"]] == ["s/default/noisy_2.exr", "s/default/target.exr"]


def test_generate_failure_writes_nothing(tmp_path: Path, assets: Path, capsys) -> None:
    for name in ("black.exr", "sky.exr", "ground.ply", "lamp.ply"):
        (tmp_path / name).write_bytes((assets / name).read_bytes())
    # A good job first, then one whose sampler is biased for its scene: refused before any render,
    # naming the file and its sampler.
    scene_file(tmp_path, "good.toml")
    scene_file(tmp_path, "a.toml", env="black.exr", lamp="[1, 1, 1]", sampler='name = "env"')
    jobs, out = tmp_path / "jobs.json", tmp_path / "data"
    jobs.write_text(json.dumps({"job": [{"scene": "good.toml", "name": "g"}, {"scene": "a.toml", "name": "s"}]}))
    fails(["generate", str(jobs), "--out", str(out), "--no-progress", "--noisy", "1", "--target", "2"], capsys,
          "emitting meshes", "a.toml: [sampler] name = 'env'")
    assert not out.exists()


def test_generate_budgets(tmp_path: Path, assets: Path, capsys) -> None:
    jobs = jobs_file(tmp_path, "none.toml")
    out = tmp_path / "data"
    fails(["generate", str(jobs), "--out", str(out), "--noisy", "64", "--target", "4"], capsys, "--target (4) must exceed", "64")
    fails(["generate", str(jobs), "--out", str(out), "--noisy", "0", "--target", "4"], capsys, "--noisy")
    fails(["generate", str(jobs), "--out", str(out), "--noisy", "-8", "16", "--target", "64"], capsys, "--noisy must be at least 1, got -8")
    assert not out.exists()


def test_ctrl_c_during_generate_exits_130(tmp_path: Path, assets: Path) -> None:
    for name in ("sky.exr", "ground.ply"):
        (tmp_path / name).write_bytes((assets / name).read_bytes())
    scene_file(tmp_path, "a.toml", sampler='name = "env"', width=64)
    jobs = jobs_file(tmp_path, "a.toml")
    interrupted_cli(["generate", str(jobs), "--out", str(tmp_path / "data"), "--noisy", "1", "--target", str(1 << 20)])
    assert not any(name.startswith(".") for _, _, files in os.walk(tmp_path / "data") for name in files)  # no temporaries left


def test_write_error_on_out_names_the_output(capsys, tmp_path: Path) -> None:
    """A real write failure (a file in /proc cannot be created, even by root) names --out's path,
    not an internal temporary file."""
    assert main(["example", str(tmp_path / "demo"), "--points-per-side", "2"]) == 0
    demo = tmp_path / "demo"
    err = fails(["gather", "--env", str(demo / "env.exr"), "--points", str(demo / "points.npz"), "--sampler", "env", "--rays", "4",
                 "--out", "/proc/out.npz"], capsys, "/proc/out.npz")
    assert ".tmp" not in err
