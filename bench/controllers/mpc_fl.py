"""MPC-FL, the paper's proposed controller (Section 3).

Input-state feedback linearization turns the plant into a chain of integrators
per output, ``z' = A z + B v`` (Eqs. 2, 5-7). A continuous-time Laguerre MPC
(:mod:`bench.controllers.laguerre_mpc`) on that fixed model gives the optimal
rate ``v'``; ``v`` is advanced by one control interval, kept within the
state-dependent v-bounds (Eq. 17) of the current state through the QP's
first-sample constraint (Eqs. 28-31), and mapped back to the plant input by
``u = alpha(x) + beta(x) v`` (Eq. 6). The QP is solved by Hildreth's
procedure (Eqs. 35-39) unless the config names another back end.

With several inputs and a ``beta(x)`` that is not diagonal (the arm: ``beta = M(theta)``)
the bounds ``u_min <= alpha + beta v <= u_max`` are not a box in ``v``: they are imposed
exactly, as general inequality rows of the QP (:meth:`MpcFl.coupled_rows`). Eqs. (30-31)
as printed order the rows of ``M_bar`` (all upper bounds, then all lower) and of
``gamma_bar`` (upper and lower per input) differently; here both are per input.

Everything that does not depend on the state (the Laguerre network, ``Omega``,
``Psi``, the factor of ``Omega``, the QP's ``H``) is computed once per run, in
:meth:`MpcFl.reset`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from bench.controllers import horizon, observer, target
from bench.controllers.base import InputBounds, StepResult, later
from bench.controllers.feedback_linearization import brunovsky, v_bounds
from bench.controllers.laguerre_mpc import LaguerreMPC, check_settings
from bench.plants.base import FL_NEEDS, FeedbackLinearizable


@dataclass(frozen=True)
class MpcFlParams:
    """MPC-FL settings; defaults are the joint's Eq. (43).

    Attributes
    ----------
    p : Laguerre scaling factor [1/s], one for all inputs or one per input
    N : number of Laguerre functions, one for all inputs or one per input
    Tp : prediction horizon [s] (Eq. 43 prints it as ``T_v``)
    Q : weight on ``chi = [z'; e]``: a scalar times the identity, a diagonal or a matrix
    R : weight on ``v'``: likewise (the paper's ``r``)
    target : ``"reference"`` (the paper's: track the reference) or ``"reachable"``: track
        the steady-state target nearest it that the bounds can hold at rest
        (:mod:`bench.controllers.target`)
    target_margin : with ``"reachable"``, the share of the bounds' width kept free of the
        target's equilibrium input on each side
    constraint_points : the number of points of the prediction where the input bounds are
        imposed: 1 (the paper's) is the first sample only; more add points
        ``constraint_spacing``, ``2 constraint_spacing``, ... ahead
        (:mod:`bench.controllers.horizon`)
    constraint_spacing : the time between those points [s]
    observer : ``"none"`` (the paper's) or ``"eso"``: an extended-state observer of each
        output's chain estimates its derivatives and the lumped disturbance the model's
        law leaves, from the output alone; the MPC acts on the estimated chain and the
        estimate is cancelled (:mod:`bench.controllers.observer`)
    observer_bandwidth : the observer's bandwidth ``omega`` [rad/s]: its error poles at
        ``exp(-omega dt (1 + 0.05 k))``
    observer_order : the disturbance's order ``m`` in the observer's model: 1 a constant,
        2 a ramp, 3 (the default) a parabola
    """

    p: float | list[float] = 0.5
    N: int | list[int] = 5
    Tp: float = 100.0
    Q: float | list[float] | list[list[float]] = 1.0
    R: float | list[float] | list[list[float]] = 1.0
    target: str = "reference"
    target_margin: float = 0.05
    constraint_points: int = 1
    constraint_spacing: float = 0.5
    observer: str = "none"
    observer_bandwidth: float = 40.0
    observer_order: int = 3

    def __post_init__(self):
        check_settings(self)
        target.check_target(self)
        horizon.check_points(self)
        observer.check_observer(self)


@dataclass
class MpcFl:
    """MPC-FL (Section 3 of Kuo & Pongpanyaporn, 2022).

    Parameters
    ----------
    params
        Laguerre and weighting settings.
    qp
        QP back end name.
    qp_options
        Options of that back end.
    """

    params: MpcFlParams = field(default_factory=MpcFlParams)
    qp: str = "hildreth"
    qp_options: dict = field(default_factory=dict)
    name = "mpc_fl"
    Params = MpcFlParams  # the parameters a config gives, checked against it
    #: Whether it solves a QP with its back end ``qp`` (else its rows' ``qp`` is empty).
    solves_qp = True
    #: What it asks of a plant besides :data:`bench.plants.base.RUN_NEEDS`.
    plant_needs = FL_NEEDS

    def reset(self, plant: FeedbackLinearizable, dt: float, bounds: InputBounds) -> None:
        """Build the Brunovsky model, the Laguerre MPC and the QP workspace for a run."""
        if not hasattr(plant, "linearizing_law"):
            raise TypeError(f"plant {plant.name!r} has no feedback linearization for mpc_fl")
        self.plant, self.dt, self.bounds = plant, float(dt), bounds
        A, B, C = brunovsky(plant.relative_degrees)
        n_in, n_chi = B.shape[1], A.shape[0] + C.shape[0]
        self.mpc = LaguerreMPC.from_settings(self.params, n_in, n_chi, dt, bounds, self.qp,
                                             self.qp_options)
        self.mpc.set_model(A, B, C)
        self._constrained = self.mpc.n_constraints > 0
        # With several inputs beta(x) may couple them (the arm: beta = M(theta)); the exact
        # rows are used throughout, decided once, since they are exact for a diagonal beta too.
        self._coupled = n_in > 1
        # the rows of coupled_rows: per input, its upper bound if finite, then its lower one
        sel, bnd = [], []
        for i, (lo, hi) in enumerate(zip(bounds.u_min, bounds.u_max)):
            for sign, b in ((1.0, hi), (-1.0, lo)):
                if math.isfinite(b):
                    sel.append([sign if j == i else 0.0 for j in range(n_in)])
                    bnd.append(sign * b)
        self._row_select = np.array(sel).reshape(-1, n_in)
        self._row_bound = np.array(bnd)
        # z' = A z + B v for the Brunovsky chains is a shift: each z'_j is z_{j+1} within
        # its chain and v_i at the chain's end. chi is gathered from [z, v] by index.
        n_z = A.shape[0]
        self._zdot_src = [int(np.flatnonzero(np.hstack([A[j], B[j]]))[0]) for j in range(n_z)]
        self._y_src = [int(np.flatnonzero(C[i])[0]) for i in range(C.shape[0])]
        self.v = np.zeros(n_in)  # v(t_0 - dt): the plant starts at rest, z' = 0
        target.prepare(self, plant)
        horizon.prepare(self, plant, A, B)
        self._points_family = ("mimo" if n_in > 1 else "siso") + "_points"
        observer.prepare(self, plant, n_in)

    def chi(self, x, r: np.ndarray, z=None) -> np.ndarray:
        """Return ``chi = [z'; y - r]`` (Eq. 20), with ``z' = A z + B v(t_i - dt)``.

        ``z``: the chain's state if not the model's ``fl_state(x)`` (the observer's).
        """
        zv = list(self.plant.fl_state(x) if z is None else z)
        zv += self.v.tolist()
        e = [zv[j] - ri for j, ri in zip(self._y_src, r.tolist())]
        return np.array([zv[j] for j in self._zdot_src] + e)

    def coupled_rows(self, alpha: np.ndarray, beta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(G, h)``: the exact input bounds on the first sample as rows in ``eta``.

        ``u(t_i) = alpha + beta (v(t_i - dt) + dt L(0)^T eta)`` must lie in the bounds; with
        ``T = dt beta L(0)^T`` and ``w = alpha + beta v(t_i - dt)`` that is ``T eta <= u_max - w``
        and ``-T eta <= w - u_min``, one row per finite bound, in input order (upper, lower).
        When ``beta`` is not diagonal these rows couple the inputs: the v-bounds are not a box.
        """
        T = self.dt * (beta @ self.mpc._L0T)
        w = alpha + beta @ self.v
        S = self._row_select  # +e_i for an upper bound, -e_i for a lower one
        return S @ T, self._row_bound - S @ w

    def step(self, t: float, x, r: np.ndarray) -> StepResult:
        """Return ``u`` and ``v`` at this sample (tracking ``target.aim`` of ``r``).

        With an observer the MPC acts on its ``z_hat``, and ``v - sigma_bar`` is applied:
        that is the law's ``alpha`` shifted by ``-beta sigma_bar`` in the bounds and in ``u``.
        """
        if self._obs is None:
            return self._step(x, self.chi(x, target.aim(self, r)), None)
        z_hat, sig = observer.observe(self, x)
        res = self._step(x, self.chi(x, target.aim(self, r), z_hat), sig)
        self._v_app = res.v.copy()
        return res

    def _law(self, x, sig):
        alpha, beta = self.plant.linearizing_law(x)
        return (alpha, beta) if sig is None else (alpha - beta @ sig, beta)

    def _step(self, x, chi: np.ndarray, sig) -> StepResult:
        """:meth:`step` from ``chi``; ``sig``: the observers' ``sigma_bar``, or ``None``."""
        if self._constrained:
            alpha, beta = self._law(x, sig)
            if self._horizon is not None:  # the bounds at points of the prediction too
                G0, h0 = self.coupled_rows(alpha, beta)
                G, h = horizon.rows(self, self.plant.fl_state(x), G0, h0)
                vdot, res = self.mpc.rate_rows(chi, G, h, self._points_family)
                relaxed = not res.converged  # the points' rows contradict: the first alone
                if relaxed:
                    vdot, res = self.mpc.rate_rows(chi, G0, h0)
                self._eta = res.x
                self.v = self.v + self.dt * vdot
                return StepResult(alpha + beta @ self.v, self.v, res.iterations, res.converged,
                                  qp_failed=res.status == "failed",
                                  qp_inaccurate=later(res), fallback=relaxed)
            if self._coupled:
                vdot, res = self.mpc.rate_rows(chi, *self.coupled_rows(alpha, beta))
            else:
                v_min, v_max = v_bounds(alpha.tolist(), beta.tolist(), self.bounds.u_min,
                                        self.bounds.u_max)
                vdot, res = self.mpc.rate(chi, self.v.tolist(), v_min, v_max)
            self.v = self.v + self.dt * vdot
            return StepResult(alpha + beta @ self.v, self._applied(sig), res.iterations,
                              res.converged, qp_failed=res.status == "failed",
                              qp_inaccurate=later(res))
        self.v = self.v + self.dt * self.mpc.rate_unconstrained(chi)
        v = self._applied(sig)
        return StepResult(np.array(self.plant.fl_input(x, v)), v)

    def _applied(self, sig) -> np.ndarray:
        """Return the ``v`` the loop holds: the MPC's, less the observers' ``sigma_bar``."""
        return self.v if sig is None else self.v - sig

    def hold_law(self):
        """Return the law that realises a held ``v`` between samples: ``u = alpha + beta v``.

        The sampled loop evaluates it at every integration stage with ``fl_hold = "v"``.
        """
        return self.plant.fl_input

    def kernel(self, plant, plant_kernel, dt: float, bounds: InputBounds, reference):
        """Set up a run and return its compiled form (:mod:`bench.kernels.mpc_fl`).

        Raises :class:`~bench.kernels.base.NoCompiledForm` for a QP back end other than
        Hildreth's (the others are Python libraries).
        """
        from bench.kernels.base import NoCompiledForm
        from bench.kernels.mpc_fl import controller_kernel

        if self.qp != "hildreth":
            raise NoCompiledForm(f"mpc_fl with qp backend {self.qp!r} (compiled: hildreth)")
        if self.qp_options.get("impl", "auto") == "python":
            raise NoCompiledForm("mpc_fl with qp option impl = 'python'")
        self.reset(plant, dt, bounds)
        return target.aimed(self, controller_kernel(self), reference)
