"""The PNG preview's automatic exposure: the demo's ground keeps its shading instead of clipping to white."""

from __future__ import annotations

import math
import zlib
from pathlib import Path

import numpy as np
import pytest

from torch_affinity.cli import main
from torch_affinity.io.exr import read_exr
from torch_affinity.io.png import PNG_SIGNATURE, auto_exposure, to_srgb8

DEMO_SCENE = """\
[environment]
file = "env.exr"
[[mesh]]
file = "scene.glb"
albedo = [0.8, 0.8, 0.8]
[camera]
position = [0, -8, 3]
look_at = [0, 0, 0.5]
up = [0, 0, 1]
fov = 50
width = 48
height = 32
[sampler]
name = "env"
rays = 8
"""


def png_pixels(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 of an RGB PNG written by this package (one IDAT chunk, filter 0)."""
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    W, H = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    start = data.index(b"IDAT") + 4
    length = int.from_bytes(data[start - 8:start - 4], "big")
    rows = np.frombuffer(zlib.decompress(data[start:start + length]), np.uint8).reshape(H, 1 + 3 * W)
    return rows[:, 1:].reshape(H, W, 3)


@pytest.fixture(scope="module")
def demo_render(tmp_path_factory) -> tuple[Path, np.ndarray]:
    """The quick start's demo scene (``example demo``) rendered once: (directory, (H, W) mesh mask)."""
    d = tmp_path_factory.mktemp("demo")
    assert main(["example", str(d)]) == 0
    (d / "demo.toml").write_text(DEMO_SCENE)
    assert main(["render", str(d / "demo.toml"), "--out", str(d / "auto.exr"), "--png", str(d / "auto.png")]) == 0
    mask = read_exr(d / "auto.exr")["albedo.R"] > 0
    assert 0.3 < mask.mean() < 0.95  # ground and sphere below, sky above
    return d, mask


def white_fraction(pixels: np.ndarray, mask: np.ndarray) -> float:
    return float((pixels[mask] >= 250).all(axis=-1).mean())


def test_default_preview_of_demo_is_not_blown_out(demo_render) -> None:
    d, mask = demo_render
    pixels = png_pixels(d / "auto.png")
    assert white_fraction(pixels, mask) < 0.05
    assert 60 < np.median(pixels[mask]) < 235


def test_explicit_exposure_is_used(demo_render) -> None:
    d, mask = demo_render
    assert main(["render", str(d / "demo.toml"), "--out", str(d / "ev0.exr"), "--png", str(d / "ev0.png"), "--exposure", "0"]) == 0
    # Exposure 0 clips the sunlit ground (radiance ~3): what the automatic default avoids.
    assert white_fraction(png_pixels(d / "ev0.png"), mask) > 0.5


def test_auto_exposure_maps_percentile_to_target() -> None:
    rgb = np.zeros((10, 10, 3))
    rgb[..., :] = np.linspace(0.01, 1.0, 100).reshape(10, 10, 1)  # grey: luminance = value
    ev = auto_exposure(rgb, percentile=50.0, target=0.5)
    assert ev == pytest.approx(math.log2(0.5 / np.percentile(rgb[..., 0], 50.0)), rel=1e-12)


def test_auto_exposure_ignores_background_and_non_finite() -> None:
    rgb = np.full((4, 4, 3), 0.5)
    rgb[0] = 1e4  # a bright sky row
    rgb[1, 0] = np.nan
    mask = np.ones((4, 4), bool)
    mask[0] = False
    assert auto_exposure(rgb, mask, percentile=99.0, target=0.5) == pytest.approx(0.0, abs=1e-12)
    assert auto_exposure(rgb, None, percentile=99.0, target=0.5) < -10.0  # the sky would set it
    assert to_srgb8(rgb, auto_exposure(rgb, mask))[1:].max() < 255


def test_auto_exposure_of_black_image_is_zero() -> None:
    assert auto_exposure(np.zeros((3, 5, 3))) == 0.0
    assert auto_exposure(np.zeros((3, 5, 3)), np.zeros((3, 5), bool)) == 0.0


def test_auto_exposure_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="shape"):
        auto_exposure(np.zeros((3, 5)))
    with pytest.raises(ValueError, match="mask"):
        auto_exposure(np.zeros((3, 5, 3)), np.zeros((5, 3), bool))
    with pytest.raises(ValueError, match="percentile"):
        auto_exposure(np.ones((3, 5, 3)), percentile=0.0)
