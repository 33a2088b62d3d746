"""Seams after stylisation (issue 34 item 4): the warp-error ratio of frame
pairs that straddle a segment boundary against pairs inside one segment.
One stylisation of the merged drive keeps it near 1; a stylisation per
segment (each segment's own content statistics, each frame drawn from its
owner's colours) must be caught."""

from __future__ import annotations

import numpy as np
import pytest

SEQ = "2013_05_28_drive_0000_sync"


@pytest.fixture(scope="module")
def drive(tiny_drive, tmp_path_factory):
    """The tiny drive (6 frames x 2 cameras) trained 100 iterations, in
    three segments of 3 frames sharing 1, and its original renders."""
    import torch

    from fpgs_flow.data.ingest import ingest_sequences
    from fpgs_flow.data.manifest import load_manifest
    from fpgs_flow.dynamic.boxes import BoxTracks
    from fpgs_flow.dynamic.scene import build_dynamic_init, load_dynamic_points
    from fpgs_flow.dynamic.seams import render_drive_frames
    from fpgs_flow.dynamic.segments import FrameCameras, SegmentLayout
    from fpgs_flow.dynamic.train import train_4d
    from fpgs_flow.recon.trainer import TrainConfig
    from fpgs_flow.recon.views import load_points, load_views, scene_extent

    man = tmp_path_factory.mktemp("seams") / "manifest"
    ingest_sequences(tiny_drive, [SEQ], man)
    m = load_manifest(man)
    rows = m.frame_rows()
    tracks = BoxTracks.from_objects(m.objects, SEQ, m.frames)
    xyz, rgb = load_points(man, SEQ)
    init, _ = build_dynamic_init(xyz, rgb, tracks, sh_degree=0, seed=0, dynamic_points=load_dynamic_points(man, SEQ))
    views = load_views(man, None, SEQ)
    torch.manual_seed(0)
    cfg = TrainConfig(iterations=100, sh_degree=0, densify_from=1000, checkpoint_every=0, opacity_reset_every=100_000)
    res, tracks, _ = train_4d(views, init, tracks, cfg, scene_extent([v.camera for v in views])[1])
    layout = SegmentLayout.build(FrameCameras.from_rows(rows), unit="frames", length=3, overlap=1, sequence=SEQ)
    return res.gaussians, tracks, layout, render_drive_frames(res.gaussians, tracks, rows)


def _adain_rgb(rgb: np.ndarray, stats: np.ndarray, shift: float = 0.0) -> np.ndarray:
    """A stand-in stylisation in colour space: the colours normalised by the
    mean and std of ``stats`` (the content statistics), then given a warm
    palette's (its mean moved by ``shift``)."""
    mu, sd = stats.mean(0), stats.std(0) + 1e-6
    return np.clip((rgb - mu) / sd * np.array([0.12, 0.08, 0.05]) + np.array([0.7, 0.45, 0.3]) + shift, 0, 1)


def _with_colours(g, rgb: np.ndarray):
    import torch

    from fpgs_flow.gaussians.tensors import GaussianTensors
    from fpgs_flow.style.dense import rgb_to_dc

    sh = g.sh.clone()
    sh[:, 0] = rgb_to_dc(torch.as_tensor(rgb, dtype=torch.float32))
    return GaussianTensors(g.means, g.quats, g.log_scales, g.opacity_logits, sh, instance_ids=g.instance_ids)


