"""The flexible joint's kernels (Eq. 42): dynamics, output, feedback linearization, SDC.

The same arithmetic, in the same order, as :class:`bench.plants.flexjoint.FlexJoint`'s
methods. ``p`` is :func:`params`: ``[mgl_i, k_i, k_j, b, K, J]`` with ``mgl_i = MgL/I``,
``k_i = K/I``, ``k_j = K/J`` and ``b = K/(IJ)``.

:func:`ts_memberships` gives the two rules' weights of
:meth:`~bench.plants.flexjoint.FlexJoint.ts_model` (MPC-TSF).
"""

from __future__ import annotations

import math

import numpy as np

from bench.kernels.base import PlantKernel, template


def params(plant) -> np.ndarray:
    """Return the parameter array of ``plant`` (a :class:`~bench.plants.flexjoint.FlexJoint`)."""
    return np.array([plant._mgl_i, plant._k_i, plant._k_j, plant._b, plant.params.K,
                     plant.params.J])


@template
def dynamics(t, x, u, p, xdot):
    """``x'`` of Eq. (42)."""
    s = x[0] - x[2]
    xdot[0] = x[1]
    xdot[1] = -p[0] * math.sin(x[0]) - p[1] * s
    xdot[2] = x[3]
    xdot[3] = p[2] * s + u[0] / p[5]


@template
def output(x, p, y):
    """``y = q1``."""
    y[0] = x[0]


@template
def fl_state(x, p, z):
    """``z = [q1, q1', q1'', q1''']`` (Eq. 5)."""
    q1, w1, q2, w2 = x[0], x[1], x[2], x[3]
    z[0] = q1
    z[1] = w1
    z[2] = -p[0] * math.sin(q1) - p[1] * (q1 - q2)
    z[3] = -p[0] * math.cos(q1) * w1 - p[1] * (w1 - w2)


@template
def fl_state_inverse(z, p, x):
    """Write into ``x`` the state whose Brunovsky coordinates are ``z`` (Eq. 5 inverted)."""
    q1, w1 = z[0], z[1]
    x[0] = q1
    x[1] = w1
    x[2] = q1 + (z[2] + p[0] * math.sin(q1)) / p[1]
    x[3] = w1 + (z[3] + p[0] * math.cos(q1) * w1) / p[1]


@template
def fl_input_jacobian(z, v, p, D):
    """Write ``du/dz`` into ``D`` (:meth:`~bench.plants.flexjoint.FlexJoint.fl_input_jacobian`)."""
    c, z1, z2, z3 = p[0], z[0], z[1], z[2]
    s, cq = math.sin(z1), math.cos(z1)
    D[0, 0] = -(c * cq * z2 * z2 + c * s * z3 - p[2] * c * cq) / p[3]
    D[0, 1] = -(2.0 * c * s * z2) / p[3]
    D[0, 2] = -(-(c * cq + p[1]) - p[2]) / p[3]
    D[0, 3] = -0.0 / p[3]


@template
def drift(x, p):
    """``L_f^4 z1``, the drift of ``z4' = a(x) + b u``."""
    q1, w1, q2 = x[0], x[1], x[2]
    sq, cq = math.sin(q1), math.cos(q1)
    z3 = -p[0] * sq - p[1] * (q1 - q2)
    return p[0] * sq * w1 * w1 - (p[0] * cq + p[1]) * z3 + p[3] * p[4] * (q1 - q2)


@template
def linearizing_law(x, p, alpha, beta):
    """``alpha = -a/b``, ``beta = 1/b`` (Eq. 7)."""
    alpha[0] = -drift(x, p) / p[3]
    beta[0, 0] = 1.0 / p[3]


@template
def fl_input(x, v, p, u):
    """``u = alpha(x) + beta v`` (Eq. 6)."""
    u[0] = (v[0] - drift(x, p)) / p[3]


@template
def sinc(a):
    """``sin(a)/a``, with its limit near ``a = 0`` (:func:`bench.plants.flexjoint.sinc`)."""
    return math.sin(a) / a if abs(a) > 1e-8 else 1.0 - a * a / 6.0


@template
def sdc_error(x, x_ref, u_ref, p, A, B):
    """``(A(x), B)`` of the error dynamics ``x' = A (x - x_ref) + B (u - u_ref)`` (SDRE).

    The gravity term's coefficient is ``(sin(r + e1) - sin(r)) / e1``, written as
    ``cos(r + e1/2) sinc(e1/2)``.
    """
    r = x_ref[0]
    e = x[0] - r
    a = p[0] * (math.cos(r + 0.5 * e) * sinc(0.5 * e))
    A[:, :] = 0.0
    A[0, 1] = 1.0
    A[1, 0] = -a - p[1]
    A[1, 2] = p[1]
    A[2, 3] = 1.0
    A[3, 0] = p[2]
    A[3, 2] = -p[2]
    B[:, :] = 0.0
    B[3, 0] = 1.0 / p[5]


@template
def ts_memberships(x, p, premise_range, h):
    """Write the two rules' weights at ``x`` into ``h`` (the sector of ``sin(q1)``).

    ``h1 = (w(q1) - w_min)/(1 - w_min)`` clipped to ``[0, 1]``, ``w = sin(q1)/q1``,
    ``w_min = sinc(premise_range)``; ``h2 = 1 - h1``.
    """
    w_min = sinc(premise_range)
    z = (sinc(x[0]) - w_min) / (1.0 - w_min)
    z = z if z > 0.0 else 0.0  # min(1, max(0, z)) as Python takes it
    h1 = z if z < 1.0 else 1.0
    h[0] = h1
    h[1] = 1.0 - h1


def plant_kernel(plant) -> PlantKernel:
    """Return the compiled form of ``plant``."""
    return PlantKernel("flexjoint", params(plant), dynamics, output, fl_state,
                       linearizing_law, fl_input, sdc_error,
                       ts_memberships, fl_state_inverse, fl_input_jacobian)
