"""The style networks read weight files through fpgs_flow.torchfiles.torch_load:
the published weights still load, and a file torch cannot read is one user error."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from fpgs_flow.errors import UserInputError
from fpgs_flow.style.decoder import ColorDecoder, load_decoder
from fpgs_flow.style.vgg import MLPVGG, CNNVGGRelu21, load_vgg_state_dict
from fpgs_flow.style.weights import find_weights_folder

WEIGHTS = find_weights_folder()
needs_weights = pytest.mark.skipif(
    WEIGHTS is None or not (WEIGHTS / "decoder_relu2_1_tcnn.pth").is_file()
    or not (WEIGHTS / "mlp_vgg_relu2_1.pth").is_file(),
    reason="published weights folder absent",
)


@needs_weights
def test_published_weights_load_through_torch_load() -> None:
    assert WEIGHTS is not None
    dec = load_decoder(WEIGHTS / "decoder_relu2_1_tcnn.pth")
    assert isinstance(dec, ColorDecoder) and dec.hidden.in_features == 128
    sd = load_vgg_state_dict(WEIGHTS / "mlp_vgg_relu2_1.pth")
    assert tuple(sd["model.5.weight"].shape) == (128, 64)
    mlp = MLPVGG.from_file(WEIGHTS / "mlp_vgg_relu2_1.pth")
    with torch.no_grad():
        out = dec(mlp(torch.full((4, 3), 0.5)))
    assert out.shape == (4, 3) and torch.all((out > 0) & (out < 1))


def _junk_files(tmp_path: Path) -> list[Path]:
    empty = tmp_path / "empty.pth"
    empty.write_bytes(b"")
    text = tmp_path / "text.pth"
    text.write_text("these are not weights\n")
    torch.save({"state_dict": {"w": torch.zeros(3)}}, tmp_path / "good.pth")
    truncated = tmp_path / "truncated.pth"
    truncated.write_bytes((tmp_path / "good.pth").read_bytes()[:40])
    return [empty, text, truncated]


@pytest.mark.parametrize("loader", [load_decoder, load_vgg_state_dict, CNNVGGRelu21.from_file, MLPVGG.from_file],
                         ids=["decoder", "vgg_state_dict", "cnn_vgg", "mlp_vgg"])
def test_junk_weight_file_is_one_line_user_error(tmp_path: Path, loader) -> None:
    for junk in _junk_files(tmp_path):
        with pytest.raises(UserInputError) as info:
            loader(junk)
        message = str(info.value)
        assert str(junk) in message and "not a readable torch file" in message
        assert "\n" not in message


def test_random_bytes_are_never_a_raw_torch_error(tmp_path: Path) -> None:
    rng = torch.Generator().manual_seed(0)
    for i in range(40):
        junk = tmp_path / f"random{i}.pth"
        junk.write_bytes(bytes(torch.randint(0, 256, (200,), generator=rng, dtype=torch.uint8).tolist()))
        with pytest.raises(UserInputError, match="not a readable torch file"):
            load_vgg_state_dict(junk)
