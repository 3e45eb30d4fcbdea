"""Equirectangular (lat-long) environment maps: validation, orientation and radiance lookup.

Pixel (row i, col j) of an H x W map covers theta in [i pi/H, (i+1) pi/H] and
phi in [j 2pi/W, (j+1) 2pi/W] of the *map frame*; row 0 is the top (+Z). Radiance is
piecewise constant per pixel. The map frame is placed in the world by an explicit rotation
(``to_world``); nothing is guessed from the file.
"""

from __future__ import annotations

import math
import os

import numpy as np
import torch

from .warp import TWO_PI

LUMINANCE_WEIGHTS = (0.2126, 0.7152, 0.0722)
"""Rec. 709 luminance of linear RGB."""


def row_cos_edges(H: int) -> torch.Tensor:
    """cos(theta) (H + 1,) float64 of the row edges of an H-row map, exactly 1 and -1 at the poles."""
    edges = torch.cos(torch.arange(H + 1, dtype=torch.float64) * (math.pi / H))
    edges[0], edges[-1] = 1.0, -1.0
    return edges


def column_edges(W: int) -> tuple[torch.Tensor, torch.Tensor]:
    """cos(phi) and sin(phi) (W,) float64 of the first edge of every column of a W-column map."""
    phi = torch.arange(W, dtype=torch.float64) * (TWO_PI / W)
    return torch.cos(phi), torch.sin(phi)


def luminance(rgb: torch.Tensor) -> torch.Tensor:
    """Rec. 709 luminance of (..., 3) linear RGB; returns (...) in the input's dtype.

    Example:
        >>> luminance(torch.tensor([[1.0, 1.0, 1.0], [0.0, 1.0, 0.0]], dtype=torch.float64))
        tensor([1.0000, 0.7152], dtype=torch.float64)
    """
    w = torch.tensor(LUMINANCE_WEIGHTS, dtype=rgb.dtype, device=rgb.device)
    return rgb @ w


def rotation_to_world(up: str = "z", rotate_deg: float = 0.0) -> torch.Tensor:
    """Rotation taking map-frame directions to world directions.

    Args:
        up: the world axis the map's top row faces: ``"z"`` (our convention, docs/design.md Conventions)
            or ``"y"`` (maps authored for +Y-up scenes, e.g. glTF; map +X stays world +X and
            map +Y becomes world -Z).
        rotate_deg: rotation of the map about its own up axis, applied first, in degrees
            (counter-clockwise seen from above: a feature at phi moves to phi + rotate_deg).

    Returns:
        (3, 3) float64 rotation ``R`` with ``w_world = R @ w_map``.

    Raises:
        ValueError: for an unknown ``up`` or a non-finite angle.
    """
    if isinstance(rotate_deg, (bool, str, bytes)) or not hasattr(rotate_deg, "__float__"):
        raise ValueError(f"map rotation must be a number of degrees, got {rotate_deg!r}")
    rotate_deg = float(rotate_deg)
    if not math.isfinite(rotate_deg):
        raise ValueError(f"map rotation must be finite, got {rotate_deg} degrees")
    c, s = math.cos(math.radians(rotate_deg)), math.sin(math.radians(rotate_deg))
    spin = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    if up == "z":
        frame = torch.eye(3, dtype=torch.float64)
    elif up == "y":
        frame = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]], dtype=torch.float64)
    else:
        raise ValueError(f"unknown up axis {up!r}: expected 'z' or 'y'")
    return frame @ spin


def check_radiance(radiance: torch.Tensor, what: str = "environment map") -> None:
    """Raise ``ValueError`` naming the first NaN, Inf or negative value of a (H, W, 3) map."""
    if radiance.ndim != 3 or radiance.shape[2] != 3 or radiance.shape[0] < 1 or radiance.shape[1] < 1:
        raise ValueError(f"{what} must have shape (H, W, 3), got {tuple(radiance.shape)}")
    bad = ~torch.isfinite(radiance) | (radiance < 0)
    if bool(bad.any()):
        flat = int(torch.nonzero(bad.reshape(-1))[0])
        value = float(radiance.reshape(-1)[flat])
        kind = "NaN" if math.isnan(value) else "Inf" if math.isinf(value) else "negative"
        i, rest = divmod(flat, radiance.shape[1] * 3)
        j, ch = divmod(rest, 3)
        raise ValueError(f"{what} has {kind} radiance {value} at row {i}, column {j}, channel {'RGB'[ch]}")


