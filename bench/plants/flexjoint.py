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
from bench.plants.fuzzy import TSModel


def sinc(a: float) -> float:
    """Return ``sin(a)/a``, with its limit 1 at ``a = 0``."""
    return math.sin(a) / a if abs(a) > 1e-8 else 1.0 - a * a / 6.0


def _sin_difference_ratio(r: float, e: float) -> float:
    """Return ``(sin(r + e) - sin(r)) / e``, with its limit ``cos(r)`` at ``e = 0``.

    Written as ``2 cos(r + e/2) sin(e/2) / e = cos(r + e/2) sinc(e/2)``, which has no
    cancellation for small ``e``.
    """
    return math.cos(r + 0.5 * e) * sinc(0.5 * e)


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
    state_units = ("rad", "rad/s", "rad", "rad/s")
    input_units = ("N m",)
    output_units = ("rad",)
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

    def symbolic_dynamics(self, x, u):
        """Return ``x'`` of Eq. (42) as a CasADi expression of CasADi ``x`` and ``u`` (NMPC)."""
        import casadi as ca

        s = x[0] - x[2]
        return ca.vertcat(x[1], -self._mgl_i * ca.sin(x[0]) - self._k_i * s,
                          x[3], self._k_j * s + u[0] / self.params.J)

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

    # --- state-dependent coefficients (Section 2.3) ---------------------------
    def sdc_error(self, x: Vector, x_ref: Vector, u_ref: Vector) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(A(x), B)`` of the error dynamics, for SDRE tracking.

        With ``e = x - x_ref`` and ``f(x_ref) + B u_ref = 0`` (an equilibrium),
        ``x' = A(x) e + B (u - u_ref)`` holds exactly. The one nonlinear term is
        factorized as ``sin(q1) - sin(r) = [(sin(r + e1) - sin(r)) / e1] e1``, whose
        coefficient tends to ``cos(r)`` as ``e1 -> 0``: at the reference ``A`` is the
        Jacobian. A factorization of the plant's own ``f(x) = A(x) x``
        (``sin(q1) = (sin(q1)/q1) q1``) cannot hold the link against gravity: its
        regulator drives ``x`` to zero, not to ``x_ref``.
        """
        p = self.params
        r = float(x_ref[0])
        a = self._mgl_i * _sin_difference_ratio(r, float(x[0]) - r)
        A = np.array([[0.0, 1.0, 0.0, 0.0],
                      [-a - self._k_i, 0.0, self._k_i, 0.0],
                      [0.0, 0.0, 0.0, 1.0],
                      [self._k_j, 0.0, -self._k_j, 0.0]])
        return A, np.array([[0.0], [0.0], [0.0], [1.0 / p.J]])

    # --- Takagi-Sugeno fuzzy model (Section 2.4) ------------------------------
    def ts_model(self, premise_range: float = math.pi) -> TSModel:
        """Return a two-rule Takagi-Sugeno model by the sector nonlinearity of ``sin(q1)``.

        Premise variable: ``q1``. Write ``sin(q1) = w(q1) q1`` with ``w = sin(q1)/q1``; on
        ``|q1| <= premise_range`` the weight lies in ``[w_min, 1]``,
        ``w_min = sin(premise_range)/premise_range``. Rule 1: *if* ``w(q1)`` is "large"
        then the gravity coefficient is ``-MgL/I`` (``w = 1``); rule 2: *if* it is "small"
        then ``-MgL/I w_min``. Memberships ``h1 = (w - w_min)/(1 - w_min)``, ``h2 = 1 - h1``
        (clipped to ``[0, 1]`` outside the range). The blend reproduces ``f(x) + g(x) u``
        exactly wherever ``|q1| <= premise_range``.
        """
        if not 0 < premise_range <= math.pi:
            raise ValueError("premise_range", "a range in (0, pi] [rad]", premise_range)
        w_min = sinc(premise_range)
        B = np.array([[0.0], [0.0], [0.0], [1.0 / self.params.J]])
        C = np.array([[1.0, 0.0, 0.0, 0.0]])

        def A_of(w):
            return np.array([[0.0, 1.0, 0.0, 0.0],
                             [-self._mgl_i * w - self._k_i, 0.0, self._k_i, 0.0],
                             [0.0, 0.0, 0.0, 1.0],
                             [self._k_j, 0.0, -self._k_j, 0.0]])

        def memberships(x):
            h1 = min(1.0, max(0.0, (sinc(float(x[0])) - w_min) / (1.0 - w_min)))
            return np.array([h1, 1.0 - h1])

        return TSModel((A_of(1.0), A_of(w_min)), (B, B), (C, C), memberships,
                       f"premise q1; sector sin(q1) = w q1, w in [{w_min:.4f}, 1] on "
                       f"|q1| <= {premise_range:.4f} rad; two rules")

    # --- input-state feedback linearization (Eqs. 4-7) -------------------------
    def symbolic_model(self):
        """Return Eq. (42) as a :class:`bench.symbolic.SymbolicModel`, this plant's values.

        ``I q1'' + M g L sin q1 + K (q1 - q2) = 0``, ``J q2'' - K (q1 - q2) = u``, ``y = q1``:
        the one source from which :mod:`bench.symbolic` derives what the methods below
        write by hand (tests/test_symbolic.py holds the two to each other).
        """
        import sympy as sp

        from bench.symbolic import SymbolicModel

        q1, w1, q2, w2, u = sp.symbols("q1 q1_dot q2 q2_dot u", real=True)
        I, J, M, L, K, g = sp.symbols("I J M L K g", positive=True)  # noqa: E741
        f = (w1, (-M * g * L * sp.sin(q1) - K * (q1 - q2)) / I, w2, (K * (q1 - q2) + u) / J)
        p = self.params
        return SymbolicModel((q1, w1, q2, w2), (u,), f, (q1,),
                             {I: p.I, J: p.J, M: p.M, L: p.L, K: p.K, g: p.g})

    def fl_state(self, x: Vector) -> tuple[float, ...]:
        """Return ``z = [q1, q1', q1'', q1''']`` (Eq. 5 with ``z1 = q1``)."""
        q1, w1, q2, w2 = x
        z3 = -self._mgl_i * math.sin(q1) - self._k_i * (q1 - q2)
        z4 = -self._mgl_i * math.cos(q1) * w1 - self._k_i * (w1 - w2)
        return (q1, w1, z3, z4)

    def fl_state_inverse(self, z: Vector) -> tuple[float, ...]:
        """Return the state ``x`` whose Brunovsky coordinates are ``z`` (inverse of Eq. 5).

        ``q2 = q1 + (z3 + (MgL/I) sin q1) I/K`` and ``q2' = q1' + (z4 + (MgL/I) cos(q1) q1') I/K``.
        """
        q1, w1, z3, z4 = z
        return (q1, w1, q1 + (z3 + self._mgl_i * math.sin(q1)) / self._k_i,
                w1 + (z4 + self._mgl_i * math.cos(q1) * w1) / self._k_i)

    def fl_input_jacobian(self, z: Vector, v: Vector) -> np.ndarray:
        """Return ``du/dz`` of ``u = alpha(x(z)) + beta v``, shape ``(1, 4)``.

        In ``z``, ``a = c sin z1 z2^2 - (c cos z1 + K/I) z3 - (K/J)(z3 + c sin z1)`` with ``c =
        MgL/I`` (``q1 - q2 = -(z3 + c sin z1) I/K``), and ``u = (v - a)/b``.
        """
        z1, z2, z3 = float(z[0]), float(z[1]), float(z[2])
        c, s, cq = self._mgl_i, math.sin(z1), math.cos(z1)
        da = (c * cq * z2 * z2 + c * s * z3 - self._k_j * c * cq, 2.0 * c * s * z2,
              -(c * cq + self._k_i) - self._k_j, 0.0)
        return np.array([[-d / self._b for d in da]])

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

    def kernel(self):
        """Return the compiled form (:mod:`bench.kernels.flexjoint`)."""
        from bench.kernels.flexjoint import plant_kernel

        return plant_kernel(self)
