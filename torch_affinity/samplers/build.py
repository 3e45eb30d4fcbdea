"""Samplers by name, as the command line and scene files spell them."""

from __future__ import annotations

from ..envmap import EnvironmentMap
from ..validation import check_choice, check_float
from .cosine import CosineSampler
from .environment import EnvironmentSampler
from .mixture import MixtureSampler, PowerMISSampler
from .product import ProductSampler

BASE_SAMPLERS = ("env", "cosine", "mis", "product", "product-mis")
"""Base samplers (one ray per candidate): usable alone or under ``affinity``."""

SAMPLERS = (*BASE_SAMPLERS, "mis-power", "affinity")
"""Every sampler name."""


MIXTURES = ("mis", "product-mis")
"""The one-sample mixtures with the cosine sampler (their map technique's share: ``mis_fraction``)."""


def make(name: str, env: EnvironmentMap, mis_fraction: float = 0.5):
    """The sampler ``env``, ``cosine``, ``mis`` (one-sample mixture of env and cosine with
    probability ``mis_fraction`` of env), ``product`` (environment x cosine,
    :class:`~torch_affinity.samplers.ProductSampler`), ``product-mis`` (one-sample mixture of
    product and cosine, ``mis_fraction`` of product) or ``mis-power`` for a map.

    Raises:
        ValueError: an unknown name, or ``mis_fraction`` outside (0, 1).
    """
    check_choice("sampler", name, (*BASE_SAMPLERS, "mis-power"))
    if name == "env":
        return EnvironmentSampler(env)
    if name == "cosine":
        return CosineSampler(env)
    if name == "product":
        return ProductSampler(env)
    if name in MIXTURES:
        fraction = check_float("mis fraction", mis_fraction, 0.0, 1.0, low_open=True, high_open=True)
        return MixtureSampler(EnvironmentSampler(env) if name == "mis" else ProductSampler(env), CosineSampler(env), fraction)
    return PowerMISSampler(EnvironmentSampler(env), CosineSampler(env))


__all__ = ["BASE_SAMPLERS", "MIXTURES", "SAMPLERS", "make"]
