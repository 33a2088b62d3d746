"""Render backends: one registry (the pattern of :mod:`fpgs_flow.data.readers`).

Every backend rasterizes the same thing, :class:`Splats`: what
:func:`fpgs_flow.gaussians.render.render` prepares on every backend (world
means and covariances with the instance transforms applied, activated
opacities, and the values to composite: SH colours | camera depth | extra
features). A backend declares, in one ``@render_backend`` call, its name,
the device types whose tensors it takes, whether ``backend="auto"`` may pick
it (and how eagerly), an availability check, and the function that returns
``(image (H, W, D), alpha (H, W), meta)``; ``meta`` holds ``means2d`` (N, 2),
``radii`` (N,) and ``visible`` (N,) for densification.

``"auto"`` picks the available backend of lowest ``rank`` among those that
name the tensors' device type in ``auto``; ``"cpu"`` does the same for CPU
backends. A package adds backends through the ``fpgs_flow.render_backends``
entry-point group (an entry names a module that registers them on import).
docs/gaussians.md ("Adding a render backend") walks through one.
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch

from fpgs_flow.errors import UserInputError
from fpgs_flow.plugins import PluginGroup

from ..camera import Camera
from .projection import Projected, project

ENTRY_POINT_GROUP = "fpgs_flow.render_backends"
#: names that pick a backend rather than name one
CHOICES = ("auto", "cpu")

#: image (H, W, D), alpha (H, W), meta (means2d, radii, visible)
Raster = tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]


@dataclass(frozen=True)
class Splats:
    """One view's Gaussians as every backend receives them."""

    means: torch.Tensor  # (N, 3) world
    covars: torch.Tensor  # (N, 3, 3) world
    opacities: torch.Tensor  # (N,) after the sigmoid; 0 for hidden instances
    values: torch.Tensor  # (N, D): RGB | camera depth | features
    background: torch.Tensor  # (D,): RGB background, zeros past it
    camera: Camera
    near: float = 0.01

    def project(self) -> tuple[Projected, torch.Tensor]:
        """Screen-space projection (the CPU backends' shared first step) and
        the indices of the visible Gaussians."""
        proj = project(self.means, self.covars, self.opacities, self.camera, near=self.near)
        return proj, torch.nonzero(proj.visible, as_tuple=False)[:, 0]


@dataclass(frozen=True)
class RenderBackend:
    name: str
    rasterize: Callable[[Splats], Raster]
    description: str
    #: device types whose tensors it takes (None: any; the backend checks)
    devices: tuple[str, ...] | None = ("cpu",)
    #: device types for which "auto" (and "cpu", for "cpu") may pick it
    auto: tuple[str, ...] = ()
    #: among the candidates of "auto", the lowest rank wins
    rank: int = 100
    available: Callable[[], bool] = lambda: True


_BACKENDS: dict[str, RenderBackend] = {}
_PLUGINS = PluginGroup(ENTRY_POINT_GROUP)


def render_backend(name: str, *, description: str, devices: tuple[str, ...] | None = ("cpu",),
                   auto: tuple[str, ...] = (), rank: int = 100,
                   available: Callable[[], bool] | None = None) -> Callable[[Callable[[Splats], Raster]], Callable[[Splats], Raster]]:
    """Decorator: register ``rasterize(splats) -> (image, alpha, meta)`` as
    the backend ``name`` (see the module docstring for the other fields)."""
    if name in CHOICES or not name.isidentifier():
        raise ValueError(f"render backend name {name!r}: an identifier other than {', '.join(CHOICES)}")

    def register(fn: Callable[[Splats], Raster]) -> Callable[[Splats], Raster]:
        old = _BACKENDS.get(name)
        if old is not None and (old.rasterize.__module__, old.rasterize.__qualname__) != (fn.__module__, fn.__qualname__):
            raise ValueError(f"render backend {name!r} is registered twice ({old.rasterize.__module__} and {fn.__module__})")
        _BACKENDS[name] = RenderBackend(name, fn, description, devices, tuple(auto), rank, available or (lambda: True))
        return fn

    return register


