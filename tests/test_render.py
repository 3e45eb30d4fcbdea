"""Rendering (issue 4): camera rays and primary hits, images, EXR/PNG outputs, scene files, the CLI."""

from __future__ import annotations

import dataclasses
import math
import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from conftest import REPO
from torch_affinity import AffinitySampler, CosineSampler, EnvironmentMap, EnvironmentSampler, MixtureSampler, ProductSampler, Scene
from torch_affinity.camera import PinholeCamera, primary_hits
from torch_affinity.cli import main
from torch_affinity.io.exr import read_exr, read_exr_header, write_exr
from torch_affinity.io.png import PNG_SIGNATURE, write_png
from torch_affinity.render import Image, image_channels, render, write_image_exr
from torch_affinity.scenefile import load_scene_file


def quad(half: float = 1.0, z: float = 0.0, flip: bool = False) -> trimesh.Trimesh:
    """A square in the plane z = const, two triangles: face 0 where x > y, face 1 where y > x."""
    v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    return trimesh.Trimesh(v, f[:, ::-1] if flip else f, process=False)


def box(centre, size: float = 0.5) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=[size] * 3, transform=trimesh.transformations.translation_matrix(centre))


# --------------------------------------------------------------------------------------------
# Camera rays and primary hits


def test_rays_through_pixel_centres() -> None:
    cam = PinholeCamera((1, 2, 3), (1, 7, 3), (0, 0, 1), 50.0, width=9, height=7)
    o, d = cam.rays()
    assert o.shape == d.shape == (63, 3) and o.dtype == d.dtype == torch.float32
    torch.testing.assert_close(d.norm(dim=1), torch.ones(63), rtol=0, atol=1e-6)
    assert (o == torch.tensor([1.0, 2.0, 3.0])).all()
    d = d.reshape(7, 9, 3).double()
    torch.testing.assert_close(d[3, 4], torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), atol=1e-7, rtol=0)  # centre = forward
    # Vertical: the top-centre pixel's centre is (1 - 1/H) tan(fov/2) above the axis; +z is up, row 0 on top.
    angle = math.atan((1 - 1 / 7) * math.tan(math.radians(25)))
    assert math.isclose(math.atan2(d[0, 4, 2], d[0, 4, 1]), angle, abs_tol=1e-6)
    assert math.isclose(math.atan2(d[6, 4, 2], d[6, 4, 1]), -angle, abs_tol=1e-6)
    # Horizontal: same pixel pitch (square pixels), +x to the right (looking along +y with +z up).
    x_angle = math.atan((1 - 1 / 9) * math.tan(math.radians(25)) * 9 / 7)
    assert math.isclose(math.atan2(d[3, 8, 0], d[3, 8, 1]), x_angle, abs_tol=1e-6)
    assert math.isclose(math.atan2(d[3, 0, 0], d[3, 0, 1]), -x_angle, abs_tol=1e-6)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"fov_deg": 0.0}, "fov"), ({"fov_deg": 180.0}, "fov"), ({"fov_deg": float("nan")}, "fov"),
        ({"width": 0}, "width"), ({"height": -2}, "height"), ({"width": 2.0}, "width"),
        ({"up": (0, 0, 0)}, "up has zero length"), ({"up": (0, 3, 0)}, "parallel"),
        ({"look_at": (0, -5, 0)}, "look_at must differ"), ({"position": (0, float("inf"), 0)}, "position"),
        ({"up": (0, 1)}, "up"),
    ],
)
def test_camera_rejects(kwargs: dict, message: str) -> None:
    args = dict(position=(0, -5, 0), look_at=(0, 0, 0), up=(0, 0, 1), fov_deg=40.0, width=4, height=3) | kwargs
    with pytest.raises(ValueError, match=message):
        PinholeCamera(**args)


@pytest.mark.parametrize("flip", [False, True])
def test_known_pixel_hits_known_triangle(flip: bool) -> None:
    """Camera at z = 5 looking down at a quad (+y up in the image): the geometric normal faces the
    camera whichever way the triangles wind; each half of the quad is its own triangle."""
    scene = Scene.from_trimesh(quad(flip=flip))
    cam = PinholeCamera((0, 0, 5), (0, 0, 0), (0, 1, 0), 40.0, width=33, height=33)
    hits = primary_hits(scene, cam)
    mask, face = hits.mask.reshape(33, 33), hits.face.reshape(33, 33)
    assert mask[16, 16] and not mask[0, 0] and not mask[32, 32]
    assert face[22, 22] == 0  # right (+x) and below the centre (-y): the x > y triangle
    assert face[10, 10] == 1  # left and above: the y > x triangle
    torch.testing.assert_close(hits.normal[hits.mask], torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(int(hits.mask.sum()), 3))
    assert (hits.mesh_id[hits.mask] == 0).all() and (hits.mesh_id[~hits.mask] == -1).all()
    assert (hits.normal[~hits.mask] == 0).all() and torch.isinf(hits.distance[~hits.mask]).all()
    # Hit points lie on z = 0 where the ray crosses it.
    o, d = (t.double() for t in cam.rays())
    t = 5.0 / -d[:, 2]
    expected = o + t[:, None] * d
    torch.testing.assert_close(hits.position[hits.mask], expected[hits.mask], atol=1e-5, rtol=0)
    torch.testing.assert_close(hits.distance[hits.mask], t[hits.mask], atol=1e-5, rtol=0)
    inside = (expected[:, :2].abs() < 0.99).all(1)
    outside = (expected[:, :2].abs() > 1.01).any(1)
    assert hits.mask[inside].all() and not hits.mask[outside].any()


