"""The native engine: fixed groups of points, each run through all of its rounds by one thread.

A worker thread takes runs of whole groups; the compiled loop
(:func:`~torch_affinity.native.kernels.run_groups`) goes through them group after group and round
after round without the GIL, returning to Python about every :data:`CALL_CANDIDATES` candidates.
Per round: one fused pass draws every active point's candidates and appends the kept rays
(:func:`~torch_affinity.native.kernels.draw_round`), Embree traces them from the same compiled
code (:mod:`~torch_affinity.native.embree`), one fused pass folds the answers into the moments
and the acceptance rule's state (:func:`~torch_affinity.native.kernels.update_round`). A point's
numbers, acceptance and sums depend on nothing but its own rays, so results are identical for
any group size and thread count; the arithmetic repeats the torch reference's
(``engine="torch"``), so both engines make the same decisions (see ``docs/design.md``, "Engines").
"""

from __future__ import annotations

import functools
import math
import os
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numba
import numpy as np
import torch

from ..affinity_map import cell_tables, level_a_min, level_heights, level_offsets
from ..envmap import EnvironmentMap
from ..samplers.affinity import SHARE_PILOT_SEED, AffinitySampler, EfficiencyRule, PaperRule, luminance_ratio
from ..samplers.base import DirectionSampler
from ..samplers.cosine import CosineSampler
from ..samplers.environment import EnvironmentSampler
from ..samplers.mixture import MixtureSampler
from ..samplers.product import ProductSampler
from ..scene import Scene, unoccludable
from ..sequences import ROULETTE_STREAM, HaltonSequence, stream_key
from ..validation import MEMORY_LIMIT
from . import embree as E
from . import kernels as K

DEFAULT_GROUP = 128
"""Most points per group (fewer when their maps would not stay in cache: :data:`CACHED_MAP_BYTES`)."""

CACHED_MAP_BYTES = 1 << 20
"""Most bytes of one group's maps, so that the cells its rounds touch stay in a core's caches
(16 points of the default map, of 64 kB each; 512 kB of L2 a core here): measured over groups
of 4 to 128 points, 16 was the fastest, a candidate's lookup and update costing about 20 ns
less than with the maps of 128 points (groups run back to back in the compiled loop: a group
costs no Python call)."""

MIN_GROUP = 8
"""Fewest points per group that :data:`CACHED_MAP_BYTES` leaves (bigger maps miss the cache anyway)."""

BUFFER_RAYS = 1 << 20
"""Most rays one round of one group may append (the ray buffer of a thread: about 100 MB)."""

MAP_BYTES_PER_THREAD = 1 << 28
"""Most bytes of affinity maps one thread holds (its group's maps); groups shrink for big maps."""

TASKS_PER_THREAD = 8
"""Fewest tasks (runs of whole groups) per worker thread: enough to even out groups of unequal cost."""

TASK_CANDIDATES = 1 << 20
"""Most candidates of a task (about 0.1 s): the last tasks of a big gather keep every thread busy."""

CPUS = os.cpu_count() or 1
"""The default worker threads (the CPU count, read once: the call costs about 20 us)."""

SERIAL_CANDIDATES = 1 << 13
"""Candidates (the sum of the budgets, or of the caps with a traced-ray budget) up to which a
gather runs on the calling thread: handing its tasks to the pool and waiting for them costs
0.2-1.5 ms here, more than a second thread saves on so little work (1024 points x 4 candidates:
1.69 against 1.86 ms on two threads; 16384 candidates are about even, 32768 faster on two)."""

CALL_CANDIDATES = 1 << 18
"""Candidates of one call of the compiled loop (about 20-50 ms): between calls a worker stops
when another failed or the caller pressed Ctrl-C, and reports progress."""

HALTON_TABLE = 1 << 16
"""Counters below this read the radical inverses from a table (the values HaltonSequence uses)."""


@functools.cache
def _halton_table(size: int) -> np.ndarray:
    """The first ``size`` Halton points in bases 2 and 3, (size, 2) float64 (computed once per size;
    the loop only reads it)."""
    return np.ascontiguousarray(HaltonSequence(2)._points(size)[:size].numpy())


@dataclass
class _Base:
    kind: int
    fraction: float
    env: EnvironmentMap
    sampler: EnvironmentSampler | ProductSampler | None  # its tables (None for the cosine sampler: it reads only the map)


