"""The style package's layout contracts (issue 18): one library function per
artifact layout, the store clone that links unchanged chunks, the stages'
error boundary (user errors in one line, library bugs with their traceback)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from fpgs_flow.engine import StageContext, StageError
from fpgs_flow.errors import UserInputError
from fpgs_flow.gaussians.store import GaussianStore
from fpgs_flow.semantics.autoencoder import (
    SemanticAutoencoder,
    autoencoder_file,
    load_autoencoder,
    save_autoencoder,
)
from fpgs_flow.style.dictionary import StyleDictionary, dictionary_global_code
from fpgs_flow.style.options import StylizeOptions
from fpgs_flow.style.scene_cache import build_scene_cache
from fpgs_flow.style.transfer import stylize_store
from support.style_models import make_store, random_dictionary, random_nets


def test_one_image_suffix_list_in_engine_order() -> None:
    import fpgs_flow.imagefiles as imagefiles
    import fpgs_flow.style.networks as networks

    assert imagefiles.IMAGE_SUFFIXES == (".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif", ".tiff")
    assert networks.IMAGE_SUFFIXES is imagefiles.IMAGE_SUFFIXES


def test_autoencoder_file_of_artifact_folder_file_and_other_folders(tmp_path: Path) -> None:
    torch.manual_seed(0)
    ae = SemanticAutoencoder(latent_dim=4)
    art = tmp_path / "artifact"
    art.mkdir()
    save_autoencoder(ae, art / "autoencoder.pt")
    save_autoencoder(SemanticAutoencoder(latent_dim=8), art / "a_other.pt")  # sorts first: the stage's file still wins
    assert autoencoder_file(art) == art / "autoencoder.pt"
    assert autoencoder_file(art / "a_other.pt") == art / "a_other.pt"
    assert load_autoencoder(art).latent_dim == 4
    (tmp_path / "user" / "nested").mkdir(parents=True)
    save_autoencoder(ae, tmp_path / "user" / "nested" / "scene_ae.pt")
    assert autoencoder_file(tmp_path / "user") == tmp_path / "user" / "nested" / "scene_ae.pt"
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no autoencoder file"):
        autoencoder_file(tmp_path / "empty")


def test_dictionary_global_code_weights_rows_by_pixel_fraction() -> None:
    d = random_dictionary(3)
    d.pixel_fraction = np.array([0.5, 0.25, 0.25])
    mu, sigma = dictionary_global_code(d)
    torch.testing.assert_close(mu, 0.5 * d.mu[0] + 0.25 * d.mu[1] + 0.25 * d.mu[2])
    torch.testing.assert_close(sigma, 0.5 * d.sigma[0] + 0.25 * d.sigma[1] + 0.25 * d.sigma[2])
    one = random_dictionary(1)
    assert torch.equal(dictionary_global_code(one)[0], one.mu[0])


def test_dictionary_loads_from_artifact_folder_and_names_a_corrupt_one(tmp_path: Path) -> None:
    d = random_dictionary(4)
    d.save(tmp_path / "art" / "dictionary")
    assert torch.equal(StyleDictionary.load(tmp_path / "art").mu, d.mu)
    (tmp_path / "art" / "dictionary" / "dictionary.npz").write_bytes(b"not a zip")
    with pytest.raises(UserInputError, match="not a readable style dictionary"):
        StyleDictionary.load(tmp_path / "art")


def test_clone_for_rewrite_links_unchanged_chunks_and_leaves_source_alone(tmp_path: Path) -> None:
    src = make_store(tmp_path / "in", 600, chunk_rows=128)
    before = src.read()
    out = src.clone_for_rewrite(tmp_path / "out", {"sh_dc"})
    src_files = {p.relative_to(src.path) for p in Path(src.path).rglob("*") if p.is_file()}
    out_files = {p.relative_to(tmp_path / "out") for p in (tmp_path / "out").rglob("*") if p.is_file()}
    chunks = {p for p in src_files if p.parts[0] == "sh_dc" and p.name != "zarr.json"}
    assert chunks and not (chunks & out_files)  # the rewritten array's chunks are left out
    assert out_files == src_files - chunks
    for rel in out_files:
        linked = os.stat(Path(src.path) / rel).st_ino == os.stat(tmp_path / "out" / rel).st_ino
        assert linked == (rel.name != "zarr.json" and len(rel.parts) > 1), rel  # metadata copied, chunks linked
    out.write_rows(0, {"sh_dc": np.zeros((600, 3), np.float32)})
    after = GaussianStore.open(src.path).read()
    for k, v in before.items():
        assert np.array_equal(after[k], v), k
    assert np.array_equal(out.read(["means"])["means"], before["means"])


def test_clone_for_rewrite_replaces_a_store_but_not_a_user_folder(tmp_path: Path) -> None:
    src = make_store(tmp_path / "in", 300, chunk_rows=128)
    src.clone_for_rewrite(tmp_path / "again", {"sh_dc"})
    src.clone_for_rewrite(tmp_path / "again", {"sh_dc"})  # its own earlier output is replaced
    user = tmp_path / "mine"
    user.mkdir()
    (user / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not a Gaussian store"):
        src.clone_for_rewrite(user, {"sh_dc"})
    assert (user / "notes.txt").read_text() == "keep me"


def test_stylize_report_content_mean_is_one_number(tmp_path: Path) -> None:
    store = make_store(tmp_path / "in", 500, chunk_rows=128)
    _, report = stylize_store(store, tmp_path / "out", random_dictionary(1), random_nets(),
                              options=StylizeOptions(iterations=1, semantic=False))
    assert isinstance(report.content_mean_before, float) and np.isfinite(report.content_mean_before)


def test_too_few_opaque_gaussians_is_a_user_error(tmp_path: Path) -> None:
    store = make_store(tmp_path / "in", 300, chunk_rows=128)
    with pytest.raises(UserInputError, match="opacity_threshold"):
        stylize_store(store, tmp_path / "out", random_dictionary(1), random_nets(),
                      options=StylizeOptions(iterations=1, semantic=False, opacity_threshold=0.999999))


def _stylize_ctx(tmp_path: Path, dictionary: Path, scene_cache: Path | None = None) -> StageContext:
    import stages.stylize as st

    inputs = {"store": tmp_path / "scene", "dictionary": dictionary}
    if scene_cache is not None:
        inputs["scene_cache"] = scene_cache
    ctx = StageContext(stage_name="stylize", params=st.StylizeParams(iterations=1, write_ply=False), inputs=inputs,
                       out_dir=tmp_path / "out", partition={"style": "s"})
    ctx.out_dir.mkdir(exist_ok=True)
    return ctx


@pytest.fixture
def no_weights_needed(monkeypatch: pytest.MonkeyPatch) -> None:
    import fpgs_flow.style.networks as networks

    monkeypatch.setattr(networks, "load_style_nets", lambda *a, **k: (random_nets(), {"mlp_vgg": "x", "decoder": "y"}))


def test_stylize_stage_bad_inputs_are_one_line_stage_errors(tmp_path: Path, no_weights_needed: None) -> None:
    import stages.stylize as st

    store = make_store(tmp_path / "scene", 400, chunk_rows=128)
    random_dictionary(3).save(tmp_path / "dict" / "dictionary")
    with pytest.raises(StageError, match="style dictionary file missing"):
        st.stylize(_stylize_ctx(tmp_path, tmp_path / "nowhere"))
    # a cache whose semantic features do not match the dictionary's keys (384-d)
    with torch.no_grad():
        build_scene_cache(store, tmp_path / "cache" / "cache", nets=None, ae_decode=lambda z: z.float()[:, :8], rank=None)
    with pytest.raises(StageError, match="dictionary keys are 384-d but the scene's semantic features are 8-d") as e:
        st.stylize(_stylize_ctx(tmp_path, tmp_path / "dict", tmp_path / "cache"))
    assert "\n" not in str(e.value) and e.value.__suppress_context__


def test_stylize_stage_keeps_library_bugs(tmp_path: Path, no_weights_needed: None, monkeypatch: pytest.MonkeyPatch) -> None:
    import fpgs_flow.style.transfer as transfer
    import stages.stylize as st

    make_store(tmp_path / "scene", 200, chunk_rows=128)
    random_dictionary(1).save(tmp_path / "dict" / "dictionary")

    def buggy(*args: object, **kwargs: object) -> None:
        raise KeyError("sh_dc")  # a lookup bug inside the library, not bad input

    monkeypatch.setattr(transfer, "stylize_store", buggy)
    with pytest.raises(KeyError, match="sh_dc"):
        st.stylize(_stylize_ctx(tmp_path, tmp_path / "dict"))
