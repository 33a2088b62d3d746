"""Segments of a drive (issue 34 item 3): windows along the driven
trajectory in metres or frames, ownership, the merge of per-segment 4D
stores, and a small pipeline that reconstructs, merges and renders them."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

SEQ = "2013_05_28_drive_0000_sync"


def _cameras(positions: np.ndarray, frames: np.ndarray | None = None):
    """One camera per trajectory point, looking along the direction of travel
    (OpenCV axes: z forward, y down; world z up), 160x90, fx 80."""
    from fpgs_flow.dynamic.segments import FrameCameras

    pos = np.asarray(positions, np.float64)
    frames = np.arange(len(pos)) if frames is None else frames
    c2w = np.tile(np.eye(4), (len(pos), 1, 1))
    for i in range(len(pos)):
        fwd = pos[min(i + 1, len(pos) - 1)] - pos[max(i - 1, 0)]
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        c2w[i, :3, :3] = np.stack([right, np.cross(fwd, right), fwd], axis=1)
        c2w[i, :3, 3] = pos[i]
    intr = np.tile([80.0, 80.0, 80.0, 45.0, 160.0, 90.0], (len(pos), 1))
    return FrameCameras(np.asarray(frames, np.int64), c2w, intr)


def _curve(n: int = 121) -> np.ndarray:
    """An S-curve of two 90-degree bends (radius 20 m) with uneven speed:
    slow in the bends, as a car drives."""
    s = np.cumsum(np.where(np.arange(n) % 40 < 20, 0.5, 1.0))
    s -= s[0]
    out = []
    for d in s:  # 20 m straight, a quarter circle left, 20 m straight, one right
        q = np.pi * 20 / 2
        if d < 20:
            out.append([d, 0.0])
        elif d < 20 + q:
            a = (d - 20) / 20
            out.append([20 + 20 * np.sin(a), 20 - 20 * np.cos(a)])
        elif d < 40 + q:
            out.append([40, 20 + d - 20 - q])
        else:
            a = min((d - 40 - q) / 20, np.pi / 2)
            out.append([40 + 20 - 20 * np.cos(a), 40 + 20 * np.sin(a)])
    return np.concatenate([np.array(out), np.zeros((n, 1))], axis=1), s


def test_segments_in_metres_follow_the_arc_of_a_curved_drive():
    from fpgs_flow.dynamic.segments import SegmentLayout

    pos, s = _curve()
    layout = SegmentLayout.build(_cameras(pos), unit="m", length=30.0, overlap=6.0, sequence=SEQ)
    total = layout.coord[-1]
    assert total == pytest.approx(s[-1], rel=1e-3)  # measured along the turns...
    assert total > 1.2 * np.linalg.norm(pos[-1] - pos[0])  # ...not from end to end
    n = layout.count
    assert n == int(np.ceil((total - 6) / 24))
    for k in range(n):
        lo, hi = layout.window(k)
        assert hi - lo <= 30.0 + 1e-9
        if k + 1 < n:
            assert hi - layout.window(k + 1)[0] == pytest.approx(6.0)  # exactly the overlap
    assert layout.window(0)[0] == 0 and layout.window(n - 1)[1] == pytest.approx(total)
    owner = layout.frame_owner
    assert len(owner) == len(pos) and set(owner) == set(range(n))  # every frame owned once
    for k in range(n):  # an owned frame is in its owner's window, at least half the overlap inside
        mine = layout.window_mask(k)
        assert mine[owner == k].all()
        lo, hi = layout.window(k)
        c = layout.coord[owner == k]
        assert (k == 0 or c.min() >= lo + 3 - 1e-9) and (k == n - 1 or c.max() < hi - 3 + 1e-9)
    # frames in two windows are those within the overlap; the rest in one
    in_windows = np.sum([layout.window_mask(k) for k in range(n)], axis=0)
    assert in_windows.min() == 1 and in_windows.max() == 2


def test_segments_in_frames_share_exactly_the_overlap():
    from fpgs_flow.dynamic.segments import SegmentLayout

    pos, _ = _curve(100)
    frames = np.arange(100) * 2 + 4  # frame indices with gaps: ordinals count, not ids
    layout = SegmentLayout.build(_cameras(pos, frames), unit="frames", length=30, overlap=8)
    n = layout.count
    assert n == 5  # ceil((100 - 8) / (30 - 8)) windows of 18 or 19 frames + 8
    windows = [layout.window_frames(k) for k in range(n)]
    assert all(len(w) <= 30 for w in windows)
    for a, b in itertools.pairwise(windows):
        assert len(np.intersect1d(a, b)) == 8
    assert np.array_equal(np.unique(np.concatenate(windows)), frames)
    assert np.bincount(layout.frame_owner).sum() == 100
    assert layout.ids == [f"s00{k}of005" for k in range(5)]
    one = SegmentLayout.build(_cameras(pos, frames), unit="frames", length=500, overlap=40)
    assert one.count == 1 and len(one.window_frames(0)) == 100


def test_segment_params_take_one_unit(tmp_path):
    from pydantic import ValidationError

    from stages.segment_drive import SegmentParams

    assert SegmentParams(length_m=200, overlap_m=30).unit() == ("m", 200.0, 30.0)
    assert SegmentParams(length_frames=300, overlap_frames=40).unit() == ("frames", 300.0, 40.0)
    assert SegmentParams().unit() == ("m", 200.0, 30.0)  # neither set: the default windows
    for bad in ({"length_m": 100, "overlap_frames": 3}, {"length_m": 50, "overlap_m": 50},
                {"overlap_m": 5}, {"length_frames": 10.5}):
        with pytest.raises(ValidationError):
            SegmentParams(**bad)


def _store(path, xyz, instance_ids):
    import torch

    from fpgs_flow.gaussians.tensors import GaussianTensors

    n = len(xyz)
    g = GaussianTensors(torch.tensor(xyz, dtype=torch.float32), torch.tensor([[1.0, 0, 0, 0]] * n),
                        torch.full((n, 3), -2.0), torch.zeros(n), torch.rand(n, 1, 3),
                        instance_ids=torch.tensor(instance_ids, dtype=torch.int64))
    return g.to_store(path)


def test_merge_keeps_each_static_gaussian_and_each_instance_once(tmp_path):
    from fpgs_flow.dynamic.boxes import BoxTracks, InstanceTrack
    from fpgs_flow.dynamic.segment_merge import merge_segment_stores
    from fpgs_flow.dynamic.segments import SegmentLayout
    from fpgs_flow.gaussians.store import GaussianStore

    pos, _ = _curve(80)
    layout = SegmentLayout.build(_cameras(pos), unit="m", length=40.0, overlap=10.0, sequence=SEQ)
    assert layout.count == 2
    # a car driving ahead of the camera from frame 10 to 70: boxed in every
    # frame (as datasets do), seen mostly from the frames of the second segment
    def box(i: int) -> np.ndarray:
        m = np.diag([4.0, 2.0, 1.5, 1.0])
        m[:3, 3] = pos[min(i + 12, 79)] + [0, 0, 0.2 if 40 <= i <= 70 else 500.0]  # out of view: far above
        return m

    frames = np.arange(0, 80)
    track = InstanceTrack(26001, 26, "car", frames, np.stack([box(i) for i in frames]))
    tracks = BoxTracks(SEQ, {26001: track}, {})
    owner = layout.instance_owner(track)
    assert owner == 1
    rng = np.random.default_rng(0)
    static = pos[rng.integers(0, 80, 400)] + rng.normal(0, 2.0, (400, 3))
    stores, boxes = {}, {}
    for k, sid in enumerate(layout.ids):
        mine = layout.points_in_window(static, k)  # each segment trains the points near its window
        assert layout.tracks_of(tracks, k).instance_ids == [26001]  # seen from both windows
        inst = rng.uniform(-0.5, 0.5, (50 + 10 * k, 3))
        stores[sid] = _store(tmp_path / sid, np.concatenate([static[mine], inst]),
                             [-1] * int(mine.sum()) + [26001] * len(inst)).path
        boxes[sid] = tracks
    merged, stats = merge_segment_stores(layout, stores, boxes, tmp_path / "merged")
    out = GaussianStore.open(tmp_path / "merged")
    data = out.read(["means", "instance_id", "block_id"])
    still = data["instance_id"] < 0
    got = np.unique(np.round(data["means"][still], 4), axis=0)
    assert still.sum() == len(static) == len(got)  # every static Gaussian once
    assert np.allclose(np.sort(got, axis=0), np.sort(np.round(static, 4).astype(np.float32), axis=0), atol=1e-3)
    assert int((~still).sum()) == 60  # the instance once, from its owner (segment 1: 60 Gaussians)
    assert set(data["block_id"][~still]) == {-1} and set(data["block_id"][still]) == {0, 1}
    assert merged.instance_ids == [26001] and stats["s001of002"]["instances"] == 1


@pytest.fixture(scope="module")
def segment_pipeline(tiny_drive, tmp_path_factory):
    """The tiny drive in three segments of 3 frames (1 shared), reconstructed
    with a few iterations, merged, indexed and rendered."""
    from fpgs_flow.engine.config import load_pipeline
    from fpgs_flow.engine.execute import run_pipeline

    tmp = tmp_path_factory.mktemp("segments")
    (tmp / "drive.yaml").write_text(f"name: d\nreader: kitti360\nroot: {tiny_drive}\nsequences: [{SEQ}]\ntest_every: 3\n")
    (tmp / "pipeline.yaml").write_text("""workspace: ws
