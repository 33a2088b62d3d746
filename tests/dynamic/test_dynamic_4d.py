"""4D scenes: box interpolation, instances landing on their boxes, the
reconstruct_4d / render_frames stages, the 4D render CLI and batch-stylize
caching per (sequence, style). Tiny synthetic drive, small params."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from support.drive_pipelines import drive_head, semantic_stylize, stylized_frames

SEQ = "2013_05_28_drive_0000_sync"
WEIGHTS = Path(__file__).resolve().parents[3] / "shared" / "weights"


def _box(yaw: float, size=(4.0, 2.0, 1.5), t=(0.0, 0.0, 0.0)) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.eye(4)
    m[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag(size)
    m[:3, 3] = t
    return m


def _tracks():
    from fpgs_flow.dynamic.boxes import BoxTracks, InstanceTrack

    tr = InstanceTrack(26001, 26, "car", np.array([10, 12]), np.stack([_box(0.0, t=(0, 0, 1)), _box(np.pi / 2, size=(4.0, 2.0, 1.7), t=(2, 4, 1))]))
    return BoxTracks(SEQ, {26001: tr}, {10: 1.0, 11: 1.1, 12: 1.2})


def test_interpolation_between_annotated_frames():
    from fpgs_flow.dynamic.boxes import polar_split

    tracks = _tracks()
    mid = tracks.transforms_at(11.0)[26001]
    r, s = polar_split(mid[:3, :3])
    assert np.allclose(r, _box(np.pi / 4, size=(1, 1, 1))[:3, :3], atol=1e-9)  # slerp: half the yaw
    assert np.allclose(np.diag(s), [4.0, 2.0, 1.6]) and np.allclose(mid[:3, 3], [1, 2, 1])
    quarter = tracks.transforms_at(10.5)[26001]
    assert np.allclose(polar_split(quarter[:3, :3])[0], _box(np.pi / 8, size=(1, 1, 1))[:3, :3], atol=1e-9)
    assert np.allclose(tracks.transforms_at(12)[26001], _box(np.pi / 2, size=(4, 2, 1.7), t=(2, 4, 1)))
    assert tracks.transforms_at(9.5) == {} and tracks.transforms_at(12.5) == {}  # outside the span: hidden
    assert tracks.frame_at_time(1.15) == pytest.approx(11.5)
    with pytest.raises(ValueError, match="outside"):
        tracks.frame_at_time(3.0)


def test_boxes_file_round_trip_and_errors(tmp_path):
    from fpgs_flow.dynamic.boxes import BoxTracks, parse_frame_selection

    t = _tracks()
    t.save(tmp_path / "boxes.json")
    back = BoxTracks.load(tmp_path)
    assert np.allclose(back.tracks[26001].obj_to_world, t.tracks[26001].obj_to_world) and back.frame_times == t.frame_times
    (tmp_path / "bad.json").write_text('{"format_version": 1, "instances": [{"instance_id": 1}]}')
    with pytest.raises(ValueError, match=r"bad.json: instances\[0\]"):
        BoxTracks.load(tmp_path / "bad.json")
    assert parse_frame_selection("4:6:0.5", []) == [4.0, 4.5, 5.0, 5.5, 6.0]
    assert parse_frame_selection("all", [3, 1, 2]) == [1.0, 2.0, 3.0]
    with pytest.raises(ValueError, match="STEP"):
        parse_frame_selection("4:x", [])


def test_instances_start_from_their_timestamped_points():
    """Dynamic-map points are placed by the box of the frame they were
    measured at: the same object-space points come back from every frame,
    also between annotated boxes; too few points fall back to random."""
    from fpgs_flow.dynamic.scene import DynamicPoints, instance_init_points

    tracks = _tracks()
    rng = np.random.default_rng(1)
    local = rng.uniform(-0.5, 0.5, (60, 3))
    local[:, 2] = 0.5  # on the roof
    xyz, ts = [], []
    for f in (10.0, 11.0, 12.0, 14.0):  # 14: no box there, dropped
        box = tracks.transforms_at(f).get(26001, _box(0.0, t=(50, 50, 0)))
        xyz.append(local @ box[:3, :3].T + box[:3, 3])
        ts.append(np.full(60, int(f)))
    dyn = DynamicPoints(np.concatenate(xyz), np.full((240, 3), 90, np.uint8),
                        np.full(240, 26001), np.concatenate(ts))
    out, source, _ = instance_init_points(tracks, None, None, dynamic_points=dyn)
    assert source == {26001: "lidar"} and len(out[26001][0]) == 180
    assert np.allclose(out[26001][0], np.tile(local, (3, 1)), atol=1e-9)
    few = DynamicPoints(dyn.xyz[:30], dyn.rgb[:30], dyn.instance_ids[:30], dyn.timestamps[:30])
    out, source, _ = instance_init_points(tracks, None, None, dynamic_points=few, n_random=100)
    assert source == {26001: "random"} and len(out[26001][0]) == 100


@pytest.fixture(scope="module")
def drive_manifest(tiny_drive, tmp_path_factory):
    from fpgs_flow.data.ingest import ingest_sequences

    out = tmp_path_factory.mktemp("m4d") / "manifest"
    ingest_sequences(tiny_drive, [SEQ], out)
    return out


def test_moving_objects_land_on_their_boxes(drive_manifest):
    import cv2
    import torch

    from fpgs_flow.data.manifest import load_manifest
    from fpgs_flow.dynamic.boxes import BoxTracks
    from fpgs_flow.dynamic.metrics import box_mask
    from fpgs_flow.dynamic.render import camera_at
    from fpgs_flow.dynamic.scene import build_dynamic_init, world_gaussians_at
    from fpgs_flow.gaussians.render import render

    m = load_manifest(drive_manifest)
    tracks = BoxTracks.from_objects(m.objects, SEQ, m.frames)
    assert len(tracks.tracks) == 2 and all(t.semantic_id == 26 for t in tracks.tracks.values())
    xyz = np.random.default_rng(0).uniform(-1, 1, (50, 3)) + np.array([0, 0, 50.0])
    g, sources = build_dynamic_init(xyz, np.full((50, 3), 128, np.uint8), tracks, sh_degree=0, n_random=400)
    assert set(sources.values()) == {"random"} and int((g.instance_ids >= 0).sum()) == 800
    g.opacity_logits[:] = 4.0
    g.log_scales[:] -= 2.0  # compact splats: a box is only a few pixels at 176x48
    rows = m.frame_rows()
    frames = sorted({r["frame_index"] for r in rows})
    seen = {}
    for f in (frames[0], frames[-1]):
        cam = camera_at(rows, f, "00")
        tf = tracks.transforms_at(f)
        onehot = torch.stack([(g.instance_ids == i).float() for i in tracks.instance_ids], 1)
        res = render(g, cam, features=onehot, instance_transforms=tf)
        weight = res.features.sum(-1).numpy()
        mask = cv2.dilate(box_mask(cam, tf).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        assert weight.sum() > 5 and weight[mask].sum() / weight.sum() > 0.97
        seen[f] = weight > 0.5
        # the same frame from a static copy with instances placed in the world
        placed = world_gaussians_at(g, tf)
        res2 = render(placed, cam)
        assert float((res2.rgb - res.rgb).abs().max()) < 2e-3
    assert (seen[frames[0]] != seen[frames[-1]]).mean() > 0.005  # the cars moved


def _run_stage(fn, params, inputs, out, partition):
    from fpgs_flow.engine import StageContext

    out.mkdir(parents=True)
    ctx = StageContext(stage_name="x", params=params, inputs=inputs, out_dir=out, partition=partition)
    getattr(fn, "fn", fn)(ctx)
    return out


def test_reconstruct_4d_and_render_frames_stages(drive_manifest, tmp_path):
    from typer.testing import CliRunner

    from fpgs_flow.cli.app import app
    from fpgs_flow.gaussians.store import GaussianStore
    from stages.reconstruct_4d import Reconstruct4DParams, reconstruct_4d
    from stages.render_frames import RenderFramesParams, render_frames

    rec = _run_stage(reconstruct_4d, Reconstruct4DParams(iterations=40, sh_degree=0, densify_from=10, densify_every=10,
                                                         densify_until=35, random_points_per_box=200,
                                                         learn_box_corrections=True, checkpoint_every=0),
                     {"manifest": drive_manifest}, tmp_path / "rec", {"sequence": SEQ})
    store = GaussianStore.open(rec / "store")
    ids = store.read(["instance_id"])["instance_id"]
    metrics = json.loads((rec / "metrics.json").read_text())
    assert set(np.unique(ids)) == {-1, 26009, 26010} and metrics["n_dynamic_gaussians"] == int((ids >= 0).sum())
    assert metrics["psnr_test"] > 10 and metrics["psnr_dynamic_boxes"] is not None
    assert 0 < metrics["box_corrections"]["translation_box_units_max"] < 0.5
    out = _run_stage(render_frames, RenderFramesParams(frames="4:5:0.5"),
                     {"store": rec, "boxes": rec, "manifest": drive_manifest}, tmp_path / "frames", {"sequence": SEQ})
    pngs = sorted((out / "frames").glob("*.png"))
    assert [p.name for p in pngs] == ["frame_000004.50.png", "frame_000004.png", "frame_000005.png"]
    import cv2

    cap = cv2.VideoCapture(str(out / "video.mp4"))
    assert cap.isOpened() and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 3
    from plyfile import PlyData

    assert PlyData.read(str(out / "scene.ply"))["vertex"].count == store.n
    # CLI: a 4D scene at capture times, with a video
    r = CliRunner().invoke(app, ["render", "--scene", str(rec / "store"), "--manifest", str(drive_manifest),
                                 "--boxes", str(rec / "boxes.json"), "--times", "0.45,0.5", "--out", str(tmp_path / "cli"),
                                 "--video", str(tmp_path / "cli.mp4")])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (tmp_path / "cli").glob("*.png")) == ["frame_000004.50.png", "frame_000005.png"]
    r = CliRunner().invoke(app, ["render", "--scene", str(rec / "store"), "--manifest", str(drive_manifest),
                                 "--boxes", str(rec / "boxes.json"), "--frames", "0:1", "--out", str(tmp_path / "bad")])
    assert r.exit_code == 1 and "outside the posed frames" in r.output


# ingest and a short 4D reconstruction per sequence, shared by the pipelines below
HEAD = drive_head(15)

PIPELINE = HEAD + stylized_frames('{frames: "4:6"}')


@pytest.mark.skipif(not WEIGHTS.is_dir(), reason="needs ../shared/weights")
def test_batch_stylize_adds_only_the_new_style(tiny_drive, tmp_path, monkeypatch):
    import cv2

    from fpgs_flow.engine.config import load_pipeline
    from fpgs_flow.engine.execute import run_pipeline

    monkeypatch.setenv("FPGS_FLOW_WEIGHTS", str(WEIGHTS))
    for s in ("sunset", "winter", "night"):
        shutil.copytree(tiny_drive / "styles" / s / "images", tmp_path / "styles" / s / "images")
    (tmp_path / "drive.yaml").write_text(f"name: d\nreader: kitti360\nroot: {tiny_drive}\nsequences: [{SEQ}]\ntest_every: 4\n")
    (tmp_path / "pipeline.yaml").write_text(PIPELINE)
    first = run_pipeline(load_pipeline(tmp_path / "pipeline.yaml"))
    assert first.ok, first.errors
    assert sum(1 for k, v in first.statuses.items() if k.startswith("stylize[") and v == "executed") == 3
    dusk = tmp_path / "styles" / "dusk" / "images"
    shutil.copytree(tmp_path / "styles" / "sunset" / "images", dusk)
    img = next(iter(sorted(dusk.glob("*.png"))))
    cv2.imwrite(str(img), (cv2.imread(str(img)) * 0.5).astype(np.uint8))
    second = run_pipeline(load_pipeline(tmp_path / "pipeline.yaml"))
    executed = sorted(k for k, v in second.statuses.items() if v == "executed")
    assert executed == ["dictionary[style=dusk]", f"frames[sequence={SEQ},style=dusk]", f"stylize[sequence={SEQ},style=dusk]"]
    record = json.loads((tmp_path / "ws" / "runs" / f"{second.run_id}.json").read_text())
    assert sum(1 for t in record["tasks"].values() if t["status"] == "executed") == 3


SEMANTIC_PIPELINE = HEAD + semantic_stylize(40, "{debug: false}")


def test_semantic_stylisation_of_a_4d_scene(tiny_drive, tmp_path, monkeypatch):
    """The semantic field is lifted onto static and instance Gaussians alike
    (each view rendered with its frame's boxes), and the semantic stylisation
    recolours both."""
    import torch

    from fpgs_flow.engine.config import load_pipeline
    from fpgs_flow.engine.execute import run_pipeline
    from fpgs_flow.gaussians.store import GaussianStore
    from fpgs_flow.gaussians.tensors import GaussianTensors

    monkeypatch.setenv("FPGS_FLOW_WEIGHTS", str(WEIGHTS))
    shutil.copytree(tiny_drive / "styles" / "sunset", tmp_path / "styles" / "sunset")
    (tmp_path / "drive.yaml").write_text(f"name: d\nreader: kitti360\nroot: {tiny_drive}\nsequences: [{SEQ}]\ntest_every: 4\n")
    (tmp_path / "pipeline.yaml").write_text(SEMANTIC_PIPELINE)
    res = run_pipeline(load_pipeline(tmp_path / "pipeline.yaml"))
    assert res.ok, res.errors
    art = tmp_path / "ws" / "artifacts"
    lift_store = next(p for p in (art / "lift" / f"sequence={SEQ}").iterdir() if not p.name.startswith(".")) / "store"
    lifted = GaussianTensors.from_store(lift_store)
    sty_dir = art / "stylize" / f"sequence={SEQ},style=sunset"
    styled = GaussianTensors.from_store(next(p for p in sty_dir.iterdir() if not p.name.startswith(".")) / "store")
    dyn = lifted.instance_ids >= 0
    assert int(dyn.sum()) > 0 and int((~dyn).sum()) > 0
    assert lifted.latents is not None
    seen = torch.from_numpy(np.asarray(GaussianStore.open(lift_store).read(["semantic_weight"])["semantic_weight"]) > 0)
    assert float(seen[dyn].float().mean()) > 0.5 and float(seen[~dyn].float().mean()) > 0.5
    changed = (styled.sh[:, 0] - lifted.sh[:, 0]).abs().amax(-1) > 1e-3
    assert float(changed[dyn].float().mean()) > 0.9 and float(changed[~dyn].float().mean()) > 0.9
    assert bool((styled.instance_ids == lifted.instance_ids).all())