def backends() -> Mapping[str, RenderBackend]:
    """The registry: the built-in backends and those of the entry-point group
    (a plugin that fails to import is left out, and named when a backend
    that is missing is asked for: the others keep working)."""
    _PLUGINS.load()
    return _BACKENDS


def backend_names() -> list[str]:
    """What ``backend=`` accepts: the choices and every registered name."""
    return [*CHOICES, *backends()]


def check_backend_name(name: str) -> str:
    """``name`` when ``backend=`` accepts it; ValueError otherwise (validators)."""
    if name not in backend_names():
        raise UserInputError(f"unknown render backend {name!r}; choose one of {', '.join(backend_names())}"
                             f"{_PLUGINS.failures()}")
    return name


def resolve_backend(backend: str, device: torch.device) -> str:
    """The registered backend that renders tensors on ``device``."""
    check_backend_name(backend)
    table = backends()
    if backend in CHOICES:
        kind = "cpu" if backend == "cpu" else device.type
        candidates = sorted((b for b in table.values() if kind in b.auto), key=lambda b: b.rank)
        usable = [b for b in candidates if b.available()]
        if not usable:
            missing = f" ({', '.join(b.name for b in candidates)}: not installed)" if candidates else " (none is registered)"
            raise UserInputError(f"no render backend for {kind} tensors is available{missing}")
        backend = usable[0].name
    chosen = table[backend]
    if chosen.devices is not None and device.type not in chosen.devices:
        fits = [b.name for b in table.values() if b.devices is None or device.type in b.devices]
        raise UserInputError(f"render backend {backend!r} needs {' or '.join(chosen.devices).upper()} tensors (got {device}); "
                             f"use backend='auto'" + (f" (or one of {', '.join(fits)})" if fits else ""))
    return backend


def rasterize(backend: str, splats: Splats) -> Raster:
    """Rasterize with the backend ``backend`` (a resolved name)."""
    return backends()[backend].rasterize(splats)


# ---------------------------------------------------------------- built-ins

def _numba_available() -> bool:
    return importlib.util.find_spec("numba") is not None


def _meta(proj: Projected) -> dict[str, Any]:
    return {"means2d": proj.means2d, "radii": proj.radii, "visible": proj.visible}


@render_backend("numba", description="fused numba tile kernels (tiles_numba)", auto=("cpu",), rank=10,
                available=_numba_available)
def _numba(s: Splats) -> Raster:
    from .tiles_numba import rasterize_tiles

    proj, idx = s.project()
    image, alpha = rasterize_tiles(proj.means2d[idx], proj.conics[idx], s.opacities[idx], s.values[idx], proj.depths[idx],
                                   proj.bbox[idx], s.camera.width, s.camera.height, s.background)
    return image, alpha, _meta(proj)


@render_backend("torch", description="plain-torch sparse pixel/Gaussian pairs (pairs)", auto=("cpu",), rank=20)
def _torch(s: Splats) -> Raster:
    from .pairs import rasterize_pairs

    proj, idx = s.project()
    image, alpha = rasterize_pairs(proj.means2d[idx], proj.conics[idx], s.opacities[idx], s.values[idx], proj.depths[idx],
                                   proj.bbox[idx], s.camera.width, s.camera.height, s.background)
    return image, alpha, _meta(proj)


@render_backend("dense", description="brute-force reference (dense), tiny scenes only")
def _dense(s: Splats) -> Raster:
    from .dense import rasterize_dense

    proj, idx = s.project()
    image, alpha = rasterize_dense(proj.means2d[idx], proj.conics[idx], s.opacities[idx], s.values[idx], proj.depths[idx],
                                   s.camera.width, s.camera.height, s.background)
    return image, alpha, _meta(proj)


@render_backend("gsplat", description="gsplat's CUDA rasterization (gsplat_backend)", devices=None, auto=("cuda",),
                rank=10, available=lambda: importlib.util.find_spec("gsplat") is not None)
def _gsplat(s: Splats) -> Raster:
    from .gsplat_backend import rasterize_gsplat

    return rasterize_gsplat(s.means, s.covars, s.opacities, s.values, s.camera, s.background, near=s.near)
