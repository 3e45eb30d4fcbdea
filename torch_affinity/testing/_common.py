"""Shared helpers of :mod:`torch_affinity.testing`: every statistic is computed in float64 on the CPU."""

from __future__ import annotations

import torch

F64 = torch.float64


def f64(x: float | torch.Tensor) -> torch.Tensor:
    """Detached float64 CPU tensor (Python floats are not rounded to float32)."""
    if isinstance(x, torch.Tensor):
        return x.detach().to(device="cpu", dtype=F64)
    return torch.as_tensor(x, dtype=F64)
