"""Closed sets of names as `typing.Literal` types, checked where a record is made.

A field annotated with a ``Literal`` (``backend: Backend``) takes one of its names only;
`check_choices` (called by the record's ``__post_init__``) raises `InputError` naming the field, the
value and the choices. The tuple of the choices, for argparse and loops, is ``typing.get_args`` of
the same type, so the two cannot drift.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, Literal

from riskprep.errors import InputError


def check_choices(record: Any) -> None:
    """Raise `InputError` for the first ``Literal``-typed field of the dataclass ``record`` whose
    value is not one of the choices."""
    hints = typing.get_type_hints(type(record))
    for f in dataclasses.fields(record):
        tp = hints[f.name]
        if typing.get_origin(tp) is not Literal:
            continue
        value, allowed = getattr(record, f.name), typing.get_args(tp)
        if value not in allowed:
            raise InputError(
                f"{type(record).__name__}.{f.name} must be one of {', '.join(allowed)}, "
                f"got {value!r}"
            )
