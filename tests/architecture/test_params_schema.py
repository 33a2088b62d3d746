"""One schema per knob (issue 18): a stage's params model takes the knobs of
the library config it hands them to (the same field definitions), and the
``fpgs-flow stylize`` options come from the same model."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import BaseModel
from pydantic.fields import FieldInfo
from typer.testing import CliRunner

from fpgs_flow.cli.app import app
from fpgs_flow.cli.modeloptions import field_help
from fpgs_flow.engine.config import PipelineError, load_pipeline
from fpgs_flow.evaluation.evaluate import EvalOptions
from fpgs_flow.gaussians.far import FarOptions
from fpgs_flow.recon.config import TrainConfig
from fpgs_flow.semantics.ae_config import AETrainConfig
from fpgs_flow.style.options import StylizeOptions
from stages.augment_dataset import AugmentFramesParams
from stages.autoencoder import AutoencoderParams
from stages.baseline2d import Baseline2DParams
from stages.evaluate import EvaluateParams
from stages.reconstruct import ReconstructParams, TrainingParams
from stages.reconstruct_4d import Reconstruct4DParams
from stages.render_frames import RenderFramesParams
from stages.stylize import StyleSceneCacheParams, StylizeParams
from support.sample_pipeline import _with_param

#: stage params model -> the library config its knobs are handed to
EXPOSES: dict[type[BaseModel], type[BaseModel]] = {
    TrainingParams: TrainConfig, ReconstructParams: TrainConfig, Reconstruct4DParams: TrainConfig,
    StylizeParams: StylizeOptions, StyleSceneCacheParams: StylizeOptions, Baseline2DParams: StylizeOptions,
    AutoencoderParams: AETrainConfig, EvaluateParams: EvalOptions,
    AugmentFramesParams: FarOptions, RenderFramesParams: FarOptions,
}


def _definition(f: FieldInfo) -> tuple:
    return (f.annotation, f.get_default(call_default_factory=True), f.description, repr(f.metadata), f.is_required())


@pytest.mark.parametrize("stage_model", list(EXPOSES), ids=lambda m: m.__name__)
def test_every_knob_a_stage_shares_with_its_library_config_is_one_definition(stage_model: type[BaseModel]) -> None:
    config = EXPOSES[stage_model]
    common = set(stage_model.model_fields) & set(config.model_fields)
    assert common, f"{stage_model.__name__} exposes none of {config.__name__}'s knobs"
    differ = [n for n in sorted(common)
              if _definition(stage_model.model_fields[n]) != _definition(config.model_fields[n])]
    assert not differ, f"{stage_model.__name__} redefines {config.__name__}'s {differ}"


def test_the_stage_models_expose_the_knobs_they_did() -> None:
    # cache keys hold params.model_dump(): the same names, no library-only field added
    assert set(TrainingParams.model_fields) & set(TrainConfig.model_fields) == {
        "iterations", "seed", "sh_degree", "background", "densify_from", "densify_until", "densify_every",
        "densify_grad_threshold", "opacity_reset_every", "sh_increase_every", "max_gaussians", "checkpoint_every",
        "time_budget_s"}
    assert "lr_means_init" not in ReconstructParams.model_fields
    assert set(StylizeOptions.model_fields) <= set(StylizeParams.model_fields)
    assert set(AutoencoderParams.model_fields) == set(AETrainConfig.model_fields) - {"frames_per_step"} | {"holdout_every"}


def test_the_libraries_get_the_stage_values_and_their_own_defaults() -> None:
    p = ReconstructParams(iterations=800, sh_increase_every=200, densify_until=650, opacity_reset_every=0,
                          background=(1.0, 0.5, 0.0), time_budget_s=2.5)
    cfg = p.train_config()
    assert (cfg.iterations, cfg.sh_increase_every, cfg.densify_until, cfg.opacity_reset_every) == (800, 200, 650, 0)
    assert cfg.background == (1.0, 0.5, 0.0) and cfg.time_budget_s == 2.5
    assert cfg.lr_means_init == TrainConfig().lr_means_init and cfg.schedule_offset == 0
    ae = AutoencoderParams(epochs=2, min_steps=120, max_pixels_per_step=2048, seed=7).train_config()
    assert ae == AETrainConfig(epochs=2, min_steps=120, max_pixels_per_step=2048, seed=7, frames_per_step=1)


def test_library_configs_are_strict_and_bounded_too() -> None:
    for bad in ({"iterations": True}, {"iterations": 0}, {"background": (2.0, 0.0, 0.0)}):
        with pytest.raises(ValueError):
            TrainConfig(**bad)
    for bad in ({"iterations": 1.0}, {"temperature": float("nan")}, {"semantic": 1}):
        with pytest.raises(ValueError):
            StylizeOptions(**bad)
    with pytest.raises(ValueError):
        AETrainConfig(epochs=0)


def _cli(args: list[str]):
    return CliRunner().invoke(app, args, env={"COLUMNS": "300", "TERMINAL_WIDTH": "300"})


def test_stylize_help_shows_the_models_help_bounds_and_defaults() -> None:
    r = _cli(["stylize", "--help"])
    assert r.exit_code == 0, r.output
    text = " ".join(r.output.split())
    for name in ("iterations", "temperature", "precision"):
        info = StylizeOptions.model_fields[name]
        assert field_help(info) in text, name
        assert f"[default: {info.default}]" in text, name
    assert "(1 <= x <= 1000)" in text and "(0 < x <= 1000000.0)" in text


@pytest.mark.parametrize("key,value", [("iterations", 0), ("iterations", 1001), ("temperature", 0.0)])
def test_a_bad_cli_value_gets_the_message_a_bad_pipeline_value_gets(sample: Path, tmp_path: Path,  # noqa: F811
                                                                    key: str, value: object) -> None:
    with pytest.raises(PipelineError) as exc:
        load_pipeline(_with_param(sample, "stylize", key, value))
    yaml_msg = str(exc.value).split(f".params.{key}: ", 1)[1]
    for cmd in (["stylize", "--style", "x.png"], ["scribble", "--manifest", "m", "--view", "0", "--autoencoder", "a"]):
        r = _cli([*cmd, "--scene", str(tmp_path / "none"), "--out", str(tmp_path / "o"), f"--{key}", str(value)])
        assert r.exit_code == 2, r.output
        assert r.output.strip().splitlines() == [f"error: --{key}: {yaml_msg}"]
    assert not (tmp_path / "o").exists()


def test_the_shared_configs_keep_stage_and_cli_imports_free_of_torch() -> None:
    # the engine imports every stage module and the CLI builds its options at start-up
    code = ("import sys; import stages.reconstruct, stages.reconstruct_4d, stages.autoencoder, stages.stylize, "
            "stages.evaluate, stages.baseline2d, fpgs_flow.cli.app; print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[2])
    assert out.stdout.strip() == "False", out.stderr
