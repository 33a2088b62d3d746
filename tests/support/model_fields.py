"""Walking pydantic models for the schema-wide fault tests: every model
nested in a model's fields, and the plain types an annotation is made of."""

from __future__ import annotations

import typing

from pydantic import BaseModel


def leaf_types(annotation: object) -> list[object]:
    """The types ``annotation`` is built from (``Annotated``, unions and
    generics unwrapped): ``list[int] | None`` gives ``[int, NoneType]``."""
    args = typing.get_args(annotation)
    if typing.get_origin(annotation) is typing.Annotated:
        return leaf_types(args[0])
    return [t for a in args for t in leaf_types(a)] if args else [annotation]


def nested_models(model: type[BaseModel], seen: set | None = None) -> list[type[BaseModel]]:
    """``model`` and every model nested in its fields, each once."""
    seen = set() if seen is None else seen
    if model in seen:
        return []
    seen.add(model)
    out = [model]
    for f in model.model_fields.values():
        for t in leaf_types(f.annotation):
            if isinstance(t, type) and issubclass(t, BaseModel):
                out += nested_models(t, seen)
    return out
