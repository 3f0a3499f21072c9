"""A plant written once, symbolically: its feedback linearization, Jacobians and SDC derived.

A :class:`SymbolicModel` is the state equations ``x' = f(x, u)`` and outputs ``y = h(x)``
as sympy expressions of named states, inputs and parameters. :func:`derive` finds what the
controllers need, as the paper's Section 2.2 defines it:

- the relative degree ``r_i`` of each output: the least ``r`` with ``L_g L_f^(r-1) h_i``
  not identically zero (Lie derivatives along the drift ``f(x, 0)`` and the input
  columns ``g_j = df/du_j``; the model must be input-affine);
- the decoupling matrix ``D(x)``, row ``i`` being ``L_g L_f^(r_i-1) h_i``, and
  ``b(x) = [L_f^(r_i) h_i]``, so that ``y_i^(r_i) = b_i + D_i u`` and the linearizing
  law ``u = alpha + beta v`` has ``alpha = -D^-1 b``, ``beta = D^-1`` (Eqs. 6-7);
- the Brunovsky coordinates ``z`` (Eq. 5), per output ``h_i, L_f h_i, ...,
  L_f^(r_i-1) h_i``;
- the Jacobians ``df/dx`` and ``df/du``;
- the SDC factorization about an equilibrium ``(x_e, u_e)``, in the line-integral form
  ``A(x) = int_0^1 df/dx(x_e + s (x - x_e), u_e) ds``, exact by construction:
  ``f(x, u_e) - f(x_e, u_e) = A(x) (x - x_e)``.

Why sympy and not CasADi's SX: the derivations need symbolic simplification (a Lie
derivative that is identically zero, a decoupling matrix that is singular everywhere),
the inverse of ``D`` as an expression, and the SDC integral in closed form; SX has the
derivatives but neither of the others. CasADi stays what NMPC runs on
(:func:`casadi_dynamics` converts).

Where a derivation fails, :class:`DerivationError` says why in one line: a relative degree
that is not defined, internal dynamics left over (input-output rather than input-state
linearization), a decoupling matrix that is singular.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import sympy as sp


class DerivationError(ValueError):
    """What cannot be derived from a symbolic model, in one line (``args[0]``)."""


@dataclass(frozen=True)
class SymbolicModel:
    """``x' = f(x, u)``, ``y = h(x)``, in sympy, with named signals and parameters.

    ``f`` and ``h`` are expressions of the symbols ``states``, ``inputs`` and ``params``
    (``params`` maps each parameter symbol to its nominal value).
    """

    states: tuple[sp.Symbol, ...]
    inputs: tuple[sp.Symbol, ...]
    f: tuple[sp.Expr, ...]
    h: tuple[sp.Expr, ...]
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        if len(self.f) != len(self.states):
            raise DerivationError(f"f has {len(self.f)} equations for {len(self.states)} "
                                  "states")


@dataclass(frozen=True)
class Derived:
    """What :func:`derive` finds (see the module): expressions of the states and params."""

    relative_degrees: tuple[int, ...]
    z: tuple[sp.Expr, ...]
    alpha: sp.Matrix
    beta: sp.Matrix
    decoupling: sp.Matrix
    jacobian_x: sp.Matrix
    jacobian_u: sp.Matrix


def _zero(e) -> bool:
    return sp.simplify(e) == 0


def lie(e: sp.Expr, vector: Sequence[sp.Expr], states: Sequence[sp.Symbol]) -> sp.Expr:
    """Return the Lie derivative of ``e`` along ``vector``: ``sum_k de/dx_k vector_k``."""
    return sp.expand(sum(sp.diff(e, x) * v for x, v in zip(states, vector)))


def derive(model: SymbolicModel) -> Derived:
    """Derive the relative degrees, ``z``, ``alpha``, ``beta`` and the Jacobians of ``model``.

    Raises
    ------
    DerivationError
        The model is not input-affine, an output's relative degree is not defined, the
        relative degrees do not add up to the number of states (internal dynamics), or the
        decoupling matrix is singular.
    """
    x, u = model.states, model.inputs
    f = sp.Matrix(model.f)
    g = f.jacobian(u)
    if any(not _zero(sp.diff(gij, uj)) for gij in g for uj in u):
        raise DerivationError("f is not affine in the inputs (df/du depends on u): no "
                              "feedback linearization of the form u = alpha + beta v")
    drift = f.subs({ui: 0 for ui in u})
    n = len(x)
    degrees, z, rows, b = [], [], [], []
    for i, hi in enumerate(model.h):
        e, r = sp.sympify(hi), None
        chain = []
        for k in range(1, n + 1):
            chain.append(e)
            row = [lie(e, g[:, j], x) for j in range(len(u))]
            if any(not _zero(c) for c in row):
                r = k
                break
            e = lie(e, drift, x)
        if r is None:
            raise DerivationError(f"output {i} ({hi}) has no relative degree: no input "
                                  f"reaches it within {n} derivatives")
        degrees.append(r)
        z += chain
        rows.append([sp.simplify(c) for c in row])
        b.append(sp.simplify(lie(e, drift, x)))
    if sum(degrees) != n:
        raise DerivationError(f"relative degrees {tuple(degrees)} add up to {sum(degrees)}, "
                              f"not the {n} states: internal dynamics are left over "
                              "(input-output, not input-state, linearization)")
    D = sp.Matrix(rows)
    det = sp.simplify(D.det())
    if det == 0:
        raise DerivationError(f"the decoupling matrix {D.tolist()} is singular")
    beta = sp.simplify(D.inv())
    alpha = sp.simplify(-beta * sp.Matrix(b))
    return Derived(tuple(degrees), tuple(z), alpha, beta, D, f.jacobian(x), g)


def sdc(model: SymbolicModel, x_e: Sequence, u_e: Sequence) -> sp.Matrix:
    """Return ``A(x) = int_0^1 df/dx(x_e + s (x - x_e), u_e) ds`` (see the module).

    Integrated in closed form where sympy can; a term it cannot leaves the integral
    unevaluated, which :func:`numeric` evaluates by quadrature.
    """
    s = sp.Symbol("_s", real=True)
    x = model.states
    J = sp.Matrix(model.f).jacobian(x).subs(dict(zip(model.inputs, u_e)))
    path = {xi: xe + s * (xi - xe) for xi, xe in zip(x, x_e)}
    return J.applyfunc(lambda e: sp.simplify(sp.integrate(e.xreplace(path), (s, 0, 1))))


def numeric(expr, model: SymbolicModel, extra: Sequence[sp.Symbol] = ()) -> Callable:
    """Return ``fn(x, params=None, *extra)`` evaluating ``expr`` with numpy.

    ``params`` is a dict of parameter values by name (the model's nominal ones by default).
    """
    syms = list(model.states) + list(model.params) + list(extra)
    fn = sp.lambdify(syms, expr, modules="numpy")
    nominal = {str(k): float(v) for k, v in model.params.items()}

    def call(x, params: dict | None = None, *more):
        vals = nominal | (params or {})
        return fn(*x, *(vals[str(p)] for p in model.params), *more)

    return call
