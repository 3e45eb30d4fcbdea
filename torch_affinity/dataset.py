"""Training-target datasets: noisy low-budget renders and high-budget targets of many views.

A *job* is one scene file and one or more named *views* (camera overrides of the file's
``[camera]``). For every view :func:`generate_dataset` writes, under ``out_dir``::

    <scene>/<view>/noisy_<rays>.exr   one per low budget (e.g. noisy_16.exr, noisy_64.exr)
    <scene>/<view>/target.exr         the high-budget target (its variance in variance.R/G/B)
    manifest.json                     every item: scene, view, kind, rays, seed, path, sha256, settings

All images use the scene file's ``[sampler]`` (name, base, rule, budget); only the rays and the
seed change. Each item's seed is derived from ``(base seed, scene name, view name, kind, rays)``
with SHA-256 (:func:`derive_seed`), so any item can be rebuilt alone (:func:`regenerate_item`)
and the result does not depend on the order or place items are rendered in. EXR headers hold no
timings (``torch_affinity.seconds`` is written as 0), so files are identical byte for byte.

Resume: ``manifest.json`` is rewritten atomically (temporary file + ``os.replace``) after every
finished item. Each item is keyed on ``inputs``, the SHA-256 of the scene file's bytes and of
every file it references (map, meshes) (:func:`input_digest`), plus its settings (rays, seed,
camera, path). An item counts as done when the manifest records it with the same key and its
file exists with the recorded SHA-256; done items are skipped, stale ones (an edited scene file,
a changed map or mesh) are rendered again. Files the previous manifest recorded that no longer
belong to the dataset (a changed ``--noisy``) are removed and listed in
:attr:`Manifest.removed`. EXR files are themselves written atomically; leftover temporary files
of an interrupted run are removed. Nothing is written (no directory, no manifest) before the
first item has been rendered.

Scale-out: with ``scheduler`` (a ``tcp://host:port`` address or a ``distributed.Client``) every
item is one Dask task whose inputs are plain data (:class:`Item`); each worker process loads the
scene file and builds its Embree scene once per path (:func:`load_scene_cached`). ``out_dir``
must then be on a file system shared by the workers and the client.

Job files (TOML or JSON), relative scene paths relative to the job file::

    [[job]]
    scene = "a.toml"
    # name = "a"               # optional; default: the scene file's stem
    [[job.views]]
    name = "v0"
    position = [0, -6, 2]      # every camera key is optional: look_at, up, fov, width, height
    look_at = [0, 0, 0.5]

or JSON ``{"job": [{"scene": "a.toml", "views": [{"name": "v0", ...}]}]}`` (a bare list of
job objects is accepted as well).
"""

from __future__ import annotations

import dataclasses
import functools
import glob
import hashlib
import json
import os
import re
import urllib.parse
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .camera import PinholeCamera
from .io.atomic import write_bytes_atomic
from .io.meshes import gltf_document
from .scenefile import SceneDescription, load_scene_file
from .validation import MAX_IMAGE_SIDE, check_int, check_vector

MANIFEST_NAME = "manifest.json"
MANIFEST_VERSION = 1
_NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_CAMERA_KEYS = ("position", "look_at", "up", "fov", "width", "height")
_VIEW_KEYS = ("name", *_CAMERA_KEYS)
_JOB_KEYS = ("scene", "name", "views")


@dataclass(frozen=True)
class View:
    """A named camera of a scene: every field but ``name`` overrides the scene file's camera.

    Attributes:
        name: view name (letters, digits, ``.``, ``_``, ``-``; used as a directory name).
        position, look_at, up: 3-vectors, or ``None`` for the file's value.
        fov: vertical field of view in degrees, or ``None``.
        width, height: image size in pixels, or ``None``.
    """

    name: str
    position: tuple[float, float, float] | None = None
    look_at: tuple[float, float, float] | None = None
    up: tuple[float, float, float] | None = None
    fov: float | None = None
    width: int | None = None
    height: int | None = None

    def camera(self, base: PinholeCamera) -> PinholeCamera:
        """The camera of this view: ``base`` with this view's overrides (validated by PinholeCamera)."""
        return PinholeCamera(
            position=base.position if self.position is None else self.position,
            look_at=base.look_at if self.look_at is None else self.look_at,
            up=base.up if self.up is None else self.up,
            fov_deg=base.fov_deg if self.fov is None else self.fov,
            width=base.width if self.width is None else self.width,
            height=base.height if self.height is None else self.height,
        )


