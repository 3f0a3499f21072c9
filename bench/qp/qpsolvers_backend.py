"""One adapter for every QP solver that ``qpsolvers`` reports as installed.

``QpsolversWorkspace(P, G, R, solver=name, **options)`` keeps ``(P, G)`` (converted
once to the matrix format the solver wants) and solves each ``(q, h)`` through
``qpsolvers.solve_problem``, passing ``options`` under the solver's own setting names
(``eps_abs`` for OSQP and ProxQP, ``primal_tol`` for DAQP, ...). The answer comes back
as the same :class:`~bench.qp.problem.QPResult` as Hildreth's: solution, multipliers of
``G x <= h``, whether the solver says it solved, iterations where the solver reports
them, status.

When the caller hands a triangular factor ``R`` of ``P`` (the MPC controllers do: it is
the accurate factor of ``Omega``), the QP is given to the solver in the coordinates
``zeta = R x``: ``P' = I``, ``q' = R^-T q``, ``G' = G R^-1``, the same problem with the
same multipliers, but with condition number 1 instead of ``cond(Omega)`` (2.5e11 for the
joint). Every back end, Hildreth included, then works on equally conditioned data;
``precondition=False`` passes ``(P, q, G, h)`` as they are.

Whatever the solver says, its answer is checked against the QP as the caller posed it
(:func:`~bench.qp.problem.kkt_residuals`, in ``x``): one whose residuals exceed the
stated tolerances is ``inaccurate`` (OSQP at its default tolerances is, on the joint).

OSQP 1.0 renamed two settings, ``polish`` to ``polishing`` and ``warm_start`` to
``warm_starting``, and warns (``DeprecationWarning``) at every setup given the old ones.
:func:`osqp_settings` passes either spelling under the name the installed OSQP wants, so
that a config written for either version works on both: renamed, never dropped.
"""

from __future__ import annotations

import functools
import warnings

import numpy as np
import qpsolvers
import scipy.sparse as sp
from scipy.linalg.lapack import dtrtri

from bench.qp.problem import QPResult, kkt_residuals

#: OSQP's settings renamed in OSQP 1.0: old name -> new name.
OSQP_RENAMED = {"polish": "polishing", "warm_start": "warm_starting"}


@functools.cache
def osqp_wants_new_names() -> bool:
    """Whether the installed OSQP takes 1.0's setting names (``polishing``, ``warm_starting``).

    Read from the settings the installed OSQP's extension knows (1.x lists them in
    ``OSQPSettings``), else from its version; without OSQP, the new names.
    """
    try:
        import osqp
    except ImportError:
        return True
    try:
        known = dir(osqp.OSQP().ext.OSQPSettings)
        return "polishing" in known
    except AttributeError:  # OSQP 0.6 has no settings class to read
        pass
    from importlib import metadata

    try:
        return int(metadata.version("osqp").split(".")[0]) >= 1
    except (metadata.PackageNotFoundError, ValueError):
        return True


def osqp_settings(options: dict) -> dict:
    """Return OSQP ``options`` with each renamed setting under the installed OSQP's name.

    ``polish``/``polishing`` and ``warm_start``/``warm_starting`` are each one setting,
    spelt by OSQP 0.6 and 1.x; the other settings pass unchanged (OSQP itself refuses
    the ones it does not know).

    Raises
    ------
    ValueError
        When both spellings of one setting are given with different values.
    """
    pairs = OSQP_RENAMED if osqp_wants_new_names() else {v: k for k, v in OSQP_RENAMED.items()}
    out = dict(options)
    for given, wanted in pairs.items():
        if given in out:
            value = out.pop(given)
            if wanted in out and out[wanted] != value:
                raise ValueError(f"OSQP settings {given!r} and {wanted!r} are one setting "
                                 f"(renamed in OSQP 1.0), given {value!r} and {out[wanted]!r}")
            out[wanted] = value
    return out


def installed() -> list[str]:
    """Return the names of the qpsolvers back ends installed here."""
    return sorted(qpsolvers.available_solvers)


def _iterations(solver: str, extras: dict) -> int:
    info = extras.get("info")
    for attr in ("iter", "iterations", "iter_count"):
        if info is not None and hasattr(info, attr):
            return int(getattr(info, attr))
        if isinstance(info, dict) and attr in info:
            return int(info[attr])
    return -1  # not reported


