"""The training schedule of the semantic autoencoder, :class:`AETrainConfig`
(used by :mod:`.autoencoder`): no torch here, so the ``autoencoder`` stage,
whose params are :class:`AESchedule`'s knobs, imports it lightly."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, model_validator

from ..params import MAX_STEPS, float_field, int_field, seed_field


class AESchedule(BaseModel):
    """The knobs of the training schedule a pipeline sets: the ``autoencoder``
    stage's params are these (by inheritance, flat in pipeline.yaml). Strict:
    pass Python numbers."""

    model_config = ConfigDict(extra="forbid")
    epochs: int = int_field(5, ge=1, le=100_000)
    lr: float = float_field(1e-3, gt=0, le=10)
    cos_weight: float = float_field(1.0, ge=0, description="weight of the (1 - cosine) loss term beside the MSE")
    pixels_per_frame: int = int_field(8192, ge=1, le=100_000_000, description=(
        "pixels drawn per frame per epoch, uniformly over the whole frame and without replacement "
        "(not crops: see fpgs_flow.semantics.autoencoder)"))
    max_pixels_per_step: int = int_field(8192, ge=1, le=100_000_000, description=(
        "cap on pixels per step (random subset of the frames' pixels), bounds step time"))
    min_steps: int = int_field(300, ge=0, le=MAX_STEPS, description=(
        "small scenes have few frames: run extra epochs until at least this many steps"))
    latent_dim: int = int_field(16, ge=1, le=4096)
    seed: int = seed_field()
    max_steps: int | None = int_field(None, ge=1, le=MAX_STEPS, description=(
        "cap on the optimiser steps (unset: one step per frame per epoch): a long drive's epochs then draw each "
        "step's pixels from several frames, so the steps stop growing with the frame count"))

    @model_validator(mode="after")
    def _steps(self) -> AESchedule:
        if self.max_steps is not None and self.min_steps > self.max_steps:
            raise ValueError(f"min_steps {self.min_steps} is above max_steps {self.max_steps}")
        return self


class AETrainConfig(AESchedule):
    """The whole training schedule: the pipeline's knobs and those only
    library callers set."""

    frames_per_step: int = int_field(1, ge=1, le=1_000_000, description="frames whose pixels form one optimiser step")