def test_image_orientation_and_mesh_ids() -> None:
    """Looking along +y with +z up: an object up-left appears in the top-left of the image."""
    scene = Scene.from_trimesh([box((-1.5, 6, 1.2), 1.0), box((1.5, 6, -1.2), 1.0)])
    cam = PinholeCamera((0, 0, 0), (0, 1, 0), (0, 0, 1), 60.0, width=32, height=24)
    hits = primary_hits(scene, cam)
    ids = hits.mesh_id.reshape(24, 32)
    rows0, cols0 = torch.nonzero(ids == 0, as_tuple=True)
    rows1, cols1 = torch.nonzero(ids == 1, as_tuple=True)
    assert len(rows0) > 4 and len(rows1) > 4
    assert rows0.max() < 12 and cols0.max() < 16  # top-left
    assert rows1.min() >= 12 and cols1.min() >= 16  # bottom-right
    # Normals face the camera.
    o, d = cam.rays()
    assert ((hits.normal * d.double()).sum(1)[hits.mask] < 0).all()


def test_no_scene_is_all_background() -> None:
    cam = PinholeCamera((0, 0, 0), (1, 0, 0), (0, 0, 1), 30.0, width=4, height=3)
    assert not primary_hits(None, cam).mask.any()
    env = EnvironmentMap.constant(2.0)
    image = render(None, env, cam, CosineSampler(env), rays=4)
    assert (image.rgb == 2.0).all() and not image.mask.any() and (image.candidates == 0).all()


# --------------------------------------------------------------------------------------------
# Rendering


def distinct_map(height: int = 16) -> EnvironmentMap:
    """A map whose every pixel has its own value: (row, col, row * W + col) + 1."""
    W = 2 * height
    i, j = torch.meshgrid(torch.arange(height), torch.arange(W), indexing="ij")
    return EnvironmentMap(torch.stack((i, j, i * W + j), -1).float() + 1)


def test_background_shows_the_map() -> None:
    env = distinct_map()
    forward = torch.tensor([1.0, 0.8, 0.3], dtype=torch.float64)
    cam = PinholeCamera((0, 0, 0), tuple(forward.tolist()), (0, 0, 1), 70.0, width=31, height=21)
    scene = Scene.from_trimesh(box((3.0, 1.0, -0.8), 1.0))  # covers a part of the view, not the centre
    image = render(scene, env, cam, CosineSampler(env), rays=4, seed=1)
    _, d = cam.rays()
    expected = env.eval(d).double().reshape(21, 31, 3)
    background = ~image.mask
    assert background.sum() > 100 and image.mask.sum() > 10
    assert (image.rgb[background] == expected[background]).all()
    assert image.variance[background].eq(0).all() and image.albedo[background].eq(0).all()
    assert image.candidates[background].eq(0).all() and image.normal[background].eq(0).all()
    # The centre ray points along forward; its map pixel from the docs/design.md Conventions.
    w = torch.nn.functional.normalize(forward, dim=0)
    theta, phi = math.acos(w[2]), math.atan2(w[1], w[0]) % (2 * math.pi)
    row, col = int(theta / math.pi * 16), int(phi / (2 * math.pi) * 32)
    assert (row, col) == (6, 3)
    assert background[10, 15]
    assert image.rgb[10, 15].tolist() == [row + 1, col + 1, row * 32 + col + 1]


def plane_setup(L=(1.5, 2.0, 0.5), albedo=(0.2, 0.5, 0.8)) -> tuple[Scene, EnvironmentMap, PinholeCamera, np.ndarray]:
    """A 400-unit diffuse plane at z = 0 under a constant map; the camera also sees the sky."""
    scene = Scene.from_trimesh(quad(200.0))
    env = EnvironmentMap.constant(L)
    cam = PinholeCamera((0, -5, 2), (0, 0, 0), (0, 0, 1), 60.0, width=32, height=24)
    return scene, env, cam, np.array([albedo])


