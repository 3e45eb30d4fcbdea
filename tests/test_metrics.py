"""Image metrics against hand-computed values, and the baseline denoisers on a piecewise-constant scene.

1. Metrics: identical images, a constant offset (every value computed by hand below), the
   per-channel relative-MSE convention and its ``eps``, the tone maps, batches, bad input.
2. Denoisers: on a synthetic scene of four constant regions (a normal edge and an albedo edge)
   with exact normal/albedo buffers, the joint bilateral filter reduces the relative MSE by a
   clear factor and keeps both sides of every edge at their own means (the Gaussian baseline is
   the negative control); shape/dtype are preserved and results are seeded and deterministic.
"""

from __future__ import annotations

import math

import pytest
import torch

from torch_affinity.denoise import gaussian_blur, joint_bilateral
from torch_affinity.metrics import TONEMAPS, mse, psnr, relative_mse, ssim, tonemap

F64 = torch.float64
DTYPES = [torch.float32, torch.float64]
# Identity checks: float32 rounding of the tone-mapped values and of kornia's filtered moments.
TOL = {torch.float32: 1e-5, torch.float64: 1e-12}


def hdr_image(seed: int, shape: tuple[int, ...] = (16, 16, 3), dtype: torch.dtype = F64) -> torch.Tensor:
    """Log-normal HDR values spanning several decades (a few above 10)."""
    gen = torch.Generator().manual_seed(seed)
    return torch.exp(2.0 * torch.randn(shape, generator=gen, dtype=F64)).to(dtype)


# --------------------------------------------------------------------------------------------
# 1. Metrics


@pytest.mark.parametrize("dtype", DTYPES)
def test_identical_images(dtype: torch.dtype) -> None:
    ref = hdr_image(0, dtype=dtype)
    assert float(mse(ref, ref)) == 0.0
    assert float(relative_mse(ref, ref)) == 0.0
    for kind in TONEMAPS:
        assert psnr(ref, ref, tonemap=kind).item() == math.inf  # documented: no cap
        assert abs(float(ssim(ref, ref, tonemap=kind)) - 1.0) < TOL[dtype]
    for metric in (mse, relative_mse, psnr, ssim):
        assert metric(ref, ref).dtype == F64 and metric(ref, ref).shape == ()


C, D = 0.25, 0.1  # constant reference and offset


def reinhard(v: float) -> float:
    return v / (1.0 + v)


def test_constant_offset_mse_and_relative_mse() -> None:
    ref = torch.full((8, 12, 3), C, dtype=F64)
    img = ref + D
    assert float(mse(img, ref)) == pytest.approx(D * D, rel=1e-12)  # 0.01
    assert float(relative_mse(img, ref)) == pytest.approx(D * D / (C * C + 1e-2), rel=1e-12)  # 0.01 / 0.0725
    assert float(relative_mse(img, ref, eps=1e-4)) == pytest.approx(D * D / (C * C + 1e-4), rel=1e-12)
    assert float(mse(ref, img)) == float(mse(img, ref))  # symmetric; relative_mse is not
    assert float(relative_mse(ref, img)) == pytest.approx(D * D / ((C + D) ** 2 + 1e-2), rel=1e-12)


def test_constant_offset_psnr_per_tonemap() -> None:
    ref = torch.full((8, 12, 3), C, dtype=F64)
    img = ref + D
    # clamp at exposure 1: values below 1 untouched, peak 1: 10 log10(1 / 0.1^2) = 20 dB.
    assert float(psnr(img, ref, tonemap="clamp")) == pytest.approx(20.0, abs=1e-9)
    # Reinhard: difference 0.35 / 1.35 - 0.25 / 1.25 = 0.0592593, peak 1.
    delta = reinhard(C + D) - reinhard(C)
    assert float(psnr(img, ref)) == pytest.approx(-20.0 * math.log10(delta), abs=1e-9)
    assert float(psnr(img, ref)) == pytest.approx(24.5449, abs=1e-4)  # the same, written out
    # log: difference log(1.35 / 1.25), default peak = max of the tone-mapped reference log(1.25).
    delta = math.log((1 + C + D) / (1 + C))
    assert float(psnr(img, ref, tonemap="log")) == pytest.approx(20 * math.log10(math.log1p(C) / delta), abs=1e-9)
    # Explicit peak and exposure: exposure 2 maps 0.25 -> 0.5 and 0.35 -> 0.7.
    delta = reinhard(2 * (C + D)) - reinhard(2 * C)
    expected = 10 * math.log10(4.0 / delta**2)
    assert float(psnr(img, ref, peak=2.0, exposure=2.0)) == pytest.approx(expected, abs=1e-9)


