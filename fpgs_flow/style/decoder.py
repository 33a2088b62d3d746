"""The colour decoder D_VGG (relu2_1 feature -> RGB) and its training routine.

Architecture (paper appendix B, official code): Linear(128,128, no bias) ->
ReLU -> Linear(128,3, no bias) -> sigmoid, applied per pixel / per Gaussian.
The published weights are a tiny-cuda-nn FullyFusedMLP parameter blob
(layout: ../shared/weights/README.md); :func:`load_decoder` reads it as well as
this project's own state-dict files written by :func:`save_decoder`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fpgs_flow.errors import UserInputError
from fpgs_flow.torchfiles import torch_load

from ..os_failures import torch_save
from .adain import adain_maps, mean_std_maps

log = logging.getLogger(__name__)

HIDDEN = 128
_TCNN_OUT_ROWS = 16  # tiny-cuda-nn pads the output layer to 16 rows


class ColorDecoder(nn.Module):
    """D_VGG: (..., in_dim) features -> (..., 3) RGB in (0, 1)."""

    def __init__(self, in_dim: int = 128, hidden: int = HIDDEN) -> None:
        super().__init__()
        self.hidden = nn.Linear(in_dim, hidden, bias=False)
        self.out = nn.Linear(hidden, 3, bias=False)

    def forward(self, f: Tensor) -> Tensor:
        return torch.sigmoid(self.out(F.relu(self.hidden(f))))

    def decode_maps(self, fmap: Tensor) -> Tensor:
        """(B,C,H,W) feature maps -> (B,3,H,W) images."""
        return self(fmap.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


def decoder_from_tcnn_params(params: Tensor, in_dim: int = 128, hidden: int = HIDDEN) -> ColorDecoder:
    """Build D_VGG from a flat tiny-cuda-nn parameter vector (row-major
    hidden weight, then the 16-row padded output weight; rows 0..2 = RGB)."""
    params = params.detach().float().cpu().reshape(-1)
    n_hidden = hidden * in_dim
    expected = n_hidden + _TCNN_OUT_ROWS * hidden
    if params.numel() != expected:
        raise UserInputError(f"tiny-cuda-nn decoder blob has {params.numel()} values, expected {expected} ({in_dim}->{hidden}->16)")
    dec = ColorDecoder(in_dim, hidden)
    with torch.no_grad():
        dec.hidden.weight.copy_(params[:n_hidden].reshape(hidden, in_dim))
        dec.out.weight.copy_(params[n_hidden:].reshape(_TCNN_OUT_ROWS, hidden)[:3])
    return dec


def save_decoder(dec: ColorDecoder, path: str | Path, **meta: object) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    torch_save({"fpgs_flow_decoder": 1, "state_dict": dec.state_dict(), "in_dim": dec.hidden.in_features, "meta": dict(meta)}, path)


def load_decoder(path: str | Path) -> ColorDecoder:
    """Load D_VGG from the published tcnn blob or a :func:`save_decoder` file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"decoder weights not found: {path}")
    obj = torch_load(path)
    if isinstance(obj, dict) and "color_net.params" in obj:
        return decoder_from_tcnn_params(obj["color_net.params"])
    if isinstance(obj, dict) and obj.get("fpgs_flow_decoder") == 1:
        dec = ColorDecoder(int(obj["in_dim"]))
        dec.load_state_dict(obj["state_dict"])
        return dec
    keys = list(obj)[:4] if isinstance(obj, dict) else type(obj).__name__
    raise UserInputError(f"{path}: not a D_VGG file (expected key 'color_net.params' or an fpgs-flow decoder file; got {keys})")


# --------------------------------------------------------------------------- training

#: An encoder for training: (B,3,H,W) RGB -> [relu1_1, relu1_2, relu2_1] maps.
LayerEncoder = Callable[[Tensor], list[Tensor]]


def train_decoder(
    encoder: LayerEncoder,
    content: Sequence[Tensor],
    style: Sequence[Tensor],
    *,
    iterations: int = 1000,
    lr: float = 1e-4,
    lr_decay: float = 5e-5,
    batch_size: int = 8,
    crop: int = 64,
    style_weight: float = 10.0,
    content_weight: float = 1.0,
    seed: int = 0,
    init: ColorDecoder | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> tuple[ColorDecoder, list[float]]:
    """Train D_VGG with AdaIN's losses, decoding per pixel.

    For each (content, style) crop pair: t = AdaIN(E(c) upsampled to pixels,
    E(s)); image = D(t); loss = content_weight * MSE(E(image)[relu2_1], t at
    feature resolution) + style_weight * sum over layers of mean/std L2.
    ``content``/``style`` are lists of (3,H,W) float images in [0,1]. The
    encoder is frozen. Returns the decoder and the loss history.
    """
    if not content or not style:
        raise UserInputError("train_decoder needs at least one content and one style image")
    gen = torch.Generator().manual_seed(seed)
    dec = init if init is not None else ColorDecoder()
    with torch.no_grad():
        feat_dim = encoder(content[0][None, :, :crop, :crop])[-1].shape[1]
    if dec.hidden.in_features != feat_dim:
        raise UserInputError(f"encoder gives {feat_dim}-d relu2_1 features, decoder expects {dec.hidden.in_features}")
    opt = torch.optim.Adam(dec.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda it: 1.0 / (1.0 + lr_decay * it))
    history: list[float] = []
    for it in range(iterations):
        c = torch.stack([_random_crop(content, crop, gen) for _ in range(batch_size)])
        s = torch.stack([_random_crop(style, crop, gen) for _ in range(batch_size)])
        with torch.no_grad():
            fc = encoder(c)[-1]
            fs_layers = encoder(s)
            t = adain_maps(fc, fs_layers[-1])
            t_pix = F.interpolate(t, size=c.shape[-2:], mode="bilinear", align_corners=False)
        out = dec.decode_maps(t_pix)
        out_layers = encoder(out)
        loss_c = F.mse_loss(out_layers[-1], t)
        loss_s = out.new_zeros(())
        for fo, fs in zip(out_layers, fs_layers):
            mo, so = mean_std_maps(fo)
            ms, ss = mean_std_maps(fs)
            loss_s = loss_s + F.mse_loss(mo, ms) + F.mse_loss(so, ss)
        loss = content_weight * loss_c + style_weight * loss_s
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        history.append(float(loss.detach()))
        if progress is not None:
            progress(it, history[-1])
    return dec, history


def _random_crop(images: Sequence[Tensor], size: int, gen: torch.Generator) -> Tensor:
    img = images[int(torch.randint(len(images), (1,), generator=gen))]
    _, h, w = img.shape
    if h < size or w < size:
        img = F.interpolate(img[None], size=(max(h, size), max(w, size)), mode="bilinear", align_corners=False)[0]
        _, h, w = img.shape
    y = int(torch.randint(h - size + 1, (1,), generator=gen))
    x = int(torch.randint(w - size + 1, (1,), generator=gen))
    return img[:, y : y + size, x : x + size]
