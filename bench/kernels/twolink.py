"""The two-link arm's kernels (Eqs. 47-48): dynamics, output, feedback linearization, SDC.

The same arithmetic, in the same order, as :class:`bench.plants.twolink.TwoLink`'s
methods. ``p`` is :func:`params`: ``[a, b, d, textbook]`` with ``M11 = a + 2 b cos th2``,
``M12 = d + b cos th2``, ``M22 = d``, and ``textbook`` 1.0 for the textbook Coriolis
vector (0.0: Eq. 48 as printed).

:func:`ts_memberships` gives the eight rules' weights of
:meth:`~bench.plants.twolink.TwoLink.ts_model` (MPC-TSF).
"""

from __future__ import annotations

import math

import numpy as np

from bench.kernels.base import PlantKernel, template


def params(plant) -> np.ndarray:
    """Return the parameter array of ``plant`` (a :class:`~bench.plants.twolink.TwoLink`)."""
    return np.array([plant._a, plant._b, plant._d, 1.0 if plant._textbook else 0.0])


@template
def coriolis(x, p):
    """``C(theta, theta')`` as a pair."""
    th2, w1, w2 = x[1], x[2], x[3]
    h = p[1] * math.sin(th2)
    if p[3] != 0.0:
        return -h * (2.0 * w1 * w2 + w2 * w2), h * w1 * w1
    return -h * (2.0 * w1 * w2 + w1 * w1), -h * w1 * w2


@template
def dynamics(t, x, u, p, xdot):
    """``x' = [theta', M^-1 (u - C)]`` (Eq. 47)."""
    c = math.cos(x[1])
    m11, m12, m22 = p[0] + 2.0 * p[1] * c, p[2] + p[1] * c, p[2]
    c1, c2 = coriolis(x, p)
    r1, r2 = u[0] - c1, u[1] - c2
    det = m11 * m22 - m12 * m12
    xdot[0] = x[2]
    xdot[1] = x[3]
    xdot[2] = (m22 * r1 - m12 * r2) / det
    xdot[3] = (m11 * r2 - m12 * r1) / det


@template
def output(x, p, y):
    """``y = theta``."""
    y[0] = x[0]
    y[1] = x[1]


@template
def fl_state(x, p, z):
    """``z = [theta1, theta1', theta2, theta2']``."""
    z[0] = x[0]
    z[1] = x[2]
    z[2] = x[1]
    z[3] = x[3]


@template
def fl_state_inverse(z, p, x):
    """Write into ``x`` the state whose Brunovsky coordinates are ``z`` (a reordering)."""
    x[0] = z[0]
    x[1] = z[2]
    x[2] = z[1]
    x[3] = z[3]


@template
def fl_input_jacobian(z, v, p, D):
    """Write ``du/dz`` into ``D`` (:meth:`~bench.plants.twolink.TwoLink.fl_input_jacobian`)."""
    w1, th2, w2, v1, v2 = z[1], z[2], z[3], v[0], v[1]
    h, hc = p[1] * math.sin(th2), p[1] * math.cos(th2)
    dm1, dm2 = -2.0 * h * v1 - h * v2, -h * v1
    if p[3] != 0.0:
        dt1, dt2 = -hc * (2.0 * w1 * w2 + w2 * w2), hc * w1 * w1
        a1, a2, b1, b2 = -2.0 * h * w2, 2.0 * h * w1, -h * (2.0 * w1 + 2.0 * w2), 0.0
    else:
        dt1, dt2 = -hc * (2.0 * w1 * w2 + w1 * w1), -hc * w1 * w2
        a1, a2, b1, b2 = -h * (2.0 * w2 + 2.0 * w1), -h * w2, -2.0 * h * w1, -h * w1
    D[0, 0], D[0, 1], D[0, 2], D[0, 3] = 0.0, a1, dm1 + dt1, b1
    D[1, 0], D[1, 1], D[1, 2], D[1, 3] = 0.0, a2, dm2 + dt2, b2


