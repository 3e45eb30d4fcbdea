"""Occluders: triangle meshes loaded with trimesh and queried with Embree (embreex).

All geometry is merged into one Embree scene, built once before the first query. Batches of rays
are split over a thread pool (1.2-1.6x on two cores: embreex's loop holds the GIL for part of
every query). The native engine queries a second Embree scene of the same triangles from compiled
code (:meth:`Scene.native_embree`).
"""

from __future__ import annotations

import functools
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING

import numpy as np
import torch

if TYPE_CHECKING:
    import trimesh

    from .native.embree import EmbreeScene

DEFAULT_RAY_EPSILON = 1e-5
"""Absolute floor of the ray-origin offset along the normal (scene units)."""

OFFSET_ULPS = 64
"""Ray-origin offset in float32 ulps of the point's largest coordinate magnitude."""

_MIN_CHUNK = 1 << 14

MESH_FORMATS = (".ply", ".obj", ".glb", ".gltf", ".stl", ".off")
"""Triangle-mesh file formats :meth:`Scene.from_file` reads."""


def offset_origins(
    positions: torch.Tensor, normals: torch.Tensor, epsilon: float = DEFAULT_RAY_EPSILON, scene: Scene | None = None, native: bool = True
) -> torch.Tensor:
    """Ray origins moved off the surface along the normal.

    The offset is ``max(epsilon, OFFSET_ULPS * ulp32(max_k |p_k|), surface)``: the floating-point
    error of a float32 position is a few ulps of its own largest coordinate (pbrt-v4 offsets by
    its error bound), so the offset grows with the magnitude of the point's coordinates, not with
    the size of the scene (a 200-unit ground plane does not move shadow edges near the origin),
    and an occluder 1e-3 |p| above a point is found at any |p| (the offset is about 7.6e-6 |p|).
    ``epsilon`` is the small absolute floor near the origin. With ``scene``, ``surface`` is the
    error of the triangle the point lies on (:func:`surface_offsets`): a large tilted triangle's
    plane is only known to ulps of its extent, wherever the point is on it. The origin is rounded
    to float32 after offsetting.

    Args:
        positions: (P, 3) shading points (coordinates at most
            :data:`~torch_affinity.validation.MAX_COORDINATE`, checked by ``check_points``).
        normals: (P, 3) unit normals on the side the rays leave from.
        epsilon: absolute floor of the offset, in (0, :data:`~torch_affinity.validation.MAX_RAY_EPSILON`].
        scene: the occluders, whose triangles under the points may call for more (or ``None``).
        native: probe them with the native engine's Embree scene (else embreex's: the torch
            engine's, so that a gather builds one BVH).

    Returns:
        (P, 3) float32 origins.

    Raises:
        ValueError: ``epsilon`` is not finite and in range.
    """
    from .validation import check_ray_epsilon

    epsilon = check_ray_epsilon(epsilon, "ray epsilon")
    # (numpy: the same IEEE operations as torch's, at a fifth of the call overhead)
    p = positions.detach().to(torch.float64).numpy()
    a = np.abs(p)
    offset = np.maximum(OFFSET_ULPS * _ulp32(np.maximum(np.maximum(a[..., 0], a[..., 1]), a[..., 2])[..., None]), epsilon)
    n = normals.detach().to(torch.float64).numpy()
    if scene is not None and len(p):
        offset = np.maximum(offset, surface_offsets(scene, p, n, offset[:, 0], native)[:, None])
    return torch.from_numpy((p + n * offset).astype(np.float32))


def _ulp32(x: np.ndarray) -> np.ndarray:
    """float32 ulps of non-negative float64 magnitudes ``x``, as float64."""
    m = x.astype(np.float32)
    return (np.nextafter(m, np.float32(math.inf)) - m).astype(np.float64)


