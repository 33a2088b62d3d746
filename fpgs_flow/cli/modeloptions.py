"""Command-line options that are fields of a library config (e.g.
:class:`fpgs_flow.style.options.StylizeOptions`): default, help and bounds
come from the model's field, and the value is validated by the model, so a
bad ``--iterations`` is refused with the message a bad ``iterations:`` in
pipeline.yaml gets."""

from __future__ import annotations

from typing import Annotated, Any, NoReturn

import typer
from pydantic import BaseModel, TypeAdapter, ValidationError
from pydantic.fields import FieldInfo

from .error_boundary import fail

def option_name(field: str) -> str:
    return "--" + field.replace("_", "-")


def field_bounds(info: FieldInfo) -> str:
    """The field's numeric bounds: ``1 <= x <= 1000``, ``x > 0`` ('' when none)."""
    low = high = None
    for meta in info.metadata:
        for attr, op in (("ge", ">="), ("gt", ">")):
            if getattr(meta, attr, None) is not None:
                low = (op, getattr(meta, attr))
        for attr, op in (("le", "<="), ("lt", "<")):
            if getattr(meta, attr, None) is not None:
                high = (op, getattr(meta, attr))
    if low and high:
        return f"{low[1]} {low[0].replace('>', '<')} x {high[0]} {high[1]}"
    bound = low or high
    return f"x {bound[0]} {bound[1]}" if bound else ""


def field_help(info: FieldInfo) -> str:
    """The field's description followed by its bounds."""
    bounds = field_bounds(info)
    return " ".join(p for p in (info.description or "", f"({bounds})" if bounds else "") if p)


def model_option(model: type[BaseModel], field: str) -> Any:
    """A typer option ``--field-name`` for ``model``'s field: its default and
    help. Its value is checked by the field as the option is parsed (so a bad
    value is named before a missing option or any work), and by
    :func:`validated` with the others."""
    info = model.model_fields[field]
    check = TypeAdapter(Annotated[info.annotation, info])

    def _check(value: Any) -> Any:
        try:
            return check.validate_python(value)
        except ValidationError as exc:
            raise typer.BadParameter(exc.errors()[0]["msg"]) from None

    return typer.Option(info.get_default(call_default_factory=True), option_name(field), help=field_help(info),
                        callback=_check)


def validated(model: type[BaseModel], **values: Any) -> BaseModel:
    """``model(**values)``, or exit with one line naming the option and what
    is wrong with it (the message pipeline.yaml's loader gives)."""
    try:
        return model(**values)
    except ValidationError as exc:
        _refuse(exc)


def _refuse(exc: ValidationError) -> NoReturn:
    err = exc.errors()[0]
    loc = err["loc"][0] if err["loc"] else ""
    name = option_name(loc) if isinstance(loc, str) else str(loc)
    fail(f"{name}: {err['msg']}", code=2)
