"""HDR image I/O for OpenEXR files.

Uses only the ``OpenEXR.File`` API of the OpenEXR>=3.3 Python bindings. How
those bindings behave, and what this module does about it:

* On read, the bindings by default merge ``R``/``G``/``B``/``A`` (and
  ``layer.R``/...) into one interleaved ``"RGB"``/``"RGBA"`` array. They fail
  if the grouped channels have different pixel types. Files are therefore
  always opened with ``separate_channels=True``, so channel names come back
  exactly as stored. An ``"RGB"`` group is only how the bindings present the
  pixels; on disk it is always separate ``R``, ``G``, ``B`` channels.
* On write, arrays that are not C-contiguous are written as garbage without
  any error, and the header and channel dicts passed in are changed in place.
  This module always passes fresh dicts of C-contiguous arrays.
* The pixel type of a channel comes from the numpy dtype: ``uint32`` gives
  UINT, ``float16`` gives HALF and ``float32`` gives FLOAT. Anything else is
  rejected.
* ``int`` header attributes are stored as 32-bit ints (out-of-range values
  wrap without any error, so they are checked here), and ``float`` attributes
  as 32-bit floats.
"""

from __future__ import annotations

import contextlib
import io
import numbers
import os
import sys
import threading

import numpy as np
import OpenEXR
import torch

from .atomic import atomic_path

__all__ = ["read_exr", "read_exr_header", "read_rgb_exr", "write_exr"]

_MAGIC = b"\x76\x2f\x31\x01"
_UINT32_MAX = np.iinfo(np.uint32).max
_INT32_RANGE = range(-(2**31), 2**31)
# Structural attributes that the writer sets or derives from the pixel data.
_RESERVED_ATTRIBUTES = frozenset(
    {"channels", "chunkCount", "compression", "dataWindow", "displayWindow",
     "lineOrder", "name", "tiles", "type"}
)
_INTERLEAVED_KEYS = ("RGB", "RGBA")


def _read_first_part(path: str | os.PathLike, header_only: bool) -> tuple[dict, dict, list[str]]:
    """Open ``path`` and return ``(header, channels)`` of its first part, and the names of all of
    its parts (one, unnamed, for a single-part file)."""
    path = os.fspath(path)
    with open(path, "rb") as fh:  # FileNotFoundError etc. carry the path.
        magic = fh.read(len(_MAGIC))
    if magic != _MAGIC:
        raise ValueError(f"{path!r} is not an OpenEXR file")
    # The binding prints its warnings (a corrupt chunk) to sys.stdout, where a pipeline reading
    # this program's output would get them: they are kept, and go to stderr if the file reads,
    # into the error if it does not. (sys.stdout is the process's: one read at a time swaps it,
    # so that every read puts back the stream it found.)
    said = io.StringIO()
    try:
        with _stdout_lock, contextlib.redirect_stdout(said):
            exr = OpenEXR.File(path, separate_channels=True, header_only=header_only)
            # A corrupt file can construct with zero parts (after a printed warning);
            # the error only shows up when a part is accessed.
            header, channels = exr.header(), exr.channels()
            parts = [str(part.name() or "") for part in exr.parts]
    except (RuntimeError, ValueError) as err:
        told = " ".join(said.getvalue().split())
        raise ValueError(f"cannot read OpenEXR file {path!r}: {err}" + (f" ({told})" if told else "")) from err
    sys.stderr.write(said.getvalue())
    return header, channels, parts


_stdout_lock = threading.Lock()


def read_exr_header(path: str | os.PathLike) -> dict:
    """Read the header attributes of the first part of an EXR file.

    Args:
        path: Path to the ``.exr`` file.

    Returns:
        Dict from attribute name to value, as the bindings return them. User
        attributes are ``str``, ``int`` or ``float``. Standard attributes are
        binding objects, e.g. ``"compression"`` is an ``OpenEXR.Compression``,
        ``"dataWindow"`` is a ``(min, max)`` tuple of int32 arrays, and
        ``"channels"`` is a list of ``OpenEXR.Channel``.

    Raises:
        FileNotFoundError: If ``path`` does not exist.
        ValueError: If ``path`` is not a readable OpenEXR file.
    """
    header, _, _ = _read_first_part(path, header_only=True)
    return header


