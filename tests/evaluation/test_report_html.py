"""The static report: content, relative image paths, and a headless Chromium check."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from fpgs_flow.evaluation.report import (
    StyleSection,
    ViewImages,
    build_report,
    stage_timings,
)
from fpgs_flow.evaluation.views import write_rgb_png
from support.reports import CHROMIUM, _chromium


def _img(path: Path, seed: int) -> Path:
    rng = np.random.default_rng(seed)
    write_rgb_png(path, np.clip(rng.random((24, 32, 3)) * 0.5 + seed * 0.1 % 0.5, 0, 1))
    return path


@pytest.fixture()
def report_dir(tmp_path) -> Path:
    src = tmp_path / "src"
    src.mkdir()
    views = [ViewImages(f"test_{i:04d}", {"original": _img(src / f"o{i}.png", i), "FPGS (3D)": _img(src / f"s{i}.png", i + 1),
                                          "2D per-frame baseline": _img(src / f"b{i}.png", i + 2)}) for i in range(2)]
    metrics = {"consistency": {"depth_short1": {"pairs": 5, "valid_fraction": 0.9, "original": 0.01, "fpgs": 0.02,
                                                "baseline2d": 0.05, "ratio_fpgs_to_baseline": 0.4}},
               "test_views": {"fpgs": {"psnr_gt": 25.0, "ssim_gt": 0.9, "content_edge_ssim": 0.8},
                              "fpgs_closer_to_gt_than_original": {"views": 2, "closer": 2, "all": True}},
               "style_fidelity": {"per_region": False, "fpgs": {"swd_lab": 3.2, "meanstd_lab": 4.0}}}
    sec = StyleSection("sunset", [_img(src / "ref.png", 7)], views, [("warp error, fpgs", _img(src / "h.png", 8))], metrics)
    tasks = {"stylize[style=sunset]": {"stage": "stylize", "seconds": 3.25, "host": "node-7", "finished": 1.7e9,
                                       "record": {"mlp_vgg": "/w/mlp_vgg_relu2_1.pth", "n": 10}},
             "render[_]": {"stage": "render", "seconds": 1.0, "host": "node-7", "finished": 1.6e9, "record": {}}}
    out = tmp_path / "report"
    build_report(out, [sec], tasks=tasks, generated="2026-01-01 00:00")
    shutil.rmtree(src)  # the report must not depend on the source files
    return out


def test_report_content_and_relative_images(report_dir):
    html = (report_dir / "index.html").read_text()
    srcs = re.findall(r'<img src="([^"]+)"', html)
    assert len(srcs) == 1 + 6 + 1
    for s in srcs:
        assert not s.startswith("/") and "://" not in s
        assert (report_dir / s).is_file()
    assert "Style: sunset" in html and "0.4000" in html and "3.25" in html
    assert "mlp_vgg_relu2_1.pth" in html and "node-7" in html and "2 upstream tasks" in html
    assert "2 of 2 views" in html


def test_stage_timings_aggregate():
    facts = {"a[block=1]": {"stage": "a", "seconds": 2.0, "host": "h2", "finished": 10.0},
             "a[block=2]": {"stage": "a", "seconds": 3.0, "host": "h1", "finished": 20.0},
             "b[_]": {"stage": "b", "seconds": None}}
    t = {e["stage"]: e for e in stage_timings(facts)}
    assert t["a"]["seconds"] == 5.0 and t["a"]["max_seconds"] == 3.0 and t["a"]["tasks"] == 2
    assert t["a"]["hosts"] == ["h1", "h2"] and t["a"]["finished"] == 20.0
    assert t["b"]["seconds"] == 0.0 and t["b"]["finished"] is None
    assert stage_timings(None) == []


def test_stage_timings_take_the_largest_peak_memory():
    facts = {"a[block=1]": {"stage": "a", "memory": {"peak_rss_bytes": 300e6}},
             "a[block=2]": {"stage": "a", "memory": {"peak_rss_bytes": 500e6}},
             "b[_]": {"stage": "b", "seconds": 1.0}}  # an artifact built before tasks recorded memory
    t = {e["stage"]: e for e in stage_timings(facts)}
    assert t["a"]["max_peak_rss"] == 500e6 and t["b"]["max_peak_rss"] is None




@pytest.mark.chromium
@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (Debian: apt-get install chromium)")
def test_report_loads_every_image_in_headless_chromium(report_dir, tmp_path):
    url = (report_dir / "index.html").resolve().as_uri()
    dom = _chromium(["--dump-dom", url]).stdout
    m = re.search(r'<body[^>]*data-images-ok="(\d+)"[^>]*data-images-failed="([^"]*)"', dom)
    assert m, f"the page's image check did not run; DOM starts: {dom[:300]!r}"
    assert int(m.group(1)) == 8 and m.group(2) == ""
    shot = tmp_path / "shot.png"
    _chromium([f"--screenshot={shot}", "--window-size=1200,1600", url])
    assert shot.is_file() and shot.stat().st_size > 5000
    # a broken image is reported by the same check
    (report_dir / "images/sunset/reference_00.png").unlink()
    dom = _chromium(["--dump-dom", url]).stdout
    assert re.search(r'data-images-failed="[^"]*reference_00\.png', dom)