def test_constant_offset_ssim_of_flat_images() -> None:
    # Flat images: every local variance and covariance is 0 (reflect padding keeps them flat), so
    # SSIM = (2 mx my + c1) / (mx^2 + my^2 + c1) with c1 = (0.01 peak)^2, the same at every pixel.
    ref = torch.full((16, 16, 3), C, dtype=F64)
    img = ref + D
    for kind, f in (("reinhard", reinhard), ("clamp", lambda v: min(v, 1.0))):
        mx, my, c1 = f(C + D), f(C), 1e-4
        expected = (2 * mx * my + c1) / (mx * mx + my * my + c1)
        assert float(ssim(img, ref, tonemap=kind)) == pytest.approx(expected, abs=1e-12)
        assert float(ssim(img, ref, window=5, tonemap=kind)) == pytest.approx(expected, abs=1e-12)


def test_relative_mse_is_per_channel_then_averaged() -> None:
    ref = torch.tensor([1.0, 2.0, 0.0], dtype=F64).expand(4, 4, 3)
    err = torch.tensor([0.1, 0.2, 0.3], dtype=F64)
    img = ref + err
    per_channel = [0.1**2 / (1 + 1e-2), 0.2**2 / (4 + 1e-2), 0.3**2 / (0 + 1e-2)]
    assert float(relative_mse(img, ref)) == pytest.approx(sum(per_channel) / 3, rel=1e-12)
    # Not the luminance or channel-mean convention: a black channel dominates through eps.
    mean_ref = 1.0
    assert float(relative_mse(img, ref)) != pytest.approx(float((err**2).mean()) / (mean_ref**2 + 1e-2), rel=1e-3)


def test_relative_mse_scales_with_eps() -> None:
    ref, img = hdr_image(1), hdr_image(2)
    s = 7.5
    assert float(relative_mse(s * img, s * ref, eps=s * s * 1e-2)) == pytest.approx(float(relative_mse(img, ref)), rel=1e-12)
    assert float(relative_mse(s * img, s * ref)) != pytest.approx(float(relative_mse(img, ref)), rel=1e-3)


def test_tonemap_values() -> None:
    x = torch.tensor([0.0, 1.0, 3.0, 1e30, -2.0], dtype=F64)
    assert torch.equal(tonemap(x, "reinhard"), torch.tensor([0.0, 0.5, 0.75, 1.0, 0.0], dtype=F64))
    assert bool((tonemap(torch.tensor([1e6], dtype=F64)) < 1).all())  # strictly below 1 for finite values
    assert torch.allclose(tonemap(x, "log"), torch.log1p(x.clamp_min(0)), rtol=1e-15, atol=0)
    assert torch.equal(tonemap(x, "clamp"), torch.tensor([0.0, 1.0, 1.0, 1.0, 0.0], dtype=F64))
    y = hdr_image(3)
    for kind in TONEMAPS:
        assert torch.allclose(tonemap(y, kind, exposure=0.3), tonemap(0.3 * y, kind), rtol=1e-15, atol=0)
        assert tonemap(y.float(), kind).dtype == torch.float32
    with pytest.raises(ValueError, match="unknown tonemap 'gamma'"):
        tonemap(y, "gamma")
    with pytest.raises(ValueError, match="exposure must be positive"):
        tonemap(y, exposure=0.0)


def test_clamp_hides_highlight_errors_reinhard_does_not() -> None:
    ref = torch.full((8, 8, 3), 2.0, dtype=F64)
    img = torch.full((8, 8, 3), 5.0, dtype=F64)
    assert psnr(img, ref, tonemap="clamp").item() == math.inf  # both clamp to 1: invisible
    assert float(ssim(img, ref, tonemap="clamp")) == 1.0
    expected = -20 * math.log10(reinhard(5.0) - reinhard(2.0))  # 5/6 - 2/3 = 1/6
    assert float(psnr(img, ref)) == pytest.approx(expected, abs=1e-9)
    # At exposure 0.1 the clamp no longer saturates: 10 log10(1 / 0.3^2).
    assert float(psnr(img, ref, tonemap="clamp", exposure=0.1)) == pytest.approx(-20 * math.log10(0.3), abs=1e-9)


