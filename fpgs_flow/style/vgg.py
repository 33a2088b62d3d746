"""VGG19 encoders up to relu2_1: the CNN for reference images and the MLP
VGGNet for per-Gaussian colours.

Both are built from one neutral description of the first VGG19 layers,
:class:`VGGRelu21Weights` (an input 1x1 transform, conv1_1, conv1_2, conv2_1),
which can be read from two state-dict layouts:

* AdaIN's ``vgg_normalised.pth`` (``nn.Sequential`` keys ``0`` = the 1x1
  RGB->BGR x255 minus Caffe-mean conv, ``2``, ``5``, ``9`` = the 3x3 convs,
  reflection padding), and
* torchvision's ``vgg19`` (``features.0``, ``features.2``, ``features.5``,
  zero padding, ImageNet mean/std normalisation, folded here into the 1x1
  input transform).

The MLP VGGNet replaces every 3x3 kernel by the sum of its taps (paper eq. for
w^MLP): on a homogeneous region the CNN computes exactly that, so the MLP maps
one RGB value to the relu2_1 feature of a constant-colour image. Pooling is
dropped (it is the identity on constant maps). Input everywhere: RGB in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fpgs_flow.errors import UserInputError
from fpgs_flow.torchfiles import torch_load

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
FEATURE_DIM = 128


@dataclass
class VGGRelu21Weights:
    """The VGG19 parameters needed up to relu2_1."""

    pre_weight: Tensor  # (3, 3): RGB in [0,1] -> network input space
    pre_bias: Tensor  # (3,)
    conv1_1: tuple[Tensor, Tensor]  # (64,3,3,3), (64,)
    conv1_2: tuple[Tensor, Tensor]  # (64,64,3,3), (64,)
    conv2_1: tuple[Tensor, Tensor]  # (128,64,3,3), (128,)
    padding: Literal["reflect", "zeros"]

    @staticmethod
    def from_state_dict(sd: dict[str, Tensor]) -> VGGRelu21Weights:
        """Read either the AdaIN ``vgg_normalised`` or the torchvision ``vgg19`` layout."""
        sd = {k.removeprefix("module."): v.detach().float().cpu() for k, v in sd.items()}
        if "features.0.weight" in sd:
            mean = torch.tensor(IMAGENET_MEAN)
            std = torch.tensor(IMAGENET_STD)
            need = ["features.0", "features.2", "features.5"]
            _check_keys(sd, need, "torchvision vgg19")
            return VGGRelu21Weights(
                pre_weight=torch.diag(1.0 / std),
                pre_bias=-mean / std,
                conv1_1=(sd["features.0.weight"], sd["features.0.bias"]),
                conv1_2=(sd["features.2.weight"], sd["features.2.bias"]),
                conv2_1=(sd["features.5.weight"], sd["features.5.bias"]),
                padding="zeros",
            )
        if "0.weight" in sd:
            _check_keys(sd, ["0", "2", "5", "9"], "AdaIN vgg_normalised")
            if tuple(sd["0.weight"].shape) != (3, 3, 1, 1):
                raise UserInputError(f"AdaIN vgg_normalised: key 0.weight has shape {tuple(sd['0.weight'].shape)}, expected (3, 3, 1, 1)")
            return VGGRelu21Weights(
                pre_weight=sd["0.weight"][:, :, 0, 0],
                pre_bias=sd["0.bias"],
                conv1_1=(sd["2.weight"], sd["2.bias"]),
                conv1_2=(sd["5.weight"], sd["5.bias"]),
                conv2_1=(sd["9.weight"], sd["9.bias"]),
                padding="reflect",
            )
        raise UserInputError(
            "VGG state dict has neither the AdaIN vgg_normalised layout (keys 0.weight, 2.weight, ...) "
            f"nor the torchvision vgg19 layout (features.0.weight, ...); first keys: {list(sd)[:4]}"
        )


def _check_keys(sd: dict[str, Tensor], prefixes: list[str], layout: str) -> None:
    for p in prefixes:
        for suffix in ("weight", "bias"):
            if f"{p}.{suffix}" not in sd:
                raise UserInputError(f"{layout} state dict: missing key {p}.{suffix}")


def load_vgg_state_dict(path: str | Path) -> dict[str, Tensor]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"VGG weights not found: {path}")
    sd = torch_load(path)
    if isinstance(sd, dict) and "state_dict" in sd:
        sd = sd["state_dict"]
    if not isinstance(sd, dict):
        raise UserInputError(f"{path}: expected a state dict, got {type(sd).__name__}")
    return sd


class CNNVGGRelu21(nn.Module):
    """VGG19 up to relu2_1 as a CNN (for reference images).

    ``forward(x)`` takes (B,3,H,W) RGB in [0,1] and returns relu2_1 features
    (B,128,H/2,W/2); ``forward_layers`` also returns relu1_1 and relu1_2.
    ``pooling`` is "max" (AdaIN, FPRF) or "avg" (the official FPGS code).
    """

    def __init__(self, weights: VGGRelu21Weights, pooling: Literal["max", "avg"] = "max") -> None:
        super().__init__()
        self.pre = nn.Conv2d(3, 3, 1)
        self.conv1_1 = nn.Conv2d(3, 64, 3)
        self.conv1_2 = nn.Conv2d(64, 64, 3)
        self.conv2_1 = nn.Conv2d(64, 128, 3)
        with torch.no_grad():
            self.pre.weight.copy_(weights.pre_weight[:, :, None, None])
            self.pre.bias.copy_(weights.pre_bias)
            for conv, (w, b) in ((self.conv1_1, weights.conv1_1), (self.conv1_2, weights.conv1_2), (self.conv2_1, weights.conv2_1)):
                conv.weight.copy_(w)
                conv.bias.copy_(b)
        self.padding = weights.padding
        self.pooling = pooling

    @classmethod
    def from_file(cls, path: str | Path, pooling: Literal["max", "avg"] = "max") -> CNNVGGRelu21:
        return cls(VGGRelu21Weights.from_state_dict(load_vgg_state_dict(path)), pooling)

    def _conv(self, conv: nn.Conv2d, x: Tensor) -> Tensor:
        mode = "reflect" if self.padding == "reflect" else "constant"
        return F.relu(conv(F.pad(x, (1, 1, 1, 1), mode=mode)))

    def forward_layers(self, x: Tensor) -> list[Tensor]:
        h = self.pre(x)
        r11 = self._conv(self.conv1_1, h)
        r12 = self._conv(self.conv1_2, r11)
        pool = F.max_pool2d if self.pooling == "max" else F.avg_pool2d
        r21 = self._conv(self.conv2_1, pool(r12, 2, 2, ceil_mode=True))
        return [r11, r12, r21]

    def forward(self, x: Tensor) -> Tensor:
        return self.forward_layers(x)[-1]


class MLPVGG(nn.Module):
    """MLP VGGNet: RGB in [0,1] (..., 3) -> relu2_1 feature (..., 128).

    Module layout matches the published ``mlp_vgg_relu2_1.pth``
    (``model.0`` input transform, ``model.1/3/5`` summed kernels)."""

    def __init__(self) -> None:
        super().__init__()
        self.model = nn.Sequential(
            nn.Linear(3, 3), nn.Linear(3, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(), nn.Linear(64, FEATURE_DIM), nn.ReLU()
        )

    def forward(self, rgb: Tensor) -> Tensor:
        return self.model(rgb)

    def forward_layers(self, rgb: Tensor) -> list[Tensor]:
        """relu1_1, relu1_2, relu2_1 features (last axis = channels)."""
        m = self.model
        r11 = m[2](m[1](m[0](rgb)))
        r12 = m[4](m[3](r11))
        return [r11, r12, m[6](m[5](r12))]

    @classmethod
    def from_vgg(cls, weights: VGGRelu21Weights) -> MLPVGG:
        """Build by summing each 3x3 kernel over its spatial taps."""
        mlp = cls()
        with torch.no_grad():
            mlp.model[0].weight.copy_(weights.pre_weight)
            mlp.model[0].bias.copy_(weights.pre_bias)
            for idx, (w, b) in zip((1, 3, 5), (weights.conv1_1, weights.conv1_2, weights.conv2_1)):
                mlp.model[idx].weight.copy_(w.sum(dim=(2, 3)))
                mlp.model[idx].bias.copy_(b)
        return mlp

    @classmethod
    def from_file(cls, path: str | Path) -> MLPVGG:
        """Load the published ``mlp_vgg_relu2_1.pth`` (or a VGG19 state dict
        in one of the CNN layouts, converted by kernel summation)."""
        sd = load_vgg_state_dict(path)
        if "model.0.weight" in sd:
            mlp = cls()
            try:
                mlp.load_state_dict({k: v.float() for k, v in sd.items()}, strict=True)
            except RuntimeError as e:
                raise UserInputError(f"{path}: not an MLP VGGNet state dict: {str(e).splitlines()[0]}") from None
            return mlp
        return cls.from_vgg(VGGRelu21Weights.from_state_dict(sd))


def mlp_vgg_pixels(mlp: MLPVGG, image: Tensor) -> Tensor:
    """Apply the MLP VGGNet per pixel to (B,3,H,W) -> (B,128,H,W); the
    stand-in reference encoder when no CNN VGG weights are configured."""
    return mlp(image.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
