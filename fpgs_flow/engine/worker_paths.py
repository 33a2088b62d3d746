"""Where a worker sees the client's files.

A task carries the client's absolute paths (its artifact folder, inputs, the
dataset root). A dask worker that mounts the workspace or the dataset at
another place sets ``FPGS_FLOW_PATH_MAP`` to ``CLIENT=WORKER`` prefix pairs,
separated by ``os.pathsep`` (e.g. ``/home/me/city=/mnt/city``); every path of
a task that starts with a client prefix is read and written under the
worker's. Artifacts themselves hold no absolute paths, so nothing else needs
mapping.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from typing import Any

ENV = "FPGS_FLOW_PATH_MAP"


def parse_path_map(text: str | None) -> list[tuple[str, str]]:
    """``"A=B:C=D"`` -> [(A, B), (C, D)], longest client prefix first;
    ValueError naming the bad pair."""
    pairs = []
    for item in (text or "").split(os.pathsep):
        if not item.strip():
            continue
        src, sep, dst = item.partition("=")
        if not sep or not src.startswith("/") or not dst.startswith("/"):
            raise ValueError(f"{ENV}: {item!r} is not CLIENT_PATH=WORKER_PATH (both absolute)")
        pairs.append((src.rstrip("/") or "/", dst.rstrip("/") or "/"))
    return sorted(pairs, key=lambda p: -len(p[0]))


def map_path(value: str, pairs: list[tuple[str, str]]) -> str:
    for src, dst in pairs:
        if value == src or value.startswith(src + "/"):
            return dst + value[len(src):]
    return value


def map_paths(value: Any, pairs: list[tuple[str, str]]) -> Any:
    """Every string in ``value`` (nested dicts, lists) mapped by prefix."""
    if isinstance(value, str):
        return map_path(value, pairs)
    if isinstance(value, Mapping):
        return {k: map_paths(v, pairs) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(map_paths(v, pairs) for v in value)
    return value


def localize(spec: Any) -> Any:
    """A task spec with its file locations mapped by this process's
    ``FPGS_FLOW_PATH_MAP`` (the spec itself when it is unset)."""
    pairs = parse_path_map(os.environ.get(ENV))
    if not pairs:
        return spec
    return dataclasses.replace(
        spec, base=map_path(spec.base, pairs), artifact_dir=map_path(spec.artifact_dir, pairs),
        params=map_paths(spec.params, pairs), inputs=map_paths(spec.inputs, pairs), dataset=map_paths(spec.dataset, pairs),
        partition_files=map_paths(spec.partition_files, pairs))
