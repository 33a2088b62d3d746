"""render -> baseline2d -> evaluate -> report on a tiny Gaussian plane scene."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from fpgs_flow.data.manifest import IngestResult, write_manifest
from fpgs_flow.engine import NoParams, StageContext, StageError
from fpgs_flow.evaluation.evaluate import (
    EvalOptions,
    semantic_confusion_views,
    semantic_scores,
)
from fpgs_flow.evaluation.views import ViewSet, write_rgb_png
from fpgs_flow.gaussians.camera import Camera
from fpgs_flow.gaussians.tensors import GaussianTensors
from fpgs_flow.semantics.labels import class_keys
from fpgs_flow.style.decoder import ColorDecoder, save_decoder
from fpgs_flow.style.dictionary import global_dictionary
from fpgs_flow.style.networks import StyleNets
from fpgs_flow.style.options import StylizeOptions
from fpgs_flow.style.transfer import stylize_store
from fpgs_flow.style.vgg import MLPVGG
from stages.baseline2d import Baseline2DParams, baseline2d
from stages.evaluate import EvaluateParams, evaluate
from stages.render import RenderParams, render_views
from stages.report import ReportParams, report

SH_C0 = 0.28209479177387814
W, H = 48, 36
CLASSES = (7, 8)  # road left of x = 0, sidewalk right of it


def colour(x, y):
    return np.clip(np.stack([0.5 + 0.3 * np.sin(2 * x), 0.5 + 0.3 * np.cos(3 * y), 0.5 + 0.2 * np.sin(x + y)], -1), 0, 1)


def plane_gaussians(n: int = 40) -> GaussianTensors:
    xs = np.linspace(-2, 2, n)
    X, Y = np.meshgrid(xs, xs)
    x, y = X.ravel(), Y.ravel()
    lat = np.zeros((n * n, 16), np.float32)
    lat[np.arange(n * n), (x >= 0).astype(int)] = 1.0  # one-hot class index
    return GaussianTensors.from_arrays({
        "means": np.stack([x, y, np.zeros_like(x)], 1), "quats": np.tile([1.0, 0, 0, 0], (n * n, 1)),
        "log_scales": np.full((n * n, 3), np.log(0.07)), "opacity_logits": np.full(n * n, 3.0),
        "sh_dc": (colour(x, y) - 0.5) / SH_C0, "sh_rest": np.zeros((n * n, 0, 3)), "latents": lat})


def camera(k: int) -> Camera:
    return Camera.look_at((0.15 * k - 0.4, 0.05 * k, 3.0), (0.15 * k - 0.3, 0.05 * k + 0.1, 0.0), up=(0, 1, 0),
                          width=W, height=H, fov_x_deg=60)


def raycast_labels(cam: Camera) -> np.ndarray:
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    d = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1) @ cam.cam_to_world[:3, :3].T
    t = -cam.cam_to_world[2, 3] / d[..., 2]
    x = cam.cam_to_world[0, 3] + t * d[..., 0]
    return np.where(x < 0, CLASSES[0], CLASSES[1]).astype(np.uint8)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    import cv2

    root = tmp_path_factory.mktemp("scene")
    ds = root / "dataset"
    frames = []
    for k in range(8):
        cam = camera(k)
        name = f"view_{k:04d}.png"
        split = "test" if k in (2, 6) else "train"
        sem = f"semantics/{name}"
        (ds / "semantics").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(ds / sem), raycast_labels(cam))
        frames.append({"frame_id": f"seq/{k}", "sequence": "seq", "camera": "cam0", "frame_index": k, "timestamp": None,
                       "image_path": f"images/{name}", "width": W, "height": H, "camera_model": "PINHOLE", "fx": cam.fx,
                       "fy": cam.fy, "cx": cam.cx, "cy": cam.cy, "distortion": [], "split": split,
                       "cam_to_world": cam.cam_to_world.reshape(-1).tolist(), "semantic_path": sem, "depth_path": None})
    manifest = write_manifest(IngestResult("colmap", ds, frames, ["seq"]), root / "manifest")
    g = plane_gaussians()
    store = g.to_store(root / "original_store")
    # the style networks (random, saved in the published file formats)
    torch.manual_seed(0)
    mlp = MLPVGG()
    with torch.no_grad():
        for lin in mlp.model[1::2]:
            lin.bias.add_(0.3)
    dec = ColorDecoder()
    torch.save(mlp.state_dict(), root / "mlp.pth")
    save_decoder(dec, root / "dec.pth")
    nets = StyleNets(mlp.eval(), dec.eval())
    ref = (colour(*np.meshgrid(np.linspace(-3, 1, 40), np.linspace(0, 2, 30)))[..., [2, 1, 0]] * 255).astype(np.uint8)
    (ds / "styles/warm/images").mkdir(parents=True)
    write_rgb_png(ds / "styles/warm/images/ref_00.png", ref / 255.0)
    dictionary = global_dictionary([ref], lambda x: nets.mlp_vgg(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2), ["ref_00.png"])
    dictionary.save(root / "dictionary")
    stylize_store(store, root / "stylized_store", dictionary, nets, options=StylizeOptions(semantic=False))
    return {"root": root, "ds": ds, "manifest": manifest, "weights": (str(root / "mlp.pth"), str(root / "dec.pth"))}


def ctx(name, params, inputs, out, partition=None, files=None) -> StageContext:
    out.mkdir(parents=True)
    return StageContext(stage_name=name, params=params, inputs=inputs, out_dir=out, partition=partition or {},
                        partition_files=files or {})


@pytest.fixture(scope="module")
def pipeline(scene):
    root = scene["root"]
    rp = RenderParams(trajectory_runs=1, trajectory_length=6, backend="cpu")
    render_views(ctx("render", rp, {"store": root / "original_store", "manifest": scene["manifest"]}, root / "r_orig"))
    render_views(ctx("render", rp, {"store": root / "stylized_store", "manifest": scene["manifest"]}, root / "r_styl",
                     {"style": "warm"}))
    mlp, dec = scene["weights"]
    baseline2d(ctx("baseline2d", Baseline2DParams(mlp_vgg=mlp, decoder=dec), {"views": root / "r_orig",
               "dictionary": root / "dictionary"}, root / "b2d", {"style": "warm"}))
    # palette ground truth for test views: the stylised render itself is a perfect "GT" here
    gt_dir = scene["ds"] / "styles/warm/test_views"
    gt_dir.mkdir(parents=True)
    styl = ViewSet.open(root / "r_styl")
    for r in styl.of_kind("test"):
        write_rgb_png(gt_dir / Path(r["image_path"]).name, styl.image(r))
    evaluate(ctx("evaluate", EvaluateParams(), {"original": root / "r_orig", "stylized": root / "r_styl",
                                                 "baseline": root / "b2d"}, root / "eval", {"style": "warm"},
                 {"style": [scene["ds"] / "styles/warm/images/ref_00.png"]}))
    return root


def test_render_outputs(pipeline):
    vs = ViewSet.open(pipeline / "r_orig")
    assert [r["view_id"] for r in vs.of_kind("test")] == ["test_0000", "test_0001"]
    traj = vs.of_kind("trajectory")
    assert len(traj) == 6 and [r["step"] for r in traj] == list(range(6))
    r = traj[0]
    assert vs.image(r).shape == (H, W, 3) and vs.alpha(r).mean() > 0.9
    assert abs(float(np.median(vs.depth(r))) - 3.0) < 0.1
    assert vs.latents(r).shape == (H, W, 16)
    assert vs.info["n_gaussians"] == 1600


def test_metrics_json_and_parquet(pipeline):
    import pyarrow.parquet as pq

    m = json.loads((pipeline / "eval/metrics.json").read_text())
    s = m["styles"]["warm"]
    c = s["consistency"]
    assert set(c) == {"depth_short1", "depth_long3", "depth_long5", "flow_short1", "flow_long3", "flow_long5"}
    assert c["depth_short1"]["pairs"] == 5 and c["depth_long5"]["pairs"] == 1
    # the original scene warps onto itself almost exactly (depth + poses)
    assert c["depth_short1"]["original"] < 0.03
    assert c["depth_short1"]["fpgs"] < 0.03
    assert c["depth_short1"]["ratio_fpgs_to_baseline"] is not None
    tv = s["test_views"]
    assert tv["views_with_ground_truth"] == 2
    assert tv["fpgs"]["psnr_gt"] is None or tv["fpgs"]["psnr_gt"] > 40  # identical to GT (inf -> null)
    assert tv["fpgs_closer_to_gt_than_original"]["all"] is True
    assert 0 < tv["fpgs"]["content_edge_ssim"] <= 1
    assert s["style_fidelity"]["fpgs"]["swd_lab"] > 0
    t = pq.read_table(pipeline / "eval/metrics.parquet").to_pylist()
    assert {r["method"] for r in t} == {"original", "fpgs", "baseline2d"}
    assert any(r["metric"] == "warp_depth_long3" and r["pair"] == "traj00_000->traj00_003" for r in t)
    assert (pipeline / "eval/figures/warm/warp_error_fpgs.png").is_file()


def test_semantic_accuracy_of_rendered_latents(pipeline):
    keys = class_keys(list(CLASSES))
    table = np.zeros((16, 384), np.float32)
    table[: len(CLASSES)] = keys
    vs = ViewSet.open(pipeline / "r_orig")
    from fpgs_flow.semantics.labels import class_embedding_table

    counts, rows, views = semantic_confusion_views(vs, lambda z: z @ table, class_embedding_table(), EvalOptions(),
                                                   vs.dataset_root())
    res = semantic_scores(counts, views)
    assert res["views"] == 2 and res["pixel_accuracy"] > 0.95 and len(rows) == 2


def test_report_stage_writes_page_with_all_images(pipeline, scene, tmp_path):
    out = tmp_path / "report_task"
    c = ctx("report", ReportParams(), {"evaluation": {"style=warm": pipeline / "eval"}, "original": pipeline / "r_orig",
                                       "stylized": {"style=warm": pipeline / "r_styl"},
                                       "baseline": {"style=warm": pipeline / "b2d"}}, out)
    c.upstream_meta = {"render[_]": {"stage": "render", "seconds": 1.5, "host": "h", "finished": 0.0},
                       "evaluate[style=warm]": {"stage": "evaluate", "seconds": 2.0, "host": "h", "finished": 1.0}}
    report(c)
    html = (out / "report/index.html").read_text()
    import re

    srcs = re.findall(r'<img src="([^"]+)"', html)
    assert len(srcs) >= 2 * 4 + 1  # 2 views x (original, FPGS, 2D, GT) + reference
    assert all((out / "report" / s).is_file() for s in srcs)
    assert "evaluate" in html and "render" in html and "1.50" in html  # stage timings
    assert "depth_long3" in html


def test_semantics_of_view_chunks_add_up_to_the_unchunked(pipeline, tmp_path):
    """evaluate_semantics on each part of a render (one test view each), then
    collect_semantics, gives the unchunked evaluate_semantics' numbers
    exactly: the parts' class confusions add up; parts evaluated with other
    options, or one that is not an evaluate_semantics result, are a one-line
    error naming its folder."""
    import shutil

    import pyarrow.parquet as pq

    from fpgs_flow.evaluation.views import write_index
    from fpgs_flow.semantics.autoencoder import SemanticAutoencoder, save_autoencoder
    from stages.evaluate_semantics import (
        SemanticsParams,
        collect_semantics,
        evaluate_semantics,
    )

    torch.manual_seed(3)
    ae = tmp_path / "ae.pt"
    save_autoencoder(SemanticAutoencoder(), ae, extra={"encoder": {"encoder": "labels"}})
    evaluate_semantics(ctx("evaluate_semantics", SemanticsParams(), {"original": pipeline / "r_orig", "autoencoder": ae},
                           tmp_path / "whole"))
    vs = ViewSet.open(pipeline / "r_orig")
    tests = vs.of_kind("test")
    assert len(tests) == 2
    parts = {}
    for i, r in enumerate(tests):  # beside r_orig, so its recorded dataset root still resolves
        render = pipeline / f"r_orig_part{i}"
        if not render.exists():
            shutil.copytree(pipeline / "r_orig" / "views", render / "views")
            write_index([r], render / "views.parquet")
        chunk = f"c{i:03d}of002"
        evaluate_semantics(ctx("evaluate_semantics", SemanticsParams(), {"original": render, "autoencoder": ae},
                               tmp_path / chunk, {"chunk": chunk}))
        parts[f"chunk={chunk}"] = tmp_path / chunk / "metrics.json"
    part_acc = [json.loads(f.read_text())["semantic_accuracy"] for f in parts.values()]
    counts = [np.load(tmp_path / f"c{i:03d}of002" / "confusion.npy") for i in range(2)]
    assert [a["views"] for a in part_acc] == [1, 1] and all(c.sum() > 0 for c in counts)
    assert not np.array_equal(counts[0], counts[1])  # two different views' pixels
    collect_semantics(ctx("collect_semantics", NoParams(), {"parts": parts}, tmp_path / "joined"))
    whole = json.loads((tmp_path / "whole/metrics.json").read_text())["semantic_accuracy"]
    joined = json.loads((tmp_path / "joined/metrics.json").read_text())["semantic_accuracy"]
    assert joined == whole and whole["views"] == 2
    assert np.array_equal(np.load(tmp_path / "joined/confusion.npy"), np.load(tmp_path / "whole/confusion.npy"))
    rows = lambda d: pq.read_table(tmp_path / d / "metrics.parquet").to_pylist()
    assert rows("joined") == rows("whole") and len(rows("whole")) == 2
    other = json.loads(parts["chunk=c001of002"].read_text())
    assert other["options"] == {"alpha_min": 0.5, "ignore_label_ids": [], "semantic_encoder": "labels"}
    with pytest.raises(ValidationError, match="heatmaps"):  # evaluate's other knobs are not this stage's
        SemanticsParams(heatmaps=False)
    other["options"]["alpha_min"] = 0.9
    parts["chunk=c001of002"].write_text(json.dumps(other))
    with pytest.raises(StageError, match=r"c001of002 was evaluated with other options"):
        collect_semantics(ctx("collect_semantics", NoParams(), {"parts": parts}, tmp_path / "mixed"))
    (tmp_path / "c001of002" / "confusion.npy").unlink()
    with pytest.raises(StageError, match=r"c001of002: not an evaluate_semantics result"):
        collect_semantics(ctx("collect_semantics", NoParams(), {"parts": parts}, tmp_path / "broken"))


def test_missing_views_are_a_clear_error(pipeline, tmp_path):
    with pytest.raises(StageError, match="no views.parquet"):
        evaluate(ctx("evaluate", EvaluateParams(), {"original": tmp_path, "stylized": pipeline / "r_styl"},
                     tmp_path / "e", {"style": "warm"}))


def test_semantics_evaluated_once_reach_the_report(pipeline, tmp_path):
    """evaluate_semantics computes the semantic accuracy evaluate would (it
    does not depend on a style) and the report takes it from its
    ``semantics`` input, not from a style's evaluate."""
    from fpgs_flow.semantics.autoencoder import (
        SemanticAutoencoder,
        load_autoencoder,
        save_autoencoder,
    )
    from fpgs_flow.semantics.labels import class_embedding_table
    from stages.evaluate_semantics import SemanticsParams, evaluate_semantics

    torch.manual_seed(3)
    save_autoencoder(SemanticAutoencoder(), tmp_path / "ae.pt", extra={"encoder": {"encoder": "labels"}})
    evaluate_semantics(ctx("evaluate_semantics", SemanticsParams(), {"original": pipeline / "r_orig",
                                                                    "autoencoder": tmp_path / "ae.pt"}, tmp_path / "sem"))
    got = json.loads((tmp_path / "sem/metrics.json").read_text())["semantic_accuracy"]
    model = load_autoencoder(tmp_path / "ae.pt")
    vs = ViewSet.open(pipeline / "r_orig")
    with torch.no_grad():
        counts, _, views = semantic_confusion_views(vs, lambda z: model.decode(torch.from_numpy(z)).numpy(),
                                                    class_embedding_table(), EvalOptions(), vs.dataset_root())
    want = semantic_scores(counts, views)
    assert got["views"] == 2 and abs(got["pixel_accuracy"] - want["pixel_accuracy"]) < 1e-12
    out = tmp_path / "report_task"
    report(ctx("report", ReportParams(), {"evaluation": {"style=warm": pipeline / "eval"}, "original": pipeline / "r_orig",
                                          "stylized": {"style=warm": pipeline / "r_styl"},
                                          "semantics": tmp_path / "sem"}, out))
    shown = json.loads((out / "report/metrics.json").read_text())["semantic_accuracy"]
    assert shown["pixel_accuracy"] == got["pixel_accuracy"]  # the style's evaluate had none ("skipped")


