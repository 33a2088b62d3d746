"""Training a time-variant scene with the 3DGS trainer of :mod:`fpgs_flow.recon`.

The recon trainer does the Gaussians, densification and losses; this module
only supplies a :class:`fpgs_flow.recon.trainer.TrainHook` that hands each
training view the boxes of its frame and, optionally, learns a small
correction per annotated box (VEGS): a rotation (axis-angle), a log-scale and
a translation, all in the box's object frame, so the corrected box is
``obj_to_world @ delta``. They have their own Adam (lr 0.005) and an L2
penalty (weight 0.001) that keeps them near the annotation.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from ..recon.trainer import TrainConfig, TrainResult, train
from ..recon.views import View
from .boxes import BoxTracks


def _skew(v: torch.Tensor) -> torch.Tensor:
    z = torch.zeros((), dtype=v.dtype)
    return torch.stack([torch.stack([z, -v[2], v[1]]), torch.stack([v[2], z, -v[0]]),
                        torch.stack([-v[1], v[0], z])])


def delta_matrix(rot: torch.Tensor, log_scale: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
    """4x4 object-space correction [R(rot) diag(exp(log_scale)) | trans]."""
    r = torch.linalg.matrix_exp(_skew(rot))
    top = torch.cat([r * torch.exp(log_scale)[None, :], trans[:, None]], dim=1)
    return torch.cat([top, torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=rot.dtype)], dim=0)


class BoxHook:
    """Per-view instance transforms, with optional learnable box corrections."""

    def __init__(self, tracks: BoxTracks, learn_corrections: bool = False, lr: float = 0.005,
                 l2: float = 0.001, world_units: bool = True, cube_margin: float | None = 0.0,
                 view_dependent_instances: bool = False) -> None:
        self.tracks, self.learn, self.l2 = tracks, learn_corrections, l2
        #: False: instance colours are SH DC only (higher bands held at 0)
        self.view_dependent = view_dependent_instances
        #: instance means are kept in [-0.5 - margin, 0.5 + margin]^3 (None: free)
        self.cube_margin = cube_margin
        #: box sizes (world length of the unit cube's axes) per instance, for
        #: world-unit densification and position steps (``axis_factors``)
        self.world_units = world_units
        self.box_sizes = {i: box_size(t.obj_to_world) for i, t in tracks.tracks.items()}
        self.params: dict[int, torch.nn.Parameter] = {}
        if learn_corrections and tracks.tracks:
            # one row per annotated box: rot(3) log_scale(3) trans(3)
            self.params = {i: torch.nn.Parameter(torch.zeros(len(t.frames), 9, dtype=torch.float64))
                           for i, t in tracks.tracks.items()}
            self.opt = torch.optim.Adam(list(self.params.values()), lr=lr)
        self._used: list[torch.Tensor] = []

    def _delta(self, inst: int, frame: float) -> torch.Tensor:
        tr = self.tracks.tracks[inst]
        j = int(np.clip(np.searchsorted(tr.frames, frame + 1e-9, side="right") - 1, 0, len(tr.frames) - 1))
        row = self.params[inst][j]
        self._used.append(row)
        return delta_matrix(row[:3], row[3:6], row[6:])

    def transforms(self, view: View):  # type: ignore[no-untyped-def]
        frame = view.camera.frame_index
        if frame is None:
            raise ValueError(f"view {view.frame_id}: a 4D scene needs frame indices on its views")
        base = self.tracks.transforms_at(float(frame))
        self._used = []
        if not self.learn:
            return base
        return {i: torch.as_tensor(m) @ self._delta(i, float(frame)) for i, m in base.items()}

    def axis_factors(self, instance_ids: torch.Tensor) -> torch.Tensor | None:
        """(N, 3) world length of a unit step along each axis of every
        Gaussian's frame: the box size for instance Gaussians (unit cube),
        1 for static ones. The trainer compares densification scales in the
        world with it and divides position steps by it, so instance
        Gaussians move and split as static ones of the same world size do."""
        if not self.world_units or not self.box_sizes:
            return None
        f = torch.ones(len(instance_ids), 3)
        for i, size in self.box_sizes.items():
            sel = instance_ids == int(i)
            if bool(sel.any()):
                f[sel] = torch.as_tensor(size, dtype=torch.float32)
        return f

    def constrain(self, params: dict[str, torch.Tensor], instance_ids: torch.Tensor) -> None:
        """After each optimizer step: instance Gaussians stay in their box
        (means clamped to the unit cube plus ``cube_margin``), so an object
        cannot grow floaters outside the box that moves it; without
        ``view_dependent_instances`` their SH bands above DC stay 0. A
        passing car is seen from very different directions in only a few
        frames: view-dependent colour lets each of them be fitted by
        semi-transparent Gaussians at wrong depths, which held-out frames
        then expose."""
        sel = instance_ids >= 0
        if not bool(sel.any()):
            return
        if self.cube_margin is not None:
            lim = 0.5 + float(self.cube_margin)
            m = params["means"]
            m[sel] = m[sel].clamp(-lim, lim)
        if not self.view_dependent and params["sh_rest"].shape[1] > 0:
            params["sh_rest"][sel] = 0.0

    def regularizer(self) -> torch.Tensor | None:
        if not self.learn or not self._used:
            return None
        return self.l2 * torch.stack([(r * r).sum() for r in self._used]).sum().float()

    def step(self) -> None:
        if self.learn and self.params:
            self.opt.step()
            self.opt.zero_grad(set_to_none=True)

    def state_dict(self) -> dict:
        if not self.learn or not self.params:
            return {}
        return {"params": {i: p.detach().clone() for i, p in self.params.items()}, "opt": self.opt.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        if not state or not self.learn:
            return
        with torch.no_grad():
            for i, v in state["params"].items():
                self.params[int(i)].copy_(v)
        self.opt.load_state_dict(state["opt"])

    def corrected_tracks(self) -> BoxTracks:
        """The tracks with every annotated box replaced by its corrected box."""
        if not self.learn or not self.params:
            return self.tracks
        boxes = {}
        with torch.no_grad():
            for i, tr in self.tracks.tracks.items():
                d = torch.stack([delta_matrix(r[:3], r[3:6], r[6:]) for r in self.params[i]]).numpy()
                boxes[i] = tr.obj_to_world @ d
        return self.tracks.with_boxes(boxes)

    def correction_magnitudes(self) -> dict[str, float]:
        if not self.learn or not self.params:
            return {}
        allp = torch.cat([p.detach() for p in self.params.values()])
        return {"rotation_rad_max": float(allp[:, :3].norm(dim=1).max()),
                "log_scale_max": float(allp[:, 3:6].abs().max()),
                "translation_box_units_max": float(allp[:, 6:].norm(dim=1).max())}


def box_size(obj_to_world: np.ndarray) -> np.ndarray:
    """(3,) mean world length of the box axes (column norms of the 3x3 part)
    over an instance's annotated boxes."""
    m = np.asarray(obj_to_world, np.float64).reshape(-1, 4, 4)
    return np.linalg.norm(m[:, :3, :3], axis=1).mean(axis=0)