def test_constant_map_plane_cosine_is_exact() -> None:
    """E = pi L at every point of an unoccluded plane: the cosine sampler's weight is exactly pi."""
    scene, env, cam, albedo = plane_setup()
    image = render(scene, env, cam, CosineSampler(env), rays=8, albedo=albedo, seed=0)
    L = torch.tensor([1.5, 2.0, 0.5], dtype=torch.float64)
    a = torch.from_numpy(albedo[0])
    m = image.mask
    assert m.sum() > 200 and (~m).sum() > 20 and m[-1].all() and not m[0].any()
    torch.testing.assert_close(image.rgb[m], (a * L).expand(int(m.sum()), 3), rtol=1e-12, atol=0)
    torch.testing.assert_close(image.irradiance[m], (math.pi * L).expand(int(m.sum()), 3), rtol=1e-12, atol=0)
    assert (image.variance == 0).all()
    assert (image.rgb[~m] == L).all()
    assert (image.candidates[m] == 8).all() and (image.traced[m] == 8).all() and (image.candidates[~m] == 0).all()
    torch.testing.assert_close(image.albedo[m], a.expand(int(m.sum()), 3))
    assert (image.position[m][:, 2].abs() < 1e-5).all()
    assert (image.normal[m] == torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)).all()


def test_constant_map_plane_env_sampler_unbiased() -> None:
    """The environment sampler draws the lower hemisphere too: noisy, but within z < 4 per pixel."""
    scene, env, cam, albedo = plane_setup()
    image = render(scene, env, cam, EnvironmentSampler(env), rays=256, albedo=albedo, seed=3)
    m = image.mask
    expected = torch.from_numpy(albedo[0]) * torch.tensor([1.5, 2.0, 0.5], dtype=torch.float64)
    err, var = image.rgb[m] - expected, image.variance[m]
    assert (var > 0).all()
    z = err / var.sqrt()
    assert z.abs().max() < 4, float(z.abs().max())
    assert ((image.traced[m] > 0) & (image.traced[m] < 256)).all()  # lower-hemisphere candidates are not traced
    # Pseudo-random numbers (the variance estimate is then sharp, not conservative as with Halton):
    # the mean over all pixels (independent estimates) within z < 4, per-pixel z spread about 1.
    image = render(scene, env, cam, EnvironmentSampler(env), rays=256, albedo=albedo, seed=3, sequence="random")
    err, var = image.rgb[m] - expected, image.variance[m]
    pooled = err.mean(0) / (var.sum(0).sqrt() / len(err))
    assert pooled.abs().max() < 4, pooled
    assert 0.8 < float((err / var.sqrt()).std()) < 1.2  # the variance estimate is right


def test_emissive_mesh_shows_its_radiance_and_lights_the_plane() -> None:
    lamp = quad(0.5, z=1.0)
    scene = Scene.from_trimesh([quad(50.0), lamp], radiance=np.array([[0, 0, 0], [4.0, 3.0, 2.0]]))
    env = EnvironmentMap.constant(0.0)
    cam = PinholeCamera((0, -3, 3), (0, 0, 0.5), (0, 0, 1), 60.0, width=24, height=18)
    image = render(scene, env, cam, CosineSampler(env), rays=64, albedo=np.full((2, 3), 0.5), seed=0)
    hits = primary_hits(scene, cam)
    lit = (hits.mesh_id == 1).reshape(18, 24)
    assert lit.sum() > 4
    assert (image.rgb[lit] == torch.tensor([4.0, 3.0, 2.0], dtype=torch.float64)).all()
    assert (image.variance[lit] == 0).all() and (image.candidates[lit] == 0).all() and (image.albedo[lit] == 0).all()
    plane = (hits.mesh_id == 0).reshape(18, 24)
    assert (image.rgb[plane].sum(1) > 0).any()  # the lamp lights the plane below it (black map)
    assert (image.albedo[plane] == 0.5).all()


def test_render_is_deterministic_per_seed() -> None:
    scene = Scene.from_trimesh([quad(20.0), box((0, 0, 0.5), 1.0)])
    env = distinct_map(8)
    cam = PinholeCamera((0, -4, 2), (0, 0, 0.5), (0, 0, 1), 50.0, width=12, height=9)
    a, b, c = (render(scene, env, cam, EnvironmentSampler(env), rays=16, seed=s) for s in (5, 5, 6))
    assert torch.equal(a.rgb, b.rgb) and torch.equal(a.variance, b.variance) and torch.equal(a.traced, b.traced)
    assert not torch.equal(a.rgb, c.rgb)


