"""A Takagi-Sugeno model derived from a symbolic plant, by the sector nonlinearity.

The paper's MPC-TSF (Section 2.4) needs ``x' = sum_i h_i(x) (A_i x + B_i u)``. For an
input-affine model ``x' = f0(x) + G(x) u`` whose origin is an equilibrium (``f0(0) = 0``)
the line integral from the origin writes it exactly as

    x' = A(x) x + B(x) u,    A(x) = int_0^1 df0/dx(s x) ds,    B(x) = G(x).

Each entry of ``df0/dx`` or ``G`` that depends on the state is ``a + b phi(x)``, with
numbers ``a`` and ``b`` at the plant's parameter values; entries with the same ``phi``
share one **premise variable**, ``xi(x) = int_0^1 phi(s x) ds`` in ``A`` and
``xi(x) = phi(x)`` in ``B``. On the **region**, the box ``|x_i| <= premise_range`` in the
states a premise depends on, premise ``k`` lies in ``[lo_k, hi_k]`` (found numerically:
a grid or random points, then a bounded local search from the best of them; a peak
narrower than the grid's spacing can be missed, and the model is then clipped there). The
``2^p`` rules are the model at the corners of that box of premises; premise ``k``'s two
memberships are ``(xi_k - lo_k) / (hi_k - lo_k)`` ("high") and its complement, clipped to
``[0, 1]``, and a rule's weight is the product of its premises' memberships (Eq. 15).
Since every entry is affine in its own premise, the blend is ``A(x)`` and ``B(x)``
themselves wherever the premises are within their bounds: ``A x + B u = f(x, u)`` to
rounding (``tests/test_symbolic.py``). For the joint this is the hand-written model of
:meth:`bench.plants.flexjoint.FlexJoint.ts_model`: the premise ``int_0^1 cos(s q1) ds``
is ``sin(q1)/q1``.

Where the structure does not allow it, :class:`~bench.errors.DerivationError` says why:
``f(0, 0) != 0`` (bench's fuzzy models have no affine term), more premises than
:data:`MAX_PREMISES`, a premise that is not finite on the region.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import sympy as sp

from bench.errors import DerivationError
from bench.plants.fuzzy import TSModel
from bench.symbolic import SDC_NODES, unit_gauss

#: At most this many premise variables (``2^p`` rules: 1,024). The arm's model has nine.
MAX_PREMISES = 10
#: Gauss-Legendre nodes of the premises' integral along ``s x``: the SDC's
#: (:data:`bench.symbolic.SDC_NODES`).
NODES = SDC_NODES


def _split(e: sp.Expr, states) -> tuple[float, float, sp.Expr | None]:
    """Return ``(a, b, phi)`` with ``e = a + b phi``; ``phi = None`` for a constant."""
    e = sp.expand(e)
    a, rest = e.as_independent(*states, as_Add=True)
    if rest == 0:
        return float(a), 0.0, None
    b, phi = rest.as_independent(*states, as_Add=False)
    return float(a), float(b), phi


def ts_model(model, values: dict, premise_range: float) -> TSModel:
    """Return the sector-nonlinearity model of ``model`` (a :class:`SymbolicModel`).

    At the parameter ``values`` (by symbol name), on the region ``|x_i| <= premise_range``.

    Raises
    ------
    DerivationError
        The structure does not allow one (see the module).
    """
    if not (isinstance(premise_range, (int, float)) and premise_range > 0
            and math.isfinite(premise_range)):
        raise ValueError("premise_range", "a positive number: the half-width of the region "
                         "|x_i| <= premise_range", premise_range)
    x, u = list(model.states), list(model.inputs)
    at = {p: values[str(p)] for p in model.params}
    f = sp.Matrix(model.f).xreplace(at)
    G = f.jacobian(u)
    if any(sp.diff(g, uj) != 0 for g in G for uj in u):
        raise DerivationError("no Takagi-Sugeno model: f is not affine in the inputs")
    f0 = f.xreplace({uj: 0 for uj in u})
    try:
        rest = [float(e.xreplace({xi: 0 for xi in x})) for e in f0]
    except TypeError:  # undefined there
        rest = [math.nan]
    if not all(map(math.isfinite, rest)):
        raise DerivationError("no Takagi-Sugeno model: f(0, 0) is not defined")
    if any(abs(e) > 1e-12 for e in rest):
        raise DerivationError(
            f"no Takagi-Sugeno model: f(0, 0) = {[round(e, 6) for e in rest]} is not zero, so "
            "x' is not A(x) x + B(x) u (bench's fuzzy models have no affine term): drop "
            "mpc_tsf, or give the plant a ts_model of its own")
    J = f0.jacobian(x)
    premises: list[tuple[sp.Expr, bool]] = []  # (phi, integrated along s x)
    evaluate = []  # per premise (an entry e = a + b phi as written, a, b): phi = (e - a)/b
    cells = []  # (matrix, i, j, a, b, premise index or None)
    for name, mat, integrate in (("A", J, True), ("B", G, False)):
        for i, j in itertools.product(range(mat.rows), range(mat.cols)):
            a, b, phi = _split(mat[i, j], x)
            k = None
            if phi is not None:
                key = (phi, integrate)
                if key not in premises:
                    premises.append(key)
                    # the entry as written, not expanded: many times cheaper to evaluate
                    evaluate.append((mat[i, j], a, b))
                k = premises.index(key)
            cells.append((name, i, j, a, b, k))
    if len(premises) > MAX_PREMISES:
        raise DerivationError(
            f"no Takagi-Sugeno model: {len(premises)} premise variables would make "
            f"2^{len(premises)} rules (at most {MAX_PREMISES} premises); give the plant a "
            "ts_model of its own")
    rules = {n: unit_gauss(n) for n in (NODES, 2 * NODES)}  # the second checks the first
    fns = [(sp.lambdify([x], e, modules="numpy", cse=True), a, b, integ)
           for (e, a, b), (_, integ) in zip(evaluate, premises)]

    def xi(k, X, integrate=True, n=NODES):
        """Premise ``k`` at the states ``X`` (shape ``(n_x,)`` or ``(n_x, m)``).

        ``integrate = False``: its ``phi`` alone, not integrated along ``s X``; ``n``: the
        quadrature's nodes.
        """
        fn, a, b, integ = fns[k]
        X = np.asarray(X, float)
        if not (integ and integrate):
            return (np.broadcast_to(np.asarray(fn(X), float), X.shape[1:]) - a) / b
        nodes, weights = rules[n]  # all nodes in one call: the states s_q X side by side
        S = (X[..., None] * nodes).reshape(X.shape[0], -1)
        vals = np.broadcast_to(np.asarray(fn(S), float), S.shape[1:])
        return (vals.reshape(X.shape[1:] + (n,)) @ weights - a) / b

    lo, hi = [], []
    for k, (phi, _) in enumerate(premises):
        used = [x.index(s) for s in sorted(phi.free_symbols & set(x), key=x.index)]
        least, most = _bounds(lambda X, k=k: xi(k, X), lambda X, k=k: xi(k, X, False), used,
                              len(x), float(premise_range))
        if not (math.isfinite(least) and math.isfinite(most)):
            raise DerivationError(f"no Takagi-Sugeno model: premise {str(phi)[:60]} is not "
                                  f"finite on the region |x_i| <= {premise_range:g}")
        # checked at random states of the box: the quadrature against twice its nodes (a
        # wide range makes phi(s x) oscillate along the path), the bounds against the values
        X = np.random.default_rng(1).uniform(-premise_range, premise_range, (len(x), 2000))
        with np.errstate(all="ignore"):
            got, fine = xi(k, X), xi(k, X, n=2 * NODES)
        miss = float(np.max(np.abs(got - fine) / np.maximum(1.0, np.abs(fine))))
        if not miss <= 1e-9:
            raise DerivationError(f"no Takagi-Sugeno model on |x_i| <= {premise_range:g}: "
                                  f"the premises' line integral misses by {miss:.1g} there "
                                  "(too wide for its quadrature): take a smaller premise_range")
        lo.append(min(least, float(got.min())))
        hi.append(max(most, float(got.max())))
    n_x, n_u = len(x), len(u)

    def consequent(corner):
        A, B = np.zeros((n_x, n_x)), np.zeros((n_x, n_u))
        for name, i, j, a, b, k in cells:
            (A if name == "A" else B)[i, j] = a + (0.0 if k is None else b * corner[k])
        return A, B

    p = len(premises)
    # rule r takes premise k "high" where bit k of r is set
    corners = [[hi[k] if r >> k & 1 else lo[k] for k in range(p)] for r in range(2 ** p)]
    As, Bs = zip(*(consequent(c) for c in corners))
    hx = sp.Matrix(model.h).xreplace(at)
    C = np.array(hx.jacobian(x).tolist(), float) if all(
        _split(e, x)[2] is None for e in hx.jacobian(x)) else None
    if C is None:
        raise DerivationError("no Takagi-Sugeno model: the output is not linear in the state")
    span = [b - a for a, b in zip(lo, hi)]

    def memberships(state):
        s = np.asarray(state, float)
        h = np.ones(1)
        for k, w in enumerate(span):  # rule r takes premise k "high" where bit k is set
            m = 1.0 if w <= 0 else min(1.0, max(0.0, (float(xi(k, s)) - lo[k]) / w))
            h = np.concatenate((h * (1.0 - m), h * m))
        return h

    def word(k, phi, integ):
        text = str(phi) if len(str(phi)) <= 40 else f"phi_{k + 1}"
        return f"int_0^1 {text} (at s x) ds" if integ else text

    words = "; ".join(f"{word(k, phi, integ)} in [{a + 0.0:.4g}, {b + 0.0:.4g}]"
                      for k, ((phi, integ), a, b) in enumerate(zip(premises, lo, hi)))
    return TSModel(tuple(As), tuple(Bs), (C,) * len(As), memberships,
                   f"sector nonlinearity on |x_i| <= {premise_range:g}: "
                   f"{p} premise(s), {2 ** p} rules" + (f"; {words}" if words else ""))


def _bounds(fun, phi, idx: list[int], n_x: int, r: float) -> tuple[float, float]:
    """Return the least and greatest of ``fun`` on the box ``|x_i| <= r`` (states ``idx``).

    A grid (a point every 1/8 of a unit, 21 to 4,001 a side, corners and the origin among
    them) where the premise depends on at most three states, else 4,000 random points with
    the corners; then a
    bounded local search (L-BFGS-B) from the best point each way. NaN where ``fun``, or the
    ``phi`` it integrates along ``s x`` (which must then be finite on the whole box), is
    not finite at one of the points.
    """
    from scipy.optimize import minimize

    d = len(idx)
    if d <= 3:  # a point every 1/8 of a unit, at least 21 and at most 4,001, 201, 41 a side
        axes = np.linspace(-r, r, max(21, min({1: 4001, 2: 201, 3: 41}.get(d, 21),
                                              int(8 * r) + 1)))
        pts = np.array(list(itertools.product(axes, repeat=d))).T
    else:
        rng = np.random.default_rng(0)
        corners = np.array(list(itertools.product((-r, r), repeat=d))).T
        pts = np.hstack([rng.uniform(-r, r, (d, 4000)), corners, np.zeros((d, 1))])

    def full(P):
        X = np.zeros((n_x,) + P.shape[1:])
        X[idx] = P
        return X

    with np.errstate(all="ignore"):
        vals = np.asarray(fun(full(pts)), float)
        raw = np.asarray(phi(full(pts)), float)
    if not (np.all(np.isfinite(vals)) and np.all(np.isfinite(raw))):
        return math.nan, math.nan
    out = []
    for sign in (1.0, -1.0):
        best = pts[:, np.argmin(sign * vals)]
        res = minimize(lambda q: sign * float(fun(full(q.reshape(d, 1)))[0]), best,
                       bounds=[(-r, r)] * d, method="L-BFGS-B")
        out.append(min(sign * vals.min(), float(res.fun)) * sign)
    return out[0], out[1]
