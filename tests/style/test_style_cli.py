"""CLI commands and stage functions of the style area on tiny data."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from fpgs_flow.cli.app import app
from fpgs_flow.engine import StageContext, StageError
from fpgs_flow.gaussians.layout import SH_C0
from fpgs_flow.gaussians.store import GaussianStore
from fpgs_flow.style.weights import find_weights_folder
from support.style_models import make_store

WEIGHTS = find_weights_folder()
pytestmark = pytest.mark.skipif(WEIGHTS is None, reason="published weights folder absent")


@pytest.fixture(autouse=True)
def _weights_env(monkeypatch: pytest.MonkeyPatch) -> None:
    if WEIGHTS is not None:
        monkeypatch.setenv("FPGS_FLOW_WEIGHTS", str(WEIGHTS))


def _reference(path: Path, warm: bool) -> Path:
    img = np.zeros((48, 48, 3), np.uint8)
    img[:24] = (230, 150, 60) if warm else (90, 120, 200)
    img[24:] = (120, 90, 40) if warm else (40, 70, 140)
    lab = np.zeros((48, 48), np.uint8)
    lab[24:] = 3
    cv2.imwrite(str(path), img[..., ::-1])
    cv2.imwrite(str(path.with_name(path.stem + ".labels.png")), lab)
    return path


def _labels_ae(tmp_path: Path) -> Path:
    from fpgs_flow.semantics.autoencoder import SemanticAutoencoder, save_autoencoder

    torch.manual_seed(0)
    ae = SemanticAutoencoder()
    save_autoencoder(ae, tmp_path / "ae.pt")
    return tmp_path / "ae.pt"


def test_cli_stylize_semantic_off_and_on(tmp_path: Path) -> None:
    make_store(tmp_path / "scene", 2000, chunk_rows=512)
    ref = _reference(tmp_path / "warm.png", warm=True)
    runner = CliRunner()
    r = runner.invoke(app, ["stylize", "--scene", str(tmp_path / "scene"), "--style", str(ref), "--out", str(tmp_path / "o1"),
                            "--semantic", "off"])
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "o1" / "report.json").read_text())
    assert rep["n"] == 2000 and rep["semantic"] is False and rep["style_encoder"] == "mlp_vgg_per_pixel"
    assert (tmp_path / "o1" / "scene.ply").stat().st_size > 2000 * 4 * 20
    ref2 = _reference(tmp_path / "cool.png", warm=False)
    args = ["stylize", "--scene", str(tmp_path / "scene"), "--style", str(ref), "--style", str(ref2), "--out", str(tmp_path / "o2"),
            "--encoder", "labels", "--autoencoder", str(_labels_ae(tmp_path)), "--clusters", "4", "--iterations", "1"]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "o2" / "report.json").read_text())
    assert rep["semantic"] is True and rep["dictionary_rows"] == 4 and rep["iterations"] == 1
    assert (tmp_path / "o2" / "scene_cache" / "zarr.json").is_file()
    # a second style reuses the cache
    args3 = [a if a != str(tmp_path / "o2") else str(tmp_path / "o3") for a in args]
    r = runner.invoke(app, args3 + ["--cache", str(tmp_path / "o2" / "scene_cache")])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "o3" / "report.json").read_text())["used_cached_stats"] is True
    # the same style in bfloat16: recorded, and colours within a few 8-bit steps of float32
    args4 = [a if a != str(tmp_path / "o2") else str(tmp_path / "o4") for a in args]
    r = runner.invoke(app, args4 + ["--cache", str(tmp_path / "o2" / "scene_cache"), "--precision", "bfloat16"])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "o4" / "report.json").read_text())["precision"] == "bfloat16"
    dc32, dc16 = (GaussianStore.open(tmp_path / o / "store").read(["sh_dc"])["sh_dc"] for o in ("o3", "o4"))
    assert 0 < np.abs(dc32 - dc16).max() * SH_C0 < 0.03


def test_cli_errors_are_one_line(tmp_path: Path) -> None:
    r = CliRunner().invoke(app, ["stylize", "--scene", str(tmp_path / "none"), "--style", "x.png", "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "not found" in r.output
    r = CliRunner().invoke(app, ["stylize", "--scene", str(tmp_path / "none"), "--style", "x.png", "--out", str(tmp_path / "o"),
                                 "--precision", "float16"])
    # one line naming the option and its choices, checked as the option is parsed
    assert r.exit_code == 2 and r.output.strip().splitlines() == ["error: --precision: Input should be 'float32' or 'bfloat16'"]


def test_cli_train_decoder(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    for sub in ("c", "s"):
        (tmp_path / sub).mkdir()
        for i in range(2):
            cv2.imwrite(str(tmp_path / sub / f"{i}.png"), rng.integers(0, 255, (40, 40, 3), dtype=np.uint8))
    r = CliRunner().invoke(app, ["train-decoder", "--content", str(tmp_path / "c"), "--style", str(tmp_path / "s"),
                                 "--out", str(tmp_path / "d.pt"), "--iterations", "5", "--crop", "32", "--batch-size", "2"])
    assert r.exit_code == 0, r.output
    from fpgs_flow.style.decoder import load_decoder

    assert load_decoder(tmp_path / "d.pt")(torch.rand(2, 128)).shape == (2, 3)


def test_stages_end_to_end(tmp_path: Path) -> None:
    import stages.style_dictionary as sd
    import stages.stylize as st

    make_store(tmp_path / "scene", 1500, chunk_rows=256)
    refs = [_reference(tmp_path / "a.png", True), _reference(tmp_path / "b.png", False)]
    ctx = StageContext(stage_name="style_dictionary", params=sd.StyleDictionaryParams(encoder={"name": "labels"}, clusters=3),
                       inputs={}, out_dir=tmp_path / "dict", partition={"style": "mix"}, partition_files={"style": refs})
    ctx.out_dir.mkdir()
    sd.style_dictionary(ctx)
    meta = json.loads((tmp_path / "dict" / "dictionary" / "dictionary.json").read_text())
    assert meta["size"] == 4 and meta["sources"] == ["a.png", "b.png"]
    cctx = StageContext(stage_name="style_scene_cache", params=st.StyleSceneCacheParams(rank=None),
                        inputs={"store": tmp_path / "scene", "autoencoder": _labels_ae(tmp_path)}, out_dir=tmp_path / "cache", partition={})
    cctx.out_dir.mkdir()
    st.style_scene_cache(cctx)
    sctx = StageContext(stage_name="stylize", params=st.StylizeParams(),
                        inputs={"store": tmp_path / "scene", "dictionary": tmp_path / "dict", "scene_cache": tmp_path / "cache"},
                        out_dir=tmp_path / "out", partition={"style": "mix"})
    sctx.out_dir.mkdir()
    st.stylize(sctx)
    assert GaussianStore.open(tmp_path / "out" / "store").n == 1500
    # the .ply written from the scene's template is what a fresh export gives
    from fpgs_flow.gaussians.ply import export_ply

    assert (tmp_path / "cache" / "template.ply").stat().st_size > 1500 * 4 * 14
    export_ply(tmp_path / "out" / "store", tmp_path / "fresh.ply")
    assert (tmp_path / "out" / "scene.ply").read_bytes() == (tmp_path / "fresh.ply").read_bytes()
    assert sctx._extra_meta["semantic"] is True and sctx._extra_meta["used_cached_stats"] is True
    bad = StageContext(stage_name="style_dictionary", params=sd.StyleDictionaryParams(), inputs={}, out_dir=tmp_path / "x",
                       partition={"style": "none"}, partition_files={"style": []})
    with pytest.raises(StageError, match="no reference images"):
        sd.style_dictionary(bad)
