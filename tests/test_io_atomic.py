"""The atomic-write helper: all or nothing at the target, no temporary left behind, errors name the target."""

import os
import stat

import pytest

from torch_affinity.io.atomic import atomic_path, write_bytes_atomic


def test_write_creates_file_with_normal_mode(tmp_path) -> None:
    path = tmp_path / "out.bin"
    write_bytes_atomic(path, b"new contents")
    assert path.read_bytes() == b"new contents"
    assert os.listdir(tmp_path) == ["out.bin"]
    umask = os.umask(0o022)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask


def test_write_replaces_existing_file(tmp_path) -> None:
    path = tmp_path / "out.bin"
    path.write_bytes(b"old")
    write_bytes_atomic(str(path), b"new")
    assert path.read_bytes() == b"new"
    assert os.listdir(tmp_path) == ["out.bin"]


def test_failure_in_writer_keeps_old_file_and_removes_temporary(tmp_path) -> None:
    path = tmp_path / "out.exr"
    path.write_bytes(b"old")
    seen = []
    with pytest.raises(ZeroDivisionError):
        with atomic_path(path, suffix=".exr") as tmp:
            seen.append(tmp)
            assert os.path.dirname(tmp) == str(tmp_path) and tmp.endswith(".exr")
            with open(tmp, "wb") as fh:
                fh.write(b"partial")
            raise ZeroDivisionError("writer failed")
    assert seen and not os.path.exists(seen[0])
    assert os.listdir(tmp_path) == ["out.exr"]
    assert path.read_bytes() == b"old"


def test_failed_replace_names_target_and_removes_temporary(tmp_path, monkeypatch) -> None:
    path = tmp_path / "out.bin"
    path.write_bytes(b"old")
    temporaries = []

    def failing_replace(src, dst):
        temporaries.append(src)
        raise PermissionError(13, "Permission denied", src)

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(PermissionError) as info:
        write_bytes_atomic(path, b"new")
    monkeypatch.undo()
    assert info.value.filename == str(path)
    assert temporaries and os.path.basename(temporaries[0]) not in str(info.value)
    assert os.listdir(tmp_path) == ["out.bin"]
    assert path.read_bytes() == b"old"


def test_missing_directory_names_target(tmp_path) -> None:
    path = tmp_path / "missing" / "out.bin"
    with pytest.raises(FileNotFoundError) as info:
        write_bytes_atomic(path, b"x")
    assert info.value.filename == str(path)
    assert ".tmp-" not in str(info.value)
    assert os.listdir(tmp_path) == []
