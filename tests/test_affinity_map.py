"""The affinity map against a plain scalar reference (pure Python loops and dicts).

The reference below is written from docs/design.md (Affinity map) and the paper, not from the vectorized
code: a pyramid of lat-long levels, finest first, heights ``h, h // 2, ...`` (at least 1), widths
``2 h``; each pixel holds ``sum(r w)`` and ``sum(w)``; a query takes the first non-empty pixel,
finest first, ``a_t = min(1, (sum(r w) + prior) / (sum(w) + prior))``, rescales it to
``a_min + a_t (1 - a_min)`` with ``a_min = min(1, 1 / (tol h^2))`` of that level, gives 1 where no
level has data, and never returns less than ``MIN_AFFINITY``. Clearing a point empties all its
pixels; an update adds ``r w`` and ``w`` to the pixel of the direction at every level.
"""

from __future__ import annotations

import math

import pytest
import torch

import torch_affinity as ta
from torch_affinity.affinity_map import MIN_AFFINITY, AffinityMap, level_heights

TOL = 1e-12


pytestmark = pytest.mark.usefixtures("one_thread")  # tiny tensors; two threads spin-wait on a loaded machine


class ReferenceMap:
    """Scalar reference: one dict per slot, keyed by (level, row, col), values [sum_rw, sum_w]."""

    def __init__(self, n_slots: int, height: int, levels: int, tol: float, prior: float) -> None:
        self.heights = []
        h = height
        for _ in range(levels):
            self.heights.append(max(1, h))
            h //= 2
        self.tol, self.prior = tol, prior
        self.data: list[dict] = [{} for _ in range(n_slots)]

    def clear(self, slots) -> None:
        for s in slots:
            self.data[s] = {}

    @staticmethod
    def angles(d) -> tuple[float, float]:
        x, y, z = (float(c) for c in d)
        theta = math.acos(min(1.0, max(-1.0, z)))
        phi = math.atan2(y, x)
        if phi < 0:
            phi += 2 * math.pi
        if phi >= 2 * math.pi:
            phi = 0.0
        return theta, phi

    def pixel(self, level: int, d) -> tuple[int, int, int]:
        h = self.heights[level]
        theta, phi = self.angles(d)
        row = min(h - 1, max(0, int(theta * (h / math.pi))))
        col = min(2 * h - 1, max(0, int(phi * (2 * h / (2 * math.pi)))))
        return level, row, col

    def a_min(self, level: int) -> float:
        h = self.heights[level]
        if self.tol == 0:
            return 1.0
        return min(1.0, 1.0 / (self.tol * h * h))

    def affinity(self, slot: int, d) -> float:
        for level in range(len(self.heights)):
            key = self.pixel(level, d)
            if key in self.data[slot]:
                srw, sw = self.data[slot][key]
                a_t = min(1.0, (srw + self.prior) / (sw + self.prior))
                lo = self.a_min(level)
                return max(MIN_AFFINITY, lo + a_t * (1.0 - lo))
        return 1.0

    def update(self, slot: int, d, r: float, w: float) -> None:
        for level in range(len(self.heights)):
            cell = self.data[slot].setdefault(self.pixel(level, d), [0.0, 0.0])
            cell[0] += r * w
            cell[1] += w


def random_directions(n: int, gen: torch.Generator) -> torch.Tensor:
    d = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    return d / d.norm(dim=1, keepdim=True)


