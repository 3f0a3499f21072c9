"""NMPC: nonlinear MPC on the full model with the exact input bounds (CasADi; not in the paper).

The paper says its formulation avoids the "massive computations" of nonlinear MPC but
never runs one; this is the one to price that claim against. At every sample it solves

    min   sum_k h (chi_k' Q chi_k + u'_k' R u'_k)  +  h chi_K' Q chi_K
    s.t.  X_0 = x,  X_{k+1} = F(X_k, U_k),  u_min <= U_k <= u_max,   k = 0 .. K-1

by **direct multiple shooting** over ``K = intervals`` intervals of length
``h = horizon / K``, with ``F`` the classical RK4 method (``rk4_steps`` steps per
interval) on the plant's nonlinear ``x' = f(x, u)`` (its ``symbolic_dynamics``), and
applies ``U_0``. The weights are the paper's, on the same quantities as MPC-TSF's and
MPC-JL's Laguerre MPC (Eq. 45): ``Q`` on ``chi = [x'; e]`` with ``x'_k = f(X_k, U_k)``
and ``e_k = y(X_k) - r``, and ``R`` on the input rate ``u'_k = (U_k - U_(k-1)) / h``
(``U_(-1)`` the input applied at the previous sample); the sum is the rectangle rule
for the Laguerre MPC's ``int_0^Tp (chi' Q chi + u'' R u') dt``, over a shorter horizon.

Solvers: IPOPT (``solver = "ipopt"``, the default) or CasADi's SQP method with its
``qrqp`` active-set QP solver (``"sqp-qrqp"``) or OSQP (``"sqp-osqp"``). Between samples
the previous solution, shifted by one interval, is the initial guess (and, for IPOPT,
its multipliers), moved on by the time since it was computed (``dt``, which need not be
the interval ``h``). **When the solver fails** (it raises, or reports no success), the
controller applies the input that the last successful plan has for the present time (or
holds its input if it has none); the sample is counted in ``qp_failures`` and the run
goes on.

CasADi is the ``nmpc`` extra (``pip install "bench[nmpc]"``); it is imported only when
an NMPC controller is built.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bench.controllers.base import (
    InputBounds,
    StepResult,
    check_weight,
    saturate,
    weight_matrix,
)
from bench.plants.base import Symbolic, needs

SOLVERS = ("ipopt", "sqp-qrqp", "sqp-osqp")


@dataclass(frozen=True)
class NmpcParams:
    """NMPC settings.

    Attributes
    ----------
    horizon : prediction horizon [s]
    intervals : number of shooting intervals ``K``
    rk4_steps : RK4 steps per interval in the prediction
    Q : weight on ``chi = [x'; e]``, ``n_x + n_y`` entries (scalar, diagonal or matrix)
    R : weight on the input rate ``u'``
    solver : ``"ipopt"``, ``"sqp-qrqp"`` or ``"sqp-osqp"``
    max_iter : iteration cap of the NLP solver per sample
    tol : the NLP solver's tolerance
    """

    horizon: float = 2.0
    intervals: int = 40
    rk4_steps: int = 1
    Q: float | list[float] | list[list[float]] = 1.0
    R: float | list[float] | list[list[float]] = 1.0
    solver: str = "ipopt"
    max_iter: int = 100
    tol: float = 1e-8

    def __post_init__(self):
        if not (isinstance(self.horizon, (int, float)) and self.horizon > 0):
            raise ValueError("horizon", "a positive horizon [s]", self.horizon)
        if not (isinstance(self.intervals, int) and 1 <= self.intervals <= 1000):
            raise ValueError("intervals", "a number of intervals from 1 to 1000", self.intervals)
        if not (isinstance(self.rk4_steps, int) and 1 <= self.rk4_steps <= 100):
            raise ValueError("rk4_steps", "a number of RK4 steps from 1 to 100", self.rk4_steps)
        if self.solver not in SOLVERS:
            raise ValueError("solver", " or ".join(repr(s) for s in SOLVERS), self.solver)
        if not (isinstance(self.max_iter, int) and self.max_iter >= 1):
            raise ValueError("max_iter", "a positive iteration cap", self.max_iter)
        if not (isinstance(self.tol, (int, float)) and self.tol > 0):
            raise ValueError("tol", "a positive tolerance", self.tol)
        check_weight(self.Q, "Q")
        check_weight(self.R, "R", positive=True)


def _casadi():
    try:
        import casadi
    except ImportError:
        raise TypeError("nmpc needs CasADi: pip install \"bench[nmpc]\"") from None
    return casadi


@dataclass
class Nmpc:
    """Nonlinear MPC by direct multiple shooting (see the module docstring)."""

    params: NmpcParams = field(default_factory=NmpcParams)
    qp: str = "hildreth"  # unused: the NLP solver is params.solver
    qp_options: dict = field(default_factory=dict)
    name = "nmpc"
    Params = NmpcParams  # the parameters a config gives, checked against it
    #: Whether it solves a QP with its back end ``qp`` (else its rows' ``qp`` is empty).
    solves_qp = False
    #: What it asks of a plant besides :data:`bench.plants.base.RUN_NEEDS`.
    plant_needs = needs(Symbolic)

    def reset(self, plant, dt: float, bounds: InputBounds) -> None:
        """Build the NLP and its solver for this plant, interval and bounds."""
        if not hasattr(plant, "symbolic_dynamics"):
            raise TypeError(f"plant {plant.name!r} has no symbolic_dynamics for nmpc")
        ca = _casadi()
        prm = self.params
        self.plant, self.dt, self.bounds = plant, float(dt), bounds
        nx, nu, ny, K = plant.n_x, plant.n_u, plant.n_y, prm.intervals
        h = prm.horizon / K
        Q = weight_matrix(prm.Q, nx + ny, "Q")
        R = weight_matrix(prm.R, nu, "R")
        xs, us = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        f = ca.Function("f", [xs, us], [plant.symbolic_dynamics(xs, us)])
        hy = ca.Function("h", [xs], [ca.vertcat(*plant.output(xs))])
        hs, x = h / prm.rk4_steps, xs
        for _ in range(prm.rk4_steps):
            k1 = f(x, us)
            k2 = f(x + hs / 2 * k1, us)
            k3 = f(x + hs / 2 * k2, us)
            k4 = f(x + hs * k3, us)
            x = x + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        F = ca.Function("F", [xs, us], [x])
        X = ca.MX.sym("X", nx, K + 1)
        U = ca.MX.sym("U", nu, K)
        P = ca.MX.sym("P", nx + nu + ny)  # x(t_i), u(t_i - dt), r
        x0, u_prev, r = P[:nx], P[nx:nx + nu], P[nx + nu:]
        Qm, Rm = ca.DM(Q), ca.DM(R)
        cost, g = 0, [X[:, 0] - x0]
        for k in range(K):
            chi = ca.vertcat(f(X[:, k], U[:, k]), hy(X[:, k]) - r)
            du = (U[:, k] - (u_prev if k == 0 else U[:, k - 1])) / h
            cost += h * (ca.bilin(Qm, chi, chi) + ca.bilin(Rm, du, du))
            g.append(X[:, k + 1] - F(X[:, k], U[:, k]))
        chi = ca.vertcat(f(X[:, K], U[:, K - 1]), hy(X[:, K]) - r)
        cost += h * ca.bilin(Qm, chi, chi)
        w = ca.vertcat(ca.vec(X), ca.vec(U))
        nlp = {"x": w, "p": P, "f": cost, "g": ca.vertcat(*g)}
        if prm.solver == "ipopt":
            opts = {"print_time": False, "expand": True, "ipopt": {
                "print_level": 0, "sb": "yes", "max_iter": prm.max_iter, "tol": prm.tol,
                "warm_start_init_point": "yes"}}
            self.solver = ca.nlpsol("nmpc", "ipopt", nlp, opts)
        else:
            qpsol = prm.solver.split("-", 1)[1]
            qp_opts = {"print_iter": False, "print_header": False, "print_info": False,
                       "error_on_fail": False} if qpsol == "qrqp" else \
                {"osqp": {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9,
                          "max_iter": 10000}, "error_on_fail": False}
            opts = {"qpsol": qpsol, "qpsol_options": qp_opts, "print_time": False,
                    "expand": True,
                    "print_header": False, "print_iteration": False, "print_status": False,
                    "max_iter": prm.max_iter, "tol_pr": prm.tol, "tol_du": prm.tol,
                    "error_on_fail": False}
            self.solver = ca.nlpsol("nmpc", "sqpmethod", nlp, opts)
        # the bounds are numbers or +-inf (no bound), as the NLP solvers take them
        self._lbx = np.concatenate([np.full(nx * (K + 1), -np.inf), np.tile(bounds.u_min, K)])
        self._ubx = np.concatenate([np.full(nx * (K + 1), np.inf), np.tile(bounds.u_max, K)])
        self._ng = nx * (K + 1)
        self._nx, self._nu, self._K = nx, nu, K
        self.u = np.zeros(nu)  # u(t_0 - dt): the plant starts at rest
        self._h = h
        self._plan = None  # (w, lam_x, lam_g) of the last successful solve
        self._age = 0  # samples since that solve

    def _shifted(self, x: np.ndarray, tau: float):
        """Return the last plan moved on by ``tau`` seconds, ``x`` as its first state.

        The plan's states are node values at ``k h``, its inputs held over ``[k h, (k+1) h)``:
        states (and the multipliers of the shooting constraints) are interpolated
        linearly at ``k h + tau``, inputs (and their bound multipliers) taken from the
        interval that holds ``k h + tau``, both held at the end of the horizon.
        """
        nx, nu, K, h = self._nx, self._nu, self._K, self._h
        w, lam_x, lam_g = self._plan
        s = (np.arange(K + 1) * h + tau) / h
        i0 = np.minimum(np.floor(s).astype(int), K)
        i1, frac = np.minimum(i0 + 1, K), np.clip(s - np.floor(s), 0.0, 1.0)
        frac = np.where(i0 == K, 0.0, frac)[:, None]
        iu = np.minimum(np.floor(s[:K]).astype(int), K - 1)

        def nodes(v):  # (K + 1) x nx blocks
            b = v.reshape(K + 1, nx)
            return ((1 - frac) * b[i0] + frac * b[i1]).ravel()

        def inputs(v):  # K x nu blocks
            return v.reshape(K, nu)[iu].ravel()

        nX = nx * (K + 1)
        X = nodes(w[:nX]).reshape(K + 1, nx)
        X[0] = x
        w_new = np.concatenate([X.ravel(), inputs(w[nX:])])
        lx = np.concatenate([nodes(lam_x[:nX]), inputs(lam_x[nX:])])
        return w_new, lx, nodes(lam_g)

    def _initial_guess(self, x: np.ndarray):
        if self._plan is None:
            K = self._K
            return np.concatenate([np.tile(x, K + 1), np.tile(self.u, K)]), None, None
        return self._shifted(x, self._age * self.dt)

    def step(self, t: float, x, r: np.ndarray) -> StepResult:
        """Solve the NLP from ``x`` and return its first input."""
        xa = np.asarray(x, float)
        self._age += 1
        p = np.concatenate([xa, self.u, np.asarray(r, float)])
        w0, lx0, lg0 = self._initial_guess(xa)
        args = {"x0": w0, "p": p, "lbx": self._lbx, "ubx": self._ubx,
                "lbg": np.zeros(self._ng), "ubg": np.zeros(self._ng)}
        if lx0 is not None and self.params.solver == "ipopt":
            args.update(lam_x0=lx0, lam_g0=lg0)
        ok, iters = False, 0
        try:
            sol = self.solver(**args)
            stats = self.solver.stats()
            ok = bool(stats.get("success", False))
            iters = int(stats.get("iter_count", 0))
            w = np.asarray(sol["x"], float).ravel()
            ok = ok and bool(np.all(np.isfinite(w)))
        except RuntimeError:
            ok = False
        nx, nu, K = self._nx, self._nu, self._K
        nX = nx * (K + 1)
        if ok:
            self._plan = (w, np.asarray(sol["lam_x"], float).ravel(),
                          np.asarray(sol["lam_g"], float).ravel())
            self._age = 0
            u_raw = w[nX:nX + nu]
        else:  # the last good plan's input for now, or the input held (counted by the loop)
            if self._plan is not None:
                k = min(int(self._age * self.dt / self._h + 1e-9), K - 1)
                u_raw = self._plan[0][nX + k * nu:nX + (k + 1) * nu]
            else:
                u_raw = self.u.copy()
        self.u = saturate(u_raw, self.bounds)
        return StepResult(self.u.copy(), None, iters, ok, u_raw=np.array(u_raw),
                          qp_failed=not ok)
