"""The QP data passed to every back end, and the result every back end returns.

Problems are in the convention of qpsolvers::

    minimise    1/2 x^T P x + q^T x
    subject to  G x <= h

MPC controllers solve a family of QPs whose ``P`` and ``G`` are fixed while
``q`` and ``h`` change at every sample. A back end is therefore *set up* once
for ``(P, G)`` and then *solved* for each ``(q, h)``, as OSQP's and ProxQP's
native interfaces do; a controller whose ``P`` or ``G`` changes sets up again.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class QP:
    """A strictly convex QP with inequality constraints.

    Attributes
    ----------
    P : (n, n) array
        Symmetric positive definite Hessian.
    q : (n,) array
        Linear cost.
    G : (m, n) array
        Inequality matrix (``m`` may be zero).
    h : (m,) array
        Inequality right-hand side.
    R : (n, n) array or None
        Optional upper-triangular factor with ``P = R^T R``. A back end that can use
        it (Hildreth) then never forms an inverse of ``P``, which matters when ``P``
        is badly conditioned and ``R`` was computed directly (as for ``Omega``).
    """

    P: np.ndarray
    q: np.ndarray
    G: np.ndarray
    h: np.ndarray
    R: np.ndarray | None = None


@dataclass
class QPResult:
    """Outcome of one QP solve, the same for every back end.

    Attributes
    ----------
    x : (n,) array
        Primal solution (the last iterate when not converged).
    lam : (m,) array
        Multipliers of ``G x <= h`` (Hildreth's ``lambda``), non-negative.
    converged : bool
        The back end's own stopping test was met.
    iterations : int
        Iterations (Hildreth: sweeps over the constraints) used.
    status : str
        ``"solved"``, ``"max_iter"`` or a back end's own failure word.
    extras : dict
        Back-end specific extras.
    """

    x: np.ndarray
    lam: np.ndarray
    converged: bool
    iterations: int
    status: str
    extras: dict = field(default_factory=dict)

    def primal_residual(self, G: np.ndarray, h: np.ndarray) -> float:
        """Return ``max(0, max(G x - h))``, the largest constraint violation."""
        if G.shape[0] == 0:
            return 0.0
        return float(max(0.0, np.max(G @ self.x - h)))


class Workspace(Protocol):
    """A back end set up for fixed ``(P, G)``."""

    def solve(self, q: np.ndarray, h: np.ndarray, x_unc: np.ndarray | None = None) -> QPResult:
        """Solve the QP with this ``(q, h)``; ``x_unc = -P^-1 q`` may be given as a hint."""
