"""Fused kernels: guide-table CDF inversion, compiled == eager, eager fallback, no recompiles."""

from __future__ import annotations

import pytest
import torch

import torch_affinity as ta
from torch_affinity import kernels
from torch_affinity.gather import _shifted_sums
from torch_affinity.kernels import MIN_COMPILED_SIZE, Kernel, fit_guide, guide_table, invert_cdf
from torch_affinity.scenes import sky_map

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


def sample_both_ways(monkeypatch, sampler, u, n):
    monkeypatch.setenv(kernels.COMPILE_VARIABLE, "0")
    eager = sampler.sample(u, n)
    monkeypatch.setenv(kernels.COMPILE_VARIABLE, "1")
    return eager, sampler.sample(u, n)


def test_environment_sampler_compiled_matches_eager(monkeypatch) -> None:
    env = ta.EnvironmentMap(sky_map(16), ta.rotation_to_world("y", 30.0))
    sampler = ta.EnvironmentSampler(env)
    N = MIN_COMPILED_SIZE
    g = torch.Generator().manual_seed(2)
    u = torch.rand(N, 2, generator=g, dtype=F64)
    n = torch.nn.functional.normalize(torch.randn(N, 3, generator=g, dtype=F64), dim=1)
    eager, compiled = sample_both_ways(monkeypatch, sampler, u, n)
    assert torch.equal(eager.pdf, compiled.pdf) and torch.equal(eager.Le, compiled.Le)  # same pixels
    torch.testing.assert_close(compiled.wi, eager.wi, rtol=0, atol=1e-13)
    torch.testing.assert_close(compiled.weight, eager.weight, rtol=1e-12, atol=0)
    assert float((compiled.wi.norm(dim=1) - 1).abs().max()) < 1e-12


def test_shifted_sums_compiled_matches_eager(monkeypatch) -> None:
    R, K = 8, MIN_COMPILED_SIZE // 8
    g = torch.Generator().manual_seed(3)
    values = torch.rand(3, R * K, generator=g).T.view(R, K, 1, 3)  # channel-major, like Le
    scale = torch.rand(R, K, 1, generator=g, dtype=F64)
    shift = torch.rand(R, 3, generator=g, dtype=F64)
    eager = _shifted_sums.fn(values, scale, shift)
    compiled = _shifted_sums(R * K, values, scale, shift)
    for a, b in zip(compiled, eager):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-9)


def test_gather_compiled_matches_eager(monkeypatch) -> None:
    from torch_affinity.scenes import sphere_shadow

    built = sphere_shadow(points_per_side=8)
    scene, sampler = built.scene(), ta.EnvironmentSampler(built.env)
    M = MIN_COMPILED_SIZE // 64
    monkeypatch.setenv(kernels.COMPILE_VARIABLE, "0")
    eager = ta.gather_irradiance(scene, built.positions, built.normals, sampler, M)
    monkeypatch.setenv(kernels.COMPILE_VARIABLE, "1")
    compiled = ta.gather_irradiance(scene, built.positions, built.normals, sampler, M)
    assert torch.equal(eager.traced, compiled.traced)
    torch.testing.assert_close(compiled.irradiance, eager.irradiance, rtol=1e-12, atol=0)
    torch.testing.assert_close(compiled.variance, eager.variance, rtol=1e-9, atol=0)


def test_disabled_by_environment_variable(monkeypatch) -> None:
    k = Kernel(lambda x: x * 2)
    monkeypatch.setattr(k, "compiled", lambda: pytest.fail("compiled although TORCH_AFFINITY_COMPILE=0"))
    monkeypatch.setenv(kernels.COMPILE_VARIABLE, "0")
    x = torch.arange(MIN_COMPILED_SIZE, dtype=F64)
    assert torch.equal(k(len(x), x), x * 2)


def test_small_batches_run_eagerly(monkeypatch) -> None:
    k = Kernel(lambda x: x + 1)
    monkeypatch.setattr(k, "compiled", lambda: pytest.fail("compiled a small batch"))
    x = torch.zeros(MIN_COMPILED_SIZE - 1)
    assert torch.equal(k(len(x), x), x + 1)


def test_compile_failure_falls_back_to_eager(monkeypatch) -> None:
    def broken(*args, **kwargs):
        raise RuntimeError("no C++ compiler")

    monkeypatch.setenv(kernels.COMPILE_VARIABLE, "1")
    monkeypatch.setattr(torch, "compile", broken)
    k = Kernel(lambda x: x - 1)
    x = torch.ones(MIN_COMPILED_SIZE)
    with pytest.warns(RuntimeWarning, match="no C\\+\\+ compiler"):
        assert torch.equal(k(len(x), x), x - 1)
    assert k.failed
    assert torch.equal(k(len(x), x), x - 1)  # stays eager, no second warning needed


def test_one_compilation_for_every_batch_size(monkeypatch) -> None:
    from torch._dynamo.utils import counters

    monkeypatch.setenv(kernels.COMPILE_VARIABLE, "1")
    k = Kernel(lambda x, s: (x * s[:, None]).sum(1))
    before = counters["stats"]["unique_graphs"]
    for R in (MIN_COMPILED_SIZE, MIN_COMPILED_SIZE + 17, 3 * MIN_COMPILED_SIZE):
        x, s = torch.rand(R, 3, dtype=F64), torch.rand(R, dtype=F64)
        torch.testing.assert_close(k(R, x, s), k.fn(x, s), rtol=1e-15, atol=0)
    assert counters["stats"]["unique_graphs"] - before == 1
    assert not k.failed
