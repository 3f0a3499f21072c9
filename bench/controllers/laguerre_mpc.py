"""The continuous-time Laguerre MPC shared by MPC-FL and MPC-TSF (Eqs. 20-41).

Given a linear model ``z' = A z + B v``, ``y = C z`` it forms the augmented
model in ``chi = [z'; e]`` (Eqs. 20-25), the prediction matrices (Eq. 34) and
the constraint on the first sample (Eqs. 28-31): with ``v`` obtained from the
optimal rate by ``v(t_i) = v(t_i - dt) + dt L(0)^T eta``, the bounds
``v_min <= v(t_i) <= v_max`` read::

    dt L(0)^T eta <= v_max - v(t_i - dt)
   -dt L(0)^T eta <= v(t_i - dt) - v_min

one pair of rows per input. MPC-FL hands it the Brunovsky model once; MPC-TSF
hands it a blended model at every sample, with ``v`` standing for ``u`` itself.

**When the QP back end fails** (raises, or returns a non-finite solution) the rate is
taken as zero: the controller keeps its previous input ``v(t_i - dt)``, which met the
bounds at the previous sample. The result then has status ``"failed"`` and
``extras["failed"] = True``; the closed loop counts such samples (``qp_failures``) and
goes on. A solve that stops at its iteration cap is used as it is and counted apart, and
so is one that the back end calls solved but that misses the QP's own optimality or
feasibility test (``QPResult.inaccurate``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from bench import qp as qp_backends
from bench.controllers.base import (
    InputBounds,
    StepResult,
    check_weight,
    later,
    saturate,
    weight_matrix,
)
from bench.controllers.laguerre import (
    LaguerreNetwork,
    Prediction,
    PredictionBuilder,
    augmented_model,
)
from bench.qp.problem import QPResult

#: Largest number of Laguerre functions per input; the paper uses 5 and 7.
MAX_N = 50


def per_input(value, n: int, what: str) -> list:
    """Return ``value`` once per input: a list of ``n`` entries, or one value repeated."""
    if isinstance(value, (list, tuple)):
        if len(value) != n:
            raise ValueError(what, f"one value, or one per input ({n})", value)
        return list(value)
    return [value] * n


def check_settings(prm) -> None:
    """Check the Laguerre MPC settings ``p, N, Tp, Q, R`` of a parameter dataclass.

    Raises ``ValueError(key, expected, got)``, the form the config turns into its one-line
    error. Shared by MPC-FL and MPC-TSF.
    """
    for p in prm.p if isinstance(prm.p, list) else [prm.p]:
        if not p > 0:
            raise ValueError("p", "a positive Laguerre scaling factor", p)
    for n in prm.N if isinstance(prm.N, list) else [prm.N]:
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_N:
            raise ValueError("N", f"a number of Laguerre functions from 1 to {MAX_N}", n)
    if not prm.Tp > 0:
        raise ValueError("Tp", "a positive prediction horizon [s]", prm.Tp)
    check_weight(prm.Q, "Q")
    check_weight(prm.R, "R", positive=True)


class LaguerreMPC:
    """Laguerre MPC on a linear model, with bounds on the first-sample input.

    Parameters
    ----------
    Q, R
        Weights on ``chi`` and on ``v'`` (Eq. 26).
    networks
        One Laguerre network per input.
    Tp
        Prediction horizon [s].
    dt
        Control interval [s].
    bounded
        Per input, whether it has finite bounds (rows are built only for those).
    qp, qp_options
        QP back end name and its options.
    gramian
        How ``Omega`` and ``Psi`` are computed, see
        :class:`~bench.controllers.laguerre.PredictionBuilder`.

    Notes
    -----
    :meth:`set_model` hands it the model; MPC-FL does so once per run, MPC-TSF at
    every sample. The constraint rows ``M_bar`` depend only on the networks and ``dt``.
    """

    def __init__(self, Q: np.ndarray, R: np.ndarray, networks: Sequence[LaguerreNetwork],
                 Tp: float, dt: float, bounded: Sequence[bool], qp: str = "hildreth",
                 qp_options: dict | None = None, gramian: str = "square-root"):
        self.build = PredictionBuilder(Q, R, networks, Tp, gramian)
        self.dt = dt
        self.qp, self.qp_options = qp, dict(qp_options or {})
        L0 = self.build.L0  # (n_eta, n_in)
        rows, self._row_input, self._row_sign = [], [], []
        for i, b in enumerate(bounded):
            if b:
                rows += [dt * L0[:, i], -dt * L0[:, i]]
                self._row_input += [i, i]
                self._row_sign += [1.0, -1.0]
        self.M_bar = np.array(rows).reshape(-1, L0.shape[0])  # Eq. (30)
        self._L0T = L0.T.copy()
        self.pred: Prediction | None = None
        self._workspace_of = None
        #: When a list, every QP solved is appended to it (see :meth:`_record`).
        self.recorder: list | None = None
        self.family = ("siso" if L0.shape[1] == 1 else "mimo") + "_box"

    def set_model(self, A: np.ndarray, B: np.ndarray, C: np.ndarray) -> None:
        """Use the model ``z' = A z + B v``, ``y = C z`` from now on (Eqs. 24-25, 34)."""
        self.set_augmented(*augmented_model(A, B, C), keep=True)

    def set_augmented(self, A_g: np.ndarray, B_g: np.ndarray, keep: bool = False) -> None:
        """Use the augmented model ``chi' = A_g chi + B_g v'`` (Eq. 25) from now on.

        ``keep``: the model is fixed over the run (see :class:`PredictionBuilder`).
        """
        self.A_g, self.B_g = A_g, B_g
        self.pred = self.build(A_g, B_g, keep)
        self.workspace = self._new_workspace(self.M_bar)

    def _new_workspace(self, G: np.ndarray):
        """Return a workspace of the QP back end for the present ``Omega`` and rows ``G``.

        The first one is made through :func:`bench.qp.setup`, which checks the options;
        the later ones (MPC-TSF makes one at every sample) by the back end directly.
        """
        if self._workspace_of is None:
            ws = qp_backends.setup(self.qp, self.pred.Omega, G, self.pred.R11,
                                   **self.qp_options)
            self._workspace_of = qp_backends.QP_BACKENDS[self.qp]
            return ws
        return self._workspace_of(self.pred.Omega, G, self.pred.R11, **self.qp_options)

    @property
    def K_mpc(self) -> np.ndarray:
        """Unconstrained state feedback ``v' = -K_mpc chi`` of the present model (Eqs. 40-41)."""
        return self.pred.K_mpc

    @classmethod
    def from_settings(cls, prm, n_in: int, n_chi: int, dt: float, bounds: InputBounds,
                      qp: str, qp_options: dict, gramian: str = "square-root") -> LaguerreMPC:
        """Build from a parameter dataclass with ``p, N, Tp, Q, R``, for ``n_in`` inputs."""
        nets = [LaguerreNetwork(float(p), int(n)) for p, n in
                zip(per_input(prm.p, n_in, "p"), per_input(prm.N, n_in, "N"))]
        bounded = [math.isfinite(lo) or math.isfinite(hi)
                   for lo, hi in zip(bounds.u_min, bounds.u_max)]
        return cls(weight_matrix(prm.Q, n_chi, "Q"), weight_matrix(prm.R, n_in, "R"), nets,
                   prm.Tp, dt, bounded, qp, qp_options, gramian)

    @property
    def n_constraints(self) -> int:
        """Number of inequality rows."""
        return self.M_bar.shape[0]

    def gamma(self, v_prev, v_min, v_max) -> np.ndarray:
        """Right-hand side ``gamma_bar`` of Eq. (31), rows ordered as :attr:`M_bar`."""
        return np.array([v_max[i] - v_prev[i] if s > 0 else v_prev[i] - v_min[i]
                         for i, s in zip(self._row_input, self._row_sign)])

    def rate_unconstrained(self, chi: np.ndarray) -> np.ndarray:
        """Return ``v'(0) = -K_mpc chi`` (Eq. 40), the closed form without constraints."""
        return -(self.K_mpc @ chi)

    def rate_rows(self, chi: np.ndarray, G: np.ndarray, h: np.ndarray,
                  family: str | None = None):
        """Solve with general inequality rows ``G eta <= h`` and return ``(v'(0), QPResult)``.

        For bounds that couple the inputs (the MIMO v-bounds ``u_min - C <= M v <= u_max - C``)
        or that hold at points of the horizon too (``family``, as recorded: ``siso_points``,
        ``mimo_points``). The factor of ``Omega`` is kept; only the rows change.
        """
        ws = self.workspace
        if hasattr(ws, "set_rows"):
            ws.set_rows(G)
        else:
            ws = self._new_workspace(G)
        q = self.pred.Psi @ chi
        res = _solve_or_fail(ws, q, h, -(self.pred.K_eta @ chi))
        if self.recorder is not None:
            self._record(q, G, h, res, family or ("mimo_coupled" if self._L0T.shape[0] > 1
                                                  else "siso_box"))
        return self._L0T @ res.x, res

    def rate(self, chi: np.ndarray, v_prev, v_min, v_max):
        """Solve the constrained problem (Eqs. 28, 33) and return ``(v'(0), QPResult)``.

        ``v_prev``, ``v_min`` and ``v_max`` are sequences with one entry per input.
        """
        q, h = self.pred.Psi @ chi, self.gamma(v_prev, v_min, v_max)
        res = _solve_or_fail(self.workspace, q, h, -(self.pred.K_eta @ chi))
        if self.recorder is not None:
            self._record(q, self.M_bar, h, res, self.family)
        return self._L0T @ res.x, res

    def input_step(self, chi: np.ndarray, u_prev: np.ndarray, bounds: InputBounds) -> StepResult:
        """Return the step of a controller whose MPC acts on ``u`` itself (MPC-TSF, MPC-JL).

        ``u(t_i) = u(t_i - dt) + dt u'(0)``, with the constrained rate when the bounds give
        rows and the closed form otherwise, then the shared saturation (a no-op when the
        QP kept ``u`` within the bounds; there for uniformity with the other baselines).
        """
        if self.n_constraints:
            udot, res = self.rate(chi, u_prev.tolist(), bounds.u_min, bounds.u_max)
            it, ok, failed = res.iterations, res.converged, res.status == "failed"
            bad = later(res)
        else:
            udot, it, ok, failed, bad = self.rate_unconstrained(chi), 0, True, False, False
        u_raw = u_prev + self.dt * udot
        return StepResult(saturate(u_raw, bounds), None, it, ok, u_raw=u_raw,
                          qp_failed=failed, qp_inaccurate=bad)

    def _record(self, q, G, h, res, family: str) -> None:
        """Keep this QP, its solution and how many rows are active at it."""
        if res.extras.get("failed"):
            return
        scale = max(1.0, float(np.abs(res.lam).max())) if len(res.lam) else 1.0
        self.recorder.append({
            "family": family, "Omega": self.pred.Omega, "R11": self.pred.R11, "q": q,
            "G": G, "h": h, "x": res.x, "lam": res.lam,
            "n_active": int(np.sum(res.lam > 1e-9 * scale)),
            "iterations": res.iterations, "converged": res.converged})


def _solve_or_fail(ws, q: np.ndarray, h: np.ndarray, x_unc: np.ndarray) -> QPResult:
    """Solve, or return the fallback (``eta = 0``: the previous input kept) on failure."""
    try:
        res = ws.solve(q, h, x_unc=x_unc)
        if res.x is not None and np.isfinite(res.x).all():
            return res
        why = f"{res.status}: no finite solution"
    except (ArithmeticError, ValueError, RuntimeError, np.linalg.LinAlgError) as exc:
        why = f"{type(exc).__name__}: {exc}"
    return QPResult(np.zeros(len(q)), np.zeros(len(h)), False, 0, "failed",
                    {"failed": True, "why": why})
