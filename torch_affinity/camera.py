"""A pinhole camera and its primary rays' closest hits (Embree INTERSECT queries).

Image conventions: pixel (row i, column j) of an H x W image is sampled at its centre; row 0 is
the top of the image and column 0 its left edge. The camera frame is right-handed:
``forward = normalize(look_at - position)``, ``right = normalize(forward x up)`` (image +x) and
``true_up = right x forward`` (image -row direction).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .scene import Scene

_PARALLEL_TOLERANCE = 1e-6
"""``|forward x up| / |up|`` below this counts as an up vector parallel to the view direction."""


def _vector(name: str, value) -> tuple[float, float, float]:
    """A finite 3-vector as a tuple of floats; ``ValueError`` naming ``name`` otherwise."""
    array = np.asarray(value, dtype=np.float64)
    if array.shape != (3,) or not np.isfinite(array).all():
        raise ValueError(f"camera {name} must be 3 finite numbers, got {value!r}")
    return tuple(float(x) for x in array)


@dataclass(frozen=True)
class PinholeCamera:
    """A pinhole camera with a vertical field of view.

    Args:
        position: (3,) eye position.
        look_at: (3,) point the camera looks at (the image centre's ray passes through it).
        up: (3,) approximate up direction; must not be parallel to the view direction.
        fov_deg: vertical field of view in degrees, in (0, 180).
        width: image width in pixels (>= 1).
        height: image height in pixels (>= 1).

    Raises:
        ValueError: non-finite vectors, ``look_at == position``, a zero-length ``up`` or one
            parallel to the view direction, ``fov_deg`` outside (0, 180), or a size that is not
            a positive integer up to 32768, or an image whose render would need more than
            :data:`~torch_affinity.validation.MEMORY_LIMIT` bytes. Each message names the parameter.
    """

    position: tuple[float, float, float]
    look_at: tuple[float, float, float]
    up: tuple[float, float, float]
    fov_deg: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("position", "look_at", "up"):
            object.__setattr__(self, name, _vector(name, getattr(self, name)))
        from .validation import IMAGE_BYTES_PER_PIXEL, MAX_IMAGE_SIDE, MEMORY_LIMIT, check_int

        for name in ("width", "height"):
            object.__setattr__(self, name, check_int(f"camera {name}", getattr(self, name), maximum=MAX_IMAGE_SIDE, positive=True))
        need = self.width * self.height * IMAGE_BYTES_PER_PIXEL
        if need > MEMORY_LIMIT:
            raise ValueError(
                f"camera of {self.width}x{self.height} pixels needs about {need / 2**30:.1f} GiB to render, "
                f"more than the limit of {MEMORY_LIMIT / 2**30:.0f} GiB: lower width or height"
            )
        fov = self.fov_deg
        if isinstance(fov, bool) or not isinstance(fov, (int, float, np.number)) or not (0.0 < float(fov) < 180.0):
            raise ValueError(f"camera fov must be in (0, 180) degrees, got {fov!r}")
        object.__setattr__(self, "fov_deg", float(fov))
        view = np.subtract(self.look_at, self.position)
        if not np.linalg.norm(view) > 0:
            raise ValueError(f"camera look_at must differ from position, both are {list(self.position)}")
        up_length = float(np.linalg.norm(self.up))
        if not up_length > 0:
            raise ValueError("camera up has zero length")
        if np.linalg.norm(np.cross(view / np.linalg.norm(view), np.divide(self.up, up_length))) < _PARALLEL_TOLERANCE:
            raise ValueError(f"camera up {list(self.up)} is parallel to the view direction {view.tolist()}")

    def basis(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The orthonormal camera frame ``(right, true_up, forward)``, each (3,) float64."""
        forward = torch.nn.functional.normalize(torch.tensor(self.look_at, dtype=torch.float64) - torch.tensor(self.position, dtype=torch.float64), dim=0)
        right = torch.nn.functional.normalize(torch.linalg.cross(forward, torch.tensor(self.up, dtype=torch.float64)), dim=0)
        return right, torch.linalg.cross(right, forward), forward

    def directions64(self) -> torch.Tensor:
        """(H * W, 3) float64 unit ray directions through the pixel centres, row-major from the top left."""
        right, true_up, forward = self.basis()
        half_h = math.tan(math.radians(self.fov_deg) / 2)
        half_w = half_h * self.width / self.height
        x = ((torch.arange(self.width, dtype=torch.float64) + 0.5) / self.width * 2 - 1) * half_w  # (W,)
        y = (1 - (torch.arange(self.height, dtype=torch.float64) + 0.5) / self.height * 2) * half_h  # (H,)
        d = forward + x[None, :, None] * right + y[:, None, None] * true_up  # (H, W, 3)
        return torch.nn.functional.normalize(d.reshape(-1, 3), dim=1)

    def rays(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Primary rays through the pixel centres, row-major (row 0 at the top, +x to the right).

        Returns:
            ``(origins, directions)``: (H * W, 3) float32 each; every origin is the camera
            position, every direction has unit length.
        """
        d = self.directions64()
        origins = torch.tensor(self.position, dtype=torch.float32).expand(len(d), 3).contiguous()
        return origins, d.to(torch.float32)


@dataclass
class Hits:
    """Closest hits of N primary rays (background rays: ``mask`` False, zeros / -1 elsewhere).

    Attributes:
        mask: (N,) bool, True where the ray hit a triangle.
        position: (N, 3) float64 hit points ``origin + t * direction``.
        normal: (N, 3) float64 unit geometric normals of the hit triangles (from the mesh's
            faces, not interpolated), flipped to face the camera; (0, 0, 0) for background.
        mesh_id: (N,) int64 mesh id (:attr:`Scene.mesh_ids`) of the hit triangle, -1 for background.
        face: (N,) int64 index of the hit triangle in ``Scene.faces``, -1 for background.
        distance: (N,) float64 ray parameter ``t`` of the hit (unit directions: the distance), inf for background.
    """

    mask: torch.Tensor
    position: torch.Tensor
    normal: torch.Tensor
    mesh_id: torch.Tensor
    face: torch.Tensor
    distance: torch.Tensor


def primary_hits(scene: Scene | None, camera: PinholeCamera) -> Hits:
    """Trace the camera's primary rays with Embree closest-hit queries.

    Args:
        scene: the meshes, or ``None`` (every pixel is background).
        camera: the camera.

    Returns:
        :class:`Hits` of the H * W rays of :meth:`PinholeCamera.rays`, row-major.
    """
    origins, directions = camera.rays()
    n = len(origins)
    mask = torch.zeros(n, dtype=torch.bool)
    position = torch.zeros(n, 3, dtype=torch.float64)
    normal = torch.zeros(n, 3, dtype=torch.float64)
    mesh_id = torch.full((n,), -1, dtype=torch.int64)
    face = torch.full((n,), -1, dtype=torch.int64)
    distance = torch.full((n,), math.inf, dtype=torch.float64)
    if scene is None:
        return Hits(mask, position, normal, mesh_id, face, distance)
    hit, tfar = scene.native_embree().closest_hits(origins.numpy(), directions.numpy())  # the gathers' own Embree scene
    prim = torch.from_numpy(hit.astype(np.int64))
    mask = prim >= 0
    idx = prim[mask]
    t = torch.from_numpy(tfar.astype(np.float64))[mask]
    d = directions.to(torch.float64)[mask]
    position[mask] = origins.to(torch.float64)[mask] + t[:, None] * d
    tri = torch.from_numpy(scene.vertices.astype(np.float64))[torch.from_numpy(scene.faces.astype(np.int64))[idx]]  # (n, 3, 3)
    ng = torch.nn.functional.normalize(torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), dim=1)
    normal[mask] = torch.where(((ng * d).sum(1) > 0)[:, None], -ng, ng)
    mesh_id[mask] = torch.from_numpy(scene.mesh_ids)[idx]
    face[mask] = idx
    distance[mask] = t
    return Hits(mask, position, normal, mesh_id, face, distance)


__all__ = ["Hits", "PinholeCamera", "primary_hits"]
