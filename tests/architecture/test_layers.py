"""The layers of the package, declared once as import-linter contracts in
pyproject.toml ([tool.importlinter]): the contracts hold, and an upward
import, a circle or a dask import in the science code breaks them."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
LINT = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))

pytestmark = pytest.mark.skipif(not Path(LINT).exists(), reason="import-linter is not installed (pip install -e '.[test]')")


def _lint(tree: Path) -> subprocess.CompletedProcess:
    # the copy's packages come first on the path, so grimp analyses them
    env = {**os.environ, "PYTHONPATH": str(tree)}
    return subprocess.run([LINT, "--config", str(tree / "pyproject.toml"), "--no-cache"], cwd=tree, env=env,
                          capture_output=True, text=True, timeout=300)


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    """A copy of the packages and their contracts."""
    for name in ("fpgs_flow", "stages"):
        shutil.copytree(ROOT / name, tmp_path / name, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    return tmp_path


def _append(path: Path, line: str) -> None:
    path.write_text(path.read_text() + f"\n{line}\n")


def test_the_contracts_hold_on_the_tree():
    r = _lint(ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "4 kept, 0 broken" in r.stdout


def test_an_upward_import_breaks_the_layers(tree: Path):
    # the store (gaussians) reaching up into the trainer (recon), inside a function as before
    _append(tree / "fpgs_flow" / "gaussians" / "camera.py", "def _up():\n    from fpgs_flow.recon import trainer  # noqa")
    r = _lint(tree)
    assert r.returncode == 1
    assert "fpgs_flow layers BROKEN" in r.stdout and "fpgs_flow.gaussians.camera -> fpgs_flow.recon.trainer" in r.stdout


def test_a_circle_inside_a_package_and_dask_in_the_science_code_break_their_contracts(tree: Path):
    _append(tree / "fpgs_flow" / "gaussians" / "layout.py", "def _back():\n    from . import store  # noqa")
    _append(tree / "fpgs_flow" / "style" / "kmeans.py", "import dask.array  # noqa")
    r = _lint(tree)
    assert r.returncode == 1
    assert "no import circles BROKEN" in r.stdout and "the science code knows nothing of dask BROKEN" in r.stdout
