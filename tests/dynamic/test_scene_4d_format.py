"""The 4D scene format (an INRIA .ply with an int ``instance_id``, instances
in their box's unit cube, tracks from the dataset's 3D boxes): the store
round-trips through it, ``import_scene`` stands in for ``reconstruct_4d``
in a pipeline, unknown instance ids are a one-line error, and the drive's
surfel stand-in puts every car's Gaussians in its box. Tiny drive."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

SEQ = "2013_05_28_drive_0000_sync"


@pytest.fixture(scope="module")
def drive_manifest(tiny_drive, tmp_path_factory):
    from fpgs_flow.data.ingest import ingest_sequences

    out = tmp_path_factory.mktemp("scene4d") / "manifest"
    ingest_sequences(tiny_drive, [SEQ], out, test_every=8)
    return out


@pytest.fixture(scope="module")
def standin(drive_manifest, tmp_path_factory):
    """The tiny drive's surfel stand-in (.ply) and its placed Gaussians."""
    from fpgs_flow.data.manifest import load_manifest
    from fpgs_flow.samples.drive_surfels import drive_surfels, write_drive_surfels

    ply = tmp_path_factory.mktemp("standin") / "drive_4d.ply"
    m = load_manifest(drive_manifest)
    facts = write_drive_surfels(m, ply, max_views=2)
    assert facts["instances"] == 2 and facts["instance_gaussians"] > 0
    return ply, drive_surfels(m, max_views=2)


def _random_4d_store(path: Path):
    import torch

    from fpgs_flow.gaussians.tensors import GaussianTensors

    gen = torch.Generator().manual_seed(0)
    n = 3000
    ids = torch.full((n,), -1, dtype=torch.int64)
    ids[1000:1800], ids[2500:] = 26009, 26010  # instance rows need not be contiguous
    g = GaussianTensors(torch.randn(n, 3, generator=gen), torch.randn(n, 4, generator=gen),
                        torch.randn(n, 3, generator=gen) - 3, torch.randn(n, generator=gen),
                        torch.randn(n, 4, 3, generator=gen), instance_ids=ids)
    return g.to_store(path)


def test_store_round_trips_through_the_4d_ply(tmp_path):
    from typer.testing import CliRunner

    from fpgs_flow.cli.app import app
    from fpgs_flow.dynamic.scene_ply import export_scene_ply, store_instance_ids
    from fpgs_flow.gaussians.importers import import_scene
    from fpgs_flow.gaussians.ply import export_ply, write_tensors_ply
    from fpgs_flow.gaussians.tensors import GaussianTensors

    store = _random_4d_store(tmp_path / "store")
    export_scene_ply(store, tmp_path / "scene.ply")
    result = import_scene(tmp_path / "scene.ply", tmp_path / "back")
    assert result.instance_ids == [26009, 26010] == store_instance_ids(result.store)
    fields = ["means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest", "instance_id"]
    a, b = store.read(fields), result.store.read(fields)
    for f in fields:
        assert np.array_equal(a[f], b[f]), f  # bit for bit
    # the tensors writer gives the same bytes; a static export keeps the plain layout
    write_tensors_ply(GaussianTensors.from_store(store), tmp_path / "t.ply", instance_ids=True)
    assert (tmp_path / "t.ply").read_bytes() == (tmp_path / "scene.ply").read_bytes()
    export_ply(store, tmp_path / "static.ply")
    assert b"instance_id" not in (tmp_path / "static.ply").read_bytes()[:2000]
    assert import_scene(tmp_path / "static.ply", tmp_path / "s").instance_ids is None
    # the CLI writes a 4D store in the 4D format unasked, and reads it back
    r = CliRunner().invoke(app, ["export", str(tmp_path / "store"), "--ply", str(tmp_path / "cli.ply")])
    assert r.exit_code == 0 and "4D: instance_id, 2 instances" in r.output, r.output
    assert (tmp_path / "cli.ply").read_bytes() == (tmp_path / "scene.ply").read_bytes()
    r = CliRunner().invoke(app, ["import-ply", str(tmp_path / "cli.ply"), "--out", str(tmp_path / "cli_store")])
    assert r.exit_code == 0 and "4D: 2 instances" in r.output, r.output
    # a float instance_id is no instance id
    body = (tmp_path / "scene.ply").read_bytes().replace(b"property int instance_id", b"property float instance_id")
    (tmp_path / "float.ply").write_bytes(body)
    with pytest.raises(ValueError, match=r"float.ply: property instance_id is float32, not an integer"):
        import_scene(tmp_path / "float.ply", tmp_path / "f")


