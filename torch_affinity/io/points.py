"""Shading-points files: an ``.npz`` with ``positions`` (P, 3) and ``normals`` (P, 3)."""

from __future__ import annotations

import os
import zipfile
import zlib

import numpy as np
import torch

from ..validation import check_points

_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGIC = b"PK"
_PICKLE_OPCODES = (b"\x80",)  # protocol 2+ pickles start with PROTO


def load_points(path: str | os.PathLike) -> tuple[torch.Tensor, torch.Tensor]:
    """Read and validate ``positions`` and ``normals`` of a points file.

    Args:
        path: an ``.npz`` written by :func:`numpy.savez` (no pickled data is ever loaded).

    Returns:
        ``(positions, normals)``: (P, 3) float64 tensors, the normals of unit length.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is empty, pickled, a single ``.npy`` array, not a readable ``.npz``,
            lacks an array, or holds bad points (see :func:`~torch_affinity.validation.check_points`);
            each message names the file.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"points file not found: {path}")
    with open(path, "rb") as fh:
        head = fh.read(8)
    if not head:
        raise ValueError(f"{path}: points file is empty (0 bytes); expected an .npz with positions and normals")
    if head.startswith(_NPY_MAGIC):
        raise ValueError(f"{path} is a single .npy array, not an .npz with positions and normals (write it with numpy.savez)")
    if head.startswith(_PICKLE_OPCODES):
        raise ValueError(f"{path} is a pickled Python file, not an .npz; pickles are never loaded (write the arrays with numpy.savez)")
    if not head.startswith(_ZIP_MAGIC):
        raise ValueError(f"{path} is not an .npz file (numpy.savez of positions and normals)")
    try:
        with np.load(path, allow_pickle=False) as data:
            files = data.files
            arrays = {k: data[k] for k in ("positions", "normals")} if {"positions", "normals"} <= set(files) else {}
    except (zipfile.BadZipFile, OSError, EOFError, zlib.error) as err:
        raise ValueError(f"{path} is not a readable .npz file: {err}") from None
    except ValueError as err:
        if "pickle" in str(err):
            raise ValueError(f"{path}: an array holds pickled (object) data; positions and normals must be float arrays") from None
        raise ValueError(f"{path} is not a readable .npz file: {err}") from None  # a bad .npy header or member
    missing = [k for k in ("positions", "normals") if k not in arrays]
    if missing:
        raise ValueError(f"{path} lacks array(s) {', '.join(missing)} (has: {', '.join(files) or 'none'})")
    positions, normals = arrays["positions"], arrays["normals"]
    try:
        return check_points(positions, normals)
    except (ValueError, TypeError) as err:
        raise ValueError(f"{path}: {err}") from None


__all__ = ["load_points"]
