"""Environment maps: validation, pixel lookup (poles, phi wrap), orientation, EXR loading."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torch_affinity import EnvironmentMap, EnvironmentSampler, rotation_to_world
from torch_affinity.io.exr import write_exr

H, W = 8, 16


def direction(theta: float | torch.Tensor, phi: float | torch.Tensor, dtype=torch.float64) -> torch.Tensor:
    # Build float64 angles (a float32 tensor of 2 pi - 1e-9 would round to above 2 pi).
    theta, phi = torch.as_tensor(theta, dtype=torch.float64), torch.as_tensor(phi, dtype=torch.float64)
    d = torch.stack((torch.sin(theta) * torch.cos(phi), torch.sin(theta) * torch.sin(phi), torch.cos(theta)), -1)
    return d.reshape(-1, 3).to(dtype)


def indexed_map(h: int = H, w: int = W) -> torch.Tensor:
    """Radiance (row * w + col + 1, row, col): every pixel distinct and its index readable."""
    i, j = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    return torch.stack(((i * w + j + 1).float(), i.float(), j.float()), -1)


def looked_up(env: EnvironmentMap, wi: torch.Tensor) -> list[tuple[int, int]]:
    """(row, col) of the pixels ``eval`` returned, decoded from an :func:`indexed_map`."""
    rgb = env.eval(wi)
    return [(int(r[1]), int(r[2])) for r in rgb]


# --------------------------------------------------------------------------------------------
# Validation


@pytest.mark.parametrize(
    ("value", "kind"), [(float("nan"), "NaN"), (float("inf"), "Inf"), (-0.5, "negative")]
)
def test_bad_radiance_names_first_pixel(value: float, kind: str) -> None:
    rgb = torch.ones(H, W, 3)
    rgb[3, 5, 1] = value  # first bad pixel: row 3, column 5, channel G
    rgb[3, 9, 0] = value  # later ones
    rgb[6, 1, 2] = value
    with pytest.raises(ValueError) as info:
        EnvironmentMap(rgb)
    msg = str(info.value)
    assert "row 3" in msg and "column 5" in msg and "channel G" in msg and kind in msg


def test_bad_radiance_channel_and_last_pixel() -> None:
    rgb = torch.ones(H, W, 3, dtype=torch.float64)
    rgb[H - 1, W - 1, 2] = float("-inf")
    with pytest.raises(ValueError) as info:
        EnvironmentMap(rgb)
    msg = str(info.value)
    assert f"row {H - 1}" in msg and f"column {W - 1}" in msg and "channel B" in msg


def test_numpy_input_validated() -> None:
    rgb = np.ones((H, W, 3), np.float32)
    rgb[0, 2, 0] = np.nan
    with pytest.raises(ValueError, match=r"row 0, column 2, channel R"):
        EnvironmentMap(rgb)


def test_the_map_keeps_a_copy_of_its_own() -> None:
    # A float32 array or tensor (which the map could have used as it is) and the rotation,
    # changed after the map was built: the map, checked when built, stays as it was.
    for rgb in (torch.ones(H, W, 3), np.ones((H, W, 3), np.float32)):
        R = rotation_to_world("y", 30.0)
        env = EnvironmentMap(rgb, R)
        rgb[...] = float("nan")
        R[...] = 0.0
        assert bool((env.radiance == 1).all())
        torch.testing.assert_close(env.to_world, rotation_to_world("y", 30.0))


@pytest.mark.parametrize(("first", "later"), [(float("inf"), float("nan")), (-1.0, float("inf")), (-1.0, float("nan"))])
def test_bad_radiance_mixed_kinds_names_first_pixel(first: float, later: float) -> None:
    rgb = torch.ones(H, W, 3)
    rgb[1, 2, 0] = first  # the first bad pixel
    rgb[3, 5, 1] = later
    with pytest.raises(ValueError) as info:
        EnvironmentMap(rgb)
    msg = str(info.value)
    assert "row 1" in msg and "column 2" in msg and "channel R" in msg


@pytest.mark.parametrize("shape", [(H, W), (H, W, 4), (H, W, 1), (0, W, 3), (H, 0, 3), (2, H, W, 3), (3,)])
def test_wrong_shapes_rejected(shape) -> None:
    with pytest.raises(ValueError, match="shape"):
        EnvironmentMap(torch.ones(shape))


@pytest.mark.parametrize("dtype", [torch.int32, torch.int64, torch.uint8, torch.bool])
def test_integer_dtypes_rejected(dtype) -> None:
    with pytest.raises(ValueError, match="float"):
        EnvironmentMap(torch.ones(H, W, 3, dtype=dtype))
    with pytest.raises(ValueError, match="float"):
        EnvironmentMap(np.ones((H, W, 3), dtype=str(dtype).removeprefix("torch.")))


@pytest.mark.parametrize("dtype", [torch.float16, torch.float32, torch.float64])
def test_float_dtypes_stored_float32(dtype) -> None:
    env = EnvironmentMap(torch.full((H, W, 3), 0.5, dtype=dtype))
    assert env.radiance.dtype == torch.float32 and env.radiance.shape == (H, W, 3)
    assert (env.height, env.width) == (H, W)


def test_bad_to_world_rejected() -> None:
    rgb = torch.ones(H, W, 3)
    with pytest.raises(ValueError, match="rotation"):
        EnvironmentMap(rgb, torch.diag(torch.tensor([1.0, 1.0, -1.0])))  # reflection
    with pytest.raises(ValueError, match="rotation"):
        EnvironmentMap(rgb, 2 * torch.eye(3))
    with pytest.raises(ValueError, match="rotation"):
        EnvironmentMap(rgb, torch.eye(4))
    with pytest.raises(ValueError, match="up axis"):
        rotation_to_world("x")


# --------------------------------------------------------------------------------------------
# eval()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize(("h", "w"), [(H, W), (5, 7), (1, 2)])
def test_eval_pixel_centres(dtype, h: int, w: int) -> None:
    env = EnvironmentMap(indexed_map(h, w))
    i, j = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    theta = (i.reshape(-1) + 0.5) * math.pi / h
    phi = (j.reshape(-1) + 0.5) * 2 * math.pi / w
    rgb = env.eval(direction(theta, phi, dtype))
    assert rgb.dtype == torch.float32 and rgb.shape == (h * w, 3)
    torch.testing.assert_close(rgb, indexed_map(h, w).reshape(-1, 3), rtol=0, atol=0)


def test_eval_near_pixel_corners() -> None:
    """Directions just inside each pixel's corners (includes both poles' rows)."""
    env = EnvironmentMap(indexed_map())
    dt, dp = 1e-9 * math.pi / H, 1e-9 * 2 * math.pi / W
    for i in range(H):
        for j in range(W):
            t0, t1 = i * math.pi / H + dt, (i + 1) * math.pi / H - dt
            p0, p1 = j * 2 * math.pi / W + dp, (j + 1) * 2 * math.pi / W - dp
            wi = direction([t0, t0, t1, t1], [p0, p1, p0, p1])
            assert looked_up(env, wi) == [(i, j)] * 4


def test_eval_poles() -> None:
    env = EnvironmentMap(indexed_map())
    wi = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    rows = [r for r, _ in looked_up(env, wi)]
    assert rows == [0, H - 1]
    rows = [r for r, _ in looked_up(env, wi.double())]
    assert rows == [0, H - 1]
    # Just off the poles the column follows phi.
    for j in range(W):
        phi = (j + 0.5) * 2 * math.pi / W
        wi = direction([1e-4, math.pi - 1e-4], [phi, phi])
        assert looked_up(env, wi) == [(0, j), (H - 1, j)]


def test_eval_phi_wrap_around() -> None:
    env = EnvironmentMap(indexed_map())
    eq = math.pi / 2 + 0.01  # just below the equator: row H/2
    row = H // 2
    phis = torch.tensor([0.0, 1e-6, 2 * math.pi - 1e-3, 2 * math.pi - 1e-9, 2 * math.pi - 1e-12], dtype=torch.float64)
    wi = direction(torch.full((5,), eq, dtype=torch.float64), phis)
    assert looked_up(env, wi) == [(row, 0), (row, 0), (row, W - 1), (row, W - 1), (row, W - 1)]
    # Float32 directions a little below 2 pi.
    assert looked_up(env, direction([eq], [2 * math.pi - 1e-3], torch.float32)) == [(row, W - 1)]
    # phi exactly 0 from +X, including a negative zero y.
    wi = torch.tensor([[1.0, 0.0, -0.01], [1.0, -0.0, -0.01]])
    assert looked_up(env, torch.nn.functional.normalize(wi, dim=1)) == [(row, 0), (row, 0)]
    # Quadrant checks: +Y is phi = pi/2, -X is pi, -Y is 3 pi / 2.
    wi = torch.tensor([[0.0, 1.0, -0.01], [-1.0, 0.0, -0.01], [0.0, -1.0, -0.01]])
    cols = [c for _, c in looked_up(env, torch.nn.functional.normalize(wi, dim=1))]
    assert cols == [W // 4, W // 2, 3 * W // 4]


def test_pixel_index_range() -> None:
    env = EnvironmentMap(indexed_map())
    g = torch.Generator().manual_seed(0)
    wi = torch.nn.functional.normalize(torch.randn(10000, 3, generator=g), dim=1)
    idx = env.pixel_index(wi)
    assert idx.dtype == torch.int64 and int(idx.min()) >= 0 and int(idx.max()) < H * W
    assert len(torch.unique(idx)) == H * W


def edge_directions(H_: int, W_: int, n: int, seed: int) -> torch.Tensor:
    """(n, 3) float64 map-frame directions: random ones, and ones on and a few ulps beside every
    row and column edge, at the poles, on the axes and at the seam (the hard cases of a pixel)."""
    g = torch.Generator().manual_seed(seed)
    parts = [torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=1)]
    theta = torch.arange(H_ + 1, dtype=torch.float64) * (math.pi / H_)
    phi = torch.arange(W_ + 1, dtype=torch.float64) * (2 * math.pi / W_)
    for eps in (0.0, 1e-15, -1e-15, 1e-9, -1e-9):
        t = (theta + eps).clamp(0, math.pi)[:, None]
        p = (phi + eps)[None, :]
        parts.append(torch.stack([torch.sin(t) * torch.cos(p), torch.sin(t) * torch.sin(p), torch.cos(t).expand(-1, W_ + 1)], -1).reshape(-1, 3))
    special = [[0, 0, 1.0], [0, 0, -1.0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [1, -1e-300, 0], [1, -0.0, 0], [-1, -0.0, 0], [1, -1e-17, 0]]
    parts.append(torch.tensor(special, dtype=torch.float64))
    return torch.cat(parts)


PIXEL_CASES = [((1, 2), False), ((2, 4), False), ((3, 5), False), ((7, 3), True), ((16, 32), True), ((256, 512), False), ((64, 128), True)]


@pytest.mark.parametrize("shape,rotated", PIXEL_CASES)
def test_native_pixels_are_the_references(shape: tuple[int, int], rotated: bool) -> None:
    """The native engine's ``env_pixel`` (angles guessed, then the edge tests) gives
    ``EnvironmentMap.pixel_index`` for every direction, on and beside every edge, at the poles
    and the seam; and every direction lands in a pixel whose edges contain it."""
    from numba import njit

    from torch_affinity.native import kernels as K

    @njit
    def native_pixels(d, R, H_, W_, cos_edges, col_cos, col_sin):
        out = np.empty(d.shape[0], np.int64)
        for i in range(d.shape[0]):
            r, c = K.env_pixel(d[i, 0], d[i, 1], d[i, 2], R, H_, W_, cos_edges, col_cos, col_sin)
            out[i] = r * W_ + c
        return out

    H_, W_ = shape
    env = EnvironmentMap(torch.ones(H_, W_, 3), rotation_to_world("y", 37.0) if rotated else None)
    m = edge_directions(H_, W_, 20000, seed=H_ * W_)
    wi = m @ env.to_world.T  # world directions whose map-frame directions are m (up to rounding)
    ref = env.pixel_index(wi)
    got = native_pixels(wi.numpy(), env.to_world.reshape(-1).numpy().copy(), H_, W_, env.cos_edges.numpy(), env.col_cos.numpy(), env.col_sin.numpy())
    assert torch.equal(torch.from_numpy(got), ref)
    assert int(ref.min()) >= 0 and int(ref.max()) < H_ * W_
    # The pixel contains its direction, to rounding: theta and phi within the pixel's edges.
    mm = env.to_map(wi)
    theta = torch.acos(mm[:, 2].clamp(-1, 1))
    phi = torch.atan2(mm[:, 1], mm[:, 0]) % (2 * math.pi)
    row, col = (ref // W_).double(), (ref % W_).double()
    tol = 1e-7
    assert bool(((theta >= row * math.pi / H_ - tol) & (theta <= (row + 1) * math.pi / H_ + tol)).all())
    pole = (mm[:, 0] == 0) & (mm[:, 1] == 0)
    inside = (phi >= col * 2 * math.pi / W_ - tol) & (phi <= (col + 1) * 2 * math.pi / W_ + tol)
    seam = ((col == W_ - 1) & (phi < tol)) | ((col == 0) & (phi > 2 * math.pi - tol))
    assert bool((inside | seam | pole).all())


# --------------------------------------------------------------------------------------------
# Orientation


def row0_map(h: int = H, w: int = W) -> torch.Tensor:
    rgb = torch.zeros(h, w, 3)
    rgb[0] = 10.0
    return rgb


@pytest.mark.parametrize("up", ["z", "y"])
@pytest.mark.parametrize("deg", [0.0, 37.0, 90.0, -120.0, 360.0])
def test_rotation_is_proper(up: str, deg: float) -> None:
    R = rotation_to_world(up, deg)
    assert R.shape == (3, 3) and R.dtype == torch.float64
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=torch.float64), rtol=0, atol=1e-12)
    assert float(torch.det(R)) == pytest.approx(1.0, abs=1e-12)


def test_up_y_axes() -> None:
    R = rotation_to_world("y")
    torch.testing.assert_close(R @ torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(R @ torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64), torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(R @ torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64))
    torch.testing.assert_close(rotation_to_world("z"), torch.eye(3, dtype=torch.float64))


def test_up_y_top_row_faces_world_y() -> None:
    env = EnvironmentMap(row0_map(), rotation_to_world("y"))
    wi = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [0.05, 0.998, 0.0]])
    lum = env.eval(torch.nn.functional.normalize(wi, dim=1))[:, 0]
    assert lum.tolist() == [10.0, 0.0, 0.0, 10.0]
    # Unrotated, the same map is bright at +Z only.
    plain = EnvironmentMap(row0_map())
    assert plain.eval(wi[:3])[:, 0].tolist() == [0.0, 10.0, 0.0]


@pytest.mark.parametrize("up", ["z", "y"])
def test_rotate_moves_feature_by_plus_angle(up: str) -> None:
    row, col = H // 2 - 1, 3
    rgb = torch.zeros(H, W, 3)
    rgb[row, col] = 7.0
    theta, phi = (row + 0.5) * math.pi / H, (col + 0.5) * 2 * math.pi / W
    frame = rotation_to_world(up)
    env0 = EnvironmentMap(rgb, rotation_to_world(up, 0.0))
    env90 = EnvironmentMap(rgb, rotation_to_world(up, 90.0))
    at_phi = direction(theta, phi) @ frame.T  # world direction of the feature, unrotated
    at_phi90 = direction(theta, phi + math.pi / 2) @ frame.T
    assert float(env0.eval(at_phi)[0, 0]) == 7.0 and float(env0.eval(at_phi90)[0, 0]) == 0.0
    assert float(env90.eval(at_phi90)[0, 0]) == 7.0 and float(env90.eval(at_phi)[0, 0]) == 0.0
    # Counter-clockwise seen from the up axis: for up='z' +X goes to +Y.
    if up == "z":
        torch.testing.assert_close(env90.to_world @ torch.tensor([1.0, 0, 0], dtype=torch.float64), torch.tensor([0.0, 1, 0], dtype=torch.float64))


def test_to_map_inverts_to_world() -> None:
    env = EnvironmentMap(indexed_map(), rotation_to_world("y", 33.0))
    g = torch.Generator().manual_seed(1)
    w_map = torch.nn.functional.normalize(torch.randn(100, 3, generator=g, dtype=torch.float64), dim=1)
    torch.testing.assert_close(env.to_map(w_map @ env.to_world.T), w_map)


def test_sampler_on_rotated_map_samples_bright_row() -> None:
    env = EnvironmentMap(row0_map(), rotation_to_world("y"))
    sampler = EnvironmentSampler(env)
    g = torch.Generator().manual_seed(5)
    u = torch.rand(4000, 2, generator=g, dtype=torch.float64)
    n = torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64).expand(4000, 3)
    rec = sampler.sample(u, n)
    assert bool((rec.wi[:, 1] >= math.cos(math.pi / H) - 1e-12).all())
    assert bool((env.eval(rec.wi)[:, 0] == 10.0).all())
    assert bool((rec.Le[:, 0] == 10.0).all()) and bool((rec.pdf > 0).all())
    torch.testing.assert_close(sampler.pdf(rec.wi), rec.pdf)


def test_sampler_on_spun_map_follows_feature() -> None:
    row, col = H // 2, 2
    rgb = torch.zeros(H, W, 3)
    rgb[row, col] = 3.0
    env = EnvironmentMap(rgb, rotation_to_world("z", 90.0))
    u = torch.rand(2000, 2, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    rec = EnvironmentSampler(env).sample(u, torch.tensor([[1.0, 0, 0]], dtype=torch.float64).expand(2000, 3))
    phi = torch.atan2(rec.wi[:, 1], rec.wi[:, 0]) % (2 * math.pi)
    lo, hi = col * 2 * math.pi / W + math.pi / 2, (col + 1) * 2 * math.pi / W + math.pi / 2
    assert bool(((phi >= lo - 1e-9) & (phi <= hi + 1e-9)).all())


# --------------------------------------------------------------------------------------------
# from_exr


def test_from_exr_round_trip_and_orientation(tmp_path) -> None:
    path = tmp_path / "env.exr"
    rgb = indexed_map()
    write_exr(path, {"RGB": rgb.numpy()})
    env = EnvironmentMap.from_exr(path)
    assert torch.equal(env.radiance, rgb)
    torch.testing.assert_close(env.to_world, torch.eye(3, dtype=torch.float64))

    bright = tmp_path / "row0.exr"
    write_exr(bright, {"RGB": row0_map().numpy()})
    env_y = EnvironmentMap.from_exr(bright, up="y")
    torch.testing.assert_close(env_y.to_world, rotation_to_world("y"))
    wi = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    assert env_y.eval(wi)[:, 0].tolist() == [10.0, 0.0]
    u = torch.rand(500, 2, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
    rec = EnvironmentSampler(env_y).sample(u, torch.tensor([[0.0, 1, 0]], dtype=torch.float64).expand(500, 3))
    assert bool((rec.wi[:, 1] >= math.cos(math.pi / H) - 1e-12).all())

    env_r = EnvironmentMap.from_exr(str(path), up="y", rotate_deg=90.0)
    torch.testing.assert_close(env_r.to_world, rotation_to_world("y", 90.0))
    ref = EnvironmentMap(rgb, rotation_to_world("y", 90.0))
    g = torch.Generator().manual_seed(4)
    wi = torch.nn.functional.normalize(torch.randn(1000, 3, generator=g), dim=1)
    assert torch.equal(env_r.eval(wi), ref.eval(wi))


def test_from_exr_nan_pixel(tmp_path) -> None:
    path = tmp_path / "bad.exr"
    rgb = np.ones((H, W, 3), np.float32)
    rgb[2, 3, 2] = np.nan
    rgb[5, 0, 0] = np.nan
    write_exr(path, {"RGB": rgb})
    with pytest.raises(ValueError) as info:
        EnvironmentMap.from_exr(path)
    msg = str(info.value)
    assert str(path) in msg
    assert "NaN" in msg and "row 2" in msg and "column 3" in msg and "channel B" in msg


def test_from_exr_negative_pixel(tmp_path) -> None:
    path = tmp_path / "neg.exr"
    rgb = np.ones((H, W, 3), np.float32)
    rgb[7, 15, 0] = -2.0
    write_exr(path, {"RGB": rgb})
    with pytest.raises(ValueError, match=r"negative.*row 7, column 15, channel R"):
        EnvironmentMap.from_exr(path)


def test_from_exr_missing_and_bad_up(tmp_path) -> None:
    path = tmp_path / "missing.exr"
    with pytest.raises(FileNotFoundError, match="missing.exr"):
        EnvironmentMap.from_exr(path)
    good = tmp_path / "good.exr"
    write_exr(good, {"RGB": np.ones((H, W, 3), np.float32)})
    with pytest.raises(ValueError, match="up axis"):
        EnvironmentMap.from_exr(good, up="x")


def test_from_exr_not_an_exr(tmp_path) -> None:
    path = tmp_path / "text.exr"
    path.write_text("hello")
    with pytest.raises(ValueError, match="OpenEXR"):
        EnvironmentMap.from_exr(path)


# --------------------------------------------------------------------------------------------
# constant, is_black


def test_constant() -> None:
    env = EnvironmentMap.constant(2.5, 4)
    assert env.radiance.shape == (4, 8, 3) and bool((env.radiance == 2.5).all())
    env = EnvironmentMap.constant((1.0, 2.0, 3.0), height=3, width=5)
    assert env.radiance.shape == (3, 5, 3)
    g = torch.Generator().manual_seed(0)
    wi = torch.nn.functional.normalize(torch.randn(50, 3, generator=g), dim=1)
    assert torch.equal(env.eval(wi), torch.tensor([1.0, 2.0, 3.0]).expand(50, 3))
    assert EnvironmentMap.constant(1.0).radiance.shape == (8, 16, 3)
    assert not env.is_black
    with pytest.raises(ValueError, match="negative"):
        EnvironmentMap.constant(-1.0)
    with pytest.raises(ValueError, match="NaN"):
        EnvironmentMap.constant(float("nan"))


def test_is_black() -> None:
    assert EnvironmentMap.constant(0.0).is_black
    assert EnvironmentMap(torch.zeros(H, W, 3)).is_black
    rgb = torch.zeros(H, W, 3)
    rgb[H - 1, W - 1, 2] = 1e-30
    assert not EnvironmentMap(rgb).is_black
    assert EnvironmentMap(-torch.zeros(H, W, 3)).is_black  # negative zero is zero, not negative


@pytest.mark.parametrize("angle", ["90", None, True, float("nan")])
def test_a_map_rotation_must_be_a_finite_number(angle) -> None:
    with pytest.raises(ValueError, match="map rotation must be"):
        rotation_to_world("z", angle)