def test_render_rejects_bad_albedo_and_rays() -> None:
    scene, env, cam, _ = plane_setup()
    with pytest.raises(ValueError, match="shape"):
        render(scene, env, cam, CosineSampler(env), rays=4, albedo=np.ones((2, 3)))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        render(scene, env, cam, CosineSampler(env), rays=4, albedo=np.array([[1.5, 0, 0]]))
    with pytest.raises(ValueError, match="rays"):
        render(scene, env, cam, CosineSampler(env), rays=0)
    for rays in (torch.tensor([8]), torch.full((cam.height * cam.width,), 8), np.array([8])):
        with pytest.raises(ValueError, match="rays must be one number of candidates for every pixel"):
            render(scene, env, cam, CosineSampler(env), rays=rays)
    assert render(scene, env, cam, CosineSampler(env), rays=torch.tensor(2)).candidates.max() == 2  # (a 0-d tensor is a number)


# --------------------------------------------------------------------------------------------
# EXR and PNG outputs

EXR_CHANNELS = {
    "R", "G", "B", "variance.R", "variance.G", "variance.B", "irradiance.R", "irradiance.G", "irradiance.B",
    "traced", "candidates", "position.X", "position.Y", "position.Z", "normal.X", "normal.Y", "normal.Z",
    "albedo.R", "albedo.G", "albedo.B",
}


@pytest.fixture(scope="module")
def small_image() -> Image:
    """An image with background, reflecting and noisy pixels."""
    scene = Scene.from_trimesh([quad(20.0), box((0, 0, 0.5), 1.0)])
    env = distinct_map(8)
    cam = PinholeCamera((0, -4, 2), (0, 0, 0.5), (0, 0, 1), 60.0, width=12, height=9)
    return render(scene, env, cam, EnvironmentSampler(env), rays=16, albedo=np.array([[0.3, 0.6, 0.9], [0.7, 0.7, 0.7]]), seed=2)


def test_exr_carries_every_channel_and_the_settings(small_image: Image, tmp_path: Path) -> None:
    path = tmp_path / "image.exr"
    write_image_exr(path, small_image, {"sampler": "env", "rays": 16, "torch_affinity.seed": 2})
    channels = read_exr(path)
    assert set(channels) == EXR_CHANNELS
    img = small_image
    layers = {"": img.rgb, "variance.": img.variance, "irradiance.": img.irradiance, "albedo.": img.albedo}
    for prefix, tensor in layers.items():
        for k, c in enumerate("RGB"):
            np.testing.assert_array_equal(channels[prefix + c], tensor[..., k].numpy().astype(np.float32), err_msg=prefix + c)
    for prefix, tensor in {"position.": img.position, "normal.": img.normal}.items():
        for k, c in enumerate("XYZ"):
            np.testing.assert_array_equal(channels[prefix + c], tensor[..., k].numpy().astype(np.float32), err_msg=prefix + c)
    for name in ("traced", "candidates"):
        assert channels[name].dtype == np.uint32
        np.testing.assert_array_equal(channels[name], getattr(img, name).numpy())
    assert channels["R"].shape == (9, 12)
    assert img.mask.any() and (~img.mask).any() and (img.variance > 0).any()
    header = read_exr_header(path)
    assert header["torch_affinity.sampler"] == "env"
    assert header["torch_affinity.rays"] == "16"
    assert header["torch_affinity.seed"] == "2"
    assert float(header["torch_affinity.seconds"]) >= 0
    assert sorted(os.listdir(tmp_path)) == ["image.exr"]


def test_image_channels_names(small_image: Image) -> None:
    assert set(image_channels(small_image)) == EXR_CHANNELS


def srgb(x: float) -> float:
    """IEC 61966-2-1, written out independently of the module."""
    x = min(max(x, 0.0), 1.0)
    return 12.92 * x if x <= 0.0031308 else 1.055 * x ** (1 / 2.4) - 0.055


def read_png(path: Path) -> tuple[tuple, np.ndarray]:
    """Parse an 8-bit RGB PNG written with filter 0: (IHDR fields, (H, W, 3) uint8); checks CRCs."""
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    pos, chunks = 8, []
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length : pos + 12 + length])
        assert crc == zlib.crc32(kind + body) & 0xFFFFFFFF, kind
        chunks.append((kind, body))
        pos += 12 + length
    assert chunks[0][0] == b"IHDR" and chunks[-1] == (b"IEND", b"")
    ihdr = struct.unpack(">IIBBBBB", chunks[0][1])
    W, H = ihdr[:2]
    raw = zlib.decompress(b"".join(body for kind, body in chunks if kind == b"IDAT"))
    rows = np.frombuffer(raw, np.uint8).reshape(H, 1 + 3 * W)
    assert (rows[:, 0] == 0).all()  # filter type None
    return ihdr, rows[:, 1:].reshape(H, W, 3)


