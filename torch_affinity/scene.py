"""Occluders: triangle meshes loaded with trimesh and queried with Embree (embreex).

All geometry is merged into one Embree scene, built once before the first query. Batches of rays
are split over a thread pool (embreex releases the GIL during the queries).
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
import trimesh

DEFAULT_RAY_EPSILON = 1e-4
"""Ray origin offset along the normal, relative to the point's largest coordinate magnitude."""

_MIN_CHUNK = 1 << 14


def offset_origins(positions: torch.Tensor, normals: torch.Tensor, epsilon: float = DEFAULT_RAY_EPSILON) -> torch.Tensor:
    """Ray origins moved off the surface along the normal.

    The offset is ``epsilon * max(1, max_k |p_k|)``: floating-point error of a hit point grows
    with the magnitude of its own coordinates (pbrt-v4's ``OffsetRayOrigin``), not with the size
    of the scene, so a 200-unit ground plane does not move shadow edges near the origin.

    Args:
        positions: (P, 3) shading points.
        normals: (P, 3) unit normals on the side the rays leave from.
        epsilon: relative offset.

    Returns:
        (P, 3) float32 origins.

    Raises:
        ValueError: ``epsilon`` is not finite and positive.
    """
    if not (math.isfinite(epsilon) and epsilon > 0):
        raise ValueError(f"ray epsilon must be finite and positive, got {epsilon}")
    p = positions.to(torch.float64)
    scale = p.abs().amax(-1, keepdim=True).clamp_min(1.0)
    return (p + normals.to(torch.float64) * (epsilon * scale)).to(torch.float32)


