import os

import numpy as np
import OpenEXR
import pytest
import torch

from torch_affinity.io.exr import read_exr, read_exr_header, read_rgb_exr, write_exr

H, W = 5, 7


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def hdr_image(rng, shape=(H, W, 3)):
    """Float32 values spanning several orders of magnitude, as in HDR renders."""
    return (rng.random(shape) * 10.0 ** rng.integers(-3, 4, shape)).astype(np.float32)


def test_rgb_round_trip_is_exact(tmp_path, rng):
    rgb = hdr_image(rng)
    path = tmp_path / "img.exr"
    write_exr(path, {"RGB": rgb})

    out = read_rgb_exr(path)
    assert out.dtype == np.float32 and out.shape == (H, W, 3)
    assert out.flags.c_contiguous
    np.testing.assert_array_equal(out, rgb)
    assert set(read_exr(path)) == {"R", "G", "B"}
    assert os.listdir(tmp_path) == ["img.exr"]


def test_channel_names_dtypes_and_uint_round_trip(tmp_path, rng):
    planes = {name: hdr_image(rng, (H, W)) for name in
              ("R", "G", "B", "A", "variance.R", "variance.G", "variance.B")}
    traced = rng.integers(0, 2**32 - 1, (H, W), dtype=np.int64)
    path = tmp_path / "aov.exr"
    write_exr(path, {**planes, "traced": traced})

    out = read_exr(path)
    assert set(out) == set(planes) | {"traced"}
    for name, plane in planes.items():
        assert out[name].dtype == np.float32 and out[name].flags.c_contiguous
        np.testing.assert_array_equal(out[name], plane)
    assert out["traced"].dtype == np.uint32
    np.testing.assert_array_equal(out["traced"], traced)


@pytest.mark.parametrize(
    "view",
    [lambda a: a[:, ::-1], lambda a: a.T, lambda a: a[::-1, ::2],
     lambda a: np.asfortranarray(a)],
    ids=["flipped", "transposed", "strided", "fortran"],
)
def test_non_contiguous_views_round_trip(tmp_path, rng, view):
    base = hdr_image(rng, (2 * H, 2 * W))
    plane = view(base)
    counts = view(np.arange(base.size, dtype=np.uint32).reshape(base.shape))
    assert not plane.flags.c_contiguous
    path = tmp_path / "view.exr"
    write_exr(path, {"Z": plane, "n": counts})

    out = read_exr(path)
    np.testing.assert_array_equal(out["Z"], plane)
    np.testing.assert_array_equal(out["n"], counts)


def test_torch_tensors_including_transposed(tmp_path, rng):
    rgb = torch.from_numpy(hdr_image(rng, (W, H, 3))).transpose(0, 1)
    mask = torch.ones(W, H, dtype=torch.bool).t()
    path = tmp_path / "torch.exr"
    write_exr(path, {"RGB": rgb.requires_grad_(), "mask": mask})

    np.testing.assert_array_equal(read_rgb_exr(path), rgb.detach().numpy())
    np.testing.assert_array_equal(read_exr(path)["mask"], np.ones((H, W), np.uint32))


def test_non_finite_values_are_written(tmp_path):
    plane = np.array([[np.inf, -np.inf, np.nan, 0.0, -0.0]], dtype=np.float32)
    path = tmp_path / "nonfinite.exr"
    write_exr(path, {"Z": plane})
    np.testing.assert_array_equal(read_exr(path)["Z"], plane)


def test_header_round_trip(tmp_path, rng):
    attributes = {"torch_affinity.sampler": "env", "torch_affinity.spp": 64,
                  "torch_affinity.scale": 0.5, "comment": "héllo ✓"}
    path = tmp_path / "hdr.exr"
    write_exr(path, {"RGB": hdr_image(rng)}, header=attributes)

    header = read_exr_header(path)
    for key, value in attributes.items():
        assert header[key] == value and type(header[key]) is type(value)
    assert header["compression"] == OpenEXR.ZIP_COMPRESSION


@pytest.mark.parametrize(
    "header, error",
    [({"n": 2**31}, ValueError), ({"compression": "zip"}, ValueError),
     ({"list": [1, 2]}, TypeError), ({"none": None}, TypeError)],
)
def test_bad_header_is_rejected(tmp_path, header, error):
    with pytest.raises(error):
        write_exr(tmp_path / "x.exr", {"Z": np.zeros((H, W))}, header=header)
    assert os.listdir(tmp_path) == []


