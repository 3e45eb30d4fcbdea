"""The 'predicted' budget: a traced-ray target that stays exactly unbiased."""

from __future__ import annotations

import math

import pytest
import torch
import trimesh

import torch_affinity as ta
from torch_affinity.testing import assert_unbiased


def test_predicted_budget_is_unbiased_and_hits_its_target() -> None:
    R, d = 1.0, 1.2  # a big occluder: most candidates of an env sampler are rejected
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=R)
    sphere.apply_translation([0.0, 0.0, d])
    scene = ta.Scene.from_trimesh(sphere)
    env = ta.EnvironmentMap.constant(1.0, 32)
    P, N = 600, 24
    pos = torch.zeros(P, 3)
    nrm = torch.tensor([[0.0, 0.0, 1.0]]).expand(P, 3)
    sampler = ta.AffinitySampler(ta.EnvironmentSampler(env), round_size=8)
    r = ta.gather_irradiance(scene, pos, nrm, sampler, N, budget="predicted", seed=3)
    assert_unbiased(r.irradiance, math.pi * (1 - (R / d) ** 2), z_max=4.0, what="predicted budget")
    assert bool((r.candidates > N).all())  # the budget grew to make up for rejection
    mean_traced = r.traced.double().mean().item()
    assert 0.6 * N < mean_traced < 1.6 * N, mean_traced


@pytest.mark.parametrize("engine", ["native", "torch"])
def test_a_share_pilots_rays_are_not_counted_in_the_predicted_rate(engine: str) -> None:
    # Under a constant map half of an environment sampler's candidates fall below the horizon
    # (counted, not traced): 64 traced rays take about 128 candidates, with or without a share
    # pilot, whose 16 rays a point are traced on top (before, they entered the rate: 104
    # candidates and 60 of their own rays).
    env = ta.EnvironmentMap.constant(1.0, 16)
    P = 256
    pos, nrm = torch.zeros(P, 3), torch.tensor([[0.0, 0.0, 1.0]]).expand(P, 3)
    for share in ("none", "pilot"):
        r = ta.gather_irradiance(None, pos, nrm, ta.AffinitySampler(ta.EnvironmentSampler(env), share=share), 64, budget="predicted", seed=0, engine=engine)
        own = r.traced - (0 if r.pilot_traced is None else r.pilot_traced)
        assert (r.pilot_traced is None) == (share == "none")
        assert 120 < r.candidates.double().mean() < 136 and 60 < own.double().mean() < 68, (share, r.candidates.double().mean(), own.double().mean())


def test_the_predicted_budget_caps_each_point_at_its_own_budget() -> None:
    # Points facing a black lower hemisphere never trace: each stops at 64 x its own budget
    # (as with "traced"), not at 64 x the largest budget of the gather.
    rgb = torch.zeros(16, 32, 3)
    rgb[:8] = 1.0
    nrm = torch.tensor([[0.0, 0, -1], [0, 0, 1], [0, 0, -1]])
    r = ta.gather_irradiance(None, torch.zeros(3, 3), nrm, ta.EnvironmentSampler(ta.EnvironmentMap(rgb)), torch.tensor([100, 10000, 100]), budget="predicted")
    assert r.candidates[0] == r.candidates[2] == 6400 and r.traced[0] == 0


def test_the_predicted_pilot_draws_no_more_than_the_cap(monkeypatch) -> None:
    # With max_candidates below rays, the pilot draws the cap, not rays: it may not cost more
    # than the main pass it sizes (which the cap limits too).
    from torch_affinity import gather as gather_module

    asked = []
    real = gather_module.gather_irradiance

    def spy(*args, **kwargs):
        asked.append(args[4].clone() if isinstance(args[4], torch.Tensor) else args[4])
        return real(*args, **kwargs)

    monkeypatch.setattr(gather_module, "gather_irradiance", spy)
    env = ta.EnvironmentMap.constant(1.0, 16)
    pos, nrm = torch.zeros(4, 3), torch.tensor([[0.0, 0.0, 1.0]]).expand(4, 3)
    r = real(None, pos, nrm, ta.EnvironmentSampler(env), 256, budget="predicted", max_candidates=40, seed=0)
    assert (r.candidates == 40).all()
    assert [a.tolist() for a in asked] == [[40] * 4, [40] * 4]  # the pilot, then the main pass
