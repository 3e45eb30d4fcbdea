"""torch_affinity: unbiased, low-noise batched irradiance estimates with adaptive importance sampling.

Conventions (world +Z up, lat-long maps with row 0 at +Z) are in docs/design.md
(Conventions) and :mod:`torch_affinity.envmap`.
"""

from .envmap import EnvironmentMap, rotation_to_world
from .gather import GatherResult, gather_irradiance
from .samplers import AffinitySampler, CosineSampler, DirectionSample, EnvironmentSampler, MixtureSampler, PowerMISSampler, ProductSampler
from .scene import Scene, offset_origins
from .sequences import HaltonSequence, RandomSequence

__version__ = "0.1.0"

__all__ = [
    "AffinitySampler",
    "CosineSampler",
    "DirectionSample",
    "EnvironmentMap",
    "EnvironmentSampler",
    "GatherResult",
    "HaltonSequence",
    "MixtureSampler",
    "PowerMISSampler",
    "ProductSampler",
    "RandomSequence",
    "Scene",
    "gather_irradiance",
    "offset_origins",
    "rotation_to_world",
]
