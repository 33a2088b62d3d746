"""@playcanvas/splat-transform from npm, installed once into pytest's cache
folder (kept between sessions) for the tests that read our web exports
back through it; npm also installs its peer dependency, the PlayCanvas
engine, whose own LOD reader the LOD tests run. Tests are skipped, with
the reason, where node or npm is missing or the install fails."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

SPLAT_TRANSFORM = "@playcanvas/splat-transform@2"


@pytest.fixture(scope="session")
def splat_transform(request, tmp_path_factory) -> Path:
    """The splat-transform CLI (``bin/cli.mjs``)."""
    cache_plugin = getattr(request.config, "cache", None)
    cache = Path(cache_plugin.mkdir("splat-transform") if cache_plugin else tmp_path_factory.mktemp("splat-transform"))
    cli = cache / "node_modules" / "@playcanvas" / "splat-transform" / "bin" / "cli.mjs"
    if shutil.which("node") is None:
        pytest.skip("node not found: the splat-transform checks of the web exports are skipped")
    if not cli.is_file():
        npm = shutil.which("npm")
        if npm is None:
            pytest.skip("npm not found: the splat-transform checks of the web exports are skipped")
        try:
            proc = subprocess.run([npm, "install", "--prefix", str(cache), "--no-audit", "--no-fund", SPLAT_TRANSFORM],
                                  capture_output=True, text=True, timeout=600, check=False)
        except subprocess.TimeoutExpired:
            pytest.skip(f"npm install {SPLAT_TRANSFORM} took over 10 minutes: the splat-transform checks are skipped")
        if proc.returncode != 0 or not cli.is_file():
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
            pytest.skip(f"npm install {SPLAT_TRANSFORM} failed ({tail[0]}): the splat-transform checks are skipped")
    return cli


def convert(cli: Path, src: Path, dst: Path, *options: str) -> None:
    """``splat-transform -w [options] src dst``; the output must be there."""
    proc = subprocess.run(["node", str(cli), "-w", *options, str(src), str(dst)], capture_output=True, text=True, check=False,
                          timeout=300)
    assert proc.returncode == 0 and dst.is_file(), proc.stdout + proc.stderr


def engine_sources(cli: Path) -> Path:
    """The PlayCanvas engine's ES module sources beside the CLI (npm installs
    the engine as splat-transform's peer dependency); skipped without."""
    src = cli.parents[3] / "playcanvas" / "build" / "playcanvas" / "src"
    if not (src / "scene" / "gsplat-unified" / "gsplat-octree.js").is_file():
        pytest.skip(f"the PlayCanvas engine is not installed beside splat-transform ({src}): its LOD reader check is skipped")
    return src


def ply_fields(path: Path) -> dict[str, np.ndarray]:
    """Store fields of a 3DGS .ply, by property name (any order)."""
    from plyfile import PlyData

    v = PlyData.read(str(path))["vertex"].data
    col = lambda names: np.stack([np.asarray(v[nm], np.float32) for nm in names], axis=1)  # noqa: E731
    k = sum(1 for nm in v.dtype.names if nm.startswith("f_rest_")) // 3
    rest = col([f"f_rest_{i}" for i in range(3 * k)]) if k else np.zeros((len(v), 0), np.float32)
    return {"means": col("xyz"), "quats": col([f"rot_{i}" for i in range(4)]),
            "log_scales": col([f"scale_{i}" for i in range(3)]), "opacity_logits": np.asarray(v["opacity"], np.float32),
            "sh_dc": col([f"f_dc_{i}" for i in range(3)]), "sh_rest": rest.reshape(len(v), 3, k).transpose(0, 2, 1)}
