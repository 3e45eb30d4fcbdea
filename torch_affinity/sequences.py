"""Sample generators indexed by (point, the point's own candidate counter, dimension).

Both generators are pure functions of ``(seed, point id, counter, dimension)``: a result does not
depend on how points are tiled or how many threads run, and any candidate can be regenerated.

- :class:`HaltonSequence`: the radical inverse of the point's candidate counter in bases
  2, 3, 5, 7, ..., decorrelated per point by a random shift modulo 1 (Cranley-Patterson
  rotation). Each shifted point is marginally uniform, so estimators stay unbiased.
- :class:`RandomSequence`: counter-based hashing (no state): a 32-bit integer hash of the
  four indices, mapped to [0, 1) with 32 bits of resolution.
"""

from __future__ import annotations

import torch

PRIMES = (2, 3, 5, 7, 11, 13, 17, 19)
ROULETTE_STREAM = 7
"""Stream of the affinity sampler's roulette uniforms: independent of every direction dimension
(``docs/design.md``, "Estimators")."""
_MASK32 = 0xFFFFFFFF


def hash32(x: torch.Tensor | int) -> torch.Tensor | int:
    """The "lowbias32" integer finaliser (C. Wellons) on int64 tensors holding 32-bit values (same
    shape), or on one Python integer (the same operations).

    Example:
        >>> hash32(torch.tensor([0, 1]))
        tensor([         0, 1753845952])
    """
    x = x & _MASK32
    x = x ^ (x >> 16)
    x = (x * 0x7FEB352D) & _MASK32
    x = x ^ (x >> 15)
    x = (x * 0x846CA68B) & _MASK32
    return x ^ (x >> 16)


def _hash_to_unit(point_hash: torch.Tensor, counter: torch.Tensor) -> torch.Tensor:
    """``hash32(point_hash + counter * c) / 2^32`` (broadcast), float64 in [0, 1)."""
    return hash32(point_hash + counter * 0x27D4EB2F).to(torch.float64) * 2.0**-32


def stream_key(seed: int, stream: int, dim: int) -> int:
    """The 32-bit key of one (seed, stream, dimension): point ``p``'s numbers there hash ``p ^ key``
    (:func:`hash32` of one value, in Python integers). The seed's bits above 32 (it is any
    integer in [0, 2^63)) add a hash of their own: seeds below 2^32 keep their keys, and seeds
    that differ only there (``s`` and ``s + 2^32``) get different streams."""
    x = seed * 0x9E3779B1 + stream * 0x85EBCA77 + dim * 0xC2B2AE3D
    high = seed >> 32
    if high > 0:
        x += hash32((high * 0x27D4EB2F) & _MASK32)  # (a bijection of the 31 high bits)
    return hash32(x & _MASK32)


def hash_uniform(seed: int, stream: int, point: torch.Tensor, counter: torch.Tensor, dim: int) -> torch.Tensor:
    """Uniform float64 numbers in [0, 1) from hashed indices (broadcast ``point`` x ``counter``).

    Args:
        seed: user seed.
        stream: independent stream number (e.g. 0 directions, 1 roulette).
        point: int64 point ids.
        counter: int64 per-point candidate indices (broadcastable with ``point``).
        dim: the dimension.
    """
    point_hash = hash32(point ^ stream_key(seed, stream, dim))
    return _hash_to_unit(point_hash, counter)


def radical_inverse(index: torch.Tensor, base: int) -> torch.Tensor:
    """Radical inverse (van der Corput) of non-negative int64 ``index`` in ``base``; float64, same shape.

    The digits of ``index`` in ``base``, mirrored about the radix point.

    Example:
        >>> radical_inverse(torch.arange(6), 2)
        tensor([0.0000, 0.5000, 0.2500, 0.7500, 0.1250, 0.6250], dtype=torch.float64)
        >>> radical_inverse(torch.tensor([1, 2, 3]), 3)
        tensor([0.3333, 0.6667, 0.1111], dtype=torch.float64)
    """
    result = torch.zeros(index.shape, dtype=torch.float64)
    scale = 1.0 / base
    i = index.clone()
    while bool((i > 0).any()):
        result += (i % base).to(torch.float64) * scale
        i = torch.div(i, base, rounding_mode="floor")
        scale /= base
    return result


class HaltonSequence:
    """Halton points indexed by each point's own candidate counter, randomly shifted per point.

    Args:
        dims: number of dimensions (at most 8).
        seed: seed of the per-point shifts.
    """

    def __init__(self, dims: int, seed: int = 0) -> None:
        if not 1 <= dims <= len(PRIMES):
            raise ValueError(f"Halton sequence supports 1 to {len(PRIMES)} dimensions, got {dims}")
        self.dims, self.seed = dims, int(seed)
        self._table = torch.zeros(0, dims, dtype=torch.float64)

    def _points(self, count: int) -> torch.Tensor:
        """Unshifted Halton points 0..count-1 (count, dims), cached and grown by doubling."""
        if self._table.shape[0] < count:
            size = max(count, 2 * self._table.shape[0], 64)
            index = torch.arange(size, dtype=torch.int64)
            self._table = torch.stack([radical_inverse(index, b) for b in PRIMES[: self.dims]], 1)
        return self._table

    def sample(self, points: torch.Tensor, start: torch.Tensor, count: int) -> torch.Tensor:
        """Candidates ``start[p] .. start[p] + count - 1`` of every point.

        Args:
            points: (P,) int64 point ids.
            start: (P,) int64 first candidate index of each point.
            count: candidates per point.

        Returns:
            (P, count, dims) float64 in [0, 1).
        """
        if points.numel() == 0 or count == 0:
            return torch.zeros(points.shape[0], count, self.dims, dtype=torch.float64)
        shift = torch.stack([hash_uniform(self.seed, 0, points, torch.zeros_like(points), d) for d in range(self.dims)], 1)
        first = int(start.min())
        if int(start.max()) == first:  # all points at the same counter: one slice of the table
            u = torch.add(self._points(first + count)[first : first + count], shift[:, None, :])
        else:
            index = start[:, None] + torch.arange(count, dtype=torch.int64)  # (P, count)
            u = torch.add(self._points(int(index.max()) + 1)[index], shift[:, None, :])
        return u.frac_()  # u - floor(u): both terms are in [0, 1)


class RandomSequence:
    """Pseudo-random numbers from a counter-based hash (no state, reproducible per candidate).

    Args:
        dims: number of dimensions.
        seed: user seed.
        stream: stream number; different streams are independent (the roulette of the affinity
            sampler uses its own stream, never a dimension of the direction sequence).
    """

    def __init__(self, dims: int, seed: int = 0, stream: int = 0) -> None:
        self.dims, self.seed, self.stream = dims, int(seed), int(stream)

    def sample(self, points: torch.Tensor, start: torch.Tensor, count: int) -> torch.Tensor:
        """Same contract as :meth:`HaltonSequence.sample`: (P, count, dims) float64 in [0, 1)."""
        index = start[:, None] + torch.arange(count, dtype=torch.int64)  # (P, count)
        pts = points[:, None]
        return torch.stack([hash_uniform(self.seed, self.stream + 1, pts, index, d) for d in range(self.dims)], -1)


def make_sequence(kind: str, dims: int, seed: int) -> HaltonSequence | RandomSequence:
    """``"halton"`` or ``"random"`` generator of ``dims`` dimensions."""
    if kind == "halton":
        return HaltonSequence(dims, seed)
    if kind == "random":
        return RandomSequence(dims, seed)
    raise ValueError(f"unknown sequence {kind!r}: expected 'halton' or 'random'")
