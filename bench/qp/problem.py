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

#: Largest relative KKT residual (stationarity, primal and dual feasibility) of an accurate
#: solve, see :func:`kkt_residuals`. An exact solution computed through the factor of ``P``
#: has residuals near ``eps cond(R)`` (1e-11 on the joint, ``cond(Omega) = 2.5e11``); OSQP at
#: its default tolerances leaves 2.8e-6 there, with an input 16 times too small (a relative
#: error of 0.97): with ``P`` this badly conditioned a residual says little about the error,
#: so the bound sits near the floor, where the same factor leaves 0.3 %.
KKT_TOL = 1e-8
#: Largest relative duality gap ``sum |lam_i| |h_i - G_i x|`` of an accurate solve. It bounds
#: the cost's excess, so the error of ``x`` in ``P``'s norm is about ``sqrt(2 gap)`` (0.14 %
#: at 1e-6); interior-point back ends stop at a gap of about 1e-8 in their own scaling, which
#: is 5e-9 in this one on the joint (Clarabel): a tighter bound would flag them.
GAP_TOL = 1e-6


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
        Back-end specific extras (``"kkt"``: the residuals of :func:`kkt_residuals`, where
        they were computed).
    inaccurate : bool
        The solution misses the QP's own optimality or feasibility test
        (:func:`is_inaccurate`), whatever the back end said about it. Worked out when first
        read, from ``check`` (the residuals are a measurement, not the algorithm: the
        sampled loop reads it after the controller's step is timed).
    check : callable or None
        Returns the residuals of :func:`kkt_residuals` for this solution; ``None``: nothing
        to check (``inaccurate`` is then false).
    """

    x: np.ndarray
    lam: np.ndarray
    converged: bool
    iterations: int
    status: str
    extras: dict = field(default_factory=dict)
    check: object = None

    @property
    def inaccurate(self) -> bool:
        """Whether the solution misses the QP's own tests (the residuals kept in extras)."""
        if self.check is None:
            return False
        if "kkt" not in self.extras:
            self.extras["kkt"] = self.check()
        return is_inaccurate(self.extras["kkt"])

    def primal_residual(self, G: np.ndarray, h: np.ndarray) -> float:
        """Return ``max(0, max(G x - h))``, the largest constraint violation."""
        if G.shape[0] == 0:
            return 0.0
        return float(max(0.0, np.max(G @ self.x - h)))


def _inf(a: np.ndarray) -> float:
    return float(np.max(np.abs(a))) if a.size else 0.0


def kkt_residuals(P, q, G, h, x, lam, stationarity: bool = True) -> dict[str, float]:
    """Return the scaled KKT residuals of ``(x, lam)`` for ``min 1/2 x'Px + q'x, G x <= h``.

    In the caller's coordinates (the QP as the controller posed it, not a back end's own
    scaling), each relative to the size of its terms (infinity norms, and at least 1, so
    that a QP whose data are all tiny is judged absolutely):

    * ``stationarity``: ``|P x + q + G' lam| / max(1, |P x|, |q|, |G' lam|)``;
    * ``primal``: ``max(G x - h, 0) / max(1, |G x|, |h|)``;
    * ``dual``: ``max(-lam, 0) / max(1, |lam|)``;
    * ``gap``: ``sum |lam_i| |h_i - G_i x| / max(1, |x'P x|, |q'x|, |h'lam|)``, the duality
      gap over the cost's scale (complementarity).

    With ``stationarity=False`` it is taken as met (0) and ``P`` is not used (it may be
    ``None``): for a back end that forms ``x = -P^-1 (q + G' lam)`` (Hildreth), where it
    holds up to rounding.
    """
    x, lam = np.asarray(x, float), np.asarray(lam, float)
    out = {"stationarity": 0.0, "primal": 0.0, "dual": 0.0, "gap": 0.0}
    Gl = G.T @ lam if len(lam) else np.zeros_like(x)
    Px = None
    if stationarity:
        Px = P @ x
        out["stationarity"] = _inf(Px + q + Gl) / max(1.0, _inf(Px), _inf(q), _inf(Gl))
    if len(lam):
        Gx = G @ x
        s = h - Gx
        out["primal"] = max(0.0, -float(s.min())) / max(1.0, _inf(Gx), _inf(h))
        out["dual"] = max(0.0, -float(lam.min())) / max(1.0, _inf(lam))
        # x'P x; without P (stationarity taken as met) it is -x'(q + G' lam)
        xPx = abs(float(x @ Px) if Px is not None else float(q @ x + lam @ Gx))
        out["gap"] = float(np.abs(lam) @ np.abs(s)) / max(1.0, xPx, abs(float(q @ x)),
                                                         abs(float(h @ lam)))
    return out


def is_inaccurate(res: dict[str, float]) -> bool:
    """Whether residuals from :func:`kkt_residuals` exceed :data:`KKT_TOL` or :data:`GAP_TOL`.

    A NaN residual (no finite solution) counts as inaccurate.
    """
    return not (max(res["stationarity"], res["primal"], res["dual"]) <= KKT_TOL
                and res["gap"] <= GAP_TOL)


class Workspace(Protocol):
    """A back end set up for fixed ``(P, G)``."""

    def solve(self, q: np.ndarray, h: np.ndarray, x_unc: np.ndarray | None = None) -> QPResult:
        """Solve the QP with this ``(q, h)``; ``x_unc = -P^-1 q`` may be given as a hint."""