@dataclass
class _Rule:
    kind: int
    round_size: int | None
    share: int  # points per share group (0: none)
    pilot: int  # pilot candidates per point (share="pilot"; 0: none)
    params: np.ndarray  # (7,) prior, tol, floor, cost, settle_after, savings_after (negative: never), min_savings
    heights: np.ndarray  # (levels,) int64
    offsets: np.ndarray  # (levels,) int64
    a_min: np.ndarray  # (levels,) float64
    row_terms: np.ndarray  # (levels, H) int64: level offset + cell row * 2h
    col_cells: np.ndarray  # (levels, W) int64
    nested: np.ndarray  # (levels,) bool


MAP_SAMPLERS = (EnvironmentSampler, ProductSampler)
"""The map techniques of the native loop (alone, or mixed with the cosine sampler)."""


def _base(sampler) -> _Base | None:
    """The native description of a base sampler, or None when the native loop cannot run it."""
    if type(sampler) in MAP_SAMPLERS:
        return _Base(K.ENV, 1.0, sampler.env, sampler)
    if type(sampler) is CosineSampler:
        return _Base(K.COSINE, 0.0, sampler.env, None)
    if type(sampler) is MixtureSampler and type(sampler.a) in MAP_SAMPLERS and type(sampler.b) is CosineSampler:
        if sampler.b.env is not sampler.a.env:
            return None
        return _Base(K.MIXTURE, sampler.fraction, sampler.a.env, sampler.a)
    return None


def _runs_rule(sampler, env: EnvironmentMap) -> bool:
    """Whether the native loop runs the acceptance of ``sampler`` (any base sampler: a = 1)."""
    if not isinstance(sampler, AffinitySampler):
        return True
    rule = sampler.rule
    paper = type(rule) is PaperRule and rule.rating is luminance_ratio
    return rule.env is env and (paper or type(rule) is EfficiencyRule)


def _rule(sampler, env: EnvironmentMap) -> _Rule | None:
    """The native description of the acceptance (a = 1 for a base sampler), or None."""
    if not _runs_rule(sampler, env):
        return None
    shape = (env.height, env.width)
    if not isinstance(sampler, AffinitySampler):
        return _described_rule((K.NO_RULE, None, 1, 1, 0.0, 0.0, 0.0, 0.0, -1.0, -1.0, 0.0, 0, 0, False), shape)
    rule = sampler.rule
    if type(rule) is PaperRule:
        return _described_rule((K.PAPER, sampler.round_size, rule.height, rule.levels, rule.prior, rule.tol, 0.0, 0.0, -1.0, -1.0, 0.0, 0, 0, False), shape)
    settle = -1.0 if rule.settle_after is None else float(rule.settle_after)
    savings = -1.0 if rule.savings_after is None else float(rule.savings_after)
    return _described_rule(
        (K.EFFICIENT, sampler.round_size, rule.height, 1, rule.prior, 0.0, rule.floor, rule.cost, settle, savings, rule.min_savings, rule.share, rule.pilot,
         rule.equal_area),
        shape,
    )


@functools.lru_cache(maxsize=64)
def _described_rule(key: tuple, shape: tuple[int, int]) -> _Rule:
    """:func:`_rule` of the rule ``key`` (kind, round size, height, levels, the 7 parameters,
    share, pilot, equal-area cells) on a map of ``shape``: built once (its cell tables cost about
    0.1 ms), then the same arrays, which the loop only reads."""
    kind, round_size, height, levels, *params, share, pilot, equal_area = key
    heights = level_heights(height, levels)
    a_min = level_a_min(heights, params[1]) if kind == K.PAPER else [1.0] * len(heights)
    offsets = np.array(level_offsets(heights), np.int64)
    rows, cols, nested = cell_tables(heights, shape, equal_area)
    return _Rule(
        kind, round_size, share, pilot, np.array(params, np.float64), np.array(heights, np.int64), offsets, np.array(a_min, np.float64),
        np.stack([o + r.numpy() * (2 * h) for o, r, h in zip(offsets, rows, heights)]), torch.stack(cols).numpy(), np.array(nested, np.bool_),
    )