def test_a_firefly_costs_a_bounded_error_after_reinhard() -> None:
    ref = torch.ones(16, 16, 3, dtype=F64)
    img = ref.clone()
    img[3, 4] = 1e4  # one firefly pixel, all channels
    delta = reinhard(1e4) - reinhard(1.0)
    expected = -10 * math.log10(delta**2 / 256)  # MSE: one pixel of 256
    assert float(psnr(img, ref)) == pytest.approx(expected, abs=1e-9)  # ~30 dB, not ~-54 dB
    assert float(mse(img, ref)) == pytest.approx((1e4 - 1) ** 2 / 256, rel=1e-12)


def test_batches_give_one_value_per_image() -> None:
    ref = hdr_image(4, (3, 3, 12, 10))
    img = hdr_image(5, (3, 3, 12, 10))
    for metric in (mse, relative_mse, psnr, ssim):
        batch = metric(img, ref)
        assert batch.shape == (3,) and batch.dtype == F64
        for b in range(3):
            single = metric(img[b].permute(1, 2, 0), ref[b].permute(1, 2, 0))
            assert float(batch[b]) == pytest.approx(float(single), rel=1e-12, abs=1e-15), metric.__name__
    # PSNR of image 1 is independent of image 0 (not pooled over the batch).
    img2 = img.clone()
    img2[0] = ref[0]
    assert psnr(img2, ref)[0].item() == math.inf and math.isfinite(psnr(img2, ref)[1].item())


def test_log_peak_defaults_and_black_reference() -> None:
    ref = hdr_image(6)
    img = hdr_image(7)
    peak = float(torch.log1p(ref).max())
    assert float(psnr(img, ref, tonemap="log")) == pytest.approx(float(psnr(img, ref, tonemap="log", peak=peak)), rel=1e-12)
    with pytest.raises(ValueError, match="black after the 'log' tonemap"):
        psnr(img, torch.zeros_like(ref), tonemap="log")
    assert math.isfinite(float(psnr(img, torch.zeros_like(ref), tonemap="log", peak=1.0)))


@pytest.mark.parametrize(
    "img, ref, message",
    [
        (torch.zeros(8, 8), torch.zeros(8, 8), r"img must have shape \(H, W, 3\) or \(B, 3, H, W\), got \(8, 8\)"),
        (torch.zeros(8, 8, 4), torch.zeros(8, 8, 4), r"got \(8, 8, 4\)"),
        (torch.zeros(2, 4, 8, 8), torch.zeros(2, 4, 8, 8), r"got \(2, 4, 8, 8\)"),
        (torch.zeros(8, 8, 3), torch.zeros(8, 9, 3), r"same shape, got \(8, 8, 3\) and \(8, 9, 3\)"),
        (torch.zeros(0, 8, 3), torch.zeros(0, 8, 3), "img is empty"),
        (torch.zeros(8, 8, 3, dtype=torch.int64), torch.zeros(8, 8, 3), "img must be a floating tensor"),
    ],
)
def test_bad_shapes_raise(img: torch.Tensor, ref: torch.Tensor, message: str) -> None:
    for metric in (mse, relative_mse, psnr, ssim):
        with pytest.raises(ValueError, match=message):
            metric(img, ref)


def test_non_finite_inputs_are_named() -> None:
    ref = hdr_image(8)
    img = ref.clone()
    img[2, 5, 1] = float("nan")
    for metric in (mse, relative_mse, psnr, ssim):
        with pytest.raises(ValueError, match=r"img has 1 non-finite values \(NaN/Inf\); the first is nan at index \(2, 5, 1\)"):
            metric(img, ref)
    bad_ref = ref.clone()
    bad_ref[0, 0, 0] = float("inf")
    bad_ref[7, 1, 2] = float("-inf")
    with pytest.raises(ValueError, match=r"ref has 2 non-finite values .* inf at index \(0, 0, 0\)"):
        relative_mse(ref, bad_ref)


