"""MPC-TSF: the Laguerre MPC on a Takagi-Sugeno fuzzy model (Section 2.4; Section 4, item 2).

The plant supplies a Takagi-Sugeno model (its rules, premise variables and
memberships; for the joint see :meth:`bench.plants.flexjoint.FlexJoint.ts_model`).
At every sample the rules are blended at the current state (Eqs. 13-15), giving
``x' = A x + B u``, ``y = C x``, and the same continuous-time Laguerre MPC as
MPC-FL (:class:`~bench.controllers.laguerre_mpc.LaguerreMPC`, Eq. 45) is built on
it, with ``chi = [x'; e]`` and the rate ``u'`` expanded in Laguerre functions. The
bounds apply to ``u`` itself (``u(t_i) = u(t_i - dt) + dt L(0)^T eta``), so the QP,
solved by Hildreth, keeps ``u`` within them; the shared saturation is then a no-op
kept for uniformity with the other baselines.

The difference from MPC-FL is only the model the MPC is handed and that its
matrices are rebuilt at every sample; because they are, ``Omega`` and ``Psi`` are
computed by the fast Van Loan method (about 70 µs), which for these models agrees
with the square-root method to 1e-7 or better (``tests/test_baselines.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from bench.controllers.base import (
    InputBounds,
    StepResult,
)
from bench.controllers.laguerre import augmented_model
from bench.controllers.laguerre_mpc import LaguerreMPC, check_settings
from bench.plants.base import TakagiSugeno, needs
from bench.plants.fuzzy import TSModel


@dataclass(frozen=True)
class MpcTsfParams:
    """MPC-TSF settings; defaults are the joint's Eq. (45).

    Attributes
    ----------
    p, N, Tp, Q, R : as for MPC-FL; ``Q`` weighs ``chi = [x'; e]`` and ``R`` weighs ``u'``
    premise_range : the range of the premise variables over which the fuzzy model is
        exact, handed to the plant's ``ts_model`` [rad]
    gramian : ``"van-loan"`` (default) or ``"square-root"``, see ``PredictionBuilder``
    """

    p: float | list[float] = 0.5
    N: int | list[int] = 5
    Tp: float = 100.0
    Q: float | list[float] | list[list[float]] = 1.0
    R: float | list[float] | list[list[float]] = 1.0
    premise_range: float = math.pi
    gramian: str = "van-loan"

    def __post_init__(self):
        if self.gramian not in ("van-loan", "square-root"):
            raise ValueError("gramian", "'van-loan' or 'square-root'", self.gramian)
        check_settings(self)


@dataclass
class MpcTsf:
    """MPC-TSF (Section 4, item 2 of Kuo & Pongpanyaporn, 2022)."""

    params: MpcTsfParams = field(default_factory=MpcTsfParams)
    qp: str = "hildreth"
    qp_options: dict = field(default_factory=dict)
    name = "mpc_tsf"
    Params = MpcTsfParams  # the parameters a config gives, checked against it
    #: Whether it solves a QP with its back end ``qp`` (else its rows' ``qp`` is empty).
    solves_qp = True
    #: What it asks of a plant besides :data:`bench.plants.base.RUN_NEEDS`.
    plant_needs = needs(TakagiSugeno)

    def reset(self, plant, dt: float, bounds: InputBounds) -> None:
        """Build the fuzzy model and the Laguerre MPC's state-independent parts."""
        if not hasattr(plant, "ts_model"):
            raise TypeError(f"plant {plant.name!r} has no Takagi-Sugeno model for mpc_tsf")
        prm = self.params
        self.plant, self.dt, self.bounds = plant, float(dt), bounds
        self.ts = plant.ts_model(prm.premise_range)
        n_in, n_chi = plant.n_u, plant.n_x + plant.n_y
        self.mpc = LaguerreMPC.from_settings(prm, n_in, n_chi, dt, bounds, self.qp,
                                             self.qp_options, prm.gramian)
        # The augmented model (Eq. 25) is linear in (A, B, C), so the blend of the rules'
        # augmented models is the augmented blend: the rules are augmented once, here.
        aug = [augmented_model(A, B, C) for A, B, C in zip(self.ts.A, self.ts.B, self.ts.C)]
        self._ts_aug = TSModel(tuple(a for a, _ in aug), tuple(b for _, b in aug), self.ts.C,
                               self.ts.memberships, self.ts.description)
        self._pad_x = np.zeros(plant.n_y)  # [x; 0]: A_g [x; 0] + B_g u = [A x + B u; C x]
        self._pad_r = np.zeros(plant.n_x)
        self.u = np.zeros(n_in)  # u(t_0 - dt): the plant starts at rest

    def step(self, t: float, x, r: np.ndarray) -> StepResult:
        """Blend the rules at ``x``, rebuild the MPC and return ``u``."""
        xa = np.asarray(x, float)
        A_g, B_g, _ = self._ts_aug.blend(xa)
        self.mpc.set_augmented(A_g, B_g)
        chi = A_g @ np.concatenate((xa, self._pad_x)) + B_g @ self.u \
            - np.concatenate((self._pad_r, r))
        res = self.mpc.input_step(chi, self.u, self.bounds)
        self.u = res.u.copy()
        return res

    def kernel(self, plant, plant_kernel, dt: float, bounds: InputBounds, reference):
        """Return the compiled form (:mod:`bench.kernels.mpc_tsf`) for a run on ``plant``.

        Set up by :meth:`reset`; ``data`` holds the rules' augmented models side by side,
        the parts of Van Loan's block matrix that do not depend on the model, the rows
        ``M_bar`` and ``u(t_i - dt)``. Needs the Hildreth back end, the Van Loan Gramian
        and the plant's compiled ``ts_memberships``.
        """
        from bench.kernels import mpc_tsf as k
        from bench.kernels.base import ControllerKernel, NoCompiledForm
        from bench.qp.hildreth import MAX_ITER, TOL

        if self.qp != "hildreth":
            raise NoCompiledForm(f"mpc_tsf has a compiled form with the hildreth QP back end "
                                 f"only, not {self.qp!r}")
        if self.params.gramian != "van-loan":
            raise NoCompiledForm("mpc_tsf has a compiled form with gramian = 'van-loan' only")
        if self.qp_options.get("impl", "auto") == "python":
            raise NoCompiledForm("mpc_tsf with qp option impl = 'python'")
        unknown = set(self.qp_options) - {"max_iter", "tol", "impl"}
        if unknown:
            raise NoCompiledForm(f"mpc_tsf's compiled form takes no QP option(s) "
                                 f"{sorted(unknown)}")
        plant_kernel.function("ts_memberships")
        self.reset(plant, dt, bounds)
        mpc, build = self.mpc, self.mpc.build
        n_in, n_chi, n_eta = build.n_in, build.n_chi, build.n_eta
        n_rules = len(self._ts_aug.A)
        m = mpc.n_constraints
        opts = self.qp_options
        fpar = np.array([self.params.premise_range, build._h_vl, self.dt,
                         float(opts.get("tol", TOL))])
        ipar = np.array([build._m_vl, int(opts.get("max_iter", MAX_ITER)), n_chi, n_in],
                        dtype=np.int64)
        W = np.ascontiguousarray(self._ts_aug._W)
        lo, hi = bounds.arrays
        data = (fpar, ipar, W, np.zeros(n_rules), np.zeros(W.shape[1]), build._M.copy(),
                np.zeros_like(build._M), np.zeros_like(build._M),
                np.ascontiguousarray(build._L0T_h), np.ascontiguousarray(mpc._L0T),
                np.ascontiguousarray(mpc.M_bar.reshape(m, n_eta)),
                np.array(mpc._row_input, dtype=np.int64).reshape(m),
                np.array(mpc._row_sign, float).reshape(m), lo.copy(), hi.copy(),
                self.u.copy(), np.zeros(n_eta), np.zeros(m), np.zeros(n_eta), np.zeros(m),
                np.zeros(1, dtype=np.int64))
        return ControllerKernel(k.step, data, plant_functions=("ts_memberships",),
                                holds_v=False, check=k.check,
                                failures=("Omega is not positive definite",))
