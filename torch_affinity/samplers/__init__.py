"""Base direction samplers: each a plain class with ``sample(u, n)`` and ``pdf(wi, n)``."""

from .affinity import AffinitySampler, luminance_ratio
from .base import AcceptanceRule, DirectionSampler, Feedback
from .build import BASE_SAMPLERS, SAMPLERS, make
from .cosine import CosineSampler
from .environment import EnvironmentSampler
from .mixture import MixtureSampler, PowerMISSampler
from .product import ProductSampler
from .record import DirectionSample

__all__ = [
    "BASE_SAMPLERS",
    "SAMPLERS",
    "AcceptanceRule",
    "AffinitySampler",
    "CosineSampler",
    "DirectionSample",
    "DirectionSampler",
    "EnvironmentSampler",
    "Feedback",
    "MixtureSampler",
    "PowerMISSampler",
    "ProductSampler",
    "luminance_ratio",
    "make",
]
