"""Streamed stylisation over real Gaussian stores against the dense equations."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from fpgs_flow.gaussians.layout import SH_C0
from fpgs_flow.gaussians.store import GaussianStore
from fpgs_flow.style.decoder import load_decoder
from fpgs_flow.style.dense import stylize_dense
from fpgs_flow.style.dictionary import global_dictionary
from fpgs_flow.style.networks import StyleNets
from fpgs_flow.style.options import StylizeOptions
from fpgs_flow.style.scene_cache import build_scene_cache
from fpgs_flow.style.transfer import stylize_store
from fpgs_flow.style.vgg import MLPVGG, mlp_vgg_pixels
from fpgs_flow.style.weights import find_weights_folder
from support.style_models import make_store, random_dictionary, random_nets

WEIGHTS = find_weights_folder()
needs_weights = pytest.mark.skipif(
    WEIGHTS is None or not (WEIGHTS / "decoder_relu2_1_tcnn.pth").is_file(), reason="published weights folder absent"
)






def random_ae_decoder(seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    dims = [16, 512, 512, 384]
    layers: list[torch.nn.Module] = []
    for a, b in zip(dims[:-1], dims[1:]):
        layers += [torch.nn.Linear(a, b), torch.nn.ReLU()]
    return torch.nn.Sequential(*layers[:-1]).eval()




@pytest.mark.parametrize("content_stats", ["global", "matched"])
def test_streamed_equals_dense(tmp_path: Path, content_stats: str) -> None:
    n = 3000
    store = make_store(tmp_path / "in", n, chunk_rows=256)
    nets, ae, d = random_nets(), random_ae_decoder(), random_dictionary(12)
    opts = StylizeOptions(iterations=2, temperature=5.0, content_stats=content_stats)
    with torch.no_grad():
        cache = build_scene_cache(store, tmp_path / "cache", nets=nets, ae_decode=ae, rank=None, chunk_rows=256)
        out, report = stylize_store(store, tmp_path / "out", d, nets, cache=cache, options=opts, chunk_rows=256,
                                    ply_path=tmp_path / "s.ply")
        arr = store.read(["sh_dc", "opacity_logits", "latents"])
        dense = stylize_dense(torch.from_numpy(arr["sh_dc"]), torch.from_numpy(arr["opacity_logits"]),
                              torch.from_numpy(arr["latents"]), d, nets, ae, opts)
    got = out.read(["sh_dc"])["sh_dc"]
    diff = np.abs(got - dense.numpy()).max()
    assert diff <= 1e-4, diff
    assert np.abs(got - arr["sh_dc"]).max() > 0.1  # something actually changed
    assert report.used_cached_stats and report.n == n and len(report.pass_seconds) == 2
    # the input store is untouched; other fields are copied verbatim
    np.testing.assert_array_equal(GaussianStore.open(tmp_path / "in").read(["sh_dc"])["sh_dc"], arr["sh_dc"])
    np.testing.assert_array_equal(out.read(["sh_rest"])["sh_rest"], store.read(["sh_rest"])["sh_rest"])
    from plyfile import PlyData

    ply = PlyData.read(str(tmp_path / "s.ply"))["vertex"]
    assert ply.count == n and "f_rest_8" in ply.data.dtype.names
    np.testing.assert_allclose(ply["f_dc_1"], got[:, 1])
    np.testing.assert_allclose(ply["f_rest_3"], store.read(["sh_rest"])["sh_rest"][:, 0, 1])  # channel-major


@pytest.mark.parametrize("content_stats", ["global", "matched"])
def test_bfloat16_precision_stays_close_to_the_dense_float32_equations(tmp_path: Path, content_stats: str) -> None:
    n = 2000
    store = make_store(tmp_path / "in", n, chunk_rows=256, seed=5)
    nets, ae, d = random_nets(2), random_ae_decoder(2), random_dictionary(12, seed=3)
    opts = StylizeOptions(iterations=2, temperature=5.0, content_stats=content_stats, precision="bfloat16")
    with torch.no_grad():
        cache = build_scene_cache(store, tmp_path / "cache", nets=nets, ae_decode=ae, rank=None, chunk_rows=256)
        out, report = stylize_store(store, tmp_path / "out", d, nets, cache=cache, options=opts, chunk_rows=256)
        arr = store.read(["sh_dc", "opacity_logits", "latents"])
        dense = stylize_dense(torch.from_numpy(arr["sh_dc"]), torch.from_numpy(arr["opacity_logits"]),
                              torch.from_numpy(arr["latents"]), d, nets, ae, opts.model_copy(update={"precision": "float32"}))
    rgb = lambda dc: np.clip(SH_C0 * dc + 0.5, 0, 1)  # noqa: E731
    err = np.abs(rgb(out.read(["sh_dc"])["sh_dc"]) - rgb(dense.numpy()))
    assert report.precision == "bfloat16"
    assert err.mean() < 4e-3 and err.max() < 0.03, (err.mean(), err.max())  # bfloat16 has 8 significant bits
    assert err.max() > 1e-4  # and is not silently float32 (which stays within 1e-5)
    assert np.abs(rgb(dense.numpy()) - rgb(arr["sh_dc"])).mean() > 20 * err.mean()  # the change dwarfs the error


def test_without_cached_stats_and_global_mode_match_dense(tmp_path: Path) -> None:
    store = make_store(tmp_path / "in", 1000, chunk_rows=128, seed=3)
    nets = random_nets(1)
    d1 = random_dictionary(1, seed=2)
    opts = StylizeOptions(iterations=3, semantic=False, zero_sh_rest=True, opacity_threshold=0.3)
    with torch.no_grad():
        out, report = stylize_store(store, tmp_path / "out", d1, nets, options=opts)
        arr = store.read(["sh_dc", "opacity_logits"])
        dense = stylize_dense(torch.from_numpy(arr["sh_dc"]), torch.from_numpy(arr["opacity_logits"]), None, d1, nets, None, opts)
    assert not report.used_cached_stats and not report.semantic
    assert np.abs(out.read(["sh_dc"])["sh_dc"] - dense.numpy()).max() <= 1e-4
    assert not out.read(["sh_rest"])["sh_rest"].any()


@pytest.mark.parametrize("template_scene", ["own", "other"])
def test_ply_from_the_scene_template_equals_a_fresh_export(tmp_path: Path, template_scene: str) -> None:
    from fpgs_flow.gaussians.ply import export_ply

    store = make_store(tmp_path / "in", 1000, chunk_rows=128, seed=3)
    # the scene's own .ply, or one of another scene with as many Gaussians (then the .ply is exported from the store)
    export_ply(store if template_scene == "own" else make_store(tmp_path / "b", 1000, chunk_rows=128, seed=4),
               tmp_path / "template.ply")
    opts = StylizeOptions(iterations=2, semantic=False, zero_sh_rest=True)
    with torch.no_grad():
        out, _ = stylize_store(store, tmp_path / "out", random_dictionary(1, seed=2), random_nets(1), options=opts,
                               ply_path=tmp_path / "out.ply", ply_template=tmp_path / "template.ply")
    export_ply(out, tmp_path / "fresh.ply")
    assert (tmp_path / "out.ply").read_bytes() == (tmp_path / "fresh.ply").read_bytes()


def test_low_rank_cache_is_close_and_records_variance(tmp_path: Path) -> None:
    store = make_store(tmp_path / "in", 2000, chunk_rows=512, seed=5)
    nets, ae, d = random_nets(), random_ae_decoder(), random_dictionary(10, seed=4)
    opts = StylizeOptions(temperature=20.0)
    with torch.no_grad():
        cache = build_scene_cache(store, tmp_path / "c", nets=nets, ae_decode=ae, rank=32, dtype="float16")
        out, _ = stylize_store(store, tmp_path / "o", d, nets, cache=cache, options=opts)
        arr = store.read(["sh_dc", "opacity_logits", "latents"])
        dense = stylize_dense(*(torch.from_numpy(arr[k]) for k in ("sh_dc", "opacity_logits", "latents")), d, nets, ae, opts)
    ev = cache.group.attrs["explained_variance"]
    assert 0.5 < ev < 1.0  # random AE + random latents: far from low-rank, a hard case
    err = np.abs(SH_C0 * (out.read(["sh_dc"])["sh_dc"] - dense.numpy())).mean()
    change = np.abs(SH_C0 * (dense.numpy() - arr["sh_dc"])).mean()
    print(f"rank-32 colour error {err:.4f}, stylisation change {change:.4f}, explained {ev:.3f}")
    assert err < 0.1 * change


def test_semantic_needs_cache(tmp_path: Path) -> None:
    store = make_store(tmp_path / "in", 100, chunk_rows=64)
    with pytest.raises(ValueError, match="scene cache"):
        stylize_store(store, tmp_path / "o", random_dictionary(3), random_nets())


def _published_nets() -> StyleNets:
    return StyleNets(MLPVGG.from_file(WEIGHTS / "mlp_vgg_relu2_1.pth"), load_decoder(WEIGHTS / "decoder_relu2_1_tcnn.pth"))


def _scene_colours(n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    base = np.array([[0.55, 0.55, 0.6], [0.3, 0.5, 0.25], [0.6, 0.45, 0.35]])
    return np.clip(base[rng.integers(0, 3, n)] + rng.normal(0, 0.08, (n, 3)), 0.02, 0.98)


@needs_weights
def test_own_render_as_reference_keeps_colours(tmp_path: Path) -> None:
    n = 4096
    colours = _scene_colours(n)
    store = make_store(tmp_path / "in", n, chunk_rows=1024, colours=colours)
    store.write_rows(0, {"opacity_logits": np.full(n, 5, np.float32)})
    nets = _published_nets()
    enc = lambda x: mlp_vgg_pixels(nets.mlp_vgg, x)  # noqa: E731
    render = (colours.reshape(64, 64, 3) * 255).round().astype(np.uint8)  # the scene seen as an image
    warm = np.clip(render.astype(np.float32) * np.array([1.25, 1.0, 0.7]) + np.array([25, 5, 0]), 0, 255).astype(np.uint8)
    with torch.no_grad():
        out_self, _ = stylize_store(store, tmp_path / "self", global_dictionary([render], enc), nets,
                                    options=StylizeOptions(semantic=False))
        out_warm, _ = stylize_store(store, tmp_path / "warm", global_dictionary([warm], enc), nets,
                                    options=StylizeOptions(semantic=False))
    rgb0 = colours
    rgb_self = np.clip(SH_C0 * out_self.read(["sh_dc"])["sh_dc"] + 0.5, 0, 1)
    rgb_warm = np.clip(SH_C0 * out_warm.read(["sh_dc"])["sh_dc"] + 0.5, 0, 1)
    assert np.abs(rgb_self - rgb0).mean() < 0.08
    ratio = lambda c: float(np.mean(c[:, 0] / np.maximum(c[:, 2], 1e-3)))  # noqa: E731
    assert ratio(rgb_warm) > ratio(rgb0) * 1.15
    assert np.abs(rgb_warm - rgb0).mean() > np.abs(rgb_self - rgb0).mean()


def test_matched_moments_are_the_per_part_statistics_under_hard_attention() -> None:
    from fpgs_flow.style.adain import MatchedMoments

    g = torch.Generator().manual_seed(0)
    part = torch.randint(0, 3, (500,), generator=g)
    f = torch.randn(500, 8, generator=g) + part[:, None].float() * 5.0  # parts with different content means
    attn = torch.nn.functional.one_hot(part, 4).float()  # row 3 is attended by nobody
    mm = MatchedMoments.empty(4, 8)
    for s in range(0, 500, 64):  # chunked accumulation
        mm = mm.add(attn[s:s + 64], f[s:s + 64])
    fallback_mean, fallback_std = torch.full((8,), -1.0), torch.full((8,), 2.0)
    mean, std = mm.finalize(fallback_mean, fallback_std)
    for k in range(3):
        torch.testing.assert_close(mean[k], f[part == k].mean(0), atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(std[k], f[part == k].std(0, unbiased=True), atol=1e-5, rtol=1e-5)
    assert torch.equal(mean[3], fallback_mean) and torch.equal(std[3], fallback_std)
    # with these statistics each part's AdaIN output has exactly its style mean
    style_mean = torch.randn(4, 8, generator=g)
    out = (f - attn @ mean) / (attn @ std + 0.01) * 1.0 + attn @ style_mean
    for k in range(3):
        torch.testing.assert_close(out[part == k].mean(0), style_mean[k], atol=1e-4, rtol=1e-4)
