"""Baseline denoisers for noisy HDR renderings, built from kornia filters.

Two baselines to measure a sampler's noise against (with :mod:`torch_affinity.metrics`):

* :func:`gaussian_blur`: a plain Gaussian blur (:func:`kornia.filters.gaussian_blur2d`). It
  averages across every edge; it is the "no side information" reference point.
* :func:`joint_bilateral`: a cross (joint) bilateral filter
  (:func:`kornia.filters.joint_bilateral_blur`) whose range weights come from noise-free
  feature buffers, the shading normals and the albedo, so it averages only over neighbours
  that lie on a similar surface, and an albedo-demodulated filter by default (see there).

Both are **linear in the noisy image**: their weights depend on the feature buffers and the
pixel positions only, never on the noisy values. Each output pixel is therefore a fixed convex
combination of input pixels (but near the border of a ``"constant"`` (zero-padded) Gaussian
blur, whose padding takes part of the weight), ``out = W noisy`` with non-negative rows of ``W`` summing to 1, so
``E[out] = W E[noisy]``: the noise introduces no bias (no firefly-dependent weights), and the
only bias is the blur of the true signal inside the averaging window. The joint bilateral
filter cannot see what the features do not show: a shadow edge or a lighting gradient on a
surface of constant normal and albedo is blurred like a Gaussian would blur it.

Images are ``(H, W, 3)`` (channels last, as the rest of the package) or ``(B, 3, H, W)``
(channels first, kornia's layout); the output has the input's shape, dtype and device.
float16 / bfloat16 inputs are filtered in float32 and rounded back once.

Example:
    >>> import torch
    >>> from torch_affinity.denoise import joint_bilateral
    >>> gen = torch.Generator().manual_seed(0)
    >>> clean = torch.ones(32, 32, 3)
    >>> noisy = clean * torch.empty(32, 32, 3).exponential_(generator=gen)
    >>> normal = torch.zeros(32, 32, 3); normal[..., 2] = 1.0
    >>> albedo = torch.full((32, 32, 3), 0.5)
    >>> out = joint_bilateral(noisy, normal, albedo, sigma_space=2.0)
    >>> out.shape, out.dtype
    (torch.Size([32, 32, 3]), torch.float32)
"""

from __future__ import annotations

import math

import kornia
import torch

from .metrics import as_nchw

__all__ = ["gaussian_blur", "joint_bilateral"]

_BORDERS = ("reflect", "replicate", "constant", "circular")


def _from_nchw(x: torch.Tensor, batched: bool, dtype: torch.dtype) -> torch.Tensor:
    return (x if batched else x[0].permute(1, 2, 0)).to(dtype).contiguous()


def _work_dtype(dtype: torch.dtype) -> torch.dtype:
    return dtype if dtype in (torch.float32, torch.float64) else torch.float32


def _positive(value: float, name: str, least: float = 0.0) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > least):
        what = f"a finite number above {least:g}" if least else "a positive finite number"
        raise ValueError(f"{name} must be {what}, got {value!r}")
    return float(value)


MIN_FEATURE_SIGMA = 1e-30
"""Smallest ``sigma_normal`` / ``sigma_albedo``: the guide ``feature / sigma`` is float32, and
differences of up to 2 over a smaller scale overflow it (every weight then NaN)."""


def _kernel(kernel_size: int | None, sigma_space: float) -> int:
    """``kernel_size``, validated, or ``2 ceil(3 sigma) + 1`` (the window covers +-3 sigma)."""
    if kernel_size is None:
        return 2 * math.ceil(3.0 * sigma_space) + 1
    if isinstance(kernel_size, bool) or not isinstance(kernel_size, int) or kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size must be a positive odd integer, got {kernel_size!r}")
    return kernel_size


def _border(border_type: str) -> str:
    if border_type not in _BORDERS:
        raise ValueError(f"unknown border_type {border_type!r}: expected one of {', '.join(map(repr, _BORDERS))}")
    return border_type


