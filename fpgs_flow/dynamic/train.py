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
                 l2: float = 0.001) -> None:
        self.tracks, self.learn, self.l2 = tracks, learn_corrections, l2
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


def train_4d(views: Sequence[View], init, tracks: BoxTracks, cfg: TrainConfig, extent: float, *,
             learn_corrections: bool = False, checkpoint_path: str | Path | None = None,
             progress: Callable[[float, str], None] | None = None) -> tuple[TrainResult, BoxTracks, BoxHook]:
    """Train static + dynamic Gaussians (``init`` with ``instance_ids``) on
    ``views`` whose cameras carry frame indices; returns the result, the
    (corrected) tracks and the hook."""
    hook = BoxHook(tracks, learn_corrections=learn_corrections)
    result = train(views, init, cfg, extent, checkpoint_path=checkpoint_path, progress=progress, hook=hook)
    return result, hook.corrected_tracks(), hook