def _product_arrays(sampler: ProductSampler | None, normals: torch.Tensor) -> tuple[np.ndarray, ...]:
    """The product tables as :func:`~torch_affinity.native.kernels.draw_round` takes them, after
    every point's normal bin (from the sampler itself: the same bins as the torch engine); Nones
    without a product sampler."""
    if sampler is None:  # None: the kernels are compiled without the product sampler's branches
        return (None,) * 15
    t = sampler.tables
    tables = (t.coarse_rows, t.coarse_cols, t.fine_rows, t.fine_cols)
    shape = np.array([t.bins, t.cell_rows, t.cell_cols, t.fine_rows.bins, t.fine_cols.bins, *(x.buckets for x in tables)], np.int64)
    arrays = [a for x in tables for a in (x.cdf, x.guide)] + [t.row_start, t.col_start, t.bin_total, t.pixel_cell, t.pixel_ratio]
    return (_private_copy(sampler.bin(normals), np.int64), shape, *(np.ascontiguousarray(a.numpy()) for a in arrays))


def work_sizes(group_size: int, points: int, most: int, round_size: int | None, pixels: int) -> tuple[int, int]:
    """Points per group and candidates per point per round.

    A round draws at most ``most`` candidates (any point's budget or cap) and, without a rule
    (``round_size`` None: rounds may be cut freely), about 16k rays per group; a group shrinks so
    that its maps (``pixels`` 32-byte cells a point) stay in cache (:data:`CACHED_MAP_BYTES`,
    down to :data:`MIN_GROUP` points), one round's rays fit the ray buffer (:data:`BUFFER_RAYS`)
    and its maps stay within :data:`MAP_BYTES_PER_THREAD`.

    Raises:
        ValueError: one point's map alone exceeds the memory limit.
    """
    map_bytes = 32 * pixels
    if map_bytes > MEMORY_LIMIT:
        raise ValueError(
            f"one point's affinity map needs about {map_bytes / 2**30:.1f} GiB, more than the limit of {MEMORY_LIMIT / 2**30:.0f} GiB: lower the resolution"
        )
    group = max(1, min(int(group_size), points, max(MIN_GROUP, CACHED_MAP_BYTES // map_bytes)))
    if round_size is None:
        round_size = free_round(group, most)
    round_size = max(1, min(round_size, most))
    group = max(1, min(group, BUFFER_RAYS // round_size, MAP_BYTES_PER_THREAD // map_bytes))
    return group, round_size


def free_round(group: int, most: int) -> int:
    """Candidates per point per round for a group whose points all run as the base sampler
    (no rule, or every point settled): about 16k rays a round, within the ray buffer."""
    return max(1, min(max(64, 16384 // group), most, BUFFER_RAYS // group))


def supports(sampler: DirectionSampler) -> bool:
    """Whether the native loop runs ``sampler``: environment, product, cosine and the one-sample
    mixtures of either map technique with the cosine sampler (map technique first, one map), bare or under an :class:`AffinitySampler` with either rule and
    the default rating. Other samplers run on the torch engine."""
    base = _base(sampler.base if isinstance(sampler, AffinitySampler) else sampler)
    return base is not None and _runs_rule(sampler, base.env)


_announced: set[tuple[bool, ...]] = set()
_announce_lock = threading.Lock()


def _announce_compilation(args: tuple) -> None:
    """Say on stderr when the compiled loop is about to be compiled for these arguments' types
    (the first gather of its kind on a machine: a first gather, a product sampler, shared
    learning; each is cached once compiled). Checked once per kind a process."""
    kind = tuple(a is None for a in args)  # what the compiled versions differ in
    with _announce_lock:
        if kind in _announced:
            return
        _announced.add(kind)
    try:
        types = tuple(numba.typeof(a) for a in args)
        cached = {tuple(key[0]) for key in K.run_groups._cache._cache_file._load_index()}
    except Exception:  # (Numba's cache index is not public: if it changes, no message)
        return
    if types not in cached:
        message = ("compiling the native engine for this kind of gather (first time on this machine, 20-30 s; cached for later runs; "
                   "`python -m torch_affinity warmup` compiles every kind at once)")
        print(f"torch_affinity: {message}", file=sys.stderr)


_NO_BATCH_F, _NO_BATCH_I = np.zeros((0, 11), np.float64), np.zeros((0, 5), np.int64)
"""The batch scratch of a gather that draws its samples one by one (``kernels.draw_round``'s
``bf``, ``bi``: no rows)."""

CACHE_LINE = 64
"""Bytes of a cache line (x86-64 and most ARM cores)."""


def _private(shape: int | tuple[int, ...], dtype: type) -> np.ndarray:
    """Zeros of ``shape`` and ``dtype`` in cache lines of their own: the array starts on a line
    and the rest of its last line is padding, so no other array (and no other thread's writes)
    shares a line with it. Where the allocator happened to put a per-point array used to decide
    a two-thread gather's time: 19.7 or 23.7 ms for the same work (window room, 1024 points,
    256 candidates; a copy of the origins placed elsewhere was the only difference), 18.3 ms with
    every array in lines of its own."""
    return _private_arrays((shape, dtype))[0]


def _private_arrays(*specs: tuple[int | tuple[int, ...], type]) -> list[np.ndarray]:
    """Zeros of every ``(shape, dtype)`` of ``specs``, each in cache lines of its own
    (:func:`_private`), carved from one allocation (a gather's dozen per-point arrays: one
    allocation and one address instead of a dozen, about 70 us less a gather)."""
    shapes = [(shape,) if isinstance(shape, int) else tuple(shape) for shape, _ in specs]
    sizes = [math.prod(shape) * np.dtype(dtype).itemsize for shape, (_, dtype) in zip(shapes, specs)]
    padded = [-(-max(n, 1) // CACHE_LINE) * CACHE_LINE for n in sizes]
    raw = np.zeros(sum(padded) + CACHE_LINE, np.uint8)  # (np.zeros: pages mapped on first write)
    start = -raw.ctypes.data % CACHE_LINE
    arrays = []
    for shape, (_, dtype), n, room in zip(shapes, specs, sizes, padded):
        arrays.append(raw[start:start + n].view(dtype).reshape(shape))
        start += room
    return arrays


def _private_copy(t: torch.Tensor, dtype: type) -> np.ndarray:
    """A copy of tensor ``t`` as ``dtype`` in cache lines of its own (:func:`_private`)."""
    out = _private(tuple(t.shape), dtype)
    out[...] = t.numpy()
    return out


class _Workspace:
    """Reusable group buffers (kept between gathers): maps cleared by an epoch bump, ray buffers,
    every array in cache lines of its own (:func:`_private`)."""

    def __init__(self, group: int, pixels: int, rays: int, share: int = 0) -> None:
        self.current = _private(group, np.float64)
        # Epoch 0 in every record: empty, since a slot's epoch is bumped to 1 or more before use
        # (and the pages of the zeros stay untouched until a record is written).
        self.cells = _private((group * pixels, 5), np.float64)
        self.stats = _private((group, K.STATS), np.float64)
        self.ray_slot = _private(rays, np.int64)
        self.ray_o = _private((rays, 3), np.float32)
        self.ray_d = _private((rays, 3), np.float32)
        self.ray_wi = _private((rays, 3), np.float64)
        self.ray_er = _private(rays, np.int64)
        self.ray_ec = _private(rays, np.int64)
        self.ray_w = _private(rays, np.float64)
        self.ray_bw = _private(rays, np.float64)
        self.ray_a = _private(rays, np.float64)
        self.ray_Le = _private((rays, 3), np.float32)
        self.hit = _private(rays, np.int32)
        self.batch_f = _private((K.BATCH, 11), np.float64)  # draw_batch's samples
        self.batch_i = _private((K.BATCH, 5), np.int64)
        self.rayhit = _private(K.RAY_WORDS, np.uint32)
        self.timespec = _private(2, np.int64)
        self.seconds = _private(3, np.float64)
        self.active = _private(group, np.bool_)
        self.pilot_stats = _private((group, K.STATS), np.float64)
        self.pilot_active = _private(group, np.bool_)
        self.counted = _private(group, np.int64)
        self.first_ray = _private(group, np.int64)
        self.traced_here = _private(group, np.int64)
        self.check = _private(group, np.int64)
        self.deferred = _private(group, np.bool_)
        groups = -(-group // share) if share else 1
        self.gcurrent = _private(groups, np.float64)
        self.gcells = _private((groups * pixels if share else 1, 5), np.float64)
        self.gtot = _private((groups, 2), np.float64)
        self.nbytes = sum(v.nbytes for v in vars(self).values() if isinstance(v, np.ndarray))


KEPT_WORKSPACE_BYTES = 1 << 26
"""Largest maps a kept workspace may hold (bigger ones are freed after their gather)."""

KEPT_WORKSPACES_TOTAL = 1 << 28
"""Most bytes of all kept workspaces together (about 2 MB a thread for the default map and a
round of 16 candidates: dozens of shapes); the least recently used shape goes first, so gathers
that alternate between several samplers (a benchmark) keep theirs (a new one costs about 0.2 ms
of page faults a gather here)."""

_free_workspaces: dict[tuple[int, int, int, int], list[_Workspace]] = {}
_kept_bytes = 0
_workspaces_lock = threading.Lock()


_pools: dict[int, ThreadPoolExecutor] = {}
_pools_lock = threading.Lock()


KEPT_POOLS = 4
"""Thread counts whose worker pools are kept (the oldest is let go beyond that)."""


def _pool(threads: int) -> ThreadPoolExecutor:
    """The worker threads of gathers on ``threads`` threads, started as tasks need them and kept
    (a pool started and joined per gather cost about 0.5 ms)."""
    with _pools_lock:
        pool = _pools.get(threads)
        if pool is None:
            while len(_pools) >= KEPT_POOLS:  # its threads end once their queued work is done
                _pools.pop(next(iter(_pools))).shutdown(wait=False)
            pool = _pools[threads] = ThreadPoolExecutor(threads, thread_name_prefix="torch_affinity")
        return pool


def _take_workspace(shape: tuple[int, int, int, int]) -> _Workspace:
    """A workspace of ``shape`` (group, pixels, rays, share): a free one kept from an earlier
    group or gather (its maps are emptied by the epoch bumps, and its pages are already mapped:
    a new one faults in about 2,000 pages of maps on first use), else a new one."""
    global _kept_bytes
    with _workspaces_lock:
        free = _free_workspaces.get(shape)
        if free:
            ws = free.pop()
            _kept_bytes -= ws.nbytes
            return ws
    return _Workspace(*shape)


def _give_back(shape: tuple[int, int, int, int], ws: _Workspace) -> None:
    """Keep ``ws`` for a later group or gather (maps of at most :data:`KEPT_WORKSPACE_BYTES`;
    the least recently returned shapes are let go beyond :data:`KEPT_WORKSPACES_TOTAL`)."""
    global _kept_bytes
    if ws.cells.nbytes + ws.gcells.nbytes > KEPT_WORKSPACE_BYTES:
        return
    with _workspaces_lock:
        kept = _free_workspaces.pop(shape, [])
        kept.append(ws)
        _free_workspaces[shape] = kept  # (re-inserted: the most recently used shape is last)
        _kept_bytes += ws.nbytes
        while _kept_bytes > KEPT_WORKSPACES_TOTAL and len(_free_workspaces) > 1:
            for old in _free_workspaces.pop(next(iter(_free_workspaces))):
                _kept_bytes -= old.nbytes


@dataclass
class NativeSums:
    """Per-point sums of the native loop, in the layout of ``gather._Moments`` (numpy views)."""

    count: np.ndarray  # (P,) int64 candidates
    shift: np.ndarray  # (P, 3) float64
    sum1: np.ndarray  # (P, 3) float64 sums of (value - shift)
    sum2: np.ndarray  # (P, 3) float64 sums of (value - shift)^2
    traced: np.ndarray  # (P,) int64
    pilot: np.ndarray | None = None  # (P,) int64 the share pilot's rays (counted in traced too), if any

    @classmethod
    def zeros(cls, P: int) -> NativeSums:
        """Empty sums of ``P`` points."""
        return cls(*_private_arrays((P, np.int64), ((P, 3), np.float64), ((P, 3), np.float64), ((P, 3), np.float64), (P, np.int64)))


def _with_pilot_rays(sums: NativeSums, pilot_traced: np.ndarray | None) -> NativeSums:
    """The sums with the pilot's traced rays counted in ``traced`` (they were traced for the gather)."""
    if pilot_traced is not None:
        sums.traced += pilot_traced
        sums.pilot = pilot_traced
    return sums


def run(
    scene: Scene | None,
    normals: torch.Tensor,
    origins: torch.Tensor,
    sampler: DirectionSampler,
    goal: torch.Tensor,
    limit: torch.Tensor,
    *,
    traced_budget: bool,
    seed: int,
    sequence: str,
    threads: int | None = None,
    group_size: int = DEFAULT_GROUP,
    progress=None,
    timings: dict[str, float] | None = None,
    share_weight: torch.Tensor | None = None,
    ids: torch.Tensor | None = None,
) -> NativeSums:
    """Run the round loop natively over all points.

    Args:
        scene: occluders or None.
        normals: (P, 3) float64 unit normals; origins: (P, 3) float32 offset ray origins.
        sampler: a sampler for which :func:`supports` is true.
        goal: (P,) int64 candidates per point, or traced rays with ``traced_budget``.
        limit: (P,) int64 candidate cap (``traced_budget`` only).
        traced_budget: stop at ``goal`` traced rays (the paper's ratio estimator).
        seed, sequence: as in :func:`~torch_affinity.gather_irradiance`.
        threads: worker threads (default: the CPU count; one for at most :data:`SERIAL_CANDIDATES`
            candidates); results do not depend on it.
        group_size: points per group; results do not depend on it.
        progress: optional callable receiving, after every call of the compiled loop (about
            :data:`CALL_CANDIDATES` candidates), the candidates it counted (the rays it traced
            with ``traced_budget``).
        timings: optional dict receiving the seconds spent in ``"draw"``, ``"trace"`` and
            ``"update"`` (summed over threads; for benchmarks).
        share_weight: (P,) float64 every point's weight of its share group's evidence (a rule
            with shared learning: groups then hold whole share groups).
        ids: (P,) int64 the ids keying each point's numbers (default its index).

    Returns:
        The per-point sums (:class:`NativeSums`).
    """
    base = _base(sampler.base if isinstance(sampler, AffinitySampler) else sampler)
    rule = _rule(sampler, base.env) if base is not None else None
    if base is None or rule is None:
        raise ValueError(f"the native engine cannot run {type(sampler).__name__}; use engine='torch'")
    P = int(normals.shape[0])
    # The per-point arrays the loop reads and writes, in cache lines of their own (_private).
    normals_np, origins_np, goal_np, limit_np, done, all_points, free = _private_arrays(
        ((P, 3), np.float64), ((P, 3), np.float32), (P, np.int64), (P, np.int64), (P, np.int64), (P, np.int64), (P, np.bool_)
    )
    for copy, t in ((normals_np, normals), (origins_np, origins), (goal_np, goal), (limit_np, limit)):
        copy[...] = t.numpy()
    all_points[:] = np.arange(P)
    sums = NativeSums.zeros(P)
    if P == 0:
        return sums

    env, H, W = base.env, base.env.height, base.env.width
    product = isinstance(base.sampler, ProductSampler)
    prod = _product_arrays(base.sampler if product else None, normals)
    if product:  # the environment tables are not read: empty
        marginal, conditional, pixel_pdf = (np.zeros(2) for _ in range(3))
        m_guide, c_guide = np.zeros(2, np.int32), np.zeros(2, np.int32)
        shape = np.array([H, W, 1, 1, 0, 0], np.int64)
    elif base.sampler is not None:
        dist = base.sampler.distribution
        marginal, m_guide, conditional, c_guide, pixel_pdf = (
            np.ascontiguousarray(t.numpy())
            for t in (dist.marginal, dist.marginal_guide, dist.conditional, dist.conditional_guide, base.sampler.pixel_pdf)
        )
        shape = np.array(dist.shape(), np.int64)
    else:  # the cosine sampler draws no pixel: empty tables, never read
        marginal, conditional, pixel_pdf = (np.zeros(2) for _ in range(3))
        m_guide, c_guide = np.zeros(2, np.int32), np.zeros(2, np.int32)
        shape = np.array([H, W, 1, 1, 0, 0], np.int64)
    # The map's row and column edges: where the samplers place directions, and how a direction's
    # pixel is found (``EnvironmentMap.pixel_index``).
    cos_edges, col_cos, col_sin = (np.ascontiguousarray(t.numpy()) for t in (env.cos_edges, env.col_cos, env.col_sin))
    R = np.ascontiguousarray(env.to_world.reshape(-1).numpy(), np.float64)
    rgb = np.ascontiguousarray(env._flat_rgb.numpy(), np.float32)
    seq_kind = {"halton": K.HALTON, "random": K.RANDOM}[sequence]
    stream = 0 if seq_kind == K.HALTON else 1

    def stream_keys(seed: int) -> np.ndarray:
        """The direction keys of dims 0 and 1, then the roulette's (``sequences.hash_uniform``)."""
        return np.array([stream_key(seed, stream, 0), stream_key(seed, stream, 1), stream_key(seed, ROULETTE_STREAM + 1, 0)], np.int64)

    keys = stream_keys(seed)
    caps = limit_np if traced_budget else goal_np  # every point's most candidates
    most = int(caps.max())
    halton_table = _halton_table(min(1 << max(most - 1, 63).bit_length(), HALTON_TABLE))  # a power of two: few sizes

    pixels = int((2 * rule.heights * rule.heights).sum())
    group, round_size = work_sizes(group_size, P, most, rule.round_size, pixels)
    share = rule.share
    if share:  # groups of whole share groups
        group = max(share, group // share * share)
    share_np = _private_copy(share_weight, np.float64) if share else np.zeros(1)
    # Rounds of a group whose points have all settled (the efficient rule): the base's.
    settled_round = max(round_size, free_round(group, most)) if rule.params[4] >= 0 else round_size
    # Points whose rays nothing can occlude settle before their first round (EfficiencyRule.settle_unoccludable).
    if isinstance(sampler, AffinitySampler) and isinstance(sampler.rule, EfficiencyRule) and sampler.rule.settles_unoccludable:
        free[:] = sampler.rule.free_to_settle(unoccludable(scene, origins, normals)).numpy()
        if free.all():  # no map is ever used: the base's groups (in the same rounds: the same sums)
            group = max(group, min(int(group_size), P, BUFFER_RAYS // settled_round))
    # A pilot (share="pilot"): every point's first pilot_k candidates of an independent stream,
    # traced before its group's rounds; they only fill the group's map (their sums are scratch).
    pilot_k = rule.pilot if share else 0
    if pilot_k:
        pilot_keys = stream_keys(seed ^ SHARE_PILOT_SEED)
        pilot_goal, pilot_done = _private(P, np.int64), _private(P, np.int64)
        pilot_goal[:] = pilot_k
        scratch = NativeSums.zeros(P)
    budget = K.TRACED if traced_budget else K.CANDIDATES

    if scene is None:
        emissive, face_radiance = False, np.zeros((1, 3), np.float32)
        scene_ptr, occluded8, intersect8 = 0, E.NO_PACKETS, E.NO_PACKETS
    else:
        emissive = scene.emissive
        face_radiance = np.ascontiguousarray(scene._face_radiance.numpy(), np.float32)
        embree = scene.native_embree()
        scene_ptr, occluded8, intersect8 = embree.scene, embree.occluded8, embree.intersect8
    timed = timings is not None
    clock = E.clock()
    lock = threading.Lock()
    buffer_round = max(settled_round, pilot_k)

    ws_shape = (group, pixels, group * buffer_round, share)
    ids_np = all_points if ids is None else _private_copy(ids, np.int64)  # (read-only, both)
    if pilot_k:
        pilot_args = (pilot_k, pilot_keys, pilot_goal, pilot_done, scratch.count, scratch.shift, scratch.sum1, scratch.sum2, scratch.traced)
    else:  # never read
        pilot_args = (0, keys, goal_np, done, sums.count, sums.shift, sums.sum1, sums.sum2, sums.traced)

    held: dict[int, _Workspace] = {}  # each worker thread's workspace, for all of its tasks
    announce = [True]  # the compile message is checked at the gather's first call (one kind a gather)
    # A large map's samples of the map technique are drawn in batches (kernels.draw_batch).
    batched = base.sampler is not None and H * W >= K.BATCH_PIXELS

    def run_points(begin: int, end: int) -> None:
        """Run the groups of points ``begin`` to ``end`` (whole groups) on this thread, in calls
        of the compiled loop of about :data:`CALL_CANDIDATES` candidates each, in the thread's
        workspace (the same for all of its tasks: its buffers stay in this core's cache)."""
        ws = held.get(threading.get_ident())
        if ws is None:
            ws = held[threading.get_ident()] = _take_workspace(ws_shape)
        ws.seconds[:] = 0.0
        # Without shared learning the kernels get Nones (compiled without its branches).
        shared = (share, share_np, ws.gcells, ws.gtot, ws.gcurrent) if share else (0, None, None, None, None)
        position, fresh, reported = begin, True, 0
        while position < end:
            if stop.is_set():  # another worker failed, or the caller was interrupted
                return
            args = (
                position, end, group, fresh, CALL_CANDIDATES, round_size, settled_round, all_points, ws.active, budget, goal_np, limit_np, done,
                normals_np, origins_np, ids_np, free, seq_kind, keys, halton_table, base.kind, base.fraction,
                marginal, m_guide, conditional, c_guide, cos_edges, pixel_pdf, shape, R, rgb, col_cos, col_sin,
                *prod,
                rule.kind, ws.current, ws.cells, ws.stats, rule.params, rule.heights, rule.offsets, rule.a_min, rule.row_terms, rule.col_cells, rule.nested,
                *shared,
                ws.ray_slot, ws.ray_o, ws.ray_d, ws.ray_wi, ws.ray_er, ws.ray_ec, ws.ray_w, ws.ray_bw, ws.ray_a, ws.ray_Le, ws.counted, ws.first_ray,
                not emissive, ws.batch_f if batched else _NO_BATCH_F, ws.batch_i if batched else _NO_BATCH_I,
                sums.count, sums.shift, sums.sum1, sums.sum2, sums.traced, ws.traced_here, ws.check, ws.deferred,
                *pilot_args, ws.pilot_stats, ws.pilot_active,
                emissive, face_radiance, scene_ptr, occluded8, intersect8, ws.hit, ws.rayhit, timed, clock, ws.timespec, ws.seconds,
            )
            if announce[0]:
                announce[0] = False
                _announce_compilation(args)
            code = K.run_groups(*args)
            if code == -1:
                raise RuntimeError("internal error: an acceptance probability is not in (0, 1]; please report it")
            if code == -2:
                raise ValueError("ratings must be finite and non-negative")
            position, fresh = code >> 1, not (code & 1)
            if progress is not None:
                total = int(sums.traced[begin:end].sum() if traced_budget else sums.count[begin:end].sum())
                progress(total - reported)
                reported = total
        if timings is not None:
            with lock:
                for key, seconds in zip(("draw", "trace", "update"), ws.seconds):
                    timings[key] = timings.get(key, 0.0) + float(seconds)

    threads = max(1, int(threads or CPUS))
    if int(caps.sum()) <= SERIAL_CANDIDATES:
        threads = 1  # (the same results: they do not depend on the threads)
    groups = -(-P // group)
    per_task = group * max(1, min(-(-groups // (TASKS_PER_THREAD * threads)), TASK_CANDIDATES // (group * most)))  # whole groups
    tasks = [(b, min(P, b + per_task)) for b in range(0, P, per_task)]
    stop = threading.Event()
    try:
        if threads == 1 or len(tasks) == 1:
            run_points(0, P)
        else:
            _run_tasks(_pool(threads), run_points, tasks, stop)
    finally:  # (no worker uses them any more)
        for ws in held.values():
            _give_back(ws_shape, ws)
    # The candidates counted but not traced: value 0, so d = -shift each (kernels.update_round).
    zeros = (sums.count - sums.traced).astype(np.float64)[:, None]
    sums.sum1 -= zeros * sums.shift
    sums.sum2 += zeros * (sums.shift * sums.shift)
    return _with_pilot_rays(sums, scratch.traced if pilot_k else None)


def _run_tasks(pool: ThreadPoolExecutor, run_points, tasks: list[tuple[int, int]], stop: threading.Event) -> None:
    """Run ``run_points(begin, end)`` of every task on ``pool`` and wait for all of them; on an
    error or Ctrl-C, tell the others to stop (``stop``) and wait for those already running (the
    arrays they write are the gather's) before raising it."""
    futures = [pool.submit(run_points, b, e) for b, e in tasks]
    try:
        for future in futures:
            future.result()
    except BaseException:  # an error or Ctrl-C: the workers stop at their next call
        stop.set()
        for future in futures:
            future.cancel()
        for future in futures:
            if not future.cancelled():
                try:
                    future.result()
                except BaseException:
                    pass
        raise
