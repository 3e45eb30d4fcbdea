"""Mesh files trimesh would read without a word but wrongly are refused (``io.meshes``)."""

from __future__ import annotations

import importlib.util
import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest
import torch

import torch_affinity as ta

# A quad one unit above the origin (the occluder) and a small triangle far away.
QUAD = np.array([[-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], np.float32)
FAR = np.array([[50, 0, 0], [51, 0, 0], [50, 1, 0]], np.float32)


def write_glb(path: Path, quad_primitive: dict, quad_accessor: dict | None = None, required: list[str] | None = None) -> Path:
    """A .glb of two primitives: the far triangle (mode 4, no indices) and the quad as given."""
    blob = FAR.tobytes() + QUAD.tobytes() + np.array([0, 1, 2, 0, 2, 3], np.uint16).tobytes()

    def accessor(view: int, count: int, points: np.ndarray) -> dict:
        return {"bufferView": view, "componentType": 5126, "count": count, "type": "VEC3", "min": points.min(0).tolist(), "max": points.max(0).tolist()}

    document = {
        "asset": {"version": "2.0"},
        "buffers": [{"byteLength": len(blob)}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36}, {"buffer": 0, "byteOffset": 36, "byteLength": 48},
                        {"buffer": 0, "byteOffset": 84, "byteLength": 12}],
        "accessors": [accessor(0, 3, FAR), {**accessor(1, 4, QUAD), **(quad_accessor or {})},
                      {"bufferView": 2, "componentType": 5123, "count": 6, "type": "SCALAR"}],
        "meshes": [{"name": "room", "primitives": [{"attributes": {"POSITION": 0}}, {"attributes": {"POSITION": 1}, **quad_primitive}]}],
        "nodes": [{"mesh": 0}], "scenes": [{"nodes": [0]}], "scene": 0,
    }
    if required:
        document["extensionsUsed"] = document["extensionsRequired"] = required
    text = json.dumps(document).encode()
    text += b" " * (-len(text) % 4)
    blob += b"\0" * (-len(blob) % 4)
    body = struct.pack("<II", len(text), 0x4E4F534A) + text + struct.pack("<II", len(blob), 0x004E4942) + blob
    path.write_bytes(struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body)
    return path


def irradiance_under(scene: ta.Scene) -> float:
    """E at the origin, facing up, under a white sky (the quad subtends a known solid angle)."""
    env = ta.EnvironmentMap.constant(1.0, 16)
    r = ta.gather_irradiance(scene, torch.zeros(1, 3), torch.tensor([[0.0, 0, 1]]), ta.CosineSampler(env), 4096, seed=0)
    return float(r.irradiance[0, 0])


def test_triangles_and_strips_load(tmp_path: Path) -> None:
    (tmp_path / "quad.obj").write_text("v -1 -1 1\nv 1 -1 1\nv 1 1 1\nv -1 1 1\nf 1 2 3\nf 1 3 4\n")
    expected = irradiance_under(ta.Scene.from_file(tmp_path / "quad.obj"))
    assert expected < 0.5 * math.pi  # the quad blocks more than half of the light
    assert irradiance_under(ta.Scene.from_file(write_glb(tmp_path / "list.glb", {"mode": 4, "indices": 2}))) == expected
    assert len(ta.Scene.from_file(write_glb(tmp_path / "strip.glb", {"mode": 5})).faces) == 1 + 2  # (trimesh reads strips)


BAD_GLTF = [
    ({"mode": 6}, None, None, ["room", "primitive 1", "triangle fan"]),
    ({"mode": 4}, {"sparse": {"count": 1, "indices": {"bufferView": 2, "componentType": 5123}, "values": {"bufferView": 1}}}, None,
     ["positions", "sparse"]),
    ({"mode": 4, "indices": 2}, {"normalized": True, "componentType": 5122}, None, ["positions", "normalized"]),
    ({"mode": 4}, None, ["EXT_meshopt_compression"], ["EXT_meshopt_compression"]),
]


@pytest.mark.parametrize(("primitive", "accessor", "required", "words"), BAD_GLTF)
def test_gltf_geometry_trimesh_would_misread_is_refused(tmp_path: Path, primitive, accessor, required, words) -> None:
    # Before, a fan or an undecodable primitive was dropped and its occluder went missing: the
    # irradiance read pi under a quad that blocks most of the sky, with exit 0.
    path = write_glb(tmp_path / "bad.glb", primitive, accessor, required)
    with pytest.raises(ValueError, match="bad.glb") as err:
        ta.Scene.from_file(path)
    for word in words:
        assert word in str(err.value), (word, str(err.value))


