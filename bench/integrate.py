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

For a state of a given length the step is written out once per component
(generated on first use, :func:`_written_out`): the list comprehensions of the
plain loop, :func:`rk4_loop`, cost more than the plant's right-hand side at
four states, and the written-out step does the same arithmetic in the same
order, so the two agree to the last bit (tested).
"""

from __future__ import annotations

import functools
import linecache
import math
from collections.abc import Callable, Sequence

Rhs = Callable[[float, Sequence[float]], Sequence[float]]

#: Largest state length for which the step is written out; longer ones use the loop.
WRITTEN_OUT_MAX = 32


def substeps(dt: float, max_step: float) -> int:
    """Return the number of equal RK4 sub-steps that keeps each at most ``max_step``."""
    return max(1, math.ceil(dt / max_step - 1e-9))


def rk4(f: Rhs, t0: float, x0: Sequence[float], dt: float, n: int) -> list[float]:
    """Integrate ``x' = f(t, x)`` from ``t0`` over ``dt`` with ``n`` RK4 steps.

    ``f`` is handed the state as a tuple (a list above :data:`WRITTEN_OUT_MAX` states)
    and must return a sequence of the state's length; see :func:`rk4_loop` for the
    parameters.
    """
    if len(x0) > WRITTEN_OUT_MAX:
        return rk4_loop(f, t0, x0, dt, n)
    return _written_out(len(x0))(f, t0, x0, dt, n)


@functools.cache
def _written_out(m: int) -> Callable:
    """Return :func:`rk4_loop` written out for states of length ``m``."""
    c = range(m)

    def vec(fmt: str) -> str:
        return ", ".join(fmt.format(i=i) for i in c) + ","

    src = "\n".join([
        "def rk4_written_out(f, t0, x0, dt, n):",
        "    h = dt / n",
        "    h2, h6 = 0.5 * h, h / 6.0",
        f"    {vec('x_{i}')} = x0",
        "    t = t0",
        "    for i in range(n):",
        f"        {vec('a_{i}')} = f(t, ({vec('x_{i}')}))",
        f"        {vec('b_{i}')} = f(t + h2, ({vec('x_{i} + h2 * a_{i}')}))",
        f"        {vec('c_{i}')} = f(t + h2, ({vec('x_{i} + h2 * b_{i}')}))",
        f"        {vec('d_{i}')} = f(t + h, ({vec('x_{i} + h * c_{i}')}))",
        *(f"        x_{i} = x_{i} + h6 * (a_{i} + 2.0 * (b_{i} + c_{i}) + d_{i})" for i in c),
        "        t = t0 + h * (i + 1)",
        f"    return [{vec('x_{i}')}]",
    ])
    name = f"<rk4 for {m} states>"
    linecache.cache[name] = (len(src), None, src.splitlines(True), name)  # for tracebacks
    scope: dict = {}
    exec(compile(src, name, "exec"), scope)  # noqa: S102 - our own source
    return scope["rk4_written_out"]


def rk4_loop(f: Rhs, t0: float, x0: Sequence[float], dt: float, n: int) -> list[float]:
    """Integrate ``x' = f(t, x)`` from ``t0`` over ``dt`` with ``n`` RK4 steps, as a loop.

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
