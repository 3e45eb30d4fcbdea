"""Atomic file writes: a temporary file beside the target, fsync, then ``os.replace``.

Every file the package writes for a user (``.npz`` results, EXR images, PNG previews, the dataset
manifest) goes through :func:`atomic_path`, so a reader sees either the old file or the complete new
one, never a partial file, and a failed write leaves the old file as it was.

The temporary file is ``.<name>.tmp-<random><suffix>`` in the target's directory (the same file
system, so the rename is atomic). Callers that clean up after interrupted runs can match that
pattern (see :data:`TEMPORARY_INFIX`).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator

__all__ = ["TEMPORARY_INFIX", "atomic_path", "write_bytes_atomic"]

TEMPORARY_INFIX = ".tmp-"
"""Temporary files are named ``"." + name + TEMPORARY_INFIX + random + suffix`` beside the target."""


def _umask() -> int:
    """The process umask, read without changing it where the platform allows (Linux ``/proc``)."""
    with contextlib.suppress(OSError, ValueError):
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    mask = os.umask(0o022)  # not thread-safe, hence only the fallback
    os.umask(mask)
    return mask


def _naming_target(err: OSError, path: str) -> OSError:
    """The same kind of error, naming the target ``path`` instead of the temporary file."""
    try:
        if err.errno is not None and err.strerror:
            return type(err)(err.errno, err.strerror, path)
        return type(err)(f"cannot write {path}: {err}")
    except TypeError:  # an OSError subclass with another constructor
        return err


def _fsync_directory(directory: str) -> None:
    """Make the rename durable where directories can be opened (POSIX); best effort."""
    with contextlib.suppress(OSError, AttributeError):
        fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "") -> Iterator[str]:
    """A temporary path to write to; on success it replaces ``path`` atomically.

    The ``with`` body writes the file at the yielded path (by name, e.g. for a writer such as
    OpenEXR that only takes a path). When the body returns, the temporary file is fsynced, given
    the mode of a normal new file (``0o666`` minus the umask) and moved onto ``path`` with
    ``os.replace``. If the body or any of these steps raises, the temporary file is removed, an
    existing ``path`` is left as it was, and the error propagates.

    Args:
        path: the target file.
        suffix: ending of the temporary file's name (e.g. ``".exr"`` for writers that look at it).

    Yields:
        The temporary file's absolute path (the file exists and is empty).

    Raises:
        OSError: the temporary file cannot be created (e.g. the directory does not exist), synced
            or moved; the message names ``path``, not the temporary file.

    Example:
        >>> import os, tempfile
        >>> target = os.path.join(tempfile.mkdtemp(), "notes.txt")
        >>> with atomic_path(target) as tmp:
        ...     with open(tmp, "w") as fh:
        ...         _ = fh.write("hello")
        >>> open(target).read()
        'hello'
    """
    path = os.fspath(path)
    directory, name = os.path.split(os.path.abspath(path))
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{name}{TEMPORARY_INFIX}", suffix=suffix, dir=directory)
    except OSError as err:
        raise _naming_target(err, path) from None
    os.close(fd)
    try:
        yield tmp
        try:
            with open(tmp, "rb") as fh:
                os.fsync(fh.fileno())
            os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates 0600
            os.replace(tmp, path)
        except OSError as err:
            raise _naming_target(err, path) from None
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise
    _fsync_directory(directory)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`).

    Args:
        path: the target file.
        data: the file's complete contents.

    Raises:
        OSError: the file cannot be written; the message names ``path``.
    """
    with atomic_path(path) as tmp:
        try:
            with open(tmp, "wb") as fh:
                fh.write(data)
        except OSError as err:
            raise _naming_target(err, os.fspath(path)) from None
