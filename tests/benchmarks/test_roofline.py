"""benchmarks/roofline.py's limits and bench_render.py's roofline at a tiny
size: every rate is a rate, the phases' work is the renderer's own count."""

from __future__ import annotations

import sys

from support.script_modules import load_script


def test_limits_and_render_roofline(monkeypatch):
    rl = load_script("benchmarks/roofline.py")
    assert rl.blend_rate(n_px=512, n_gauss=64, reps=1) > 1e5  # raises unless all 512 x 64 pairs blend
    assert rl.projection_rate(1000, reps=1) > 1e4
    assert rl.sort_rate(1000, reps=1) > 1e4
    assert rl.linear_chain_gflops([(16, 32), (32, 3)], 256, reps=1, warm_s=0.0) > 0
    monkeypatch.setitem(sys.modules, "roofline", rl)  # as when bench_render.py runs from benchmarks/
    br = load_script("benchmarks/bench_render.py")
    res = br.bench(2000, 64, 48, "cpu", reps=1, max_s=1.0, train=True, with_roofline=True)["roofline"]

    from fpgs_flow.gaussians.camera import Camera
    from fpgs_flow.gaussians.render.work import render_work
    from fpgs_flow.gaussians.synthetic import random_gaussians

    work = render_work(random_gaussians(2000, sh_degree=3, seed=0), Camera.look_at([0, 0, -2.5], [0, 0, 0], width=64, height=48, fov_x_deg=60))
    assert res["work"] == work.to_dict() and work.blends > 0
    assert [res["phases"][k]["work"] for k in ("project", "bin_sort", "blend")] == [work.projected, work.pairs, work.blends]
    for v in [*res["phases"].values(), res["train"]]:
        assert v["fraction"] > 0 and abs(v["rate_per_s"] / v["limit_per_s"] - v["fraction"]) < 1e-3
    assert 0 < res["total"]["fraction"] and res["train"]["work"] == 3 * work.blends
