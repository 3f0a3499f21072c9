"""QP back ends by name.

Each back end is a class set up for a fixed ``(P, G)`` (see :mod:`bench.qp.problem`);
``setup(name, P, G, R, **options)`` builds one. Options are the back end's own
keyword arguments, checked when the workspace is built.
"""

from __future__ import annotations

import inspect
from collections.abc import MutableMapping
from functools import cache, partial

import numpy as np

from bench.qp.hildreth import HildrethWorkspace
from bench.qp.problem import QP, QPResult, Workspace


class _Backends(MutableMapping):
    """The back ends by name: ``hildreth``, and the qpsolvers ones once they are asked for.

    qpsolvers (with OSQP's and jinja2's imports, 70 ms) is imported when a name other
    than ``hildreth`` is looked up, or the names are listed, not before: a sweep of
    Hildreth's runs, its parent and its fork server, never needs it.
    """

    def __init__(self):
        self._table: dict[str, object] = {"hildreth": HildrethWorkspace}
        self._all = False

    def _every(self) -> dict[str, object]:
        if not self._all:
            from bench.qp.qpsolvers_backend import QpsolversWorkspace, installed

            for name in installed():
                self._table.setdefault(name, partial(QpsolversWorkspace, solver=name))
            self._all = True
        return self._table

    def __getitem__(self, name):
        return self._table[name] if name == "hildreth" else self._every()[name]

    def __contains__(self, name):
        return name == "hildreth" or name in self._every()

    def __iter__(self):
        return iter(self._every())

    def __len__(self):
        return len(self._every())

    def __setitem__(self, name, backend):
        self._every()[name] = backend

    def __delitem__(self, name):
        del self._every()[name]


#: ``hildreth`` (ours) and every qpsolvers back end installed here, through one adapter.
QP_BACKENDS: MutableMapping[str, object] = _Backends()


def __getattr__(name: str):
    """``QpsolversWorkspace`` and ``installed``, from the qpsolvers adapter when first asked."""
    if name in ("QpsolversWorkspace", "installed"):
        from bench.qp import qpsolvers_backend

        return getattr(qpsolvers_backend, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@cache
def _options(cls: type) -> dict[str, object]:
    sig = inspect.signature(cls.__init__)
    return {k: p.default for k, p in sig.parameters.items() if k not in ("self", "P", "G", "R")}


def backend_options(name: str) -> dict[str, object] | None:
    """Return the options a back end accepts with their defaults; ``None`` if any are passed on.

    Hildreth's options are its own; a qpsolvers back end takes the solver's own settings,
    which only the solver knows (:func:`check_options` tries them).
    """
    b = QP_BACKENDS[name]
    return dict(_options(b)) if isinstance(b, type) else None


def check_options(name: str, options: dict) -> None:
    """Raise ``ValueError`` if back end ``name`` rejects ``options`` on a small QP."""
    ws = setup(name, np.eye(2), np.array([[1.0, 0.0]]), **options)
    res = ws.solve(np.array([1.0, -1.0]), np.array([0.5]))
    if res.status.startswith("error"):
        raise ValueError(res.status)


def setup(name: str, P: np.ndarray, G: np.ndarray, R: np.ndarray | None = None,
          **options) -> Workspace:
    """Return a workspace of back end ``name`` for fixed ``(P, G)``."""
    known = backend_options(name)
    if known is not None:
        unknown = set(options) - set(known)
        if unknown:
            raise TypeError(f"QP back end {name!r} has no option(s) {sorted(unknown)}")
    return QP_BACKENDS[name](P, G, R, **options)


__all__ = ["QP", "QPResult", "QP_BACKENDS", "QpsolversWorkspace", "Workspace", "backend_options",
           "check_options", "installed", "setup"]
