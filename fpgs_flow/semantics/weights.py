"""Locating pretrained encoder weights: configured path, a weights folder from
the environment, or a download from the official URL (cached), hash-recorded.

The lookup order is fixed so runs are reproducible: an explicit path wins; then
``$FPGS_FLOW_WEIGHTS/<file name>``; then the download cache
(``$FPGS_FLOW_CACHE`` or ``~/.cache/fpgs_flow/weights``); then, only when
downloads are allowed, the official URL. Whatever file is used, its SHA-256 is
returned so that stages can record it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from fpgs_flow.engine.hashing import file_sha256
from fpgs_flow.errors import UserInputError

WEIGHTS_ENV = "FPGS_FLOW_WEIGHTS"
CACHE_ENV = "FPGS_FLOW_CACHE"


@dataclass(frozen=True)
class WeightsSpec:
    """Where a pretrained file lives officially."""

    file_name: str
    url: str
    #: Expected SHA-256 when known; None means "record whatever is found".
    sha256: str | None = None


@dataclass(frozen=True)
class ResolvedWeights:
    path: Path
    sha256: str
    source: str  # "path" | "env" | "cache" | "download"


def sha256_of(path: Path) -> str:
    """A weight file's sha256 (the digest the engine gives any file)."""
    return file_sha256(path)


def cache_dir() -> Path:
    root = os.environ.get(CACHE_ENV)
    return Path(root) / "weights" if root else Path.home() / ".cache" / "fpgs_flow" / "weights"


def _how_to_provide(spec: WeightsSpec) -> str:
    return (
        f"weights {spec.file_name} not found: set the encoder's weights path in pipeline.yaml, "
        f"or put the file in the folder named by ${WEIGHTS_ENV}, or allow the download from {spec.url}"
    )


def _checked(path: Path, spec: WeightsSpec, source: str) -> ResolvedWeights:
    digest = sha256_of(path)
    if spec.sha256 is not None and digest != spec.sha256:
        raise UserInputError(f"{path}: SHA-256 {digest} does not match the expected {spec.sha256} for {spec.file_name}")
    return ResolvedWeights(path=path, sha256=digest, source=source)


def resolve_weights(spec: WeightsSpec, path: str | Path | None = None, *, allow_download: bool = False) -> ResolvedWeights:
    """Find the weights file for ``spec``; raise FileNotFoundError with a one-line
    how-to when it is nowhere to be found."""
    if path is not None:
        p = Path(path).expanduser()
        if not p.is_file():
            raise FileNotFoundError(f"weights path {p} does not exist; {_how_to_provide(spec)}")
        return _checked(p, spec, "path")
    env = os.environ.get(WEIGHTS_ENV)
    if env:
        p = Path(env).expanduser() / spec.file_name
        if p.is_file():
            return _checked(p, spec, "env")
    cached = cache_dir() / spec.file_name
    if cached.is_file():
        return _checked(cached, spec, "cache")
    if allow_download:
        import torch.hub

        cached.parent.mkdir(parents=True, exist_ok=True)
        tmp = cached.with_suffix(cached.suffix + ".part")
        try:
            torch.hub.download_url_to_file(spec.url, str(tmp), progress=False)
        except Exception as e:  # offline machines end here
            tmp.unlink(missing_ok=True)
            raise FileNotFoundError(f"download of {spec.url} failed ({type(e).__name__}: {e}); {_how_to_provide(spec)}") from None
        resolved = _checked(tmp, spec, "download")
        tmp.replace(cached)
        return ResolvedWeights(path=cached, sha256=resolved.sha256, source="download")
    raise FileNotFoundError(_how_to_provide(spec))
