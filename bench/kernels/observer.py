"""The extended-state observers' update as a kernel (:mod:`bench.controllers.observer`).

The arrays are those of :func:`bench.controllers.observer.kernel_data`; MPC-FL's and
LQT-FL's steps call :func:`observe` on the model's ``z`` (whose first state of each chain
is the measured output) before anything else, when ``sizes[0, 0] != 0``.
"""

from __future__ import annotations

from bench.kernels.base import kernel


@kernel
def observe(z, sizes, Phi, Gam, L, mean, state, sig, v_app, pred):
    """Update each chain's observer from its output ``z[start]``; write ``z_hat`` into ``z``.

    As :meth:`bench.controllers.observer.ChainObserver.update` (at the first sample,
    ``sizes[c, 2] == 0``, at rest at the measured output), then each chain's ``sigma_bar``
    into ``sig``.
    """
    start = 0
    for c in range(sizes.shape[0]):
        r, mm = sizes[c, 0], sizes[c, 1]
        n = r + mm
        if sizes[c, 2] == 0:  # the first sample: at rest at the measured output
            sizes[c, 2] = 1
            for a in range(n):
                state[c, a] = z[start] if a == 0 else 0.0
            for a in range(1, r):
                z[start + a] = 0.0
            sig[c] = 0.0
            start += r
            continue
        for a in range(n):  # Phi s + Gam v, the applied v held over the last interval
            s = 0.0
            for b in range(n):
                s += Phi[c, a, b] * state[c, b]
            pred[a] = s + Gam[c, a] * v_app[c]
        innovation = z[start] - pred[0]
        for a in range(n):
            state[c, a] = pred[a] + L[c, a] * innovation
        for a in range(r):
            z[start + a] = state[c, a]
        s = 0.0
        for k in range(mm):
            s += mean[c, k] * state[c, r + k]
        sig[c] = s
        start += r
