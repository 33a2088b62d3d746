"""Finding the pretrained weight files of the style networks.

Lookup order for a named weight file:

1. an explicitly configured path (a file, or a folder holding the file);
2. the folder named by the environment variable ``FPGS_FLOW_WEIGHTS``;
3. a download from the canonical URL into the user cache folder, only when a
   URL is known and the machine is online; the sha256 is checked.

If none works, one :class:`WeightsNotFoundError` says how to provide the file.
The weights themselves are never part of the repository.
"""

from __future__ import annotations

import os
import urllib.request
from dataclasses import dataclass
from pathlib import Path

from fpgs_flow.engine.hashing import file_sha256
from fpgs_flow.errors import UnknownNameError

ENV_VAR = "FPGS_FLOW_WEIGHTS"


@dataclass(frozen=True)
class WeightSpec:
    """A known weight file: its file name here, sha256 and where it is published."""

    filename: str
    sha256: str | None
    url: str | None
    description: str


# The FPGS repository publishes these two files as git objects, not release
# assets; the raw URL is the canonical download location of commit b0ca4a6.
_FPGS_RAW = "https://github.com/kaist-ami/FPGS/raw/b0ca4a6/submodules/adain/ckpts/"

KNOWN_WEIGHTS: dict[str, WeightSpec] = {
    "mlp_vgg": WeightSpec(
        "mlp_vgg_relu2_1.pth",
        "bbde1fb737ea5fe856c1cffebcd9bcd149407d786fd99b0a4d526e092dac56f6",
        _FPGS_RAW + "vgg_linear.pth",
        "MLP VGGNet (VGG19 to relu2_1 with summed kernels)",
    ),
    "decoder": WeightSpec(
        "decoder_relu2_1_tcnn.pth",
        "249ab3074e6bc493d933be908c7feb7ccfab1473e1545413bd6ade7ad9f59c6e",
        _FPGS_RAW + "decoder.pth",
        "colour decoder D_VGG (tiny-cuda-nn blob)",
    ),
    "vgg_normalised": WeightSpec(
        "vgg_normalised.pth",
        None,
        "https://github.com/naoto0804/pytorch-AdaIN/releases/download/v0.0.0/vgg_normalised.pth",
        "AdaIN normalised VGG19 (CNN encoder for reference images)",
    ),
}


class WeightsNotFoundError(FileNotFoundError):
    """No weight file could be found or downloaded."""


def sha256_of(path: Path) -> str:
    """A weight file's sha256 (the digest the engine gives any file)."""
    return file_sha256(path)


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "fpgs_flow" / "weights"


def _download(spec: WeightSpec, dest: Path, timeout_s: float) -> Path:
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_suffix(dest.suffix + ".part")
    with urllib.request.urlopen(spec.url, timeout=timeout_s) as r, open(tmp, "wb") as f:  # noqa: S310 (fixed https URL)
        while block := r.read(1 << 20):
            f.write(block)
    if spec.sha256 is not None and sha256_of(tmp) != spec.sha256:
        tmp.unlink(missing_ok=True)
        raise WeightsNotFoundError(f"downloaded {spec.url} but its sha256 does not match {spec.sha256}")
    tmp.replace(dest)
    return dest


def resolve_weight(
    name: str,
    configured: str | os.PathLike | None = None,
    *,
    allow_download: bool = True,
    timeout_s: float = 20.0,
) -> Path:
    """Path of the weight file ``name`` (a key of :data:`KNOWN_WEIGHTS`).

    ``configured`` may be the file itself or a folder holding it under its
    standard file name. A configured path that does not exist is an error
    (it is never silently replaced by another source).
    """
    if name not in KNOWN_WEIGHTS:
        raise UnknownNameError(f"unknown weight {name!r}; known: {', '.join(KNOWN_WEIGHTS)}")
    spec = KNOWN_WEIGHTS[name]
    if configured is not None:
        p = Path(configured).expanduser()
        if p.is_dir():
            p = p / spec.filename
        if not p.is_file():
            raise WeightsNotFoundError(f"configured weight file for {spec.description} not found: {p}")
        return p
    env = os.environ.get(ENV_VAR)
    if env:
        p = Path(env).expanduser() / spec.filename
        if p.is_file():
            return p
    cached = _cache_dir() / spec.filename
    if cached.is_file() and (spec.sha256 is None or sha256_of(cached) == spec.sha256):
        return cached
    if allow_download and spec.url:
        try:
            return _download(spec, cached, timeout_s)
        except WeightsNotFoundError:
            raise
        except OSError:
            pass  # offline: fall through to the explanatory error
    where = f"{ENV_VAR}={env!s}" if env else f"{ENV_VAR} is not set"
    raise WeightsNotFoundError(
        f"{spec.description}: file {spec.filename!r} not found ({where}; download "
        f"{'failed' if spec.url and allow_download else 'disabled'}). Put it in a folder and set "
        f"{ENV_VAR}=<folder>, or pass its path in the configuration"
        + (f"; it is published at {spec.url}" if spec.url else "")
    )


def find_weights_folder() -> Path | None:
    """The weights folder from ``FPGS_FLOW_WEIGHTS`` or ``../shared/weights``
    next to the repository (used by tests and benchmarks), or None."""
    env = os.environ.get(ENV_VAR)
    if env and Path(env).is_dir():
        return Path(env)
    repo = Path(__file__).resolve().parents[2]
    shared = repo.parent / "shared" / "weights"
    return shared if shared.is_dir() else None
