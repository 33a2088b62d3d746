"""Augmented KITTI-360 datasets (augment_frames + augment_dataset, issue 34
item 5) on the tiny synthetic drive: the published tree reads back through
`fpgs-flow ingest kitti360` as the source does, its images are the stylised
renders, unposed frames are listed and bad params are one-line errors."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from support.drive_pipelines import drive_head, stylized_frames

SEQ = "2013_05_28_drive_0000_sync"
WEIGHTS = Path(__file__).resolve().parents[3] / "shared" / "weights"

PIPELINE = drive_head(5, "view_chunks: 2\n") + stylized_frames('{frames: all, camera: "01", video: false, sh_degree: 0}') + """\
  - name: augment_frames
    uses: augment_frames
    partition: sequence_style_chunk
    inputs: {store: stylize.store, boxes: recon, manifest: ingest.manifest}
    params: {sh_degree: 0}
  - name: augment
    uses: augment_dataset
    partition: style
    inputs: {frames: augment_frames.frames, manifest: ingest.manifest}
publish:
  out/{style}: augment.dataset
"""


def _artifact(ws: Path, stage: str, label: str) -> Path:
    (folder,) = [p for p in (ws / "artifacts" / stage / label).iterdir() if not p.name.startswith(".")]
    return folder


@pytest.fixture(scope="module")
def built(tiny_drive, tmp_path_factory):
    """The tiny drive, stylised (one style) and written out as an augmented
    dataset through the engine, in 2 chunks."""
    if not WEIGHTS.is_dir():
        pytest.skip("needs ../shared/weights")
    from fpgs_flow.engine.config import load_pipeline
    from fpgs_flow.engine.execute import run_pipeline

    d = tmp_path_factory.mktemp("augment")
    shutil.copytree(tiny_drive / "styles" / "sunset" / "images", d / "styles" / "sunset" / "images")
    (d / "drive.yaml").write_text(f"name: d\nreader: kitti360\nroot: {tiny_drive}\nsequences: [{SEQ}]\ntest_every: 4\n")
    (d / "pipeline.yaml").write_text(PIPELINE)
    old = os.environ.get("FPGS_FLOW_WEIGHTS")
    os.environ["FPGS_FLOW_WEIGHTS"] = str(WEIGHTS)
    try:
        res = run_pipeline(load_pipeline(d / "pipeline.yaml"))
    finally:
        os.environ.pop("FPGS_FLOW_WEIGHTS") if old is None else os.environ.__setitem__("FPGS_FLOW_WEIGHTS", old)
    assert res.ok, res.errors
    assert sum(1 for k in res.statuses if k.startswith("augment_frames[")) == 2
    return d


def _ingest(root: Path, out: Path, *extra: str) -> list[dict]:
    import pyarrow.parquet as pq
    from typer.testing import CliRunner

    from fpgs_flow.cli.app import app

    r = CliRunner().invoke(app, ["ingest", "kitti360", str(root), "--sequence", SEQ, "--test-every", "4",
                                 "--out", str(out), *extra])
    assert r.exit_code == 0, r.output
    return pq.read_table(out / "frames.parquet").to_pylist()


def test_the_augmented_tree_reads_back_as_the_source(built, tiny_drive, tmp_path):
    import pyarrow.parquet as pq

    tree = built / "out" / "sunset"
    assert tree.is_symlink() and (tree / "calibration" / "perspective.txt").is_file()
    aug, src = _ingest(tree, tmp_path / "a"), _ingest(tiny_drive, tmp_path / "s")
    # same frame ids, poses, splits, intrinsics, image and label paths, row by row
    assert len(aug) == len(src) == 12 and aug == src
    assert pq.read_table(tmp_path / "a" / "objects.parquet").equals(pq.read_table(tmp_path / "s" / "objects.parquet"))
    for r in aug:  # both cameras, named as in the source
        assert (tree / r["image_path"]).is_file() and r["semantic_path"] and (tree / r["semantic_path"]).is_file()
    # the source's files are hard links (one file system here), not copies
    rel = f"data_poses/{SEQ}/poses.txt"
    assert os.stat(tree / rel).st_ino == os.stat(tiny_drive / rel).st_ino
    info = json.loads((tree / "augmentation.json").read_text())["sequences"][SEQ]
    assert info["cameras"] == ["00", "01"] and info["images"] == 12


def test_the_augmented_frames_are_the_stylised_renders(built, tiny_drive, tmp_path):
    import cv2
    import torch

    from fpgs_flow.data.ingest import ingest_sequences
    from fpgs_flow.dynamic.boxes import BoxTracks
    from fpgs_flow.dynamic.render import camera_at, render_at
    from fpgs_flow.gaussians.tensors import GaussianTensors

    ws, tree = built / "ws", built / "out" / "sunset"
    label = f"sequence={SEQ},style=sunset"
    rendered = sorted((_artifact(ws, "frames", label) / "frames").glob("frame_*.png"))
    assert len(rendered) == 6
    for p in rendered:  # render_frames of the stylised store, camera 01
        a = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        b = cv2.imread(str(tree / f"data_2d_raw/{SEQ}/image_01/data_rect/{int(p.stem[6:]):010d}.png"), cv2.IMREAD_UNCHANGED)
        src = cv2.imread(str(tiny_drive / f"data_2d_raw/{SEQ}/image_01/data_rect/{int(p.stem[6:]):010d}.png"))
        assert a.shape == b.shape == src.shape and np.array_equal(a, b)
    # camera 00, frame 5: the same frame rendered here
    g = GaussianTensors.from_store(_artifact(ws, "stylize", label) / "store")
    tracks = BoxTracks.load(_artifact(ws, "recon", f"sequence={SEQ}") / "boxes.json")
    rows = ingest_sequences(tiny_drive, [SEQ], tmp_path / "m").frame_rows()
    with torch.no_grad():
        fr = render_at(g, tracks, camera_at(rows, 5, "00"), 5.0, sh_degree=0, background=(0.0, 0.0, 0.0))
    want = (np.clip(fr.rgb, 0, 1) * 255.0 + 0.5).astype(np.uint8)
    got = cv2.imread(str(tree / f"data_2d_raw/{SEQ}/image_00/data_rect/0000000005.png"))[..., ::-1]
    assert np.array_equal(got, want) and want.std() > 1  # not a blank frame


def _run(fn, params, inputs, out, partition):
    from fpgs_flow.engine import StageContext

    out.mkdir(parents=True)
    getattr(fn, "fn", fn)(StageContext(stage_name="x", params=params, inputs=inputs, out_dir=out, partition=partition))
    return out


def test_an_unposed_frame_is_listed_not_dropped(built, tiny_drive, tmp_path):
    from fpgs_flow.data.ingest import ingest_sequences
    from fpgs_flow.data.kitti360 import read_kitti360
    from stages.augment_dataset import (
        AugmentDatasetParams,
        AugmentFramesParams,
        augment_dataset,
        augment_frames,
    )

    src = tmp_path / "src"
    shutil.copytree(tiny_drive, src, ignore=shutil.ignore_patterns("styles"))
    for name in ("poses.txt", "cam0_to_world.txt"):  # frame 5 loses its pose
        f = src / "data_poses" / SEQ / name
        f.write_text("".join(line for line in f.read_text().splitlines(True) if line.split()[0] != "5"))
    man = tmp_path / "manifest"
    ingest_sequences(src, [SEQ], man, frames="3:7")
    ws = built / "ws"
    label = f"sequence={SEQ},style=sunset"
    store, rec = _artifact(ws, "stylize", label) / "store", _artifact(ws, "recon", f"sequence={SEQ}")
    fr = _run(augment_frames, AugmentFramesParams(cameras=["00"]), {"store": store, "boxes": rec, "manifest": man},
              tmp_path / "frames", {"sequence": SEQ})
    ds = _run(augment_dataset, AugmentDatasetParams(link="copy"), {"frames": fr / "frames", "manifest": man},
              tmp_path / "ds", {})
    tree = ds / "dataset"
    listed = json.loads((tree / "augmentation.json").read_text())["sequences"][SEQ]["not_rendered"]
    reasons = {r["frame"]: r["reason"] for r in listed}
    assert all(r["camera"] == "00" for r in listed) and sorted(reasons) == [0, 1, 2, 5]
    assert reasons[5] == reasons[0] == f"no pose in data_poses/{SEQ}/poses.txt"
    assert reasons[2] == "outside the ingested frames 3:7"  # posed, but not in the ingested range
    made = sorted(p.name for p in (tree / f"data_2d_raw/{SEQ}/image_00/data_rect").iterdir())
    assert made == [f"{f:010d}.png" for f in (3, 4, 6, 7)] and not (tree / f"data_2d_raw/{SEQ}/image_01").exists()
    assert os.stat(tree / "calibration" / "perspective.txt").st_ino != os.stat(src / "calibration" / "perspective.txt").st_ino
    back = read_kitti360(tree, SEQ, frames="3:7", cameras=["00"])
    assert [r["frame_index"] for r in back.frames] == [3, 4, 6, 7]


def test_an_indexed_store_renders_each_frame_from_what_it_sees(built, tmp_path, monkeypatch):
    """augment_frames on the stylised store sorted and indexed (index_scene)
    reads per image only what its camera can see, and writes the same images."""
    import cv2

    monkeypatch.chdir(built)  # the stage is called without the engine: project: paths resolve from here

    from fpgs_flow.gaussians.spatial import sort_spatially
    from fpgs_flow.gaussians.store import GaussianStore
    from stages.augment_dataset import AugmentFramesParams, augment_frames

    ws = built / "ws"
    label = f"sequence={SEQ},style=sunset"
    src = GaussianStore.open(_artifact(ws, "stylize", label) / "store")
    indexed = sort_spatially(src, tmp_path / "indexed_store", chunk_rows=256)
    assert indexed.row_bounds is not None and src.row_bounds is None
    man, rec = _artifact(ws, "ingest", f"sequence={SEQ}") / "manifest", _artifact(ws, "recon", f"sequence={SEQ}")
    outs = {}
    for name, store in (("whole", src.path), ("indexed", indexed.path)):
        outs[name] = _run(augment_frames, AugmentFramesParams(cameras=["00", "01"], sh_degree=0),
                          {"store": store, "boxes": rec, "manifest": man}, tmp_path / name, {"sequence": SEQ}) / "frames"
    images = sorted(p.relative_to(outs["whole"]) for p in outs["whole"].rglob("*.png"))
    assert len(images) == 12
    for rel in images:
        a, b = (cv2.imread(str(outs[k] / rel), cv2.IMREAD_UNCHANGED) for k in ("whole", "indexed"))
        assert a.shape == b.shape and np.abs(a.astype(int) - b.astype(int)).max() <= 1, rel


def _ply_rows(path: Path) -> np.ndarray:
    from plyfile import PlyData

    v = PlyData.read(str(path))["vertex"].data
    rows = np.stack([v[name] for name in v.dtype.names], axis=1)
    return rows[np.lexsort(rows.T[::-1])]  # an indexed store holds the same rows in another order


def test_render_frames_reads_an_indexed_store_frame_by_frame(built, tmp_path, monkeypatch):
    """render_frames of the stylised store sorted and indexed: each frame
    read from what its camera sees gives the whole store's images (to 1 of
    255), and scene.ply and the per-frame .ply files, placed and written
    part by part, hold the same rows (bytes for bytes from the whole store)."""
    import cv2

    monkeypatch.chdir(built)  # the stage is called without the engine: project: paths resolve from here

    from fpgs_flow.dynamic.boxes import BoxTracks
    from fpgs_flow.dynamic.ply_frames import write_scene_ply
    from fpgs_flow.dynamic.scene import world_gaussians_at
    from fpgs_flow.gaussians.ply import write_tensors_ply
    from fpgs_flow.gaussians.spatial import sort_spatially
    from fpgs_flow.gaussians.store import GaussianStore
    from fpgs_flow.gaussians.tensors import GaussianTensors
    from stages.render_frames import RenderFramesParams, render_frames

    ws = built / "ws"
    src = GaussianStore.open(_artifact(ws, "stylize", f"sequence={SEQ},style=sunset") / "store")
    indexed = sort_spatially(src, tmp_path / "indexed_store", chunk_rows=256)
    assert indexed.row_bounds is not None
    man, rec = _artifact(ws, "ingest", f"sequence={SEQ}") / "manifest", _artifact(ws, "recon", f"sequence={SEQ}")
    outs = {name: _run(render_frames, RenderFramesParams(camera="00", video=False, sh_degree=0, ply_frames=True),
                       {"store": store, "boxes": rec, "manifest": man}, tmp_path / name, {"sequence": SEQ})
            for name, store in (("whole", src.path), ("indexed", indexed.path))}
    pngs = sorted(p.name for p in (outs["whole"] / "frames").glob("*.png"))
    assert len(pngs) == 6
    for name in pngs:
        a, b = (cv2.imread(str(outs[k] / "frames" / name), cv2.IMREAD_UNCHANGED) for k in ("whole", "indexed"))
        assert a.shape == b.shape and np.abs(a.astype(int) - b.astype(int)).max() <= 1, name
    plys = ["scene.ply"] + [f"frames_ply/{p.name}" for p in sorted((outs["whole"] / "frames_ply").glob("*.ply"))]
    assert len(plys) == 7
    for rel in plys:
        assert np.array_equal(_ply_rows(outs["whole"] / rel), _ply_rows(outs["indexed"] / rel)), rel
    # the streamed scene.ply is the one the whole placed scene gave, also past the boxes (instances dropped)
    tracks, g = BoxTracks.load(rec / "boxes.json"), GaussianTensors.from_store(src)
    frame = json.loads((outs["whole"] / "frames" / "_info.json").read_text())["ply_frame"]
    past = max(tr.span[1] for tr in tracks.tracks.values()) + 1.0
    for f, ply in ((frame, outs["whole"] / "scene.ply"), (past, tmp_path / "past.ply")):
        if f == past:
            assert write_scene_ply(src, tracks, f, ply, rows=300) == int((g.instance_ids < 0).sum()) < g.n
        assert write_tensors_ply(world_gaussians_at(g, tracks.transforms_at(f)), tmp_path / "placed.ply") > 0
        assert (tmp_path / "placed.ply").read_bytes() == ply.read_bytes(), f
    write_scene_ply(indexed, tracks, past, tmp_path / "past_indexed.ply", rows=300)
    assert np.array_equal(_ply_rows(tmp_path / "past.ply"), _ply_rows(tmp_path / "past_indexed.ply"))


def test_bad_params_and_missing_frames_are_one_line_errors(built, tiny_drive, tmp_path):
    from pydantic import ValidationError

    from fpgs_flow.data.ingest import ingest_sequences
    from fpgs_flow.engine import StageError
    from fpgs_flow.engine.config import load_pipeline
    from fpgs_flow.engine.yamlsource import PipelineError
    from fpgs_flow.errors import UserInputError
    from stages.augment_dataset import (
        AugmentDatasetParams,
        AugmentFramesParams,
        augment_dataset,
        augment_frames,
    )

    with pytest.raises(ValidationError, match="camera '05' is not a KITTI-360 perspective camera"):
        AugmentFramesParams(cameras=["05"])
    bad = built / "bad.yaml"
    bad.write_text(PIPELINE.replace("params: {sh_degree: 0}", 'params: {sh_degree: 0, cameras: ["02"]}'))
    with pytest.raises(PipelineError) as exc:
        load_pipeline(bad)
    assert len(str(exc.value).splitlines()) == 1 and "bad.yaml:" in str(exc.value) and "'02'" in str(exc.value)
    # a camera the ingest did not read, named with the manifest
    man = tmp_path / "manifest"
    ingest_sequences(tiny_drive, [SEQ], man, cameras=["00"])
    ws = built / "ws"
    store = _artifact(ws, "stylize", f"sequence={SEQ},style=sunset") / "store"
    rec = _artifact(ws, "recon", f"sequence={SEQ}")
    with pytest.raises((UserInputError, StageError)) as exc:  # a stage's project error: the task's one line
        _run(augment_frames, AugmentFramesParams(), {"store": store, "boxes": rec, "manifest": man}, tmp_path / "f", {})
    assert len(str(exc.value).splitlines()) == 1 and "no frames of camera '01'" in str(exc.value)
    # one chunk of two: the tree would lack frames, so it is not written
    part = _artifact(ws, "augment_frames", f"chunk=c000of002,sequence={SEQ},style=sunset") / "frames"
    full = tmp_path / "full"
    ingest_sequences(tiny_drive, [SEQ], full)
    with pytest.raises((UserInputError, StageError), match="is not rendered"):
        _run(augment_dataset, AugmentDatasetParams(), {"frames": part, "manifest": full}, tmp_path / "d", {})


def _source(root: Path, seqs: list[str], calibration: str = "P_rect_00: 1 0 0 0 0 1 0 0 0 0 1 0\n") -> None:
    (root / "calibration").mkdir(parents=True)
    (root / "calibration" / "perspective.txt").write_text(calibration)
    for s in seqs:
        (root / "data_poses" / s).mkdir(parents=True)
        (root / "data_poses" / s / "poses.txt").write_text("".join(f"{f} {' '.join(['0'] * 12)}\n" for f in (0, 1, 2)))
        d = root / "data_2d_raw" / s / "image_00" / "data_rect"
        d.mkdir(parents=True)
        for f in range(4):  # frame 3 has no pose
            (d / f"{f:010d}.png").write_bytes(b"source")


def _part(folder: Path, seq: str, frames: list[int]) -> Path:
    entries = []
    for f in frames:
        rel = f"image_00/data_rect/{f:010d}.png"
        (folder / rel).parent.mkdir(parents=True, exist_ok=True)
        (folder / rel).write_bytes(f"render {seq} {f}".encode())
        entries.append({"frame": f, "camera": "00", "image": rel})
    (folder / "frames.json").write_text(json.dumps({"sequence": seq, "cameras": ["00"], "frames": entries}))
    return folder


def test_sequences_of_one_style_share_one_tree_and_its_calibration(tmp_path):
    from fpgs_flow.dynamic.augment import SequenceSource, assemble_augmented_dataset
    from fpgs_flow.errors import UserInputError

    _source(tmp_path / "src", ["a", "b"])
    posed = [("00", f) for f in (0, 1, 2)]
    sources = [SequenceSource(s, tmp_path / "src", None, posed) for s in ("a", "b")]
    parts = [_part(tmp_path / f"{s}{i}", s, [0, 2] if i == 0 else [1]) for s in ("a", "b") for i in (0, 1)]
    summary = assemble_augmented_dataset(tmp_path / "tree", sources, parts, style="x")
    tree = tmp_path / "tree"
    for s in ("a", "b"):
        assert (tree / f"data_2d_raw/{s}/image_00/data_rect/0000000001.png").read_bytes() == f"render {s} 1".encode()
        assert summary["sequences"][s]["not_rendered"] == [{"frame": 3, "camera": "00", "reason": f"no pose in data_poses/{s}/poses.txt"}]
    assert (tree / "calibration" / "perspective.txt").is_file() and summary["files"] == {"hard": 9, "copy": 0}  # 6 renders, calibration once, 2 pose files
    # a second source with another calibration cannot share the tree
    _source(tmp_path / "other", ["b"], calibration="P_rect_00: 2 0 0 0 0 2 0 0 0 0 1 0\n")
    sources[1] = SequenceSource("b", tmp_path / "other", None, posed)
    with pytest.raises(UserInputError, match="share one calibration"):
        assemble_augmented_dataset(tmp_path / "tree2", sources, parts)
    with pytest.raises(UserInputError, match="rendered by two parts"):
        assemble_augmented_dataset(tmp_path / "tree3", sources[:1], parts[:2] + parts[:1])