def query_both(amap: AffinityMap, ref: ReferenceMap, slots: torch.Tensor, wi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    got = amap.affinity(slots, wi)
    want = torch.tensor([ref.affinity(int(s), d.tolist()) for s, d in zip(slots, wi)], dtype=torch.float64)
    return got, want


def assert_agree(got: torch.Tensor, want: torch.Tensor, what: str) -> None:
    assert got.dtype == torch.float64
    assert bool(torch.isfinite(got).all()), what
    diff = (got - want).abs()
    worst = int(diff.argmax()) if diff.numel() else 0
    assert float(diff.max()) <= TOL, f"{what}: map {float(got[worst])!r} vs reference {float(want[worst])!r} at query {worst}"


def update_both(amap: AffinityMap, ref: ReferenceMap, slots, wi, r, w) -> None:
    amap.update(slots, wi, r, w)
    for s, d, ri, wi_ in zip(slots.tolist(), wi.tolist(), r.tolist(), w.tolist()):
        ref.update(s, d, ri, wi_)


CONFIGS = [
    # (n_slots, height, levels, tol, prior)
    (5, 8, 4, 1.0, 1.0),
    (7, 16, 5, 100.0, 0.5),
    (3, 16, 5, 0.3, 0.0),
    (4, 12, 6, 2.0, 3.0),  # a height that is not a power of two, more levels than halvings
    (2, 1, 1, 5.0, 1.0),
]


@pytest.mark.parametrize("n_slots,height,levels,tol,prior", CONFIGS)
def test_random_batches_match_the_scalar_reference(n_slots, height, levels, tol, prior) -> None:
    gen = torch.Generator().manual_seed(1000 * height + levels)
    amap = AffinityMap(n_slots, height, levels, tol=tol, prior=prior)
    ref = ReferenceMap(n_slots, height, levels, tol, prior)
    assert amap.heights == ref.heights
    for batch in range(6):
        if batch:
            cleared = torch.nonzero(torch.rand(n_slots, generator=gen) < 0.4).squeeze(1)
            amap.clear(cleared)
            ref.clear(cleared.tolist())
        for _ in range(3):  # a few rounds of updates per batch
            n = int(torch.randint(1, 60, (1,), generator=gen))
            slots = torch.randint(0, n_slots, (n,), generator=gen)
            wi = random_directions(n, gen)
            # Some directions repeat inside the batch (duplicate pixels) ...
            dup = torch.randint(0, n, (n // 3,), generator=gen)
            wi[: n // 3] = wi[dup]
            slots[: n // 3] = slots[dup]
            r = 2.0 * torch.rand(n, generator=gen, dtype=torch.float64)  # ratings in [0, 2): some above 1
            r[torch.rand(n, generator=gen) < 0.3] = 0.0
            w = 1.0 / (0.01 + 0.99 * torch.rand(n, generator=gen, dtype=torch.float64))
            update_both(amap, ref, slots, wi, r, w)
            # Queries: fresh directions (mostly answered by coarse levels or empty), the
            # updated directions in their own slots, and the same directions in random slots.
            qd = torch.cat((random_directions(150, gen), wi, wi))
            qs = torch.cat((torch.randint(0, n_slots, (150,), generator=gen), slots, torch.randint(0, n_slots, (n,), generator=gen)))
            got, want = query_both(amap, ref, qs, qd)
            assert_agree(got, want, f"batch {batch}")
            assert bool((got >= MIN_AFFINITY).all()) and bool((got <= 1.0).all())


def test_level_heights_and_a_min_per_level() -> None:
    assert level_heights(16, 5) == [16, 8, 4, 2, 1]
    assert level_heights(8, 4) == [8, 4, 2, 1]
    assert level_heights(4, 5) == [4, 2, 1, 1, 1]
    for tol in (0.0, 0.01, 0.25, 1.0, 3.0, 100.0, 1e12):
        amap = AffinityMap(1, 16, 5, tol=tol)
        want = [1.0 if tol == 0 else min(1.0, 1.0 / (tol * h * h)) for h in (16, 8, 4, 2, 1)]
        for got, w in zip(amap.a_min, want):
            assert abs(got - w) <= 1e-15 * w, (tol, amap.a_min, want)


@pytest.mark.parametrize("height,levels", [(8, 4), (16, 5)])
def test_zero_ratings_give_a_min_of_the_finest_non_empty_level(height: int, levels: int) -> None:
    """Prior 0 and ratings 0: a_t = 0, so a = a_min of the level that answered, for every level."""
    tol = 0.5
    amap = AffinityMap(1, height, levels, tol=tol, prior=0.0)
    ref = ReferenceMap(1, height, levels, tol, 0.0)
    slot = torch.zeros(1, dtype=torch.int64)
    # One traced ray at theta = 10 deg, phi = 10 deg; then query directions that share its pixel
    # only from level k on: the answer must come from level k.
    t, p = math.radians(10.0), math.radians(10.0)
    d0 = torch.tensor([[math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)]], dtype=torch.float64)
    amap.update(slot, d0, torch.zeros(1, dtype=torch.float64), torch.ones(1, dtype=torch.float64))
    ref.update(0, d0[0].tolist(), 0.0, 1.0)
    assert abs(float(amap.affinity(slot, d0)) - max(MIN_AFFINITY, min(1.0, 1 / (tol * height**2)))) <= TOL
    heights = level_heights(height, levels)
    gen = torch.Generator().manual_seed(height)
    queries = random_directions(2000, gen)
    got = amap.affinity(torch.zeros(2000, dtype=torch.int64), queries)
    seen_levels = set()
    for d, g in zip(queries.tolist(), got.tolist()):
        answer = None
        for k in range(levels):
            if ref.pixel(k, d) == ref.pixel(k, d0[0].tolist()):
                answer = k
                break
        if answer is None:
            assert g == 1.0  # empty at every level
        else:
            seen_levels.add(answer)
            h = heights[answer]
            assert abs(g - max(MIN_AFFINITY, min(1.0, 1 / (tol * h * h)))) <= TOL, (answer, g)
    assert len(seen_levels) >= levels - 1, seen_levels  # most levels answered some query


def test_empty_map_is_one_everywhere_and_finest_level_answers_first() -> None:
    amap = AffinityMap(2, 16, 5, tol=1.0, prior=1.0)
    gen = torch.Generator().manual_seed(3)
    wi = random_directions(500, gen)
    slots = torch.randint(0, 2, (500,), generator=gen)
    assert torch.equal(amap.affinity(slots, wi), torch.ones(500, dtype=torch.float64))
    # A coarse-level value (rating 0, weight 1) and then a fine-level value (rating 1) at the
    # same fine pixel: the fine one wins for that pixel, the coarse one elsewhere.
    d = torch.tensor([[0.3, 0.2, 0.9]], dtype=torch.float64)
    d = d / d.norm()
    s = torch.zeros(1, dtype=torch.int64)
    amap.update(s, d, torch.zeros(1, dtype=torch.float64), torch.ones(1, dtype=torch.float64))
    ref = ReferenceMap(2, 16, 5, 1.0, 1.0)
    ref.update(0, d[0].tolist(), 0.0, 1.0)
    a_fine = float(amap.affinity(s, d))
    h = 16
    lo = 1 / (h * h)
    assert abs(a_fine - (lo + 0.5 * (1 - lo))) <= TOL  # a_t = (0 + 1) / (1 + 1)
    got, want = query_both(amap, ref, slots, wi)
    assert_agree(got, want, "one update")
    # The other slot is untouched.
    other = torch.ones(500, dtype=torch.int64)
    assert torch.equal(amap.affinity(other, wi), torch.ones(500, dtype=torch.float64))


def test_ratings_above_one_clamp_a_t_to_one() -> None:
    for tol in (1.0, 100.0):
        amap = AffinityMap(1, 8, 4, tol=tol, prior=0.5)
        s = torch.zeros(10, dtype=torch.int64)
        gen = torch.Generator().manual_seed(4)
        wi = random_directions(10, gen)
        amap.update(s, wi, torch.full((10,), 5.0, dtype=torch.float64), torch.full((10,), 3.0, dtype=torch.float64))
        assert torch.equal(amap.affinity(s, wi), torch.ones(10, dtype=torch.float64))


def test_prior_is_an_average_of_one_with_weight_prior() -> None:
    d = torch.tensor([[0.0, 0.6, 0.8]], dtype=torch.float64)
    s = torch.zeros(1, dtype=torch.int64)
    for prior in (0.0, 0.5, 1.0, 4.0):
        amap = AffinityMap(1, 16, 5, tol=2.0, prior=prior)
        r = torch.tensor([0.2, 0.0, 0.7], dtype=torch.float64)
        w = torch.tensor([1.0, 2.5, 4.0], dtype=torch.float64)
        amap.update(s.expand(3), d.expand(3, 3), r, w)
        a_t = min(1.0, (float((r * w).sum()) + prior) / (float(w.sum()) + prior))
        lo = 1.0 / (2.0 * 16 * 16)
        assert abs(float(amap.affinity(s, d)) - (lo + a_t * (1 - lo))) <= TOL, prior


def test_clear_empties_only_the_given_slots_and_restarts_from_zero() -> None:
    n_slots = 6
    amap = AffinityMap(n_slots, 8, 4, tol=1.0, prior=1.0)
    ref = ReferenceMap(n_slots, 8, 4, 1.0, 1.0)
    gen = torch.Generator().manual_seed(5)
    wi = random_directions(40, gen)
    slots = torch.arange(40) % n_slots
    r = torch.rand(40, generator=gen, dtype=torch.float64) * 0.5
    w = torch.full((40,), 2.0, dtype=torch.float64)
    update_both(amap, ref, slots, wi, r, w)
    before = amap.affinity(slots, wi)
    assert bool((before < 1.0).all())  # every slot has data at its own directions
    cleared = torch.tensor([1, 4])
    amap.clear(cleared)
    ref.clear(cleared.tolist())
    after = amap.affinity(slots, wi)
    was_cleared = (slots == 1) | (slots == 4)
    assert torch.equal(after[was_cleared], torch.ones(int(was_cleared.sum()), dtype=torch.float64))
    assert torch.equal(after[~was_cleared], before[~was_cleared])
    # A cleared pixel updated again starts from zero sums: one ray (r, w) gives (r w + p) / (w + p).
    d = wi[1:2]
    s = slots[1:2]
    amap.update(s, d, torch.tensor([0.3], dtype=torch.float64), torch.tensor([2.0], dtype=torch.float64))
    ref.update(int(s), d[0].tolist(), 0.3, 2.0)
    lo = 1.0 / 64.0
    assert abs(float(amap.affinity(s, d)) - (lo + (0.6 + 1.0) / (2.0 + 1.0) * (1 - lo))) <= TOL
    pix = amap.pixels(s, d)[:, 0]
    assert torch.equal(amap.sum_rw[pix], torch.full((4,), 0.6, dtype=torch.float64))
    assert torch.equal(amap.sum_w[pix], torch.full((4,), 2.0, dtype=torch.float64))
    got, want = query_both(amap, ref, slots, wi)
    assert_agree(got, want, "after clear")
    # clear() without arguments empties every slot.
    amap.clear()
    assert torch.equal(amap.affinity(slots, wi), torch.ones(40, dtype=torch.float64))


def test_slots_do_not_interfere() -> None:
    """The same directions in different slots with different ratings give independent answers."""
    n_slots = 4
    amap = AffinityMap(n_slots, 16, 5, tol=1.0, prior=1.0)
    gen = torch.Generator().manual_seed(6)
    wi = random_directions(30, gen)
    for s in range(n_slots):
        slots = torch.full((30,), s, dtype=torch.int64)
        amap.update(slots, wi, torch.full((30,), 0.25 * s, dtype=torch.float64), torch.ones(30, dtype=torch.float64))
    solo = []
    for s in range(n_slots):
        m = AffinityMap(1, 16, 5, tol=1.0, prior=1.0)
        z = torch.zeros(30, dtype=torch.int64)
        m.update(z, wi, torch.full((30,), 0.25 * s, dtype=torch.float64), torch.ones(30, dtype=torch.float64))
        solo.append(m.affinity(z, wi))
        got = amap.affinity(torch.full((30,), s, dtype=torch.int64), wi)
        assert torch.allclose(got, solo[-1], rtol=0, atol=TOL)
    assert not torch.allclose(solo[0], solo[3])


def test_duplicate_pixels_in_one_batch_accumulate() -> None:
    """index_add semantics: a batch with the same pixel k times equals k sequential updates."""
    d = torch.tensor([[0.1, -0.2, 0.97]], dtype=torch.float64)
    d = d / d.norm()
    s = torch.zeros(1, dtype=torch.int64)
    r = torch.tensor([0.0, 1.0, 0.5, 3.0, 0.25], dtype=torch.float64)
    w = torch.tensor([1.0, 2.0, 8.0, 1.5, 4.0], dtype=torch.float64)
    batched = AffinityMap(1, 8, 4, tol=1.0, prior=1.0)
    batched.update(s.expand(5), d.expand(5, 3), r, w)
    sequential = AffinityMap(1, 8, 4, tol=1.0, prior=1.0)
    for k in range(5):
        sequential.update(s, d, r[k : k + 1], w[k : k + 1])
    assert abs(float(batched.affinity(s, d)) - float(sequential.affinity(s, d))) <= TOL
    pix = batched.pixels(s, d)[:, 0]
    assert torch.allclose(batched.sum_rw[pix], torch.full((4,), float((r * w).sum()), dtype=torch.float64), rtol=1e-15, atol=0)
    assert torch.allclose(batched.sum_w[pix], torch.full((4,), float(w.sum()), dtype=torch.float64), rtol=1e-15, atol=0)
    # And in the middle of other pixels and slots (mixed batch vs reference).
    amap = AffinityMap(3, 8, 4, tol=1.0, prior=1.0)
    ref = ReferenceMap(3, 8, 4, 1.0, 1.0)
    gen = torch.Generator().manual_seed(7)
    base = random_directions(5, gen)
    idx = torch.randint(0, 5, (64,), generator=gen)
    wi, slots = base[idx], torch.randint(0, 3, (64,), generator=gen)
    rr = torch.rand(64, generator=gen, dtype=torch.float64)
    ww = 1 + torch.rand(64, generator=gen, dtype=torch.float64)
    update_both(amap, ref, slots, wi, rr, ww)
    got, want = query_both(amap, ref, slots, wi)
    assert_agree(got, want, "duplicates")


def test_tol_zero_never_rejects() -> None:
    amap = AffinityMap(3, 16, 5, tol=0.0, prior=0.0)
    gen = torch.Generator().manual_seed(8)
    wi = random_directions(300, gen)
    slots = torch.randint(0, 3, (300,), generator=gen)
    amap.update(slots, wi, torch.zeros(300, dtype=torch.float64), torch.full((300,), 7.0, dtype=torch.float64))
    q = random_directions(1000, gen)
    assert torch.equal(amap.affinity(torch.randint(0, 3, (1000,), generator=gen), q), torch.ones(1000, dtype=torch.float64))


def test_min_affinity_floor() -> None:
    """tol so large that a_min < MIN_AFFINITY, ratings 0, prior 0: the floor is returned exactly."""
    assert 0 < MIN_AFFINITY <= 1e-6
    amap = AffinityMap(2, 16, 5, tol=1e12, prior=0.0)
    gen = torch.Generator().manual_seed(9)
    wi = random_directions(100, gen)
    slots = torch.randint(0, 2, (100,), generator=gen)
    amap.update(slots, wi, torch.zeros(100, dtype=torch.float64), torch.ones(100, dtype=torch.float64))
    a = amap.affinity(slots, wi)
    assert torch.equal(a, torch.full((100,), MIN_AFFINITY, dtype=torch.float64))
    # Huge weights (1 / MIN_AFFINITY) with tiny ratings stay finite and at the floor.
    amap.update(slots, wi, torch.full((100,), 1e-300, dtype=torch.float64), torch.full((100,), 1 / MIN_AFFINITY, dtype=torch.float64))
    assert torch.equal(amap.affinity(slots, wi), torch.full((100,), MIN_AFFINITY, dtype=torch.float64))


def test_pole_and_seam_directions_match_the_reference() -> None:
    dirs = torch.tensor(
        [
            [0.0, 0.0, 1.0],  # north pole: theta 0
            [0.0, 0.0, -1.0],  # south pole: theta pi, last row
            [1.0, 0.0, 0.0],  # phi 0
            [1.0, -1e-17, 0.0],  # phi rounds to 2 pi: wraps to column 0
            [-1.0, 0.0, 0.0],  # phi pi
            [-1.0, -1e-12, 0.0],  # phi just above pi
            [0.6, -0.8, 1e-9],
        ],
        dtype=torch.float64,
    )
    dirs = dirs / dirs.norm(dim=1, keepdim=True)
    n = len(dirs)
    for height, levels in ((8, 4), (16, 5)):
        amap = AffinityMap(n, height, levels, tol=1.0, prior=1.0)
        ref = ReferenceMap(n, height, levels, 1.0, 1.0)
        slots = torch.arange(n)
        r = torch.linspace(0.0, 0.9, n, dtype=torch.float64)
        update_both(amap, ref, slots, dirs, r, torch.full((n,), 2.0, dtype=torch.float64))
        got, want = query_both(amap, ref, slots, dirs)
        assert_agree(got, want, f"poles and seam, height {height}")
        pix = amap.pixels(slots, dirs)
        assert bool((pix >= 0).all()) and bool((pix < amap.n_slots * amap.pixels_per_slot).all())


def test_precomputed_pixels_give_the_same_answers() -> None:
    amap = AffinityMap(3, 16, 5, tol=1.0, prior=1.0)
    gen = torch.Generator().manual_seed(10)
    wi = random_directions(80, gen)
    slots = torch.randint(0, 3, (80,), generator=gen)
    r = torch.rand(80, generator=gen, dtype=torch.float64)
    pix = amap.pixels(slots, wi)
    amap.update(slots, wi, r, torch.ones(80, dtype=torch.float64), pixels=pix)
    assert torch.equal(amap.affinity(slots, wi, pixels=pix), amap.affinity(slots, wi))


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(tol=-1.0),
        dict(tol=float("nan")),
        dict(tol=float("inf")),
        dict(prior=-0.5),
        dict(prior=float("nan")),
        dict(height=0),
        dict(levels=0),
    ],
)
def test_bad_parameters_are_rejected(kwargs) -> None:
    args = dict(n_slots=1, height=8, levels=3, tol=1.0, prior=1.0)
    args.update(kwargs)
    with pytest.raises(ValueError):
        AffinityMap(**args)


def test_extra_channels_accumulate_and_clear_with_the_map() -> None:
    """Extra channels follow the same pixels, sums and epoch clearing as ``sum(w)``."""
    g = torch.Generator().manual_seed(17)
    m = AffinityMap(3, height=4, levels=2, tol=1.0, prior=0.0, extra_channels=2)
    wi = torch.nn.functional.normalize(torch.randn(50, 3, generator=g, dtype=torch.float64), dim=1)
    slots = torch.randint(0, 3, (50,), generator=g)
    w = 1.0 + torch.rand(50, generator=g, dtype=torch.float64)
    extra = torch.stack((2.0 * w, -w))
    m.update(slots, wi, torch.zeros(50, dtype=torch.float64), w, extra=extra)
    torch.testing.assert_close(m.extra[0], 2.0 * m.sum_w, rtol=1e-12, atol=0)
    torch.testing.assert_close(m.extra[1], -m.sum_w, rtol=1e-12, atol=0)
    m.clear(torch.tensor([1]))
    m.update(slots, wi, torch.zeros(50, dtype=torch.float64), w, extra=extra)  # slot 1 restarts from zero
    torch.testing.assert_close(m.extra[0], 2.0 * m.sum_w, rtol=1e-12, atol=0)


def test_equal_area_rows_are_unions_of_pixel_rows_of_nearly_equal_solid_angle() -> None:
    """Each pixel row goes to the equal-area row holding its centre: the rows are monotone, every
    cell row is used, and its solid angle is within one pixel row of the ideal 4 pi / h."""
    from torch_affinity.affinity_map import cell_tables

    H, W, h = 256, 512, 16
    rows, cols, nested = cell_tables([h], (H, W), equal_area=True)
    r = rows[0]
    assert nested == [True] and torch.equal(cols[0], torch.arange(W) * (2 * h) // W)
    assert bool((r[1:] >= r[:-1]).all()) and torch.equal(torch.unique(r), torch.arange(h))
    edges = torch.cos(torch.arange(H + 1, dtype=torch.float64) * (math.pi / H))
    omega = torch.zeros(h, dtype=torch.float64).index_add_(0, r, (edges[:-1] - edges[1:]) * 2 * math.pi)
    widest_pixel_row = float(((edges[:-1] - edges[1:]) * 2 * math.pi).max())
    assert bool(((omega - 4 * math.pi / h).abs() <= widest_pixel_row).all())


def test_equal_area_cells_unbiased_and_checked() -> None:
    """The efficient rule on equal-area cells: unbiased on the sphere-cap closed form; a map whose
    width is no multiple of 2 x resolution is refused with a clear message."""
    import trimesh

    from conftest import up_points
    from torch_affinity.testing import assert_unbiased, detectable_relative_bias

    env = ta.EnvironmentMap.constant(1.0, 16)
    sphere = trimesh.creation.icosphere(subdivisions=6, radius=1.0)
    sphere.apply_translation([0.0, 0.0, 1.25])
    pos, nrm = up_points(512)
    for base in (ta.EnvironmentSampler(env), ta.CosineSampler(env)):
        r = ta.gather_irradiance(
            ta.Scene.from_trimesh(sphere), pos, nrm, ta.AffinitySampler(base, cells="equal-area", resolution=8, prior=1.0), 128, seed=4
        )
        exact = math.pi * (1 - (1.0 / 1.25) ** 2)
        assert detectable_relative_bias(r.irradiance[:, 0], exact) < 0.01
        assert_unbiased(r.irradiance, exact, z_max=4.0, what=f"equal-area cells, {type(base).__name__}")
    with pytest.raises(ValueError, match="multiple of 2 x resolution"):
        ta.AffinitySampler(ta.EnvironmentSampler(ta.EnvironmentMap.constant(1.0, 8, 24)), cells="equal-area", resolution=8)
