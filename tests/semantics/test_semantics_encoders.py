"""DINO architecture/loader, weights lookup, labels encoder, guided filter."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fpgs_flow.semantics import dino, labels
from fpgs_flow.semantics.encoders import EncoderConfig, build_encoder
from fpgs_flow.semantics.guided import (
    guided_filter,
    guided_filter_reference,
    guided_upsample,
)
from fpgs_flow.semantics.weights import WeightsSpec, resolve_weights, sha256_of


def official_vits8_state_dict(seed: int = 0) -> dict[str, torch.Tensor]:
    """A random state dict with the key names and shapes of the official
    dino_deitsmall8_300ep_pretrain.pth, written out independently of the model class."""
    g = torch.Generator().manual_seed(seed)
    d, hidden = 384, 1536

    def r(*shape):
        return torch.randn(*shape, generator=g) * 0.02

    sd = {"cls_token": r(1, 1, d), "pos_embed": r(1, 28 * 28 + 1, d),
          "patch_embed.proj.weight": r(d, 3, 8, 8), "patch_embed.proj.bias": r(d)}
    for i in range(12):
        p = f"blocks.{i}."
        sd.update({
            p + "norm1.weight": 1 + r(d), p + "norm1.bias": r(d),
            p + "attn.qkv.weight": r(3 * d, d), p + "attn.qkv.bias": r(3 * d),
            p + "attn.proj.weight": r(d, d), p + "attn.proj.bias": r(d),
            p + "norm2.weight": 1 + r(d), p + "norm2.bias": r(d),
            p + "mlp.fc1.weight": r(hidden, d), p + "mlp.fc1.bias": r(hidden),
            p + "mlp.fc2.weight": r(d, hidden), p + "mlp.fc2.bias": r(d),
        })
    sd.update({"norm.weight": 1 + r(d), "norm.bias": r(d)})
    return sd


@pytest.fixture(scope="module")
def vits8_state():
    return official_vits8_state_dict()


@pytest.fixture(scope="module")
def vits8_file(tmp_path_factory, vits8_state):
    path = tmp_path_factory.mktemp("w") / dino.DINO_VITS8.file_name
    torch.save(vits8_state, path)
    return path


def test_official_keys_load_strictly(vits8_file):
    model = dino.load_vit(str(vits8_file))
    sd = torch.load(vits8_file, weights_only=True)
    assert set(model.state_dict()) == set(sd)
    assert torch.equal(model.state_dict()["blocks.11.mlp.fc2.weight"], sd["blocks.11.mlp.fc2.weight"])


def test_wrong_keys_give_clear_error(tmp_path, vits8_state):
    sd = dict(vits8_state)
    sd["head.weight"] = torch.zeros(3)
    p = tmp_path / "bad.pth"
    torch.save(sd, p)
    with pytest.raises(ValueError, match="official key names"):
        dino.load_vit(str(p))


def test_stride4_448_gives_113_grid(vits8_file):
    model = dino.load_vit(str(vits8_file))
    model.set_patch_stride(4)
    with torch.no_grad():
        tok = model.patch_embed(torch.zeros(1, 3, 448, 448))
    assert tuple(tok.shape[-2:]) == (113, 113)
    assert dino.token_grid((448, 448), 8, 4) == (113, 113)
    assert dino.token_grid((378, 504), 8, None) == (47, 63)
    # stride 8 restores the plain embedding
    model.set_patch_stride(None)
    with torch.no_grad():
        assert tuple(model.patch_embed(torch.zeros(1, 3, 448, 448)).shape[-2:]) == (56, 56)


def test_dino_encoder_features_and_flip_symmetry(vits8_file):
    enc = build_encoder(EncoderConfig(name="dino_vits8", weights=str(vits8_file), input_size=(64, 64)))
    assert enc.grid() == (17, 17)
    rng = np.random.default_rng(0)
    img = (rng.random((40, 56, 3)) * 255).astype(np.uint8)
    f = enc.encode(img)
    assert f.shape == (17, 17, 384) and f.dtype == np.float32
    # final LayerNorm: per-token mean ~ bias mean, finite values
    assert np.isfinite(f).all()
    # flip averaging makes the features equivariant to a horizontal flip
    f_flip = enc.encode(img[:, ::-1].copy())
    np.testing.assert_allclose(f_flip, f[:, ::-1], atol=2e-4)
    info = enc.info()
    assert info["encoder"] == "dino_vits8" and info["weights_sha256"] == sha256_of(vits8_file)
    assert info["stride"] == 4


def test_dino_without_flip_is_not_equivariant(vits8_file):
    enc = build_encoder(EncoderConfig(name="dino_vits8", weights=str(vits8_file), input_size=(32, 32), flip_average=False))
    img = (np.random.default_rng(1).random((32, 32, 3)) * 255).astype(np.uint8)
    assert not np.allclose(enc.encode(img[:, ::-1].copy()), enc.encode(img)[:, ::-1], atol=1e-3)


def test_dinov2_architecture_loads_its_key_names(tmp_path):
    model = dino.VisionTransformer(dino.VITS14)
    sd = model.state_dict()
    assert "mask_token" in sd and "blocks.0.ls1.gamma" in sd and sd["pos_embed"].shape == (1, 1370, 384)
    p = tmp_path / dino.DINOV2_VITS14.file_name
    torch.save(sd, p)
    enc = build_encoder(EncoderConfig(name="dinov2_vits14", weights=str(p), input_size=(56, 70)))
    assert enc.encode(np.zeros((20, 30, 3), np.uint8)).shape == (4, 5, 384)


def test_weights_lookup_env_cache_download_and_missing(tmp_path, monkeypatch, vits8_file):
    spec = WeightsSpec(file_name="w.bin", url=(tmp_path / "remote" / "w.bin").as_uri())
    monkeypatch.setenv("FPGS_FLOW_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("FPGS_FLOW_WEIGHTS", raising=False)
    with pytest.raises(FileNotFoundError, match="FPGS_FLOW_WEIGHTS"):
        resolve_weights(spec)
    # configured path that does not exist
    with pytest.raises(FileNotFoundError, match="does not exist"):
        resolve_weights(spec, tmp_path / "nope.bin")
    # env folder
    env = tmp_path / "envdir"
    env.mkdir()
    (env / "w.bin").write_bytes(b"abc")
    monkeypatch.setenv("FPGS_FLOW_WEIGHTS", str(env))
    r = resolve_weights(spec)
    assert r.source == "env" and r.sha256 == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    monkeypatch.delenv("FPGS_FLOW_WEIGHTS")
    # download (a file:// URL stands in for the official one), then cached
    (tmp_path / "remote").mkdir()
    (tmp_path / "remote" / "w.bin").write_bytes(b"payload")
    r = resolve_weights(spec, allow_download=True)
    assert r.source == "download" and r.path.read_bytes() == b"payload"
    assert resolve_weights(spec).source == "cache"
    # a failing download keeps the one-line how-to
    bad = WeightsSpec(file_name="x.bin", url=(tmp_path / "missing.bin").as_uri())
    with pytest.raises(FileNotFoundError, match="download of .* failed"):
        resolve_weights(bad, allow_download=True)
    # hash mismatch
    wrong = WeightsSpec(file_name="w.bin", url=spec.url, sha256="0" * 64)
    with pytest.raises(ValueError, match="does not match"):
        resolve_weights(wrong)


def test_missing_dino_weights_message(tmp_path, monkeypatch):
    monkeypatch.setenv("FPGS_FLOW_CACHE", str(tmp_path))
    monkeypatch.delenv("FPGS_FLOW_WEIGHTS", raising=False)
    with pytest.raises(FileNotFoundError) as e:
        build_encoder(EncoderConfig(name="dino_vits8"))
    msg = str(e.value)
    assert "\n" not in msg and "dino_deitsmall8_300ep_pretrain.pth" in msg and "pipeline.yaml" in msg


def test_labels_embedding_is_orthogonal_and_exact():
    t = labels.class_embedding_table()
    assert t.shape == (256, 384)
    n2 = labels.FEATURE_NORM ** 2
    np.testing.assert_allclose(t @ t.T / n2, np.eye(256), atol=1e-6)
    lm = np.array([[0, 26], [7, 255]], np.uint8)
    f = labels.LabelsEncoder().encode(None, lm)
    assert f.shape == (2, 2, 384)
    np.testing.assert_array_equal(f[0, 1], t[26])
    # nearest resize keeps ids exact
    big = labels.LabelsEncoder().encode(None, np.kron(lm, np.ones((4, 4), np.uint8)), out_size=(2, 2))
    np.testing.assert_array_equal(big, f)
    with pytest.raises(ValueError, match="label map"):
        labels.LabelsEncoder().encode(None, None)


def test_labels_features_select_their_class_under_the_official_temperature():
    """softmax(F K^T / 100) on label features must put its weight on the rows of
    the feature's own class (unit-length embeddings would give a uniform attention)."""
    from fpgs_flow.style.adain import style_attention

    t = torch.from_numpy(np.array(labels.class_embedding_table()))
    classes = [1, 4, 7, 9, 12]
    keys = t[[c for c in classes for _ in range(6)]]  # 30 rows, 6 per class
    attn = style_attention(t[classes], keys, temperature=100.0)
    own = torch.stack([attn[i, 6 * i:6 * i + 6].sum() for i in range(len(classes))])
    assert bool((own > 0.999).all()), own


