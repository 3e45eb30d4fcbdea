"""The benchmarks end to end, at a tiny size. Efficiency: its JSON has every sampler's figures,
and ``--triangles`` (each scene's triangles split on their own planes) changes the rays' cost
only: every sampler's error, traced and candidate counts are the same to the bit. Map size: both
paths run on both skies (the benchmark itself asserts their estimates equal) and the engine's
threshold is restored."""

from __future__ import annotations

import importlib.util
import json
import math

import pytest
import torch

from conftest import REPO

pytestmark = pytest.mark.usefixtures("one_thread")


def load_benchmark(name: str):
    spec = importlib.util.spec_from_file_location(name, REPO / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_map_size_benchmark_runs_both_paths(tmp_path) -> None:
    from torch_affinity.native import kernels

    threshold = kernels.BATCH_PIXELS
    out = tmp_path / "maps.json"
    load_benchmark("map_size").main(["--heights", "16", "--points-per-side", "4", "--candidates", "8", "--repeat", "1", "--json", str(out)])
    maps = json.loads(out.read_text())["maps"]
    assert set(maps) == {"sun 16", "clouds 16"}
    for row in maps.values():
        assert set(row) == {"env", "mis", "affinity(env)", "affinity(mis)", "product", "product-mis"}
        assert all(v["batches_seconds"] > 0 and v["one_by_one_seconds"] > 0 for v in row.values())
    assert kernels.BATCH_PIXELS == threshold


def test_efficiency_benchmark_runs_and_triangles_change_no_answer(tmp_path, capsys) -> None:
    efficiency = load_benchmark("efficiency")
    common = ["--scenes", "window_room", "--budgets", "16", "--seeds", "1", "--extra-timings", "0", "--points-per-side", "4", "--reference", "128"]
    runs = {}
    for name, extra in (("plain", []), ("split", ["--triangles", "2000"])):
        out = tmp_path / f"{name}.json"
        efficiency.main([*common, *extra, "--json", str(out)])
        runs[name] = json.loads(out.read_text())["scenes"]["window_room"]
    printed = capsys.readouterr().out
    assert "(108 triangles;" in printed and "(6912 triangles;" in printed
    assert (runs["plain"]["triangles"], runs["split"]["triangles"]) == (108, 6912)
    # The same surfaces hide the same rays: most of the room's (its walls hold all but the window).
    assert runs["plain"]["occluded_share"] == runs["split"]["occluded_share"] > 0.5
    assert "of env's traced rays hit an occluder" in printed
    plain, split = runs["plain"]["runs"]["16"], runs["split"]["runs"]["16"]
    assert set(plain) == set(split) >= set(efficiency.BASE_OF) | set(efficiency.BASE_OF.values())
    for label, row in plain.items():
        for key in ("rel_mse", "traced_per_point", "candidates_per_point"):
            assert row[key] == split[label][key], (label, key)
        if label in efficiency.BASE_OF:  # (n/a where both errors, the reference's variance taken off, are at or below 0)
            a, b = row["efficiency_ratio_equal_traced"], split[label]["efficiency_ratio_equal_traced"]
            assert a == b or (math.isnan(a) and math.isnan(b)), (label, a, b)
            assert math.isnan(row["efficiency_ratio_equal_time"]) or row["efficiency_ratio_equal_time"] >= 0


def test_efficiency_benchmark_measures_your_own_files(tmp_path, capsys) -> None:
    """``--env``, ``--points`` and ``--mesh`` measure a scene read from files (here the window room
    as ``example`` writes it): the same figures as the built-in scene's to the bit (the files hold
    the same map, points and triangles); ``--env`` without ``--points``, or with ``--scenes``, and
    ``--points`` alone are refused."""
    from torch_affinity.cli import main as cli

    efficiency = load_benchmark("efficiency")
    assert cli(["example", str(tmp_path / "room"), "--scene", "window_room", "--points-per-side", "4"]) == 0
    files = ["--env", str(tmp_path / "room" / "env.exr"), "--points", str(tmp_path / "room" / "points.npz"), "--mesh", str(tmp_path / "room" / "scene.glb")]
    common = ["--budgets", "16", "--seeds", "1", "--extra-timings", "0", "--reference", "128"]
    efficiency.main([*files, *common, "--json", str(tmp_path / "yours.json")])
    efficiency.main(["--scenes", "window_room", "--points-per-side", "4", *common, "--json", str(tmp_path / "builtin.json")])
    yours = json.loads((tmp_path / "yours.json").read_text())["scenes"]
    builtin = json.loads((tmp_path / "builtin.json").read_text())["scenes"]["window_room"]
    assert list(yours) == ["points"] and yours["points"]["triangles"] == builtin["triangles"] == 108
    for label, row in builtin["runs"]["16"].items():
        mine = yours["points"]["runs"]["16"][label]
        assert (mine["traced_per_point"], mine["rel_mse"]) == (row["traced_per_point"], row["rel_mse"]), label
    capsys.readouterr()
    for argv in (files[:2], [*files, "--scenes", "open_sky"], files[2:4]):
        with pytest.raises(SystemExit) as exit_:
            efficiency.main([*argv, *common])
        assert exit_.value.code == 2
    assert "--env takes --points" in capsys.readouterr().err
    from torch_affinity.scenes import from_files

    with pytest.raises(FileNotFoundError, match="environment map not found: .*nothing.exr"):
        from_files(str(tmp_path / "nothing.exr"), files[3])
    # A mesh file without triangles is an error naming it, as in gather (not an open sky).
    (tmp_path / "lines.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nl 1 2\n")
    with pytest.raises(ValueError, match="lines.obj: mesh is empty"):
        from_files(files[1], files[3], str(tmp_path / "lines.obj"))


def test_efficiency_ratios_of_errors_at_or_below_zero() -> None:
    # The errors are estimates with the reference's variance taken off: they may be 0 or below.
    # A black reference divided 0 by 0 (ZeroDivisionError), and resamples whose mean error fell
    # below 0 gave intervals of +-1e290.
    eff = load_benchmark("efficiency")
    assert float(eff.efficiency_ratio(2.0, 1.0)) == 2.0 and float(eff.efficiency_ratio(1.0, 0.0)) == float("inf")
    assert float(eff.efficiency_ratio(-1.0, 1.0)) == 0.0 and math.isnan(float(eff.efficiency_ratio(0.0, 0.0)))
    same = torch.linspace(-0.5, 1.5, 64, dtype=torch.float64)  # a mean of 0.5, resamples on both sides of 0 rarely
    lo, hi = eff.bootstrap_ratio(same, 1.0, same, 2.0)
    assert lo == hi == 2.0  # the same errors: the ratio of the times, in every resample
    noisy = torch.tensor([-1.0] * 31 + [1.0] * 33, dtype=torch.float64)  # a mean near 0: some resamples at or below it
    lo, hi = eff.bootstrap_ratio(noisy, 1.0, torch.ones(64, dtype=torch.float64), 1.0)
    assert 0 <= lo < 1e6 and hi == float("inf")
    assert all(math.isnan(v) for v in eff.bootstrap_ratio(torch.zeros(8, dtype=torch.float64), 1.0, torch.zeros(8, dtype=torch.float64), 1.0))
    assert eff.times(float("nan")) == "n/a" and eff.times(1.234) == "1.23x"