def _interrupted(extras: dict) -> bool:
    """Whether the solver stopped because of Ctrl-C (OSQP's own SIGINT handler)."""
    info = extras.get("info")
    status = getattr(info, "status", "") if info is not None else ""
    return isinstance(status, str) and "interrupt" in status.lower()


class QpsolversWorkspace:
    """A qpsolvers back end set up for fixed ``(P, G)``.

    Parameters
    ----------
    P, G
        Hessian and constraint matrix.
    R
        Optional upper-triangular factor of ``P``; with ``precondition`` the solver sees the
        problem in ``zeta = R x``.
    solver
        A name in ``qpsolvers.available_solvers``.
    precondition
        Use ``R`` as described above.
    **options
        The solver's own settings, passed through unchanged.
    """

    def __init__(self, P, G, R=None, *, solver: str, precondition: bool = True, **options):
        if solver not in qpsolvers.available_solvers:
            raise ValueError(f"QP solver {solver!r} is not installed; installed: "
                             f"{', '.join(installed())}")
        if solver == "osqp":
            options = osqp_settings(options)
        self.solver, self.options = solver, options
        self._sparse = solver not in qpsolvers.dense_solvers
        n = np.shape(P)[0]
        self._P0 = np.asarray(P, float)  # the caller's P, for the check of every answer
        self._Rinv = None
        if R is not None and precondition:
            Rinv, info = dtrtri(np.asarray(R, float), lower=0)
            if info != 0:
                raise np.linalg.LinAlgError("the factor of P is singular")
            self._Rinv = Rinv
            P = np.eye(n)
        self._P = self._fmt(np.asarray(P, float))
        self._n = n
        self.set_rows(G)

    def _fmt(self, M: np.ndarray):
        return sp.csc_matrix(M) if self._sparse else M

    def set_rows(self, G: np.ndarray) -> None:
        """Use the constraint matrix ``G`` from now on."""
        G = np.asarray(G, float).reshape(-1, self._n)
        self._m = G.shape[0]
        self._G0 = G
        Gz = G @ self._Rinv if self._Rinv is not None else G
        self._G = self._fmt(Gz) if self._m else None

    def solve(self, q: np.ndarray, h: np.ndarray, x_unc: np.ndarray | None = None) -> QPResult:
        """Solve for this ``(q, h)``; ``x_unc`` is not needed and ignored."""
        q = np.asarray(q, float)
        qz = self._Rinv.T @ q if self._Rinv is not None else q
        problem = qpsolvers.Problem(self._P, qz, self._G if self._m else None,
                                    np.asarray(h, float) if self._m else None)
        try:
            # a solver's warnings ("OSQP exited with status 'solved inaccurate'") say what
            # its result says: the status, the found flag and the KKT check record it per
            # sample, where a warning would go to stderr thousands of times per run. A
            # deprecation is not about the result, and is let through.
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                warnings.filterwarnings("ignore", "The default value of raise_error",
                                        PendingDeprecationWarning)
                sol = qpsolvers.solve_problem(problem, solver=self.solver, **self.options)
        except Exception as exc:  # a solver's own failure is a result, not a crash
            return QPResult(np.full(self._n, np.nan), np.full(self._m, np.nan), False, -1,
                            f"error: {type(exc).__name__}: {exc}".splitlines()[0])
        if _interrupted(sol.extras):  # OSQP catches Ctrl-C itself and returns; pass it on
            raise KeyboardInterrupt
        if sol.x is None:
            return QPResult(np.full(self._n, np.nan), np.full(self._m, np.nan), False,
                            _iterations(self.solver, sol.extras), "failed")
        x = self._Rinv @ sol.x if self._Rinv is not None else np.asarray(sol.x, float)
        lam = np.asarray(sol.z, float) if sol.z is not None else np.zeros(self._m)
        found = bool(sol.found)
        P0, G0, h = self._P0, self._G0, np.asarray(h, float)
        return QPResult(x, lam, found, _iterations(self.solver, sol.extras),
                        "solved" if found else "not solved",
                        {"solve_time": sol.solve_time, "build_time": sol.build_time},
                        lambda: kkt_residuals(P0, q, G0, h, x, lam))
