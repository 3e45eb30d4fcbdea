"""Guide-table CDF inversion of :mod:`torch_affinity.samplers.distribution`: the same bins as a
binary search, never a bin of zero width."""

from __future__ import annotations

import pytest
import torch

from torch_affinity.samplers.distribution import fit_guide, guide_table, invert_cdf

F64 = torch.float64
ONE_MINUS = 1.0 - 2.0**-53


def ragged_cdfs(rows: int = 6, bins: int = 37, seed: int = 0) -> torch.Tensor:
    """(rows, bins + 1) CDFs with zero-width bins, tiny bins and one dominant bin per row."""
    g = torch.Generator().manual_seed(seed)
    mass = torch.rand(rows, bins, generator=g, dtype=F64)
    mass[torch.rand(rows, bins, generator=g) < 0.3] = 0.0
    mass[:, 5] = 1e-12  # tiny but positive: must keep a bin of positive width
    mass[:, 9] = 1e3  # dominant: many neighbours share one guide cell
    cdf = torch.cat((torch.zeros(rows, 1, dtype=F64), torch.cumsum(mass, 1) / mass.sum(1, keepdim=True)), 1)
    cdf[:, -1] = 1.0
    return cdf


def probe_points(cdf: torch.Tensor, n: int = 4000) -> tuple[torch.Tensor, torch.Tensor]:
    """Uniform points plus every CDF value (bin edges exactly), their neighbours and 1 - 2^-53."""
    rows, width = cdf.shape
    g = torch.Generator().manual_seed(1)
    edges = cdf[:, :-1].reshape(-1)
    u = torch.cat((torch.rand(n, generator=g, dtype=F64), edges, torch.nextafter(edges, torch.ones_like(edges)), torch.tensor([0.0, ONE_MINUS], dtype=F64)))
    u = u.clamp(0.0, ONE_MINUS)
    row = torch.randint(0, rows, (len(u),), generator=g)
    row[n : n + len(edges)] = torch.arange(rows).repeat_interleave(width - 1)
    return u, row


def reference_bins(cdf: torch.Tensor, u: torch.Tensor, row: torch.Tensor) -> torch.Tensor:
    return torch.stack([torch.searchsorted(cdf[r], u[i : i + 1], right=True)[0] - 1 for i, r in enumerate(row.tolist())])


@pytest.mark.parametrize("target_steps", [0, 1, 3])
def test_guided_inversion_equals_binary_search(target_steps: int) -> None:
    cdf = ragged_cdfs()
    guide, buckets, steps = fit_guide(cdf, target_steps, max_buckets=256)
    u, row = probe_points(cdf)
    bins = cdf.shape[1] - 1
    got = invert_cdf(cdf.reshape(-1), guide.reshape(-1), u, row.to(torch.int32), bins, buckets, steps)
    assert got.dtype == torch.int32
    assert torch.equal(got.long(), reference_bins(cdf, u, row))
    # Never a bin of zero width; the tiny bin 5 is reachable.
    assert bool((cdf[row, got.long() + 1] > cdf[row, got.long()]).all())
    tiny = (cdf[:, 5] + cdf[:, 6]) / 2
    hit = invert_cdf(cdf.reshape(-1), guide.reshape(-1), tiny, torch.arange(cdf.shape[0], dtype=torch.int32), bins, buckets, steps)
    assert bool((hit == 5).all())


def test_too_few_steps_would_be_wrong() -> None:
    """The step count from :func:`fit_guide` is needed, not decorative."""
    cdf = ragged_cdfs()
    guide, buckets, steps = fit_guide(cdf, 1, max_buckets=cdf.shape[1] - 1)  # coarse: several steps
    assert steps >= 2
    u, row = probe_points(cdf)
    args = (cdf.reshape(-1), guide.reshape(-1), u, row.to(torch.int32), cdf.shape[1] - 1, buckets)
    assert not torch.equal(invert_cdf(*args, steps - 1).long(), reference_bins(cdf, u, row))


def test_guide_table_brackets_every_cell() -> None:
    cdf = ragged_cdfs(rows=2)
    guide = guide_table(cdf, 64)
    assert guide.shape == (2, 65) and guide.dtype == torch.int32
    assert bool((guide[:, 1:] >= guide[:, :-1]).all()) and int(guide.min()) >= 0 and int(guide.max()) <= cdf.shape[1] - 2
