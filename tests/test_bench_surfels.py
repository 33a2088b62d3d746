"""benchmarks/bench_surfels.py on the tiny town: the neighbour-warp ceiling is a
real warp (a wrong camera convention would score like noise) and the discs'
options reach the build."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest


ROOT = Path(__file__).resolve().parents[1]


def _bench():
    spec = importlib.util.spec_from_file_location("bench_surfels", ROOT / "benchmarks" / "bench_surfels.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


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