def test_an_empty_box_set_hides_every_instance():
    """A frame at which no box is annotated hides the instances (they used
    to be drawn at their unit cubes, by the world origin)."""
    import torch

    from fpgs_flow.gaussians.render import apply_instance_transforms
    from fpgs_flow.gaussians.tensors import GaussianTensors

    g = GaussianTensors(torch.zeros(4, 3), torch.tensor([[1.0, 0, 0, 0]] * 4), torch.zeros(4, 3), torch.zeros(4),
                        torch.zeros(4, 1, 3), instance_ids=torch.tensor([-1, -1, 7, 7]))
    means, _, _ = apply_instance_transforms(g, {})
    assert torch.isnan(means[2:]).all() and not torch.isnan(means[:2]).any()
    assert not torch.isnan(apply_instance_transforms(g, None)[0]).any()  # None: nothing moved or hidden


PIPELINE = """workspace: ws
dataset: drive.yaml
stages:
  - {name: ingest, uses: ingest, partition: sequence}
  - name: scene
    uses: import_scene
    partition: sequence
    inputs: {manifest: ingest.manifest}
  - name: frames
    uses: render_frames
    partition: sequence
    inputs: {store: scene.store, boxes: scene, manifest: ingest.manifest}
    params: {frames: "4:5", video: false}
"""


def test_import_scene_stands_in_for_reconstruct_4d(tiny_drive, standin, tmp_path):
    """ingest -> import_scene -> render_frames: the imported store keeps the
    instance ids, boxes.json holds the dataset's tracks, frames render with
    the cars placed."""
    import json

    import cv2

    from fpgs_flow.dynamic.boxes import BoxTracks
    from fpgs_flow.engine.config import load_pipeline
    from fpgs_flow.engine.execute import run_pipeline
    from fpgs_flow.gaussians.store import GaussianStore

    ply, placed = standin
    (tmp_path / "drive.yaml").write_text(f"name: d\nreader: kitti360\nroot: {tiny_drive}\nsequences: [{SEQ}]\n"
                                         f"test_every: 8\nscene: {{ply: {ply}}}\n")
    (tmp_path / "pipeline.yaml").write_text(PIPELINE)
    res = run_pipeline(load_pipeline(tmp_path / "pipeline.yaml"))
    assert res.ok, res.errors
    art = tmp_path / "ws" / "artifacts"
    scene = next(p for p in (art / "scene" / f"sequence={SEQ}").iterdir() if not p.name.startswith("."))
    ids = GaussianStore.open(scene / "store").read(["instance_id"])["instance_id"]
    assert np.array_equal(ids, placed.instance_ids.numpy())
    assert sorted(BoxTracks.load(scene / "boxes.json").tracks) == [26009, 26010]
    reg = json.loads((scene / "registration.json").read_text())
    assert reg["instances"] == [26009, 26010] and reg["registration"]["ok"]
    frames = next(p for p in (art / "frames" / f"sequence={SEQ}").iterdir() if not p.name.startswith("."))
    pngs = sorted((frames / "frames").glob("frame_*.png"))
    assert [p.name for p in pngs] == ["frame_000004.png", "frame_000005.png"]
    img = cv2.imread(str(pngs[0]))
    assert img.shape[:2] == (48, 176) and img.mean() > 40  # the scene, not a black frame


def test_unknown_instance_ids_are_a_one_line_error(drive_manifest, standin, tmp_path):
    from dataclasses import replace

    import torch

    from fpgs_flow.engine import StageContext, StageError
    from fpgs_flow.gaussians.ply import write_tensors_ply
    from stages.import_scene import ImportSceneParams, import_scene

    _, placed = standin
    ids = placed.instance_ids.clone()
    ids[ids == 26010] = 4242
    ids[-1] = 77
    write_tensors_ply(replace(placed, instance_ids=ids), tmp_path / "other.ply", instance_ids=True)
    out = tmp_path / "out"
    out.mkdir()
    ctx = StageContext(stage_name="scene", params=ImportSceneParams(registration_views=0),
                       inputs={"manifest": drive_manifest}, out_dir=out, partition={"sequence": SEQ},
                       dataset={"scene": {"ply": str(tmp_path / "other.ply")}})
    with pytest.raises(StageError) as err:
        getattr(import_scene, "fn", import_scene)(ctx)
    msg = str(err.value)
    assert "\n" not in msg and "other.ply: instance ids 77, 4242 have no track" in msg and "26010" in msg
    assert torch.equal(placed.instance_ids, standin[1].instance_ids)  # the fixture's ids untouched


