"""Magnetic levitation (Khalil's magnetic suspension), written once, symbolically.

A ball of mass ``m`` hangs below an electromagnet; ``y`` is its distance below the magnet
(down positive), ``i`` the coil current, ``u`` the coil voltage (Khalil, *Nonlinear
Systems*, 3rd ed., Exercise 1.18; the values of its Exercise 12.8):

    m y'' = -k y' + m g - L0 a i^2 / (2 (a + y)^2)
    L(y) i' = -R i + L0 a i y' / (a + y)^2 + u,       L(y) = L1 + L0 / (1 + y / a)

The output is ``y``: relative degree 3, the number of states, so the feedback linearization
is input-state wherever ``i != 0`` (the decoupling term is proportional to ``i``). Nothing
here is derived by hand: :func:`bench.symbolic.symbolic_plant` derives the FL law, the
Brunovsky coordinates, the SDC factorization, the CasADi model and the equilibrium. bench
finds it by its entry point (``maglev``, group ``bench.plants``), not by its registry.
MPC-TSF has no Takagi-Sugeno model here: the derivation (:mod:`bench.sector`) needs the
origin to be an equilibrium, and gravity holds the ball's at none (``f(0, 0) = (0, g, 0)``),
so a config that pairs them is refused in one line saying so.
"""

import sympy as sp

from bench.symbolic import symbolic_plant

y, y_dot, i, u = sp.symbols("y y_dot i u", real=True)
m, k, g, a, L0, L1, R = sp.symbols("m k g a L0 L1 R", positive=True)

L = L1 + L0 / (1 + y / a)
Maglev = symbolic_plant(
    "maglev",
    states={y: "m", y_dot: "m/s", i: "A"},
    inputs={u: "V"},
    f=[y_dot,
       (-k * y_dot + m * g - L0 * a * i**2 / (2 * (a + y)**2)) / m,
       (-R * i + L0 * a * i * y_dot / (a + y)**2 + u) / L],
    outputs={y: "m"},
    params={m: 0.1, k: 0.001, g: 9.81, a: 0.05, L0: 0.01, L1: 0.02, R: 1.0},
    doc=__doc__.split("\n\n")[0],
)