@dataclass(frozen=True)
class Job:
    """One scene file and its views.

    Attributes:
        scene: path of the scene file (``.toml``).
        views: the views; an empty sequence means one view ``"default"`` with the file's camera.
        name: scene name in output paths and seeds (default: the scene file's stem).
    """

    scene: str | os.PathLike
    views: Sequence[View] = ()
    name: str | None = None

    @property
    def scene_name(self) -> str:
        return self.name if self.name is not None else Path(self.scene).stem


@dataclass(frozen=True)
class Item:
    """One image to render; plain picklable data (the input of a Dask task).

    Attributes:
        scene_file: absolute path of the scene file.
        scene: scene name; view: view name.
        kind: ``"noisy"`` or ``"target"``.
        rays: candidates per pixel; seed: derived seed of the gather.
        camera: camera parameters (``position``, ``look_at``, ``up``, ``fov``, ``width``, ``height``).
        path: output file relative to the output directory (``/``-separated).
        inputs: :func:`input_digest` of the scene file when the item was built.
    """

    scene_file: str
    scene: str
    view: str
    kind: str
    rays: int
    seed: int
    camera: dict[str, Any] = field(hash=False)
    path: str
    inputs: str = ""

    def record(self) -> dict[str, Any]:
        """The fields of the manifest entry that identify this item (compared on resume)."""
        return {"scene": self.scene, "view": self.view, "kind": self.kind, "rays": self.rays, "seed": self.seed,
                "path": self.path, "scene_file": self.scene_file, "camera": self.camera, "inputs": self.inputs}


@dataclass
class Manifest:
    """The dataset's manifest (the content of ``manifest.json``).

    Attributes:
        out_dir: the output directory.
        base_seed: the base seed items' seeds were derived from.
        items: one dict per item (see :meth:`Item.record`, plus ``sha256`` and ``settings``), in job order.
        rendered: how many items this run rendered (the others were already done).
        removed: paths (relative to ``out_dir``) of outdated files this run removed.
    """

    out_dir: Path
    base_seed: int
    items: list[dict[str, Any]]
    rendered: int = 0
    removed: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {"version": MANIFEST_VERSION, "base_seed": self.base_seed, "items": self.items}


# --------------------------------------------------------------------------------------------
# Seeds, jobs and items


def derive_seed(base_seed: int, scene: str, view: str, kind: str, rays: int) -> int:
    """A stable per-item seed in [0, 2^31) from SHA-256 of the item's identity (not ``hash()``)."""
    key = json.dumps([int(base_seed), scene, view, kind, int(rays)], separators=(",", ":"))
    return int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "big") & 0x7FFFFFFF


def _check_name(what: str, name: object) -> str:
    if not isinstance(name, str) or not _NAME_PATTERN.fullmatch(name):  # (match's $ also matches before a final newline)
        raise ValueError(f"{what} must be a name of letters, digits, '.', '_' or '-' (not starting with '.', '_' or '-'), got {name!r}")
    return name


def _camera_dict(camera: PinholeCamera) -> dict[str, Any]:
    return {"position": list(camera.position), "look_at": list(camera.look_at), "up": list(camera.up),
            "fov": camera.fov_deg, "width": camera.width, "height": camera.height}


def _camera_from_dict(data: dict[str, Any]) -> PinholeCamera:
    return PinholeCamera(position=tuple(data["position"]), look_at=tuple(data["look_at"]), up=tuple(data["up"]),
                         fov_deg=data["fov"], width=data["width"], height=data["height"])


