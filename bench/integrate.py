"""Fixed-step Runge-Kutta integration between control samples.

The closed loop calls the integrator once per control interval, 10,000 times in
a 100 s run at ``dt = 0.01``. A ``scipy.integrate.solve_ivp`` call per interval
spends most of its time starting up (step-size selection, array checks), so the
plant is integrated here with the classical fourth-order Runge-Kutta method on
``n`` equal sub-steps of the interval, in plain floats. The input is held over
the interval, so the right-hand side is smooth inside it and RK4 keeps its
order; the interval boundaries, where the input jumps, are step boundaries.
``tests/test_integrate.py`` checks the accuracy against ``solve_ivp`` at
``rtol = 1e-10``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

Rhs = Callable[[float, Sequence[float]], Sequence[float]]


def substeps(dt: float, max_step: float) -> int:
    """Return the number of equal RK4 sub-steps that keeps each at most ``max_step``."""
    return max(1, math.ceil(dt / max_step - 1e-9))


def rk4(f: Rhs, t0: float, x0: Sequence[float], dt: float, n: int) -> list[float]:
    """Integrate ``x' = f(t, x)`` from ``t0`` over ``dt`` with ``n`` RK4 steps.

    Parameters
    ----------
    f
        Right-hand side; takes and returns sequences of floats.
    t0
        Start time [s].
    x0
        State at ``t0``.
    dt
        Length of the interval [s].
    n
        Number of equal sub-steps.

    Returns
    -------
    list of float
        The state at ``t0 + dt``.
    """
    h = dt / n
    h2, h6 = 0.5 * h, h / 6.0
    x = list(x0)
    t = t0
    for _ in range(n):
        k1 = f(t, x)
        k2 = f(t + h2, [a + h2 * b for a, b in zip(x, k1)])
        k3 = f(t + h2, [a + h2 * b for a, b in zip(x, k2)])
        k4 = f(t + h, [a + h * b for a, b in zip(x, k3)])
        x = [a + h6 * (b + 2.0 * (c + d) + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4)]
        t = t0 + h * (_ + 1)
    return x