def dynamic_view_repeats(views: Sequence[View], tracks: BoxTracks, weight: float, max_repeats: int = 4) -> list[int]:
    """How often each view enters a training epoch: ``1 + round(weight *
    f / mean f)`` (at most ``max_repeats``), f the fraction of its pixels
    inside projected boxes (mean over the views that see a box), so views
    where the moving objects are large are drawn more often. ``weight`` 0:
    every view once."""
    from .metrics import box_mask

    if weight <= 0 or not tracks.tracks:
        return [1] * len(views)
    frac = []
    for v in views:
        frame = v.camera.frame_index
        tf = tracks.transforms_at(float(frame)) if frame is not None else {}
        frac.append(float(box_mask(v.camera, tf).mean()) if tf else 0.0)
    f = np.asarray(frac)
    if not (f > 0).any():
        return [1] * len(views)
    rel = f / f[f > 0].mean()
    return [int(min(max_repeats, 1 + round(weight * r))) for r in rel]


def train_4d(views: Sequence[View], init, tracks: BoxTracks, cfg: TrainConfig, extent: float, *,
             learn_corrections: bool = False, checkpoint_path: str | Path | None = None,
             progress: Callable[[float, str], None] | None = None, world_units: bool = True,
             cube_margin: float | None = 0.0, view_dependent_instances: bool = False,
             dynamic_view_weight: float = 0.0) -> tuple[TrainResult, BoxTracks, BoxHook]:
    """Train static + dynamic Gaussians (``init`` with ``instance_ids``) on
    ``views`` whose cameras carry frame indices; returns the result, the
    (corrected) tracks and the hook. ``world_units``: instance Gaussians
    densify and move in world units (see :meth:`BoxHook.axis_factors`);
    ``cube_margin``: instance means stay in the unit cube plus this margin
    (None: unconstrained); ``dynamic_view_weight``: draw views with large
    boxes more often (:func:`dynamic_view_repeats`)."""
    hook = BoxHook(tracks, learn_corrections=learn_corrections, world_units=world_units, cube_margin=cube_margin,
                   view_dependent_instances=view_dependent_instances)
    reps = dynamic_view_repeats(views, tracks, dynamic_view_weight)
    views = [v for v, r in zip(views, reps) for _ in range(r)]
    result = train(views, init, cfg, extent, checkpoint_path=checkpoint_path, progress=progress, hook=hook)
    return result, hook.corrected_tracks(), hook
