"""Embree's C API for the native loop: the library embreex loads, called from compiled code.

The native engine traces its rays inside its compiled round loop (no Python, no GIL between
rounds), through Embree's packet queries ``rtcOccluded8`` and ``rtcIntersect8`` (8 rays a call) handed
to Numba as ctypes function pointers. :class:`EmbreeScene` builds its own Embree scene of a
:class:`~torch_affinity.scene.Scene`'s triangles, with the settings embreex uses (robust
traversal; rays from tnear 0 to tfar 1e37, full mask), so it answers every query as the
Scene's embreex queries do, which the torch engine uses (the engines' agreement tests check
it). The library is Embree 4, the one embreex ships and has already loaded.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import glob
import os
import threading

import numpy as np

PACKET_FUNCTION = ctypes.CFUNCTYPE(None, ctypes.c_size_t, ctypes.c_size_t, ctypes.c_size_t, ctypes.c_size_t)
"""``rtcOccluded8`` / ``rtcIntersect8``: (valid mask, scene, 8-ray packet or ray-hit packet,
arguments), every pointer an integer."""

CLOCK_FUNCTION = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_int, ctypes.c_size_t)
"""``clock_gettime``: (clock id, timespec pointer)."""

CLOCK_MONOTONIC = 1  # Linux

_RTC_SCENE_FLAG_ROBUST = 1 << 2
_RTC_GEOMETRY_TYPE_TRIANGLE = 0
_RTC_BUFFER_TYPE_INDEX, _RTC_BUFFER_TYPE_VERTEX = 0, 1
_RTC_FORMAT_UINT3, _RTC_FORMAT_FLOAT3 = 0x5003, 0x9003

_lock = threading.Lock()
_loaded: ctypes.CDLL | None = None


def _library_path() -> str | None:
    """The path of the Embree 4 library embreex uses: the one this process has mapped after
    importing embreex (Linux), else the one beside its package, else the system's."""
    import embreex
    from embreex import rtcore_scene  # noqa: F401  (maps the library)

    try:
        with open("/proc/self/maps") as maps:
            for line in maps:
                path = line.split()[-1]
                if "libembree4" in os.path.basename(path) and os.path.isfile(path):
                    return path
    except OSError:
        pass
    root = os.path.dirname(os.path.dirname(os.path.abspath(embreex.__file__)))
    for pattern in ("embreex.libs/libembree4*", "embreex/.dylibs/libembree4*", "embreex/*embree4*"):
        found = sorted(glob.glob(os.path.join(root, pattern)))
        if found:
            return found[0]
    return ctypes.util.find_library("embree4")


def library() -> ctypes.CDLL:
    """Embree 4, loaded once, with the signatures used here.

    Raises:
        RuntimeError: the library cannot be found or loaded.
    """
    global _loaded
    with _lock:
        if _loaded is not None:
            return _loaded
        path = _library_path()
        if path is None:
            raise RuntimeError("the native engine cannot find Embree 4's library (libembree4, installed with embreex); use engine='torch'")
        try:
            lib = ctypes.CDLL(path)
        except OSError as err:
            raise RuntimeError(f"the native engine cannot load Embree from {path}: {err}; use engine='torch'") from None
        p = ctypes.c_void_p
        for name, restype, argtypes in (
            ("rtcNewDevice", p, [ctypes.c_char_p]),
            ("rtcReleaseDevice", None, [p]),
            ("rtcGetDeviceError", ctypes.c_int, [p]),
            ("rtcNewScene", p, [p]),
            ("rtcSetSceneFlags", None, [p, ctypes.c_int]),
            ("rtcCommitScene", None, [p]),
            ("rtcReleaseScene", None, [p]),
            ("rtcNewGeometry", p, [p, ctypes.c_int]),
            ("rtcSetNewGeometryBuffer", p, [p, ctypes.c_int, ctypes.c_uint, ctypes.c_int, ctypes.c_size_t, ctypes.c_size_t]),
            ("rtcCommitGeometry", None, [p]),
            ("rtcAttachGeometry", ctypes.c_uint, [p, p]),
            ("rtcReleaseGeometry", None, [p]),
        ):
            fn = getattr(lib, name)
            fn.restype, fn.argtypes = restype, argtypes
        _loaded = lib
        return lib


def _function(lib: ctypes.CDLL, name: str, kind):
    return kind(ctypes.cast(getattr(lib, name), ctypes.c_void_p).value)


def _no_packets(valid: int, scene: int, ray: int, args: int) -> None:  # pragma: no cover - never called
    raise AssertionError("no scene: no ray is traced")