@pytest.mark.parametrize("exposure", [0.0, 1.0, -2.0])
def test_png_is_valid_and_srgb_encoded(tmp_path: Path, exposure: float) -> None:
    values = np.array([
        [[0.0, 0.001, 0.0031308], [0.18, 0.5, 1.0], [2.0, -1.0, np.nan]],
        [[0.25, 0.75, 0.04], [1e-5, 0.9, 0.6], [np.inf, 0.01, 0.3]],
    ])
    path = tmp_path / "preview.png"
    write_png(path, torch.from_numpy(values), exposure=exposure)
    ihdr, pixels = read_png(path)
    assert ihdr == (3, 2, 8, 2, 0, 0, 0)  # width 3, height 2, 8 bits, RGB, deflate, filter 0, no interlace
    scale = 2.0**exposure
    expected = np.vectorize(lambda x: 0 if np.isnan(x) else round(255 * srgb(x * scale)))(values)
    np.testing.assert_array_equal(pixels, expected)
    assert pixels[0, 1, 2] == (255 if exposure >= 0 else round(255 * srgb(0.25)))
    assert sorted(os.listdir(tmp_path)) == ["preview.png"]


def test_png_rejects_bad_input(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="shape"):
        write_png(tmp_path / "x.png", np.zeros((4, 4)))
    with pytest.raises(ValueError, match="exposure"):
        write_png(tmp_path / "x.png", np.zeros((4, 4, 3)), exposure=float("inf"))
    with pytest.raises(OSError):
        write_png(tmp_path / "missing" / "x.png", np.zeros((4, 4, 3)))
    assert os.listdir(tmp_path) == []


# --------------------------------------------------------------------------------------------
# Scene files

SCENE_TOML = """\
[environment]
file = "maps/sky.exr"
up = "z"
rotate = 0.0

[[mesh]]
file = "scene.glb"
albedo = [0.2, 0.4, 0.6]

[[mesh]]
file = "lamp.ply"
radiance = [5.0, 4.0, 3.0]

[camera]
position = [0, -6, 2]
look_at = [0, 0, 0.5]
up = [0, 0, 1]
fov = 40
width = 16
height = 12

[sampler]
name = "affinity"
base = "mis"
rays = 8
seed = 0
"""


@pytest.fixture(scope="module")
def assets(tmp_path_factory) -> Path:
    """sky.exr (in a subdirectory), scene.glb (two parts: a ground and a box), lamp.ply, junk.ply."""
    d = tmp_path_factory.mktemp("assets")
    (d / "maps").mkdir()
    sky = np.ones((8, 16, 3), np.float32)
    sky[:4] *= np.array([0.5, 0.7, 1.0], np.float32)
    write_exr(d / "maps" / "sky.exr", {"RGB": sky})
    trimesh.Scene([quad(20.0), box((0, 0, 0.5), 1.0)]).export(d / "scene.glb")
    box((1.5, 0, 1.5), 0.3).export(d / "lamp.ply")
    (d / "junk.ply").write_text("this is not a mesh\n")
    return d


def write_scene(directory: Path, text: str = SCENE_TOML, name: str = "scene.toml") -> Path:
    path = directory / name
    path.write_text(text)
    return path


def test_scene_file_loads(assets: Path, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)  # relative paths follow the scene file, not the working directory
    desc = load_scene_file(write_scene(assets, name="loads.toml"))
    assert desc.environment_file == assets / "maps" / "sky.exr"
    assert desc.env.height == 8 and desc.env.width == 16
    assert desc.camera == PinholeCamera((0, -6, 2), (0, 0, 0.5), (0, 0, 1), 40.0, 16, 12)
    assert (desc.sampler.name, desc.sampler.base, desc.sampler.rays, desc.sampler.seed) == ("affinity", "mis", 8, 0)
    assert (desc.sampler.rule, desc.sampler.budget) == ("efficient", "candidates")
    # Mesh ids: the glb's two parts (0, 1) share the first entry's albedo; the lamp is id 2.
    scene = desc.scene
    assert scene.radiance.shape == (3, 3)
    np.testing.assert_array_equal(desc.albedo, [[0.2, 0.4, 0.6], [0.2, 0.4, 0.6], [0, 0, 0]])
    np.testing.assert_array_equal(scene.radiance.numpy(), [[0, 0, 0], [0, 0, 0], [5, 4, 3]])
    counts = np.bincount(scene.mesh_ids, minlength=3)
    assert sorted(counts[:2]) == [2, 12] and counts[2] == 12
    lamp_faces = scene.vertices[scene.faces[scene.mesh_ids == 2]]
    np.testing.assert_allclose(lamp_faces.reshape(-1, 3).mean(0), [1.5, 0, 1.5], atol=1e-6)
    settings = desc.settings()
    assert settings["sampler"] == "affinity" and settings["rays"] == "8" and settings["camera.size"] == "16x12"
    assert (settings["base"], settings["rule"]) == ("mis", "efficient")
    rotated = load_scene_file(write_scene(assets, edit("rotate = 0.0", "rotate = 30.0").replace('up = "z"', 'up = "y"', 1), name="rotated.toml"))
    assert (rotated.settings()["environment.up"], rotated.settings()["environment.rotate"]) == ("y", "30.0")  # (the header can rebuild the map)
    # Only the affinity sampler has a base and a rule: a mis render's header names neither.
    settings = desc.settings(dataclasses.replace(desc.sampler, name="mis"))
    assert settings["sampler"] == "mis" and "base" not in settings and "rule" not in settings


