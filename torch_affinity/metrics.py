"""Error metrics of an HDR image against a reference: MSE, relative MSE, and PSNR / SSIM after tone mapping.

Images are linear HDR radiance (or irradiance) tensors, either one image ``(H, W, 3)`` (channels
last, as the rest of the package stores them) or a batch ``(B, 3, H, W)`` (channels first, as
kornia expects). Any floating dtype is accepted; every metric is computed in float64 and returned
as a float64 tensor: 0-d for an ``(H, W, 3)`` image, ``(B,)`` (one value per image, never pooled
over the batch) for a batch.

Two kinds of metric:

* :func:`mse` and :func:`relative_mse` work on the linear HDR values. ``relative_mse`` is the
  usual figure of merit for Monte Carlo renderings: it weights errors in dark and bright regions
  alike, and for an unbiased estimator it is an estimate of the relative variance per pixel.
* :func:`psnr` and :func:`ssim` (through :func:`kornia.metrics.psnr` and
  :func:`kornia.metrics.ssim`) need a known data range, which HDR images do not have: a single
  firefly or a visible sun of radiance ``1e4`` sets the range, so raw PSNR measures almost only
  the brightest pixels, and SSIM's constants ``c1 = (0.01 L)^2, c2 = (0.03 L)^2`` become so large
  that every other structure is invisible. Both images are therefore first mapped to a bounded
  display range with :func:`tonemap` (``"reinhard"`` by default, see there for the choice).

Example:
    >>> import torch
    >>> from torch_affinity.metrics import relative_mse, psnr, ssim
    >>> ref = torch.full((8, 8, 3), 0.5)
    >>> img = ref + 0.1
    >>> round(float(relative_mse(img, ref)), 6)  # 0.1^2 / (0.5^2 + 0.01)
    0.038462
    >>> float(ssim(ref, ref))
    1.0
"""

from __future__ import annotations

import math

import kornia
import torch

__all__ = ["TONEMAPS", "mse", "psnr", "relative_luminance_errors", "relative_mse", "relative_scale", "ssim", "tonemap"]

TONEMAPS = ("reinhard", "log", "clamp")
"""Tone maps accepted by :func:`tonemap`, :func:`psnr` and :func:`ssim`."""

_F64 = torch.float64


def as_nchw(x: torch.Tensor, name: str) -> tuple[torch.Tensor, bool]:
    """Validate one image or a batch; return it as (B, 3, H, W) (same dtype) and whether it was batched.

    Raises:
        ValueError: not a floating tensor, not ``(H, W, 3)`` / ``(B, 3, H, W)``, empty, or with a
            NaN/Inf value (naming the first one).
    """
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating tensor, got {x.dtype}")
    if x.ndim == 3 and x.shape[2] == 3:
        out, batched = x.permute(2, 0, 1)[None], False
    elif x.ndim == 4 and x.shape[1] == 3:
        out, batched = x, True
    else:
        raise ValueError(f"{name} must have shape (H, W, 3) or (B, 3, H, W), got {tuple(x.shape)}")
    if out.numel() == 0:
        raise ValueError(f"{name} is empty: shape {tuple(x.shape)}")
    bad = ~torch.isfinite(x)
    if bool(bad.any()):
        first = tuple(int(i) for i in torch.nonzero(bad)[0])
        raise ValueError(
            f"{name} has {int(bad.sum())} non-finite values (NaN/Inf); the first is {float(x[first])} at index {first}"
        )
    return out, batched


def _as_batch(img: torch.Tensor, name: str) -> torch.Tensor:
    """:func:`as_nchw` as float64 (B, 3, H, W)."""
    return as_nchw(img, name)[0].detach().to(_F64)


def _pair(img: torch.Tensor, ref: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, bool]:
    """Validate both images; return them as (B, 3, H, W) float64 and whether the input was batched."""
    if isinstance(img, torch.Tensor) and isinstance(ref, torch.Tensor) and img.shape != ref.shape:
        raise ValueError(f"img and ref must have the same shape, got {tuple(img.shape)} and {tuple(ref.shape)}")
    a, b = _as_batch(img, "img"), _as_batch(ref, "ref")
    return a, b.to(a.device), img.ndim == 4


def _out(per_image: torch.Tensor, batched: bool) -> torch.Tensor:
    """(B,) per-image values, or a 0-d tensor for single-image input."""
    return per_image if batched else per_image[0]


