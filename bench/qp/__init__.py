"""QP back ends by name.

Each back end is a class set up for a fixed ``(P, G)`` (see :mod:`bench.qp.problem`);
``setup(name, P, G, R, **options)`` builds one. Options are the back end's own
keyword arguments, checked when the workspace is built.
"""

from __future__ import annotations

import inspect
from functools import cache, partial

import numpy as np

from bench.qp.hildreth import HildrethWorkspace
from bench.qp.problem import QP, QPResult, Workspace
from bench.qp.qpsolvers_backend import QpsolversWorkspace, installed

#: ``hildreth`` (ours) and every qpsolvers back end installed here, through one adapter.
QP_BACKENDS: dict[str, object] = {
    "hildreth": HildrethWorkspace,
    **{name: partial(QpsolversWorkspace, solver=name) for name in installed()},
}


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
