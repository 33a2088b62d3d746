"""Feature extraction to zarr and the semantic autoencoder."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from fpgs_flow.semantics.autoencoder import (
    AETrainConfig,
    SemanticAutoencoder,
    evaluate_autoencoder,
    load_autoencoder,
    sample_pixels,
    save_autoencoder,
    train_autoencoder,
)
from fpgs_flow.semantics.features import (
    FeatureStore,
    extract_features,
    read_manifest_frames,
)
from fpgs_flow.semantics.labels import LabelsEncoder, class_keys
from support.sample_projects import pinhole_row, write_frames_manifest

CLASSES = [7, 8, 11, 17, 21, 23, 26]


def write_tiny_manifest(root, n_frames=6, w=48, h=32):
    """Dataset root with images and label maps + a manifest folder (frames.parquet, dataset.json)."""
    (root / "images").mkdir(parents=True)
    (root / "semantic").mkdir()
    rows = []
    for i in range(n_frames):
        lm = np.zeros((h, w), np.uint8)
        for k, c in enumerate(CLASSES):
            lm[:, (k * w) // len(CLASSES):] = c
        lm = np.roll(lm, 3 * i, axis=1)
        img = np.stack([lm * 5, 255 - lm * 3, lm * 2], -1).astype(np.uint8)
        cv2.imwrite(str(root / "images" / f"{i:03d}.png"), img)
        cv2.imwrite(str(root / "semantic" / f"{i:03d}.png"), lm)
        c2w = np.eye(4)
        c2w[0, 3] = 0.1 * i
        rows.append(pinhole_row(i, n_frames, f"s/cam0/{i:03d}", "cam0", w, h, 40.0, 40.0, w / 2, h / 2, c2w))
    return write_frames_manifest(root, rows)


def test_extract_labels_features_to_zarr(tmp_path):
    man = write_tiny_manifest(tmp_path / "ds")
    frames = read_manifest_frames(man)
    store = extract_features(LabelsEncoder(), frames, tmp_path / "features.zarr", max_side=24)
    assert (store.height, store.width, store.dim) == (16, 24, 384)
    # the labels encoder's maps are held as their class ids, one chunk per frame
    assert store.coding == "class_ids" and store.array.dtype == np.uint8 and store.array.chunks == (1, 16, 24)
    re = FeatureStore.open(tmp_path)  # a folder holding features.zarr works too
    assert re.frame_ids == [f.frame_id for f in frames] and re.splits[-1] == "test"
    assert re.encoder["encoder"] == "labels" and re.attrs["guided"] is None
    # each pixel is exactly (to float16) its class key
    lm = cv2.imread(str(frames[2].semantic_path), cv2.IMREAD_UNCHANGED)
    lm_small = lm[1::2, 1::2]
    np.testing.assert_allclose(re.read(2), class_keys(lm_small.reshape(-1)).reshape(16, 24, 384), atol=1e-3)


def test_manifest_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="frames.parquet"):
        read_manifest_frames(tmp_path)
    man = write_tiny_manifest(tmp_path / "ds", n_frames=1)
    frames = read_manifest_frames(man)
    frames[0].semantic_path.unlink()
    with pytest.raises(FileNotFoundError, match="label map"):
        extract_features(LabelsEncoder(), frames, tmp_path / "f.zarr")


def test_autoencoder_shapes_and_roundtrip(tmp_path):
    model = SemanticAutoencoder()
    assert [m.out_features for m in model.encoder if hasattr(m, "out_features")] == [384, 384, 384, 384, 16]
    assert [m.out_features for m in model.decoder if hasattr(m, "out_features")] == [512, 512, 512, 512, 384]
    x = torch.randn(2, 5, 384)
    assert model.encode(x).shape == (2, 5, 16) and model.decode(model.encode(x)).shape == x.shape
    save_autoencoder(model, tmp_path / "ae.pt", extra={"encoder": "labels"})
    again = load_autoencoder(tmp_path / "ae.pt")
    torch.testing.assert_close(again(x), model.eval()(x))
    torch.save({"x": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a semantic autoencoder"):
        load_autoencoder(tmp_path / "other.pt")


class CountingSource:
    """Frame maps generated on demand; records the most maps alive at once."""

    def __init__(self, n, h=24, w=32):
        self.n, self.h, self.w, self.reads = n, h, w, 0

    def read(self, i):
        self.reads += 1
        lm = np.zeros((self.h, self.w), np.int64)
        for k, c in enumerate(CLASSES):
            lm[:, (k * self.w) // len(CLASSES):] = c
        lm = np.roll(lm, 2 * i, axis=1)
        return class_keys(lm.reshape(-1)).reshape(self.h, self.w, 384).astype(np.float16).astype(np.float32)


def test_autoencoder_streaming_training_reaches_high_cosine():
    src = CountingSource(8)
    cfg = AETrainConfig(min_steps=120, max_pixels_per_step=1024, pixels_per_frame=1024)
    res = train_autoencoder(src, list(range(6)), cfg)
    assert res.steps == 120 and src.reads == 120 + 1  # one frame per step (+1 to size the model)
    assert res.losses[-1] < 0.2 * res.losses[0]
    ev = evaluate_autoencoder(res.model, src, [6, 7])
    assert ev["cosine_mean"] >= 0.95, ev
    # the decoded features still pick the right class keys
    x = torch.from_numpy(src.read(7).reshape(-1, 384))
    keys = torch.from_numpy(class_keys(CLASSES))
    with torch.no_grad():
        pred = (res.model(x) @ keys.T).argmax(-1)
    assert (pred == (x @ keys.T).argmax(-1)).float().mean() > 0.99


def test_max_steps_caps_the_steps_of_many_frames_and_still_sees_every_frame():
    """A long drive: 2 epochs of 60 frames with max_steps 24 pool 5 frames a
    step (24 steps, every frame read twice), each giving its share of the
    step's pixels; below the cap nothing changes."""
    src = CountingSource(60)
    cfg = AETrainConfig(epochs=2, min_steps=0, max_steps=24, max_pixels_per_step=500, pixels_per_frame=1024)
    res = train_autoencoder(src, list(range(60)), cfg)
    assert res.steps == 24 and res.epochs == 2 and src.reads == 2 * 60 + 1
    assert res.losses[-1] < res.losses[0]
    uncapped = train_autoencoder(CountingSource(8), list(range(6)), AETrainConfig(epochs=2, min_steps=12, max_steps=100,
                                                                                  pixels_per_frame=256))
    plain = train_autoencoder(CountingSource(8), list(range(6)), AETrainConfig(epochs=2, min_steps=12, pixels_per_frame=256))
    assert uncapped.steps == plain.steps == 12 and uncapped.losses == plain.losses
    with pytest.raises(ValueError, match="min_steps 300 is above max_steps 100"):
        AETrainConfig(min_steps=300, max_steps=100)


