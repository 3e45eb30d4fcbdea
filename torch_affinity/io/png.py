"""8-bit sRGB PNG previews of linear HDR images, with a minimal PNG writer (zlib + struct only).

The preview of linear radiance ``x`` is ``round(255 * srgb(clamp(x * 2^exposure, 0, 1)))`` with
the IEC 61966-2-1 transfer curve; NaN becomes 0. The file is RGB, 8 bits per channel,
non-interlaced, every scanline with filter type 0 (None).
"""

from __future__ import annotations

import math
import os
import struct
import zlib

import numpy as np
import torch

from ..envmap import LUMINANCE_WEIGHTS
from .atomic import write_bytes_atomic

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

AUTO_EXPOSURE_PERCENTILE = 97.0
"""Percentile of the luminance that :func:`auto_exposure` places at :data:`AUTO_EXPOSURE_TARGET`."""
AUTO_EXPOSURE_TARGET = 0.75
"""Linear display value (before the sRGB curve; about 0.88 after it) of that percentile."""


def auto_exposure(
    rgb: np.ndarray | torch.Tensor,
    mask: np.ndarray | torch.Tensor | None = None,
    percentile: float = AUTO_EXPOSURE_PERCENTILE,
    target: float = AUTO_EXPOSURE_TARGET,
) -> float:
    """The exposure (EV) that shows the ``percentile``-th luminance of the masked pixels at ``target``.

    ``2^EV * L_p = target``, with ``L_p`` the Rec. 709 luminance percentile over the finite pixels
    where ``mask`` is True (all pixels when ``mask`` is ``None`` or selects none), so the brightest
    few percent of the surfaces may clip but the rest keeps its shading. The background (the
    environment map, often with a sun far brighter than any surface) is left out by ``mask``.

    Args:
        rgb: (H, W, 3) linear radiance, any float dtype.
        mask: (H, W) bool, the pixels to expose for (e.g. :attr:`torch_affinity.render.Image.mask`).
        percentile: in (0, 100].
        target: linear display value in (0, 1].

    Returns:
        The exposure in stops; 0.0 when no selected pixel has a positive finite luminance.

    Raises:
        ValueError: a wrong shape, or ``percentile`` / ``target`` out of range.

    Example:
        >>> rgb = np.full((2, 2, 3), 3.0)
        >>> auto_exposure(rgb, percentile=97.0, target=0.75)
        -2.0
    """
    if isinstance(rgb, torch.Tensor):
        rgb = rgb.detach().cpu().numpy()
    x = np.asarray(rgb, dtype=np.float64)
    if x.ndim != 3 or x.shape[2] != 3:
        raise ValueError(f"image must have shape (H, W, 3), got {x.shape}")
    if not 0.0 < percentile <= 100.0 or not 0.0 < target <= 1.0:
        raise ValueError(f"percentile must be in (0, 100] and target in (0, 1], got {percentile}, {target}")
    lum = x @ np.asarray(LUMINANCE_WEIGHTS)
    if mask is not None:
        if isinstance(mask, torch.Tensor):
            mask = mask.detach().cpu().numpy()
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != lum.shape:
            raise ValueError(f"mask must have shape {lum.shape}, got {mask.shape}")
        if mask.any():
            lum = lum[mask]
    lum = lum[np.isfinite(lum)]
    if lum.size == 0:
        return 0.0
    level = float(np.percentile(lum, percentile))
    return math.log2(target / level) if level > 0.0 else 0.0


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """The sRGB transfer curve (IEC 61966-2-1) of linear values in [0, 1]; same shape, float64.

    ``12.92 x`` for ``x <= 0.0031308``, else ``1.055 x^(1/2.4) - 0.055``.

    Example:
        >>> srgb_encode(np.array([0.0, 0.001, 0.18, 1.0])).round(4)
        array([0.    , 0.0129, 0.4614, 1.    ])
    """
    x = np.asarray(linear, dtype=np.float64)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0.0031308), 1 / 2.4) - 0.055)


def to_srgb8(rgb: np.ndarray | torch.Tensor, exposure: float = 0.0) -> np.ndarray:
    """Tone-map linear RGB for display: scale by ``2^exposure``, clamp to [0, 1], sRGB, 8 bits.

    Args:
        rgb: (H, W, 3) linear radiance (any float dtype; NaN shows as 0, +inf as 255).
        exposure: exposure in stops (EV).

    Returns:
        (H, W, 3) uint8.

    Raises:
        ValueError: a wrong shape, an empty image or a non-finite exposure.
    """
    if isinstance(rgb, torch.Tensor):
        rgb = rgb.detach().cpu().numpy()
    x = np.asarray(rgb, dtype=np.float64)
    if x.ndim != 3 or x.shape[2] != 3 or 0 in x.shape:
        raise ValueError(f"PNG image must have shape (H, W, 3) with H, W >= 1, got {x.shape}")
    if not math.isfinite(exposure):
        raise ValueError(f"exposure must be finite, got {exposure}")
    x = np.clip(np.nan_to_num(x * 2.0**exposure, nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0)
    return np.round(srgb_encode(x) * 255.0).astype(np.uint8)


def _chunk(kind: bytes, data: bytes) -> bytes:
    """One PNG chunk: length, type, data, CRC-32 of type and data."""
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def encode_png(pixels: np.ndarray) -> bytes:
    """The bytes of an 8-bit RGB PNG file.

    Args:
        pixels: (H, W, 3) uint8, row 0 at the top.

    Raises:
        ValueError: not a non-empty (H, W, 3) uint8 array.
    """
    pixels = np.asarray(pixels)
    if pixels.dtype != np.uint8 or pixels.ndim != 3 or pixels.shape[2] != 3 or 0 in pixels.shape:
        raise ValueError(f"PNG pixels must be a non-empty (H, W, 3) uint8 array, got {pixels.dtype} {pixels.shape}")
    H, W = pixels.shape[:2]
    header = struct.pack(">IIBBBBB", W, H, 8, 2, 0, 0, 0)  # 8 bits, truecolour, deflate, filter 0, no interlace
    rows = np.concatenate([np.zeros((H, 1), np.uint8), pixels.reshape(H, 3 * W)], axis=1)  # filter byte 0 per row
    return PNG_SIGNATURE + _chunk(b"IHDR", header) + _chunk(b"IDAT", zlib.compress(rows.tobytes(), 6)) + _chunk(b"IEND", b"")


def write_png(path: str | os.PathLike, rgb: np.ndarray | torch.Tensor, exposure: float = 0.0) -> None:
    """Write an sRGB 8-bit preview of linear RGB (see :func:`to_srgb8`) as a PNG, atomically.

    Args:
        path: target ``.png`` path.
        rgb: (H, W, 3) linear radiance, row 0 at the top.
        exposure: exposure in stops (EV): values are scaled by ``2^exposure``.

    Raises:
        ValueError: a bad image or exposure.
        OSError: the file cannot be written (e.g. the directory does not exist).
    """
    write_bytes_atomic(path, encode_png(to_srgb8(rgb, exposure)))


__all__ = [
    "AUTO_EXPOSURE_PERCENTILE",
    "AUTO_EXPOSURE_TARGET",
    "PNG_SIGNATURE",
    "auto_exposure",
    "encode_png",
    "srgb_encode",
    "to_srgb8",
    "write_bytes_atomic",
    "write_png",
]