def test_one_stylisation_has_no_seam_and_one_per_segment_is_caught(drive):
    from fpgs_flow.dynamic.seams import SEAM_LIMIT, consecutive_pairs, pair_warp_errors, render_frames_rgb, seam_summary
    from fpgs_flow.dynamic.seams import segment_members
    from fpgs_flow.style.dense import dc_to_rgb

    g, tracks, layout, frames = drive
    assert layout.count == 3 and len(frames) == 12  # 6 frames x cameras 00, 01
    rgb = dc_to_rgb(g.sh[:, 0]).numpy()
    one = _with_colours(g, _adain_rgb(rgb, rgb))  # one stylisation: the whole drive's statistics
    members = segment_members(layout, g.means.numpy(), g.instance_ids.numpy(), tracks)
    assert all(m.any() for m in members) and np.logical_or.reduce(members).all()
    # a stylisation per segment: each segment's own content statistics and its
    # own style code (a palette 0.04 apart, as a per-segment clustering of the
    # references would give), each frame drawn from its owner's colours
    own = [_with_colours(g, _adain_rgb(rgb, rgb[m], 0.04 * (k - 1))) for k, m in enumerate(members)]
    owner = dict(zip(layout.frames.tolist(), layout.frame_owner.tolist()))
    images = {"original": [d.render.rgb for d in frames],
              "one": render_frames_rgb(frames, tracks, lambda d: one),
              "per_segment": render_frames_rgb(frames, tracks, lambda d: own[owner[d.frame]]),
              # the 2D baseline: each frame stylised with its own pixels' statistics
              "2d": [_adain_rgb(d.render.rgb.reshape(-1, 3), d.render.rgb.reshape(-1, 3)[d.render.alpha.reshape(-1) > 0.5])
                     .reshape(d.render.rgb.shape) for d in frames]}
    pairs = consecutive_pairs(frames, layout)
    assert sum(s for *_, s in pairs) == 4 and len(pairs) == 10  # two boundaries x two cameras, per camera 5 pairs
    errors = pair_warp_errors(frames, pairs, images)
    assert all(p.valid_fraction > 0.3 for p in errors)
    consistent = seam_summary(errors, "one", "2d", reference="original")
    per_segment = seam_summary(errors, "per_segment", "2d")
    assert consistent["straddling"]["pairs"] == 4 and consistent["inside_segments"]["pairs"] == 6
    assert np.isfinite(consistent["seam_ratio"]) and consistent["met"], consistent
    # a per-segment stylisation changes the colours at the boundary: caught
    assert per_segment["seam_ratio"] > SEAM_LIMIT and not per_segment["met"], per_segment
    assert per_segment["seam_ratio"] > 2 * consistent["seam_ratio"]
    # inside a segment both draw one set of colours: errors of the same size there
    assert per_segment["inside_segments"]["warp_3d"] == pytest.approx(consistent["inside_segments"]["warp_3d"], rel=0.5)
    boxes = consistent["boxes"]["all"]  # the cars: pairs with >= 20 valid pixels in the moving boxes
    assert boxes["pairs"] > 0 and boxes["box_pixels"] >= 20 * boxes["pairs"] and np.isfinite(boxes["warp_3d"])


def test_the_2d_baseline_stylises_each_frame_on_its_own(drive):
    from support.style_models import random_dictionary, random_nets

    from fpgs_flow.dynamic.seams import stylise_frames_2d
    from fpgs_flow.style.options import StylizeOptions

    frames = drive[3][:2]
    out = stylise_frames_2d(frames, random_dictionary(1), random_nets(0), StylizeOptions(semantic=False))
    assert [o.shape for o in out] == [d.render.rgb.shape for d in frames]
    assert all(np.isfinite(o).all() and o.min() >= 0 and o.max() <= 1 for o in out)


@pytest.mark.parametrize("name", ["pipeline_drive_segments.yaml", "benchmarks/seams_style.yaml"])
def test_a_segmented_drive_has_one_semantic_field_and_one_stylisation(name):
    """By construction: the semantic field (features, autoencoder, lift, scene
    cache) is per sequence, not per segment, and each style stylises the
    lifted merged drive store once."""
    from pathlib import Path

    import yaml

    stages = {s["name"]: s for s in yaml.safe_load((Path(__file__).parents[2] / name).read_text())["stages"]}
    assert stages["reconstruct" if "reconstruct" in stages else "recon"]["partition"] == "sequence_segment"
    for s in ("features", "autoencoder", "lift", "scene_cache"):
        assert stages[s]["partition"] == "sequence", (name, s)
    merge = next(n for n, s in stages.items() if s["uses"] == "merge_segments")
    index = next(n for n, s in stages.items() if s["uses"] == "index_scene")
    assert stages[index]["inputs"]["store"] == f"{merge}.store"
    assert stages["lift"]["inputs"]["gaussians"] == f"{index}.store"
    assert stages["stylize"]["partition"] == "sequence_style" and stages["stylize"]["inputs"]["store"] == "lift.store"