def test_scene_file_defaults_and_no_meshes(assets: Path) -> None:
    text = '[environment]\nfile = "maps/sky.exr"\n[camera]\nposition = [0, 0, 0]\nlook_at = [1, 0, 0]\nfov = 30\nwidth = 4\nheight = 2\n'
    desc = load_scene_file(write_scene(assets, text, "minimal.toml"))
    assert desc.scene is None and desc.albedo.shape == (0, 3) and desc.mesh_files == []
    assert desc.camera.up == (0.0, 0.0, 1.0)
    assert desc.sampler.name == "affinity" and desc.sampler.rays == 64
    text = text.replace("[camera]", '[[mesh]]\nfile = "lamp.ply"\n[camera]')
    desc = load_scene_file(write_scene(assets, text, "default_albedo.toml"))
    np.testing.assert_array_equal(desc.albedo, [[0.8, 0.8, 0.8]])


def test_scene_file_product_bases(assets: Path) -> None:
    """``product`` and ``product-mis`` are bases like the others; the mixture's map technique is the product."""
    for base, kind in (("product", ProductSampler), ("product-mis", MixtureSampler)):
        desc = load_scene_file(write_scene(assets, edit('base = "mis"', f'base = "{base}"'), name=f"{base}.toml"))
        sampler = desc.sampler.build(desc.env)
        assert isinstance(sampler, AffinitySampler) and type(sampler.base) is kind
        if kind is MixtureSampler:
            assert isinstance(sampler.base.a, ProductSampler) and isinstance(sampler.base.b, CosineSampler)


def edit(old: str, new: str) -> str:
    assert old in SCENE_TOML, old
    return SCENE_TOML.replace(old, new, 1)


