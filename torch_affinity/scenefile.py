"""Scene description files: a hand-writable TOML file naming the map, meshes, camera and sampler.

Example (relative paths are relative to the scene file)::

    [environment]
    file = "sky.exr"          # required; RGB equirectangular OpenEXR
    up = "z"                  # "z" (default) or "y"
    rotate = 0.0              # degrees about the map's up axis (default 0)

    [[mesh]]                  # any number of entries (none: only the environment is seen)
    file = "scene.glb"        # required; .ply, .obj, .glb, ... (every part of the file)
    albedo = [0.8, 0.8, 0.8]  # in [0, 1] (default 0.8 grey)
    # radiance = [0, 0, 0]    # >= 0; a positive radiance makes an emitting mesh (no albedo then)

    [camera]
    position = [0, -6, 2]     # required
    look_at = [0, 0, 0.5]     # required
    up = [0, 0, 1]            # default [0, 0, 1]
    fov = 40                  # required; vertical, degrees, in (0, 180)
    width = 64                # required; pixels
    height = 48               # required; pixels

    [sampler]                 # optional; every key has a default
    name = "affinity"         # env | cosine | mis | product | product-mis | mis-power | affinity
                              # (default affinity)
    base = "env"              # base sampler of affinity: env | cosine | mis | product | product-mis
                              # (default env, or mis when a mesh emits)
    rule = "efficient"        # acceptance rule of affinity: efficient | paper (default efficient)
    budget = "candidates"     # candidates | traced | predicted (default candidates)
    rays = 64                 # candidates per pixel (default 64)
    seed = 0                  # default 0

Emitting meshes: a map-only sampler (``env`` or ``product``, or ``affinity`` over either) never
draws the directions of an emitting mesh in front of a dark part of the map, so its estimate is
biased (exactly 0 under a black map). When a mesh emits, the default base is therefore the
one-sample mixture ``mis``, and rendering with an explicit ``name = "env"`` or ``base = "env"``
is refused (by :func:`~torch_affinity.gather_irradiance`).

Every field is checked; an error names the file and the field (``ValueError``, or
``FileNotFoundError`` for a missing referenced file). The file is parsed with :mod:`tomllib`
(data only, nothing is executed).
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .camera import PinholeCamera
from .envmap import EnvironmentMap
from .render import DEFAULT_ALBEDO
from .samplers import AffinitySampler
from .samplers.build import BASE_SAMPLERS, SAMPLERS, make
from .scene import Scene
from .validation import FLOAT32_MAX, MAX_RAYS, check_float, check_int, check_vector

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser as a package
    try:
        import tomli as tomllib
    except ModuleNotFoundError:
        tomllib = None

RULES = ("efficient", "paper")
BUDGETS = ("candidates", "traced", "predicted")

_REQUIRED = object()


@dataclass(frozen=True)
class SamplerSettings:
    """The ``[sampler]`` section.

    Attributes:
        name: ``env``, ``cosine``, ``mis``, ``product``, ``product-mis``, ``mis-power`` or ``affinity``.
        base: base sampler of ``affinity`` (``env``, ``cosine``, ``mis``, ``product`` or ``product-mis``).
        rule: acceptance rule of ``affinity`` (``efficient`` or ``paper``).
        budget: gather budget (``candidates``, ``traced`` or ``predicted``).
        rays: candidates per pixel (traced rays per pixel for ``traced``/``predicted``).
        seed: seed of the gather.
    """

    name: str = "affinity"
    base: str = "env"
    rule: str = "efficient"
    budget: str = "candidates"
    rays: int = 64
    seed: int = 0

    def build(self, env: EnvironmentMap):
        """The direction sampler for ``env`` (via :func:`torch_affinity.samplers.make`)."""
        if self.name == "affinity":
            return AffinitySampler(make(self.base, env), rule=self.rule)
        return make(self.name, env)


@dataclass
class SceneDescription:
    """A loaded scene file.

    Attributes:
        path: the scene file.
        env: the environment map.
        scene: the merged meshes (``None`` without ``[[mesh]]`` entries).
        albedo: (n_meshes, 3) float64 albedo per :attr:`Scene.mesh_ids` id (0 for emitting meshes).
        camera: the camera.
        sampler: the sampler settings.
        environment_file: resolved path of the map.
        mesh_files: resolved paths of the meshes, in file order.
        environment_up, environment_rotate: the map's orientation (``[environment]`` ``up`` and
            ``rotate``, degrees).
    """

    path: Path
    env: EnvironmentMap
    scene: Scene | None
    albedo: np.ndarray
    camera: PinholeCamera
    sampler: SamplerSettings
    environment_file: Path
    mesh_files: list[Path]
    environment_up: str = "z"
    environment_rotate: float = 0.0

    def settings(self, sampler: SamplerSettings | None = None) -> dict[str, str]:
        """Render settings as strings (for EXR header attributes), with ``sampler`` overriding the
        file's; ``base`` and ``rule`` only for the affinity sampler (no other sampler uses them)."""
        s = sampler or self.sampler
        c = self.camera
        out = {"scene": str(self.path), "environment": str(self.environment_file), "environment.up": self.environment_up,
               "environment.rotate": str(self.environment_rotate), "meshes": ", ".join(map(str, self.mesh_files))}
        used = asdict(s) if s.name == "affinity" else {k: v for k, v in asdict(s).items() if k not in ("base", "rule")}
        out.update({"sampler" if k == "name" else k: str(v) for k, v in used.items()})
        out.update({"camera.position": str(list(c.position)), "camera.look_at": str(list(c.look_at)), "camera.up": str(list(c.up)),
                    "camera.fov": str(c.fov_deg), "camera.size": f"{c.width}x{c.height}"})
        return out


