"""benchmarks/bench_surfels.py on the tiny town: the neighbour-warp ceiling is a
real warp (a wrong camera convention would score like noise) and the discs'
options reach the build."""

from __future__ import annotations

import pytest

from support.script_modules import load_script


def _bench():
    return load_script("benchmarks/bench_surfels.py")


@pytest.fixture(scope="module")
def town(tiny_city):
    return tiny_city  # conftest's, generated once per session; read only here


def test_held_out_views_against_the_neighbour_warp(town, capsys):
    out = _bench().main(["--dataset", str(town), "--views", "0:16"])
    assert set(out["per_view"]) == {"view_0000.png", "view_0008.png"} and out["train_views"] == 14
    assert sum(out["per_spacing_px"].values()) == out["discs"] > 10_000
    # measured 32.1 dB: the next view, warped through the true depth, matches where it sees
    assert out["mean_warp_ceiling_seen"] > 27.0
    for v in out["per_view"].values():
        assert 0.05 < v["seen_by_next"] < 1.0 and v["psnr_seen"] > v["psnr_unseen"]
        # the next view is a training view: what any training view sees holds what it sees
        assert v["seen_by_next"] <= v["trained_share"] <= 1.0 and v["psnr_trained"] > v["psnr"]
        assert 0.0 <= v["thin_cover_trained"] <= v["thin_cover"] + 0.05
    assert '"discs"' in capsys.readouterr().out  # one JSON object on stdout


def test_options_reach_the_build(town):
    bench = _bench()
    fine = bench.main(["--dataset", str(town), "--views", "0:4", "--own"])
    coarse = bench.main(["--dataset", str(town), "--views", "0:4", "--own", "--levels", "8,4"])
    assert max(map(int, coarse["per_spacing_px"])) <= 8 and min(map(int, coarse["per_spacing_px"])) == 4
    assert coarse["discs"] < fine["discs"] and fine["options"]["rendered"] == "train"
    assert fine["mean_psnr"] > coarse["mean_psnr"]  # a view's own finer discs render it better


def test_ownership_options_reach_the_build(town):
    bench = _bench()
    one = bench.main(["--dataset", str(town), "--views", "0:8", "--own"])
    shared = bench.main(["--dataset", str(town), "--views", "0:8", "--own", "--owner-share", "1.5"])
    # a view keeps the pixels of the cells a finer view owns when within 1.5x of it: more discs
    assert shared["discs"] > one["discs"] and shared["options"]["owner_share"] == 1.5
    coarse = bench.main(["--dataset", str(town), "--views", "0:8", "--own", "--owner-voxel", "2.0"])
    assert coarse["discs"] != one["discs"] and coarse["options"]["owner_voxel"] == 2.0


def test_fit_epochs_reach_the_build(town):
    bench = _bench()
    placed = bench.main(["--dataset", str(town), "--views", "0:8", "--own"])
    fitted = bench.main(["--dataset", str(town), "--views", "0:8", "--own", "--fit-epochs", "2"])
    assert placed["fit"] is None and fitted["fit"]["iterations"] == 2 * fitted["train_views"]
    assert fitted["discs"] == placed["discs"] and fitted["mean_psnr"] > placed["mean_psnr"]


def test_validate_holds_training_views_out_of_placement_and_fit(town):
    out = _bench().main(["--dataset", str(town), "--views", "0:16", "--validate", "--fit-epochs", "1",
                         "--lr-scale", "2"])
    # 14 training views in 0:16 (0 and 8 are test views): every 8th from the 5th is held out
    assert out["train_views"] == 12 and set(out["per_view"]) == {"view_0005.png", "view_0014.png"}
    assert out["fit"]["iterations"] == 12 and out["options"]["rendered"] == "held-out training views"
    assert out["options"]["lr_scale"] == 2.0


def _errors():
    return load_script("benchmarks/heldout_errors.py")


def test_heldout_errors_put_the_error_where_it_is(town, tmp_path):
    """A 'render' that is the town's own test image except for a block where
    alpha is 0.3 and the colour is off: all the error is in that block's alpha
    group and in its classes, none in the covered pixels."""
    import json

    import cv2
    import numpy as np

    from fpgs_flow.evaluation.views import write_index, write_rgb_png

    scene = json.loads((town / "scene.json").read_text())
    name = scene["test_images"][0]
    img = cv2.imread(str(town / "images" / name))[..., ::-1].astype(np.float32) / 255.0
    alpha = np.ones(img.shape[:2], np.float32)
    img[:10, :20] = np.clip(img[:10, :20] + 0.2, 0, 1)
    alpha[:10, :20] = 0.3
    (tmp_path / "views").mkdir()
    write_rgb_png(tmp_path / "views" / "t.png", img)
    np.save(tmp_path / "views" / "t_alpha.npy", alpha)
    write_index([{"view_id": "t", "kind": "test", "image_path": f"images/{name}", "semantic_path": f"semantics/{name}",
                  "image": "t.png", "alpha": "t_alpha.npy"}], tmp_path / "views.parquet")
    out = _errors().main(["--render", str(tmp_path), "--dataset", str(town)])
    g = out["groups"]
    assert out["test_views"] == 1 and g["all"]["pixel_share"] == 1.0
    low = sum(v["error_share"] for k, v in g.items() if k.endswith("alpha 0-0.5"))
    covered = sum(v["error_share"] for k, v in g.items() if k.endswith("alpha 0.95-1"))
    assert low == pytest.approx(1.0, abs=1e-3) and covered < 1e-3
    assert sum(v["pixel_share"] for k, v in g.items() if k.endswith("alpha 0-0.5")) == pytest.approx(200 / alpha.size, abs=1e-4)
    part = {k: v for k, v in g.items() if k.startswith("class ") and k.endswith("alpha < 0.95")}
    assert sum(v["error_share"] for v in part.values()) == pytest.approx(1.0, abs=1e-3)