@template
def linearizing_law(x, p, alpha, beta):
    """``alpha = C(theta, theta')``, ``beta = M(theta)``."""
    c = math.cos(x[1])
    c1, c2 = coriolis(x, p)
    alpha[0] = c1
    alpha[1] = c2
    beta[0, 0] = p[0] + 2.0 * p[1] * c
    beta[0, 1] = beta[1, 0] = p[2] + p[1] * c
    beta[1, 1] = p[2]


@template
def fl_input(x, v, p, u):
    """``u = M(theta) v + C(theta, theta')``."""
    c = math.cos(x[1])
    m11, m12, m22 = p[0] + 2.0 * p[1] * c, p[2] + p[1] * c, p[2]
    c1, c2 = coriolis(x, p)
    u[0] = m11 * v[0] + m12 * v[1] + c1
    u[1] = m12 * v[0] + m22 * v[1] + c2


@template
def sdc_error(x, x_ref, u_ref, p, A, B):
    """``(A(x), B(x))`` with ``x' = A (x - x_ref) + B (u - u_ref)`` exactly (SDRE).

    ``A = [[0, I], [0, -M^-1 S]]``, ``B = [[0], [M^-1]]`` with ``C = S(theta, theta')
    theta'`` (:meth:`bench.plants.twolink.TwoLink._coriolis_factor`).
    """
    th2, w1, w2 = x[1], x[2], x[3]
    c = math.cos(th2)
    m11, m12, m22 = p[0] + 2.0 * p[1] * c, p[2] + p[1] * c, p[2]
    det = m11 * m22 - m12 * m12
    i11, i12, i22 = m22 / det, -m12 / det, m11 / det
    h = p[1] * math.sin(th2)
    if p[3] != 0.0:
        s11, s12, s21, s22 = -2.0 * h * w2, -h * w2, h * w1, 0.0
    else:
        s11, s12, s21, s22 = -h * (2.0 * w2 + w1), 0.0, -h * w2, 0.0
    A[:, :] = 0.0
    A[0, 2] = 1.0
    A[1, 3] = 1.0
    A[2, 2] = -(i11 * s11 + i12 * s21)
    A[2, 3] = -(i11 * s12 + i12 * s22)
    A[3, 2] = -(i12 * s11 + i22 * s21)
    A[3, 3] = -(i12 * s12 + i22 * s22)
    B[:, :] = 0.0
    B[2, 0] = i11
    B[2, 1] = i12
    B[3, 0] = i12
    B[3, 1] = i22


@template
def _high(v, a, w):
    """Return the membership of "high": ``(v - a)/w`` clipped to ``[0, 1]`` as Python does."""
    z = (v - a) / w
    z = z if z > 0.0 else 0.0
    return z if z < 1.0 else 1.0


@template
def ts_memberships(x, p, premise_range, h):
    """Write the eight rules' weights at ``x`` into ``h`` (Eq. 15: products of memberships).

    Premises ``cos(theta2)`` on ``[-1, 1]`` and ``sin(theta2) theta_i'`` on
    ``[-premise_range, premise_range]``; rule ``i`` takes "high" for premise ``j`` where bit
    ``j`` of ``i`` is set.
    """
    s2 = math.sin(x[1])
    lo = -premise_range
    w = -lo - lo  # hi - lo, as the plant forms the span
    f0 = _high(math.cos(x[1]), -1.0, 2.0)
    f1 = _high(s2 * x[2], lo, w)
    f2 = _high(s2 * x[3], lo, w)
    g0, g1, g2 = 1.0 - f0, 1.0 - f1, 1.0 - f2
    for i in range(8):
        h[i] = ((f0 if i & 1 else g0) * (f1 if i & 2 else g1)) * (f2 if i & 4 else g2)


def plant_kernel(plant) -> PlantKernel:
    """Return the compiled form of ``plant``."""
    return PlantKernel("twolink", params(plant), dynamics, output, fl_state,
                       linearizing_law, fl_input, sdc_error,
                       ts_memberships, fl_state_inverse, fl_input_jacobian)