def test_bad_parameters_raise() -> None:
    ref = hdr_image(9)
    with pytest.raises(ValueError, match="eps must be positive"):
        relative_mse(ref, ref, eps=0.0)
    with pytest.raises(ValueError, match="peak must be positive"):
        psnr(ref, ref, peak=-1.0)
    with pytest.raises(ValueError, match="unknown tonemap"):
        ssim(ref, ref, tonemap="aces")
    for window in (4, 0, 3.0):
        with pytest.raises(ValueError, match="window must be a positive odd integer"):
            ssim(ref, ref, window=window)


# --------------------------------------------------------------------------------------------
# 2. Denoisers on a piecewise-constant scene


H, W = 64, 64
EDGE_COL, EDGE_ROW = 32, 32  # normal edge between columns 31 | 32, albedo edge between rows 31 | 32
ALBEDO_TOP = torch.tensor([0.8, 0.8, 0.8], dtype=F64)
ALBEDO_BOTTOM = torch.tensor([0.2, 0.4, 0.6], dtype=F64)
E_LEFT, E_RIGHT = 1.0, 3.0  # irradiance of the +Z-facing (left) and +X-facing (right) halves
SPP = 64  # the noise of a 64-sample mean of exponential per-sample values: relative std 1/8


def scene(dtype: torch.dtype = F64) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(clean, normal, albedo), each (H, W, 3): four constant regions with exact buffers."""
    normal = torch.zeros(H, W, 3, dtype=F64)
    normal[:, :EDGE_COL, 2] = 1.0
    normal[:, EDGE_COL:, 0] = 1.0
    albedo = torch.empty(H, W, 3, dtype=F64)
    albedo[:EDGE_ROW] = ALBEDO_TOP
    albedo[EDGE_ROW:] = ALBEDO_BOTTOM
    irradiance = torch.full((H, W, 1), E_LEFT, dtype=F64)
    irradiance[:, EDGE_COL:] = E_RIGHT
    return (albedo * irradiance).to(dtype), normal.to(dtype), albedo.to(dtype)


def noisy_image(clean: torch.Tensor, seed: int) -> torch.Tensor:
    """``clean`` times the mean of SPP Exp(1) draws per pixel and channel (unbiased, heavy-ish tailed)."""
    gen = torch.Generator().manual_seed(seed)
    noise = torch.empty((SPP, *clean.shape), dtype=F64).exponential_(generator=gen).mean(0)
    return (clean.to(F64) * noise).to(clean.dtype)


@pytest.mark.parametrize("dtype", DTYPES)
def test_joint_bilateral_reduces_relative_mse(dtype: torch.dtype) -> None:
    clean, normal, albedo = scene(dtype)
    noisy = noisy_image(clean, seed=0)
    before = float(relative_mse(noisy, clean))
    after = float(relative_mse(joint_bilateral(noisy, normal, albedo, sigma_space=2.0), clean))
    blurred = float(relative_mse(gaussian_blur(noisy, sigma=2.0), clean))
    # About 1/SPP before; a 2-pixel Gaussian window averages ~4 pi sigma^2 = 50 pixels inside a
    # region, fewer at the edges: the factor is ~36 (at least 36 over 100 seeds).
    assert before == pytest.approx(1 / SPP, rel=0.1)
    assert after < before / 20, (before, after)
    assert after < blurred / 5, (after, blurred)  # the Gaussian pays for blurring the edges


@pytest.mark.parametrize("demodulate", [True, False])
@pytest.mark.parametrize("dtype", DTYPES)
def test_joint_bilateral_keeps_a_clean_piecewise_constant_image(dtype: torch.dtype, demodulate: bool) -> None:
    """No weight crosses the normal or the albedo edge: the clean image comes back (to rounding)."""
    clean, normal, albedo = scene(dtype)
    out = joint_bilateral(clean, normal, albedo, sigma_space=3.0, demodulate=demodulate)
    torch.testing.assert_close(out, clean, rtol=TOL[dtype], atol=0)
    # Negative control: the Gaussian mixes the two sides of the normal edge.
    blurred = gaussian_blur(clean, sigma=3.0)
    assert float((blurred[:EDGE_ROW, EDGE_COL - 1] - clean[:EDGE_ROW, EDGE_COL - 1]).abs().max()) > 0.5


def test_joint_bilateral_edge_columns_keep_their_own_means() -> None:
    clean, normal, albedo = scene()
    noisy = noisy_image(clean, seed=1)
    out = joint_bilateral(noisy, normal, albedo, sigma_space=2.0)
    blurred = gaussian_blur(noisy, sigma=2.0)
    top, bottom = slice(0, EDGE_ROW), slice(EDGE_ROW, H)
    for rows in (top, bottom):
        for col in (EDGE_COL - 1, EDGE_COL):  # the last column of one side and the first of the other
            truth = clean[rows, col].mean(0)  # (3,)
            # Each pixel here averages ~25 same-side pixels of relative std 1/8; the relative error of
            # the mean over 32 correlated rows has a standard deviation of 1.1% (measured over 100
            # seeds; the filter is linear and exact on the clean image, so it is pure noise):
            # 5% is 4.5 standard deviations.
            rel = (out[rows, col].mean(0) - truth).abs() / truth
            assert float(rel.max()) < 0.05, (rows, col, out[rows, col].mean(0), truth)
            # The Gaussian pulls each side 20-80% of the way towards the other one.
            rel_blur = (blurred[rows, col].mean(0) - truth).abs() / truth
            assert float(rel_blur.min()) > 0.15, (rows, col, rel_blur)
    # The same across the albedo edge (rows 31 | 32), away from the normal edge.
    for row in (EDGE_ROW - 1, EDGE_ROW):
        truth = clean[row, :EDGE_COL].mean(0)
        rel = (out[row, :EDGE_COL].mean(0) - truth).abs() / truth
        assert float(rel.max()) < 0.05, (row, out[row, :EDGE_COL].mean(0), truth)


def test_demodulation_restores_albedo_texture() -> None:
    """Constant irradiance under a per-pixel random albedo: demodulation returns the clean image
    (exactly as eps -> 0, to O(eps / albedo) otherwise) even when the albedo weight is too wide to
    separate the texels; filtering the radiance directly blurs the texture."""
    gen = torch.Generator().manual_seed(2)
    albedo = 0.2 + 0.6 * torch.rand(32, 32, 3, generator=gen, dtype=F64)
    normal = torch.zeros(32, 32, 3, dtype=F64)
    normal[..., 2] = 1.0
    clean = 2.5 * albedo
    exact = joint_bilateral(clean, normal, albedo, sigma_albedo=10.0, eps=1e-12)
    torch.testing.assert_close(exact, clean, rtol=1e-10, atol=0)
    out = joint_bilateral(clean, normal, albedo, sigma_albedo=10.0)  # eps = 1e-3, albedo >= 0.2
    torch.testing.assert_close(out, clean, rtol=1e-3 / 0.2, atol=0)
    flat = joint_bilateral(clean, normal, albedo, sigma_albedo=10.0, demodulate=False)
    assert float(relative_mse(flat, clean)) > 100 * float(relative_mse(out, clean)) + 1e-3


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16])
def test_denoisers_preserve_shape_and_dtype(dtype: torch.dtype) -> None:
    clean, normal, albedo = scene(dtype)
    noisy = noisy_image(clean, seed=3)
    for out in (joint_bilateral(noisy, normal, albedo), gaussian_blur(noisy)):
        assert out.shape == noisy.shape and out.dtype == dtype and out.is_contiguous()
        assert bool(torch.isfinite(out).all())
    # (B, 3, H, W): channels first, each image filtered on its own.
    batch = torch.stack([noisy, noisy_image(clean, seed=4)]).permute(0, 3, 1, 2)
    nb = normal.permute(2, 0, 1).expand(2, 3, H, W)
    ab = albedo.permute(2, 0, 1).expand(2, 3, H, W)
    out = joint_bilateral(batch, nb, ab)
    assert out.shape == (2, 3, H, W) and out.dtype == dtype
    single = joint_bilateral(batch[1].permute(1, 2, 0), normal, albedo)
    torch.testing.assert_close(out[1].permute(1, 2, 0), single)
    assert gaussian_blur(batch).shape == (2, 3, H, W)


def test_denoisers_are_deterministic_for_a_seed() -> None:
    clean, normal, albedo = scene()
    a, b, c = noisy_image(clean, 5), noisy_image(clean, 5), noisy_image(clean, 6)
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert torch.equal(joint_bilateral(a, normal, albedo), joint_bilateral(b, normal, albedo))
    assert torch.equal(gaussian_blur(a), gaussian_blur(b))


def test_denoisers_reject_bad_input() -> None:
    clean, normal, albedo = scene()
    with pytest.raises(ValueError, match=r"normal must have the shape of noisy \(64, 64, 3\), got \(64, 63, 3\)"):
        joint_bilateral(clean, normal[:, :63], albedo)
    with pytest.raises(ValueError, match=r"noisy must have shape \(H, W, 3\) or \(B, 3, H, W\)"):
        gaussian_blur(clean[..., :2])
    bad = clean.clone()
    bad[10, 20, 0] = float("nan")
    with pytest.raises(ValueError, match=r"noisy has 1 non-finite values .* at index \(10, 20, 0\)"):
        joint_bilateral(bad, normal, albedo)
    with pytest.raises(ValueError, match="noisy has 1 non-finite"):
        gaussian_blur(bad)
    bad_n = normal.clone()
    bad_n[0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="normal has 1 non-finite"):
        joint_bilateral(clean, bad_n, albedo)
    with pytest.raises(ValueError, match=r"albedo must be non-negative; -0.5 at index \(0, 0, 0\)"):
        neg = albedo.clone()
        neg[0, 0, 0] = -0.5
        joint_bilateral(clean, normal, neg)
    with pytest.raises(ValueError, match="kernel_size must be a positive odd integer"):
        joint_bilateral(clean, normal, albedo, kernel_size=4)
    for tiny in (0.0, 1e-40):  # (1e-40: the float32 guide normal / sigma overflows, every weight NaN)
        with pytest.raises(ValueError, match="sigma_normal must be a finite number above 1e-30"):
            joint_bilateral(clean, normal, albedo, sigma_normal=tiny)
    with pytest.raises(ValueError, match="sigma must be a positive finite number"):
        gaussian_blur(clean, sigma=float("nan"))
    with pytest.raises(ValueError, match="unknown border_type"):
        gaussian_blur(clean, border_type="wrap")


def test_relative_luminance_errors_known_values() -> None:
    from torch_affinity.metrics import relative_luminance_errors

    ref = torch.tensor([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]], dtype=torch.float64)  # luminance 1 and 0
    est = torch.tensor([[1.5, 1.5, 1.5], [0.1, 0.1, 0.1]], dtype=torch.float64)
    err = relative_luminance_errors(est, ref, dark=0.5)  # mean ref lum^2 = 0.5 -> regulariser 0.25
    torch.testing.assert_close(err, torch.tensor([0.25 / 1.25, 0.01 / 0.25], dtype=torch.float64), rtol=1e-12, atol=0)
    with pytest.raises(ValueError, match="3"):
        relative_luminance_errors(est[:, :2], ref[:, :2])


def test_relative_luminance_errors_of_a_black_reference_are_finite() -> None:
    from torch_affinity.metrics import relative_luminance_errors

    black = torch.zeros(4, 3)
    assert torch.equal(relative_luminance_errors(black, black), torch.zeros(4, dtype=torch.float64))
    err = relative_luminance_errors(torch.ones(4, 3), black)  # no scale: the squared difference
    torch.testing.assert_close(err, torch.ones(4, dtype=torch.float64))


def test_extreme_values_give_numbers_not_nan() -> None:
    # Reinhard of a value that overflows in its dtype (or of Inf) is 1, not inf / inf = NaN; the
    # relative MSE of radiances beyond 1e154 no longer squares them (inf / inf before).
    assert tonemap(torch.tensor([float("inf")])).item() == 1.0
    assert tonemap(torch.tensor([40000.0], dtype=torch.float16), exposure=2.0).item() == 1.0
    assert tonemap(torch.tensor([1e30]), exposure=1e9).item() == 1.0
    assert torch.equal(tonemap(torch.tensor([0.0, 1.0, 3.0])), torch.tensor([0.0, 0.5, 0.75]))  # (finite values as before)
    ref = torch.full((4, 4, 3), 1e200, dtype=torch.float64)
    assert relative_mse(2 * ref, ref).item() == pytest.approx(1.0, rel=1e-12)


def test_joint_bilateral_of_a_huge_finite_image_is_finite() -> None:
    # Demodulation divides by albedo + eps: 1e36 / 1e-3 overflowed float32 and the image came back Inf.
    x = torch.full((8, 8, 3), 1e36)
    out = joint_bilateral(x, torch.zeros(8, 8, 3), torch.zeros(8, 8, 3))
    assert out.dtype == torch.float32 and torch.isfinite(out).all()
    assert torch.allclose(out, x, rtol=1e-6)
