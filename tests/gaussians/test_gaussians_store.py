"""Gaussian zarr store: layout, streaming, derived stores, tensors."""

import numpy as np
import pytest
import torch

from fpgs_flow.gaussians.camera import Camera
from fpgs_flow.gaussians.store import GaussianStore, concat_stores
from fpgs_flow.gaussians.synthetic import random_gaussians
from fpgs_flow.gaussians.tensors import GaussianTensors


def _filled(path, n=1000, deg=2, chunk=128, shard=256, latent=None):
    s = GaussianStore.create(path, n, sh_degree=deg, latent_dim=latent, chunk_rows=chunk, shard_rows=shard)
    rng = np.random.default_rng(0)
    data = {"means": rng.normal(size=(n, 3)), "sh_rest": rng.normal(size=(n, (deg + 1) ** 2 - 1, 3)),
            "opacity_logits": rng.normal(size=n), "instance_id": np.arange(n) % 5 - 1}
    for a, b in s.shard_ranges():
        s.write_rows(a, {k: v[a:b] for k, v in data.items()})
    return s, data


def test_layout_and_attributes(tmp_path):
    s, _ = _filled(tmp_path / "s", latent=16)
    r = GaussianStore.open(tmp_path / "s")
    assert r.n == 1000 and r.sh_degree == 2 and r.latent_dim == 16
    assert set(r.fields) == {"means", "log_scales", "quats", "opacity_logits", "sh_dc", "sh_rest", "latents",
                             "block_id", "instance_id"}
    assert r.array("sh_rest").shape == (1000, 8, 3) and r.array("quats").dtype == np.float32
    assert r.array("instance_id").dtype == np.int32
    assert r.chunk_rows == 128 and r.shard_rows == 256
    assert r.shard_ranges() == [(0, 256), (256, 512), (512, 768), (768, 1000)]
    assert r.attrs["format_version"] == 1 and r.attrs["frame"] == "world"
    fresh = GaussianStore.create(tmp_path / "f", 10)
    assert np.all(fresh.read(["instance_id"])["instance_id"] == -1)  # static by default


def test_streaming_read_matches_written(tmp_path):
    s, data = _filled(tmp_path / "s")
    seen = 0
    for start, stop, chunk in s.iter_chunks(["means", "instance_id"], rows=300):
        assert stop - start <= 300
        np.testing.assert_array_equal(chunk["means"], data["means"][start:stop].astype(np.float32))
        np.testing.assert_array_equal(chunk["instance_id"], data["instance_id"][start:stop])
        seen += stop - start
    assert seen == 1000


def test_errors(tmp_path):
    s, _ = _filled(tmp_path / "s")
    with pytest.raises(ValueError, match="expects rows of shape"):
        s.write_rows(0, {"means": np.zeros((4, 2))})
    with pytest.raises(ValueError, match="outside"):
        s.write_rows(999, {"means": np.zeros((4, 3))})
    with pytest.raises(KeyError, match="no field"):
        s.read(["colours"])
    with pytest.raises(FileNotFoundError):
        GaussianStore.open(tmp_path / "missing")
    ro = GaussianStore.open(tmp_path / "s")
    with pytest.raises(PermissionError):
        ro.write_rows(0, {"means": np.zeros((1, 3))})
    import zarr
    zarr.open_group(str(tmp_path / "other"), mode="w")
    with pytest.raises(ValueError, match="not a Gaussian store"):
        GaussianStore.open(tmp_path / "other")


