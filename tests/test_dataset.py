"""Training-dataset generation: manifest, derived seeds, regeneration, resume, Dask scale-out, job files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from torch_affinity import dataset
from torch_affinity.cli import main
from torch_affinity.dataset import Job, View, derive_seed, generate_dataset, regenerate_item, sha256_file
from torch_affinity.io.exr import read_exr, read_exr_header, write_exr

NOISY = (2, 4)
TARGET = 8

SCENE_TOML = """\
[environment]
file = "sky.exr"

[[mesh]]
file = "scene.glb"
albedo = [0.2, 0.4, 0.6]

[camera]
position = [0, -6, 2]
look_at = [0, 0, 0.5]
fov = 40
width = 16
height = 12

[sampler]
name = "{sampler}"
rays = 8
"""


@pytest.fixture(scope="module")
def assets(tmp_path_factory) -> Path:
    """Two scene files (affinity and mis samplers) over one sky map and one mesh file."""
    d = tmp_path_factory.mktemp("dataset-assets")
    sky = np.ones((8, 16, 3), np.float32)
    sky[:4] *= np.array([0.5, 0.7, 1.0], np.float32)
    sky[1, 3] = 40.0  # a small bright sun: noisy images differ from targets
    write_exr(d / "sky.exr", {"RGB": sky})
    v = np.array([[-20, -20, 0], [20, -20, 0], [20, 20, 0], [-20, 20, 0]], float)
    ground = trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)
    cube = trimesh.creation.box(extents=[1.0] * 3, transform=trimesh.transformations.translation_matrix((0, 0, 0.5)))
    trimesh.Scene([ground, cube]).export(d / "scene.glb")
    (d / "a.toml").write_text(SCENE_TOML.format(sampler="affinity"))
    (d / "b.toml").write_text(SCENE_TOML.format(sampler="mis"))
    return d


def make_jobs(assets: Path) -> list[Job]:
    return [
        Job(assets / "a.toml", [View("front"), View("side", position=(5.0, -3.0, 2.0))]),
        Job(assets / "b.toml", [View("top", position=(0.5, -0.5, 7.0), width=8, height=6)]),
    ]


def files_under(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def arrays_equal(a: Path, b: Path) -> bool:
    x, y = read_exr(a), read_exr(b)
    return x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x)


@pytest.fixture(scope="module")
def reference(assets: Path, tmp_path_factory) -> tuple[Path, dataset.Manifest]:
    """One uninterrupted in-process run."""
    out = tmp_path_factory.mktemp("reference")
    manifest = generate_dataset(make_jobs(assets), out, noisy_rays=NOISY, target_rays=TARGET, seed=7, progress=False)
    return out, manifest


def test_manifest_is_complete(reference) -> None:
    out, manifest = reference
    on_disk = json.loads((out / "manifest.json").read_text())
    assert on_disk["items"] == manifest.items and on_disk["base_seed"] == 7
    expected = {f"a/{v}/{f}" for v in ("front", "side") for f in ("noisy_2.exr", "noisy_4.exr", "target.exr")}
    expected |= {f"b/top/{f}" for f in ("noisy_2.exr", "noisy_4.exr", "target.exr")}
    assert {e["path"] for e in manifest.items} == expected
    for e in manifest.items:
        assert e["sha256"] == sha256_file(out / e["path"])
        assert e["seed"] == derive_seed(7, e["scene"], e["view"], e["kind"], e["rays"])
        assert e["kind"] == ("target" if e["path"].endswith("target.exr") else "noisy")
        assert e["rays"] == (TARGET if e["kind"] == "target" else int(e["path"].split("_")[-1][:-4]))
        assert e["settings"]["seed"] == str(e["seed"]) and e["settings"]["rays"] == str(e["rays"])
        header = read_exr_header(out / e["path"])
        assert header["torch_affinity.seed"] == str(e["seed"]) and header["torch_affinity.seconds"] == "0.000000"
        assert header["torch_affinity.dataset.kind"] == e["kind"]
    assert len({e["seed"] for e in manifest.items}) == len(manifest.items)  # distinct derived seeds
    top = read_exr(out / "b/top/target.exr")
    assert top["R"].shape == (6, 8) and float(top["variance.R"].max()) > 0
    assert manifest.items[0]["settings"]["sampler"] == "affinity" and manifest.items[-1]["settings"]["sampler"] == "mis"
    assert not [p for p in out.rglob(".*") if p.is_file()]  # no temporary files


def test_derive_seed_is_stable() -> None:
    assert derive_seed(0, "a", "v", "noisy", 16) == derive_seed(0, "a", "v", "noisy", 16)
    assert derive_seed(0, "a", "v", "noisy", 16) != derive_seed(1, "a", "v", "noisy", 16)
    assert derive_seed(0, "a", "v", "noisy", 16) != derive_seed(0, "a", "v", "target", 16)
    assert 0 <= derive_seed(0, "a", "v", "noisy", 16) < 2**31
    assert derive_seed(0, "scene", "view", "target", 1024) == 1240798705  # fixed forever: hashlib, not hash()


def test_regenerate_one_item_alone_is_bit_identical(reference, tmp_path: Path) -> None:
    out, manifest = reference
    dataset.load_scene_cached.cache_clear()  # load the scene file afresh, as a fresh process would
    for entry in (manifest.items[4], manifest.items[-1]):
        sha = regenerate_item(entry, out, path=tmp_path / "again.exr")
        assert sha == entry["sha256"]
        assert (tmp_path / "again.exr").read_bytes() == (out / entry["path"]).read_bytes()


def test_regenerate_refuses_entries_that_leave_the_dataset(reference, tmp_path: Path) -> None:
    # An entry's path was written under out_dir without the containment check generate makes:
    # "../../escaped.exr" landed outside it; an unknown kind was taken too.
    out, manifest = reference
    entry = dict(manifest.items[0])
    escaped = f"../../{tmp_path.name}-escaped.exr"  # (a name of this test's own)
    for bad in (escaped, str(tmp_path / "absolute.exr")):
        with pytest.raises(ValueError, match="leads out of the dataset"):
            regenerate_item({**entry, "path": bad}, out)
    with pytest.raises(ValueError, match="kind must be 'noisy' or 'target', got 'bogus'"):
        regenerate_item({**entry, "kind": "bogus"}, out)
    assert not (tmp_path / "absolute.exr").exists() and not (out / escaped).exists()


def test_interrupted_run_resumes_without_redoing(assets: Path, reference, tmp_path: Path, monkeypatch) -> None:
    ref_out, ref_manifest = reference
    out = tmp_path / "out"
    calls: list[str] = []
    real = dataset.render_item

    def failing(item, out_dir):
        if len(calls) == 4:
            # leave a partial temporary file behind, as a killed writer would
            (Path(out_dir) / item.path).parent.mkdir(parents=True, exist_ok=True)
            (Path(out_dir) / item.path).with_name(f".{Path(item.path).name}.tmp-1-ab.exr").write_bytes(b"partial")
            raise KeyboardInterrupt("simulated interruption")
        calls.append(item.path)
        return real(item, out_dir)

    monkeypatch.setattr(dataset, "render_item", failing)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(make_jobs(assets), out, noisy_rays=NOISY, target_rays=TARGET, seed=7, progress=False)
    partial = json.loads((out / "manifest.json").read_text())["items"]
    assert [e["path"] for e in partial] == calls == [e["path"] for e in ref_manifest.items[:4]]

    # a file whose record does not match is redone: corrupt one finished item
    (out / calls[1]).write_bytes(b"corrupt")
    resumed: list[str] = []

    def counting(item, out_dir):
        resumed.append(item.path)
        return real(item, out_dir)

    monkeypatch.setattr(dataset, "render_item", counting)
    manifest = generate_dataset(make_jobs(assets), out, noisy_rays=NOISY, target_rays=TARGET, seed=7, progress=False)
    assert resumed == [calls[1]] + [e["path"] for e in ref_manifest.items[4:]]
    assert manifest.rendered == len(resumed)
    assert manifest.items == ref_manifest.items
    assert files_under(out) == files_under(ref_out)  # same bytes, no temporary files left

    resumed.clear()  # a finished dataset renders nothing
    assert generate_dataset(make_jobs(assets), out, noisy_rays=NOISY, target_rays=TARGET, seed=7, progress=False).rendered == 0
    assert resumed == []


def test_dask_cluster_equals_in_process(assets: Path, reference, tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    ref_out, ref_manifest = reference
    out = tmp_path / "dask"
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        manifest = generate_dataset(make_jobs(assets), out, noisy_rays=NOISY, target_rays=TARGET, seed=7,
                                    scheduler=cluster.scheduler_address, progress=False)
    assert manifest.rendered == len(ref_manifest.items)
    assert manifest.items == ref_manifest.items  # same seeds, settings and sha256
    for e in manifest.items:
        assert arrays_equal(out / e["path"], ref_out / e["path"])
    assert files_under(out) == files_under(ref_out)


def test_cli_generate(assets: Path, reference, tmp_path: Path, capsys) -> None:
    ref_out, _ = reference
    jobs = {"job": [
        {"scene": "a.toml", "views": [{"name": "front"}, {"name": "side", "position": [5, -3, 2]}]},
        {"scene": "b.toml", "views": [{"name": "top", "position": [0.5, -0.5, 7], "width": 8, "height": 6}]},
    ]}
    (assets / "jobs.json").write_text(json.dumps(jobs))
    out = tmp_path / "cli"
    args = ["generate", str(assets / "jobs.json"), "--out", str(out), "--noisy", "2", "4", "--target", "8", "--seed", "7", "--no-progress"]
    assert main(args) == 0
    assert "9 images (9 rendered" in capsys.readouterr().out
    assert files_under(out) == files_under(ref_out)
    toml = '[[job]]\nscene = "a.toml"\n[[job.views]]\nname = "front"\n'
    (assets / "jobs.toml").write_text(toml)
    assert main(["generate", str(assets / "jobs.toml"), "--out", str(tmp_path / "t"), "--noisy", "2", "--target", "4"]) == 0
    assert "2/2" in capsys.readouterr().err  # the progress bar
    assert sorted(p.name for p in (tmp_path / "t" / "a" / "front").iterdir()) == ["noisy_2.exr", "target.exr"]


@pytest.mark.parametrize("text, words", [
    ("{", "not a valid JSON"),
    ('{"jobs": []}', "unknown key 'jobs'"),
    ('{"job": []}', "non-empty array"),
    ('{"job": [{"views": []}]}', "job[0].scene must be"),
    ('{"job": [{"scene": "missing.toml"}]}', "scene file not found"),
    ('{"job": [{"scene": "a.toml", "views": [{"position": [0, 0, 1]}]}]}', "views[0].name is missing"),
    ('{"job": [{"scene": "a.toml", "views": [{"name": "v", "fov": 200}]}]}', "views[0].fov must be"),
    ('{"job": [{"scene": "a.toml", "views": [{"name": "v", "position": [0, 0]}]}]}', "views[0].position must be 3"),
    ('{"job": [{"scene": "a.toml", "views": [{"name": "v", "zoom": 2}]}]}', "unknown key 'zoom'"),
    ('{"job": [{"scene": "a.toml", "views": [{"name": "../x"}]}]}', "views[0].name must be a name"),
    ('{"job": [{"scene": "a.toml", "views": [{"name": "v"}, {"name": "v"}]}]}', "view name 'v' is used twice"),
    ('{"job": [{"scene": "a.toml"}, {"scene": "a.toml"}]}', "scene name 'a' is used twice"),
    ('{"job": [{"scene": "a.toml", "views": [{"name": "v", "look_at": [0, -6, 2]}]}]}', "look_at must differ"),
])
def test_bad_job_files_give_clear_errors(assets: Path, tmp_path: Path, capsys, text: str, words: str) -> None:
    path = assets / f"bad-{abs(hash(text))}.json"
    path.write_text(text)
    out = tmp_path / "never"
    assert main(["generate", str(path), "--out", str(out), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and words in err, err
    assert not out.exists()  # validation happens before anything is written


def test_bad_arguments(assets: Path, tmp_path: Path, capsys) -> None:
    jobs = make_jobs(assets)
    with pytest.raises(ValueError, match="noisy rays must be a positive integer"):
        generate_dataset(jobs, tmp_path, noisy_rays=(0,), progress=False)
    with pytest.raises(ValueError, match="distinct"):
        generate_dataset(jobs, tmp_path, noisy_rays=(2, 2), progress=False)
    with pytest.raises(ValueError, match="no jobs"):
        generate_dataset([], tmp_path, progress=False)
    with pytest.raises(ValueError, match="not a manifest entry"):
        regenerate_item({"path": "x"}, tmp_path)
    assert main(["generate", str(tmp_path / "none.json"), "--out", str(tmp_path / "o")]) == 1
    assert "job file not found" in capsys.readouterr().err
    (tmp_path / "jobs.yaml").write_text("x")
    assert main(["generate", str(tmp_path / "jobs.yaml"), "--out", str(tmp_path / "o")]) == 1
    assert "must be .toml or .json" in capsys.readouterr().err


def test_a_manifest_entry_without_a_usable_path_is_not_an_entry(tmp_path: Path) -> None:
    # (A hand-edited or foreign manifest: a rerun of generate crashed on these with a TypeError.)
    for items in ([{"path": None}], [{"path": 1}, {"path": "zzz"}], [{"path": ""}, "x", {"path": ["a"]}]):
        (tmp_path / "manifest.json").write_text(json.dumps({"version": 1, "base_seed": 0, "items": items}))
        assert dataset._previous_entries(tmp_path) == ({"zzz": {"path": "zzz"}} if {"path": "zzz"} in items else {})


def test_a_gltf_meshs_external_buffers_are_inputs(tmp_path: Path) -> None:
    # A .gltf's vertices live in a .bin beside it: changing it changes the inputs' digest (the
    # items are rendered again, and the scene cache does not serve the old mesh).
    from torch_affinity.dataset import input_digest

    files = trimesh.exchange.gltf.export_gltf(trimesh.Scene([trimesh.creation.box(extents=[1.0] * 3)]))
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    buffers = [name for name in files if name.endswith(".bin")]
    assert buffers  # (the export keeps its buffers external)
    write_exr(tmp_path / "sky.exr", {"RGB": np.ones((4, 8, 3), np.float32)})
    (tmp_path / "s.toml").write_text(SCENE_TOML.replace("scene.glb", "model.gltf").format(sampler="mis"))
    before = input_digest(tmp_path / "s.toml")
    data = bytearray((tmp_path / buffers[0]).read_bytes())
    data[0] ^= 1
    (tmp_path / buffers[0]).write_bytes(bytes(data))
    assert input_digest(tmp_path / "s.toml") != before


def test_only_this_datasets_temporaries_are_removed(assets: Path, tmp_path: Path) -> None:
    # A file that looks like a temporary but is not beside one of the dataset's items (a user's,
    # or another writer's in progress) is left alone; the dataset's own are removed.
    out = tmp_path / "out"
    (out / "other").mkdir(parents=True)
    (out / "other" / ".picture.exr.tmp-1.exr").write_bytes(b"someone else's")
    (out / "b" / "top").mkdir(parents=True)
    (out / "b" / "top" / ".target.exr.tmp-7-ab.exr").write_bytes(b"an interrupted write of ours")
    generate_dataset([make_jobs(assets)[1]], out, noisy_rays=NOISY, target_rays=TARGET, seed=7, progress=False)
    assert (out / "other" / ".picture.exr.tmp-1.exr").read_bytes() == b"someone else's"
    assert not (out / "b" / "top" / ".target.exr.tmp-7-ab.exr").exists()


def test_a_scene_named_like_the_manifest_is_refused(assets: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="'manifest.json' is the dataset's manifest file"):
        generate_dataset([Job(assets / "a.toml", [View("v")], name="manifest.json")], tmp_path / "out", noisy_rays=NOISY, target_rays=TARGET, progress=False)
    assert not (tmp_path / "out").exists()


def test_a_tls_scheduler_without_tls_settings_is_named(assets: Path, tmp_path: Path) -> None:
    # distributed raises a TypeError (no ssl_context) for a tls:// address when the client has no
    # TLS configuration: a one-line error naming what is missing, before anything is rendered.
    import dask

    with dask.config.set({"distributed.comm.tls.ca-file": None, "distributed.comm.tls.client.cert": None, "distributed.comm.tls.client.key": None}):
        with pytest.raises(ValueError, match="this client has no TLS settings"):
            generate_dataset(make_jobs(assets)[:1], tmp_path / "out", noisy_rays=NOISY, target_rays=TARGET, scheduler="tls://127.0.0.1:1", progress=False)


@pytest.mark.parametrize("address", ["tcp://127.0.0.1:notaport", "inproc://x"])
def test_a_malformed_scheduler_address_is_named(assets: Path, tmp_path: Path, address: str) -> None:
    # distributed's parsing said "invalid literal for int() with base 10" or "not enough values to unpack".
    with pytest.raises(ValueError, match=f"bad Dask scheduler address '{address}'"):
        generate_dataset(make_jobs(assets)[:1], tmp_path / "out", noisy_rays=NOISY, target_rays=TARGET, scheduler=address, progress=False)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(("scene", "view"), [("s\n", "v"), ("s", "v0\n")])
def test_names_ending_in_a_newline_are_refused(assets: Path, tmp_path: Path, scene: str, view: str) -> None:
    # The name pattern's $ also matched before a final newline: directories "s\n/v0\n" were made.
    with pytest.raises(ValueError, match="letters, digits"):
        generate_dataset([Job(assets / "a.toml", [View(view)], name=scene)], tmp_path / "out", noisy_rays=NOISY, target_rays=TARGET, progress=False)
    assert not (tmp_path / "out").exists()