def tonemap(x: torch.Tensor, kind: str = "reinhard", exposure: float = 1.0) -> torch.Tensor:
    """Map linear HDR values to a display range, elementwise: ``T(exposure * max(x, 0))``.

    * ``"reinhard"`` (default): ``T(v) = v / (1 + v)``, in ``[0, 1)``. Bounded and parameter
      free, nearly linear in the shadows (``T(v) ~ v`` for small ``v``) and compressive in the
      highlights, where it stays strictly increasing: a firefly still counts, but as an error of
      at most 1 rather than of ``1e4``. This is why it is the default for HDR comparisons.
    * ``"log"``: ``T(v) = log(1 + v)``, in ``[0, inf)``: errors become roughly relative errors for
      ``v >> 1``; unbounded, so the data range must come from the images (see :func:`psnr`).
    * ``"clamp"``: ``T(v) = min(v, 1)``: what a display shows at this exposure. Every error above
      1 is invisible (a firefly of ``1e4`` against a true ``2`` scores 0), so use it only to
      measure what a viewer sees at a chosen ``exposure``, or for images already in ``[0, 1]``
      (with ``exposure=1`` it is then the identity and gives the usual LDR PSNR / SSIM).

    ``exposure`` scales the linear values first: with Reinhard, values near ``1 / exposure`` land
    mid-range (``T = 0.5``). Negative values (not radiances; possible only after signed
    processing) are clamped to 0 before the map.

    Args:
        x: Tensor of any shape and floating dtype.
        kind: ``"reinhard"``, ``"log"`` or ``"clamp"``.
        exposure: Positive finite multiplier applied before the map.

    Returns:
        Tensor of the shape, dtype and device of ``x``.

    Raises:
        ValueError: For an unknown ``kind`` or an ``exposure`` that is not positive and finite.

    Example:
        >>> tonemap(torch.tensor([0.0, 1.0, 3.0]))
        tensor([0.0000, 0.5000, 0.7500])
    """
    if kind not in TONEMAPS:
        raise ValueError(f"unknown tonemap {kind!r}: expected one of {', '.join(repr(k) for k in TONEMAPS)}")
    if not (math.isfinite(exposure) and exposure > 0):
        raise ValueError(f"exposure must be positive and finite, got {exposure}")
    v = (x * exposure).clamp_min(0.0)
    if kind == "reinhard":  # (a value that overflows, or Inf, maps to 1: inf / inf would be NaN)
        return torch.where(torch.isinf(v), 1.0, v / (1.0 + v)).to(v.dtype)
    if kind == "log":
        return torch.log1p(v)
    return v.clamp_max(1.0)