def test_guided_filter_matches_reference():
    rng = np.random.default_rng(0)
    guide = (rng.random((40, 52, 3)) * 255).astype(np.uint8)
    src = rng.random((40, 52, 130)).astype(np.float32)  # > 128 channels: grouped calls
    fast = guided_filter(guide, src, radius=5, eps=1e-2)
    ref = guided_filter_reference(guide, src, radius=5, eps=1e-2)
    np.testing.assert_allclose(fast, ref, atol=1e-4)


def test_guided_upsample_follows_edges():
    # a vertical edge in the guide at column 20; coarse features blur it
    guide = np.zeros((32, 40, 3), np.uint8)
    guide[:, 20:] = 255
    coarse = np.zeros((4, 5, 2), np.float32)  # the step seen by 8-pixel cells
    coarse[:, 2, 0] = 0.5
    coarse[:, 3:, 0] = 1.0
    coarse[..., 1] = 0.5
    out = guided_upsample(coarse, guide, radius=8, eps=1e-2)
    assert out.shape == (32, 40, 2)
    from fpgs_flow.semantics.guided import resize_features

    plain = resize_features(coarse, (32, 40))
    edge_err_guided = np.abs(out[:, 17:23, 0] - (np.arange(17, 23) >= 20)).mean()
    edge_err_plain = np.abs(plain[:, 17:23, 0] - (np.arange(17, 23) >= 20)).mean()
    assert edge_err_guided < 0.7 * edge_err_plain
    # the filtered map jumps where the guide does; the bilinear one ramps
    assert (out[:, 20, 0] - out[:, 19, 0]).min() > 0.3
    assert (plain[:, 20, 0] - plain[:, 19, 0]).max() < 0.1
    np.testing.assert_allclose(out[..., 1], 0.5, atol=1e-3)
