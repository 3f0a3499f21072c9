"""The flexible-joint mechanism of Section 4.1 (Eq. 42, Table 2).

State ``x = [q1, q1', q2, q2']``: ``q1`` the link angle (the output), ``q2`` the
motor angle [rad], and their rates [rad/s]. The input ``u`` is the motor torque
[N m]. The dynamics (Eq. 42) are::

    I q1'' + M g L sin(q1) + K (q1 - q2) = 0
    J q2'' - K (q1 - q2) = u

There is no damping in the model, as in the paper.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bench.plants.base import Vector


@dataclass(frozen=True)
class FlexJointParams:
    """Parameters of the flexible joint, defaulting to Table 2.

    Attributes
    ----------
    I : link inertia I_m [kg m^2]
    J : motor inertia J_m [kg m^2]
    M : link mass M_m [kg]
    L : distance from the joint to the link's centre of mass L_m [m]
    K : spring constant K_m [N m/rad] (Table 2 prints the unit as N/rad)
    g : gravitational acceleration [m/s^2]
    """

    I: float = 1.0  # noqa: E741 - the paper's symbol
    J: float = 1.0
    M: float = 1.0
    L: float = 1.0
    K: float = 100.0
    g: float = 9.81

    def __post_init__(self):
        for key in ("I", "J", "K"):
            if not getattr(self, key) > 0:
                raise ValueError(key, "a positive number", getattr(self, key))
        for key in ("M", "L", "g"):
            if not getattr(self, key) >= 0:
                raise ValueError(key, "a non-negative number", getattr(self, key))


class FlexJoint:
    """Flexible-joint mechanism, Eq. (42) and Table 2 of Kuo & Pongpanyaporn (2022).

    Parameters
    ----------
    params
        Physical parameters (Table 2 by default).
    x0
        Initial state; the link and motor at rest at zero by default.
    """

    name = "flexjoint"
    n_x, n_u, n_y = 4, 1, 1
    state_names = ("q1", "q1_dot", "q2", "q2_dot")
    input_names = ("u",)
    output_names = ("q1",)
    relative_degrees = (4,)
    Params = FlexJointParams

    def __init__(self, params: FlexJointParams | None = None, x0: Vector | None = None):
        self.params = params or FlexJointParams()
        p = self.params
        self.x0 = tuple(float(v) for v in (x0 if x0 is not None else (0.0,) * 4))
        # Shorthands used in the hot paths below.
        self._mgl_i = p.M * p.g * p.L / p.I
        self._k_i = p.K / p.I
        self._k_j = p.K / p.J
        self._b = p.K / (p.I * p.J)  # L_g L_f^3 z1: never zero for K > 0

    def initial_state(self) -> tuple[float, ...]:
        """Return ``x(0)``."""
        return self.x0

    def dynamics(self, t: float, x: Vector, u: Vector) -> tuple[float, ...]:
        """Return ``x'`` of Eq. (42)."""
        q1, w1, q2, w2 = x
        s = q1 - q2
        return (w1, -self._mgl_i * math.sin(q1) - self._k_i * s,
                w2, self._k_j * s + u[0] / self.params.J)

    def output(self, x: Vector) -> tuple[float, ...]:
        """Return ``y = q1``."""
        return (x[0],)

    def equilibrium(self, y_ref: Vector) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(x_e, u_e)`` holding ``q1 = y_ref`` at rest.

        At rest the spring carries the gravity torque, ``K (q2 - q1) = M g L sin q1``,
        and the motor holds the spring, ``u = K (q2 - q1) = M g L sin q1``.
        """
        p = self.params
        r = float(y_ref[0])
        tau = p.M * p.g * p.L * math.sin(r)
        return np.array([r, 0.0, r + tau / p.K, 0.0]), np.array([tau])

    # --- input-state feedback linearization (Eqs. 4-7) -------------------------
    def fl_state(self, x: Vector) -> tuple[float, ...]:
        """Return ``z = [q1, q1', q1'', q1''']`` (Eq. 5 with ``z1 = q1``)."""
        q1, w1, q2, w2 = x
        z3 = -self._mgl_i * math.sin(q1) - self._k_i * (q1 - q2)
        z4 = -self._mgl_i * math.cos(q1) * w1 - self._k_i * (w1 - w2)
        return (q1, w1, z3, z4)

    def _a(self, x: Vector) -> float:
        """Return ``L_f^4 z1``, the drift of ``z4' = a(x) + b u``."""
        q1, w1, q2, _ = x
        sq, cq = math.sin(q1), math.cos(q1)
        z3 = -self._mgl_i * sq - self._k_i * (q1 - q2)
        return (self._mgl_i * sq * w1 * w1 - (self._mgl_i * cq + self._k_i) * z3
                + self._b * self.params.K * (q1 - q2))

    def linearizing_law(self, x: Vector) -> tuple[np.ndarray, np.ndarray]:
        """Return ``alpha = -a/b`` and ``beta = 1/b`` of Eq. (7).

        ``b = K / (I J)`` is constant; ``a`` holds the stiff term ``K^2 (q1 - q2)/(I J)``.
        """
        return np.array([-self._a(x) / self._b]), np.array([[1.0 / self._b]])

    def fl_input(self, x: Vector, v: Vector) -> tuple[float, ...]:
        """Return ``u = alpha(x) + beta v`` (Eq. 6)."""
        return ((v[0] - self._a(x)) / self._b,)