NO_PACKETS = PACKET_FUNCTION(_no_packets)
"""A packet function of the right type for a gather without occluders (never called)."""


@functools.cache
def clock() -> object:
    """``clock_gettime`` from the C library, for the native loop's per-pass timings (looked up once)."""
    return _function(ctypes.CDLL(None), "clock_gettime", CLOCK_FUNCTION)


class EmbreeScene:
    """An Embree scene of triangles, for queries from compiled code.

    Args:
        vertices: (V, 3) float32 positions; faces: (F, 3) integer vertex indices (checked by
            :class:`~torch_affinity.scene.Scene`).

    Attributes:
        scene: the ``RTCScene`` pointer, as an integer.
        occluded8, intersect8: ``rtcOccluded8`` and ``rtcIntersect8`` (:data:`PACKET_FUNCTION`).

    Raises:
        RuntimeError: the library is missing, or Embree reports an error while building.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        # (Nothing to release yet: an error or a Ctrl-C anywhere below leaves __del__ a consistent object.)
        self.scene, self._device, self._lib = 0, None, None
        lib = library()
        self._lib = lib
        self._device = lib.rtcNewDevice(None)
        if not self._device:
            raise RuntimeError("Embree could not create a device")
        scene = lib.rtcNewScene(self._device)
        self.scene = int(scene or 0)
        lib.rtcSetSceneFlags(scene, _RTC_SCENE_FLAG_ROBUST)
        geometry = lib.rtcNewGeometry(self._device, _RTC_GEOMETRY_TYPE_TRIANGLE)
        padded = np.zeros((len(vertices), 4), np.float32)  # Embree reads 16-byte vertices
        padded[:, :3] = vertices
        indices = np.ascontiguousarray(faces, np.uint32)
        for kind, fmt, array in ((_RTC_BUFFER_TYPE_VERTEX, _RTC_FORMAT_FLOAT3, padded), (_RTC_BUFFER_TYPE_INDEX, _RTC_FORMAT_UINT3, indices)):
            target = lib.rtcSetNewGeometryBuffer(geometry, kind, 0, fmt, array.strides[0], len(array))
            if not target:
                lib.rtcReleaseGeometry(geometry)
                raise RuntimeError(f"Embree could not allocate a geometry buffer (error {lib.rtcGetDeviceError(self._device)})")
            ctypes.memmove(target, array.ctypes.data, array.nbytes)
        lib.rtcCommitGeometry(geometry)
        lib.rtcAttachGeometry(scene, geometry)
        lib.rtcReleaseGeometry(geometry)
        lib.rtcCommitScene(scene)
        error = lib.rtcGetDeviceError(self._device)
        if error:
            raise RuntimeError(f"Embree failed to build the scene (error {error})")
        self.occluded8 = _function(lib, "rtcOccluded8", PACKET_FUNCTION)
        self.intersect8 = _function(lib, "rtcIntersect8", PACKET_FUNCTION)

    def query(self, origins: np.ndarray, directions: np.ndarray, closest: bool = False) -> np.ndarray:
        """The native loop's answers for rays (N, 3) float32 (its compiled ``trace_rays``, on
        this thread, without the GIL): (N,) int32, OCCLUDED 0 hit and -1 free, or with ``closest``
        the triangle hit first or -1 (embreex's conventions)."""
        from . import kernels

        hit = np.empty(len(origins), np.int32)
        kernels.trace_rays(
            len(origins), origins, directions, hit, closest, self.scene, self.occluded8, self.intersect8, np.zeros(kernels.RAY_WORDS, np.uint32), None
        )
        return hit

    def closest_hits(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The triangle each ray (N, 3) float32 hits first, or -1, as (N,) int32, and its distance
        along the ray, (N,) float32 (``kernels.FAR`` where nothing is hit)."""
        from . import kernels

        origins = np.ascontiguousarray(origins, np.float32)
        directions = np.ascontiguousarray(directions, np.float32)
        hit = np.empty(len(origins), np.int32)
        distance = np.full(len(origins), kernels.FAR, np.float32)
        kernels.trace_rays(
            len(origins), origins, directions, hit, True, self.scene, self.occluded8, self.intersect8, np.zeros(kernels.RAY_WORDS, np.uint32), distance
        )
        return hit, distance

    def __del__(self) -> None:
        lib = getattr(self, "_lib", None)
        if lib is None:
            return
        if getattr(self, "scene", 0):
            lib.rtcReleaseScene(self.scene)
        if getattr(self, "_device", None):
            lib.rtcReleaseDevice(self._device)
