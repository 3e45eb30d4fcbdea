"""Images of Lambertian meshes lit by an environment map: one batched irradiance gather per image.

Every camera pixel is shaded by what its primary ray sees:

- a non-emissive mesh: the diffuse reflection ``albedo * E / pi`` of the irradiance ``E``
  gathered at the hit point about the camera-facing geometric normal (direct light only: the
  gather rays see the environment, black occluders and emitting meshes, as in
  :func:`~torch_affinity.gather.gather_irradiance`);
- an emissive mesh (any channel of its :attr:`Scene.radiance` positive): that radiance;
- nothing: the environment radiance ``env.eval(direction)`` of the camera ray.

Each reflected pixel value is as unbiased as the gather's estimator (exactly unbiased with the
default candidate budget) and carries its estimated variance ``albedo^2 / pi^2 * Var(E)``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from .camera import PinholeCamera, primary_hits
from .envmap import EnvironmentMap
from .gather import gather_irradiance
from .io.exr import write_exr
from .scene import DEFAULT_RAY_EPSILON, Scene

DEFAULT_ALBEDO = 0.8
"""Grey albedo of every mesh when none is given."""


@dataclass
class Image:
    """A rendered image and its per-pixel records (all tensors (H, W, ...), row 0 at the top).

    Attributes:
        rgb: (H, W, 3) float64 radiance: reflected, emitted, or the environment for background.
        irradiance: (H, W, 3) float64 gathered irradiance E (0 off reflecting pixels).
        variance: (H, W, 3) float64 estimated variance of ``rgb`` (0 where it is exact:
            background and emissive pixels).
        traced: (H, W) int64 rays traced per pixel; candidates: (H, W) int64 candidates drawn.
        position: (H, W, 3) float64 hit points (0 for background).
        normal: (H, W, 3) float64 camera-facing unit geometric normals ((0, 0, 0) for background).
        albedo: (H, W, 3) float64 albedo of the hit mesh (0 for background and emissive meshes).
        mask: (H, W) bool, True where the primary ray hit a mesh.
        seconds: wall time of the render.
    """

    rgb: torch.Tensor
    irradiance: torch.Tensor
    variance: torch.Tensor
    traced: torch.Tensor
    candidates: torch.Tensor
    position: torch.Tensor
    normal: torch.Tensor
    albedo: torch.Tensor
    mask: torch.Tensor
    seconds: float

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])


def check_albedo(albedo: np.ndarray | torch.Tensor | None, n_meshes: int) -> torch.Tensor:
    """Per-mesh albedo as (n_meshes, 3) float64 (default :data:`DEFAULT_ALBEDO` grey).

    Raises:
        ValueError: wrong shape, or values that are not finite and in [0, 1].
    """
    if albedo is None:
        return torch.full((n_meshes, 3), DEFAULT_ALBEDO, dtype=torch.float64)
    a = torch.as_tensor(np.asarray(albedo, dtype=np.float64))
    if a.shape != (n_meshes, 3):
        raise ValueError(f"albedo must have shape ({n_meshes}, 3), one RGB triple per mesh, got {tuple(a.shape)}")
    if not bool(torch.isfinite(a).all()) or bool((a < 0).any()) or bool((a > 1).any()):
        raise ValueError(f"albedo must be finite and in [0, 1], got {a.tolist()}")
    return a


def render(
    scene: Scene | None,
    env: EnvironmentMap,
    camera: PinholeCamera,
    sampler,
    rays: int,
    albedo: np.ndarray | torch.Tensor | None = None,
    *,
    seed: int = 0,
    budget: str = "candidates",
    max_candidates: int | None = None,
    sequence: str = "halton",
    ray_epsilon: float = DEFAULT_RAY_EPSILON,
    progress: bool = True,
) -> Image:
    """Render an image: primary hits, then one batched gather over every reflecting pixel.

    Deterministic for a given ``seed`` (every random number comes from the gather's seed).

    Args:
        scene: the meshes (occluders and visible surfaces), or ``None`` (only the environment).
        env: the environment map (background and lighting).
        camera: the camera.
        sampler: the gather's direction sampler (a base sampler or an ``AffinitySampler``).
        rays: candidates per pixel (traced rays per pixel with ``budget="traced"``).
        albedo: (n_meshes, 3) albedo in [0, 1] per :attr:`Scene.mesh_ids` id, or ``None``
            for :data:`DEFAULT_ALBEDO` grey.
        seed: seed of the gather.
        budget, max_candidates, sequence, ray_epsilon, progress: passed to
            :func:`~torch_affinity.gather.gather_irradiance`.

    Returns:
        An :class:`Image` of ``camera.height`` x ``camera.width`` pixels.

    Raises:
        ValueError: a bad ``albedo``, ``rays`` or argument type (and the gather's own errors).
    """
    from .validation import check_rays, check_scene_and_sampler, check_seed

    if not isinstance(env, EnvironmentMap):
        raise ValueError(f"env must be an EnvironmentMap, got {type(env).__name__}")
    if not isinstance(camera, PinholeCamera):
        raise ValueError(f"camera must be a PinholeCamera, got {type(camera).__name__}")
    check_scene_and_sampler(scene, sampler)
    if isinstance(rays, (torch.Tensor, np.ndarray)) and rays.ndim > 0:  # (which pixels reflect is known only inside)
        raise ValueError(f"rays must be one number of candidates for every pixel, got a tensor of shape {tuple(rays.shape)}")
    rays = check_rays(rays, 1)
    check_seed(seed)
    start = time.perf_counter()
    n_meshes = 0 if scene is None else int(scene.radiance.shape[0])
    mesh_albedo = check_albedo(albedo, n_meshes)
    _, directions = camera.rays()
    hits = primary_hits(scene, camera)
    N = len(directions)
    rgb = env.eval(directions).to(torch.float64)
    irradiance = torch.zeros(N, 3, dtype=torch.float64)
    variance = torch.zeros(N, 3, dtype=torch.float64)
    traced = torch.zeros(N, dtype=torch.int64)
    candidates = torch.zeros(N, dtype=torch.int64)
    pixel_albedo = torch.zeros(N, 3, dtype=torch.float64)
    if scene is not None and bool(hits.mask.any()):
        mesh_radiance = scene.radiance.to(torch.float64)
        emissive_mesh = (mesh_radiance > 0).any(1)
        ids = hits.mesh_id.clamp_min(0)
        emissive = hits.mask & emissive_mesh[ids]
        reflecting = hits.mask & ~emissive
        rgb[emissive] = mesh_radiance[ids[emissive]]
        pixel_albedo[reflecting] = mesh_albedo[ids[reflecting]]
        if bool(reflecting.any()):
            result = gather_irradiance(
                scene, hits.position[reflecting], hits.normal[reflecting], sampler, rays, budget=budget,
                max_candidates=max_candidates, seed=seed, sequence=sequence, ray_epsilon=ray_epsilon, progress=progress,
            )
            a = pixel_albedo[reflecting]
            irradiance[reflecting] = result.irradiance
            rgb[reflecting] = a * result.irradiance / math.pi
            # A zero albedo channel reflects nothing, exactly: variance 0, not 0 x inf = NaN.
            variance[reflecting] = torch.where(a > 0, a * a / (math.pi * math.pi) * result.variance, 0.0)
            traced[reflecting] = result.traced
            candidates[reflecting] = result.candidates
    H, W = camera.height, camera.width
    return Image(
        rgb=rgb.reshape(H, W, 3), irradiance=irradiance.reshape(H, W, 3), variance=variance.reshape(H, W, 3),
        traced=traced.reshape(H, W), candidates=candidates.reshape(H, W), position=hits.position.reshape(H, W, 3),
        normal=hits.normal.reshape(H, W, 3), albedo=pixel_albedo.reshape(H, W, 3), mask=hits.mask.reshape(H, W),
        seconds=time.perf_counter() - start,
    )


SETTINGS_PREFIX = "torch_affinity."
"""Namespace of the EXR header attributes written by :func:`write_image_exr`."""


def image_channels(image: Image) -> dict[str, torch.Tensor]:
    """The EXR channels of an image: name -> (H, W) tensor.

    ``R, G, B`` (rgb), ``variance.R/G/B``, ``irradiance.R/G/B``, ``position.X/Y/Z``,
    ``normal.X/Y/Z``, ``albedo.R/G/B`` (float64 here, FLOAT on disk), ``traced`` and
    ``candidates`` (int64 here, UINT on disk).
    """
    channels: dict[str, torch.Tensor] = {}
    for layer, tensor, names in (
        ("", image.rgb, "RGB"), ("variance.", image.variance, "RGB"), ("irradiance.", image.irradiance, "RGB"),
        ("position.", image.position, "XYZ"), ("normal.", image.normal, "XYZ"), ("albedo.", image.albedo, "RGB"),
    ):
        for k, c in enumerate(names):
            channels[layer + c] = tensor[..., k]
    channels["traced"], channels["candidates"] = image.traced, image.candidates
    return channels


def write_image_exr(path: str, image: Image, settings: dict[str, object] | None = None) -> None:
    """Write an image and its records as one multi-channel EXR file, atomically.

    Channels as in :func:`image_channels`. Header: every setting as a string attribute named
    ``torch_affinity.<key>`` (keys already carrying the prefix are kept as they are), plus
    ``torch_affinity.seconds`` (the render's wall time).

    Args:
        path: target ``.exr`` path (written through :func:`torch_affinity.io.exr.write_exr`:
            a temporary file beside it, then ``os.replace``).
        image: the rendered image.
        settings: render settings (sampler, rays, seed, ...); values are stored with ``str``.

    Raises:
        ValueError, TypeError, RuntimeError, OSError: as :func:`torch_affinity.io.exr.write_exr`.
    """
    header = {SETTINGS_PREFIX + "seconds": f"{image.seconds:.6f}"}
    for key, value in (settings or {}).items():
        header[key if key.startswith(SETTINGS_PREFIX) else SETTINGS_PREFIX + key] = str(value)
    write_exr(path, {k: v.numpy() for k, v in image_channels(image).items()}, header)


__all__ = ["DEFAULT_ALBEDO", "Image", "check_albedo", "image_channels", "render", "write_image_exr"]
