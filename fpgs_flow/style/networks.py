"""Loading the style networks and reading reference images (shared by the
stages and the CLI)."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from torch import Tensor

from fpgs_flow.errors import UserInputError
from fpgs_flow.imagefiles import IMAGE_SUFFIXES
from fpgs_flow.semantics.labels import read_label_map

from .decoder import ColorDecoder, load_decoder
from .vgg import CNNVGGRelu21, MLPVGG, mlp_vgg_pixels
from .weights import WeightsNotFoundError, resolve_weight, sha256_of


@dataclass
class StyleNets:
    """The two fixed networks: MLP VGGNet (RGB -> relu2_1) and D_VGG."""

    mlp_vgg: MLPVGG
    decoder: ColorDecoder

    def mlp_fingerprint(self) -> str:
        """Hash of MLP VGGNet's weights: the scene cache's content statistics
        are valid only for the network that computed them."""
        h = hashlib.sha256()
        for k, v in self.mlp_vgg.state_dict().items():
            h.update(k.encode())
            h.update(v.detach().float().cpu().numpy().tobytes())
        return h.hexdigest()[:16]


def load_style_nets(mlp_vgg: str | None = None, decoder: str | None = None, allow_download: bool = True) -> tuple[StyleNets, dict]:
    """MLP VGGNet + D_VGG from configured paths / FPGS_FLOW_WEIGHTS / download."""
    p_mlp = resolve_weight("mlp_vgg", mlp_vgg, allow_download=allow_download)
    p_dec = resolve_weight("decoder", decoder, allow_download=allow_download)
    nets = StyleNets(MLPVGG.from_file(p_mlp).eval(), load_decoder(p_dec).eval())
    return nets, {"mlp_vgg": weight_fact(p_mlp), "decoder": weight_fact(p_dec)}


def weight_fact(path: str | Path) -> str:
    """How a weight file is recorded in artifacts: its name and content digest
    (``mlp_vgg_relu2_1.pth sha256:bbde1fb737ea5fe8``), never the folder it was
    found in, which is a path of the machine that ran the task."""
    return f"{Path(path).name} sha256:{sha256_of(Path(path))[:16]}"


def reference_encoder(
    nets: StyleNets, cnn_vgg: str | None = None, pooling: Literal["max", "avg"] = "max", require_cnn: bool = False
) -> tuple[Callable[[Tensor], Tensor], str]:
    """Encoder of reference images -> relu2_1 maps, and its name for the
    record: the CNN VGG19 when its weights are configured or found, else the
    MLP VGGNet applied per pixel."""
    try:
        path = resolve_weight("vgg_normalised", cnn_vgg, allow_download=False)
    except WeightsNotFoundError:
        if cnn_vgg is not None or require_cnn:
            raise
        return (lambda x: mlp_vgg_pixels(nets.mlp_vgg, x)), "mlp_vgg_per_pixel"
    cnn = CNNVGGRelu21.from_file(path, pooling).eval()
    return cnn, f"cnn_vgg19({Path(path).name},{pooling}pool)"


def read_rgb(path: str | Path, max_side: int | None = None) -> np.ndarray:
    """(H,W,3) uint8 RGB, optionally downscaled so that max(H,W) <= max_side."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"cannot read image {path}")
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if max_side is not None and max(img.shape[:2]) > max_side:
        s = max_side / max(img.shape[:2])
        img = cv2.resize(img, (max(1, round(img.shape[1] * s)), max(1, round(img.shape[0] * s))), interpolation=cv2.INTER_AREA)
    return img


def label_map_for(image_path: str | Path) -> Path | None:
    """The label map of a reference image for the ``labels`` encoder:
    ``<stem>.labels.png`` next to the image, or ``<stem>.png`` in a sibling
    ``semantics/`` folder of the image's folder (the datasets' layout:
    ``.../images/x.png`` and ``.../semantics/x.png``), if present."""
    p = Path(image_path)
    for cand in (p.with_name(p.stem + ".labels.png"), p.parent.parent / "semantics" / (p.stem + ".png")):
        if cand.is_file():
            return cand
    return None


def list_images(folder: str | Path) -> list[Path]:
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"image folder not found: {folder}")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.endswith(".labels.png"))
    if not files:
        raise FileNotFoundError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {folder}")
    return files


def semantic_tokens_fn(encoder: object, dense_grid: tuple[int, int] = (113, 113)) -> Callable[[np.ndarray, np.ndarray | None], np.ndarray]:
    """Adapt a :mod:`fpgs_flow.semantics` encoder to the dictionary's callable.
    Dense encoders (``labels``) are sampled on ``dense_grid``, the DINO token
    grid of FPGS (448 / stride 4), so clustering costs the same for both."""
    if getattr(encoder, "dense", False):
        return lambda image, label_map: encoder.encode(image, label_map, out_size=dense_grid)  # type: ignore[attr-defined]
    return lambda image, label_map: encoder.encode(image, label_map)  # type: ignore[attr-defined]


def dictionary_from_files(
    paths: list[Path],
    semantic_encoder: object | None,
    style_encoder: Callable[[Tensor], Tensor],
    *,
    clusters: int = 10,
    local_weight: float = 0.7,
    seed: int = 0,
    max_side: int | None = 1024,
    progress: Callable[[float, str], None] | None = None,
):
    """Style dictionary of reference image files; ``semantic_encoder=None``
    gives the one-row global dictionary (``semantic: off``). Returns
    (dictionary, cluster maps, timings)."""
    from .dictionary import build_style_dictionary, global_dictionary

    if not paths:
        raise UserInputError("no reference images given")
    images = [read_rgb(p, max_side) for p in paths]
    names = [Path(p).name for p in paths]
    if semantic_encoder is None:
        return global_dictionary(images, style_encoder, names), [], []
    label_maps = []
    for p in paths:
        lp = label_map_for(p)
        if lp is None and getattr(semantic_encoder, "name", "") == "labels":
            raise FileNotFoundError(f"the labels encoder needs a label map for each reference: none for {p} (looked for {Path(p).stem}.labels.png beside it and ../semantics/{Path(p).stem}.png)")
        label_maps.append(read_label_map(lp) if lp is not None else None)
    return build_style_dictionary(
        images, semantic_tokens_fn(semantic_encoder), style_encoder, label_maps=label_maps, sources=names,
        clusters=clusters, local_weight=local_weight, seed=seed, progress=progress,
    )
