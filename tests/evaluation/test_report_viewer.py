"""The report's "View in 3D" section (issue 21, item 4): the exact
``fpgs-flow view`` command with the pipeline file's name, and a CPU still of
the viewer's opening view (the overview camera) that loads in a browser."""

from __future__ import annotations

import json
import re
import shutil
import textwrap
from pathlib import Path

import numpy as np
import pytest

from fpgs_flow.engine.config import load_pipeline
from fpgs_flow.engine.execute import run_pipeline
from fpgs_flow.evaluation.overview import (
    framing_points,
    important_gaussians,
    opening_view,
    overview_camera,
    scene_axes,
)
from support.engine_pipelines import executed
from support.reports import CHROMIUM, PLUGIN, REPORT_PIPELINE, _chromium

#: ("sky") around it, and one instance's Gaussians (4D: no place without boxes)
SCENE_PLUGIN = '''
import numpy as np
import torch

from fpgs_flow.engine import StageContext, stage
from fpgs_flow.gaussians.synthetic import random_gaussians


@stage("t_scene", version="1", outputs={"store": "gaussians"})
def t_scene(ctx: StageContext) -> None:
    """A 4,000-Gaussian slab (x, y in [-4, 4], z in [0, 1]), 100 far ones and 50 of an instance."""
    g = random_gaussians(4150, sh_degree=1, seed=3, log_scale_range=(-2.5, -2.0))
    g.means[:4000] *= torch.tensor([4.0, 4.0, 0.5])
    g.means[:4000, 2] += 0.5
    d = torch.randn(100, 3, generator=torch.Generator().manual_seed(1))
    g.means[4000:4100] = 300 * d / d.norm(dim=1, keepdim=True)
    g.opacity_logits[:4000] = 3.0
    g.instance_ids = torch.tensor([-1] * 4100 + [7] * 50)
    g.to_store(ctx.output("store"))
'''

SCENE_STAGES = """\
  - name: scene
    uses: t_scene
"""


def _pipeline(folder: Path, name: str = "my pipeline.yaml") -> Path:
    (folder / "styles").mkdir(parents=True)
    (folder / "styles" / "red.png").write_bytes(b"red-image")
    (folder / "report_contract_stages.py").write_text(PLUGIN)
    (folder / "report_viewer_stages.py").write_text(SCENE_PLUGIN)
    text = textwrap.dedent(REPORT_PIPELINE).replace("plugins: [report_contract_stages]",
                                                    "plugins: [report_contract_stages, report_viewer_stages]")
    text = text.replace("inputs: {evaluation: evaluate, original: original, stylized: stylized}",
                        "inputs: {evaluation: evaluate, original: original, stylized: stylized, scene: scene}")
    path = folder / name
    path.write_text(text.replace("stages:\n", "stages:\n" + SCENE_STAGES, 1))
    return path


def _report_folder(ws: Path) -> Path:
    metas = list((ws / "artifacts" / "report" / "_").glob("*/_meta.json"))
    return max(metas, key=lambda f: json.loads(f.read_text())["finished"]).parent / "report"


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    folder = tmp_path_factory.mktemp("viewer_report")
    path = _pipeline(folder)
    res = run_pipeline(load_pipeline(path))
    assert res.ok, res.errors
    return folder, path, _report_folder(load_pipeline(path).workspace)


def test_the_section_has_the_exact_command_and_a_still(built):
    import html as htmlmod

    import cv2

    folder, _, report = built
    page = (report / "index.html").read_text()
    m = re.search(r'<section id="view-in-3d">(.*?)</section>', page, re.S)
    assert m and "<h2>View in 3D</h2>" in m.group(1)
    cmd = re.search(r'<code id="viewer-command">(.*?)</code>', m.group(1)).group(1)
    assert htmlmod.unescape(cmd) == "fpgs-flow view 'my pipeline.yaml'"  # as a shell takes it: the name has a space
    src = re.search(r'<img src="([^"]+)" alt="viewer opening view"', m.group(1)).group(1)
    assert src == "images/viewer_still.png"
    img = cv2.imread(str(report / src))
    assert img is not None and img.shape == (540, 960, 3) and img.std() > 5  # not a blank frame
    assert "opening view" in m.group(1) and "rendered on CPU" in m.group(1)
    assert str(folder) not in page and "/tmp" not in page  # no absolute path recorded


def test_the_still_is_the_cpu_render_of_the_overview_camera(built):
    import torch

    from fpgs_flow.evaluation.views import read_rgb_float
    from fpgs_flow.gaussians.render import render
    from fpgs_flow.gaussians.store import GaussianStore
    from fpgs_flow.gaussians.tensors import GaussianTensors

    _, path, report = built
    ws = load_pipeline(path).workspace
    store = GaussianStore.open(next((ws / "artifacts" / "scene" / "_").glob("*/store")))
    d = store.read(["means", "quats", "log_scales", "opacity_logits", "sh_dc", "instance_id"])
    static = d["instance_id"] < 0
    t = lambda a: torch.as_tensor(a[static])  # noqa: E731
    g = GaussianTensors(t(d["means"]), t(d["quats"]), t(d["log_scales"]), t(d["opacity_logits"]), t(d["sh_dc"])[:, None])
    cam, _ = opening_view(framing_points(store), None, 960, 540)  # the plugin's views carry no cameras: +Z up
    want = render(g, cam, sh_degree=0).rgb.clamp(0, 1).numpy()  # every static Gaussian, in view or not
    got = read_rgb_float(report / "images" / "viewer_still.png")
    assert np.abs(got - want).max() < 1.5 / 255  # the same render, up to 8-bit rounding
    meta = json.loads(next(report.parent.glob("_meta.json")).read_text())
    still = meta["record"]["viewer_still"]
    assert still["static_gaussians"] == 4100 and 4000 <= still["gaussians"] < 4100  # the slab, not all the far shell
    assert still["eye"] == pytest.approx(cam.center.tolist(), abs=1e-3)