BROKEN = [
    # (scene text, error type, words the message must contain)
    (SCENE_TOML + "[extra]\nx = 1\n", ValueError, "unknown section 'extra'"),
    (SCENE_TOML.replace("[camera]", "[camera]\nzoom = 2"), ValueError, "camera: unknown key 'zoom'"),
    (edit("fov = 40\n", ""), ValueError, "camera.fov is missing"),
    (edit('[camera]\nposition = [0, -6, 2]\nlook_at = [0, 0, 0.5]\nup = [0, 0, 1]\nfov = 40\nwidth = 16\nheight = 12\n', ""),
     ValueError, "[camera] is missing"),
    (edit("fov = 40", 'fov = "wide"'), ValueError, "camera.fov must be a finite number"),
    (edit("fov = 40", "fov = 180"), ValueError, "camera fov must be in (0, 180)"),
    (edit("fov = 40", "fov = -5"), ValueError, "camera fov must be in (0, 180)"),
    (edit("width = 16", "width = 0"), ValueError, "camera width must be a positive integer"),
    (edit("height = 12", "height = 4.5"), ValueError, "camera.height must be an integer"),
    (edit("width = 16", "width = true"), ValueError, "camera.width must be an integer"),
    (edit("up = [0, 0, 1]", "up = [0, 0, 0]"), ValueError, "camera up has zero length"),
    (edit("look_at = [0, 0, 0.5]", "look_at = [0, -6, 0]"), ValueError, "parallel to the view direction"),
    (edit("look_at = [0, 0, 0.5]", "look_at = [0, -6, 2]"), ValueError, "camera look_at must differ from position"),
    (edit("position = [0, -6, 2]", "position = [0, -6]"), ValueError, "camera.position must be 3 finite numbers"),
    (edit("position = [0, -6, 2]", 'position = [0, "a", 2]'), ValueError, "camera.position must be 3 finite numbers"),
    (edit("position = [0, -6, 2]", "position = [0, inf, 2]"), ValueError, "camera.position must be 3 finite numbers"),
    (edit('file = "maps/sky.exr"\n', ""), ValueError, "environment.file is missing"),
    (edit('file = "maps/sky.exr"', 'file = "nowhere.exr"'), FileNotFoundError, "environment.file: file not found"),
    (edit('file = "maps/sky.exr"', 'file = "scene.glb"'), ValueError, "environment.file"),
    (edit('file = "maps/sky.exr"', "file = 3"), ValueError, "environment.file must be a file name"),
    (edit('up = "z"', 'up = "x"'), ValueError, "environment.up must be one of 'z', 'y'"),
    (edit("rotate = 0.0", 'rotate = "a"'), ValueError, "environment.rotate must be a finite number"),
    (edit('[environment]\nfile = "maps/sky.exr"\nup = "z"\nrotate = 0.0\n', "environment = 3\n"), ValueError, "environment must be a table"),
    (edit('file = "scene.glb"', 'file = "gone.glb"'), FileNotFoundError, "mesh[0].file: file not found"),
    (edit('file = "scene.glb"', 'file = "junk.ply"'), ValueError, "mesh[0].file"),
    (edit("albedo = [0.2, 0.4, 0.6]", "albedo = [1.5, 0.4, 0.6]"), ValueError, "mesh[0].albedo must be in [0, 1]"),
    (edit("albedo = [0.2, 0.4, 0.6]", "albedo = [0.2, 0.4]"), ValueError, "mesh[0].albedo must be 3 finite numbers"),
    (edit("albedo = [0.2, 0.4, 0.6]", "color = [0.2, 0.4, 0.6]"), ValueError, "mesh[0]: unknown key 'color'"),
    (edit("radiance = [5.0, 4.0, 3.0]", "radiance = [5.0, -4.0, 3.0]"), ValueError, "mesh[1].radiance must be non-negative"),
    (edit("radiance = [5.0, 4.0, 3.0]", "radiance = [5.0, 4.0, 3.0]\nalbedo = [0.5, 0.5, 0.5]"),
     ValueError, "mesh[1].albedo is not allowed on an emitting mesh"),
    (edit('[[mesh]]\nfile = "lamp.ply"', '[[mesh]]\nalbedo = [0.5, 0.5, 0.5]'), ValueError, "mesh[1].file is missing"),
    (edit('[[mesh]]\nfile = "scene.glb"\nalbedo = [0.2, 0.4, 0.6]\n\n[[mesh]]\nfile = "lamp.ply"\nradiance = [5.0, 4.0, 3.0]\n',
          '[mesh]\nfile = "scene.glb"\n'), ValueError, "mesh must be an array of tables"),
    (edit('name = "affinity"', 'name = "magic"'), ValueError, "sampler.name must be one of"),
    (edit('base = "mis"', 'base = "affinity"'), ValueError, "sampler.base must be one of"),
    (edit("rays = 8", "rays = 0"), ValueError, "sampler.rays must be at least 1"),
    (edit("rays = 8", "rays = 1.5"), ValueError, "sampler.rays must be an integer"),
    (edit("seed = 0", 'seed = "x"'), ValueError, "sampler.seed must be an integer"),
    (edit("seed = 0", "seed = 0\nbudget = \"lots\""), ValueError, "sampler.budget must be one of"),
    (edit("seed = 0", "seed = 0\nthreads = 2"), ValueError, "sampler: unknown key 'threads'"),
    (edit("fov = 40", "fov = = 40"), ValueError, "not a valid TOML file"),
]


@pytest.mark.parametrize("text, error, words", BROKEN, ids=[b[2] for b in BROKEN])
def test_scene_file_errors_name_the_field(assets: Path, tmp_path: Path, text: str, error: type, words: str) -> None:
    path = write_scene(assets, text, f"broken-{abs(hash(text))}.toml")
    with pytest.raises(error) as info:
        load_scene_file(path)
    assert words in str(info.value)
    assert str(path) in str(info.value)


def test_missing_scene_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="scene file not found"):
        load_scene_file(tmp_path / "nope.toml")


# --------------------------------------------------------------------------------------------
# The command line


def test_cli_render_end_to_end(assets: Path, tmp_path: Path, capsys) -> None:
    scene_file = write_scene(assets, name="cli.toml")
    out, png = tmp_path / "image.exr", tmp_path / "preview.png"
    assert main(["render", str(scene_file), "--out", str(out), "--png", str(png), "--exposure", "-1", "--rays", "4", "--seed", "3"]) == 0
    assert "16x12 image" in capsys.readouterr().out
    assert sorted(os.listdir(tmp_path)) == ["image.exr", "preview.png"]
    channels = read_exr(out)
    assert set(channels) == EXR_CHANNELS and channels["R"].shape == (12, 16)
    header = read_exr_header(out)
    assert header["torch_affinity.rays"] == "4" and header["torch_affinity.seed"] == "3"  # overridden
    assert header["torch_affinity.sampler"] == "affinity" and header["torch_affinity.base"] == "mis"
    assert header["torch_affinity.scene"] == str(scene_file)
    # The same render in-process gives the same image; the preview is its sRGB encoding.
    desc = load_scene_file(scene_file)
    from dataclasses import replace

    settings = replace(desc.sampler, rays=4, seed=3)
    image = render(desc.scene, desc.env, desc.camera, settings.build(desc.env), 4, desc.albedo, seed=3)
    np.testing.assert_array_equal(channels["G"], image.rgb[..., 1].numpy().astype(np.float32))
    assert (channels["candidates"][image.mask.numpy()] >= 0).all()
    ihdr, pixels = read_png(png)
    assert ihdr[:2] == (16, 12)
    expected = np.vectorize(lambda x: round(255 * srgb(x * 0.5)))(image.rgb.numpy())
    np.testing.assert_array_equal(pixels, expected)