class EnvironmentMap:
    """An RGB lat-long environment map placed in the world by a rotation.

    Args:
        radiance: (H, W, 3) non-negative finite radiance (any float dtype; stored float32).
        to_world: (3, 3) rotation from the map frame to the world (default identity);
            see :func:`rotation_to_world`.

    Raises:
        ValueError: on a wrong shape, NaN, Inf or negative radiance (naming the first bad pixel),
            or a ``to_world`` that is not a rotation.
    """

    def __init__(self, radiance: torch.Tensor | np.ndarray, to_world: torch.Tensor | None = None) -> None:
        from .validation import check_tensor

        radiance = check_tensor("environment map", radiance)
        if not radiance.is_floating_point():
            raise ValueError(f"environment map must hold floats, got {radiance.dtype}")
        check_radiance(radiance)
        # A copy of its own: a caller's later change to its array cannot bypass the checks.
        self.radiance = radiance.detach().to(torch.float32, memory_format=torch.contiguous_format, copy=True)
        check_radiance(self.radiance, "environment map (as float32)")  # values beyond float32 become Inf
        self.height, self.width = int(radiance.shape[0]), int(radiance.shape[1])
        R = torch.eye(3, dtype=torch.float64) if to_world is None else torch.as_tensor(to_world, dtype=torch.float64).clone()
        if R.shape != (3, 3) or not torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-6) or float(torch.det(R)) < 0:
            raise ValueError("to_world must be a (3, 3) proper rotation matrix")
        self.to_world = R
        self._flat_rgb = self.radiance.reshape(-1, 3)
        self.cos_edges = row_cos_edges(self.height)
        self.col_cos, self.col_sin = column_edges(self.width)
        self._inner_edges = (-self.cos_edges[1:-1]).contiguous()  # ascending, for searchsorted

    @classmethod
    def from_exr(cls, path: str | os.PathLike, up: str = "z", rotate_deg: float = 0.0) -> EnvironmentMap:
        """Load an RGB equirectangular OpenEXR file (see :func:`torch_affinity.io.exr.read_rgb_exr`).

        Raises:
            FileNotFoundError: the file does not exist.
            ValueError: not an RGB EXR, or bad radiance (naming the first bad pixel).
        """
        from .io.exr import read_rgb_exr

        if not os.path.isfile(path):
            raise FileNotFoundError(f"environment map not found: {os.fspath(path)}")
        try:
            rgb = read_rgb_exr(path)
        except ValueError as err:
            if str(err).startswith("cannot read OpenEXR file"):  # the magic number is right: a truncated or corrupt file
                detail = str(err).split(": ", 1)[-1]
                raise ValueError(f"{os.fspath(path)}: environment map is truncated or corrupt (OpenEXR: {detail})") from None
            raise
        try:
            return cls(torch.from_numpy(rgb), rotation_to_world(up, rotate_deg))
        except ValueError as err:
            raise ValueError(f"{os.fspath(path)}: {err}") from None

    @classmethod
    def constant(cls, L: float | tuple[float, float, float], height: int = 8, width: int | None = None) -> EnvironmentMap:
        """A map of constant radiance ``L`` (a scalar or an RGB triple: tuple, list or array) of
        ``height`` x ``width`` (default ``2 * height``) pixels.

        Raises:
            ValueError: ``L`` is not one or three finite non-negative numbers, or a bad size.
        """
        import numbers

        from .validation import check_int

        def number(name: str, x: object) -> float:  # NaN, Inf and negative values are named by check_radiance
            x = x.item() if hasattr(x, "item") else x
            if isinstance(x, bool) or not isinstance(x, numbers.Real):
                raise ValueError(f"{name} must be a number, got {x!r}")
            return float(x)

        if np.ndim(L) == 0 and not isinstance(L, (str, bytes)):
            rgb = (number("constant radiance", L),) * 3
        elif isinstance(L, (str, bytes)) or not hasattr(L, "__len__") or len(L) != 3:
            raise ValueError(f"constant radiance must be a number or 3 numbers [r, g, b], got {L!r}")
        else:
            rgb = tuple(number(f"constant radiance[{k}]", x) for k, x in enumerate(L))
        height = check_int("height", height, 1, 1 << 15)
        width = 2 * height if width is None else check_int("width", width, 1, 1 << 16)
        return cls(torch.tensor(rgb, dtype=torch.float32).expand(height, width, 3).clone())

    @property
    def is_black(self) -> bool:
        """True when every pixel is zero: irradiance is then exactly zero."""
        return not bool(self.radiance.any())

    def to_map(self, wi: torch.Tensor) -> torch.Tensor:
        """World directions (N, 3) to map-frame directions (N, 3), same dtype.

        The row-vector product ``wi @ to_world`` written out, in the native kernels' order of
        sums: a BLAS call would start OpenMP threads that then spin for milliseconds on the
        cores a native gather is about to use."""
        R = self.to_world.to(wi.dtype)
        return wi[:, 0:1] * R[0] + wi[:, 1:2] * R[1] + wi[:, 2:3] * R[2]

    def pixel_index(self, wi: torch.Tensor) -> torch.Tensor:
        """Flat pixel index ``row * W + col`` (N,) int64 of world directions (N, 3).

        Decided by the pixels' edges, not by rounding angles: the row is the number of interior
        row edges with ``cos(theta_k) >= z`` (map frame, float64), and the column the last ``c``
        whose first edge the direction is at or past (:meth:`_past_edge`); a pole (x = y = 0)
        is in column 0. The native engine decides it the same way (``kernels.env_pixel``).
        """
        m = self.to_map(wi.to(torch.float64))
        mx, my, mz = m[..., 0], m[..., 1], m[..., 2]
        row = torch.searchsorted(self._inner_edges, (-mz).contiguous(), right=True)
        W = self.width
        phi = torch.atan2(my, mx)
        phi = torch.where(phi < 0, phi + TWO_PI, phi)
        col = (phi * (W / TWO_PI)).long().clamp_(0, W - 1)  # a guess within one column
        upper = (my > 0) | ((my == 0) & (mx > 0))  # theta in [0, pi) of the map frame
        for _ in range(2):
            col = torch.where((col > 0) & ~self._past_edge(col, mx, my, upper), col - 1, col)
        for _ in range(2):
            col = torch.where((col < W - 1) & self._past_edge(col + 1, mx, my, upper), col + 1, col)
        col = torch.where((mx == 0) & (my == 0), 0, col)
        return row * W + col

    def _past_edge(self, k: torch.Tensor, mx: torch.Tensor, my: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
        """Whether map-frame directions (x, y) are at or past the first edge ``phi_k`` of column
        ``k`` (int64, 1..W-1 where it matters): the edges up to pi are past for the lower half
        plane, and within the direction's half plane the sign of ``y cos phi_k - x sin phi_k``
        (``sin(phi - phi_k)``, the two less than pi apart) decides."""
        k = k.clamp(0, self.width - 1)
        first_half = 2 * k <= self.width
        ahead = my * self.col_cos[k] - mx * self.col_sin[k] >= 0
        return torch.where(upper, first_half & ahead, first_half | ahead)

    def eval(self, wi: torch.Tensor) -> torch.Tensor:
        """Unoccluded radiance (N, 3) float32 arriving from world directions ``wi`` (N, 3)."""
        return self._flat_rgb[self.pixel_index(wi)]


def check_environment_map(env: object, who: str) -> EnvironmentMap:
    """``env`` if it is an :class:`EnvironmentMap`; else a ValueError naming ``who`` needs one
    (a tensor or None would fail deep inside the sampler's tables, or at gather time)."""
    if not isinstance(env, EnvironmentMap):
        hint = " (wrap the radiance: EnvironmentMap(rgb))" if isinstance(env, (torch.Tensor, np.ndarray)) else ""
        raise ValueError(f"{who} needs an EnvironmentMap, got {type(env).__name__}{hint}")
    return env
