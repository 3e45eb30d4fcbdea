"""Small scenes the package generates itself (examples, benchmarks, tests): nothing is downloaded.

Each builder returns a :class:`BuiltinScene`: occluder meshes, an environment map and shading
points with normals. All randomness comes from the ``seed`` argument.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np
import torch
import trimesh

from .envmap import EnvironmentMap
from .io.points import load_points
from .scene import Scene, load_meshes


@dataclass
class BuiltinScene:
    """A generated test scene.

    Attributes:
        name: short identifier.
        meshes: occluders (world space).
        env: the environment map.
        positions: (P, 3) float32 shading points.
        normals: (P, 3) float32 unit normals.
        radiance: per-mesh occluder radiance (n_meshes, 3) or ``None`` (black).
    """

    name: str
    meshes: list[trimesh.Trimesh]
    env: EnvironmentMap
    positions: torch.Tensor
    normals: torch.Tensor
    radiance: np.ndarray | None = field(default=None)

    def scene(self, threads: int | None = None) -> Scene | None:
        """The Embree scene of the meshes (``None`` when there are none)."""
        return Scene.from_trimesh(self.meshes, self.radiance, threads) if self.meshes else None


def sky_map(height: int = 64, sun_dir: tuple[float, float, float] = (0.5, 0.3, 0.8), sun_radiance: float = 2000.0, sun_radius_deg: float = 2.5) -> torch.Tensor:
    """A blue-to-white gradient sky, a dim ground, and a small bright disc sun; (H, 2H, 3) float32."""
    H, W = height, 2 * height
    theta = (torch.arange(H, dtype=torch.float64) + 0.5) * math.pi / H
    phi = (torch.arange(W, dtype=torch.float64) + 0.5) * 2 * math.pi / W
    t, p = torch.meshgrid(theta, phi, indexing="ij")
    d = torch.stack((torch.sin(t) * torch.cos(p), torch.sin(t) * torch.sin(p), torch.cos(t)), -1)
    up = d[..., 2].clamp_min(0.0)
    zenith, horizon = torch.tensor([0.25, 0.45, 1.0], dtype=torch.float64), torch.tensor([1.0, 1.0, 1.0], dtype=torch.float64)
    sky = horizon + (zenith - horizon) * up[..., None] ** 0.5
    ground = torch.tensor([0.15, 0.12, 0.1], dtype=torch.float64).expand_as(sky)
    rgb = torch.where((d[..., 2] > 0)[..., None], sky, ground).clone()
    s = torch.tensor(sun_dir, dtype=torch.float64)
    s = s / s.norm()
    in_sun = (d @ s) > math.cos(math.radians(sun_radius_deg))
    if not bool(in_sun.any()):  # a sun smaller than a pixel: light the nearest pixel
        in_sun = torch.zeros_like(in_sun)
        in_sun.view(-1)[int(torch.argmax((d @ s).reshape(-1)))] = True
    rgb[in_sun] = torch.tensor([1.0, 0.95, 0.85], dtype=torch.float64) * sun_radiance
    return rgb.to(torch.float32)


def hot_pixel_map(height: int = 32, row: int = 8, col: int = 5, value: float = 1e6) -> torch.Tensor:
    """A black (H, 2H, 3) float32 map but for one pixel of radiance ``value``."""
    rgb = torch.zeros(height, 2 * height, 3)
    rgb[row, col] = value
    return rgb


def ground_plane(size: float = 200.0, z: float = 0.0) -> trimesh.Trimesh:
    """A square of side ``size`` at height ``z`` facing +Z, two triangles."""
    h = size / 2
    v = np.array([[-h, -h, z], [h, -h, z], [h, h, z], [-h, h, z]])
    return trimesh.Trimesh(v, np.array([[0, 1, 2], [0, 2, 3]]), process=False)


def _ground_grid(n: int, half: float, rng: np.random.Generator, z: float = 0.0, jitter: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    x = (np.arange(n) + 0.5) / n * 2 * half - half
    gx, gy = np.meshgrid(x, x, indexing="ij")
    pos = np.stack((gx.ravel(), gy.ravel(), np.full(gx.size, z)), 1)
    if jitter:
        pos[:, :2] += rng.uniform(-half / n, half / n, (len(pos), 2))
    nrm = np.tile([0.0, 0.0, 1.0], (len(pos), 1))
    return torch.tensor(pos, dtype=torch.float32), torch.tensor(nrm, dtype=torch.float32)


def sphere_shadow(points_per_side: int = 16, env_height: int = 64, seed: int = 0, subdivisions: int = 4) -> BuiltinScene:
    """A unit sphere 1.5 above a 200-unit ground plane under a sky with a sun: points in its shadow."""
    rng = np.random.default_rng(seed)
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    sphere.apply_translation([0.0, 0.0, 1.5])
    sun = (0.5, 0.3, 0.8)
    pos, nrm = _ground_grid(points_per_side, 1.6, rng)
    pos[:, 0] -= 1.5 * sun[0] / sun[2]  # centre the grid on the sun shadow
    pos[:, 1] -= 1.5 * sun[1] / sun[2]
    env = EnvironmentMap(sky_map(env_height, sun))
    return BuiltinScene("sphere_shadow", [sphere, ground_plane()], env, pos, nrm)


def _room(windows: tuple[int, ...]) -> list[trimesh.Trimesh]:
    """A closed 6 x 6 x 3 room of slabs 0.1 thick, with a 1 x 1 window (y in [-0.5, 0.5], z in
    [1.5, 2.5]) in the +X wall (``+1`` in ``windows``) and/or the -X wall (``-1``)."""
    t = 0.1
    slabs = [
        ((6 + 2 * t, 6 + 2 * t, t), (0, 0, -t / 2)),  # floor
        ((6 + 2 * t, 6 + 2 * t, t), (0, 0, 3 + t / 2)),  # ceiling
        ((6, t, 3), (0, -3 - t / 2, 1.5)),  # -Y wall
        ((6, t, 3), (0, 3 + t / 2, 1.5)),  # +Y wall
    ]
    for side in (1, -1):
        x = side * (3 + t / 2)
        if side in windows:  # the wall around the window
            slabs += [
                ((t, 6 + 2 * t, 1.5), (x, 0, 0.75)),
                ((t, 6 + 2 * t, 0.5), (x, 0, 2.75)),
                ((t, 2.5 + t, 1.0), (x, -1.75 - t / 2, 2.0)),
                ((t, 2.5 + t, 1.0), (x, 1.75 + t / 2, 2.0)),
            ]
        else:
            slabs.append(((t, 6 + 2 * t, 3), (x, 0, 1.5)))
    return [trimesh.creation.box(extents=e, transform=trimesh.transformations.translation_matrix(c)) for e, c in slabs]


def window_room(points_per_side: int = 16, env_height: int = 64, seed: int = 0) -> BuiltinScene:
    """A closed 6 x 6 x 3 room lit through one 1 x 1 window in the +X wall: points on the floor."""
    rng = np.random.default_rng(seed)
    pos, nrm = _ground_grid(points_per_side, 2.8, rng)
    env = EnvironmentMap(sky_map(env_height, (0.8, 0.1, 0.45)))
    return BuiltinScene("window_room", _room((1,)), env, pos, nrm)


def subdivided(built: BuiltinScene, triangles: int) -> BuiltinScene:
    """The same scene with every triangle split into 4 (at its edges' midpoints), as many times
    as it takes to have at least ``triangles`` in all: the same surfaces, points and light, so
    the same answer, but dearer rays (a deeper BVH), as in a scene of real detail. Every mesh
    is split the same number of times.

    Raises:
        ValueError: ``triangles`` is not a positive int, or the scene has no mesh.
    """
    if isinstance(triangles, bool) or not isinstance(triangles, int) or triangles < 1:
        raise ValueError(f"triangles must be a positive int, got {triangles!r}")
    if not built.meshes:
        raise ValueError(f"scene {built.name!r} has no mesh to split")
    count, splits = sum(len(m.faces) for m in built.meshes), 0
    while count < triangles:
        count, splits = 4 * count, splits + 1
    meshes = []
    for mesh in built.meshes:
        vertices, faces = mesh.vertices, mesh.faces
        for _ in range(splits):  # midpoints of a triangle's edges lie in its plane
            vertices, faces = trimesh.remesh.subdivide(vertices, faces)
        meshes.append(trimesh.Trimesh(vertices, faces, process=False))
    return BuiltinScene(built.name, meshes, built.env, built.positions, built.normals, built.radiance)


def from_files(env: str, points: str, mesh: str | None = None, up: str = "z", rotate_deg: float = 0.0) -> BuiltinScene:
    """A scene of your own files, as the command line's ``gather`` reads them: an RGB
    equirectangular OpenEXR map (``up``, ``rotate_deg`` as in
    :meth:`~torch_affinity.EnvironmentMap.from_exr`), an ``.npz`` of ``positions`` and ``normals``,
    and optionally a mesh file (its parts black occluders). Named after the points file.

    Raises:
        FileNotFoundError, ValueError: a missing or unreadable file (the message names it).
    """
    environment = EnvironmentMap.from_exr(env, up, rotate_deg)  # (first: a missing map is the first error)
    positions, normals = load_points(points)
    meshes = []
    if mesh is not None:  # checked as gather checks it: a file without triangles is an error, not open sky
        meshes = load_meshes(mesh)
        try:
            Scene.from_trimesh(meshes, threads=1)
        except ValueError as err:
            raise ValueError(f"{mesh}: {err}") from None
    name = os.path.splitext(os.path.basename(points))[0]
    return BuiltinScene(name, meshes, environment, positions, normals)


LAMP_RADIANCE = 8.0
"""Radiance of the ceiling lamp of :func:`two_window_room`."""


def two_window_room(points_per_side: int = 16, env_height: int = 64, seed: int = 0) -> BuiltinScene:
    """The room of :func:`window_room` with a second window in the opposite (-X) wall and a
    1 x 1 ceiling lamp mesh of radiance :data:`LAMP_RADIANCE`: points on the floor see different
    light sources (the sunlit window, the other window, the lamp) depending on where they are,
    so neighbours differ. (An emitting mesh: a benchmark scene, not one of
    :data:`BUILTIN_SCENES`, whose ``example`` files carry no radiance.)"""
    rng = np.random.default_rng(seed)
    lamp = trimesh.creation.box(extents=(1.0, 1.0, 0.05), transform=trimesh.transformations.translation_matrix((0.0, 0.0, 2.97)))
    meshes = _room((1, -1)) + [lamp]
    radiance = np.zeros((len(meshes), 3), np.float32)
    radiance[-1] = LAMP_RADIANCE
    pos, nrm = _ground_grid(points_per_side, 2.8, rng)
    env = EnvironmentMap(sky_map(env_height, (0.8, 0.1, 0.45)))
    return BuiltinScene("two_window_room", meshes, env, pos, nrm, radiance)


def open_sky(points_per_side: int = 16, env_height: int = 64, seed: int = 0) -> BuiltinScene:
    """Points on a ground plane under an open sky: nothing occludes the upper hemisphere."""
    rng = np.random.default_rng(seed)
    pos, nrm = _ground_grid(points_per_side, 5.0, rng)
    return BuiltinScene("open_sky", [ground_plane()], EnvironmentMap(sky_map(env_height)), pos, nrm)


def clutter(points_per_side: int = 16, env_height: int = 64, seed: int = 0, n_boxes: int = 60) -> BuiltinScene:
    """A ground covered by random boxes; points on the ground between them."""
    rng = np.random.default_rng(seed)
    meshes = [ground_plane()]
    for _ in range(n_boxes):
        e = rng.uniform([0.3, 0.3, 0.3], [1.2, 1.2, 2.5])
        c = np.array([*rng.uniform(-5, 5, 2), e[2] / 2])
        rot = trimesh.transformations.rotation_matrix(rng.uniform(0, np.pi), [0, 0, 1])
        meshes.append(trimesh.creation.box(extents=e, transform=trimesh.transformations.translation_matrix(c) @ rot))
    pos, nrm = _ground_grid(points_per_side, 4.0, rng)
    # Keep points that are not inside a box footprint (a point inside a box sees nothing).
    inside = np.zeros(len(pos), bool)
    for m in meshes[1:]:
        inside |= m.contains(pos.numpy() + np.array([0, 0, 0.01]))
    keep = torch.from_numpy(~inside)
    return BuiltinScene("clutter", meshes, EnvironmentMap(sky_map(env_height)), pos[keep], nrm[keep])


def one_pixel_sun(points_per_side: int = 16, env_height: int = 32, seed: int = 0, value: float = 1e6) -> BuiltinScene:
    """A black map but for one pixel of ``value`` over a sphere and a ground: points in its shadow."""
    rng = np.random.default_rng(seed)
    row, col = env_height // 4, env_height // 6
    rgb = hot_pixel_map(env_height, row, col, value)
    theta = (row + 0.5) * math.pi / env_height
    phi = (col + 0.5) * math.pi / env_height
    sun = (math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta))
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    sphere.apply_translation([0.0, 0.0, 1.5])
    pos, nrm = _ground_grid(points_per_side, 1.6, rng)
    pos[:, 0] -= 1.5 * sun[0] / sun[2]
    pos[:, 1] -= 1.5 * sun[1] / sun[2]
    return BuiltinScene("one_pixel_sun", [sphere, ground_plane()], EnvironmentMap(rgb), pos, nrm)


BUILTIN_SCENES = {
    "sphere_shadow": sphere_shadow,
    "window_room": window_room,
    "open_sky": open_sky,
    "clutter": clutter,
    "one_pixel_sun": one_pixel_sun,
}

BENCHMARK_SCENES = {**BUILTIN_SCENES, "two_window_room": two_window_room}
"""The built-in scenes and the benchmark's emitting one."""