def test_half_round_trip(tmp_path, rng):
    rgb = hdr_image(rng)
    path = tmp_path / "half.exr"
    write_exr(path, {"RGB": rgb, "traced": np.ones((H, W), np.int32)}, half=True)

    stored = OpenEXR.File(str(path), separate_channels=True).channels()
    assert stored["R"].type() == OpenEXR.HALF
    assert stored["traced"].type() == OpenEXR.UINT
    out = read_rgb_exr(path)
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, rgb, rtol=2.0**-11, atol=2.0**-24)


@pytest.mark.parametrize(
    "channels, error",
    [({"R": np.zeros((H, W)), "G": np.zeros((H, W + 1))}, ValueError),
     ({"Z": np.zeros((H, W, 2))}, ValueError),
     ({"RGB": np.zeros((H, W, 4))}, ValueError),
     ({"RGB": np.zeros((H, W, 3)), "R": np.zeros((H, W))}, ValueError),
     ({"n": np.full((H, W), -1)}, ValueError),
     ({"n": np.full((H, W), 2**32)}, ValueError),
     ({"Z": np.zeros((H, W), np.complex64)}, TypeError),
     ({}, ValueError)],
    ids=["shape-mismatch", "3d", "rgb-width", "duplicate", "negative", "overflow",
         "complex", "empty"],
)
def test_invalid_channels_leave_nothing_behind(tmp_path, channels, error):
    path = tmp_path / "out.exr"
    with pytest.raises(error):
        write_exr(path, channels)
    assert os.listdir(tmp_path) == []


def test_failed_write_keeps_old_target_and_removes_temp(tmp_path, rng, monkeypatch):
    path = tmp_path / "out.exr"
    old = hdr_image(rng)
    write_exr(path, {"RGB": old})
    seen = []

    def failing_replace(src, dst):
        seen.append(src)
        assert os.path.exists(src) and src.endswith(".exr")
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OSError, match="disk full"):
        write_exr(path, {"RGB": hdr_image(rng)})
    monkeypatch.undo()

    assert seen and os.path.dirname(seen[0]) == str(tmp_path)
    assert os.listdir(tmp_path) == ["out.exr"]
    np.testing.assert_array_equal(read_rgb_exr(path), old)


def test_write_into_missing_directory_fails(tmp_path):
    with pytest.raises(FileNotFoundError, match="x.exr"):
        write_exr(tmp_path / "missing" / "x.exr", {"Z": np.zeros((H, W))})
    assert os.listdir(tmp_path) == []


def test_missing_file_raises_file_not_found(tmp_path):
    path = tmp_path / "missing.exr"
    for read in (read_exr, read_rgb_exr, read_exr_header):
        with pytest.raises(FileNotFoundError, match="missing.exr"):
            read(path)


def test_non_exr_file_raises_value_error(tmp_path):
    path = tmp_path / "notes.exr"
    path.write_text("not an image\n")
    for read in (read_exr, read_rgb_exr, read_exr_header):
        with pytest.raises(ValueError, match="notes.exr"):
            read(path)


def test_truncated_exr_raises_value_error(tmp_path, rng):
    path = tmp_path / "cut.exr"
    write_exr(path, {"RGB": hdr_image(rng)})
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="cut.exr"):
        read_exr(path)


def test_read_rgb_from_separate_channels_with_alpha(tmp_path, rng):
    rgb = hdr_image(rng)
    path = tmp_path / "rgba.exr"
    write_exr(path, {"R": rgb[..., 0], "G": rgb[..., 1], "B": rgb[..., 2],
                     "A": np.ones((H, W)), "variance.R": rgb[..., 0]})
    out = read_rgb_exr(path)
    assert out.shape == (H, W, 3) and out.flags.c_contiguous
    np.testing.assert_array_equal(out, rgb)


def test_read_rgb_from_file_written_interleaved_by_bindings(tmp_path, rng):
    rgba = hdr_image(rng, (H, W, 4))
    path = tmp_path / "interleaved.exr"
    OpenEXR.File({}, {"RGBA": rgba}).write(str(path))
    np.testing.assert_array_equal(read_rgb_exr(path), rgba[..., :3])