@pytest.mark.skipif(importlib.util.find_spec("DracoPy") is not None, reason="DracoPy decodes Draco here")
def test_malformed_or_unplaced_gltf_content_is_left_to_trimesh(tmp_path: Path) -> None:
    # A fan in a mesh no node places is not loaded, and a malformed extension list is trimesh's to
    # judge (it loads this file): neither is refused by the checks.
    path = write_glb(tmp_path / "odd.glb", {"mode": 4, "indices": 2}, None, [{"name": "x"}])
    document = json.loads(path.read_bytes()[20 : 20 + struct.unpack_from("<I", path.read_bytes(), 12)[0]])
    assert document["extensionsRequired"] == [{"name": "x"}]
    assert len(ta.Scene.from_file(path).faces) == 3
    unplaced = write_glb(tmp_path / "unplaced.glb", {"mode": 4, "indices": 2})
    data = bytearray(unplaced.read_bytes())
    length = struct.unpack_from("<I", data, 12)[0]
    document = json.loads(data[20 : 20 + length])
    document["meshes"].append({"name": "spare", "primitives": [{"attributes": {"POSITION": 1}, "mode": 6}]})
    text = json.dumps(document).encode()
    text += b" " * (-len(text) % 4)
    rest = bytes(data[20 + length :])
    body = struct.pack("<II", len(text), 0x4E4F534A) + text + rest
    unplaced.write_bytes(struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body)
    assert len(ta.Scene.from_file(unplaced).faces) == 3


def test_draco_without_a_decoder_is_refused(tmp_path: Path) -> None:
    path = write_glb(tmp_path / "draco.glb", {"mode": 4}, None, ["KHR_draco_mesh_compression"])
    with pytest.raises(ValueError, match="KHR_draco_mesh_compression.*DracoPy"):
        ta.Scene.from_file(path)


def test_an_obj_face_with_vertex_index_zero_is_refused(tmp_path: Path) -> None:
    # OBJ indices count from 1: trimesh read "f 1 3 0" as a degenerate triangle, and half of the
    # quad went missing (E 2.27 instead of 1.40, exit 0).
    vertices = "v -1 -1 1\nv 1 -1 1\nv 1 1 1\nv -1 1 1\nv 0 0 0\n"
    for face in ("f 1 3 0", "f 0/1/1 2/2/2 3/3/3", "f 1//1 3//1\t0//1", "f 1 3 00", "f 1 3 -0", "f 1 3 \\\n0", "f 1 3 0\r"):
        (tmp_path / "zero.obj").write_text(vertices + "f 1 2 3\n" + face + "\n")
        with pytest.raises(ValueError, match=r"zero\.obj.*vertex index 0"):
            ta.Scene.from_file(tmp_path / "zero.obj")
    # Zeros elsewhere are fine: coordinates, texture and normal indices, comments.
    (tmp_path / "fine.obj").write_text(vertices + "# f 1 2 0\nvt 0 0\nvn 0 0 1\nf 1/1/1 2/1/1 3/1/1\nf 1//1 3//1 4//1\nf -1 -2 -3")
    assert len(ta.Scene.from_file(tmp_path / "fine.obj").faces) == 3



def test_a_long_obj_is_checked_in_chunks_of_whole_lines(tmp_path: Path, monkeypatch) -> None:
    from torch_affinity.io import meshes

    monkeypatch.setattr(meshes, "_CHUNK", 7)  # (shorter than a line: chunks grow to whole lines)
    vertices = "v -1 -1 1\nv 1 -1 1\nv 1 1 1\nv -1 1 1\n"
    faces = "".join(f"f {1 + k % 2} {2 + k % 2} {3 + k % 2}\n" for k in range(100))
    (tmp_path / "long.obj").write_text(vertices + faces)
    assert len(ta.Scene.from_file(tmp_path / "long.obj").faces) == 100
    for tail in ("f 1 2 0\n", "f 1 2 0", "f 1 2 \\\n 0\n"):
        (tmp_path / "long.obj").write_text(vertices + faces + tail)
        with pytest.raises(ValueError, match="has a vertex index 0"):
            ta.Scene.from_file(tmp_path / "long.obj")


def test_a_text_mesh_that_is_not_utf8_loads(tmp_path: Path) -> None:
    # trimesh decodes such files with charset-normalizer, which was not a dependency: "cannot read
    # mesh: ModuleNotFoundError: No module named 'charset_normalizer'" for a valid OBJ with a
    # Latin-1 comment.
    (tmp_path / "latin1.obj").write_bytes(b"# caf\xe9\nv -1 -1 1\nv 1 -1 1\nv 1 1 1\nf 1 2 3\n")
    assert len(ta.Scene.from_file(tmp_path / "latin1.obj").faces) == 1