def input_digest(path: str | os.PathLike) -> str:
    """SHA-256 over the bytes of a scene file and of every file it references (map, meshes).

    References are read from the file's ``environment.file`` and ``mesh[*].file`` keys, and a
    ``.gltf`` mesh's own external buffers and images (its ``uri`` entries); a file that cannot be
    parsed or a missing reference is hashed as what is there (the loader then reports the
    problem).
    """
    import tomllib

    path = Path(path)
    digest = hashlib.sha256()
    digest.update(sha256_file(path).encode())
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError):
        return digest.hexdigest()
    files = []
    if isinstance(data.get("environment"), dict):
        files.append(data["environment"].get("file"))
    if isinstance(data.get("mesh"), list):
        files += [m.get("file") for m in data["mesh"] if isinstance(m, dict)]
    for name in files:
        digest.update(b"\0" + str(name).encode())
        ref = path.parent / name if isinstance(name, str) and name else None
        digest.update(sha256_file(ref).encode() if ref is not None and ref.is_file() else b"missing")
        if ref is not None and ref.suffix.lower() == ".gltf" and ref.is_file():
            for uri in _gltf_uris(ref):  # (a changed .bin beside the .gltf is a changed mesh)
                part = ref.parent / urllib.parse.unquote(uri)
                digest.update(b"\0" + uri.encode() + (sha256_file(part).encode() if part.is_file() else b"missing"))
    return digest.hexdigest()


def _gltf_uris(path: Path) -> list[str]:
    """The external files (``uri`` of ``buffers`` and ``images``, not ``data:`` URIs) a ``.gltf``
    file names; none if it cannot be read as JSON."""
    data = gltf_document(path) or {}
    entries = [e for key in ("buffers", "images") if isinstance(data.get(key), list) for e in data[key]]
    return [e["uri"] for e in entries if isinstance(e, dict) and isinstance(e.get("uri"), str) and not e["uri"].startswith("data:")]


@functools.lru_cache(maxsize=8)
def _load_scene_version(path: str, digest: str) -> SceneDescription:
    return load_scene_file(path)


def load_scene_cached(path: str) -> SceneDescription:
    """:func:`load_scene_file` cached per process by absolute path and :func:`input_digest`
    (each Dask worker builds its own Embree scene; an edited file is loaded again)."""
    return _load_scene_version(path, input_digest(path))


load_scene_cached.cache_clear = _load_scene_version.cache_clear  # type: ignore[attr-defined]