dataset: drive.yaml
stages:
  - {name: ingest, uses: ingest, partition: sequence}
  - {name: segments, uses: segment_drive, partition: sequence, inputs: {manifest: ingest.manifest},
     params: {length_frames: 3, overlap_frames: 1}}
  - name: recon
    uses: reconstruct_4d
    partition: sequence_segment
    inputs: {manifest: ingest.manifest, segments: segments}
    params: {iterations: 6, sh_degree: 0, densify_from: 1000, random_points_per_box: 60, checkpoint_every: 0}
  - name: merged
    uses: merge_segments
    partition: sequence
    inputs: {segments: segments, stores: recon.store, boxes: recon, manifest: ingest.manifest}
  - {name: index, uses: index_scene, partition: sequence, inputs: {store: merged.store}}
  - name: frames
    uses: render_frames
    partition: sequence
    inputs: {store: index.store, boxes: merged, manifest: ingest.manifest}
    params: {frames: all, video: false}
scheduler: {workers: 0, retries: 0}
""")
    result = run_pipeline(load_pipeline(tmp / "pipeline.yaml"))
    return tmp, result


def test_a_segmented_drive_reconstructs_merges_and_renders(segment_pipeline):
    from fpgs_flow.gaussians.spatial import INDEX_ATTR
    from fpgs_flow.gaussians.store import GaussianStore

    tmp, result = segment_pipeline
    assert result.ok, result.errors
    recon = sorted(k for k in result.statuses if k.startswith("recon["))
    assert recon == [f"recon[segment=s00{k}of003,sequence={SEQ}]" for k in range(3)]
    art = tmp / "ws" / "artifacts"
    seg = json.loads(next(art.glob("segments/*/*/segments.json")).read_text())
    assert [len(s["frames"]) for s in seg["segments"]] == [3, 2, 3]  # 6 frames: [0,3) [2,4) [3,6)... by ordinal
    assert sum(len(s["owned_frames"]) for s in seg["segments"]) == 6
    merged = next(art.glob("merged/*/*"))
    stats = json.loads((merged / "merge.json").read_text())
    boxes = json.loads((merged / "boxes.json").read_text())
    ids = [i["instance_id"] for i in boxes["instances"]]
    assert len(ids) == len(set(ids)) == sum(s["instances"] for s in stats.values()) > 0  # each car once
    store = GaussianStore.open(merged / "store")
    inst = store.read(["instance_id"])["instance_id"]
    assert set(np.unique(inst[inst >= 0])) == set(ids)
    metrics = json.loads((merged / "metrics.json").read_text())
    assert metrics["n_test_views"] > 0 and np.isfinite(metrics["psnr_test"])
    indexed = GaussianStore.open(next(art.glob("index/*/*")) / "store")
    assert indexed.n == store.n and INDEX_ATTR in indexed.attrs
    pngs = sorted(next(art.glob("frames/*/*")).glob("frames/*.png"))
    assert len(pngs) == 6


PER_SEQUENCE_PLUGIN = '''
from fpgs_flow.engine import StageContext, stage


@stage("t_cut", version="1", outputs=["n.txt"], partitioning="sequence", publishes=["segment"])
def t_cut(ctx: StageContext) -> None:
    n = {"a": 2, "b": 3}[ctx.partition["sequence"]]
    ctx.output("n.txt").write_text(str(n))
    ctx.publish_partitions("segment", [f"s{i:03d}of{n:03d}" for i in range(n)])


@stage("t_piece", version="1", inputs=["cut"], outputs=["p.txt"], partitioning="sequence_segment")
def t_piece(ctx: StageContext) -> None:
    ctx.output("p.txt").write_text(ctx.partition["segment"])
'''


def test_a_sequence_gets_only_the_segments_it_published(tmp_path):
    """Published values are per publishing task: sequence a's two segments
    are not crossed with b's three."""
    from fpgs_flow.engine.config import load_pipeline
    from fpgs_flow.engine.execute import run_pipeline

    (tmp_path / "cut_stages.py").write_text(PER_SEQUENCE_PLUGIN)
    (tmp_path / "data.yaml").write_text("name: two\nreader: colmap\nroot: .\nsequences: [a, b]\n")
    (tmp_path / "pipeline.yaml").write_text("""workspace: ws
dataset: data.yaml
plugins: [cut_stages]
stages:
  - {name: cut, uses: t_cut, partition: sequence}
  - {name: piece, uses: t_piece, partition: sequence_segment, inputs: {cut: cut}}
scheduler: {workers: 0, retries: 0}
""")
    result = run_pipeline(load_pipeline(tmp_path / "pipeline.yaml"))
    assert result.ok, result.errors
    pieces = sorted(k for k in result.statuses if k.startswith("piece["))
    assert pieces == ["piece[segment=s000of002,sequence=a]", "piece[segment=s000of003,sequence=b]",
                      "piece[segment=s001of002,sequence=a]", "piece[segment=s001of003,sequence=b]",
                      "piece[segment=s002of003,sequence=b]"]


def test_far_points_go_to_the_segment_that_sees_them_most():
    """The sky ahead of a straight drive is nearest to its last frame but is
    drawn mostly by the frames before: with far_m it goes to those."""
    from fpgs_flow.dynamic.segments import SegmentLayout

    pos = np.stack([np.arange(60) * 1.0, np.zeros(60), np.zeros(60)], axis=1)
    layout = SegmentLayout.build(_cameras(pos), unit="m", length=25.0, overlap=5.0)
    assert layout.count == 3
    # beside the road past its end, seen only from the first 40 m; by the road at 20 m
    sky = np.array([[70.0, 30.0, 0.0], [20.0, 3.0, 0.0]])
    assert layout.owner_of_points(sky).tolist() == [2, layout.frame_owner[20]]
    owner = layout.owner_of_points(sky, far_m=10.0)
    assert owner[1] == layout.frame_owner[20]  # near points keep the nearest-frame rule
    counts = layout.cameras.view_counts(sky[:1], layout.owner_of_frames(layout.cameras.frame), 3)[0]
    assert counts[2] < counts[0] and owner[0] == int(np.argmax(counts)) == 0
