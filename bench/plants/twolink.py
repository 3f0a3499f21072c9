"""The two-link robot arm of Section 4.2 (Eqs. 47-48, Table 5), without gravity.

State ``x = [theta1, theta2, theta1', theta2']`` [rad, rad/s]; inputs the joint
torques ``u = [u1, u2]`` [N m]; outputs both joint angles. The dynamics (Eq. 47)
are ``M(theta) theta'' + C(theta, theta') = u`` with the mass matrix of Eq. (48)::

    M = [[(m1 + m2) L1^2 + m2 L2^2 + 2 m2 L1 L2 cos th2,  m2 L2^2 + m2 L1 L2 cos th2],
         [m2 L2^2 + m2 L1 L2 cos th2,                      m2 L2^2                  ]]

and one of two Coriolis vectors (``coriolis``), with ``h = m2 L1 L2 sin th2``:

``"printed"`` (default, Eq. 48 as printed)
    ``C = [-h (2 th1' th2' + th1'^2), -h th1' th2']``
``"textbook"`` (the Coriolis and centrifugal terms of this mass matrix)
    ``C = [-h (2 th1' th2' + th2'^2), h th1'^2]``

They differ: only the textbook vector conserves the kinetic energy
``0.5 th'^T M th'`` when ``u = 0`` (``tests/test_twolink.py``); the printed one
exchanges energy with the motion. The README says how much it matters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bench.plants.base import Vector
from bench.plants.fuzzy import TSModel

CORIOLIS = ("printed", "textbook")


@dataclass(frozen=True)
class TwoLinkParams:
    """Parameters of the arm, defaulting to Table 5.

    Attributes
    ----------
    m1, m2 : link masses [kg]
    L1, L2 : link lengths [m]
    coriolis : ``"printed"`` (Eq. 48) or ``"textbook"``, see the module docstring
    """

    m1: float = 1.0
    m2: float = 0.5
    L1: float = 1.0
    L2: float = 0.8
    coriolis: str = "printed"

    def __post_init__(self):
        for key in ("m1", "m2", "L1", "L2"):
            if not getattr(self, key) > 0:
                raise ValueError(key, "a positive number", getattr(self, key))
        if self.coriolis not in CORIOLIS:
            raise ValueError("coriolis", "'printed' or 'textbook'", self.coriolis)


class TwoLink:
    """Two-link arm, Eqs. (47-48) and Table 5 of Kuo & Pongpanyaporn (2022).

    Parameters
    ----------
    params
        Physical parameters (Table 5 by default).
    x0
        Initial state; at rest at zero by default.
    """

    name = "twolink"
    n_x, n_u, n_y = 4, 2, 2
    state_names = ("theta1", "theta2", "theta1_dot", "theta2_dot")
    input_names = ("u1", "u2")
    output_names = ("theta1", "theta2")
    state_units = ("rad", "rad", "rad/s", "rad/s")
    input_units = ("N m", "N m")
    output_units = ("rad", "rad")
    relative_degrees = (2, 2)
    Params = TwoLinkParams

    def __init__(self, params: TwoLinkParams | None = None, x0: Vector | None = None):
        self.params = params or TwoLinkParams()
        p = self.params
        self.x0 = tuple(float(v) for v in (x0 if x0 is not None else (0.0,) * 4))
        self._a = (p.m1 + p.m2) * p.L1**2 + p.m2 * p.L2**2
        self._b = p.m2 * p.L1 * p.L2
        self._d = p.m2 * p.L2**2
        self._textbook = p.coriolis == "textbook"

    def initial_state(self) -> tuple[float, ...]:
        """Return ``x(0)``."""
        return self.x0

    def mass(self, th2: float) -> tuple[float, float, float]:
        """Return the entries ``(M11, M12, M22)`` of ``M(theta)`` (Eq. 48)."""
        c = math.cos(th2)
        return self._a + 2.0 * self._b * c, self._d + self._b * c, self._d

    def mass_matrix(self, x: Vector) -> np.ndarray:
        """Return ``M(theta)`` as a 2 x 2 array."""
        m11, m12, m22 = self.mass(float(x[1]))
        return np.array([[m11, m12], [m12, m22]])

    def coriolis(self, x: Vector) -> tuple[float, float]:
        """Return ``C(theta, theta')`` (Eq. 48 as printed, or the textbook vector)."""
        _, th2, w1, w2 = x
        h = self._b * math.sin(th2)
        if self._textbook:
            return -h * (2.0 * w1 * w2 + w2 * w2), h * w1 * w1
        return -h * (2.0 * w1 * w2 + w1 * w1), -h * w1 * w2

    def dynamics(self, t: float, x: Vector, u: Vector) -> tuple[float, ...]:
        """Return ``x' = [theta', M^-1 (u - C)]`` (Eq. 47)."""
        m11, m12, m22 = self.mass(x[1])
        c1, c2 = self.coriolis(x)
        r1, r2 = u[0] - c1, u[1] - c2
        det = m11 * m22 - m12 * m12
        return (x[2], x[3], (m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det)

    def symbolic_dynamics(self, x, u):
        """Return ``x'`` (Eq. 47) as a CasADi expression of CasADi ``x`` and ``u`` (NMPC)."""
        import casadi as ca

        c, h = ca.cos(x[1]), self._b * ca.sin(x[1])
        m11, m12, m22 = self._a + 2.0 * self._b * c, self._d + self._b * c, self._d
        w1, w2 = x[2], x[3]
        if self._textbook:
            c1, c2 = -h * (2.0 * w1 * w2 + w2 * w2), h * w1 * w1
        else:
            c1, c2 = -h * (2.0 * w1 * w2 + w1 * w1), -h * w1 * w2
        r1, r2 = u[0] - c1, u[1] - c2
        det = m11 * m22 - m12 * m12
        return ca.vertcat(w1, w2, (m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det)

    def output(self, x: Vector) -> tuple[float, ...]:
        """Return ``y = theta``."""
        return (x[0], x[1])

    def kinetic_energy(self, x: Vector) -> float:
        """Return ``0.5 theta'^T M(theta) theta'`` [J]."""
        m11, m12, m22 = self.mass(x[1])
        w1, w2 = x[2], x[3]
        return 0.5 * (m11 * w1 * w1 + 2.0 * m12 * w1 * w2 + m22 * w2 * w2)

    def equilibrium(self, y_ref: Vector) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(x_e, u_e)``: at rest at ``theta = y_ref``; without gravity ``u_e = 0``."""
        return np.array([float(y_ref[0]), float(y_ref[1]), 0.0, 0.0]), np.zeros(2)

    # --- feedback linearization: v = theta'' ---------------------------------------
    def symbolic_model(self):
        """Return Eqs. (47-48) as a :class:`bench.symbolic.SymbolicModel`, this plant's values.

        ``M(theta) theta'' + C(theta, theta') = u``, ``y = theta``, with ``C`` as printed
        or the textbook vector (:attr:`TwoLinkParams.coriolis`), as :meth:`coriolis`.
        """
        import sympy as sp

        from bench.symbolic import SymbolicModel

        th1, th2, w1, w2, u1, u2 = sp.symbols("theta1 theta2 theta1_dot theta2_dot u1 u2",
                                              real=True)
        m1, m2, L1, L2 = sp.symbols("m1 m2 L1 L2", positive=True)
        a = (m1 + m2) * L1**2 + m2 * L2**2
        b, d = m2 * L1 * L2, m2 * L2**2
        Mq = sp.Matrix([[a + 2 * b * sp.cos(th2), d + b * sp.cos(th2)],
                        [d + b * sp.cos(th2), d]])
        h = b * sp.sin(th2)
        C = sp.Matrix([-h * (2 * w1 * w2 + w2**2), h * w1**2]) if self._textbook else \
            sp.Matrix([-h * (2 * w1 * w2 + w1**2), -h * w1 * w2])
        acc = Mq.LUsolve(sp.Matrix([u1, u2]) - C)
        p = self.params
        return SymbolicModel((th1, th2, w1, w2), (u1, u2), (w1, w2, acc[0], acc[1]),
                             (th1, th2), {m1: p.m1, m2: p.m2, L1: p.L1, L2: p.L2})

    def fl_state(self, x: Vector) -> tuple[float, ...]:
        """Return ``z = [theta1, theta1', theta2, theta2']``, one chain per joint."""
        return (x[0], x[2], x[1], x[3])

    def fl_state_inverse(self, z: Vector) -> tuple[float, ...]:
        """Return the state ``x`` whose Brunovsky coordinates are ``z`` (a reordering)."""
        return (z[0], z[2], z[1], z[3])

    def fl_input_jacobian(self, z: Vector, v: Vector) -> np.ndarray:
        """Return ``du/dz`` of ``u = M(theta) v + C(theta, theta')``, shape ``(2, 4)``.

        ``z = [theta1, theta1', theta2, theta2']``; ``u`` does not depend on ``theta1``.
        """
        _, w1, th2, w2 = (float(a) for a in z)
        v1, v2 = float(v[0]), float(v[1])
        b, s, c = self._b, math.sin(th2), math.cos(th2)
        h, hc = b * s, b * c  # h = b sin(theta2) and its derivative
        dm = (-2.0 * h * v1 - h * v2, -h * v1)  # (dM/dtheta2) v
        if self._textbook:  # C = [-h (2 w1 w2 + w2^2), h w1^2]
            dc_th = (-hc * (2.0 * w1 * w2 + w2 * w2), hc * w1 * w1)
            dc_w1, dc_w2 = (-2.0 * h * w2, 2.0 * h * w1), (-h * (2.0 * w1 + 2.0 * w2), 0.0)
        else:  # Eq. (48) as printed: C = [-h (2 w1 w2 + w1^2), -h w1 w2]
            dc_th = (-hc * (2.0 * w1 * w2 + w1 * w1), -hc * w1 * w2)
            dc_w1, dc_w2 = (-h * (2.0 * w2 + 2.0 * w1), -h * w2), (-2.0 * h * w1, -h * w1)
        return np.array([[0.0, dc_w1[i], dm[i] + dc_th[i], dc_w2[i]] for i in range(2)])

    def linearizing_law(self, x: Vector) -> tuple[np.ndarray, np.ndarray]:
        """Return ``alpha = C(theta, theta')`` and ``beta = M(theta)``: ``u = M v + C``.

        ``beta`` is not diagonal: the input bounds become coupled inequalities in ``v``.
        """
        return np.array(self.coriolis(x)), self.mass_matrix(x)

    def fl_input(self, x: Vector, v: Vector) -> tuple[float, ...]:
        """Return ``u = M(theta) v + C(theta, theta')``."""
        m11, m12, m22 = self.mass(x[1])
        c1, c2 = self.coriolis(x)
        return (m11 * v[0] + m12 * v[1] + c1, m12 * v[0] + m22 * v[1] + c2)

    # --- state-dependent coefficients -------------------------------------------
    def _coriolis_factor(self, x: Vector) -> tuple[tuple[float, float], tuple[float, float]]:
        """Return the rows of ``S(theta, theta')`` with ``C = S theta'`` exactly."""
        _, th2, w1, w2 = (float(v) for v in x)
        h = self._b * math.sin(th2)
        if self._textbook:
            return (-2.0 * h * w2, -h * w2), (h * w1, 0.0)
        return (-h * (2.0 * w2 + w1), 0.0), (-h * w2, 0.0)

    def sdc_error(self, x: Vector, x_ref: Vector, u_ref: Vector) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(A(x), B(x))`` with ``x' = A (x - x_ref) + B (u - u_ref)`` exactly.

        With ``C = S(theta, theta') theta'`` (``S`` linear in the rates, see
        :meth:`_coriolis_factor`) and ``x_ref`` at rest, ``u_ref = 0``:
        ``A = [[0, I], [0, -M^-1 S]]``, ``B = [[0], [M^-1]]``. At rest ``S = 0`` and ``A``
        is the Jacobian.
        """
        m11, m12, m22 = self.mass(float(x[1]))
        det = m11 * m22 - m12 * m12
        i11, i12, i22 = m22 / det, -m12 / det, m11 / det  # M^-1, M symmetric positive definite
        (s11, s12), (s21, s22) = self._coriolis_factor(x)
        A = np.array([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0],
                      [0.0, 0.0, -(i11 * s11 + i12 * s21), -(i11 * s12 + i12 * s22)],
                      [0.0, 0.0, -(i12 * s11 + i22 * s21), -(i12 * s12 + i22 * s22)]])
        B = np.array([[0.0, 0.0], [0.0, 0.0], [i11, i12], [i12, i22]])
        return A, B

    # --- Takagi-Sugeno fuzzy model ----------------------------------------------
    def ts_model(self, premise_range: float = 2.0) -> TSModel:
        """Return an eight-rule Takagi-Sugeno model of the arm.

        The model ``x' = A(x) x + B(x) u`` with ``A = [[0, I], [0, -M^-1 S]]`` and
        ``B = [[0], [M^-1]]`` depends on the state through ``cos theta2`` (in ``M``) and
        the Coriolis products ``sin theta2 theta1'`` and ``sin theta2 theta2'`` (in ``S``).
        These are the three premise variables, with ranges ``[-1, 1]`` and
        ``[-premise_range, premise_range]`` [rad/s]. Each has two triangular memberships
        (``(xi - lo)/(hi - lo)`` and its complement); a rule's consequent is the model at
        its corner of the premise box, so that the blend is exact at the corners and
        wherever the model is multilinear in the premises (the Coriolis part is; ``M^-1``
        is not, so elsewhere the model approximates the plant, as Table 1 of the paper
        says a Takagi-Sugeno model does).
        """
        if not premise_range > 0:
            raise ValueError("premise_range", "a positive rate range [rad/s]", premise_range)
        lo = np.array([-1.0, -premise_range, -premise_range])
        hi = -lo
        corners = [np.array([hi[0] if i & 1 else lo[0], hi[1] if i & 2 else lo[1],
                             hi[2] if i & 4 else lo[2]]) for i in range(8)]
        C = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
        As, Bs = [], []
        for c in corners:
            A, B = self._model_at_premises(c)
            As.append(A)
            Bs.append(B)

        lo_l, span = lo.tolist(), (hi - lo).tolist()

        def memberships(x):
            s2 = math.sin(float(x[1]))
            xi = (math.cos(float(x[1])), s2 * float(x[2]), s2 * float(x[3]))
            # membership of "high" for each premise, clipped outside the premise box
            f = [min(1.0, max(0.0, (v - a) / w)) for v, a, w in zip(xi, lo_l, span)]
            g = [1.0 - v for v in f]
            # rule i takes "high" for premise j where bit j of i is set (Eq. 15's product)
            return [(f[0] if i & 1 else g[0]) * (f[1] if i & 2 else g[1]) *
                    (f[2] if i & 4 else g[2]) for i in range(8)]

        return TSModel(tuple(As), tuple(Bs), (C,) * 8, memberships,
                       f"premises cos(theta2) in [-1, 1], sin(theta2) theta1' and sin(theta2) "
                       f"theta2' in [-{premise_range:g}, {premise_range:g}]; eight rules")

    def _model_at_premises(self, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(A, B)`` with ``cos theta2 = xi[0]``, ``sin theta2 theta_i' = xi[i]``."""
        c = xi[0]
        m11, m12, m22 = self._a + 2.0 * self._b * c, self._d + self._b * c, self._d
        Minv = np.linalg.inv(np.array([[m11, m12], [m12, m22]]))
        b = self._b
        p1, p2 = xi[1], xi[2]  # sin(th2) th1', sin(th2) th2'
        if self._textbook:
            S = np.array([[-2.0 * b * p2, -b * p2], [b * p1, 0.0]])
        else:
            S = np.array([[-b * (2.0 * p2 + p1), 0.0], [-b * p2, 0.0]])
        A = np.zeros((4, 4))
        A[0, 2] = A[1, 3] = 1.0
        A[2:, 2:] = -Minv @ S
        return A, np.vstack([np.zeros((2, 2)), Minv])

    def kernel(self):
        """Return the compiled form (:mod:`bench.kernels.twolink`)."""
        from bench.kernels.twolink import plant_kernel

        return plant_kernel(self)