def gaussian_blur(
    noisy: torch.Tensor,
    sigma: float = 2.0,
    kernel_size: int | None = None,
    border_type: str = "reflect",
) -> torch.Tensor:
    """Gaussian blur of a noisy HDR image: the no-feature baseline.

    Each channel is convolved with a normalised Gaussian of standard deviation ``sigma`` pixels
    (:func:`kornia.filters.gaussian_blur2d`, separable). Linear in ``noisy``; blurs across every
    edge.

    Args:
        noisy: ``(H, W, 3)`` or ``(B, 3, H, W)`` floating HDR image.
        sigma: Standard deviation in pixels (both axes), positive.
        kernel_size: Window size in pixels, a positive odd integer; default
            ``2 ceil(3 sigma) + 1``.
        border_type: ``"reflect"``, ``"replicate"``, ``"constant"`` or ``"circular"``
            (``"constant"`` pads with zeros, which count in the average: pixels within the
            kernel's reach of the border are darkened, and their weights no longer sum to 1).

    Returns:
        The blurred image, with the shape, dtype and device of ``noisy``.

    Raises:
        ValueError: On a bad shape, a non-floating dtype, a NaN/Inf value (naming the first one),
            or a bad ``sigma``, ``kernel_size`` or ``border_type``.

    Example:
        >>> out = gaussian_blur(torch.ones(16, 16, 3), sigma=1.5)
        >>> bool(torch.allclose(out, torch.ones(16, 16, 3)))
        True
    """
    x, batched = as_nchw(noisy, "noisy")
    sigma = _positive(sigma, "sigma")
    k = _kernel(kernel_size, sigma)
    x = x.to(_work_dtype(noisy.dtype))
    out = kornia.filters.gaussian_blur2d(x, (k, k), (sigma, sigma), border_type=_border(border_type))
    return _from_nchw(out, batched, noisy.dtype)


