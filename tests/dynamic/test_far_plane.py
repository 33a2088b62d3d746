"""The far limit of frame renders (issue 34: a drive frame read from an
indexed store must not read the whole drive ahead): read_view's far plane,
the renderer's far cull on the whole-store path, instances tested where
their box places them, the stage knob left out of keys while unset, and bad
values as one-line errors naming it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fpgs_flow.gaussians.camera import Camera
from fpgs_flow.gaussians.far import beyond_far, check_far, far_hidden
from fpgs_flow.gaussians.render import render
from fpgs_flow.gaussians.spatial import SIGMAS, sort_spatially
from fpgs_flow.gaussians.store import GaussianStore
from fpgs_flow.gaussians.tensors import GaussianTensors
from fpgs_flow.gaussians.visible import read_view, view_source

SEQ = "2013_05_28_drive_0000_sync"


def _street(path, n=6000, seed=1) -> GaussianStore:
    """A street 2..120 m ahead of a camera at the origin looking along +z
    (OpenCV axes), sorted and indexed in blocks of 128 rows."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(2, 120, n)
    means = np.stack([rng.uniform(-0.4, 0.4, n) * z, rng.uniform(-0.1, 0.1, n) * z, z], 1).astype(np.float32)
    s = GaussianStore.create(path / "raw", n, sh_degree=0, chunk_rows=512)
    s.write_rows(0, {
        "means": means,
        "log_scales": np.log(rng.uniform(0.02, 0.15, (n, 3)) * (1 + z[:, None] / 40)).astype(np.float32),
        "quats": np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
        "opacity_logits": rng.normal(-0.5, 1.0, n).astype(np.float32),
        "sh_dc": rng.normal(size=(n, 3)).astype(np.float32),
        "block_id": np.zeros(n, np.int32),
    })
    return sort_spatially(s, path / "indexed", chunk_rows=128)


def _camera() -> Camera:
    return Camera(width=96, height=64, fx=60.0, fy=60.0, cx=48.0, cy=32.0)


def _image(g: GaussianTensors, cam: Camera, **kw) -> np.ndarray:
    with torch.no_grad():
        return render(g, cam, backend="cpu", **kw).rgb.clamp(0, 1).numpy()


def test_no_far_is_bit_identical_and_a_far_beyond_the_scene_too(tmp_path):
    store, cam = _street(tmp_path), _camera()
    a, b = read_view(store, cam), read_view(store, cam, far=None)
    assert np.array_equal(a.rows, b.rows) and a.bytes_read == b.bytes_read
    g = GaussianTensors.from_store(store)
    base = _image(g, cam)
    assert np.array_equal(base, _image(g, cam, far=None))
    assert np.array_equal(base, _image(g, cam, far=1000.0))  # nothing beyond: nothing hidden, same tensors
    assert far_hidden(g, cam, 1000.0) is g


def test_rows_beyond_far_are_absent_and_the_rest_are_read(tmp_path):
    store, cam = _street(tmp_path), _camera()
    data = store.read(["means", "log_scales"])
    beyond = beyond_far(data["means"], data["log_scales"], cam, 40.0)
    assert 0.3 < beyond.mean() < 0.9
    near_side = data["means"][:, 2] - SIGMAS * np.exp(data["log_scales"].max(1))
    assert np.array_equal(beyond, near_side > 40.0)  # the sphere's near side, not the centre
    full, cut = read_view(store, cam), read_view(store, cam, far=40.0)
    assert not np.any(beyond[cut.rows])
    assert np.array_equal(cut.rows, full.rows[~beyond[full.rows]])  # only those beyond are dropped
    # whole blocks beyond are not read at all
    blocks = read_view(store, cam, far=40.0, per_gaussian=False)
    assert blocks.bytes_read < 0.75 * read_view(store, cam, per_gaussian=False).bytes_read
    assert set(cut.rows) <= set(blocks.rows)


def test_the_indexed_and_the_whole_store_paths_give_the_same_image(tmp_path):
    store, cam = _street(tmp_path), _camera()
    g = GaussianTensors.from_store(store)
    whole = _image(g, cam, far=40.0)
    indexed = _image(view_source(store, far=40.0)(cam), cam, far=40.0)
    per_gaussian = _image(read_view(store, cam, far=40.0).gaussians, cam, far=40.0)
    # the same store in the same row order: the same Gaussians drawn in the same order, so the same floats
    assert np.array_equal(whole, indexed) and np.array_equal(whole, per_gaussian)
    assert np.abs(whole - _image(g, cam)).max() > 0.05  # the far plane did change the image


