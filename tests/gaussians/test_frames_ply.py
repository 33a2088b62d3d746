"""Per-frame .ply sequences of a 4D scene (issue 21, item 5): render_frames
with ``ply_frames: true`` writes frames_ply/frame_000000.ply... with the
same rows in every file and the instances on their boxes at each frame."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

SEQ = "2013_05_28_drive_0000_sync"


@pytest.fixture(scope="module")
def scene(tiny_drive, tmp_path_factory):
    """The tiny drive's manifest, a store of static + two instances' Gaussians
    (SH degree 1) and boxes where instance 26010 exists only at frames 2..3."""
    from fpgs_flow.data.ingest import ingest_sequences
    from fpgs_flow.data.manifest import load_manifest
    from fpgs_flow.dynamic.boxes import BoxTracks, InstanceTrack
    from fpgs_flow.dynamic.scene import build_dynamic_init

    root = tmp_path_factory.mktemp("frames_ply")
    ingest_sequences(tiny_drive, [SEQ], root / "manifest")
    m = load_manifest(root / "manifest")
    full = BoxTracks.from_objects(m.objects, SEQ, m.frames)
    short = full.tracks[26010]
    keep = short.frames <= 3
    tracks = BoxTracks(SEQ, {26009: full.tracks[26009],
                             26010: InstanceTrack(26010, short.semantic_id, short.label, short.frames[keep],
                                                  short.obj_to_world[keep])}, full.frame_times)
    tracks.save(root / "boxes.json")
    xyz = np.random.default_rng(0).uniform(-1, 1, (60, 3)) + np.array([0, 0, 50.0])
    g, _ = build_dynamic_init(xyz, np.full((60, 3), 128, np.uint8), tracks, sh_degree=1, n_random=50)
    g.sh[:, 1:, :] = 0.05  # non-zero f_rest: their layout must survive too
    g.to_store(root / "store")
    return root, tracks, g


def _run(params, root, out):
    from fpgs_flow.engine import StageContext
    from stages.render_frames import render_frames

    out.mkdir()
    ctx = StageContext(stage_name="frames", params=params, out_dir=out, partition={"sequence": SEQ},
                       inputs={"store": root / "store", "boxes": root / "boxes.json", "manifest": root / "manifest"})
    getattr(render_frames, "fn", render_frames)(ctx)
    return ctx


def _header(path) -> list[str]:
    with open(path, "rb") as f:
        head = f.read(4096).split(b"end_header")[0].decode("ascii")
    return head.splitlines()


def test_a_numbered_ply_per_frame_with_instances_on_their_boxes(scene, tmp_path):
    from fpgs_flow.dynamic.ply_frames import HIDDEN_OPACITY_LOGIT
    from fpgs_flow.gaussians.ply import import_ply
    from stages.render_frames import RenderFramesParams

    root, tracks, g = scene
    frames = [2.0, 3.0, 4.0, 5.0, 6.0]
    ctx = _run(RenderFramesParams(frames="2:6", video=False, ply_frames=True), root, tmp_path / "out")
    files = sorted((tmp_path / "out" / "frames_ply").iterdir())
    assert [f.name for f in files] == [f"frame_{i:06d}.ply" for i in range(5)]  # 0-based, consecutive
    assert all(re.fullmatch(r"frame_\d{6}\.ply", f.name) for f in files)
    assert len({tuple(_header(f)) for f in files}) == 1  # same vertex layout (and count) in every file
    info = json.loads((tmp_path / "out" / "frames" / "_info.json").read_text())
    assert info["ply_frames"] == {f.name: fr for f, fr in zip(files, frames)}
    assert ctx._extra_meta["ply_frames"] == 5

    ids = g.instance_ids.numpy()
    local = g.means.numpy().astype(np.float64)
    static = ids < 0
    for i, (f, fr) in enumerate(zip(files, frames)):
        back = import_ply(f, tmp_path / f"back{i}").read()
        assert back["means"].shape[0] == g.n and back["sh_rest"].shape[1] == 3
        assert np.array_equal(back["means"][static], g.means.numpy()[static])  # static rows unchanged
        assert np.array_equal(back["sh_dc"], g.sh[:, 0, :].numpy())
        for inst in (26009, 26010):
            rows = ids == inst
            box = tracks.tracks[inst].box_at(min(fr, tracks.tracks[inst].span[1]))
            want = local[rows] @ box[:3, :3].T + box[:3, 3]
            assert np.allclose(back["means"][rows], want, atol=1e-4), (inst, fr)
        # 26010 exists at frames 2 and 3 only: kept in place, but transparent
        gone = ids == 26010
        assert np.all(back["opacity_logits"][gone] == HIDDEN_OPACITY_LOGIT) == (fr > 3)
        assert np.array_equal(back["opacity_logits"][~gone], g.opacity_logits.numpy()[~gone])
    moved = ids == 26009
    first, last = (import_ply(files[k], tmp_path / f"fl{k}").read()["means"][moved] for k in (0, 4))
    assert np.linalg.norm(first - last, axis=1).min() > 0.5  # the car moved between the first and last file


def test_off_by_default_and_the_key_is_unchanged(scene, tmp_path):
    from stages.render_frames import RenderFramesParams

    root, _, g = scene
    ctx = _run(RenderFramesParams(frames="2:3", video=False), root, tmp_path / "out")
    assert list((tmp_path / "out" / "frames_ply").iterdir()) == []
    assert "ply_frames" not in ctx._extra_meta
    assert "ply_frames" not in json.loads((tmp_path / "out" / "frames" / "_info.json").read_text())
    # the params as they are hashed into the key: the same as before the option existed
    assert "ply_frames" not in RenderFramesParams().model_dump(mode="json")
    assert RenderFramesParams(ply_frames=True).model_dump(mode="json")["ply_frames"] is True
    assert RenderFramesParams.model_validate(RenderFramesParams().model_dump()).ply_frames is False
    with pytest.raises(ValueError):
        RenderFramesParams(ply_frames=1)


def test_tensor_writer_writes_the_bytes_export_ply_writes(scene, tmp_path):
    from fpgs_flow.gaussians.ply import export_ply, write_tensors_ply

    _, _, g = scene
    write_tensors_ply(g, tmp_path / "direct.ply", rows=37)  # several chunks
    export_ply(g.to_store(tmp_path / "store"), tmp_path / "via_store.ply")
    assert (tmp_path / "direct.ply").read_bytes() == (tmp_path / "via_store.ply").read_bytes()