def test_pixel_sampling_reaches_every_pixel_equally_often():
    h, w = 24, 32
    fmap = np.arange(h * w, dtype=np.float32).reshape(h, w, 1)
    rng = np.random.default_rng(0)
    counts = np.zeros(h * w)
    for _ in range(400):
        picked = sample_pixels(fmap, 96, rng)[:, 0].astype(int)
        assert len(set(picked.tolist())) == 96  # no repeats within a frame
        counts[picked] += 1
    grid = counts.reshape(h, w)
    expected = 400 * 96 / (h * w)
    # the frame's border (where a random crop rarely reaches) is drawn as often as its centre
    for part in (grid[0], grid[-1], grid[:, 0], grid[:, -1], grid[8:16, 8:24].ravel()):
        assert abs(part.mean() - expected) < 0.15 * expected
    assert sample_pixels(fmap, 10_000, rng).shape == (h * w, 1)  # fewer pixels than asked: all of them


class TopRowsSource:
    """Label features where one class ("sky", 23) fills only the top two rows."""

    def read(self, i, h=24, w=32):
        lm = np.zeros((h, w), np.int64)
        for k, c in enumerate([7, 8, 11, 21]):
            lm[:, (k * w) // 4:] = c
        lm = np.roll(lm, 3 * i, axis=1)
        lm[:2] = 23
        return class_keys(lm.reshape(-1)).reshape(h, w, 384)


def test_autoencoder_keeps_a_class_that_only_fills_the_frame_edge():
    src = TopRowsSource()
    res = train_autoencoder(src, list(range(6)), AETrainConfig(min_steps=150, max_pixels_per_step=256, pixels_per_frame=256))
    x = torch.from_numpy(src.read(7).reshape(-1, 384))
    keys = torch.from_numpy(class_keys([7, 8, 11, 21, 23]))
    truth = (x @ keys.T).argmax(-1)
    with torch.no_grad():
        pred = (res.model(x) @ keys.T).argmax(-1)
    sky = truth == 4
    assert sky.sum() == 64
    assert (pred[sky] == 4).float().mean() > 0.99
    assert (pred == truth).float().mean() > 0.99


def test_class_id_store_gives_the_dense_store_maps_training_and_evaluation(tmp_path):
    """A class-id feature store reads, trains and evaluates as the dense store
    of the same maps (the float16 maps the labels encoder wrote before)."""
    from fpgs_flow.semantics.ae_config import AETrainConfig
    from fpgs_flow.semantics.autoencoder import evaluate_autoencoder, train_autoencoder
    from fpgs_flow.semantics.views import EncodedViews

    man = write_tiny_manifest(tmp_path / "ds")
    frames = read_manifest_frames(man)
    coded = extract_features(LabelsEncoder(), frames, tmp_path / "coded.zarr", max_side=24)
    dense = FeatureStore.create(tmp_path / "dense.zarr", frames, (16, 24), 384, LabelsEncoder().info(), None)
    for i, fr in enumerate(frames):
        dense.write(i, LabelsEncoder().encode(None, cv2.imread(str(fr.semantic_path), cv2.IMREAD_UNCHANGED),
                                              out_size=(16, 24)))
    assert not dense.class_ids_coded and coded.class_ids_coded
    for i in range(len(frames)):
        np.testing.assert_array_equal(coded.read(i), dense.read(i))
    cfg = AETrainConfig(epochs=1, min_steps=6, pixels_per_frame=100, max_pixels_per_step=128)
    a, b = train_autoencoder(coded, [0, 1, 2, 3], cfg), train_autoencoder(dense, [0, 1, 2, 3], cfg)
    np.testing.assert_allclose(a.losses, b.losses, rtol=1e-5)  # the same pixels drawn, the same steps
    ea, eb = evaluate_autoencoder(a.model, coded, [4, 5]), evaluate_autoencoder(a.model, dense, [4, 5])
    assert ea["pixels"] == eb["pixels"] == 2 * 16 * 24
    for k in ("cosine_mean", "cosine_p05", "mse"):
        assert abs(ea[k] - eb[k]) <= 1e-5 * max(1.0, abs(eb[k])), k
    rows = [f.row for f in frames[:3]]
    va, vb = EncodedViews(coded, rows, a.model), EncodedViews(dense, rows, a.model)
    for k in range(3):
        np.testing.assert_allclose(va[k][1], vb[k][1], atol=2e-3)  # float16 latent maps
    with pytest.raises(ValueError, match="holds no class ids"):
        dense.read_ids(0)