def triangle_errors(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) float64 how far a point on each triangle may find the triangle's plane, as Embree
    tests rays against it: ``OFFSET_ULPS * sum_k |n_k| ulp32(range_k)`` (one compiled pass:
    :func:`torch_affinity.native.triangles.triangle_errors`).

    Embree takes the float32 vertices relative to the ray origin, so along axis ``k`` the plane
    is known to about ``ulp32(max_i |v_ik - o_k|)``, at most an ulp of the triangle's extent
    ``range_k`` along that axis for an origin on it; along the unit normal ``n`` that is the sum
    weighted by ``|n_k|`` (0 for a triangle normal to an axis: its vertices share that coordinate
    exactly, whatever its size). A 3000-unit triangle tilted by 45 degrees: about 0.013.
    """
    from .native.triangles import triangle_errors as compiled

    out = np.empty(len(faces), np.float64)
    compiled(np.ascontiguousarray(vertices), np.ascontiguousarray(faces), float(OFFSET_ULPS), out)
    return out


def surface_offsets(scene: Scene, positions: np.ndarray, normals: np.ndarray, offsets: np.ndarray, native: bool = True) -> np.ndarray:
    """(P,) float64 offsets the triangle each point lies on calls for (0 where none calls for
    more than ``offsets``, the (P,) float64 offsets of the points' own coordinates).

    Only the points whose own offset is below the scene's largest :func:`triangle_errors` are
    probed (none in a scene of axis-aligned or small triangles): rays from the point along
    ``+n`` and ``-n`` (``normals``: (P, 3) float64 unit) find the triangles within their own
    error of it (or within its own offset), whose errors it must then clear.

    Args:
        scene: the triangles; positions: (P, 3) float64 points; native: as in :func:`offset_origins`.
    """
    need = np.zeros(len(positions), np.float64)
    probe = np.flatnonzero(offsets < scene.largest_triangle_error)
    if not len(probe):
        return need
    origins = positions[probe].astype(np.float32)
    for sign in (1.0, -1.0):
        prim, distance = scene.closest_hits(origins, (sign * normals[probe]).astype(np.float32), native)
        hit = np.flatnonzero(prim >= 0)
        error = triangle_errors(scene.vertices, scene.faces[prim[hit]])
        under = distance[hit] <= np.maximum(error, offsets[probe[hit]])  # the point's own surface
        at = probe[hit[under]]
        need[at] = np.maximum(need[at], error[under])
    return need


def unoccludable(scene: Scene | None, origins: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """Whether no triangle of ``scene`` can occlude a ray leaving each origin into the hemisphere
    around its normal: the whole scene (its bounding box) lies on or behind the plane through the
    origin normal to the normal, where a ray ``o + t d`` with ``d . n > 0``, ``t > 0`` never goes
    (a point on the top of everything, under an open sky; every point without a scene).

    Args:
        scene: the occluders, or ``None``.
        origins: (P, 3) ray origins (offset off their surfaces); normals: (P, 3) unit normals.

    Returns:
        (P,) bool. Conservative: a point it does not flag may still see no occluder.
    """
    P = origins.shape[0]
    if scene is None:
        return torch.ones(P, dtype=torch.bool)
    n = normals.to(torch.float64).numpy()
    reach = np.where(n > 0, scene.box[1], scene.box[0]) * n  # the box corner farthest along n
    plane = origins.to(torch.float64).numpy() * n
    return torch.from_numpy(reach[:, 0] + reach[:, 1] + reach[:, 2] <= plane[:, 0] + plane[:, 1] + plane[:, 2])


def _some_area(vertices: np.ndarray, faces: np.ndarray, chunk: int = 4096) -> bool:
    """Whether some triangle of (V, 3) ``vertices`` and (F, 3) ``faces`` has a non-zero area
    (chunk by chunk: a mesh's first triangles nearly always answer it)."""
    for start in range(0, len(faces), chunk):
        tri = vertices[faces[start:start + chunk]]
        if (np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1) > 0).any():
            return True
    return False


def load_meshes(path: str | os.PathLike) -> list[trimesh.Trimesh]:
    """The triangle meshes of a file of one of :data:`MESH_FORMATS` (a multi-part scene's parts),
    read without trimesh's processing (its vertices as stored: :class:`Scene` then checks them).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: an unsupported format, an empty file, or one that cannot be read as a mesh,
            or not faithfully (:func:`~torch_affinity.io.meshes.check_mesh_file`; the message
            names the file).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"mesh file not found: {path or repr(path)}")
    suffix = os.path.splitext(path)[1].lower()
    if suffix not in MESH_FORMATS:
        raise ValueError(f"{path}: unsupported mesh format {suffix or '(no extension)'!r}: expected one of {', '.join(MESH_FORMATS)}")
    if os.path.getsize(path) == 0:
        raise ValueError(f"{path}: mesh file is empty (0 bytes)")
    import trimesh

    from .io.meshes import check_mesh_file

    check_mesh_file(path)  # (what trimesh would read without a word, but wrongly)
    try:
        loaded = trimesh.load(path, force="scene", process=False)
        return [m for m in loaded.dump() if isinstance(m, trimesh.Trimesh)]
    except Exception as err:  # trimesh raises many types for unreadable files
        raise ValueError(f"cannot read mesh {path}: {type(err).__name__}: {err}") from None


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
        from .validation import check_mesh_arrays, check_mesh_radiance, check_threads

        vertices, faces = check_mesh_arrays(vertices, faces)
        if not _some_area(vertices, faces):
            raise ValueError("mesh is degenerate: every triangle has zero area")
        self.vertices, self.faces = vertices, faces
        self.box = np.stack((vertices.min(0), vertices.max(0))).astype(np.float64)  # (2, 3) bounding box
        if mesh_ids is None:
            self.mesh_ids = np.zeros(len(faces), np.int64)
        else:
            ids = np.asarray(mesh_ids)
            if ids.shape != (len(faces),) or ids.dtype.kind not in "iu" or int(ids.min()) < 0:
                raise ValueError(f"mesh_ids must be ({len(faces)},) non-negative integers, one per face, got {ids.dtype} of shape {ids.shape}")
            meshes = len(faces) if radiance is None else max(len(faces), np.size(radiance) // 3)  # (at most one a face, or a radiance row)
            if int(ids.max()) >= meshes:
                raise ValueError(f"mesh_ids must number the meshes from 0, below {meshes} (the faces, or the radiance rows), got {int(ids.max())}")
            self.mesh_ids = ids.astype(np.int64)
        n_meshes = int(self.mesh_ids.max()) + 1
        radiance = np.zeros((n_meshes, 3), np.float32) if radiance is None else check_mesh_radiance(radiance, n_meshes)
        threads = check_threads(threads)
        self.radiance = torch.from_numpy(radiance)
        self.emissive = bool((radiance > 0).any())
        self._face_radiance = self.radiance[torch.from_numpy(self.mesh_ids)]
        # The two Embree scenes are built on first use: the native engine's (``native_embree``)
        # and embreex's (``_embree``: the torch engine, the camera, ``occluded``), so a gather
        # builds one BVH, not two (1.3 s of embreex's for 1.3 M triangles).
        self._native = None
        self._embreex = None
        self._build_lock = threading.Lock()
        self.threads = max(1, threads or os.cpu_count() or 1)
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None

    @classmethod
    def from_trimesh(
        cls, geometry: trimesh.Trimesh | trimesh.Scene | list[trimesh.Trimesh], radiance: np.ndarray | None = None, threads: int | None = None
    ) -> Scene:
        """Merge one mesh, a list of meshes, or a trimesh scene (transforms applied).

        ``radiance`` gives one RGB triple per mesh, in the order of the list or of the scene's
        geometry nodes (``Scene.dump()``); meshes without faces are dropped with their triple.
        """
        import trimesh  # (imported on use: 0.9 s that a gather on arrays does not need)

        if isinstance(geometry, trimesh.Scene):
            meshes = [m for m in geometry.dump() if isinstance(m, trimesh.Trimesh)]
        elif isinstance(geometry, trimesh.Trimesh):
            meshes = [geometry]
        else:
            meshes = list(geometry)
            for k, m in enumerate(meshes):
                if not isinstance(m, trimesh.Trimesh):
                    raise ValueError(f"geometry[{k}] is a {type(m).__name__}, not a trimesh.Trimesh (a triangle mesh)")
        if radiance is not None:  # one triple per mesh given, empty meshes included: keep them aligned
            try:
                radiance = np.asarray(radiance, np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"occluder radiance must be numbers, one RGB triple per mesh, got {radiance!r}") from None
            if radiance.size != 3 * len(meshes):
                raise ValueError(f"occluder radiance must be {len(meshes)} RGB triples (one per mesh), got {radiance.size} values")
            radiance = radiance.reshape(-1, 3)[[k for k, m in enumerate(meshes) if len(m.faces)]]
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
        """Load a mesh file of one of :data:`MESH_FORMATS`; a multi-part scene is merged.

        The file is read without trimesh's processing, so its vertices are checked as stored: a
        NaN vertex is an error, not a silently dropped face.

        Raises:
            FileNotFoundError: the file does not exist.
            ValueError: an unsupported format, a file that cannot be read as a mesh, or a mesh
                that is empty, degenerate or has non-finite vertices (the message names the file).
        """
        path = os.fspath(path)
        meshes = load_meshes(path)
        try:
            return cls.from_trimesh(meshes, radiance, threads)
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None

    def native_embree(self) -> EmbreeScene:
        """The same triangles as an Embree scene the native engine queries from compiled code
        (:class:`~torch_affinity.native.embree.EmbreeScene`), built on first use and kept (its
        own copy of the triangles and BVH; embreex's, for the torch engine and the camera, is
        built only if they are used).

        Raises:
            RuntimeError: Embree's library cannot be loaded.
        """
        with self._build_lock:
            if self._native is None:
                from .native.embree import EmbreeScene

                self._native = EmbreeScene(self.vertices, self.faces)
            return self._native

    @property
    def _embree(self):
        """embreex's scene of the triangles (``rtcore_scene.EmbreeScene``), built on first use
        with its BVH (before the first real query, so that threads do not race to build it)."""
        with self._build_lock:
            if self._embreex is None:
                from embreex import rtcore_scene
                from embreex.mesh_construction import TriangleMesh

                scene = rtcore_scene.EmbreeScene()
                TriangleMesh(scene, self.vertices, self.faces)
                scene.run(np.zeros((1, 3), np.float32), np.array([[0, 0, 1]], np.float32), query="OCCLUDED")
                self._embreex = scene
            return self._embreex

    @property
    def n_triangles(self) -> int:
        return len(self.faces)

    def _run(self, origins: np.ndarray, directions: np.ndarray, query: str) -> np.ndarray:
        n = len(origins)
        embree = self._embree
        if self._pool is None or n < 2 * _MIN_CHUNK:
            return embree.run(origins, directions, query=query)
        bounds = np.linspace(0, n, self.threads + 1).astype(np.int64)
        parts = self._pool.map(
            lambda k: embree.run(origins[bounds[k] : bounds[k + 1]], directions[bounds[k] : bounds[k + 1]], query=query),
            range(self.threads),
        )
        return np.concatenate(list(parts))

    @functools.cached_property
    def largest_triangle_error(self) -> float:
        """The largest :func:`triangle_errors` of the scene's triangles (computed on first use):
        a point whose own offset is at least this needs no probe."""
        return float(triangle_errors(self.vertices, self.faces).max())

    def closest_hits(self, origins: np.ndarray, directions: np.ndarray, native: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """The triangle each ray (N, 3) float32 hits first, or -1, as (N,) int32, and its distance,
        (N,) float32 (huge where nothing is hit): from the native engine's Embree scene
        (``native``, unless its library cannot be loaded) or embreex's (the same answers)."""
        try:
            if native:
                return self.native_embree().closest_hits(origins, directions)
        except RuntimeError:
            pass
        out = self._embree.run(np.ascontiguousarray(origins, np.float32), np.ascontiguousarray(directions, np.float32), query="INTERSECT", output=1)
        return out["primID"].astype(np.int32), out["tfar"].astype(np.float32)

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
