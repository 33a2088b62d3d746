"""DINO ViT-S/8 (and DINOv2 ViT-S/14) feature extractor.

The module tree and parameter names follow the official releases so that
``dino_deitsmall8_300ep_pretrain.pth`` (and ``dinov2_vits14_pretrain.pth``)
load with ``strict=True``: ``cls_token``, ``pos_embed``, ``patch_embed.proj``,
``blocks.<i>.{norm1,attn.qkv,attn.proj,norm2,mlp.fc1,mlp.fc2}``, ``norm``
(DINOv2 adds ``mask_token`` and ``blocks.<i>.ls{1,2}.gamma``).

FPGS's variant: the 8x8 patch embedding runs with stride 4 and 4 pixels of
reflect padding, on a 448x448 ImageNet-normalised input, which gives a
113x113 token grid. Features are the last block's tokens after the final
LayerNorm (class token dropped), averaged with a horizontally flipped pass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from fpgs_flow.errors import UserInputError
from fpgs_flow.torchfiles import torch_load

from .weights import ResolvedWeights, WeightsSpec, resolve_weights

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

DINO_VITS8 = WeightsSpec(
    file_name="dino_deitsmall8_300ep_pretrain.pth",
    url="https://dl.fbaipublicfiles.com/dino/dino_deitsmall8_300ep_pretrain/dino_deitsmall8_300ep_pretrain.pth",
)
DINOV2_VITS14 = WeightsSpec(
    file_name="dinov2_vits14_pretrain.pth",
    url="https://dl.fbaipublicfiles.com/dinov2/dinov2_vits14/dinov2_vits14_pretrain.pth",
)


@dataclass(frozen=True)
class ViTConfig:
    patch_size: int
    #: Training resolution of the checkpoint; fixes the stored pos_embed length.
    pretrain_size: int
    embed_dim: int = 384
    depth: int = 12
    num_heads: int = 6
    mlp_ratio: float = 4.0
    layerscale: bool = False  # DINOv2
    mask_token: bool = False  # DINOv2 (unused at inference, present in the checkpoint)


VITS8 = ViTConfig(patch_size=8, pretrain_size=224)
VITS14 = ViTConfig(patch_size=14, pretrain_size=518, layerscale=True, mask_token=True)


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, embed_dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, embed_dim, kernel_size=patch_size, stride=patch_size)
        self.stride = patch_size
        self.pad = 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.pad:
            x = F.pad(x, (self.pad,) * 4, mode="reflect")
        return F.conv2d(x, self.proj.weight, self.proj.bias, stride=self.stride)


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
        return self.proj(out.transpose(1, 2).reshape(b, n, c))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), 1e-5))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Block(nn.Module):
    def __init__(self, cfg: ViTConfig) -> None:
        super().__init__()
        d = cfg.embed_dim
        self.norm1 = nn.LayerNorm(d, eps=1e-6)
        self.attn = Attention(d, cfg.num_heads)
        self.ls1 = LayerScale(d) if cfg.layerscale else nn.Identity()
        self.norm2 = nn.LayerNorm(d, eps=1e-6)
        self.mlp = Mlp(d, int(d * cfg.mlp_ratio))
        self.ls2 = LayerScale(d) if cfg.layerscale else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class VisionTransformer(nn.Module):
    """Backbone only (no head), parameter names as in the official checkpoints."""

    def __init__(self, cfg: ViTConfig = VITS8) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.embed_dim
        self.patch_embed = PatchEmbed(cfg.patch_size, d)
        grid = cfg.pretrain_size // cfg.patch_size
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        self.pos_embed = nn.Parameter(torch.zeros(1, grid * grid + 1, d))
        if cfg.mask_token:
            self.mask_token = nn.Parameter(torch.zeros(1, d))
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(d, eps=1e-6)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.trunc_normal_(self.cls_token, std=0.02)
        self.apply(_init_linear)

    def set_patch_stride(self, stride: int | None) -> None:
        """FPGS's overlapping patch embedding: stride < patch size with
        ``stride`` pixels of reflect padding (stride 4 on ViT-S/8). ``None``
        restores the non-overlapping embedding."""
        pe = self.patch_embed
        if stride is None or stride == self.cfg.patch_size:
            pe.stride, pe.pad = self.cfg.patch_size, 0
        else:
            pe.stride, pe.pad = int(stride), int(stride)

    def _pos_embed_for(self, gh: int, gw: int) -> torch.Tensor:
        cls_pos, patch_pos = self.pos_embed[:, :1], self.pos_embed[:, 1:]
        n = int(round(math.sqrt(patch_pos.shape[1])))
        if (gh, gw) == (n, n):
            return self.pos_embed
        grid = patch_pos.reshape(1, n, n, -1).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, size=(gh, gw), mode="bicubic", align_corners=False)
        return torch.cat([cls_pos, grid.permute(0, 2, 3, 1).reshape(1, gh * gw, -1)], dim=1)

    def forward_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """(B,3,H,W) normalised images -> (B, gh, gw, D) last-layer patch tokens after the final norm."""
        t = self.patch_embed(x)
        b, d, gh, gw = t.shape
        t = t.flatten(2).transpose(1, 2)
        t = torch.cat([self.cls_token.expand(b, -1, -1), t], dim=1) + self._pos_embed_for(gh, gw)
        for blk in self.blocks:
            t = blk(t)
        t = self.norm(t)
        return t[:, 1:].reshape(b, gh, gw, d)


def _init_linear(m: nn.Module) -> None:
    if isinstance(m, nn.Linear):
        nn.init.trunc_normal_(m.weight, std=0.02)
        if m.bias is not None:
            nn.init.zeros_(m.bias)


def token_grid(size: tuple[int, int], patch: int, stride: int | None) -> tuple[int, int]:
    """Token grid of an input of ``size`` (H, W) for the given patch and stride."""
    if stride is None or stride == patch:
        return size[0] // patch, size[1] // patch
    return (size[0] + 2 * stride - patch) // stride + 1, (size[1] + 2 * stride - patch) // stride + 1


def load_vit(path: str, cfg: ViTConfig = VITS8) -> VisionTransformer:
    """Build the backbone and load a state dict strictly (official key names)."""
    with torch.device("meta"):  # no wasted random init; tensors come from the file
        model = VisionTransformer(cfg)
    state = torch_load(path)
    if isinstance(state, dict) and "teacher" in state and "pos_embed" not in state:
        raise UserInputError(f"{path}: this is a full DINO training checkpoint; use the backbone-only *_pretrain.pth file")
    try:
        model.load_state_dict(state, strict=True, assign=True)
    except RuntimeError as e:
        first = str(e).splitlines()[0:2]
        raise UserInputError(f"{path}: not a {cfg.patch_size}-patch ViT-S state dict with official key names ({' '.join(first)})") from None
    return model.eval()


class DinoEncoder:
    """Semantic encoder ``dino_vits8`` / ``dinov2_vits14``: image -> token-grid features."""

    dense = False  # token grid; needs guided upsampling to image resolution

    def __init__(
        self,
        name: str = "dino_vits8",
        weights: str | None = None,
        *,
        allow_download: bool = False,
        stride: int | None = 4,
        input_size: tuple[int, int] = (448, 448),
        flip_average: bool = True,
        device: str = "cpu",
    ) -> None:
        if name == "dino_vits8":
            spec, cfg = DINO_VITS8, VITS8
        elif name == "dinov2_vits14":
            spec, cfg = DINOV2_VITS14, VITS14
        else:
            raise UserInputError(f"unknown DINO encoder {name!r}; expected dino_vits8 or dinov2_vits14")
        self.name = name
        self.dim = cfg.embed_dim
        self.resolved: ResolvedWeights = resolve_weights(spec, weights, allow_download=allow_download)
        self.model = load_vit(str(self.resolved.path), cfg).to(device)
        self.stride = stride
        self.model.set_patch_stride(stride)
        self.input_size = tuple(input_size)
        self.flip_average = flip_average
        self.device = device

    def info(self) -> dict:
        return {
            "encoder": self.name,
            "weights_file": self.resolved.path.name,
            "weights_sha256": self.resolved.sha256,
            "weights_source": self.resolved.source,
            "stride": self.stride,
            "input_size": list(self.input_size),
            "flip_average": self.flip_average,
        }

    def grid(self) -> tuple[int, int]:
        return token_grid(self.input_size, self.model.cfg.patch_size, self.stride)

    @torch.no_grad()
    def encode(self, image: np.ndarray, label_map: np.ndarray | None = None) -> np.ndarray:
        """(H,W,3) uint8 RGB -> (gh, gw, 384) float32 token features."""
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"expected an (H,W,3) RGB image, got shape {image.shape}")
        x = torch.from_numpy(np.ascontiguousarray(image)).to(self.device).permute(2, 0, 1)[None].float() / 255.0
        x = F.interpolate(x, size=self.input_size, mode="bilinear", align_corners=False, antialias=True)
        mean = torch.tensor(IMAGENET_MEAN, device=x.device).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, device=x.device).view(1, 3, 1, 1)
        x = (x - mean) / std
        if self.flip_average:
            both = self.model.forward_tokens(torch.cat([x, x.flip(-1)], dim=0))
            feats = 0.5 * (both[0] + both[1].flip(1))
        else:
            feats = self.model.forward_tokens(x)[0]
        return feats.float().cpu().numpy()
