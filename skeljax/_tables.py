"""A table of fields → the object it describes: the check-and-build step of reading a
configuration (`skeljax._config.from_dict`, which owns the names of the built-in types), kept
below the modules whose fields accept such a table themselves (`_anatomy.PosePriorTerm.prior`)."""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from typing import Any


def build(cls: type, fields: Mapping[str, Any], where: str) -> Any:
    """`cls(**fields)`, or a `ValueError` naming `where`: for a field `cls` has not (listing its
    fields), or a construction that fails."""
    params = inspect.signature(cls).parameters
    accepts_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    unknown = [k for k in fields if k not in params]
    if unknown and not accepts_any:
        raise ValueError(f"{where}: {cls.__name__} has no field(s) {unknown}; its fields: {', '.join(params)}")
    try:
        return cls(**fields)
    except TypeError as e:
        raise ValueError(f"{where}: cannot build {cls.__name__}: {e}") from None
