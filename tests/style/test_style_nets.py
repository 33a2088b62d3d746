"""Style networks, weights lookup, statistics, k-means and dictionary."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from fpgs_flow.style.adain import RunningMoments, local_adain, style_attention
from fpgs_flow.style.decoder import (
    ColorDecoder,
    load_decoder,
    save_decoder,
    train_decoder,
)
from fpgs_flow.style.dictionary import (
    StyleDictionary,
    build_style_dictionary,
    cluster_style_codes,
)
from fpgs_flow.style.kmeans import kmeans
from fpgs_flow.style.vgg import MLPVGG, CNNVGGRelu21, VGGRelu21Weights, mlp_vgg_pixels
from fpgs_flow.style.weights import (
    WeightsNotFoundError,
    find_weights_folder,
    resolve_weight,
)
from support.style_models import random_vgg_state_dict

WEIGHTS = find_weights_folder()
needs_weights = pytest.mark.skipif(
    WEIGHTS is None or not (WEIGHTS / "mlp_vgg_relu2_1.pth").is_file(), reason="published weights folder absent"
)




@pytest.mark.parametrize("layout", ["adain", "torchvision"])
def test_mlp_equals_cnn_interior_on_constant_image(tmp_path: Path, layout: str) -> None:
    path = tmp_path / "vgg.pth"
    torch.save(random_vgg_state_dict(layout), path)
    cnn = CNNVGGRelu21.from_file(path)
    mlp = MLPVGG.from_file(path)  # converted by kernel summation
    for colour in ([0.2, 0.5, 0.9], [1.0, 0.0, 0.3]):
        img = torch.tensor(colour).view(1, 3, 1, 1).expand(1, 3, 24, 24).contiguous()
        with torch.no_grad():
            f_cnn = cnn(img)[0, :, 3:-3, 3:-3]  # interior: no padding effects (zero padding case)
            f_mlp = mlp(torch.tensor(colour))
        assert f_cnn.shape[0] == 128
        assert torch.allclose(f_cnn, f_mlp[:, None, None].expand_as(f_cnn), atol=1e-4, rtol=1e-4)
        assert f_mlp.abs().sum() > 0  # not a vacuous comparison


def test_vgg_loader_rejects_unknown_layout(tmp_path: Path) -> None:
    torch.save({"foo.weight": torch.zeros(1)}, tmp_path / "x.pth")
    with pytest.raises(ValueError, match="neither the AdaIN"):
        CNNVGGRelu21.from_file(tmp_path / "x.pth")
    with pytest.raises(FileNotFoundError):
        CNNVGGRelu21.from_file(tmp_path / "missing.pth")


def test_avg_and_max_pooling_differ_on_textured_image(tmp_path: Path) -> None:
    w = VGGRelu21Weights.from_state_dict(random_vgg_state_dict("adain"))
    img = torch.rand(1, 3, 16, 16, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        a, b = CNNVGGRelu21(w, "max")(img), CNNVGGRelu21(w, "avg")(img)
    assert a.shape == b.shape == (1, 128, 8, 8)
    assert (a - b).abs().max() > 1e-3


def test_tcnn_blob_roundtrip(tmp_path: Path) -> None:
    g = torch.Generator().manual_seed(0)
    w1, w2 = torch.randn(128, 128, generator=g), torch.randn(16, 128, generator=g)
    torch.save({"color_net.params": torch.cat([w1.reshape(-1), w2.reshape(-1)]).half()}, tmp_path / "dec.pth")
    dec = load_decoder(tmp_path / "dec.pth")
    f = torch.rand(5, 128, generator=g)
    expect = torch.sigmoid(torch.relu(f @ w1.half().float().T) @ w2.half().float()[:3].T)
    assert torch.allclose(dec(f), expect, atol=1e-5)
    save_decoder(dec, tmp_path / "own.pt")
    assert torch.allclose(load_decoder(tmp_path / "own.pt")(f), expect, atol=1e-5)
    torch.save({"color_net.params": torch.zeros(10)}, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="18432"):
        load_decoder(tmp_path / "bad.pth")


@needs_weights
def test_published_decoder_reproduces_random_colours() -> None:
    mlp = MLPVGG.from_file(WEIGHTS / "mlp_vgg_relu2_1.pth")
    dec = load_decoder(WEIGHTS / "decoder_relu2_1_tcnn.pth")
    c = torch.rand(10_000, 3, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        mae = (dec(mlp(c)) - c).abs().mean().item()
    assert 0.04 < mae < 0.08  # README: 0.060


def test_weight_lookup_order(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    folder = tmp_path / "w"
    folder.mkdir()
    (folder / "mlp_vgg_relu2_1.pth").write_bytes(b"x")
    monkeypatch.setenv("FPGS_FLOW_WEIGHTS", str(folder))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    assert resolve_weight("mlp_vgg", allow_download=False) == folder / "mlp_vgg_relu2_1.pth"
    explicit = tmp_path / "mine.pth"
    explicit.write_bytes(b"y")
    assert resolve_weight("mlp_vgg", explicit) == explicit
    with pytest.raises(WeightsNotFoundError, match="configured"):
        resolve_weight("mlp_vgg", tmp_path / "nope.pth")
    with pytest.raises(WeightsNotFoundError, match="FPGS_FLOW_WEIGHTS"):
        resolve_weight("decoder", allow_download=False)


def test_running_moments_merge_exactly() -> None:
    x = np.random.default_rng(0).normal(3.0, 2.0, (1000, 7))
    acc = RunningMoments.empty(7)
    for s in range(0, 1000, 97):
        acc = acc.add(x[s : s + 97])
    acc = acc.add(x[:0])  # empty chunk is a no-op
    assert acc.n == 1000
    np.testing.assert_allclose(acc.mean, x.mean(0), rtol=1e-12)
    np.testing.assert_allclose(acc.std(), x.std(0, ddof=1), rtol=1e-12)


def test_attention_and_local_adain() -> None:
    keys = torch.eye(3) * 10
    f = torch.tensor([[10.0, 0, 0], [0, 0, 10.0]])
    a = style_attention(f, keys, temperature=1.0)
    assert a.argmax(1).tolist() == [0, 2] and torch.allclose(a.sum(1), torch.ones(2))
    assert torch.allclose(style_attention(f, keys, 100.0), torch.softmax(f @ keys.T / 100.0, 1))
    out = local_adain(torch.tensor([[1.0], [3.0]]), torch.tensor([2.0]), torch.tensor([1.0]), torch.tensor([[5.0]]), torch.tensor([[2.0]]), eps=0.0)
    assert out.flatten().tolist() == [3.0, 7.0]


def test_kmeans_recovers_directions_deterministically() -> None:
    rng = np.random.default_rng(0)
    centres = np.eye(3, 8) * 5
    x = np.concatenate([c + 0.1 * rng.normal(size=(200, 8)) for c in centres]).astype(np.float32)
    labels = kmeans(torch.from_numpy(x), 3, seed=1)
    assert labels.tolist() == kmeans(torch.from_numpy(x), 3, seed=1).tolist()
    for i in range(3):
        assert len(set(labels[i * 200 : (i + 1) * 200].tolist())) == 1
    assert len(set(labels.tolist())) == 3
    with pytest.raises(ValueError):
        kmeans(torch.zeros(0, 3), 2)


def _two_region_reference() -> tuple[np.ndarray, np.ndarray]:
    img = np.zeros((64, 64, 3), np.uint8)
    img[:, :32] = (200, 60, 40)
    img[:, 32:] = (30, 80, 220)
    img = (img + np.random.default_rng(0).integers(0, 20, img.shape)).astype(np.uint8)
    labels = np.zeros((64, 64), np.uint8)
    labels[:, 32:] = 7
    return img, labels


def _onehot_tokens(image: np.ndarray, label_map: np.ndarray | None) -> np.ndarray:
    assert label_map is not None
    out = np.zeros((*label_map.shape, 16), np.float32)
    out[np.arange(label_map.shape[0])[:, None], np.arange(label_map.shape[1])[None], label_map % 16] = 1.0
    return out


def test_dictionary_clusters_regions_and_blends_codes(tmp_path: Path) -> None:
    img, labels = _two_region_reference()
    enc = lambda x: x[:, :, ::2, ::2].repeat(1, 2, 1, 1)  # any (1,C,h,w) encoder will do here  # noqa: E731
    d, maps, timings = build_style_dictionary([img], _onehot_tokens, enc, label_maps=[labels], clusters=4, local_weight=0.7)
    assert d.size == 2  # two distinct token directions -> two non-empty clusters
    assert maps[0].shape == (64, 64) and timings[0]["cluster_s"] < 1.0
    left = d.cluster_id[int(maps[0][0, 0])]
    feats = enc(torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255)[0]
    sel = feats[:, :, :16].reshape(6, -1)
    allf = feats.reshape(6, -1)
    expect_mu = 0.7 * sel.mean(1) + 0.3 * allf.mean(1)
    expect_sd = 0.7 * sel.std(1) + 0.3 * allf.std(1)
    assert torch.allclose(d.mu[left], expect_mu, atol=1e-5)
    assert torch.allclose(d.sigma[left], expect_sd, atol=1e-5)
    assert torch.allclose(d.keys[left], torch.eye(16)[0])
    d.save(tmp_path / "d")
    back = StyleDictionary.load(tmp_path / "d")
    assert torch.equal(back.mu, d.mu) and back.sources == d.sources
    both = StyleDictionary.concat([d, back])
    assert both.size == 4 and both.source_index.tolist() == [0, 0, 1, 1]


def test_cluster_codes_fallback_for_tiny_cluster() -> None:
    vgg = torch.arange(2 * 16, dtype=torch.float32).reshape(2, 4, 4)
    labels = np.zeros((4, 4), np.int64)
    labels[0, 0] = 1  # single pixel: falls back to whole-image statistics
    mu, sd = cluster_style_codes(vgg, labels, 2, local_weight=0.7)
    flat = vgg.reshape(2, -1)
    assert torch.allclose(mu[1], flat.mean(1)) and torch.allclose(sd[1], flat.std(1))


def test_train_decoder_reduces_loss() -> None:
    torch.manual_seed(0)
    mlp = MLPVGG.from_vgg(VGGRelu21Weights.from_state_dict(random_vgg_state_dict("adain")))
    enc = lambda x: [m.permute(0, 3, 1, 2) for m in mlp.forward_layers(x.permute(0, 2, 3, 1))]  # noqa: E731
    g = torch.Generator().manual_seed(0)
    content = [torch.rand(3, 24, 24, generator=g) for _ in range(3)]
    style = [torch.rand(3, 24, 24, generator=g) * torch.tensor([1.0, 0.6, 0.3]).view(3, 1, 1) for _ in range(2)]
    dec, hist = train_decoder(enc, content, style, iterations=60, lr=3e-3, batch_size=2, crop=16, seed=0)
    assert isinstance(dec, ColorDecoder) and len(hist) == 60
    assert np.mean(hist[-10:]) < 0.7 * np.mean(hist[:5])


def test_mlp_vgg_pixels_shape() -> None:
    mlp = MLPVGG()
    out = mlp_vgg_pixels(mlp, torch.rand(2, 3, 5, 6))
    assert out.shape == (2, 128, 5, 6)


@pytest.mark.parametrize("mode", ["single_code", "global", "matched"])
def test_transfer_kernel_equals_the_plain_modules(mode: str) -> None:
    from fpgs_flow.style.dense import dc_to_rgb, rgb_to_dc
    from fpgs_flow.style.kernel import TransferKernel
    from fpgs_flow.style.networks import StyleNets

    torch.manual_seed(0)
    nets = StyleNets(MLPVGG.from_vgg(VGGRelu21Weights.from_state_dict(random_vgg_state_dict("adain", 0))), ColorDecoder())
    kernel = TransferKernel(nets, "float32")
    rgb = torch.rand(500, 3)
    f = nets.mlp_vgg(rgb)
    assert torch.allclose(kernel.features(rgb), f, atol=1e-5, rtol=1e-5)
    t = 1 if mode == "single_code" else 7
    mu, sigma = torch.rand(t, 128) * 2, torch.rand(t, 128) + 0.1
    attn = None if mode == "single_code" else torch.softmax(torch.randn(500, t) * 3, dim=1)
    mu_c, sd_c = f.mean(0), f.std(0)
    if mode == "matched":
        row_mean, row_std = torch.rand(t, 128), torch.rand(t, 128) + 0.2
        kernel.set_matched(mu, sigma, row_mean, row_std, eps=0.01)
        mean_c, std_c = attn @ row_mean, attn @ row_std
    else:
        kernel.set_global(mu if attn is not None else mu[0], sigma if attn is not None else sigma[0], mu_c, sd_c, eps=0.01)
        mean_c, std_c = mu_c, sd_c
    mean_w, std_w = (attn @ mu, attn @ sigma) if attn is not None else (mu[0], sigma[0])
    want = rgb_to_dc(nets.decoder(local_adain(f, mean_c, std_c, mean_w, std_w, 0.01)))
    got = kernel.transfer(kernel.features(rgb), attn)
    assert torch.allclose(got, want, atol=1e-4), (got - want).abs().max()
    assert (dc_to_rgb(got) - dc_to_rgb(rgb_to_dc(rgb))).abs().max() > 0.05  # the colours did change
