"""MPC-JL's step as a kernel: the Laguerre MPC on the Jacobian linearization.

The same arithmetic, in the same order, as :meth:`bench.controllers.mpc_jl.MpcJl.step`:
``chi = [A (x - x_e) + B (u(t_i - dt) - u_e); y - r]`` with ``y = h(x)`` from the plant
kernel's ``output``, then :func:`bench.kernels.laguerre_mpc.input_step` (Hildreth compiled
inside), and ``u(t_i - dt)`` replaced by the saturated ``u`` in place. The model is built
once, at setup, for the run's reference (:meth:`~bench.controllers.mpc_jl.MpcJl.kernel`).
"""

from __future__ import annotations

import math

import numpy as np

from bench.kernels import laguerre_mpc
from bench.kernels.base import kernel, template


def pack(mpc, A, B, x_e, u_e, bounds) -> tuple:
    """Return the ``data`` tuple: the model, ``u(t_i - dt) = 0``, scratch, the MPC's tuple."""
    f = np.ascontiguousarray
    n_x, n_u = B.shape
    n_y = mpc.pred.K_eta.shape[1] - n_x
    return (f(A, float), f(B, float), f(x_e, float), f(u_e, float),
            np.zeros(n_u),  # u(t_i - dt): the plant starts at rest
            np.zeros(n_y), np.zeros(n_x + n_y),  # y and chi
            laguerre_mpc.pack(mpc, bounds))


@template
def step(output, t, x, r, p, data, u_cmd, u_raw, v, stats):
    """MPC-JL at one sample: ``chi`` on the linearized model, the Laguerre MPC's ``u``."""
    A, B, x_e, u_e, u_prev, y, chi, lag = data
    n_x, n_u, n_y = A.shape[0], u_prev.shape[0], y.shape[0]
    output(x, p, y)
    for i in range(n_x):  # x' = A (x - x_e) + B (u(t_i - dt) - u_e)
        s = 0.0
        for j in range(n_x):
            s += A[i, j] * (x[j] - x_e[j])
        b = 0.0
        for k in range(n_u):
            b += B[i, k] * (u_prev[k] - u_e[k])
        chi[i] = s + b
    for i in range(n_y):  # e = y - r
        chi[n_x + i] = y[i] - r[i]
    laguerre_mpc.input_step(lag, chi, u_prev, u_cmd, u_raw, stats)
    for i in range(n_u):
        u_prev[i] = u_cmd[i]
        v[i] = math.nan
    stats[3] = 0
    return 0


@kernel
def check(data):
    """Whether the QP solved at the last step missed its optimality or feasibility test."""
    return laguerre_mpc.check(data[7])
