"""The features -> autoencoder -> lift stage chain on a tiny scene whose label
maps are rendered from known Gaussians (so the right answer is known)."""

from __future__ import annotations

import json

import cv2
import pytest
import torch

from fpgs_flow.engine import StageError
from fpgs_flow.gaussians.store import GaussianStore
from fpgs_flow.semantics.labels import class_keys
from fpgs_flow.semantics.lifting import class_accuracy, classify
from stages.autoencoder import AutoencoderParams, autoencoder
from stages.features import FeaturesParams, features
from stages.lift import LiftParams, lift
from support.semantic_scenes import (
    CLASS_IDS,
    cameras,
    ctx_for,
    wall_scene,
    write_scene_dataset,
)


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("chain")
    g, cls, _ = wall_scene()
    cams = cameras(5)
    man = write_scene_dataset(tmp / "ds", g, cls, cams)
    g.to_store(tmp / "scene")
    fctx = ctx_for("features", FeaturesParams(encoder={"name": "labels"}), {"manifest": man}, tmp / "features")
    features(fctx)
    actx = ctx_for("autoencoder", AutoencoderParams(min_steps=150, max_pixels_per_step=1024, pixels_per_frame=1024),
                   {"features": tmp / "features"}, tmp / "ae")
    autoencoder(actx)
    return tmp, man, g, cls, fctx, actx


def test_features_and_autoencoder_reports(chain):
    tmp, man, g, cls, fctx, actx = chain
    rep = json.loads((tmp / "features" / "report.json").read_text())
    assert rep["encoder"]["encoder"] == "labels" and rep["frames"] == 5 and rep["guided"] is None
    assert fctx._extra_meta["encoder"] == "labels"
    ae = json.loads((tmp / "ae" / "report.json").read_text())
    assert ae["heldout_frames"] == 1 and ae["train_frames"] == 4
    assert ae["heldout"]["cosine_mean"] >= 0.95, ae
    assert actx._extra_meta["heldout_cosine"] == ae["heldout"]["cosine_mean"]


def test_lift_average_stage_writes_new_store(chain):
    tmp, man, g, cls, _, _ = chain
    inputs = {"gaussians": tmp / "scene", "manifest": man, "features": tmp / "features", "autoencoder": tmp / "ae"}
    before = sorted(p.name for p in (tmp / "scene").iterdir())
    lctx = ctx_for("lift", LiftParams(method="average"), inputs, tmp / "lift")
    lift(lctx)
    assert sorted(p.name for p in (tmp / "scene").iterdir()) == before  # input untouched
    store = GaussianStore.open(tmp / "lift" / "store")
    assert store.latent_dim == 16 and "latents" not in GaussianStore.open(tmp / "scene").fields
    lat = torch.from_numpy(store.read(["latents"])["latents"])
    from fpgs_flow.semantics.autoencoder import load_autoencoder

    model = load_autoencoder(tmp / "ae")
    with torch.no_grad():
        pred = classify(model.decode(lat), torch.from_numpy(class_keys(CLASS_IDS)))
    w = torch.from_numpy(store.read(["semantic_weight"])["semantic_weight"]) > 0
    acc = class_accuracy(pred, cls, torch.sigmoid(g.opacity_logits) * w)
    assert acc >= 0.95, acc
    rep = json.loads((tmp / "lift" / "report.json").read_text())
    assert rep["encoder"]["encoder"] == "labels" and rep["views"] == 4
    for f in ("rgb.png", "pca.png", "similarity.png"):
        assert (tmp / "lift" / "debug" / f).stat().st_size > 0
    assert not (tmp / "lift" / "_latent_maps.npy").exists()


def test_lift_distill_stage_runs(chain):
    tmp, man, g, cls, _, _ = chain
    inputs = {"gaussians": tmp / "scene", "manifest": man, "features": tmp / "features", "autoencoder": tmp / "ae"}
    lctx = ctx_for("lift", LiftParams(method="distill", iterations=20, debug=False), inputs, tmp / "lift_d")
    lift(lctx)
    rep = json.loads((tmp / "lift_d" / "report.json").read_text())
    assert rep["iterations"] == 20 and rep["final_loss"] is not None and rep["seen_fraction"] > 0.5


def test_stage_errors_are_one_line(tmp_path, chain, monkeypatch):
    tmp, man, *_ = chain
    monkeypatch.setenv("FPGS_FLOW_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("FPGS_FLOW_WEIGHTS", raising=False)
    with pytest.raises(StageError, match="frames.parquet"):
        features(ctx_for("features", FeaturesParams(encoder={"name": "labels"}), {"manifest": tmp_path}, tmp_path / "o"))
    with pytest.raises(StageError, match="FPGS_FLOW_WEIGHTS"):
        features(ctx_for("features", FeaturesParams(encoder={"name": "dino_vits8", "weights": None}),
                         {"manifest": man}, tmp_path / "o2"))
    with pytest.raises(StageError, match="no feature store"):
        autoencoder(ctx_for("autoencoder", AutoencoderParams(), {"features": tmp_path}, tmp_path / "o3"))


def test_cli_features_info_and_semantic_view(chain):
    from typer.testing import CliRunner

    from fpgs_flow.cli.app import app

    tmp, man, *_ = chain
    if not (tmp / "lift" / "store").exists():
        inputs = {"gaussians": tmp / "scene", "manifest": man, "features": tmp / "features", "autoencoder": tmp / "ae"}
        lift(ctx_for("lift", LiftParams(debug=False), inputs, tmp / "lift"))
    runner = CliRunner()
    r = runner.invoke(app, ["features-info", str(tmp / "features")])
    assert r.exit_code == 0, r.output
    info = json.loads(r.output)
    assert info["encoder"]["encoder"] == "labels" and info["frames"] == 5 and info["splits"] == {"test": 1, "train": 4}
    r = runner.invoke(app, ["semantic-view", "--scene", str(tmp / "lift" / "store"), "--autoencoder", str(tmp / "ae"),
                            "--manifest", str(man), "--features", str(tmp / "features"), "--query-frame", "f000",
                            "--x", "0.2", "--out", str(tmp / "view")])
    assert r.exit_code == 0, r.output
    for f in ("rgb.png", "pca.png", "similarity.png"):
        assert cv2.imread(str(tmp / "view" / f)).shape == (36, 48, 3)
    r = runner.invoke(app, ["semantic-view", "--scene", str(tmp / "scene"), "--autoencoder", str(tmp / "ae"),
                            "--manifest", str(man), "--out", str(tmp / "v2")])
    assert r.exit_code == 1 and "no latents" in r.output
