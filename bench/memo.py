"""Results of pure numerical functions, kept for the process and handed to its workers.

A sweep builds every point's controllers twice: once when the config is checked (in the
parent, so that a bad setting fails before any run) and once more in the run itself,
usually in a worker process. The expensive part of a build is a pure function of a few
arrays (the Laguerre Gramian's square-root factor), so :func:`memoized` keeps its results
by the exact bytes of its arguments, and a worker pool starts with the parent's tables
(:func:`snapshot`, :func:`seed`). A hit returns a copy of the very array that was computed:
the numbers cannot differ from a fresh call's.
"""

from __future__ import annotations

import functools
import pickle
from collections import OrderedDict
from collections.abc import Callable

import numpy as np

#: Entries kept per function (least recently used dropped first).
MAX_ENTRIES = 4096

_TABLES: dict[str, OrderedDict] = {}


def _key(args) -> tuple:
    return tuple((a.dtype.str, a.shape, a.tobytes()) if isinstance(a, np.ndarray) else
                 (type(a).__name__, repr(a)) for a in args)


def memoized(fn: Callable[..., np.ndarray]) -> Callable[..., np.ndarray]:
    """Keep ``fn``'s results (one array) by its positional arguments' types and bytes."""
    name = f"{fn.__module__}.{fn.__qualname__}"
    table = _TABLES.setdefault(name, OrderedDict())

    @functools.wraps(fn)
    def wrapper(*args):
        key = _key(args)
        hit = table.get(key)
        if hit is not None:
            table.move_to_end(key)
            return hit.copy()
        out = fn(*args)
        table[key] = out.copy()
        if len(table) > MAX_ENTRIES:
            table.popitem(last=False)
        return out

    return wrapper


def snapshot() -> bytes:
    """Return every table, pickled, for :func:`seed` in another process."""
    return pickle.dumps({k: list(v.items()) for k, v in _TABLES.items()})


def seed(blob: bytes) -> None:
    """Add the entries of a :func:`snapshot` to this process's tables."""
    for name, items in pickle.loads(blob).items():
        table = _TABLES.setdefault(name, OrderedDict())
        for k, v in items[-MAX_ENTRIES:]:
            table[k] = v


def clear() -> None:
    """Forget every entry."""
    for table in _TABLES.values():
        table.clear()
