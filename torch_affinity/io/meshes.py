"""Checks of mesh files for what trimesh reads without a word but wrongly.

trimesh skips a glTF triangle fan (primitive mode 6) with a debug message, leaves the accessors of
a compressed primitive it cannot decode (Draco without DracoPy, meshopt) as zeros, ignores sparse
accessors and the ``normalized`` flag of quantized positions, and turns an OBJ face's vertex index
0 (OBJ counts from 1) into a degenerate triangle. Each of these would give a scene with occluders
missing or moved, so :func:`check_mesh_file` refuses them, naming the file and the problem.
"""

from __future__ import annotations

import importlib.util
import json
import os
import struct

import numpy as np

__all__ = ["check_mesh_file"]

_GLB_MAGIC = 0x46546C67  # "glTF"
_GLB_JSON = 0x4E4F534A  # "JSON"
_TRIANGLE_FAN = 6
_TRIANGLE_MODES = (4, 5, _TRIANGLE_FAN)
_FLOAT = 5126  # (accessor component types 5120-5125 are integers)  # triangles, strips, fans (0-3: points and lines, no surface)

def check_mesh_file(path: str | os.PathLike) -> None:
    """Refuse a ``.glb``/``.gltf`` or ``.obj`` file whose triangles trimesh would drop or misplace
    (see the module's docstring); other files and formats pass.

    Raises:
        ValueError: naming the file and what in it cannot be read faithfully.
    """
    path = os.fspath(path)
    suffix = os.path.splitext(path)[1].lower()
    if suffix in (".glb", ".gltf"):
        document = _gltf_document(path, suffix)
        if document is not None:
            _check_gltf(path, document)
    elif suffix == ".obj":
        with open(path, "rb") as fh:
            line = _obj_face_with_index_zero(fh.read())
        if line is not None:
            raise ValueError(f"{path}: face {line!r} has a vertex index 0 (OBJ indices count from 1; negative ones from the end)")


def _obj_face_with_index_zero(data: bytes) -> str | None:
    """The first face line (``f ...``) of OBJ text with a vertex index 0, or None.

    Vectorised over the bytes (0.4 s for 80 MB, against 4 s for trimesh's own
    parse): the tokens ``0`` after a blank and before a separator, then the lines they are on.
    """
    a = np.frombuffer(data + b"\n", np.uint8)
    blank = (a[:-2] == ord(" ")) | (a[:-2] == ord("\t"))
    after = a[2:]
    ends = (after == ord("/")) | (after == ord(" ")) | (after == ord("\t")) | (after == ord("\r")) | (after == ord("\n"))
    zeros = np.flatnonzero(blank & (a[1:-1] == ord("0")) & ends) + 1  # (positions of the 0s)
    if len(zeros) == 0:
        return None
    line_starts = np.concatenate(([0], np.flatnonzero(a == ord("\n")) + 1))
    starts = line_starts[np.searchsorted(line_starts, zeros, side="right") - 1]
    for start, zero in zip(starts.tolist(), zeros.tolist()):
        line = data[start:zero].lstrip()  # up to the 0
        if line[:2] in (b"f ", b"f\t") and b"#" not in line:
            end = data.find(b"\n", zero)
            return data[start : end if end >= 0 else len(data)].decode("utf-8", "replace").strip()
    return None


def _gltf_document(path: str, suffix: str) -> dict | None:
    """The JSON document of a glTF file, or None when it cannot be read (trimesh then says why)."""
    try:
        with open(path, "rb") as fh:
            data = fh.read()
        if suffix == ".glb":
            magic, _, _ = struct.unpack_from("<III", data, 0)
            length, kind = struct.unpack_from("<II", data, 12)
            if magic != _GLB_MAGIC or kind != _GLB_JSON:
                return None
            data = data[20 : 20 + length]
        document = json.loads(data)
    except (OSError, ValueError, struct.error):
        return None
    return document if isinstance(document, dict) else None


def _check_gltf(path: str, document: dict) -> None:
    required = document.get("extensionsRequired") or []
    undecodable = {"EXT_meshopt_compression", "KHR_meshopt_compression"}
    if importlib.util.find_spec("DracoPy") is None:
        undecodable.add("KHR_draco_mesh_compression")
    for name in required if isinstance(required, list) else []:
        if name in undecodable:
            hint = " (install DracoPy to read it)" if name == "KHR_draco_mesh_compression" else ""
            raise ValueError(f"{path}: its geometry is compressed with {name}, which trimesh cannot decode here{hint}: re-export it uncompressed")
    accessors = document.get("accessors") if isinstance(document.get("accessors"), list) else []
    meshes = document.get("meshes") if isinstance(document.get("meshes"), list) else []
    for m, mesh in enumerate(meshes):
        if not isinstance(mesh, dict) or not isinstance(mesh.get("primitives"), list):
            continue
        name = f"mesh {mesh['name']!r}" if isinstance(mesh.get("name"), str) else f"mesh {m}"
        for k, primitive in enumerate(mesh["primitives"]):
            if not isinstance(primitive, dict):
                continue
            mode = primitive.get("mode", 4)
            if mode == _TRIANGLE_FAN:
                raise ValueError(f"{path}: {name}, primitive {k} is a triangle fan (glTF mode 6), which trimesh skips: re-export it as triangles")
            if mode not in _TRIANGLE_MODES:
                continue
            attributes = primitive.get("attributes") if isinstance(primitive.get("attributes"), dict) else {}
            for role, index in (("positions", attributes.get("POSITION")), ("indices", primitive.get("indices"))):
                accessor = accessors[index] if isinstance(index, int) and 0 <= index < len(accessors) else None
                if not isinstance(accessor, dict):
                    continue
                if "sparse" in accessor:
                    raise ValueError(f"{path}: {name}, primitive {k}: its {role} are a sparse accessor, which trimesh does not apply: re-export without it")
                if role == "positions" and accessor.get("normalized") and accessor.get("componentType") != _FLOAT:
                    raise ValueError(
                        f"{path}: {name}, primitive {k}: its positions are normalized integers (quantized), which trimesh reads unscaled: "
                        "re-export them as floats"
                    )