def _close(a, b, path=""):
    """Nested JSON values equal, floats to 1e-9 (sums added in another order)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), path
        for k in a:
            _close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-9, abs=1e-12), path
    else:
        assert a == b, path


@pytest.mark.parametrize("sample_pixels", [1_000_000, 300])
def test_evaluation_of_view_chunks_adds_up_to_the_unchunked(pipeline, scene, tmp_path, sample_pixels):
    """evaluate_views on each chunk of a style's views (every other pair and
    test view), then collect_evaluation, gives evaluate's metrics of the
    whole set: the same summary (sums added up, the same pooled pixels
    whether the test views' colours are all kept or sampled), rows and heat
    maps; parts of another style or other options, or a folder that is not
    a part, are a one-line error naming it."""
    import pyarrow.parquet as pq

    from stages.evaluate_views import (
        EvaluateViewsParams,
        collect_evaluation,
        evaluate_views,
    )

    refs = {"style": [scene["ds"] / "styles/warm/images/ref_00.png"]}
    views = {"original": pipeline / "r_orig", "stylized": pipeline / "r_styl", "baseline": pipeline / "b2d"}
    evaluate(ctx("evaluate", EvaluateParams(style_sample_pixels=sample_pixels), views, tmp_path / "whole",
                 {"style": "warm"}, refs))
    parts = {}
    for i in range(2):
        chunk = f"c{i:03d}of002"
        evaluate_views(ctx("evaluate_views", EvaluateViewsParams(style_sample_pixels=sample_pixels), views,
                           tmp_path / chunk, {"chunk": chunk, "style": "warm"}))
        parts[f"chunk={chunk},style=warm"] = tmp_path / chunk / "part.json"
    shares = [json.loads(f.read_text()) for f in parts.values()]
    assert [s["consistency"]["depth_short1"]["pairs"] for s in shares] == [3, 2]  # 5 pairs, every other one
    assert [s["test_views"]["views"] for s in shares] == [1, 1]
    joined_inputs = {"parts": parts, "original": pipeline / "r_orig", "stylized": pipeline / "r_styl"}
    collect_evaluation(ctx("collect_evaluation", NoParams(), joined_inputs, tmp_path / "joined", {"style": "warm"}, refs))
    whole = json.loads((tmp_path / "whole/metrics.json").read_text())
    joined = json.loads((tmp_path / "joined/metrics.json").read_text())
    _close(joined["styles"], whole["styles"])
    assert joined["options"] == whole["options"] and joined["renders"] == whole["renders"]
    fidelity = whole["styles"]["warm"]["style_fidelity"]
    assert fidelity["fpgs"]["swd_lab"] > 0  # (the reference has no label map: no regions)
    assert fidelity["fpgs"]["meanstd_lab"] == pytest.approx(
        json.loads((pipeline / "eval/metrics.json").read_text())["styles"]["warm"]["style_fidelity"]["fpgs"]["meanstd_lab"])
    key = lambda r: (r["method"], r["metric"], r["view_id"] or "", r["pair"] or "")  # noqa: E731
    rows = {d: sorted(pq.read_table(tmp_path / d / "metrics.parquet").to_pylist(), key=key) for d in ("whole", "joined")}
    assert len(rows["whole"]) > 50 and [key(r) for r in rows["joined"]] == [key(r) for r in rows["whole"]]
    assert all(a["value"] == pytest.approx(b["value"], rel=1e-12, nan_ok=True) for a, b in zip(rows["joined"], rows["whole"]))
    assert sorted(f.name for f in (tmp_path / "joined/figures/warm").iterdir()) == \
        sorted(f.name for f in (tmp_path / "whole/figures/warm").iterdir()) != []
    if sample_pixels != 300:
        return
    other = json.loads(parts["chunk=c001of002,style=warm"].read_text())
    other["options"]["alpha_min"] = 0.9
    parts["chunk=c001of002,style=warm"].write_text(json.dumps(other))
    with pytest.raises(StageError, match=r"c001of002 was evaluated with other options"):
        collect_evaluation(ctx("collect_evaluation", NoParams(), joined_inputs, tmp_path / "mixed", {"style": "warm"}, refs))
    with pytest.raises(StageError, match=r"c000of002 evaluates style 'warm', not 'cold'"):
        collect_evaluation(ctx("collect_evaluation", NoParams(), joined_inputs, tmp_path / "cold", {"style": "cold"}, refs))
    (tmp_path / "c001of002" / "pools.npz").unlink()
    with pytest.raises(StageError, match=r"c001of002: not an evaluate_views result"):
        collect_evaluation(ctx("collect_evaluation", NoParams(), joined_inputs, tmp_path / "broken", {"style": "warm"}, refs))
