"""The parts of the stage contract a stage module declares with: the params
base classes, the stage error, input and output declarations, where an input
comes from, and how a stage function is called (:func:`run_stage`: a project
error becomes the task's one-line failure). :mod:`.stage` re-exports them."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ConfigDict

from fpgs_flow.errors import FpgsFlowError

if TYPE_CHECKING:
    from .stage import StageContext


class NoParams(BaseModel):
    """Parameter model of a stage that takes none."""

    model_config = ConfigDict(extra="forbid")


class StageParams(BaseModel):
    """Base class for stage parameter models: unknown keys are errors."""

    model_config = ConfigDict(extra="forbid")


class StageError(FpgsFlowError, RuntimeError):
    """A stage failed for a reason the user can act on (bad input, missing
    weights). Its message is shown as the one-line error of the task."""


@dataclass(frozen=True)
class Input:
    """An input declaration: the artifact kind it expects (None: any) and
    whether it is required. ``inputs={"store": "gaussians"}`` is short for
    ``Input("gaussians")``; ``Input("gaussians", required=False)`` is optional."""

    kind: str | None = None
    required: bool = True


@dataclass(frozen=True)
class Output:
    """An output declaration: its artifact kind and whether the stage must
    write it. ``outputs={"video.mp4": Output("video", optional=True)}``
    declares an output a stage may leave out (a disabled video): the engine
    does not require it, and a consumer's ``ctx.path``/``ctx.load`` of it
    gives None when it is absent."""

    kind: str
    optional: bool = False


def run_stage(func: Callable[[StageContext[Any]], None], ctx: StageContext[Any]) -> None:
    """Call a stage function; a project error raised inside it becomes the
    task's one-line failure (a :class:`StageError` with the error's first
    line), as does a missing file (its message names it). Other OS errors
    keep their type (the engine words them, naming the path) and anything
    else is a bug that keeps its traceback."""
    try:
        func(ctx)
    except StageError:
        raise
    except (FpgsFlowError, FileNotFoundError) as exc:
        text = str(exc).strip()
        raise StageError(text.splitlines()[0] if text else type(exc).__name__) from exc


@dataclass(frozen=True)
class InputSource:
    """Where an input comes from, as the engine resolved it: the reference
    as written, the upstream output it names (None: the whole artifact) and
    the upstream stage type's outputs with their kinds."""

    ref: str
    output: str | None
    outputs: Mapping[str, str]
    #: the upstream outputs declared optional (absent when not written)
    optional: tuple[str, ...] = ()
