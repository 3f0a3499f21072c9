"""QP back ends by name.

Each back end is a class set up for a fixed ``(P, G)`` (see :mod:`bench.qp.problem`);
``setup(name, P, G, R, **options)`` builds one. Options are the back end's own
keyword arguments, checked when the workspace is built.
"""

from __future__ import annotations

import inspect
from functools import cache

import numpy as np

from bench.qp.hildreth import HildrethWorkspace
from bench.qp.problem import QP, QPResult, Workspace

QP_BACKENDS: dict[str, type] = {
    "hildreth": HildrethWorkspace,
}


@cache
def _options(cls: type) -> dict[str, object]:
    sig = inspect.signature(cls.__init__)
    return {k: p.default for k, p in sig.parameters.items() if k not in ("self", "P", "G", "R")}


def backend_options(name: str) -> dict[str, object]:
    """Return the options a back end accepts, with their defaults."""
    return dict(_options(QP_BACKENDS[name]))


def setup(name: str, P: np.ndarray, G: np.ndarray, R: np.ndarray | None = None,
          **options) -> Workspace:
    """Return a workspace of back end ``name`` for fixed ``(P, G)``."""
    unknown = set(options) - set(_options(QP_BACKENDS[name]))
    if unknown:
        raise TypeError(f"QP back end {name!r} has no option(s) {sorted(unknown)}")
    return QP_BACKENDS[name](P, G, R, **options)


__all__ = ["QP", "QPResult", "QP_BACKENDS", "Workspace", "backend_options", "setup"]