def test_add_field_copy_filter_crop_delete(tmp_path):
    s, data = _filled(tmp_path / "s")
    s.add_field("latents", (16,))
    s.write_rows(0, {"latents": np.ones((1000, 16))})
    c = s.copy_to(tmp_path / "c", fields=[], overrides={"opacity_logits": lambda a, b, ch: np.full(b - a, 3.0)})
    assert "latents" not in c.fields and np.all(c.read(["opacity_logits"])["opacity_logits"] == 3.0)
    np.testing.assert_array_equal(c.read(["means"])["means"], s.read(["means"])["means"])
    cropped = s.crop_to(tmp_path / "crop", [-1, -1, -1], [1, 1, 1])
    m = data["means"].astype(np.float32)
    inside = np.all((m >= -1) & (m <= 1), axis=1)
    assert cropped.n == inside.sum()
    np.testing.assert_array_equal(cropped.read(["means"])["means"], m[inside])
    np.testing.assert_array_equal(cropped.read(["latents"])["latents"], np.ones((inside.sum(), 16)))
    d = s.delete_rows_to(tmp_path / "d", [0, 500, 999])
    assert d.n == 997
    np.testing.assert_array_equal(d.read(["means"])["means"], np.delete(m, [0, 500, 999], axis=0))


def test_concat_pads_sh_and_sets_block_ids(tmp_path):
    a, _ = _filled(tmp_path / "a", n=300, deg=1)
    b, _ = _filled(tmp_path / "b", n=200, deg=3)
    c = concat_stores([a, b], tmp_path / "c", block_ids=[4, 9])
    assert c.n == 500 and c.sh_degree == 3
    rest = c.read(["sh_rest"])["sh_rest"]
    np.testing.assert_array_equal(rest[:300, :3], a.read(["sh_rest"])["sh_rest"])
    assert np.all(rest[:300, 3:] == 0)
    ids = c.read(["block_id"])["block_id"]
    assert np.all(ids[:300] == 4) and np.all(ids[300:] == 9)
    # the sources' shared row chunk is kept (a finely indexed scene stays fine); mixed chunks get the default
    assert c.chunk_rows == 128
    d, _ = _filled(tmp_path / "d", n=100, deg=1, chunk=64, shard=128)
    from fpgs_flow.gaussians.layout import DEFAULT_CHUNK_ROWS

    assert concat_stores([a, d], tmp_path / "e").chunk_rows == min(DEFAULT_CHUNK_ROWS, 400)  # small stores: one chunk
    # a crop of a finely chunked store keeps its chunk and every kept row
    f = d.filter_to(tmp_path / "f", lambda ch: ch["means"][:, 0] > -1)
    assert f.n == int((d.read(["means"])["means"][:, 0] > -1).sum()) > 64 and f.chunk_rows == 64


def test_fsspec_memory_url():
    s = GaussianStore.create("memory://gs_test_store", 50, sh_degree=0)
    s.write_rows(0, {"means": np.ones((50, 3))})
    r = GaussianStore.open("memory://gs_test_store")
    assert r.n == 50 and np.all(r.read(["means"])["means"] == 1)


def test_tensors_round_trip(tmp_path):
    g = random_gaussians(300, sh_degree=3, latent_dim=16)
    g.instance_ids = torch.arange(300) % 3 - 1
    g.to_store(tmp_path / "t", chunk_rows=64)
    back = GaussianTensors.from_store(tmp_path / "t")
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh", "latents"):
        assert torch.equal(getattr(back, name), getattr(g, name)), name
    assert torch.equal(back.instance_ids, g.instance_ids)
    part = GaussianTensors.from_store(tmp_path / "t", start=100, stop=150)
    assert torch.equal(part.means, g.means[100:150])


def test_camera_from_row_and_inverse():
    c2w = np.eye(4)
    c2w[:3, 3] = [1, 2, 3]
    row = {"frame_id": "f", "width": 40, "height": 30, "fx": 20.0, "fy": 21.0, "cx": 20.0, "cy": 15.0,
           "cam_to_world": c2w.reshape(-1).tolist(), "frame_index": 3, "timestamp": None}
    cam = Camera.from_row(row)
    assert cam.frame_index == 3 and cam.timestamp is None
    np.testing.assert_allclose(cam.world_to_cam @ cam.cam_to_world, np.eye(4), atol=1e-12)
    half = cam.scaled(0.5)
    assert (half.width, half.height, half.fx, half.cx) == (20, 15, 10.0, 10.0)
    with pytest.raises(ValueError, match="missing camera field"):
        Camera.from_row({"frame_id": "x", "width": 4})