class _Table:
    """One table of the file: rejects unknown keys; typed getters whose errors name ``section.key``."""

    def __init__(self, path: Path, name: str, data: object, allowed: tuple[str, ...]) -> None:
        self.path, self.name = path, name
        if not isinstance(data, dict):
            raise ValueError(f"{path}: {name} must be a table, got {_describe(data)}")
        unknown = sorted(set(data) - set(allowed))
        if unknown:
            raise ValueError(f"{path}: {name}: unknown key {unknown[0]!r} (allowed: {', '.join(allowed)})")
        self.data = data

    def error(self, key: str, problem: str) -> ValueError:
        return ValueError(f"{self.path}: {self.name}.{key} {problem}")

    def _get(self, key: str, default: object) -> object:
        if key in self.data:
            return self.data[key]
        if default is _REQUIRED:
            raise self.error(key, "is missing (required)")
        return default

    def string(self, key: str, choices: tuple[str, ...], default: object = _REQUIRED) -> str:
        value = self._get(key, default)
        if not isinstance(value, str) or value not in choices:
            raise self.error(key, f"must be one of {', '.join(map(repr, choices))}, got {value!r}")
        return value

    def field(self, key: str) -> str:
        return f"{self.path}: {self.name}.{key}"

    def number(self, key: str, default: object = _REQUIRED) -> float:
        return check_float(self.field(key), self._get(key, default))

    def integer(self, key: str, default: object = _REQUIRED, minimum: int | None = None, maximum: int | None = None) -> int:
        return check_int(self.field(key), self._get(key, default), minimum, maximum)

    def rgb(self, key: str, default: object, high: float | None = None) -> tuple[float, float, float]:
        value = self.vector(key, default)
        top = FLOAT32_MAX if high is None else high
        if min(value) < 0 or max(value) > top:
            limit = f"in [0, {high:g}]" if high is not None else f"non-negative and at most {top:.3g} (float32)"
            message = f"must be {limit}, got {list(value)}"
            raise self.error(key, message)
        return value

    def vector(self, key: str, default: object = _REQUIRED) -> tuple[float, float, float]:
        return check_vector(self.field(key), self._get(key, default))

    def file(self, key: str) -> Path:
        value = self._get(key, _REQUIRED)
        if not isinstance(value, str) or not value:
            raise self.error(key, f"must be a file name, got {_describe(value)}")
        resolved = self.path.parent / value
        if not resolved.is_file():
            raise FileNotFoundError(f"{self.path}: {self.name}.{key}: file not found: {resolved}")
        return resolved


def _describe(value: object) -> str:
    """A short description of a TOML value for error messages."""
    if isinstance(value, dict):
        return "a table"
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _load_toml(path: Path) -> dict:
    if tomllib is None:
        raise ValueError("reading scene files needs Python 3.11+ (tomllib) or the tomli package")
    if not path.is_file():
        raise FileNotFoundError(f"scene file not found: {path}")
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not a valid TOML file: {err}") from None


def _load_environment(path: Path, data: object) -> tuple[EnvironmentMap, Path, str, float]:
    t = _Table(path, "environment", data, ("file", "up", "rotate"))
    file, up, rotate = t.file("file"), t.string("up", ("z", "y"), "z"), t.number("rotate", 0.0)
    try:
        return EnvironmentMap.from_exr(file, up, rotate), file, up, float(rotate)
    except ValueError as err:
        raise ValueError(f"{path}: environment.file: {err}") from None