def build_items(jobs: Sequence[Job], noisy_rays: Sequence[int], target_rays: int, seed: int) -> list[Item]:
    """Validate the jobs and list every item, in job order (views, then noisy budgets, then the target).

    Every scene file is loaded (cached) and its sampler checked against its meshes, so that a bad
    scene file, view or sampler fails before anything is rendered.

    Raises:
        ValueError: bad budgets, names, duplicate scene or view names, or a bad view camera.
        FileNotFoundError: a missing scene file (or a file it names).
    """
    from .validation import MAX_RAYS, check_int, check_scene_and_sampler, check_seed

    noisy = [check_int("noisy rays", r, maximum=MAX_RAYS, positive=True) for r in noisy_rays]
    if not noisy:
        raise ValueError("noisy rays: give at least one budget")
    if len(set(noisy)) != len(noisy):
        raise ValueError(f"noisy rays must be distinct, got {list(noisy)}")
    check_int("target rays", target_rays, maximum=MAX_RAYS, positive=True)
    if target_rays <= max(noisy):
        raise ValueError(f"target rays ({target_rays}) must exceed every noisy budget (largest {max(noisy)})")
    check_seed(seed)
    if not jobs:
        raise ValueError("no jobs given")
    items: list[Item] = []
    scene_names: dict[str, str] = {}
    for job in jobs:
        if not isinstance(job, Job):
            raise ValueError(f"jobs must be Job objects, got {type(job).__name__}")
        scene_name = _check_name("scene name", job.scene_name)
        if scene_name == MANIFEST_NAME:  # (its directory would take the manifest's place)
            raise ValueError(f"scene name {scene_name!r} is the dataset's manifest file; give the job another name")
        scene_file = str(Path(job.scene).resolve())
        if scene_name in scene_names:
            raise ValueError(f"scene name {scene_name!r} is used twice ({scene_names[scene_name]} and {scene_file}); give the jobs distinct names")
        scene_names[scene_name] = scene_file
        inputs = input_digest(scene_file)
        description = _load_scene_version(scene_file, inputs)
        try:  # a sampler biased for the scene (an emitting mesh) fails here, not after earlier jobs' renders
            check_scene_and_sampler(description.scene, description.sampler.build(description.env))
        except ValueError as err:
            settings = description.sampler
            base = f", base = {settings.base!r}" if settings.name == "affinity" else ""
            raise ValueError(f"{scene_file}: [sampler] name = {settings.name!r}{base}: {err}") from None
        views = list(job.views) or [View("default")]
        seen: set[str] = set()
        for view in views:
            view_name = _check_name(f"{scene_name}: view name", view.name)
            if view_name in seen:
                raise ValueError(f"{scene_name}: view name {view_name!r} is used twice")
            seen.add(view_name)
            try:
                camera = _camera_dict(view.camera(description.camera))
            except (ValueError, TypeError) as err:
                raise ValueError(f"{scene_name}: view {view_name!r}: {err}") from None
            budgets = [("noisy", r, f"noisy_{r}.exr") for r in noisy] + [("target", target_rays, "target.exr")]
            for kind, rays, file in budgets:
                items.append(Item(
                    scene_file=scene_file, scene=scene_name, view=view_name, kind=kind, rays=rays,
                    seed=derive_seed(seed, scene_name, view_name, kind, rays), camera=camera,
                    path=f"{scene_name}/{view_name}/{file}", inputs=inputs,
                ))
    return items


def _vector(where: str, key: str, value: object) -> tuple[float, float, float]:
    return check_vector(f"{where}.{key}", value)


def _parse_view(where: str, data: object) -> View:
    if not isinstance(data, dict):
        raise ValueError(f"{where} must be a table/object, got {data!r}")
    unknown = sorted(set(data) - set(_VIEW_KEYS))
    if unknown:
        raise ValueError(f"{where}: unknown key {unknown[0]!r} (allowed: {', '.join(_VIEW_KEYS)})")
    if "name" not in data:
        raise ValueError(f"{where}.name is missing (required)")
    kwargs: dict[str, Any] = {"name": _check_name(f"{where}.name", data["name"])}
    for key in ("position", "look_at", "up"):
        if key in data:
            kwargs[key] = _vector(where, key, data[key])
    if "fov" in data:
        fov = data["fov"]
        if isinstance(fov, bool) or not isinstance(fov, (int, float)) or not 0 < fov < 180:
            raise ValueError(f"{where}.fov must be a number in (0, 180), got {fov!r}")
        kwargs["fov"] = float(fov)
    for key in ("width", "height"):
        if key in data:
            kwargs[key] = check_int(f"{where}.{key}", data[key], maximum=MAX_IMAGE_SIDE, positive=True)
    return View(**kwargs)