def read_exr(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read every channel of the first part of an EXR file.

    Args:
        path: Path to the ``.exr`` file.

    Returns:
        Dict from the channel name as stored (e.g. ``"R"``, ``"variance.R"``,
        ``"traced"``) to a C-contiguous ``(H, W)`` array. UINT channels are
        ``uint32``; HALF and FLOAT channels are ``float32``.

    Raises:
        FileNotFoundError: If ``path`` does not exist.
        ValueError: If ``path`` is not a readable OpenEXR file.
    """
    _, channels, _ = _read_first_part(path, header_only=False)
    return _arrays(channels)


def _arrays(channels: dict) -> dict[str, np.ndarray]:
    """The bindings' channels as C-contiguous uint32 or float32 arrays (:func:`read_exr`)."""
    result = {}
    for name, channel in channels.items():
        pixels = channel.pixels
        dtype = np.uint32 if pixels.dtype == np.uint32 else np.float32
        result[name] = np.ascontiguousarray(pixels, dtype=dtype)
    return result


def read_rgb_exr(path: str | os.PathLike) -> np.ndarray:
    """Read the RGB image of an EXR file.

    Uses the ``R``, ``G``, ``B`` channels (the bindings may present these as
    an interleaved ``"RGB"``/``"RGBA"`` group, but on disk they are separate
    channels, so both cases are handled). If those are missing, a luminance
    ``Y`` channel is copied to all three colour channels (a luminance-chroma image, with
    ``RY`` and ``BY``, is refused, as is one whose data window is not its display window).

    Args:
        path: Path to the ``.exr`` file.

    Returns:
        C-contiguous ``float32`` array of shape ``(H, W, 3)``.

    Raises:
        FileNotFoundError: If ``path`` does not exist.
        ValueError: If ``path`` is not a readable OpenEXR file, has several parts, is a
            cube map (its ``envmap`` attribute), or has neither ``R``, ``G``, ``B`` nor ``Y``
            channels. The message lists the parts or channels that were found.
    """
    header, stored, parts = _read_first_part(path, header_only=False)
    if len(parts) > 1:  # (which part is the image is the file's author's to say)
        raise ValueError(f"{os.fspath(path)!r} has {len(parts)} parts ({', '.join(map(repr, parts))}); an image of one part is needed (save that part alone)")
    envmap = header.get("envmap")
    if envmap is not None and envmap != OpenEXR.ENVMAP_LATLONG:  # (a cube map's faces are not rows of latitude)
        name = getattr(envmap, "name", str(envmap))
        raise ValueError(f"{os.fspath(path)!r} is not a lat-long (equirectangular) map: its envmap attribute is {name}")
    window, display = header.get("dataWindow"), header.get("displayWindow")
    if window is not None and display is not None and not all(np.array_equal(a, b) for a, b in zip(window, display)):
        # (pixels outside the data window are not black to every reader: refuse rather than stretch)
        raise ValueError(
            f"{os.fspath(path)!r}: its data window {[list(map(int, w)) for w in window]} is not its display window "
            f"{[list(map(int, w)) for w in display]}; an image of the whole display window is needed (crop or pad it)"
        )
    channels = _arrays(stored)
    if {"R", "G", "B"} <= channels.keys():
        names = ("R", "G", "B")
    elif {"RY", "BY"} & channels.keys():
        raise ValueError(
            f"{os.fspath(path)!r} stores luminance and chroma (Y, RY, BY), which is not read here; save it as R, G, B"
        )
    elif "Y" in channels:
        names = ("Y", "Y", "Y")
    else:
        raise ValueError(
            f"{os.fspath(path)!r} has no R, G, B or Y channels; "
            f"found {sorted(channels)}"
        )
    return np.stack([channels[n] for n in names], axis=-1, dtype=np.float32)


def _to_pixels(name: str, value: np.ndarray, half: bool) -> np.ndarray:
    """Turn one 2-D channel into the C-contiguous array the bindings need."""
    if value.ndim != 2:
        raise ValueError(f"channel {name!r} must be 2-D (H, W), got shape {value.shape}")
    if value.dtype.kind in "biu":
        if value.size and (value.min() < 0 or value.max() > _UINT32_MAX):
            raise ValueError(f"channel {name!r} has values outside the uint32 range")
        return np.ascontiguousarray(value, dtype=np.uint32)
    if value.dtype.kind != "f":
        raise TypeError(f"channel {name!r} has unsupported dtype {value.dtype}")
    kind = np.float16 if half else np.float32
    with np.errstate(over="ignore"):
        pixels = np.ascontiguousarray(value, dtype=kind)
    grew = np.isinf(pixels) & np.isfinite(value)
    if grew.any():  # a finite value beyond the file's float type would be written as Inf
        row, col = (int(i[0]) for i in np.nonzero(grew))
        raise ValueError(
            f"channel {name!r} holds {float(value[row, col]):.6g} at row {row}, column {col}, beyond the largest "
            f"{'half' if half else 'float32'} ({float(np.finfo(kind).max):.6g}) an EXR can store; scale the light down"
        )
    return pixels


def _prepare_channels(
    channels: dict[str, np.ndarray | torch.Tensor], half: bool
) -> dict[str, np.ndarray]:
    """Validate the channels, split interleaved RGB(A) and convert each plane."""
    planes: dict[str, np.ndarray] = {}
    for key, value in channels.items():
        if isinstance(value, torch.Tensor):
            value = value.detach().cpu().numpy()
        value = np.asarray(value)
        if key in _INTERLEAVED_KEYS and value.ndim == 3:
            if value.shape[-1] != len(key):
                raise ValueError(f"{key!r} must have shape (H, W, {len(key)}), got {value.shape}")
            split = {c: value[..., i] for i, c in enumerate(key)}
        else:
            split = {key: value}
        for name, plane in split.items():
            if name in planes:
                raise ValueError(f"channel {name!r} given more than once")
            planes[name] = _to_pixels(name, plane, half)
    if not planes:
        raise ValueError("no channels given")
    shapes = {p.shape for p in planes.values()}
    if len(shapes) != 1:
        found = {name: p.shape for name, p in planes.items()}
        raise ValueError(f"channels must all have the same shape (H, W), got {found}")
    if 0 in shapes.pop():
        raise ValueError("channels must not be empty")
    return planes


def _prepare_header(header: dict[str, str | int | float] | None) -> dict:
    """Check the user attributes and add the structural defaults."""
    attributes: dict = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    for key, value in (header or {}).items():
        if key in _RESERVED_ATTRIBUTES:
            raise ValueError(f"header attribute {key!r} is set by write_exr")
        if isinstance(value, str):
            pass
        elif isinstance(value, numbers.Integral):
            value = int(value)
            if value not in _INT32_RANGE:
                raise ValueError(f"header attribute {key!r}={value} does not fit in int32")
        elif isinstance(value, numbers.Real):
            value = float(value)
        else:
            raise TypeError(
                f"header attribute {key!r} must be str, int or float, got {type(value).__name__}"
            )
        attributes[key] = value
    return attributes


def write_exr(
    path: str | os.PathLike,
    channels: dict[str, np.ndarray | torch.Tensor],
    header: dict[str, str | int | float] | None = None,
    half: bool = False,
) -> None:
    """Write a single-part, ZIP-compressed scanline EXR file atomically.

    The file is first written to a hidden temporary ``.exr`` file in the same
    directory, then moved onto ``path`` (:func:`torch_affinity.io.atomic.atomic_path`).
    If anything fails, the temporary file is deleted and any existing ``path`` is
    left as it was.

    Non-finite values (``inf``, ``nan``) are written as they are, since HDR
    images may contain them.

    Args:
        path: Target file path.
        channels: Dict from channel name to a 2-D ``(H, W)`` numpy array or
            torch tensor; all must have the same shape. A ``(H, W, 3)`` array
            under the key ``"RGB"`` (or ``(H, W, 4)`` under ``"RGBA"``) is
            written as channels ``R``, ``G``, ``B`` (, ``A``). Float arrays are
            written as FLOAT (``float32``). Integer or bool arrays (e.g.
            sample counts) are written as UINT (``uint32``).
        header: Extra header attributes (e.g.
            ``{"torch_affinity.sampler": "env"}``). ``int`` values must fit in
            int32. ``float`` values are stored as 32-bit floats (about 7
            significant digits), so use a ``str`` if you need an exact value.
        half: Write float channels as HALF (``float16``, largest finite 65504).

    Raises:
        ValueError: If a channel is not 2-D, the shapes differ, there are no
            channels, a channel name appears twice, integer values are
            negative or above the uint32 maximum, a finite float value is
            beyond the file type's range (float32, or half with ``half``:
            it would be stored as ``inf``), or a header attribute is
            reserved or its int value does not fit in int32.
        TypeError: If a channel has a dtype that is not float, int or bool, or
            a header value is not ``str``/``int``/``float``.
        RuntimeError: If the bindings fail to write the file.
        OSError: If the directory does not exist (``FileNotFoundError``) or
            moving the temporary file onto ``path`` fails; the message names
            ``path``.
    """
    path = os.fspath(path)
    planes = _prepare_channels(channels, half)
    attributes = _prepare_header(header)
    with atomic_path(path, suffix=".exr") as tmp:
        try:
            with OpenEXR.File(attributes, planes) as exr:
                exr.write(tmp)
        except RuntimeError as err:
            raise RuntimeError(f"cannot write OpenEXR file {path!r}: {err}") from None
