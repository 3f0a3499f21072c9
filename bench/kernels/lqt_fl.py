"""LQT-FL's step as a kernel: the LQR on the Brunovsky chain, then the linearizing law.

The same arithmetic, in the same order, as :meth:`bench.controllers.lqt_fl.LqtFl.step`,
for its three forms (``FORMS``, coded by their index in ``consts[1]``):

``error``
    ``v = -K (z - C^T r)``;
``integral``
    ``v = -K [z - C^T r; xi]``, then ``xi <- xi + dt (C z - r)``;
``augmented``
    ``v <- v - dt K [A z + B v; C z - r]`` (Eq. 24's ``chi``).

Then ``u = alpha(x) + beta(x) v`` (Eq. 6), saturated to the bounds. ``data`` is made by
:func:`pack`; ``v`` and ``xi`` are its arrays, updated in place.
"""

from __future__ import annotations

import numpy as np

from bench.kernels import observer
from bench.kernels.base import template

ERROR, INTEGRAL, AUGMENTED = 0, 1, 2


def pack(K, A, B, C, bounds, dt: float, form: int, observers=None) -> tuple:
    """Return the ``data`` tuple: gains, the chain, bounds, ``v``, ``xi``, scratch, observers.

    The observers' arrays are :func:`bench.controllers.observer.kernel_data`'s.
    """
    from bench.controllers.observer import kernel_data

    f = np.ascontiguousarray
    lo, hi = bounds.arrays
    n_z, n_u, n_y = A.shape[0], B.shape[1], C.shape[0]
    return (f(K, float), f(A, float), f(B, float), f(C, float), f(lo, float), f(hi, float),
            np.zeros(n_u), np.zeros(n_y),  # v(t_i - dt) and xi, the integral of y - r
            np.zeros(n_z), np.zeros(K.shape[1]),  # z and the gain's argument
            np.zeros(n_u), np.zeros((n_u, n_u)),  # alpha(x), beta(x)
            np.array([float(dt), float(form)])) + kernel_data(observers, n_u)


@template
def step(fl_state, linearizing_law, t, x, r, p, data, u_cmd, u_raw, v, stats):
    """LQT-FL at one sample: ``v`` of the chosen form, ``u = alpha + beta v``, saturated.

    With observers, the gain acts on their ``z_hat`` and ``v - sigma_bar`` is applied.
    """
    K, A, B, C, lo, hi, vs, xi, z, w, alpha, beta, consts = data[:13]
    o_sizes, o_Phi, o_Gam, o_L, o_mean, o_state, sig, v_app, o_pred = data[13:]
    dt, form = consts[0], int(consts[1])
    observed = o_sizes[0, 0] != 0
    fl_state(x, p, z)
    if observed:
        observer.observe(z, o_sizes, o_Phi, o_Gam, o_L, o_mean, o_state, sig, v_app, o_pred)
    n_z, n_y, n_u = z.shape[0], C.shape[0], vs.shape[0]
    if form == AUGMENTED:
        for i in range(n_z):  # z' = A z + B v
            s = 0.0
            for j in range(n_z):
                s += A[i, j] * z[j]
            b = 0.0
            for k in range(n_u):
                b += B[i, k] * vs[k]
            w[i] = s + b
        for i in range(n_y):  # e = C z - r
            s = 0.0
            for j in range(n_z):
                s += C[i, j] * z[j]
            w[n_z + i] = s - r[i]
        for k in range(n_u):  # v <- v - dt K chi
            s = 0.0
            for j in range(w.shape[0]):
                s += K[k, j] * w[j]
            vs[k] = vs[k] - dt * s
    else:
        for j in range(n_z):  # z - C^T r
            s = 0.0
            for i in range(n_y):
                s += C[i, j] * r[i]
            w[j] = z[j] - s
        if form == INTEGRAL:
            for i in range(n_y):
                w[n_z + i] = xi[i]
                s = 0.0
                for j in range(n_z):
                    s += C[i, j] * z[j]
                xi[i] = xi[i] + dt * (s - r[i])
        for k in range(n_u):  # v = -K dz
            s = 0.0
            for j in range(w.shape[0]):
                s += K[k, j] * w[j]
            vs[k] = -s
    linearizing_law(x, p, alpha, beta)
    if observed:  # the v applied: v - sigma_bar
        for k in range(n_u):
            v_app[k] = vs[k] - sig[k]
    for i in range(n_u):  # u = alpha + beta v (Eq. 6), then the shared saturation
        s = 0.0
        for k in range(n_u):
            s += beta[i, k] * (v_app[k] if observed else vs[k])
        u = alpha[i] + s
        u_raw[i] = u
        c = u if u > lo[i] or u != u else lo[i]
        u_cmd[i] = c if c < hi[i] or c != c else hi[i]
        v[i] = v_app[i] if observed else vs[i]
    if observed:  # the observer's input: the v the saturated u realises (its anti-windup)
        clipped = False
        for i in range(n_u):
            if u_cmd[i] != u_raw[i]:
                clipped = True
        if clipped:
            v_eff = np.linalg.solve(beta, u_cmd - alpha)
            for k in range(n_u):
                v_app[k] = v_eff[k]
    stats[0], stats[1], stats[2], stats[3] = 0, 1, 0, 0
    return 0
