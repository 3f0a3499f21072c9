"""MPC-JL: the Laguerre MPC on the plant's Jacobian linearization (Section 2.1).

The paper reviews this classical design in Section 2.1 but never runs it. The
plant is linearized once about the equilibrium ``(x_e, u_e)`` that holds the
reference at rest (``plant.equilibrium``), by central differences
(:func:`bench.plants.base.jacobians`): ``dx' = A dx + B du``, ``y = C x``. The
same continuous-time Laguerre MPC as MPC-FL and MPC-TSF
(:class:`~bench.controllers.laguerre_mpc.LaguerreMPC`) is built on ``(A, B, C)``
with ``chi = [x'; e]``, ``x' = A (x - x_e) + B (u(t_i - dt) - u_e)`` the model's
rate and ``e = y - r``, and the input rate ``u'`` expanded in Laguerre functions.
As for MPC-TSF the bounds apply to ``u`` itself, ``u(t_i) = u(t_i - dt) + dt
L(0)^T eta``, so the QP keeps ``u`` within them and the shared saturation is a
no-op. The linearization (and the MPC's matrices, by the accurate square-root
method) is built at the first sample and again only if the reference changes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bench.controllers import target
from bench.controllers.base import InputBounds, StepResult
from bench.controllers.laguerre_mpc import LaguerreMPC
from bench.controllers.mpc_fl import MpcFlParams
from bench.plants.base import jacobians


@dataclass(frozen=True)
class MpcJlParams(MpcFlParams):
    """MPC-JL settings: MPC-FL's ``p, N, Tp, Q, R``, ``target`` and ``target_margin``.

    ``Q`` weighs ``chi = [x'; e]`` and ``R`` weighs ``u'``; the defaults are the joint's
    (Eqs. 43 and 45 agree on them). With ``target = "reachable"`` the model is linearized
    at the target's equilibrium, and the target is tracked. MPC-FL's
    ``constraint_points`` is not built for it: its bounds, on ``u`` itself, stay on the
    first sample; nor is its ``observer``, of the Brunovsky chains MPC-JL does not use.
    """

    def __post_init__(self):
        super().__post_init__()
        if self.constraint_points != 1:
            raise ValueError("constraint_points", "1 for mpc_jl (the bounds along the horizon "
                             "are built for mpc_fl only)", self.constraint_points)
        if self.observer != "none":
            raise ValueError("observer", "'none' for mpc_jl (the observer is of the Brunovsky "
                             "chains: mpc_fl and lqt_fl)", self.observer)


@dataclass
class MpcJl:
    """MPC on the Jacobian linearization at the reference's equilibrium (not in the paper)."""

    params: MpcJlParams = field(default_factory=MpcJlParams)
    qp: str = "hildreth"
    qp_options: dict = field(default_factory=dict)
    name = "mpc_jl"
    Params = MpcJlParams  # the parameters a config gives, checked against it
    #: Whether it solves a QP with its back end ``qp`` (else its rows' ``qp`` is empty).
    solves_qp = True
    #: What it asks of a plant besides :data:`bench.plants.base.RUN_NEEDS`.
    plant_needs = ("equilibrium()",)

    def reset(self, plant, dt: float, bounds: InputBounds) -> None:
        """Prepare the Laguerre MPC's model-independent parts; the model comes at t_0."""
        prm = self.params
        self.plant, self.dt, self.bounds = plant, float(dt), bounds
        self.mpc = LaguerreMPC.from_settings(prm, plant.n_u, plant.n_x + plant.n_y, dt,
                                             bounds, self.qp, self.qp_options)
        self._ref = None
        self.u = np.zeros(plant.n_u)  # u(t_0 - dt): the plant starts at rest
        target.prepare(self, plant)

    def step(self, t: float, x, r: np.ndarray) -> StepResult:
        """Return ``u``, the Laguerre MPC's on the linearized model (of :func:`aim` of ``r``)."""
        r = target.aim(self, r)
        key = tuple(r.tolist())
        if self._ref is None or self._ref[0] != key:
            self._linearize(r)
        _, x_e, u_e, A, B = self._ref
        xa = np.asarray(x, float)
        chi = np.concatenate((A @ (xa - x_e) + B @ (self.u - u_e),
                              np.asarray(self.plant.output(xa), float) - r))
        res = self.mpc.input_step(chi, self.u, self.bounds)
        self.u = res.u.copy()
        return res

    def _linearize(self, r: np.ndarray) -> None:
        """Build the model at the equilibrium holding ``r`` and hand it to the MPC."""
        x_e, u_e = self.plant.equilibrium(r)
        A, B, C = jacobians(self.plant, x_e, u_e)
        self.mpc.set_model(A, B, C)
        self._ref = (tuple(r.tolist()), np.asarray(x_e, float), np.asarray(u_e, float), A, B)

    def kernel(self, plant, plant_kernel, dt: float, bounds: InputBounds, reference):
        """Return the compiled form of this controller for a run (:mod:`bench.kernels.mpc_jl`).

        The reference is known here, so the linearization the first sample would build is
        built now (:meth:`reset`, then the same model); Hildreth runs compiled inside the
        step. Another QP back end, or Hildreth with ``impl = "python"``, has no compiled form.
        """
        from bench.kernels import mpc_jl
        from bench.kernels.base import ControllerKernel, NoCompiledForm

        if self.qp != "hildreth":
            raise NoCompiledForm(f"mpc_jl has a compiled form with qp = 'hildreth' only, "
                                 f"not {self.qp!r}")
        if self.qp_options.get("impl", "auto") == "python":
            raise NoCompiledForm("mpc_jl with qp option impl = 'python'")
        names = ("output",)
        for name in names:
            plant_kernel.function(name)
        self.reset(plant, dt, bounds)
        self._linearize(target.aim(self, np.asarray(reference, float).reshape(plant.n_y)))
        _, x_e, u_e, A, B = self._ref
        data = mpc_jl.pack(self.mpc, A, B, x_e, u_e, bounds)
        return target.aimed(self, ControllerKernel(mpc_jl.step, data, names, holds_v=False,
                                                   check=mpc_jl.check), reference)
