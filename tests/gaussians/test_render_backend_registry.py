"""The render backend registry (fpgs_flow.gaussians.render.backends) and the
worked example of docs/gaussians.md ("Adding a render backend"): the page's
dense_rows backend, registered from a module of its own, renders what the
dense reference renders, is picked by name (render(), a pipeline's render
stage), never by auto."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from fpgs_flow.gaussians.camera import Camera
from fpgs_flow.gaussians.render import (
    backend_names,
    render,
    render_backend,
    resolve_backend,
)
from fpgs_flow.gaussians.render import backends as registry
from fpgs_flow.gaussians.synthetic import random_gaussians
from fpgs_flow.gaussians.tensors import GaussianTensors
from support.doc_examples import examples_of

doc_example = examples_of("gaussians.md")


@pytest.fixture()
def dense_rows(tmp_path, monkeypatch):
    """The page's module, imported from a temporary folder into a copy of
    the registry (what it registers goes with the test)."""
    monkeypatch.setattr(registry, "_BACKENDS", dict(registry.backends()))
    (tmp_path / "dense_rows.py").write_text(doc_example("dense_rows.py"))
    monkeypatch.syspath_prepend(str(tmp_path))
    module = importlib.import_module("dense_rows")
    yield tmp_path
    sys.modules.pop(module.__name__, None)


def _scene(n: int = 200) -> GaussianTensors:
    return random_gaussians(n, sh_degree=2, seed=4, log_scale_range=(-3.5, -2.0), dtype=torch.float64)


@pytest.mark.parametrize("size", [(37, 29), (20, 16), (9, 40)])
def test_the_docs_backend_renders_what_dense_renders(dense_rows, size):
    g = _scene()
    cam = Camera.look_at([0.3, 0.2, -3.0], [0, 0, 0], width=size[0], height=size[1], fov_x_deg=55)
    feats = torch.randn(g.n, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    ref = render(g, cam, backend="dense", features=feats, background=(0.1, 0.2, 0.3))
    out = render(g, cam, backend="dense_rows", features=feats, background=(0.1, 0.2, 0.3))
    assert ref.alpha.max() > 0.3  # not an empty view
    for name in ("rgb", "alpha", "depth", "features"):
        assert (getattr(out, name) - getattr(ref, name)).abs().max().item() <= 1e-12, name
    assert torch.equal(out.meta["radii"], ref.meta["radii"])


def test_the_docs_backend_has_the_reference_gradients(dense_rows):
    g = _scene(n=80)
    cam = Camera.look_at([0.0, 0.3, -3.0], [0, 0, 0], width=21, height=35, fov_x_deg=50)

    def grads(backend: str) -> list[torch.Tensor]:
        leaves = [t.clone().requires_grad_(True) for t in (g.means, g.quats, g.log_scales, g.opacity_logits, g.sh)]
        r = render(GaussianTensors(*leaves), cam, backend=backend)
        w = torch.Generator().manual_seed(5)
        sum((x * torch.randn(x.shape, generator=w, dtype=x.dtype)).sum() for x in (r.rgb, r.alpha, r.depth)).backward()
        return [t.grad for t in leaves]

    for a, b in zip(grads("dense_rows"), grads("dense")):
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-14)


def test_selection_by_name_auto_and_errors(dense_rows):
    cpu = torch.device("cpu")
    assert "dense_rows" in backend_names() and resolve_backend("dense_rows", cpu) == "dense_rows"
    assert resolve_backend("auto", cpu) == resolve_backend("cpu", cpu) in ("numba", "torch")  # auto=(): by name only
    with pytest.raises(ValueError, match=r"unknown render backend 'dense_rowz'; choose one of auto, cpu, numba, "
                                         r"torch, dense, gsplat, dense_rows"):
        resolve_backend("dense_rowz", cpu)
    with pytest.raises(ValueError, match=r"render backend 'dense_rows' needs CPU tensors \(got meta\)"):
        resolve_backend("dense_rows", torch.device("meta"))
    with pytest.raises(ValueError, match="registered twice"):
        render_backend("dense", description="another dense")(lambda splats: None)
    with pytest.raises(ValueError, match="an identifier other than auto, cpu"):
        render_backend("auto", description="x")


def test_auto_takes_the_best_available(monkeypatch):
    monkeypatch.setattr(registry, "_BACKENDS", dict(registry.backends()))
    cpu = torch.device("cpu")

    @render_backend("eager", description="ranked first, but not installed", auto=("cpu",), rank=1,
                    available=lambda: False)
    def eager(splats):  # pragma: no cover - never called: unavailable
        raise AssertionError

    assert resolve_backend("auto", cpu) in ("numba", "torch")
    registry._BACKENDS["eager"] = registry.RenderBackend("eager", eager, "now installed", ("cpu",), ("cpu",), 1)
    assert resolve_backend("auto", cpu) == "eager"
    for name in list(registry._BACKENDS):
        if "cuda" in registry._BACKENDS[name].auto:
            del registry._BACKENDS[name]
    with pytest.raises(ValueError, match=r"no render backend for cuda tensors is available \(none is registered\)"):
        resolve_backend("auto", torch.device("cuda"))


PIPELINE = """\
workspace: ws
dataset: city.yaml
plugins: [dense_rows]
stages:
  - name: ingest
    uses: ingest
  - name: reconstruct
    uses: reconstruct
    inputs: {manifest: ingest.manifest}
    params: {iterations: 3, init: random, max_init_points: 300, densify_from: 100}
  - name: rows
    uses: render
    inputs: {store: reconstruct.store, manifest: ingest.manifest}
    params: {backend: dense_rows, scale: 0.25, max_views: 2, trajectory_runs: 0, render_latents: false}
  - name: dense
    uses: render
    inputs: {store: reconstruct.store, manifest: ingest.manifest}
    params: {backend: dense, scale: 0.25, max_views: 2, trajectory_runs: 0, render_latents: false}
