"""Fixtures and closed-form helpers shared by several test modules.

Fixtures (opt in per module with ``pytestmark = pytest.mark.usefixtures(...)``):

- ``one_thread``: one intra-op torch thread for a module, restored afterwards (on a loaded 2-core
  machine two OpenMP threads spin-wait for a busy core and small ops run many times slower).

Helpers (``from conftest import ...``): :func:`up_points`, :func:`pixel_cosine_integral`,
:func:`half_plane_occluder`, :func:`cli_fails`, :func:`interrupted_cli`, and :data:`REPO`.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

REPO = Path(__file__).resolve().parents[1]
"""The repository root (for subprocesses that must import this checkout)."""

HALF_PLANE_SIZE = 100.0
"""Half the side of :func:`half_plane_occluder`'s quad: reaches tan(67.5 deg) = 2.4 easily; larger
quads lose float32 precision at the edge."""


@pytest.fixture(scope="module")
def one_thread() -> Iterator[None]:
    """One intra-op thread for the module (tiny tensors; two threads spin-wait on a loaded machine). Restored."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def up_points(P: int, normal: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> tuple[torch.Tensor, torch.Tensor]:
    """``P`` shading points at the origin with one unit normal: ``(P, 3)`` float32 positions and normals."""
    pos = torch.zeros(P, 3)
    nrm = torch.tensor(normal, dtype=torch.float64)
    nrm = (nrm / nrm.norm()).to(torch.float32).expand(P, 3).clone()
    return pos, nrm


def pixel_cosine_integral(H: int, W: int, row: int) -> float:
    """Integral of cos(theta) over one pixel of row ``row`` (upper hemisphere), normal +Z."""
    t0, t1 = row * math.pi / H, (row + 1) * math.pi / H
    return (2 * math.pi / W) * (math.sin(t1) ** 2 - math.sin(t0) ** 2) / 2


def half_plane_occluder(edge_phi_deg: float, height: float = 1.0) -> trimesh.Trimesh:
    """A horizontal quad at ``height`` covering ``0 <= (x, y) . m <= 100``, ``|(x, y) . e| <= 100``,
    ``m`` at azimuth ``edge_phi - 90``, ``e`` at ``edge_phi``.

    Seen from the origin it blocks the upward directions whose phi lies within 90 degrees of
    ``edge_phi - 90`` and lets through those on the other side of ``edge_phi`` (but for a sliver
    near the horizon beyond the quad's far edge).
    """
    a = math.radians(edge_phi_deg - 90.0)
    m = np.array([math.cos(a), math.sin(a), 0.0])
    e = np.array([-math.sin(a), math.cos(a), 0.0])
    big = HALF_PLANE_SIZE
    v = np.array([big * e, big * e + big * m, -big * e + big * m, -big * e]) + np.array([0, 0, height])
    return trimesh.Trimesh(v, np.array([[0, 1, 2], [0, 2, 3]]), process=False)


def cli_fails(argv: list[str], capsys: pytest.CaptureFixture, *fragments: str) -> str:
    """Run the command line in-process; it must exit 1 with an ``error:`` message (no traceback)
    holding every fragment. Returns the message."""
    from torch_affinity.cli import main

    assert main(argv) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "Traceback" not in err, err
    for fragment in fragments:
        assert fragment in err, (fragment, err)
    return err


def interrupted_cli(argv: list[str]) -> str:
    """Run ``python -m torch_affinity ARGV`` in a subprocess, send Ctrl-C once it shows output on
    stderr (a progress bar after 2 s: the work is running), and require that it stops within 60 s
    with exit status 130, the resume hint (generate) or that nothing was written (the others), and
    no traceback. Returns stderr."""
    import os
    import signal
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": str(REPO)}
    # The child starts with Ctrl-C's default action even when this runner ignores SIGINT (a
    # background job of a shell does): Python then installs its KeyboardInterrupt handler.
    def default_sigint() -> None:
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    proc = subprocess.Popen(
        [sys.executable, "-m", "torch_affinity", *argv], cwd=REPO, env=env, stderr=subprocess.PIPE, text=True, preexec_fn=default_sigint
    )
    try:
        first = proc.stderr.read(1)
        assert first
        proc.send_signal(signal.SIGINT)
        _, rest = proc.communicate(timeout=60)  # raises if the command does not stop in time
        err = first + rest
        assert proc.returncode == 130
    finally:
        proc.kill()
    said = "interrupted; rerun the same command to resume" if argv[0] == "generate" else "interrupted; nothing was written"
    assert said in err and "Traceback" not in err
    return err
