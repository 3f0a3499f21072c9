"""LQT-FL: linear quadratic tracking on the feedback-linearized model (Section 4, item 1).

The plant is linearized by the same input-state feedback as MPC-FL, and an LQR
on the Brunovsky chain ``z' = A z + B v`` gives ``v``; ``u = alpha(x) + beta(x) v``
(Eq. 6) is then saturated to the bounds. The paper does not say which tracking
form it used, so three are offered (``form``):

``"error"``
    a regulator on the error state: ``v = -K (z - z_ref)``, ``z_ref`` the chain at
    rest at the reference (``y = r``, derivatives zero); ``K`` the LQR gain of
    ``(A, B)`` with ``Q`` on ``z`` (``n_z x n_z``).
``"integral"``
    the same with integral action: the state ``[z - z_ref; int (y - r) dt]`` and
    ``Q`` on it (``(n_z + n_y)`` square).
``"augmented"``
    the LQR of the augmented model of Eq. (24), ``chi = [z'; e]`` with input ``v'``:
    ``v' = -K chi``, ``v`` integrated over each interval. It is the limit of the
    Laguerre MPC as ``Tp`` and ``N`` grow, so it isolates the effect of the control
    design, which is the comparison the paper draws.

The Riccati equation is solved by ``scipy.linalg.solve_continuous_are``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla

from bench.controllers import observer, target
from bench.controllers.base import (
    InputBounds,
    StepResult,
    check_weight,
    saturate,
    weight_matrix,
)
from bench.controllers.feedback_linearization import brunovsky
from bench.controllers.laguerre import augmented_model
from bench.plants.base import FL_NEEDS

FORMS = ("error", "integral", "augmented")


@dataclass(frozen=True)
class LqtFlParams:
    """LQT-FL settings; defaults are the joint's Eq. (46).

    Attributes
    ----------
    Q : state weight: a scalar times the identity, a diagonal or a matrix
    R : weight on ``v`` (``v'`` for the augmented form)
    form : ``"error"``, ``"integral"`` or ``"augmented"`` (see the module docstring)
    target, target_margin : as MPC-FL's (:mod:`bench.controllers.target`): ``"reachable"``
        tracks the steady-state target nearest the reference
    observer, observer_bandwidth, observer_order : as MPC-FL's
        (:mod:`bench.controllers.observer`): ``"eso"`` puts the gain on the estimated
        chain and applies ``v`` less the estimated disturbance
    """

    Q: float | list[float] | list[list[float]] = 1.0
    R: float | list[float] | list[list[float]] = 1.0
    form: str = "error"
    target: str = "reference"
    target_margin: float = 0.05
    observer: str = "none"
    observer_bandwidth: float = 40.0
    observer_order: int = 3

    def __post_init__(self):
        if self.form not in FORMS:
            raise ValueError("form", f"one of {', '.join(FORMS)}", self.form)
        check_weight(self.Q, "Q")
        check_weight(self.R, "R", positive=True)
        target.check_target(self)
        observer.check_observer(self)


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Return the LQR gain ``K = R^-1 B^T P`` with ``P`` from the continuous ARE."""
    P = sla.solve_continuous_are(A, B, Q, R)
    return np.linalg.solve(R, B.T @ P)


@dataclass
class LqtFl:
    """LQT-FL (Section 4, item 1 of Kuo & Pongpanyaporn, 2022)."""

    params: LqtFlParams = field(default_factory=LqtFlParams)
    qp: str = "hildreth"  # unused: LQT-FL solves no QP
    qp_options: dict = field(default_factory=dict)
    name = "lqt_fl"
    Params = LqtFlParams  # the parameters a config gives, checked against it
    #: Whether it solves a QP with its back end ``qp`` (else its rows' ``qp`` is empty).
    solves_qp = False
    #: What it asks of a plant besides :data:`bench.plants.base.RUN_NEEDS`.
    plant_needs = FL_NEEDS

    def reset(self, plant, dt: float, bounds: InputBounds) -> None:
        """Compute the gain for this plant's chain."""
        if not hasattr(plant, "linearizing_law"):
            raise TypeError(f"plant {plant.name!r} has no feedback linearization for lqt_fl")
        self.plant, self.dt, self.bounds = plant, float(dt), bounds
        A, B, C = brunovsky(plant.relative_degrees)
        n_z, n_in, n_y = A.shape[0], B.shape[1], C.shape[0]
        form = self.params.form
        if form == "error":
            Ad, Bd = A, B
        elif form == "integral":
            Ad = np.block([[A, np.zeros((n_z, n_y))], [C, np.zeros((n_y, n_y))]])
            Bd = np.vstack([B, np.zeros((n_y, n_in))])
        else:
            Ad, Bd = augmented_model(A, B, C)
        Q = weight_matrix(self.params.Q, Ad.shape[0], "Q")
        R = weight_matrix(self.params.R, n_in, "R")
        self.K = lqr_gain(Ad, Bd, Q, R)
        self._A, self._B, self._C = A, B, C
        self.v = np.zeros(n_in)
        self.xi = np.zeros(n_y)  # integral of the tracking error
        target.prepare(self, plant)
        observer.prepare(self, plant, n_in)

    def step(self, t: float, x, r: np.ndarray) -> StepResult:
        """Return the saturated ``u`` and the ``v`` it came from (tracking ``aim(r)``)."""
        r = target.aim(self, r)
        if self._obs is None:
            z, sig = np.array(self.plant.fl_state(x)), None
        else:  # the gain on the observers' chain, v - sigma_bar applied
            z, sig = observer.observe(self, x)
        e = self._C @ z - r
        form = self.params.form
        if form == "augmented":
            chi = np.concatenate((self._A @ z + self._B @ self.v, e))
            self.v = self.v - self.dt * (self.K @ chi)
        else:
            dz = z - self._C.T @ r
            if form == "integral":
                dz = np.concatenate((dz, self.xi))
                self.xi = self.xi + self.dt * e
            self.v = -(self.K @ dz)
        alpha, beta = self.plant.linearizing_law(x)
        v = self.v if sig is None else self.v - sig
        u = alpha + beta @ v
        u_sat = saturate(u, self.bounds)
        if sig is not None:  # the observer's input: the v the saturated u realises (its
            # anti-windup: else it takes the saturation for a disturbance and winds up)
            self._v_app = v if np.array_equal(u_sat, u) else np.linalg.solve(
                beta, u_sat - alpha)
        return StepResult(u_sat, v, u_raw=u)

    def hold_law(self):
        """Return the law that realises a held ``v`` between samples: ``u = alpha + beta v``.

        The sampled loop evaluates it at every integration stage with ``fl_hold = "v"``.
        """
        return self.plant.fl_input

    def kernel(self, plant, plant_kernel, dt: float, bounds: InputBounds, reference):
        """Return the compiled form of this controller for a run (:mod:`bench.kernels.lqt_fl`).

        Set up by :meth:`reset` (the gain ``K``), with ``v`` and ``xi`` at zero in its data.
        """
        from bench.kernels import lqt_fl
        from bench.kernels.base import ControllerKernel

        names = ("fl_state", "linearizing_law")
        for name in names:
            plant_kernel.function(name)
        self.reset(plant, dt, bounds)
        data = lqt_fl.pack(self.K, self._A, self._B, self._C, bounds, self.dt,
                           FORMS.index(self.params.form), self._obs)
        return target.aimed(self, ControllerKernel(lqt_fl.step, data, names, holds_v=True),
                            reference)