def test_cli_affinity_override_on_an_emitting_scene_takes_the_mis_base(assets: Path, tmp_path: Path) -> None:
    # The file names another sampler and no base: --sampler affinity gets the base an emitting
    # scene defaults to (mis), not env (which misses the lamp's light and is refused).
    scene_file = write_scene(assets, edit('name = "affinity"\nbase = "mis"\n', 'name = "cosine"\n'), name="cosine-lamp.toml")
    out = tmp_path / "o.exr"
    assert main(["render", str(scene_file), "--out", str(out), "--sampler", "affinity", "--rays", "2"]) == 0
    header = read_exr_header(out)
    assert header["torch_affinity.sampler"] == "affinity" and header["torch_affinity.base"] == "mis"


def test_cli_sampler_override_is_exact_under_a_constant_map(assets: Path, tmp_path: Path) -> None:
    write_exr(tmp_path / "white.exr", {"RGB": np.full((4, 8, 3), 2.0, np.float32)})
    quad(50.0).export(tmp_path / "ground.ply")
    text = ('[environment]\nfile = "white.exr"\n[[mesh]]\nfile = "ground.ply"\nalbedo = [0.5, 0.25, 1.0]\n'
            "[camera]\nposition = [0, -3, 2]\nlook_at = [0, 0, 0]\nfov = 50\nwidth = 8\nheight = 6\n")
    scene_file = write_scene(tmp_path, text)
    out = tmp_path / "o.exr"
    assert main(["render", str(scene_file), "--out", str(out), "--sampler", "cosine", "--rays", "2"]) == 0
    c = read_exr(out)
    hit = c["candidates"] > 0
    assert hit.any()
    np.testing.assert_allclose(np.stack([c["R"], c["G"], c["B"]], -1)[hit], np.broadcast_to([1.0, 0.5, 2.0], (int(hit.sum()), 3)), rtol=1e-6)
    assert read_exr_header(out)["torch_affinity.sampler"] == "cosine"


def run_fails(args: list[str], capsys) -> str:
    assert main(args) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ")
    return err


def test_cli_failures_leave_no_output(assets: Path, tmp_path: Path, capsys, monkeypatch) -> None:
    out = tmp_path / "image.exr"
    broken = write_scene(assets, edit("fov = 40", "fov = 200"), "cli-broken.toml")
    assert "camera fov" in run_fails(["render", str(broken), "--out", str(out)], capsys)
    good = write_scene(assets, name="cli-good.toml")
    assert "output directory does not exist" in run_fails(["render", str(good), "--out", str(out), "--png", str(tmp_path / "no" / "p.png")], capsys)
    assert "--rays" in run_fails(["render", str(good), "--out", str(out), "--rays", "0"], capsys)
    assert "scene file not found" in run_fails(["render", str(tmp_path / "none.toml"), "--out", str(out)], capsys)
    assert "same file" in run_fails(["render", str(good), "--out", str(out), "--png", str(out)], capsys)
    # An output naming an input (the scene's own map) would replace it: refused, the map kept.
    env_file = load_scene_file(good).environment_file
    kept = env_file.read_bytes()
    assert "--out names the environment map input file" in run_fails(["render", str(good), "--out", str(env_file)], capsys)
    assert env_file.read_bytes() == kept
    # A failure writing the preview takes the image with it.
    import torch_affinity.io.png

    def fail(path, data):
        raise OSError(f"disk full: {path}")

    monkeypatch.setattr(torch_affinity.io.png, "write_bytes_atomic", fail)
    assert "disk full" in run_fails(["render", str(good), "--out", str(out), "--png", str(tmp_path / "p.png")], capsys)
    assert os.listdir(tmp_path) == []


def test_cli_module_subprocess(assets: Path, tmp_path: Path) -> None:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    broken = write_scene(assets, edit("rays = 8", "rays = -1"), "sub-broken.toml")
    r = subprocess.run([sys.executable, "-m", "torch_affinity", "render", str(broken), "--out", str(tmp_path / "x.exr")],
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 1 and "sampler.rays" in r.stderr and str(broken) in r.stderr
    assert os.listdir(tmp_path) == []
