"""The 'predicted' budget: a traced-ray target that stays exactly unbiased."""

from __future__ import annotations

import math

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
