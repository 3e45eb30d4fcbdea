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

__all__ = ["check_mesh_file", "gltf_document"]

_GLB_MAGIC = 0x46546C67  # "glTF"
_GLB_JSON = 0x4E4F534A  # "JSON"
_TRIANGLE_FAN = 6
_TRIANGLE_MODES = (4, 5, _TRIANGLE_FAN)  # triangles, strips, fans (0-3: points and lines, no surface)
_FLOAT = 5126  # (accessor component types 5120-5125 are integers)
_CHUNK = 1 << 24
"""Bytes of OBJ text checked at a time (whole lines): the check's memory stays a few times this."""


def check_mesh_file(path: str | os.PathLike) -> None:
    """Refuse a ``.glb``/``.gltf`` or ``.obj`` file whose triangles trimesh would drop or misplace
    (see the module's docstring); other files and formats pass, and so does a file these checks
    cannot parse (trimesh then says what is wrong with it).

    Raises:
        ValueError: naming the file and what in it cannot be read faithfully.
    """
    path = os.fspath(path)
    suffix = os.path.splitext(path)[1].lower()
    if suffix in (".glb", ".gltf"):
        document = gltf_document(path)
        if document is not None:
            try:
                _check_gltf(path, document)
            except (TypeError, AttributeError, KeyError, IndexError, RecursionError):  # (a malformed document)
                pass
    elif suffix == ".obj":
        line = _obj_face_with_index_zero(path)
        if line is not None:
            raise ValueError(f"{path}: face {line!r} has a vertex index 0 (OBJ indices count from 1; negative ones from the end)")


def _obj_face_with_index_zero(path: str) -> str | None:
    """The first face line (``f ...``) of an OBJ file with a vertex index of value 0 (``0``,
    ``00``, ``-0``), or None.

    Vectorised over the bytes, in chunks of whole lines (about 1 s for 100 MB, against 6 s for
    trimesh's own parse): the zeros that end a token and follow a blank, a sign or a zero, on
    face lines; then each such token, walked back to its blank.
    """
    rest = b""
    with open(path, "rb") as fh:
        while True:
            block = fh.read(_CHUNK)
            text = rest + block
            cut = _last_line_end(text) if block else len(text)
            chunk, rest = text[:cut], text[cut:]
            if b"\\\n" in chunk or b"\\\r\n" in chunk:  # line continuations: a face may go on below
                chunk = chunk.replace(b"\\\r\n", b" ").replace(b"\\\n", b" ")
            found = _zero_index_in(chunk)
            if found is not None or not block:
                return found


def _last_line_end(text: bytes) -> int:
    """The end of the last whole line of ``text`` that a backslash does not continue (0: none)."""
    end = len(text)
    while True:
        end = text.rfind(b"\n", 0, end)
        if end < 0:
            return 0
        if not text[:end].rstrip(b"\r").endswith(b"\\"):
            return end + 1


def _zero_index_in(chunk: bytes) -> str | None:
    a = np.frombuffer(chunk + b"\n\n", np.uint8)  # (a line's first two bytes exist for every line start)
    starts = np.concatenate(([0], np.flatnonzero(a[: len(chunk)] == ord("\n")) + 1))
    faces = (a[starts] == ord("f")) & ((a[starts + 1] == ord(" ")) | (a[starts + 1] == ord("\t")))
    if not faces.any():
        return None
    nxt, prev = a[2:], a[:-2]  # (around each byte of a[1:-1])
    ends = (nxt == ord("/")) | (nxt == ord(" ")) | (nxt == ord("\t")) | (nxt == ord("\r")) | (nxt == ord("\n"))
    before = (prev == ord(" ")) | (prev == ord("\t")) | (prev == ord("0")) | (prev == ord("-")) | (prev == ord("+"))
    zeros = np.flatnonzero((a[1:-1] == ord("0")) & ends & before) + 1
    zeros = zeros[faces[np.searchsorted(starts, zeros, side="right") - 1]]
    for zero in zeros.tolist():
        k = zero
        while chunk[k - 1 : k] == b"0":
            k -= 1
        if chunk[k - 1 : k] in (b"-", b"+"):
            k -= 1
        start = chunk.rfind(b"\n", 0, zero) + 1
        if chunk[k - 1 : k] in (b" ", b"\t") and b"#" not in chunk[start:zero]:
            end = chunk.find(b"\n", zero)
            return chunk[start : end if end >= 0 else len(chunk)].decode("utf-8", "replace").strip()
    return None


def gltf_document(path: str | os.PathLike) -> dict | None:
    """The JSON document of a ``.gltf`` or ``.glb`` file, or None when it cannot be read as one."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as fh:
            data = fh.read()
        if data[:4] == struct.pack("<I", _GLB_MAGIC):
            length, kind = struct.unpack_from("<II", data, 12)
            if kind != _GLB_JSON:
                return None
            data = data[20 : 20 + length]
        document = json.loads(data)
    except (OSError, ValueError, struct.error, RecursionError):
        return None
    return document if isinstance(document, dict) else None


def _check_gltf(path: str, document: dict) -> None:
    required = document.get("extensionsRequired") or []
    undecodable = {"EXT_meshopt_compression", "KHR_meshopt_compression"}
    if importlib.util.find_spec("DracoPy") is None:
        undecodable.add("KHR_draco_mesh_compression")
    for name in required if isinstance(required, list) else []:
        if isinstance(name, str) and name in undecodable:
            hint = " (install DracoPy to read it)" if name == "KHR_draco_mesh_compression" else ""
            raise ValueError(f"{path}: its geometry is compressed with {name}, which trimesh cannot decode here{hint}: re-export it uncompressed")
    accessors = document.get("accessors") if isinstance(document.get("accessors"), list) else []
    meshes = document.get("meshes") if isinstance(document.get("meshes"), list) else []
    nodes = document.get("nodes") if isinstance(document.get("nodes"), list) else []
    placed = {node.get("mesh") for node in nodes if isinstance(node, dict)}  # (a mesh no node places is not loaded)
    for m, mesh in enumerate(meshes):
        if m not in placed or not isinstance(mesh, dict) or not isinstance(mesh.get("primitives"), list):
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
