"""The 3DGS training schedule, :class:`TrainConfig`: no torch here, so the
stages that expose its knobs (``fpgs_flow.params.shared``) import it lightly.
Used by :mod:`.model` and :mod:`.trainer`."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from ..params import MAX_STEPS, RGB, float_field, int_field, seed_field


class TrainSchedule(BaseModel):
    """The knobs of :class:`TrainConfig` a pipeline sets: the reconstruct
    stages' params are these (by inheritance, flat in pipeline.yaml). Strict:
    callers pass Python numbers (int()/float() of numpy ones), as
    pipeline.yaml does."""

    model_config = ConfigDict(extra="forbid")

    iterations: int = int_field(3000, ge=1, le=MAX_STEPS)
    seed: int = seed_field()
    sh_degree: int = int_field(3, ge=0, le=3)
    sh_increase_every: int = int_field(1000, ge=0, le=MAX_STEPS)
    background: RGB = (0.0, 0.0, 0.0)
    # Densification (INRIA defaults, in iterations).
    densify_from: int = int_field(500, ge=0, le=MAX_STEPS)
    densify_until: int = int_field(15000, ge=0, le=MAX_STEPS)
    densify_every: int = int_field(100, ge=1, le=MAX_STEPS)
    densify_grad_threshold: float = float_field(2e-4, gt=0)
    opacity_reset_every: int = int_field(3000, ge=0, le=MAX_STEPS, description="0: never")
    max_gaussians: int = int_field(2_000_000, ge=1, le=1_000_000_000)
    checkpoint_every: int = int_field(500, ge=0, le=MAX_STEPS, description="0: only at the end")
    time_budget_s: float = float_field(0.0, ge=0, description="stop early (with a checkpoint) after this many seconds; 0: no limit")

    def train_config(self, **more: object) -> TrainConfig:
        """The trainer's config: these knobs' values, library defaults (or ``more``) for the rest."""
        return TrainConfig.model_validate({**self.model_dump(include=set(TrainSchedule.model_fields)), **more})


class TrainConfig(TrainSchedule):
    """The whole training schedule: the knobs of :class:`TrainSchedule` and
    the library-only ones, which check bounds only."""

    lambda_dssim: float = Field(0.2, ge=0, le=1)
    # Learning rates (INRIA defaults); positions are scaled by the scene extent.
    lr_means_init: float = Field(1.6e-4, gt=0)
    lr_means_final: float = Field(1.6e-6, gt=0)
    lr_sh_dc: float = Field(2.5e-3, ge=0)
    lr_sh_rest: float = Field(2.5e-3 / 20, ge=0)
    lr_opacity: float = Field(0.05, ge=0)
    lr_scales: float = Field(5e-3, ge=0)
    lr_quats: float = Field(1e-3, ge=0)
    percent_dense: float = Field(0.01, gt=0, le=1)
    min_opacity: float = Field(0.005, ge=0, le=1)
    max_screen_size: float = Field(20.0, gt=0)
    # Fine-tuning Gaussians trained elsewhere (a block from a global prior):
    # the iterations they already had, so the position learning rate carries
    # on the decay of one run of schedule_offset + iterations instead of
    # starting high again, and the SH degree they already reached.
    schedule_offset: int = Field(0, ge=0)
    initial_sh_degree: int = Field(0, ge=0, le=3)
