"""Every check of user input, in one place: each error is a ``ValueError`` naming the field.

The command line, the scene-file and job-file loaders and the Python API all call these
functions, so a message is written once. ``name`` arguments are what the user wrote: an option
(``--rays``), a scene-file field (``scene.toml: sampler.rays``) or a Python argument (``rays``).
"""

from __future__ import annotations

import math
import numbers
import warnings

import numpy as np
import torch

MAX_RAYS = 1 << 24
"""Most candidates (or traced rays) one point may ask for: 16.7 M (minutes of tracing per point)."""

MAX_TOTAL_RAYS = 1 << 38
"""Most candidates one gather may ask for over all points (hours of tracing)."""

MAX_ROUND = 1 << 16
"""Largest round of the adaptive gather (candidates per point per round)."""

MAX_MAP_RESOLUTION = 1024
"""Largest number of rows of an affinity map level."""

MAX_MAP_LEVELS = 16
"""Most levels of the paper rule's pyramid."""

MAX_THREADS = 1024
"""Most ray-tracing threads."""

MAX_IMAGE_SIDE = 1 << 15
"""Largest camera width or height in pixels."""

MEMORY_LIMIT = 4 << 30
"""Bytes a render or a tile of the adaptive gather may allocate for its per-pixel and per-map records."""

IMAGE_BYTES_PER_PIXEL = 512
"""Estimated peak bytes per pixel of a render (primary rays, hits, Image records, EXR channels)."""

MAX_COORDINATE = 2.0**62
"""Largest magnitude of a shading-point or vertex coordinate. Embree's float32 intersection
tests multiply coordinate differences; beyond about sqrt(float32 max) = 1.8e19 those products
overflow, and the ray origin offset (a few ulps of the coordinate) stops meaning anything."""

MAX_RAY_EPSILON = 1.0
"""Largest absolute floor of the ray-origin offset (scene units)."""

MAX_EXPOSURE = 64.0
"""Largest magnitude of a preview exposure in stops (2^64 is far beyond any 8-bit preview)."""

FLOAT32_MAX = float(np.finfo(np.float32).max)

_warned: set[str] = set()


def warn_once(key: str, message: str) -> None:
    """Issue ``message`` as a :class:`UserWarning` the first time ``key`` is seen in this process."""
    if key not in _warned:
        _warned.add(key)
        warnings.warn(message, UserWarning, stacklevel=3)


# --------------------------------------------------------------------------------------------
# Scalars