def test_renaming_the_pipeline_file_reruns_only_the_report(built, tmp_path):
    folder, path, _ = built
    copy = tmp_path / "proj"
    shutil.copytree(folder, copy, ignore=shutil.ignore_patterns("__pycache__"))
    renamed = copy / "drive.yaml"
    (copy / path.name).rename(renamed)
    res = run_pipeline(load_pipeline(renamed))
    assert res.ok and executed(res) == ["report[_]"]
    assert res.reasons["report[_]"] == "pipeline file renamed (my pipeline.yaml -> drive.yaml)"
    page = (_report_folder(load_pipeline(renamed).workspace) / "index.html").read_text()
    assert '<code id="viewer-command">fpgs-flow view drive.yaml</code>' in page
    assert executed(run_pipeline(load_pipeline(renamed))) == []


def test_no_scene_input_gives_the_command_without_a_still(tmp_path):
    from fpgs_flow.evaluation.report import ViewerSection, build_report

    out = build_report(tmp_path / "r", [], viewer=ViewerSection("fpgs-flow view pipeline.yaml"), generated="x")
    page = out.read_text()
    assert '<code id="viewer-command">fpgs-flow view pipeline.yaml</code>' in page and "<img" not in page
    assert "View in 3D" not in build_report(tmp_path / "r2", [], generated="x").read_text()


def test_overview_camera_is_above_behind_and_frames_the_bounds():
    lo, hi = np.array([-10.0, -4.0, 0.0]), np.array([10.0, 4.0, 3.0])
    up, fwd = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    cam = overview_camera((lo, hi), 320, 180, up=up, forward=fwd)
    centre = (lo + hi) / 2
    off = cam.center - centre
    assert off @ up > 0 and off @ fwd < 0  # above and behind
    w2c = cam.world_to_cam
    pc = w2c[:3, :3] @ centre + w2c[:3, 3]
    assert np.allclose([cam.fx * pc[0] / pc[2] + cam.cx, cam.fy * pc[1] / pc[2] + cam.cy], [160, 90], atol=1e-6)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    pts = corners @ w2c[:3, :3].T + w2c[:3, 3]
    u = cam.fx * pts[:, 0] / pts[:, 2] + cam.cx
    assert np.all(pts[:, 2] > 0) and u.min() >= 0 and u.max() <= 320  # all of it in view, left to right
    assert (cam.cam_to_world[:3, 1] @ up) < 0  # image "down" is world down: not upside down


def test_scene_axes_from_cameras():
    from fpgs_flow.gaussians.camera import Camera

    cams = [Camera.look_at([0, -10, 2], [x, 0, 2], up=(0, 0, 1)).cam_to_world for x in (-1.0, 0.0, 1.0)]
    up, fwd = scene_axes(cams)
    assert np.allclose(up, [0, 0, 1], atol=0.05) and np.allclose(fwd, [0, 1, 0], atol=0.05)
    assert np.allclose(scene_axes(None)[0], [0, 0, 1]) and scene_axes(None)[1] is None
    # cameras all around, pitched down: level right axes give the exact up; the headings cancel
    ring = [Camera.look_at([8 * np.cos(a), 8 * np.sin(a), 3], [0, 0, 0], up=(0, 0, 1)).cam_to_world
            for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)]
    up, fwd = scene_axes(ring)
    assert np.allclose(up, [0, 0, 1], atol=1e-9) and fwd is None


def test_still_keeps_a_bounded_number_of_the_most_important_gaussians(tmp_path):
    import torch

    from fpgs_flow.gaussians.synthetic import random_gaussians

    g = random_gaussians(5000, sh_degree=0, seed=5)
    g.instance_ids = torch.full((5000,), -1)
    g.instance_ids[:10] = 3  # instance rows are never kept
    store = g.to_store(tmp_path / "s", chunk_rows=512)
    data, total = important_gaussians(store, max_gaussians=300, rows=512)  # streamed over 10 chunks
    assert total == 4990 and len(data["means"]) == 300
    d = store.read(["means", "log_scales", "opacity_logits"])
    score = np.exp(d["log_scales"].astype(np.float64).sum(1)) / (1 + np.exp(-d["opacity_logits"].astype(np.float64)))
    score[:10] = -1
    best = np.sort(np.argsort(-score)[:300])
    assert np.array_equal(data["means"], d["means"][best])  # the top 300, in store order


@pytest.mark.chromium
@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (Debian: apt-get install chromium)")
def test_the_still_loads_in_headless_chromium(built):
    _, _, report = built
    url = (report / "index.html").resolve().as_uri()
    dom = _chromium(["--dump-dom", url]).stdout
    m = re.search(r'<body[^>]*data-images-ok="(\d+)"[^>]*data-images-failed="([^"]*)"', dom)
    assert m, f"the page's image check did not run; DOM starts: {dom[:300]!r}"
    n_img = len(re.findall(r"<img ", (report / "index.html").read_text()))
    assert int(m.group(1)) == n_img and m.group(2) == "" and "viewer_still.png" in dom
