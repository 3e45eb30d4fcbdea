"""Compile the native engine for every kind of gather ahead of use.

The compiled loop is specialised by what a gather carries (a product sampler's tables, shared
learning's maps): the first gather of each kind on a machine compiles its version, 20-30 s each,
and caches it for every later process (Numba's cache, beside the package). :func:`compile_all`
runs one tiny gather of every kind, so that no later gather, render or Dask worker waits: run it
once after installing, or while building a container image (``python -m torch_affinity
warmup``), so that the image carries the cache.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import torch

__all__ = ["KINDS", "compile_all"]

KINDS = (
    ("environment, cosine and mis samplers", dict(product=False, share="none")),
    ("the same with shared learning", dict(product=False, share="group")),
    ("product samplers", dict(product=True, share="none")),
    ("product samplers with shared learning", dict(product=True, share="group")),
)
"""The kinds of gather the compiled loop has a version for: (what, settings of :func:`_gather_of_kind`)."""


def _box():
    import trimesh

    from ..scene import Scene

    box = trimesh.creation.box((1.0, 1.0, 0.2))
    box.apply_translation((0.0, 0.0, 1.0))
    return Scene.from_trimesh(box)


def _gather_of_kind(product: bool, share: str) -> None:
    """One small gather of the kind: two points under a box, a map of 8 x 16 pixels (the map's
    size, the rule, the budget and the base's mixture with the cosine sampler are arguments of
    every version, not kinds of their own)."""
    from .. import AffinitySampler, EnvironmentMap, EnvironmentSampler, ProductSampler, gather_irradiance

    env = EnvironmentMap.constant(1.0, 8)
    base = ProductSampler(env) if product else EnvironmentSampler(env)
    positions = torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    normals = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    gather_irradiance(_box(), positions, normals, AffinitySampler(base, share=share), 16, seed=0, engine="native", progress=False)


def _ray_queries() -> None:
    """The camera's closest hits (``render``) and single queries of the native Embree scene."""
    import numpy as np

    embree = _box().native_embree()
    origins = np.zeros((2, 3), np.float32)
    directions = np.tile(np.float32([0.0, 0.0, 1.0]), (2, 1))
    embree.closest_hits(origins, directions)
    embree.query(origins, directions)


def compile_all(report: Callable[[str], None] | None = None) -> list[tuple[str, float]]:
    """Compile (or load from the cache) the native engine's version for every kind of gather.

    Args:
        report: called with a line for each kind as it is done (None: quiet).

    Returns:
        ``(what, seconds)`` of every kind of :data:`KINDS`, in order, then of the ray queries
        (a fraction of a second each once cached).
    """
    times = []
    steps = [(what, lambda settings=settings: _gather_of_kind(**settings)) for what, settings in KINDS]
    for what, step in [*steps, ("ray queries (render)", _ray_queries)]:
        start = time.perf_counter()
        step()
        times.append((what, time.perf_counter() - start))
        if report is not None:
            report(f"{what}: {times[-1][1]:.1f} s")
    return times