def load_jobs(path: str | os.PathLike) -> list[Job]:
    """Read a job file (``.toml`` or ``.json``; format in the module docstring).

    Raises:
        FileNotFoundError: the job file does not exist.
        ValueError: unreadable TOML/JSON or a bad entry; the message names the file and the entry.
    """
    import tomllib

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"job file not found: {path}")
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml":
            with open(path, "rb") as fh:
                data: Any = tomllib.load(fh)
        elif suffix == ".json":
            with open(path, encoding="utf-8") as fh:
                data = json.load(fh)
        else:
            raise ValueError(f"{path}: job file must be .toml or .json, got {suffix or 'no extension'!r}")
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not a valid {suffix[1:].upper()} file: {err}") from None
    if isinstance(data, dict):
        unknown = sorted(set(data) - {"job"})
        if unknown:
            raise ValueError(f"{path}: unknown key {unknown[0]!r} (allowed: job)")
        data = data.get("job")
    if not isinstance(data, list) or not data:
        raise ValueError(f"{path}: job must be a non-empty array of job tables ([[job]] in TOML)")
    jobs = []
    for i, entry in enumerate(data):
        where = f"{path}: job[{i}]"
        if not isinstance(entry, dict):
            raise ValueError(f"{where} must be a table/object, got {entry!r}")
        unknown = sorted(set(entry) - set(_JOB_KEYS))
        if unknown:
            raise ValueError(f"{where}: unknown key {unknown[0]!r} (allowed: {', '.join(_JOB_KEYS)})")
        scene = entry.get("scene")
        if not isinstance(scene, str) or not scene:
            raise ValueError(f"{where}.scene must be a scene file name, got {scene!r}")
        scene_path = path.parent / scene
        if not scene_path.is_file():
            raise FileNotFoundError(f"{where}.scene: scene file not found: {scene_path}")
        name = entry.get("name")
        if name is not None:
            _check_name(f"{where}.name", name)
        views = entry.get("views", [])
        if not isinstance(views, list):
            raise ValueError(f"{where}.views must be an array of view tables, got {views!r}")
        jobs.append(Job(scene_path, [_parse_view(f"{where}.views[{k}]", v) for k, v in enumerate(views)], name))
    return jobs


# --------------------------------------------------------------------------------------------
# Rendering one item