"""


def test_a_pipeline_picks_the_docs_backend_by_name(dense_rows, tiny_city):
    from fpgs_flow.engine.config import PipelineError, load_pipeline
    from fpgs_flow.engine.execute import run_pipeline

    folder = dense_rows
    (folder / "city.yaml").write_text(f"name: city\nreader: colmap\nroot: {tiny_city}\nsequences: ['0']\n")
    (folder / "pipeline.yaml").write_text(PIPELINE)
    p = load_pipeline(folder / "pipeline.yaml")
    assert p.stage("rows").params.backend == "dense_rows"
    res = run_pipeline(p)
    assert res.ok, res.statuses
    art = folder / "ws" / "artifacts"
    rows, dense = (next((art / s / "_").iterdir()) / "views" for s in ("rows", "dense"))
    alphas = sorted(p.name for p in rows.rglob("*.npy"))
    assert alphas and alphas == sorted(p.name for p in dense.rglob("*.npy"))
    for a, b in zip(sorted(rows.rglob("*.npy")), sorted(dense.rglob("*.npy"))):
        np.testing.assert_allclose(np.load(a), np.load(b), atol=1e-5)
    # a name that is not registered is refused when the pipeline loads
    (folder / "pipeline.yaml").write_text(PIPELINE.replace("backend: dense_rows", "backend: dense_rowz"))
    with pytest.raises(PipelineError, match="unknown render backend 'dense_rowz'"):
        load_pipeline(folder / "pipeline.yaml")


def _site(folder: Path, module: str, code: str) -> Path:
    """An installed plugin as importlib.metadata sees one: the module and a
    dist-info folder naming it in the fpgs_flow.render_backends group."""
    folder.mkdir(parents=True)
    (folder / f"{module}.py").write_text(code)
    info = folder / f"{module}_plugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {module}-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[fpgs_flow.render_backends]\n{module} = {module}\n")
    return folder


def test_an_entry_point_registers_the_docs_backend_and_a_broken_one_is_named(tmp_path):
    import os
    import subprocess

    good = _site(tmp_path / "good", "dense_rows", doc_example("dense_rows.py"))
    bad = _site(tmp_path / "bad", "broken_backend", "import not_a_module_anywhere\n")
    code = ("import torch\nfrom fpgs_flow.gaussians.render import resolve_backend\n"
            "print(resolve_backend('dense_rows', torch.device('cpu')))\n"
            "try:\n    resolve_backend('broken_backend', torch.device('cpu'))\nexcept ValueError as e:\n    print(e)\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(good), str(bad)])}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    first, second = out.stdout.strip().splitlines()
    assert first == "dense_rows"
    assert "unknown render backend 'broken_backend'" in second
    assert "broken_backend = broken_backend failed to import (ModuleNotFoundError" in second