class Scene:
    """Triangle occluders with optional constant radiance per mesh, queried with Embree.

    Args:
        vertices: (V, 3) vertex positions.
        faces: (F, 3) integer vertex indices.
        mesh_ids: (F,) index of the mesh each face came from (default: all 0).
        radiance: (n_meshes, 3) radiance a ray returns when it hits each mesh (default black).
        threads: threads for large batches (default: ``os.cpu_count()``).

    Raises:
        ValueError: no faces, non-finite vertices, faces indexing outside the vertices, or no
            triangle of non-zero area; wrong ``radiance`` shape or negative/non-finite radiance.
    """

    def __init__(
        self,
        vertices: np.ndarray,
        faces: np.ndarray,
        mesh_ids: np.ndarray | None = None,
        radiance: np.ndarray | None = None,
        threads: int | None = None,
    ) -> None:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        vertices = np.ascontiguousarray(vertices, dtype=np.float32)
        faces = np.ascontiguousarray(faces, dtype=np.int32)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"mesh needs vertices (V, 3) and faces (F, 3), got {vertices.shape} and {faces.shape}")
        if len(faces) == 0:
            raise ValueError("mesh is empty: it has no faces")
        if not np.isfinite(vertices).all():
            raise ValueError("mesh has non-finite vertex coordinates")
        if faces.min() < 0 or faces.max() >= len(vertices):
            raise ValueError(f"mesh faces index vertices outside 0..{len(vertices) - 1}")
        tri = vertices[faces]
        area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        if not (area2 > 0).any():
            raise ValueError("mesh is degenerate: every triangle has zero area")
        self.vertices, self.faces = vertices, faces
        self.mesh_ids = np.zeros(len(faces), np.int64) if mesh_ids is None else np.asarray(mesh_ids, np.int64)
        n_meshes = int(self.mesh_ids.max()) + 1
        if radiance is None:
            radiance = np.zeros((n_meshes, 3), np.float32)
        radiance = np.asarray(radiance, np.float32).reshape(-1, 3)
        if len(radiance) != n_meshes or not np.isfinite(radiance).all() or (radiance < 0).any():
            raise ValueError(f"occluder radiance must be {n_meshes} finite non-negative RGB triples, got {radiance.tolist()}")
        self.radiance = torch.from_numpy(radiance)
        self.emissive = bool((radiance > 0).any())
        self._face_radiance = self.radiance[torch.from_numpy(self.mesh_ids)]
        self._embree = rtcore_scene.EmbreeScene()
        TriangleMesh(self._embree, vertices, faces)
        self.threads = max(1, threads or os.cpu_count() or 1)
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None
        # Build the BVH now, before the first real query.
        self._embree.run(np.zeros((1, 3), np.float32), np.array([[0, 0, 1]], np.float32), query="OCCLUDED")

    @classmethod
    def from_trimesh(
        cls, geometry: trimesh.Trimesh | trimesh.Scene | list[trimesh.Trimesh], radiance: np.ndarray | None = None, threads: int | None = None
    ) -> Scene:
        """Merge one mesh, a list of meshes, or a trimesh scene (transforms applied).

        ``radiance`` gives one RGB triple per mesh, in the order of the list or of the scene's
        geometry nodes (``Scene.dump()``).
        """
        if isinstance(geometry, trimesh.Scene):
            meshes = [m for m in geometry.dump() if isinstance(m, trimesh.Trimesh)]
        elif isinstance(geometry, trimesh.Trimesh):
            meshes = [geometry]
        else:
            meshes = list(geometry)
        meshes = [m for m in meshes if len(m.faces)]
        if not meshes:
            raise ValueError("mesh is empty: no triangles found")
        offsets = np.cumsum([0] + [len(m.vertices) for m in meshes])
        vertices = np.concatenate([m.vertices for m in meshes])
        faces = np.concatenate([m.faces + o for m, o in zip(meshes, offsets)])
        ids = np.concatenate([np.full(len(m.faces), k) for k, m in enumerate(meshes)])
        return cls(vertices, faces, ids, radiance, threads)

    @classmethod
    def from_file(cls, path: str | os.PathLike, radiance: np.ndarray | None = None, threads: int | None = None) -> Scene:
        """Load a ``.ply``, ``.obj``, ``.glb`` (or any trimesh format) file; a multi-part scene is merged.

        Raises:
            FileNotFoundError: the file does not exist.
            ValueError: it cannot be read as a mesh, or the mesh is empty or degenerate.
        """
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"mesh file not found: {path}")
        try:
            loaded = trimesh.load(path, force="scene")
        except Exception as err:  # trimesh raises many types for unreadable files
            raise ValueError(f"cannot read mesh {path}: {err}") from None
        try:
            return cls.from_trimesh(loaded, radiance, threads)
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None

    @property
    def n_triangles(self) -> int:
        return len(self.faces)

    def _run(self, origins: np.ndarray, directions: np.ndarray, query: str) -> np.ndarray:
        n = len(origins)
        if self._pool is None or n < 2 * _MIN_CHUNK:
            return self._embree.run(origins, directions, query=query)
        bounds = np.linspace(0, n, self.threads + 1).astype(np.int64)
        parts = self._pool.map(
            lambda k: self._embree.run(origins[bounds[k] : bounds[k + 1]], directions[bounds[k] : bounds[k + 1]], query=query),
            range(self.threads),
        )
        return np.concatenate(list(parts))

    def occluded(self, origins: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        """Whether each ray hits any triangle (Embree OCCLUDED query).

        Args:
            origins: (N, 3) ray origins (already offset off their surfaces).
            directions: (N, 3) unit directions.

        Returns:
            (N,) int32, 1 where occluded, 0 where the ray escapes.
        """
        o = np.ascontiguousarray(origins.numpy(), dtype=np.float32)
        d = np.ascontiguousarray(directions.numpy(), dtype=np.float32)
        if len(o) == 0:
            return torch.zeros(0, dtype=torch.int32)
        hit = self._run(o, d, "OCCLUDED")  # 0 occluded, -1 free
        return torch.from_numpy(hit + 1)

    def hit_radiance(self, origins: torch.Tensor, directions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Closest-hit query: occlusion and the radiance of the mesh each ray hits.

        Args:
            origins: (N, 3) ray origins; directions: (N, 3) unit directions.

        Returns:
            ``(occluded, radiance)``: (N,) int32 and (N, 3) float32 (zero where nothing is hit).
        """
        o = np.ascontiguousarray(origins.numpy(), dtype=np.float32)
        d = np.ascontiguousarray(directions.numpy(), dtype=np.float32)
        if len(o) == 0:
            return torch.zeros(0, dtype=torch.int32), torch.zeros(0, 3)
        prim = torch.from_numpy(self._run(o, d, "INTERSECT").astype(np.int64))
        hit = prim >= 0
        radiance = torch.zeros(len(o), 3)
        radiance[hit] = self._face_radiance[prim[hit]]
        return hit.to(torch.int32), radiance