def joint_bilateral(
    noisy: torch.Tensor,
    normal: torch.Tensor,
    albedo: torch.Tensor,
    sigma_space: float = 2.0,
    sigma_normal: float = 0.1,
    sigma_albedo: float = 0.05,
    kernel_size: int | None = None,
    demodulate: bool = True,
    eps: float = 1e-3,
    border_type: str = "reflect",
) -> torch.Tensor:
    """Joint bilateral filter guided by normal and albedo buffers (albedo-demodulated by default).

    Neighbour ``q`` of pixel ``p`` gets the weight::

        w(p, q) = g(|p - q|; sigma_space) * exp(-|n_p - n_q|^2 / (2 sigma_normal^2)
                                               - |a_p - a_q|^2 / (2 sigma_albedo^2))

    with ``g`` the Gaussian of :func:`kornia.filters.gaussian_blur2d` over a
    ``kernel_size x kernel_size`` window, and ``out_p = sum_q w(p, q) x_q / sum_q w(p, q)``.

    kornia's :func:`~kornia.filters.joint_bilateral_blur` has a single ``sigma_color`` for the
    whole guidance image, so the guide passed to it is the 6-channel stack
    ``[normal / sigma_normal, albedo / sigma_albedo]`` with ``sigma_color = 1`` and the ``'l2'``
    colour distance: its squared distance is exactly the sum of the two scaled squared
    differences above, i.e. the product of a normal weight and an albedo weight, each with its
    own scale. (kornia lets the guide have its own channel count, checked with the pinned
    kornia 0.9.2; only its batch and ``(H, W)`` must match the input's.) The noisy image itself is *not* part of the guide: its
    HDR noise would make the weights, and hence the output, depend on the noise.

    With ``demodulate=True`` (default) the filter averages the *irradiance-like* image
    ``x = noisy / (albedo + eps)`` and multiplies the result back by ``albedo + eps``, per
    channel (the ``albedo + eps`` convention of e.g. KPCN, Bako et al. 2017): texture detail of
    the albedo is restored instead of being blurred (exactly up to a relative ``O(eps / albedo)``
    under smooth lighting), and neighbours with different albedo but the same lighting still help
    each other as far as the albedo weight allows. ``eps`` keeps the division finite at black
    albedo, where the radiance of a diffuse surface is 0 and stays 0; the same ``eps`` is
    multiplied back, so a constant-albedo region is filtered exactly as without demodulation.
    With ``demodulate=False`` the noisy radiance is filtered directly.

    Whatever the options, the output is linear in ``noisy`` (the weights come from the buffers
    only): the filter adds no bias through the noise; its bias is the blur of the true signal
    between neighbours of similar normal and albedo (see the module docstring).

    Args:
        noisy: ``(H, W, 3)`` or ``(B, 3, H, W)`` floating HDR image (any non-negative range).
        normal: Shading normals, same shape as ``noisy``, finite (unit length expected, not
            required; e.g. zero for background pixels).
        albedo: Diffuse albedo, same shape as ``noisy``, finite and non-negative.
        sigma_space: Spatial standard deviation in pixels, positive.
        sigma_normal: Scale of normal differences, positive (``|n_p - n_q| = 2 sin(angle / 2)``:
            0.1 gives weight ``exp(-1/2)`` at about 5.7 degrees, ~0 across a 90 degree edge).
        sigma_albedo: Scale of albedo differences (Euclidean over RGB), positive.
        kernel_size: Window size in pixels, a positive odd integer; default
            ``2 ceil(3 sigma_space) + 1``.
        demodulate: Filter ``noisy / (albedo + eps)`` and remultiply (default), or filter
            ``noisy`` directly.
        eps: Positive offset added to the albedo for demodulation.
        border_type: ``"reflect"``, ``"replicate"``, ``"constant"`` or ``"circular"``.

    Returns:
        The filtered image, with the shape, dtype and device of ``noisy``.

    Raises:
        ValueError: On a bad shape, mismatched buffer shapes, a non-floating dtype, a NaN/Inf
            value (naming the tensor and first bad index), a negative albedo, or a bad sigma,
            ``eps``, ``kernel_size`` or ``border_type``.

    Example:
        >>> noisy = torch.ones(16, 16, 3)
        >>> normal = torch.zeros(16, 16, 3); normal[..., 2] = 1
        >>> out = joint_bilateral(noisy, normal, torch.full((16, 16, 3), 0.5))
        >>> bool(torch.allclose(out, noisy))
        True
    """
    x, batched = as_nchw(noisy, "noisy")
    for name, buf in (("normal", normal), ("albedo", albedo)):
        if isinstance(buf, torch.Tensor) and buf.shape != noisy.shape:
            raise ValueError(f"{name} must have the shape of noisy {tuple(noisy.shape)}, got {tuple(buf.shape)}")
    n, _ = as_nchw(normal, "normal")
    a, _ = as_nchw(albedo, "albedo")
    if bool((a < 0).any()):
        first = tuple(int(i) for i in torch.nonzero(albedo < 0)[0])
        raise ValueError(f"albedo must be non-negative; {float(albedo[first])} at index {first}")
    sigma_space = _positive(sigma_space, "sigma_space")
    sigma_normal = _positive(sigma_normal, "sigma_normal", MIN_FEATURE_SIGMA)
    sigma_albedo = _positive(sigma_albedo, "sigma_albedo", MIN_FEATURE_SIGMA)
    eps = _positive(eps, "eps")
    k = _kernel(kernel_size, sigma_space)
    border_type = _border(border_type)

    dtype = _work_dtype(noisy.dtype)
    if demodulate and dtype != torch.float64 and float(x.abs().max()) / eps > torch.finfo(dtype).max / 16:
        dtype = torch.float64  # (x / (albedo + eps) would overflow the working precision: 1e36 / 1e-3 is Inf in float32)
    x = x.to(dtype)
    n = n.to(device=x.device, dtype=dtype)
    a = a.to(device=x.device, dtype=dtype)
    guide = torch.cat((n / sigma_normal, a / sigma_albedo), dim=1)  # (B, 6, H, W)
    scale = a + eps if demodulate else None  # (B, 3, H, W)
    signal = x / scale if scale is not None else x
    out = kornia.filters.joint_bilateral_blur(
        signal, guide, (k, k), 1.0, (sigma_space, sigma_space), border_type=border_type, color_distance_type="l2"
    )
    if scale is not None:
        out = out * scale
    return _from_nchw(out, batched, noisy.dtype)
