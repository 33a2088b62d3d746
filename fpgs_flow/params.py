"""Strict, bounded fields for parameter models (stage params, library options).

YAML gives ints, floats and bools natively, so a count must be an int (not
``true``, not ``1.0e+29``), a real number a finite int or float (not a bool)
and a switch a bool. Each number also carries the bounds of its meaning, so
that a bad value is a one-line error when the pipeline is loaded instead of
a hang, an empty run or a crash deep inside a stage.

Only validation changes: defaults and dumps stay as they were, so cache keys
(``params.model_dump(mode="json")``) do not move.
"""

from __future__ import annotations

import copy
from typing import Annotated, Any, TypeVar

from pydantic import BaseModel, Field

#: iterations, steps and similar loop counts: more would not finish
MAX_STEPS = 10_000_000
#: seeds numpy accepts
MAX_SEED = 2**32 - 1


def int_field(default: Any = ..., **bounds: Any) -> Any:
    """An int field (a bool or a float is an error) with pydantic bounds."""
    return Field(default, strict=True, **bounds)


def float_field(default: Any = ..., **bounds: Any) -> Any:
    """A finite real field: an int or a float, not a bool, NaN or infinity."""
    return Field(default, strict=True, allow_inf_nan=False, **bounds)


def bool_field(default: Any = ..., **kwargs: Any) -> Any:
    """A bool field: ``1`` or ``"yes"`` is an error."""
    return Field(default, strict=True, **kwargs)


def seed_field(default: int = 0) -> Any:
    return int_field(default, ge=0, le=MAX_SEED)


def int_item(**bounds: Any) -> Any:
    """The type of a strict, bounded int inside a list or tuple."""
    return Annotated[int, Field(strict=True, **bounds)]


def float_item(**bounds: Any) -> Any:
    """The type of a strict, finite, bounded real inside a list or tuple."""
    return Annotated[float, Field(strict=True, allow_inf_nan=False, **bounds)]


#: a colour channel (backgrounds)
Channel = float_item(ge=0.0, le=1.0)
#: an RGB colour
RGB = tuple[Channel, Channel, Channel]


def shared(config: type[BaseModel], name: str) -> Any:
    """Field ``name`` of a library config, for a stage model that exposes
    that knob: its type, default, bounds, strictness and description are
    defined once, in the library (``x: int = shared(Config, "x")``).

    A copy: pydantic merges annotation metadata into the FieldInfo it is
    given, which must not touch the library's own field."""
    return copy.deepcopy(config.model_fields[name])


C = TypeVar("C", bound=BaseModel)


def config_from(params: BaseModel, config: type[C]) -> C:
    """The library config ``config`` with the values of the knobs that
    ``params`` exposes (see :func:`shared`); the rest keep their defaults."""
    return config(**params.model_dump(include=set(config.model_fields)))
