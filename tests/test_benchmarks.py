"""The efficiency benchmark end to end, at a tiny size: its JSON has every sampler's figures, and
``--triangles`` (each scene's triangles split on their own planes) changes the rays' cost only:
every sampler's error, traced and candidate counts are the same to the bit."""

from __future__ import annotations

import importlib.util
import json

import pytest

from conftest import REPO

pytestmark = pytest.mark.usefixtures("one_thread")


def load_efficiency():
    spec = importlib.util.spec_from_file_location("efficiency", REPO / "benchmarks" / "efficiency.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_efficiency_benchmark_runs_and_triangles_change_no_answer(tmp_path, capsys) -> None:
    efficiency = load_efficiency()
    common = ["--scenes", "window_room", "--budgets", "16", "--seeds", "1", "--extra-timings", "0", "--points-per-side", "4", "--reference", "128"]
    runs = {}
    for name, extra in (("plain", []), ("split", ["--triangles", "2000"])):
        out = tmp_path / f"{name}.json"
        efficiency.main([*common, *extra, "--json", str(out)])
        runs[name] = json.loads(out.read_text())["scenes"]["window_room"]
    printed = capsys.readouterr().out
    assert "(108 triangles;" in printed and "(6912 triangles;" in printed
    assert (runs["plain"]["triangles"], runs["split"]["triangles"]) == (108, 6912)
    plain, split = runs["plain"]["runs"]["16"], runs["split"]["runs"]["16"]
    assert set(plain) == set(split) >= set(efficiency.BASE_OF) | set(efficiency.BASE_OF.values())
    for label, row in plain.items():
        for key in ("rel_mse", "traced_per_point", "candidates_per_point"):
            assert row[key] == split[label][key], (label, key)
        if label in efficiency.BASE_OF:
            assert row["efficiency_ratio_equal_traced"] == split[label]["efficiency_ratio_equal_traced"]
            assert row["efficiency_ratio_equal_time"] > 0
