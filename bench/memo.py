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
import threading
from collections import OrderedDict
from collections.abc import Callable

import numpy as np

#: Entries kept per function (least recently used dropped first), and their bytes at most.
MAX_ENTRIES = 4096
MAX_BYTES = 32 << 20

_TABLES: dict[str, OrderedDict] = {}
_BYTES: dict[str, int] = {}  # what each table holds, keys and values
_LOCK = threading.Lock()  # one for all tables: a hit is a dict lookup and a copy
#: While :func:`journal` collects: the ``(table, key)`` of each entry added since.
_JOURNAL: list | None = None


def _key(args, kwargs) -> tuple:
    def one(a):
        if isinstance(a, np.ndarray):
            return (a.dtype.str, a.shape, a.tobytes())
        return (type(a).__name__, repr(a))

    return tuple(one(a) for a in args) + tuple((k, one(v)) for k, v in sorted(kwargs.items()))


def _nbytes(key: tuple, value: np.ndarray) -> int:
    return value.nbytes + sum(len(part[-1]) for part in key if isinstance(part[-1], bytes))


def memoized(fn: Callable[..., np.ndarray]) -> Callable[..., np.ndarray]:
    """Keep ``fn``'s results (one array) by its arguments' types and bytes."""
    name = f"{fn.__module__}.{fn.__qualname__}"
    table = _TABLES.setdefault(name, OrderedDict())

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        key = _key(args, kwargs)
        with _LOCK:
            hit = table.get(key)
            if hit is not None:
                table.move_to_end(key)
                return hit.copy()
        out = fn(*args, **kwargs)
        with _LOCK:
            _put(name, table, key, out.copy())
        return out

    return wrapper


def _put(name: str, table: OrderedDict, key: tuple, value: np.ndarray) -> None:
    """Add an entry, then drop the oldest while the table holds too many or too many bytes."""
    if key in table:
        _BYTES[name] -= _nbytes(key, table.pop(key))
    table[key] = value
    _BYTES[name] = _BYTES.get(name, 0) + _nbytes(key, value)
    if _JOURNAL is not None:
        _JOURNAL.append((name, key))
    while len(table) > 1 and (len(table) > MAX_ENTRIES or _BYTES[name] > MAX_BYTES):
        old_key, old = table.popitem(last=False)
        _BYTES[name] -= _nbytes(old_key, old)


def snapshot() -> bytes:
    """Return every table, pickled, for :func:`seed` in another process."""
    with _LOCK:
        return pickle.dumps({k: list(v.items()) for k, v in _TABLES.items()})


def journal() -> None:
    """Start collecting the entries added from now on, for :func:`journaled`."""
    global _JOURNAL
    with _LOCK:
        _JOURNAL = []


def journaled() -> bytes:
    """Return the entries added since :func:`journal` (as :func:`snapshot` does), and stop.

    A sweep's check in worker processes hands back what it computed this way, for the
    runs' workers to start with.
    """
    global _JOURNAL
    with _LOCK:
        added, _JOURNAL = _JOURNAL or [], None
        out: dict[str, list] = {}
        for name, key in added:
            value = _TABLES[name].get(key)
            if value is not None:  # not dropped since
                out.setdefault(name, []).append((key, value))
        return pickle.dumps(out)


def seed(blob: bytes) -> None:
    """Add the entries of a :func:`snapshot` to this process's tables."""
    with _LOCK:
        for name, items in pickle.loads(blob).items():
            table = _TABLES.setdefault(name, OrderedDict())
            for k, v in items[-MAX_ENTRIES:]:
                _put(name, table, k, v)


def clear() -> None:
    """Forget every entry."""
    with _LOCK:
        for name, table in _TABLES.items():
            table.clear()
            _BYTES[name] = 0