def test_read_rgb_with_mixed_pixel_types(tmp_path, rng):
    # The bindings' default RGB grouping refuses mixed HALF/FLOAT channels.
    rgb = hdr_image(rng)
    path = tmp_path / "mixed.exr"
    OpenEXR.File({}, {"R": rgb[..., 0].copy(), "G": rgb[..., 1].astype(np.float16),
                      "B": rgb[..., 2].copy()}).write(str(path))
    out = read_rgb_exr(path)
    np.testing.assert_array_equal(out[..., [0, 2]], rgb[..., [0, 2]])
    np.testing.assert_allclose(out[..., 1], rgb[..., 1], rtol=2.0**-11, atol=2.0**-24)


def test_read_rgb_broadcasts_luminance(tmp_path, rng):
    y = hdr_image(rng, (H, W))
    path = tmp_path / "y.exr"
    write_exr(path, {"Y": y})
    out = read_rgb_exr(path)
    assert out.shape == (H, W, 3) and out.dtype == np.float32 and out.flags.c_contiguous
    for c in range(3):
        np.testing.assert_array_equal(out[..., c], y)


def test_read_rgb_without_colour_channels_names_found(tmp_path):
    path = tmp_path / "depth.exr"
    write_exr(path, {"Z": np.zeros((H, W)), "R": np.zeros((H, W))})
    with pytest.raises(ValueError, match=r"\['R', 'Z'\]"):
        read_rgb_exr(path)


def test_read_rgb_refuses_luminance_chroma_and_partial_windows(tmp_path):
    # Y, RY, BY (a luminance-chroma image) read as grey would lose its colour; a data window
    # smaller than the display window would be stretched over the whole sphere.
    y = np.ones((H, W), np.float32)
    write_exr(tmp_path / "yc.exr", {"Y": y, "RY": y, "BY": y})
    with pytest.raises(ValueError, match=r"luminance and chroma \(Y, RY, BY\)"):
        read_rgb_exr(tmp_path / "yc.exr")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
              "dataWindow": (np.array([0, 0], np.int32), np.array([W - 1, H // 2 - 1], np.int32)),
              "displayWindow": (np.array([0, 0], np.int32), np.array([W - 1, H - 1], np.int32))}
    half_rows = np.ones((H // 2, W), np.float32)
    OpenEXR.File(header, {"R": half_rows, "G": half_rows, "B": half_rows}).write(str(tmp_path / "window.exr"))
    with pytest.raises(ValueError, match="data window .* is not its display window"):
        read_rgb_exr(tmp_path / "window.exr")


def test_read_rgb_refuses_several_parts_and_cube_maps(tmp_path):
    # Only the first part was read: a black "shadow" part before the sky gave E = 0 with exit 0.
    # A cube map's faces, stacked, were read as rows of latitude.
    def header():
        return {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}

    one = np.ones((H, W), np.float32)
    parts = [OpenEXR.Part(header(), {"R": 0 * one, "G": 0 * one, "B": 0 * one}, name="shadow"),
             OpenEXR.Part(header(), {"R": one, "G": one, "B": one}, name="sky")]
    with OpenEXR.File(parts) as exr:
        exr.write(str(tmp_path / "parts.exr"))
    with pytest.raises(ValueError, match=r"parts\.exr' has 2 parts \('shadow', 'sky'\)"):
        read_rgb_exr(tmp_path / "parts.exr")
    faces = np.ones((6 * W, W), np.float32)
    with OpenEXR.File({**header(), "envmap": OpenEXR.ENVMAP_CUBE}, {"R": faces, "G": faces, "B": faces}) as exr:
        exr.write(str(tmp_path / "cube.exr"))
    with pytest.raises(ValueError, match="not a lat-long .*envmap attribute is ENVMAP_CUBE"):
        read_rgb_exr(tmp_path / "cube.exr")
    with OpenEXR.File({**header(), "envmap": OpenEXR.ENVMAP_LATLONG}, {"R": one, "G": one, "B": one}) as exr:
        exr.write(str(tmp_path / "latlong.exr"))
    assert read_rgb_exr(tmp_path / "latlong.exr").shape == (H, W, 3)  # (a lat-long map may say so)


def test_values_beyond_the_file_type_are_refused_not_written_as_inf(tmp_path):
    for half, value in ((False, 1e39), (True, 7e4)):
        rgb = np.ones((H, W, 3))
        rgb[1, 2, 1] = value
        with pytest.raises(ValueError, match="channel 'G' holds .* at row 1, column 2, beyond the largest"):
            write_exr(tmp_path / "big.exr", {"RGB": rgb}, half=half)
        assert os.listdir(tmp_path) == []
    write_exr(tmp_path / "inf.exr", {"RGB": np.full((H, W, 3), np.inf)})  # an Inf given is written as given