def test_standin_cars_lie_in_their_boxes_and_cover_their_pixels(drive_manifest, standin):
    import cv2
    import torch

    from fpgs_flow.data.manifest import load_manifest
    from fpgs_flow.dynamic.boxes import BoxTracks
    from fpgs_flow.dynamic.metrics import box_mask
    from fpgs_flow.gaussians.camera import Camera
    from fpgs_flow.gaussians.render import render

    _, g = standin
    m = load_manifest(drive_manifest)
    tracks = BoxTracks.from_objects(m.objects, SEQ, m.frames)
    ids = g.instance_ids
    for inst in tracks.instance_ids:
        mine = ids == inst
        assert int(mine.sum()) > 50
        assert float(g.means[mine].abs().max()) <= 0.5 + 1e-6  # in the box's unit cube
        assert float(g.log_scales[mine].exp().max()) < 0.5  # no disc as large as the box
    row = next(r for r in m.frame_rows("train") if r["camera"] == "00" and r["frame_index"] == 5)
    cam = Camera.from_row(row)
    tf = tracks.transforms_at(5.0)
    onehot = torch.stack([(ids == i).float() for i in tracks.instance_ids], 1)
    with torch.no_grad():
        weight = render(g, cam, features=onehot, instance_transforms=tf).features.sum(-1).numpy()
    inst_map = cv2.imread(str(m.root / row["semantic_path"].replace("/semantic/", "/instance/")), cv2.IMREAD_UNCHANGED)
    cars = np.isin(inst_map, tracks.instance_ids)
    assert cars.sum() > 20 and (weight[cars] > 0.5).mean() > 0.9  # the cars' pixels are drawn by their Gaussians
    inside = cv2.dilate(box_mask(cam, tf).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert weight[inside].sum() / weight.sum() > 0.97  # and (their splats' tails aside) nothing outside their boxes


def test_synth_surfels_of_a_drive_writes_the_4d_ply_and_scores_it(tiny_drive, tmp_path):
    from typer.testing import CliRunner

    from fpgs_flow.cli.app import app
    from fpgs_flow.gaussians.importers import import_scene

    out = tmp_path / "drive_4d.ply"
    r = CliRunner().invoke(app, ["synth", "surfels", "--dataset", str(tiny_drive), "--out", str(out),
                                 "--max-views", "2", "--psnr"])
    assert r.exit_code == 0, r.output
    assert "on 2 moving cars in their box frames" in r.output and "inside the moving boxes" in r.output
    assert import_scene(out, tmp_path / "store").instance_ids == [26009, 26010]
    r = CliRunner().invoke(app, ["synth", "surfels", "--dataset", str(tiny_drive), "--out", str(tmp_path / "x.ply"),
                                 "--gaussians", "1000"])
    assert r.exit_code != 0 and "--max-views" in r.output and not (tmp_path / "x.ply").exists()


def test_synth_surfels_of_part_of_a_drive_places_only_those_frames(tiny_drive, tmp_path):
    """``--frames START:END``: the stand-in of part of a drive (as a manifest's
    ``frames:`` cuts it), so a shorter drive gets a smaller scene."""
    from typer.testing import CliRunner

    import re

    from fpgs_flow.cli.app import app

    counts = {}
    for name, extra in (("all", []), ("part", ["--frames", "3:5"])):
        out = tmp_path / f"{name}.ply"
        r = CliRunner().invoke(app, ["synth", "surfels", "--dataset", str(tiny_drive), "--out", str(out),
                                     "--max-views", "2", *extra])
        assert r.exit_code == 0, r.output
        counts[name] = int(re.search(r": (\d+) surfels", r.output).group(1))
    assert 0 < counts["part"] < counts["all"]
    city = tmp_path / "city"
    city.mkdir()
    r = CliRunner().invoke(app, ["synth", "surfels", "--dataset", str(city), "--out", str(tmp_path / "c.ply"),
                                 "--gaussians", "10", "--frames", "0:2"])
    assert r.exit_code != 0 and "--frames" in r.output