def _load_meshes(path: Path, data: object) -> tuple[Scene | None, np.ndarray, list[Path]]:
    """The ``[[mesh]]`` entries merged into one scene: (scene, (n_meshes, 3) albedo, files)."""
    if not isinstance(data, list) or not all(isinstance(m, dict) for m in data):
        raise ValueError(f"{path}: mesh must be an array of tables (write each entry as [[mesh]]), got {_describe(data)}")
    parts, albedo, radiance, files = [], [], [], []
    for i, entry in enumerate(data):
        t = _Table(path, f"mesh[{i}]", entry, ("file", "albedo", "radiance"))
        file = t.file("file")
        rad = t.rgb("radiance", (0.0, 0.0, 0.0))
        if max(rad) > 0 and "albedo" in entry:
            raise t.error("albedo", "is not allowed on an emitting mesh (radiance > 0): give albedo or radiance")
        alb = (0.0, 0.0, 0.0) if max(rad) > 0 else t.rgb("albedo", (DEFAULT_ALBEDO,) * 3, high=1.0)
        try:
            loaded = Scene.from_file(file, threads=1)
        except ValueError as err:
            raise ValueError(f"{path}: mesh[{i}].file: {err}") from None
        k = int(loaded.radiance.shape[0])  # parts of this file
        parts.append(loaded)
        albedo += [alb] * k
        radiance += [rad] * k
        files.append(file)
    if not parts:
        return None, np.zeros((0, 3)), files
    v_offsets = np.cumsum([0] + [len(p.vertices) for p in parts])
    id_offsets = np.cumsum([0] + [int(p.radiance.shape[0]) for p in parts])
    scene = Scene(
        np.concatenate([p.vertices for p in parts]),
        np.concatenate([p.faces + o for p, o in zip(parts, v_offsets)]),
        np.concatenate([p.mesh_ids + o for p, o in zip(parts, id_offsets)]),
        np.asarray(radiance, np.float32),
    )
    return scene, np.asarray(albedo, np.float64), files


def _load_camera(path: Path, data: object) -> PinholeCamera:
    t = _Table(path, "camera", data, ("position", "look_at", "up", "fov", "width", "height"))
    args = dict(
        position=t.vector("position"), look_at=t.vector("look_at"), up=t.vector("up", (0.0, 0.0, 1.0)),
        fov_deg=t.number("fov"), width=t.integer("width"), height=t.integer("height"),
    )
    try:
        return PinholeCamera(**args)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def _load_sampler(path: Path, data: object) -> SamplerSettings:
    t = _Table(path, "sampler", data, ("name", "base", "rule", "budget", "rays", "seed"))
    d = SamplerSettings()
    name, budget = t.string("name", SAMPLERS, d.name), t.string("budget", BUDGETS, d.budget)
    if name == "mis-power" and budget != "candidates":
        raise t.error("budget", f"{budget!r} needs a sampler with one ray per candidate; sampler.name 'mis-power' traces two (use 'mis')")
    if name != "affinity":
        for key in ("base", "rule"):
            if key in data:
                raise t.error(key, f"does not apply to sampler.name {name!r} (only to 'affinity')")
    return SamplerSettings(
        name=name, base=t.string("base", BASE_SAMPLERS, d.base),
        rule=t.string("rule", RULES, d.rule), budget=budget,
        rays=t.integer("rays", d.rays, minimum=1, maximum=MAX_RAYS), seed=t.integer("seed", d.seed, minimum=0, maximum=(1 << 63) - 1),
    )


def load_scene_file(path: str | os.PathLike) -> SceneDescription:
    """Read, validate and load a scene file (see the module docstring for the format).

    Sections are validated in file-independent order: ``environment``, ``camera``, ``sampler``,
    then ``mesh`` (the slow part: loading the meshes and building one Embree scene).

    Args:
        path: the ``.toml`` file.

    Returns:
        A :class:`SceneDescription`.

    Raises:
        FileNotFoundError: the scene file or a file it names does not exist (naming the field).
        ValueError: invalid TOML, an unknown section or key, a missing required field, a value of
            the wrong type or out of range, an unreadable map or mesh; each message names the
            file and the field.
    """
    path = Path(path)
    data = _load_toml(path)
    unknown = sorted(set(data) - {"environment", "mesh", "camera", "sampler"})
    if unknown:
        raise ValueError(f"{path}: unknown section {unknown[0]!r} (allowed: environment, mesh, camera, sampler)")
    for section in ("environment", "camera"):
        if section not in data:
            raise ValueError(f"{path}: section [{section}] is missing (required)")
    env, env_file, env_up, env_rotate = _load_environment(path, data["environment"])
    camera = _load_camera(path, data["camera"])
    sampler = _load_sampler(path, data.get("sampler", {}))
    scene, albedo, mesh_files = _load_meshes(path, data.get("mesh", []))
    if scene is not None and scene.emissive:
        given = data.get("sampler", {})
        if "base" not in given:  # (also for another sampler: render --sampler affinity then takes it)
            sampler = dataclasses.replace(sampler, base="mis")  # the env base alone misses the emitters' light
    return SceneDescription(path, env, scene, albedo, camera, sampler, env_file, mesh_files, env_up, env_rotate)


__all__ = ["BUDGETS", "RULES", "SAMPLERS", "SamplerSettings", "SceneDescription", "load_scene_file"]