def test_an_instance_is_tested_where_its_box_places_it():
    n = 4
    g = GaussianTensors.from_arrays({
        "means": np.zeros((n, 3), np.float32), "log_scales": np.full((n, 3), np.log(0.1), np.float32),
        "quats": np.tile(np.float32([1, 0, 0, 0]), (n, 1)), "opacity_logits": np.full(n, 2.0, np.float32),
        "sh_dc": np.ones((n, 3), np.float32), "instance_id": np.array([-1, 7, 8, 9], np.int32)})
    cam = _camera()

    def at(z: float, scale: float = 1.0, x: float = 0.0) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] *= scale
        m[0, 3], m[2, 3] = x, z
        return m

    # id 7 placed 80 m ahead (beyond 50), 8 at 10 m, 9 at 51 m but 20x the size (its sphere reaches back past 50)
    out = far_hidden(g, cam, 50.0, {7: at(80.0), 8: at(10.0), 9: at(51.0, 20.0)})
    hidden = (out.opacity_logits < -20).tolist()
    assert hidden == [False, True, False, False]
    # the static row at depth 0 stays; without transforms every row is tested where it is (all at depth 0)
    assert far_hidden(g, cam, 50.0) is g
    # in the render: the car placed beyond is not drawn, as if it had no box at this frame
    near_car, far_car = {8: at(10.0)}, {7: at(80.0, 5.0, x=20.0)}
    without = _image(g, cam, instance_transforms=near_car)
    assert np.array_equal(_image(g, cam, far=50.0, instance_transforms={**far_car, **near_car}), without)
    assert not np.array_equal(_image(g, cam, instance_transforms={**far_car, **near_car}), without)  # it shows


def test_bad_far_values_are_one_line_errors_naming_it(tmp_path):
    from pydantic import ValidationError

    from fpgs_flow.errors import UserInputError
    from stages.augment_dataset import AugmentFramesParams
    from stages.render_frames import RenderFramesParams

    for bad in (-5.0, 0.0, 0.01, float("nan"), True):
        with pytest.raises(UserInputError) as exc:
            check_far(bad, 0.01)
        assert len(str(exc.value).splitlines()) == 1 and str(exc.value).startswith("far:")
        for model in (AugmentFramesParams, RenderFramesParams):
            with pytest.raises(ValidationError, match="far"):
                model(far=bad)
    store, cam = _street(tmp_path), _camera()
    with pytest.raises(UserInputError, match="^far:"):
        read_view(store, cam, far=-1.0)
    with pytest.raises(UserInputError, match="^far:"):
        render(GaussianTensors.from_store(store), cam, far=0.005)


PIPELINE = """workspace: ws
dataset: drive.yaml
stages:
  - {name: ingest, uses: ingest, partition: sequence}
  - name: recon
    uses: reconstruct_4d
    partition: sequence
    inputs: {manifest: ingest.manifest}
  - name: augment_frames
    uses: augment_frames
    partition: sequence
    inputs: {store: recon.store, boxes: recon, manifest: ingest.manifest}
    params: PARAMS
  - name: frames
    uses: render_frames
    partition: sequence
    inputs: {store: recon.store, boxes: recon, manifest: ingest.manifest}
    params: PARAMS
"""


def test_an_unset_far_leaves_the_task_keys_unchanged(tmp_path):
    from fpgs_flow.engine.config import load_pipeline
    from fpgs_flow.engine.plan import Planner
    from fpgs_flow.engine.yamlsource import PipelineError
    from stages.augment_dataset import AugmentFramesParams
    from stages.render_frames import RenderFramesParams

    # the params as they are hashed: the same as before the knob existed
    assert "far" not in AugmentFramesParams().model_dump(mode="json")
    assert "far" not in RenderFramesParams().model_dump(mode="json")
    assert AugmentFramesParams(far=100).model_dump(mode="json")["far"] == 100.0
    (tmp_path / "drive.yaml").write_text(f"name: d\nreader: kitti360\nroot: kitti\nsequences: [{SEQ}]\n")

    def keys(params: str) -> dict[str, str]:
        (tmp_path / "pipeline.yaml").write_text(PIPELINE.replace("PARAMS", params))
        p = load_pipeline(tmp_path / "pipeline.yaml")
        planner = Planner(p, read_only=True)
        return {t.id: t.key for s in p.stages for t in planner.expand(s)}

    base = keys("{sh_degree: 0}")
    assert keys("{sh_degree: 0, far: null}") == base
    limited = keys("{sh_degree: 0, far: 100}")
    assert sorted(i for i in base if limited[i] != base[i]) == [f"augment_frames[sequence={SEQ}]",
                                                               f"frames[sequence={SEQ}]"]
    (tmp_path / "pipeline.yaml").write_text(PIPELINE.replace("PARAMS", "{far: -3}"))
    with pytest.raises(PipelineError) as exc:
        load_pipeline(tmp_path / "pipeline.yaml")
    assert len(str(exc.value).splitlines()) == 1 and "far" in str(exc.value)
