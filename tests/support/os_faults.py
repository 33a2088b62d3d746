"""Shared test setup (moved from the test modules that first needed it)."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).parent
REPO = HERE.parents[1]


FPGS = [sys.executable, "-m", "fpgs_flow.cli"]


def _mount(folder: Path, size: str) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {r.stderr.strip()}")


def _umount(folder: Path) -> None:
    subprocess.run(["umount", "-l", str(folder)], capture_output=True)


def _fill(folder: Path) -> None:
    """Write until the file system has no space left."""
    fd = os.open(folder / "filler", os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    try:
        with contextlib.suppress(OSError):
            while True:
                os.write(fd, b"\0" * 4096)
    finally:
        os.close(fd)


@pytest.fixture
def tmpfs(tmp_path):
    """``mount(name, size)`` -> a fresh tmpfs folder; unmounted after the test."""
    mounted: list[Path] = []

    def mount(name: str, size: str = "1m") -> Path:
        folder = tmp_path / name
        _mount(folder, size)
        mounted.append(folder)
        return folder

    try:
        yield mount
    finally:
        for folder in reversed(mounted):
            _umount(folder)


def _cli(*args: str, cwd: Path | None = None, **env: str) -> subprocess.CompletedProcess:
    full_env = {k: v for k, v in os.environ.items() if k != "FPGS_FLOW_VERBOSE"}
    full_env.update(PYTHONPATH=str(REPO), **env)
    return subprocess.run(FPGS + list(args), env=full_env, capture_output=True, text=True, cwd=cwd, timeout=120)


def _one_error_line(out: subprocess.CompletedProcess, *needles: str, after_tasks: bool = False) -> str:
    """The process failed with exactly one stderr line ``error: ...`` that
    contains every needle, and no traceback. ``after_tasks``: the run's
    per-task lines ("executed ...") may come before it."""
    assert out.returncode != 0, out.stderr
    assert "Traceback" not in out.stderr, out.stderr
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("error: ")]
    assert len(errors) == 1 and lines[-1] == errors[0], out.stderr
    if not after_tasks:
        assert len(lines) == 1, out.stderr
    for needle in needles:
        assert needle in errors[0], errors[0]
    return errors[0]


def _store(folder: Path, n: int = 3000) -> tuple[Path, Path]:
    """A Gaussian store and its .ply (about 0.7 MB for 3000 Gaussians)."""
    from fpgs_flow.gaussians.ply import export_ply
    from fpgs_flow.gaussians.synthetic import random_gaussians

    store = random_gaussians(n, sh_degree=3, seed=0).to_store(folder / "store")
    export_ply(store, folder / "in.ply")
    return folder / "store", folder / "in.ply"