def check_int(name: str, value: object, minimum: int | None = None, maximum: int | None = None, positive: bool = False) -> int:
    """An integer (not a bool, not a float) in ``[minimum, maximum]``; returns it as ``int``.

    ``positive``: a value below 1 is reported as "must be a positive integer" (``minimum`` is then 1).
    """
    if positive:
        minimum = 1
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (numbers.Integral,)):
        if isinstance(value, torch.Tensor) and value.ndim == 0 and not value.is_floating_point() and value.dtype != torch.bool:
            value = int(value)
        else:
            raise ValueError(f"{name} must be an integer, got {_describe(value)}")
    value = int(value)
    if positive and value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value}")
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be at least {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ValueError(f"{name} must be at most {maximum}, got {value}")
    return value


def check_float(
    name: str, value: object, low: float | None = None, high: float | None = None,
    low_open: bool = False, high_open: bool = False,
) -> float:
    """A finite real number in the given range (bounds closed unless ``*_open``); returns a ``float``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a finite number, got {_describe(value)}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value}")
    if low is not None and (value <= low if low_open else value < low):
        raise ValueError(f"{name} must be {'>' if low_open else '>='} {low:g}, got {value:g}")
    if high is not None and (value >= high if high_open else value > high):
        raise ValueError(f"{name} must be {'<' if high_open else '<='} {high:g}, got {value:g}")
    return value


def check_choice(name: str, value: object, choices: tuple[str, ...]) -> str:
    """One of ``choices``."""
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, choices))}, got {_describe(value)}")
    return value


def check_seed(value: object, name: str = "seed") -> int:
    """A seed: an integer in [0, 2^63)."""
    return check_int(name, value, 0, (1 << 63) - 1)


def check_threads(value: object, name: str = "threads") -> int | None:
    """``None`` (all cores) or a thread count in [1, :data:`MAX_THREADS`]."""
    return None if value is None else check_int(name, value, 1, MAX_THREADS)


def check_ray_epsilon(value: object, name: str = "ray_epsilon") -> float:
    """The absolute floor of the ray-origin offset: finite, in (0, :data:`MAX_RAY_EPSILON`]."""
    return check_float(name, value, 0.0, MAX_RAY_EPSILON, low_open=True)


def check_exposure(value: object, name: str = "exposure") -> float:
    """A preview exposure in stops, in [-:data:`MAX_EXPOSURE`, :data:`MAX_EXPOSURE`]."""
    return check_float(name, value, -MAX_EXPOSURE, MAX_EXPOSURE)


def check_rgb(name: str, value: object, high: float | None = None) -> tuple[float, float, float]:
    """Three finite non-negative numbers (at most ``high``), representable as float32."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 3:
        raise ValueError(f"{name} must be 3 numbers [r, g, b], got {_describe(value)}")
    out = tuple(check_float(f"{name}[{k}]", x, 0.0, FLOAT32_MAX if high is None else high) for k, x in enumerate(value))
    return out  # type: ignore[return-value]


def check_vector(name: str, value: object) -> tuple[float, float, float]:
    """Three finite numbers ``[x, y, z]`` (not bools) as a tuple of floats."""
    ok = isinstance(value, (list, tuple)) and len(value) == 3 and all(
        not isinstance(x, bool) and isinstance(x, numbers.Real) and math.isfinite(x) for x in value
    )
    if not ok:
        raise ValueError(f"{name} must be 3 finite numbers [x, y, z], got {_describe(value)}")
    return tuple(float(x) for x in value)  # type: ignore[return-value]


# --------------------------------------------------------------------------------------------
# Budgets


def check_rays(rays: object, n_points: int, name: str = "rays") -> int | torch.Tensor:
    """A budget: an int in [1, :data:`MAX_RAYS`] or a (P,) integer tensor of such values.

    Returns:
        The int, or a (P,) int64 tensor.
    """
    if isinstance(rays, (torch.Tensor, np.ndarray)) and np.ndim(rays) > 0:
        t = check_tensor(name, rays)
        if t.is_floating_point() or t.dtype == torch.bool or t.is_complex():
            raise ValueError(f"{name} must hold integers, got {t.dtype}")
        if t.shape != (n_points,):
            raise ValueError(f"{name} must be an int or a ({n_points},) tensor, one budget per point, got shape {tuple(t.shape)}")
        t = t.to(torch.int64)
        if n_points:
            lo, hi = int(t.min()), int(t.max())
            if lo < 1:
                raise ValueError(f"{name} must be at least 1 per point, got {lo} at point {int(torch.argmin(t))}")
            if hi > MAX_RAYS:
                raise ValueError(f"{name} must be at most {MAX_RAYS} per point, got {hi} at point {int(torch.argmax(t))}")
            if int(t.sum()) > MAX_TOTAL_RAYS:
                raise ValueError(f"{name} totals {int(t.sum())} candidates, more than the limit {MAX_TOTAL_RAYS}")
        return t
    value = check_int(name, rays, 1, MAX_RAYS)
    if value * n_points > MAX_TOTAL_RAYS:
        raise ValueError(f"{name} = {value} at {n_points} points is {value * n_points} candidates, more than the limit {MAX_TOTAL_RAYS}")
    return value


def check_max_candidates(value: object, name: str = "max_candidates") -> int | None:
    """``None`` (the default cap) or a cap in [1, :data:`MAX_RAYS`]."""
    return None if value is None else check_int(name, value, 1, MAX_RAYS)


def candidate_caps(goal: torch.Tensor, max_candidates: int | None) -> torch.Tensor:
    """(P,) int64 candidate caps of a traced budget: ``max_candidates`` (checked), or by default
    ``64 * goal`` (``goal``: (P,) int64), at most :data:`MAX_RAYS` like a cap given."""
    if max_candidates:
        return torch.full(goal.shape, max_candidates, dtype=torch.int64)
    return (64 * goal).clamp_max(MAX_RAYS)


# --------------------------------------------------------------------------------------------
# Tensors and points


def check_tensor(name: str, value: object) -> torch.Tensor:
    """A CPU tensor from a tensor or an array-like; refuses other devices, detaches gradients.

    NumPy arrays of non-native byte order are converted; object arrays are refused.
    """
    if isinstance(value, torch.Tensor):
        if value.device.type != "cpu":
            raise ValueError(f"{name} is on device {value.device}; torch_affinity runs on the CPU: pass {name}.cpu()")
        if value.requires_grad:
            warn_once("requires_grad", f"{name} requires grad; torch_affinity's estimates are not differentiable, it is detached")
            value = value.detach()
        return value
    try:
        array = np.asarray(value)
    except (ValueError, TypeError) as err:
        raise ValueError(f"{name} is not an array: {err}") from None
    if array.dtype == object or array.dtype.kind not in "biuf":
        raise ValueError(f"{name} must be a numeric array, got dtype {array.dtype}")
    if array.dtype.type is np.longdouble:  # (torch has no long double; the only float wider than double)
        raise ValueError(f"{name} has dtype {array.dtype}, which torch cannot hold: convert it to float64")
    if not array.dtype.isnative:
        array = array.astype(array.dtype.newbyteorder("="))
    # (ascontiguousarray makes a 0-d array 1-d: its shape would be misreported)
    return torch.from_numpy(np.ascontiguousarray(array).reshape(array.shape))


def check_points(positions: object, normals: object) -> tuple[torch.Tensor, torch.Tensor]:
    """Validate shading points; return (P, 3) float64 positions and unit normals.

    Raises:
        ValueError: wrong shapes or dtypes, non-finite values, a coordinate beyond
            :data:`MAX_COORDINATE`, or a zero normal, naming the first bad point. (A normal of
            any other length is a direction: one of 1e-200 or 1e200 is normalised exactly.)
    """
    positions, normals = check_tensor("positions", positions), check_tensor("normals", normals)
    for name, t in (("positions", positions), ("normals", normals)):
        if t.ndim != 2 or t.shape[1] != 3:
            raise ValueError(f"{name} must have shape (P, 3), got {tuple(t.shape)}")
        if not t.is_floating_point():
            raise ValueError(f"{name} must be floating point, got {t.dtype}")
    if positions.shape[0] != normals.shape[0]:
        raise ValueError(f"positions and normals differ in length: {positions.shape[0]} vs {normals.shape[0]}")
    positions, normals = positions.to(torch.float64), normals.to(torch.float64)
    for name, t in (("positions", positions), ("normals", normals)):  # (numpy: less call overhead)
        finite = np.isfinite(t.numpy())
        if not finite.all():
            i = int(np.flatnonzero(~finite.all(1))[0])
            raise ValueError(f"{name}[{i}] is not finite: {t[i].tolist()}")
    far = np.abs(positions.numpy()) > MAX_COORDINATE
    if far.any():
        i = int(np.flatnonzero(far.any(1))[0])
        raise ValueError(
            f"positions[{i}] = {positions[i].tolist()} is too far from the origin: coordinates beyond {MAX_COORDINATE:.3g} "
            "overflow Embree's float32 intersection tests and make the ray-origin offset meaningless; move the scene nearer the origin"
        )
    length = normals.norm(dim=1)
    odd = ~((length >= 1e-150) & (length <= 1e150))  # its square under- or overflowed (or it is zero)
    if odd.any():  # such a normal's direction, from the vector scaled by its largest component first
        largest = normals[odd].abs().amax(1)
        if not bool(largest.all()):
            i = int(torch.nonzero(odd)[int(torch.nonzero(largest == 0)[0])])
            raise ValueError(f"normals[{i}] has zero length: {normals[i].tolist()}")
        normals = normals.clone()
        normals[odd] /= largest[:, None]
        length[odd] = normals[odd].norm(dim=1)
    return positions, normals / length[:, None]


# --------------------------------------------------------------------------------------------
# Meshes


def check_mesh_arrays(vertices: object, faces: object) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float32 vertices and (F, 3) int32 faces, validated before any cast can wrap or overflow.

    Raises:
        ValueError: wrong shapes, no faces, non-finite vertices (naming the first), coordinates
            beyond :data:`MAX_COORDINATE`, non-integer faces or faces indexing outside the vertices.
    """
    v = check_tensor("mesh vertices", vertices).numpy()
    f = check_tensor("mesh faces", faces).numpy()
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"mesh needs vertices (V, 3) and faces (F, 3), got {v.shape} and {f.shape}")
    if len(f) == 0:
        raise ValueError("mesh is empty: it has no faces")
    if f.dtype.kind not in "iu":
        raise ValueError(f"mesh faces must be integers, got {f.dtype}")
    bad = ~np.isfinite(v.astype(np.float64)).all(1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"mesh has non-finite vertex coordinates: {int(bad.sum())} of {len(v)} vertices, the first is vertex {i} = {v[i].tolist()}")
    far = np.abs(v.astype(np.float64)).max(1) > MAX_COORDINATE
    if far.any():
        i = int(np.flatnonzero(far)[0])
        raise ValueError(f"mesh vertex {i} = {v[i].tolist()} is beyond {MAX_COORDINATE:.3g}: too far from the origin for float32 ray tracing")
    if int(f.min()) < 0 or int(f.max()) >= len(v):
        raise ValueError(f"mesh faces index vertices outside 0..{len(v) - 1} (found {int(f.min())}..{int(f.max())})")
    return np.ascontiguousarray(v, dtype=np.float32), np.ascontiguousarray(f, dtype=np.int32)


def check_mesh_radiance(radiance: object, n_meshes: int) -> np.ndarray:
    """(n_meshes, 3) float32 occluder radiance: finite, non-negative, representable as float32."""
    r = check_tensor("occluder radiance", radiance).numpy().astype(np.float64)
    if r.ndim == 1 and r.shape == (3,) and n_meshes == 1:
        r = r[None]
    if r.shape != (n_meshes, 3):
        raise ValueError(f"occluder radiance must have shape ({n_meshes}, 3), one RGB triple per mesh, got shape {r.shape}")
    if not (np.isfinite(r).all() and (r >= 0).all() and (r <= FLOAT32_MAX).all()):
        raise ValueError(f"occluder radiance must be finite, non-negative and at most {FLOAT32_MAX:.3g}, got {r.tolist()}")
    return r.astype(np.float32)


# --------------------------------------------------------------------------------------------
# Gather arguments


def covers_hemisphere(sampler: object) -> bool:
    """Whether ``sampler`` draws every direction of the sphere with positive density.

    An environment (or product) sampler only draws directions of the map's non-black pixels, so on a map with
    black pixels it alone misses the light of emitting meshes in front of them (a biased
    estimate; exactly 0 under a black map). A sampler of an unknown class is trusted to cover
    the sphere.
    """
    from .samplers import AffinitySampler, CosineSampler, EnvironmentSampler, MixtureSampler, PowerMISSampler, ProductSampler

    if isinstance(sampler, AffinitySampler):
        return covers_hemisphere(sampler.base)
    if isinstance(sampler, CosineSampler):
        return True
    if isinstance(sampler, EnvironmentSampler):
        return bool((sampler.pixel_pdf > 0).all())
    if isinstance(sampler, ProductSampler):  # positive wherever the map and the cosine are
        return bool((sampler.tables.pixel_ratio > 0).all())
    if isinstance(sampler, MixtureSampler):
        return (sampler.fraction > 0 and covers_hemisphere(sampler.a)) or (sampler.fraction < 1 and covers_hemisphere(sampler.b))
    if isinstance(sampler, PowerMISSampler):
        return covers_hemisphere(sampler.a) or covers_hemisphere(sampler.b)
    return True


def check_scene_and_sampler(scene: object, sampler: object) -> None:
    """Refuse a scene that is not a :class:`Scene`, a sampler that is not one, and a sampler that
    would be biased for the scene (emitting meshes and no hemisphere component)."""
    import sys

    from .envmap import EnvironmentMap
    from .scene import Scene

    trimesh = sys.modules.get("trimesh")  # (not imported: the scene cannot be one of its objects)
    if trimesh is not None and isinstance(scene, (trimesh.Trimesh, trimesh.Scene)):
        raise ValueError("scene must be a torch_affinity.Scene (or None), got a trimesh object: wrap it with Scene.from_trimesh(mesh)")
    if scene is not None and not isinstance(scene, Scene):
        raise ValueError(f"scene must be a torch_affinity.Scene or None, got {type(scene).__name__}")
    if isinstance(sampler, EnvironmentMap):
        raise ValueError("sampler must be a direction sampler, got an EnvironmentMap: pass EnvironmentSampler(env) (or MixtureSampler, AffinitySampler)")
    for attribute in ("sample", "dims", "rays_per_candidate"):
        if not hasattr(sampler, attribute):
            raise ValueError(f"sampler must be a direction sampler (with sample, dims, rays_per_candidate), got {type(sampler).__name__}")
    if scene is not None and scene.emissive and not covers_hemisphere(sampler):  # biased: refuse
        raise ValueError(
            "the scene has emitting meshes but the sampler draws only from the environment map, which has black pixels: "
            "it never draws the emitters in front of them (a biased estimate): use a one-sample mixture with the cosine sampler "
            "(sampler 'mis' or 'product-mis', or that base for affinity), "
            "'cosine' or 'mis-power'"
        )


def _describe(value: object) -> str:
    """A short description of a value for error messages."""
    if isinstance(value, dict):
        return "a table"
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


__all__ = [
    "MAX_COORDINATE", "MAX_EXPOSURE", "MAX_RAYS", "MAX_ROUND", "MEMORY_LIMIT", "check_choice", "check_exposure", "check_float",
    "check_int", "check_max_candidates", "check_mesh_arrays", "check_mesh_radiance", "check_points", "check_rays",
    "check_ray_epsilon", "check_rgb", "check_scene_and_sampler", "check_seed", "check_tensor", "check_threads", "check_vector",
    "covers_hemisphere", "warn_once",
]
