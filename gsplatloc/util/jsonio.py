"""JSON with numpy values and non-finite numbers, one policy for every file we write.

Numpy scalars and arrays become Python numbers and lists, paths become strings, tuples
lists. Non-finite floats are kept as numbers and written as JSON ``Infinity`` / ``NaN``
(what Python's :mod:`json` writes and reads back as ``float('inf')``): an unlocalized
query's error is infinite, not missing (see ``docs/conventions.md``).
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Union

import numpy as np

from .files import atomic_write_text


def to_jsonable(obj: Any) -> Any:
    """``obj`` with every value converted to a type :func:`json.dumps` writes."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_jsonable(dataclasses.asdict(obj))
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj


def dumps_json(obj: Any, indent: Union[int, None] = 2) -> str:
    """JSON text of ``obj`` (see :func:`to_jsonable`)."""
    return json.dumps(to_jsonable(obj), indent=indent)


def write_json(obj: Any, path: Union[str, Path], indent: Union[int, None] = 2) -> Path:
    """Write ``obj`` as JSON to ``path`` atomically (temporary file, then rename)."""
    return atomic_write_text(path, dumps_json(obj, indent=indent))
