"""Hildreth's quadratic programming procedure (Eqs. 35-39).

Hildreth's method solves the dual of ::

    minimise 1/2 x^T P x + q^T x   subject to  G x <= h

by coordinate ascent: one *sweep* updates every multiplier in turn (Eq. 38),

    lam_i <- max(0, -(K_i + sum_{j != i} H_ij lam_j) / H_ii)        (Eq. 37)

with ``H = G P^-1 G^T`` and ``K = h + G P^-1 q`` (Eq. 39), and the primal
solution is ``x = -P^-1 (q + G^T lam)`` (Eq. 35). It needs no matrix
factorization at solve time and, with ``lam = 0`` to start, returns the
unconstrained optimum exactly after one sweep when no constraint is active.
When the constraints are infeasible the dual is unbounded and the multipliers
grow without end: the procedure then stops at its iteration cap with
``converged = False``.

The stopping test is the textbook's (Wang 2009, whose code uses 38 sweeps): the
largest change of a multiplier in one sweep is at most ``tol`` times
``max(1, max lam)``. A converged solve with active rows is then checked against the QP
(:func:`~bench.qp.problem.kkt_residuals`: primal feasibility and the duality gap, a few
products with the rows; stationarity and ``lam >= 0`` hold by construction): a small
change per sweep does not prove that the sweeps have arrived.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import scipy.linalg as sla
from scipy.linalg.lapack import dtrtri

from bench.qp.problem import QP, QPResult, kkt_residuals

MAX_ITER = 38
TOL = 1e-10
IMPLS = ("auto", "python", "numba")


@cache
def _module():
    """Return :mod:`bench.qp.hildreth_compiled`, or ``None`` when numba is not installed.

    Cached: a failed import is not remembered by Python, and MPC-TSF sets up a workspace at
    every sample, so an uncached lookup cost about 100 µs per sample without numba.
    """
    try:
        from bench.qp import hildreth_compiled
    except ImportError:
        return None
    return hildreth_compiled


@cache
def _numba_installed() -> bool:
    """Whether numba can be found (not imported: :func:`_module` imports it when solving)."""
    from importlib.util import find_spec

    return find_spec("numba") is not None


@cache
def _compiled():
    """Return the compiled solve, loaded and warmed up (:func:`_warm_up`), or ``None``.

    A workspace calls it at its first solve, not when it is made: a run on the compiled
    engine has Hildreth compiled into its loop, and a sweep's check builds every point's
    controller, so loading this solve there cost 0.75 s a process for nothing. The loop
    over the objects' methods calls it before its first timed step (:func:`ready`).
    """
    mod = _module()
    if mod is None:
        return None
    _warm_up(mod.solve)
    return mod.solve


def ready() -> None:
    """Load the compiled solve now (if numba is installed), so that no timed step does."""
    _compiled()


def _warm_up(solve) -> None:
    """Compile (or load from numba's cache) the solve before any controller's step is timed.

    Called on a QP laid out as :class:`HildrethWorkspace` lays out its arrays (the factor's
    inverse from LAPACK, C-contiguous rows), with and without the unconstrained optimum,
    so that a run's first constrained sample does not time numba's compiler: 1.5 s on a
    fresh install, against a 40 µs step.
    """
    Rinv, _ = dtrtri(np.eye(2), lower=0)
    G = np.ascontiguousarray(np.array([[1.0, 0.0], [-1.0, 0.0]]))
    Y = np.ascontiguousarray(G @ Rinv).T
    PinvGt, H = np.ascontiguousarray(Rinv @ Y), np.ascontiguousarray(Y.T @ Y)
    q, h = np.array([-2.0, 0.0]), np.array([1.0, 1.0])
    for x_unc, has in ((np.array([2.0, 0.0]), True), (np.empty(0), False)):
        solve(Rinv, G, PinvGt, H, q, h, x_unc, has, MAX_ITER, TOL)


def hildreth_dual(H: list[list[float]], K: list[float], max_iter: int = MAX_ITER,
                  tol: float = TOL, lam0: list[float] | None = None
                  ) -> tuple[list[float], int, bool]:
    """Run Hildreth's sweeps (Eqs. 37-38) on the dual data ``H``, ``K``.

    Parameters
    ----------
    H
        ``G P^-1 G^T`` as nested lists (rows), ``m x m``.
    K
        ``h + G P^-1 q``, length ``m``.
    max_iter
        Iteration cap (sweeps).
    tol
        Relative stopping tolerance on the change of the multipliers.
    lam0
        Starting multipliers; zero by default.

    Returns
    -------
    lam : list of float
        The multipliers.
    iterations : int
        Sweeps used.
    converged : bool
        Whether the stopping test was met before the cap.
    """
    m = len(K)
    lam = [0.0] * m if lam0 is None else [max(0.0, float(v)) for v in lam0]
    rng = range(m)
    for it in range(1, max_iter + 1):
        change, scale = 0.0, 1.0
        for i in rng:
            row = H[i]
            hii = row[i]
            old = lam[i]
            if hii <= 0.0:  # a zero row of G: the constraint does not involve x
                new = 0.0
            else:
                w = K[i] - hii * old
                for j in rng:
                    w += row[j] * lam[j]
                new = -w / hii
                if new < 0.0:
                    new = 0.0
            lam[i] = new
            d = abs(new - old)
            if d > change:
                change = d
            if new > scale:
                scale = new
        if change <= tol * scale:
            return lam, it, True
    return lam, max_iter, False


class HildrethWorkspace:
    """Hildreth's procedure set up for a fixed ``(P, G)``.

    Everything that does not depend on ``(q, h)`` is computed once: the factor of ``P``
    (``R`` if given, else a Cholesky factor) here, ``P^-1 G^T`` and ``H = G P^-1 G^T`` at
    the first solve that needs them (none does while the unconstrained optimum is
    feasible, as it is at most samples of an MPC whose matrices change every sample).

    Parameters
    ----------
    P, G
        Hessian and constraint matrix.
    R
        Optional upper-triangular factor, ``P = R^T R``.
    max_iter, tol
        See :func:`hildreth_dual`.
    impl
        ``"python"`` (plain floats), ``"numba"`` (the whole solve compiled, see
        :mod:`bench.qp.hildreth_compiled`) or ``"auto"`` (numba when installed).
    """

    def __init__(self, P: np.ndarray, G: np.ndarray, R: np.ndarray | None = None,
                 max_iter: int = MAX_ITER, tol: float = TOL, impl: str = "auto"):
        if impl not in IMPLS:
            raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}")
        # the compiled solve, loaded at the first solve that needs it (see _compiled); for
        # "auto" not even imported here: a sweep's check builds every point's controller in
        # a process that solves no QP, and numba's import cost it 0.25 s
        self._fast = impl == "numba" and _module() is not None or \
            impl == "auto" and _numba_installed()
        if impl == "numba" and not self._fast:
            raise ImportError("impl = 'numba' needs numba: pip install 'bench[fast]'")
        if R is None:
            R = sla.cholesky((P + P.T) / 2, lower=False)
        self.max_iter, self.tol = int(max_iter), float(tol)
        Rinv, info = dtrtri(R, lower=0)  # upper triangular inverse, LAPACK without wrappers
        if info != 0:
            raise np.linalg.LinAlgError("the factor of P is singular")
        self._Rinv = Rinv
        self.set_rows(G)

    def set_rows(self, G: np.ndarray) -> None:
        """Use the constraint matrix ``G`` from now on, keeping the factor of ``P``.

        For QPs whose rows change with the state (coupled input bounds) while ``P`` does not.
        """
        self.G = np.ascontiguousarray(np.asarray(G, float).reshape(-1, self._Rinv.shape[0]))
        self._H = None

    def _prepare_rows(self) -> None:
        """Compute ``P^-1 G^T`` and ``H`` for the present rows, if not done yet."""
        if self._H is None:
            Y = self._Rinv.T @ self.G.T  # R^-T G^T
            self._PinvGt = np.ascontiguousarray(self._Rinv @ Y)
            self._Ha = np.ascontiguousarray(Y.T @ Y)
            self._H = self._Ha.tolist()

    def unconstrained(self, q: np.ndarray) -> np.ndarray:
        """Return ``-P^-1 q`` through the triangular factor."""
        return -(self._Rinv @ (self._Rinv.T @ q))

    def solve(self, q: np.ndarray, h: np.ndarray, x_unc: np.ndarray | None = None) -> QPResult:
        """Solve for this ``(q, h)`` from ``lam = 0``.

        ``x_unc``, the unconstrained minimiser ``-P^-1 q``, may be passed by a caller
        that has it already (an MPC has it as ``-K_eta chi``).
        """
        m = self.G.shape[0]
        if x_unc is not None and m:
            K = h - self.G @ x_unc  # Eq. (39): gamma + M Omega^-1 Psi chi
            if K.min() >= 0.0:  # the unconstrained optimum is feasible: one sweep, lam = 0
                return QPResult(x_unc.copy(), np.zeros(m), True, 1, "solved")
        self._prepare_rows()
        solve = _compiled() if self._fast else None  # None: numba found, not importable
        if solve is not None:
            has = x_unc is not None
            x, lam, it, ok = solve(self._Rinv, self.G, self._PinvGt, self._Ha,
                                        np.asarray(q, float), np.asarray(h, float),
                                        x_unc if has else self._empty(q), has,
                                        self.max_iter, self.tol)
            return self._checked(q, h, x, lam, ok, it)
        x0 = self.unconstrained(q) if x_unc is None else x_unc
        if m == 0:
            return QPResult(x0, np.zeros(0), True, 0, "solved")
        K = (h - self.G @ x0).tolist()  # Eq. (39): gamma + M Omega^-1 Psi chi
        if min(K) >= 0.0:  # the unconstrained optimum is feasible: one sweep, lam = 0
            return QPResult(x0, np.zeros(m), True, 1, "solved")
        lam, it, ok = hildreth_dual(self._H, K, self.max_iter, self.tol)
        lam_a = np.array(lam)
        x = x0 - self._PinvGt @ lam_a  # Eq. (35)
        return self._checked(q, h, x, lam_a, ok, it)

    def _checked(self, q, h, x, lam, ok: bool, it: int) -> QPResult:
        """Return the result, a converged one checked against the QP (a capped one is not)."""
        if not ok:
            return QPResult(x, lam, False, it, "max_iter")
        G = self.G
        return QPResult(x, lam, True, it, "solved", {}, lambda: kkt_residuals(
            None, np.asarray(q, float), G, np.asarray(h, float), x, lam, stationarity=False))


    @staticmethod
    def _empty(q):
        return np.zeros(len(q))


def solve_qp(qp: QP, max_iter: int = MAX_ITER, tol: float = TOL, impl: str = "auto"
             ) -> QPResult:
    """Solve one QP with Hildreth's procedure (set up and solve in one call)."""
    return HildrethWorkspace(qp.P, qp.G, qp.R, max_iter, tol, impl).solve(
        np.asarray(qp.q, float), np.asarray(qp.h, float))