def mse(img: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Mean squared error ``mean((img - ref)^2)`` over pixels and channels, per image.

    Args:
        img: ``(H, W, 3)`` or ``(B, 3, H, W)`` floating image (linear HDR values).
        ref: Reference of the same shape.

    Returns:
        float64 tensor: 0-d for ``(H, W, 3)`` input, ``(B,)`` for a batch.

    Raises:
        ValueError: On a bad or mismatched shape, a non-floating dtype, or a NaN/Inf value (the
            message names the tensor and the first bad index).

    Example:
        >>> float(mse(torch.zeros(4, 4, 3), torch.full((4, 4, 3), 0.5)))
        0.25
    """
    a, b, batched = _pair(img, ref)
    return _out(((a - b) ** 2).mean(dim=(1, 2, 3)), batched)


def relative_mse(img: torch.Tensor, ref: torch.Tensor, eps: float = 1e-2) -> torch.Tensor:
    """Relative mean squared error, per image.

    Convention: the ratio is taken per pixel **and per channel**, against that channel of the
    reference, and then averaged uniformly over all pixels and the three channels::

        relMSE = 1 / (3 H W) * sum_{y, x, c} (img[y, x, c] - ref[y, x, c])^2 / (ref[y, x, c]^2 + eps)

    (the convention of e.g. Rousselle et al. 2011 and the KPCN / NFOR denoising papers; some
    authors divide by the reference's luminance or channel mean instead, which gives different
    numbers on coloured images). For an unbiased renderer and ``eps -> 0`` its expectation is the
    mean relative variance per pixel.

    ``eps`` keeps the ratio finite where the reference is black (a pure ratio would be infinite
    for any error there) and damps the weight of very dark pixels. It is in **squared radiance
    units**: the metric is scale invariant only if ``eps`` scales with the square of the image
    (``relative_mse(s*img, s*ref, s*s*eps) == relative_mse(img, ref, eps)``). The default ``1e-2``
    is the customary value for images whose mid-grey is around 1 (pixels darker than ~0.1 are
    weighted as if their reference were ~0.1).

    Args:
        img: ``(H, W, 3)`` or ``(B, 3, H, W)`` floating image (linear HDR values).
        ref: Reference of the same shape.
        eps: Positive finite regulariser in the denominator (squared radiance units).

    Returns:
        float64 tensor: 0-d for ``(H, W, 3)`` input, ``(B,)`` for a batch.

    Raises:
        ValueError: On a bad or mismatched shape, a non-floating dtype, a NaN/Inf value, or an
            ``eps`` that is not positive and finite.

    Example:
        >>> ref = torch.full((4, 4, 3), 0.5)
        >>> round(float(relative_mse(ref + 0.1, ref)), 6)  # 0.01 / 0.26
        0.038462
    """
    if not (math.isfinite(eps) and eps > 0):
        raise ValueError(f"eps must be positive and finite, got {eps}")
    a, b, batched = _pair(img, ref)
    # (a - b) / sqrt(b^2 + eps), squared: no square of a radiance, which overflows beyond 1e154
    return _out((((a - b) / torch.hypot(b, torch.tensor(math.sqrt(eps), dtype=b.dtype))) ** 2).mean(dim=(1, 2, 3)), batched)


def relative_luminance_errors(estimate: torch.Tensor, reference: torch.Tensor, dark: float = 1e-2) -> torch.Tensor:
    """Per-point relative squared luminance errors, regularised for dark points.

    ``(lum(est) - lum(ref))^2 / (lum(ref)^2 + dark * mean(lum(ref)^2))``: the benchmarks' relative
    MSE (its mean) of irradiance estimates at shading points or pixels; the ``dark`` term keeps
    points in full shadow (reference 0) from dividing by zero (a reference black everywhere has
    no scale: see :func:`relative_scale`).

    Args:
        estimate, reference: (..., 3) float RGB of the same shape.
        dark: regulariser, relative to the mean squared reference luminance.

    Returns:
        (...) float64 errors.

    Raises:
        ValueError: different shapes or a last dimension other than 3.
    """
    if estimate.shape != reference.shape or estimate.shape[-1:] != (3,):
        raise ValueError(f"estimate and reference must both be (..., 3), got {tuple(estimate.shape)} and {tuple(reference.shape)}")
    from .envmap import luminance

    e, r = luminance(estimate.to(_F64)), luminance(reference.to(_F64))
    return (e - r) ** 2 / relative_scale(r, dark)


def relative_scale(reference_luminance: torch.Tensor, dark: float = 1e-2) -> torch.Tensor:
    """The denominator (...) float64 of :func:`relative_luminance_errors` for reference luminances
    (...): ``lum^2 + dark * mean(lum^2)`` (to put other squared quantities, such as variances,
    on the same relative scale); 1 for a reference that is black everywhere, which has no scale
    (the errors are then the squared differences themselves, 0 for a black estimate)."""
    r = reference_luminance.to(_F64)
    mean_square = float((r * r).mean()) if r.numel() else 0.0
    if mean_square == 0.0:
        return torch.ones_like(r)
    return r * r + dark * mean_square


def _peaks(t_ref: torch.Tensor, kind: str, peak: float | None) -> list[float]:
    """Per-image data range of tone-mapped (B, 3, H, W) references."""
    if peak is not None:
        if not (math.isfinite(peak) and peak > 0):
            raise ValueError(f"peak must be positive and finite, got {peak}")
        return [float(peak)] * t_ref.shape[0]
    if kind in ("reinhard", "clamp"):
        return [1.0] * t_ref.shape[0]
    peaks = t_ref.amax(dim=(1, 2, 3)).tolist()
    for i, p in enumerate(peaks):
        if not p > 0:
            raise ValueError(
                f"ref image {i} is black after the 'log' tonemap, so it gives no data range: pass peak explicitly"
            )
    return peaks


def psnr(
    img: torch.Tensor,
    ref: torch.Tensor,
    peak: float | None = None,
    tonemap: str = "reinhard",
    exposure: float = 1.0,
) -> torch.Tensor:
    """Peak signal-to-noise ratio in dB of the tone-mapped images, per image.

    Both images go through :func:`tonemap` (``kind=tonemap``, same ``exposure``), then
    :func:`kornia.metrics.psnr` computes ``10 log10(peak^2 / MSE)`` of each image pair. Raw PSNR
    on HDR values is not offered: its data range would be set by the brightest pixel (see the
    module docstring).

    The data range ``peak`` defaults to the range of the tone map: ``1`` for ``"reinhard"`` (whose
    values lie in ``[0, 1)``) and ``"clamp"``; for ``"log"`` (unbounded) the maximum of each
    tone-mapped reference. Identical images give ``+inf`` (no cap).

    Args:
        img: ``(H, W, 3)`` or ``(B, 3, H, W)`` floating image (linear HDR values).
        ref: Reference of the same shape.
        peak: Data range of the tone-mapped values, positive; ``None`` for the default above.
        tonemap: ``"reinhard"``, ``"log"`` or ``"clamp"``.
        exposure: Multiplier applied to both images before the tone map.

    Returns:
        float64 tensor in dB: 0-d for ``(H, W, 3)`` input, ``(B,)`` for a batch.

    Raises:
        ValueError: On a bad or mismatched shape, a non-floating dtype, a NaN/Inf value, an
            unknown tone map, a bad ``exposure`` or ``peak``, or (``"log"`` with ``peak=None``) a
            black reference.

    Example:
        >>> ref = torch.full((4, 4, 3), 0.25, dtype=torch.float64)
        >>> round(float(psnr(ref + 0.1, ref, tonemap="clamp")), 6)  # 10 log10(1 / 0.1^2)
        20.0
    """
    a, b, batched = _pair(img, ref)
    ta, tb = _tonemap_pair(a, b, tonemap, exposure)
    peaks = _peaks(tb, tonemap, peak)
    values = [kornia.metrics.psnr(ta[i], tb[i], peaks[i]) for i in range(a.shape[0])]
    return _out(torch.stack(values).to(_F64), batched)


def ssim(
    img: torch.Tensor,
    ref: torch.Tensor,
    window: int = 11,
    peak: float | None = None,
    tonemap: str = "reinhard",
    exposure: float = 1.0,
) -> torch.Tensor:
    """Mean structural similarity of the tone-mapped images, per image.

    Both images go through :func:`tonemap`; :func:`kornia.metrics.ssim` computes the SSIM map
    (Gaussian window of ``sigma = 1.5`` and ``window`` taps, ``'same'`` reflect padding,
    ``c1 = (0.01 peak)^2``, ``c2 = (0.03 peak)^2``, no extra denominator term), which is averaged
    over pixels and channels. ``peak`` defaults as in :func:`psnr`. Identical images give 1 (to
    rounding); the value lies in ``[-1, 1]``.

    Args:
        img: ``(H, W, 3)`` or ``(B, 3, H, W)`` floating image (linear HDR values).
        ref: Reference of the same shape.
        window: Gaussian window size in pixels, a positive odd integer.
        peak: Data range of the tone-mapped values, positive; ``None`` for the default.
        tonemap: ``"reinhard"``, ``"log"`` or ``"clamp"``.
        exposure: Multiplier applied to both images before the tone map.

    Returns:
        float64 tensor: 0-d for ``(H, W, 3)`` input, ``(B,)`` for a batch.

    Raises:
        ValueError: As :func:`psnr`, and for a ``window`` that is not a positive odd integer.

    Example:
        >>> ref = torch.rand(16, 16, 3, generator=torch.Generator().manual_seed(0))
        >>> float(ssim(ref, ref))
        1.0
    """
    if isinstance(window, bool) or not isinstance(window, int) or window < 1 or window % 2 == 0:
        raise ValueError(f"window must be a positive odd integer, got {window!r}")
    a, b, batched = _pair(img, ref)
    ta, tb = _tonemap_pair(a, b, tonemap, exposure)
    peaks = _peaks(tb, tonemap, peak)
    values = [
        kornia.metrics.ssim(ta[i : i + 1], tb[i : i + 1], window, max_val=peaks[i], eps=0.0).mean()
        for i in range(a.shape[0])
    ]
    return _out(torch.stack(values).to(_F64), batched)


def _tonemap_pair(a: torch.Tensor, b: torch.Tensor, kind: str, exposure: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Both images through :func:`tonemap` (module level: ``psnr``/``ssim`` shadow the name)."""
    return tonemap(a, kind, exposure), tonemap(b, kind, exposure)