def sha256_file(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def item_settings(item: Item, description: SceneDescription | None = None) -> dict[str, str]:
    """The settings of an item (written into its EXR header and the manifest), as strings."""
    description = description or load_scene_cached(item.scene_file)
    sampler = dataclasses.replace(description.sampler, rays=item.rays, seed=item.seed)
    settings = dataclasses.replace(description, camera=_camera_from_dict(item.camera)).settings(sampler)
    settings.update({"dataset.scene": item.scene, "dataset.view": item.view, "dataset.kind": item.kind})
    return settings


def render_item(item: Item, out_dir: str) -> str:
    """Render one item to ``out_dir / item.path`` (atomically) and return the file's SHA-256.

    The task function of both modes: it loads the scene file through :func:`load_scene_cached`.
    The EXR's ``torch_affinity.seconds`` is written as 0 so the bytes depend only on the item.
    """
    from .render import render, write_image_exr

    digest = input_digest(item.scene_file)
    if item.inputs and digest != item.inputs:
        raise ValueError(f"{item.scene_file} (or a file it references) changed after the items were built; run generate again")
    description = _load_scene_version(item.scene_file, digest)
    settings = item_settings(item, description)
    sampler = description.sampler
    image = render(
        description.scene, description.env, _camera_from_dict(item.camera), sampler.build(description.env),
        item.rays, description.albedo, seed=item.seed, budget=sampler.budget, progress=False,
    )
    image = dataclasses.replace(image, seconds=0.0)
    target = os.path.join(out_dir, *item.path.split("/"))
    try:
        os.makedirs(os.path.dirname(target), exist_ok=True)
        write_image_exr(target, image, settings)
    except (RuntimeError, OSError) as err:  # the OpenEXR bindings' write errors are RuntimeErrors
        raise OSError(f"cannot write {target}: {getattr(err, 'strerror', None) or err}") from None
    return sha256_file(target)


def _render_task(item: Item, out_dir: str) -> str:
    """Dask task entry point (a module-level function: pickled by reference)."""
    return render_item(item, out_dir)


def _item_from_entry(entry: dict[str, Any]) -> Item:
    try:
        item = Item(scene_file=entry["scene_file"], scene=entry["scene"], view=entry["view"], kind=entry["kind"],
                    rays=int(entry["rays"]), seed=int(entry["seed"]), camera=dict(entry["camera"]), path=entry["path"],
                    inputs=str(entry.get("inputs", "")))
    except (KeyError, TypeError) as err:
        raise ValueError(f"not a manifest entry (missing or bad field {err})") from None
    if item.kind not in ("noisy", "target"):
        raise ValueError(f"not a manifest entry: kind must be 'noisy' or 'target', got {item.kind!r}")
    return item


def regenerate_item(entry: dict[str, Any], out_dir: str | os.PathLike, path: str | os.PathLike | None = None) -> str:
    """Render one manifest entry again, alone (same seed, camera and sampler) and return its SHA-256.

    Args:
        entry: an entry of :attr:`Manifest.items` (or of ``manifest.json``'s ``items``).
        out_dir: the dataset directory (the file goes to ``out_dir / entry["path"]``) ...
        path: ... unless ``path`` is given: then the file is written there instead.

    Raises:
        ValueError: ``entry`` is not a manifest entry, or its path leads out of ``out_dir``.
    """
    item = _item_from_entry(entry)
    if path is None:
        root = Path(out_dir).resolve()
        if not isinstance(item.path, str) or not _inside(root, root / item.path):  # (as generate: never trusted to stay inside)
            raise ValueError(f"not a manifest entry of {out_dir}: its path {item.path!r} leads out of the dataset")
        return render_item(item, os.fspath(out_dir))
    path = Path(path).resolve()
    return render_item(dataclasses.replace(item, path=path.name), str(path.parent))


# --------------------------------------------------------------------------------------------
# The dataset


def write_json_atomic(path: str | os.PathLike, data: object) -> None:
    """Write ``data`` as JSON (indent 1, sorted keys) atomically (:func:`torch_affinity.io.atomic.write_bytes_atomic`)."""
    write_bytes_atomic(path, (json.dumps(data, indent=1, sort_keys=True) + "\n").encode("utf-8"))


def _remove_temporaries(out_dir: Path, items: Sequence[Item]) -> None:
    """Remove temporary files of an interrupted run: those of this dataset's own items and of
    its manifest, beside them (never another file under the directory, whoever wrote it)."""
    patterns = {f".{MANIFEST_NAME}.tmp-*"} | {f"{glob.escape(os.path.dirname(i.path))}/.{glob.escape(os.path.basename(i.path))}.tmp-*" for i in items}
    for pattern in sorted(patterns):
        for tmp in glob.glob(str(out_dir / pattern), include_hidden=True):
            try:
                os.remove(tmp)
            except FileNotFoundError:
                pass


def _previous_entries(out_dir: Path) -> dict[str, dict[str, Any]]:
    """Entries of an existing manifest by path (empty when there is none or it is unreadable;
    an entry without a path, or whose path is not a non-empty string, is not one)."""
    try:
        with open(out_dir / MANIFEST_NAME, encoding="utf-8") as fh:
            data = json.load(fh)
        return {e["path"]: e for e in data["items"] if isinstance(e, dict) and isinstance(e.get("path"), str) and e["path"]}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def _inside(root: Path, path: Path) -> bool:
    """Whether ``path`` lies under ``root`` (manifest paths are never trusted to stay inside)."""
    try:
        path.resolve().relative_to(root)
    except ValueError:
        return False
    return True


def _is_done(item: Item, entry: dict[str, Any] | None, out_dir: Path) -> bool:
    if entry is None or {k: entry.get(k) for k in item.record()} != item.record():
        return False
    target = out_dir / item.path
    return target.is_file() and entry.get("sha256") == sha256_file(target)


def _connect(scheduler: Any):
    """A ``distributed.Client`` for an address (owned: closed by the caller) or the given client."""
    from distributed import Client

    if isinstance(scheduler, Client):
        return scheduler, False
    if not isinstance(scheduler, str):
        raise ValueError(f"scheduler must be an address like 'tcp://host:8786' (or 'tls://host:8786') or a distributed.Client, got {scheduler!r}")
    try:
        return Client(scheduler, timeout="10s"), True
    except (OSError, TimeoutError) as err:
        raise OSError(f"cannot connect to the Dask scheduler {scheduler}: {err}") from None
    except TypeError:  # (distributed's complaint when a tls:// address meets no TLS settings)
        if scheduler.startswith("tls://"):
            raise ValueError(
                f"cannot connect to the Dask scheduler {scheduler}: this client has no TLS settings (Dask's config, "
                "distributed.comm.tls: ca-file and the client's certificate and key)"
            ) from None
        raise
    except ValueError as err:  # (a port that is not a number, a protocol without a host: distributed's parsing)
        raise ValueError(f"bad Dask scheduler address {scheduler!r} ({err}): expected one like 'tcp://host:8786'") from None


def generate_dataset(
    jobs: Sequence[Job] | Iterable[Job],
    out_dir: str | os.PathLike,
    noisy_rays: Sequence[int] = (16, 64),
    target_rays: int = 1024,
    seed: int = 0,
    scheduler: Any = None,
    progress: bool = True,
) -> Manifest:
    """Render noisy inputs and high-budget targets of every view, resumably; write ``manifest.json``.

    Args:
        jobs: the scene files and their views (:class:`Job`; see also :func:`load_jobs`).
        out_dir: output directory (created).
        noisy_rays: the low budgets (candidates per pixel), distinct.
        target_rays: the target's budget.
        seed: base seed; each item's seed is :func:`derive_seed` of it.
        scheduler: ``None`` (render in this process), a Dask scheduler address ``tcp://host:port``
            or a ``distributed.Client``; either way the files are identical.
        progress: show a tqdm progress bar over items.

    Returns:
        The :class:`Manifest` (also written to ``out_dir/manifest.json``).

    Raises:
        ValueError, FileNotFoundError: bad jobs or parameters (before anything is rendered).
        OSError: an unwritable output, or an unreachable scheduler.
        Any error of a render: the manifest then records every item finished before it, and a
        new call resumes from there.
    """
    from tqdm import tqdm

    jobs = list(jobs)
    items = build_items(jobs, list(noisy_rays), target_rays, seed)
    out = Path(out_dir).resolve()
    if out.exists() and not out.is_dir():
        raise ValueError(f"output directory is a file: {out}")
    existed = out.is_dir()
    if existed:
        _remove_temporaries(out, items)
    previous = _previous_entries(out) if existed else {}
    done: dict[str, dict[str, Any]] = {}
    for item in items:
        entry = previous.get(item.path)
        if _is_done(item, entry, out):
            done[item.path] = entry
    manifest = Manifest(out, seed, [])
    wanted = {item.path for item in items}
    for path in sorted(set(previous) - wanted):  # recorded by an earlier run, no longer part of the dataset
        target = out / path
        if _inside(out, target) and target.is_file():
            target.unlink()
            manifest.removed.append(path)

    def finish(item: Item, sha: str) -> None:
        done[item.path] = {**item.record(), "sha256": sha, "settings": item_settings(item)}
        manifest.rendered += 1
        manifest.items = [done[i.path] for i in items if i.path in done]
        write_json_atomic(out / MANIFEST_NAME, manifest.to_json())

    todo = [item for item in items if item.path not in done]
    manifest.items = [done[i.path] for i in items if i.path in done]
    if existed and (MANIFEST_NAME in os.listdir(out) or manifest.items):
        write_json_atomic(out / MANIFEST_NAME, manifest.to_json())  # drop stale entries now
    with tqdm(total=len(items), initial=len(items) - len(todo), unit="image", disable=not progress, desc="dataset") as bar:
        if scheduler is None:
            for item in todo:
                finish(item, render_item(item, str(out)))
                bar.update(1)
        elif todo:
            from distributed import as_completed

            client, owned = _connect(scheduler)
            try:
                futures = {client.submit(_render_task, item, str(out), key=f"dataset-{item.seed}-{item.path}", pure=False): item
                           for item in todo}
                try:
                    for future in as_completed(futures):
                        finish(futures[future], future.result())
                        bar.update(1)
                finally:
                    for future in futures:
                        future.cancel()
            finally:
                if owned:
                    client.close()
    manifest.items = [done[i.path] for i in items]
    return manifest


__all__ = [
    "Item", "Job", "MANIFEST_NAME", "Manifest", "View", "build_items", "derive_seed", "generate_dataset",
    "load_jobs", "load_scene_cached", "regenerate_item", "render_item", "sha256_file",
]
