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
(:func:`casadi_function` converts).

Where a derivation fails, :class:`DerivationError` says why in one line: a relative degree
that is not defined, internal dynamics left over (input-output rather than input-state
linearization), a decoupling matrix that is singular.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import sympy as sp

from bench.errors import DerivationError

#: Gauss-Legendre nodes of the SDC's line integral on [0, 1] (and of the derived
#: Takagi-Sugeno premises'): 32. On the arm, at random states within 3 rad (rad/s) of an
#: equilibrium, ``A(x) (x - x_e)`` misses ``f(x, u_e) - f(x_e, u_e)`` by 4e-8 of it with
#: 16 nodes, 3e-12 with 24 and 1e-14 with 32 (the integrand's poles lie near the path).
SDC_NODES = 32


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
    """Whether ``e`` is identically zero: at random points first (cheap), then simplified."""
    e = sp.sympify(e)
    if e == 0:
        return True
    free = sorted(e.free_symbols, key=str)
    rng = np.random.default_rng(0)
    try:
        fn = sp.lambdify(free, e, modules="numpy")
        for _ in range(3):
            if abs(complex(fn(*rng.uniform(0.3, 1.7, len(free))))) > 1e-9:
                return False  # nonzero somewhere: not identically zero
    except (TypeError, ValueError, ZeroDivisionError, OverflowError):
        pass
    return sp.simplify(e) == 0


def model_key(model: SymbolicModel) -> str:
    """Return a hash of ``model``'s expressions (``srepr``): its derivation's and kernels' key."""
    import hashlib

    return hashlib.sha256(sp.srepr((model.states, model.inputs, model.f, model.h,
                                    tuple(model.params))).encode()).hexdigest()[:20]


def unit_gauss(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Return the ``n`` Gauss-Legendre nodes and weights on ``[0, 1]`` (the line integrals')."""
    nodes, weights = np.polynomial.legendre.leggauss(n)
    return (nodes + 1) / 2, weights / 2


_AFFINE: dict = {}


def input_affine(model: SymbolicModel) -> bool:
    """Whether ``f`` is affine in the inputs (``df/du`` free of ``u``); found once a model."""
    key = id(model)
    if key not in _AFFINE:
        g = sp.Matrix(model.f).jacobian(model.inputs)
        _AFFINE[key] = (model, all(_zero(sp.diff(gij, uj)) for gij in g for uj in model.inputs))
    return _AFFINE[key][1]


def lie(e: sp.Expr, vector: Sequence[sp.Expr], states: Sequence[sp.Symbol]) -> sp.Expr:
    """Return the Lie derivative of ``e`` along ``vector``: ``sum_k de/dx_k vector_k``."""
    return sp.expand(sum(sp.diff(e, x) * v for x, v in zip(states, vector)))


def derive(model: SymbolicModel) -> Derived:
    """Derive the relative degrees, ``z``, ``alpha``, ``beta`` and the Jacobians of ``model``.

    Cached on disk, by the model's expressions (``srepr``) under bench's cache folder
    (:func:`bench.codekey.cache_dir`, which bench's own sources key): each worker
    process of a pool, and the next run, reads it instead of deriving again. A failure is
    not cached.

    Raises
    ------
    DerivationError
        The model is not input-affine, an output's relative degree is not defined, the
        relative degrees do not add up to the number of states (internal dynamics), or the
        decoupling matrix is singular.
    """
    import pickle

    from bench.kernels.base import cache_dir

    path = cache_dir() / "symbolic" / f"{model_key(model)}.pkl"
    try:
        with open(path, "rb") as fh:
            got = pickle.load(fh)
        if isinstance(got, Derived):
            return got
    except Exception:  # noqa: BLE001 - missing, torn or from another sympy: derived again
        pass
    out = _derive(model)
    try:
        from bench.results import atomic_write

        atomic_write(path, lambda p: p.write_bytes(pickle.dumps(out)))
    except OSError:  # a cache that cannot be written: derived each time, no worse
        pass
    return out


def _derive(model: SymbolicModel) -> Derived:
    """:func:`derive`, uncached."""
    x, u = model.states, model.inputs
    f = sp.Matrix(model.f)
    g = f.jacobian(u)
    if not input_affine(model):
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
        rows.append(row)
        b.append(lie(e, drift, x))
    if sum(degrees) != n:
        raise DerivationError(f"relative degrees {tuple(degrees)} add up to {sum(degrees)}, "
                              f"not the {n} states: internal dynamics are left over "
                              "(input-output, not input-state, linearization)")
    D = sp.Matrix(rows)
    if _zero(D.det()):
        raise DerivationError(f"the decoupling matrix {D.tolist()} is singular")
    # not simplified (seconds on the arm, for expressions only ever evaluated)
    beta = D.inv()
    alpha = -beta * sp.Matrix(b)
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


def _casadi_map() -> dict:
    """Return sympy's function names (as lambdify prints them) -> CasADi's."""
    import casadi as ca

    return {"sin": ca.sin, "cos": ca.cos, "tan": ca.tan, "asin": ca.asin, "acos": ca.acos,
            "atan": ca.atan, "atan2": ca.atan2, "sinh": ca.sinh, "cosh": ca.cosh,
            "tanh": ca.tanh, "exp": ca.exp, "log": ca.log, "sqrt": ca.sqrt, "abs": ca.fabs,
            "Abs": ca.fabs, "sign": ca.sign, "Max": ca.fmax, "Min": ca.fmin,
            "floor": ca.floor, "ceiling": ca.ceil}


def _casadi_ready(exprs) -> None:
    """Refuse an expression with a function CasADi's map (:func:`_casadi_map`) lacks.

    Anything else fell back to Python's ``math``, which gave NaN (or failed) on CasADi's
    symbols: NMPC then solved a model of NaN.
    """
    names = {type(f).__name__ for e in exprs for f in sp.sympify(e).atoms(sp.Function)}
    if any(isinstance(e, sp.Basic) and e.has(sp.Piecewise) for e in exprs):
        names.add("Piecewise")
    missing = sorted(names - set(_casadi_map()) - {"Abs"})
    if missing:
        raise DerivationError(f"no CasADi form for {', '.join(missing)} (NMPC needs the "
                              f"model in CasADi; known: {', '.join(sorted(_casadi_map()))})")


def casadi_function(model: SymbolicModel, values: dict) -> Callable:
    """Return ``f(x, u)``, building ``x'`` as a CasADi expression (NMPC).

    At the parameter ``values`` (by name).
    """
    import casadi as ca

    _casadi_ready(model.f)
    fn = sp.lambdify(list(model.states) + list(model.inputs), [e.subs(
        {p: values[str(p)] for p in model.params}) for e in model.f],
        modules=[_casadi_map()], dummify=True)

    def f(x, u):
        return ca.vertcat(*fn(*[x[i] for i in range(len(model.states))],
                              *[u[j] for j in range(len(model.inputs))]))

    return f


def symbolic_plant(name: str, states: dict, inputs: dict, f: Sequence, outputs: dict,
                   params: dict, doc: str = "", class_name: str | None = None) -> type:
    """Return a plant class (:class:`bench.plants.base.Plant`) written once, symbolically.

    ``states``, ``inputs`` and ``outputs`` map sympy symbols (outputs: expressions of the
    states) to their units (``"rad"``); ``f`` is ``x'``, one expression a state; ``params``
    maps parameter symbols to nominal values, which become the plant's ``Params``
    dataclass (a symbol declared ``positive=True`` must stay positive). The class offers
    what the controllers ask, derived (:func:`derive`), none written by hand: the FL law
    and Brunovsky coordinates (MPC-FL, LQT-FL), the SDC factorization (SDRE), a
    Takagi-Sugeno model (MPC-TSF, :mod:`bench.sector`), the CasADi dynamics (NMPC), the
    equilibrium by a root solve, and a compiled form whose kernels are printed from the
    same expressions (:mod:`bench.kernels.generated`). Name it in a config as
    ``package.module:Class`` like any plugin. The derivation runs once a class, at its
    first use.

    Call it at the top level of a module. The class is bound there under ``class_name``
    too (default: ``name`` in title case, ``"maglev"``: ``Maglev``), whatever variable it
    is assigned to: worker processes find it, and its ``Params`` (``Maglev.Params``), by
    that name, which must not be taken by anything else in the module.
    """
    import dataclasses
    import keyword
    import sys

    every = [str(v) for v in (*states, *inputs, *params)]
    twice = sorted({n for n in every if every.count(n) > 1})
    if twice:
        raise DerivationError(f"plant {name!r}: {', '.join(twice)} named twice among its "
                              "states, inputs and parameters")
    model = SymbolicModel(tuple(states), tuple(inputs), tuple(sp.sympify(e) for e in f),
                          tuple(sp.sympify(e) for e in outputs), dict(params))
    stray = set().union(*(e.free_symbols for e in (*model.f, *model.h))) - \
        {*states, *inputs, *params}
    if stray:
        raise DerivationError(f"plant {name!r}: {', '.join(sorted(map(str, stray)))} appear(s) "
                              "in f or the outputs but is not declared as a state, an input "
                              "or a parameter")
    names = [str(p) for p in params]
    bad = [n for n in names if not n.isidentifier() or keyword.iskeyword(n)]
    if bad:
        raise DerivationError(f"plant {name!r}: parameter name(s) {', '.join(bad)} are not "
                              "Python identifiers (they become plant.params keys)")

    def check(self):
        for p in params:
            if p.is_positive and not getattr(self, str(p)) > 0:
                raise ValueError(str(p), "a positive number", getattr(self, str(p)))

    cls_name = class_name or name.title().replace("_", "")
    caller = sys._getframe(1).f_globals  # the module that calls: the class is bound there
    module = caller.get("__name__", __name__)
    Params = dataclasses.make_dataclass(
        "Params",
        [(n, float, dataclasses.field(default=float(v))) for n, v in zip(names, params.values())],
        frozen=True, namespace={"__post_init__": check})
    x_syms, u_syms = list(states), list(inputs)
    p_syms = list(params)
    e_syms = [sp.Dummy(f"{s}_e", real=True) for s in x_syms]  # not a user's "_q_e"
    ue_syms = [sp.Dummy(f"{s}_e", real=True) for s in u_syms]
    cache: dict = {}
    sdc_cache: dict = {}
    jac_cache: list = []
    ts_cache: dict = {}
    # dummify: a symbol named as a function or constant of math ("pi", "sin") is not
    # taken for it in the generated function
    basic = {"h": sp.lambdify(x_syms + p_syms, list(model.h), modules="math", dummify=True)}
    fast: dict = {}  # x' = f(x, u) with the parameters' values folded in, by those values

    def dynamics_at(values: tuple):
        """Return ``f(x0, x1, ..., u0, ...)`` for these parameter values, made once each.

        The values folded into the expressions (and common subexpressions shared) make
        the generated function cost about what a hand-written one does (``nox -s
        symbolic_speed``).
        """
        if values not in fast:
            exprs = tuple(e.subs(dict(zip(p_syms, values))) for e in model.f)
            fast[values] = sp.lambdify([x_syms, u_syms], exprs, modules="math", cse=True,
                                       dummify=True)
        return fast[values]

    def lam(expr, extra=()):
        return sp.lambdify(x_syms + list(extra) + p_syms, expr, modules="math", dummify=True)

    def parts():
        """Return the feedback linearization's members, derived at their first use.

        A derivation that fails raises :class:`DerivationError` there; the plant's
        dynamics, its SDC and its CasADi model still work (SDRE and NMPC need no
        linearization).
        """
        if not cache:
            d = derive(model)
            cache.update(d=d, z=lam(list(d.z)), alpha=lam(list(d.alpha)),
                         beta=lam(d.beta.tolist()))
        return cache

    def jacobian_parts():
        """Return ``df/dx``, ``df/du`` and ``dh/dx`` as functions of ``(x, u, params)``."""
        if not jac_cache:
            fx, hx = sp.Matrix(model.f), sp.Matrix(model.h)
            jac_cache.extend(sp.lambdify(x_syms + u_syms + p_syms, m.tolist(), modules="math",
                                         dummify=True)
                             for m in (fx.jacobian(x_syms), fx.jacobian(u_syms),
                                       hx.jacobian(x_syms)))
        return jac_cache

    def sdc_parts():
        """Return ``df/du`` and the SDC integrand along the segment from the equilibrium."""
        if not sdc_cache:
            fx = sp.Matrix(model.f)
            A = fx.jacobian(x_syms).subs(dict(zip(u_syms, ue_syms)))
            s = sp.Dummy("s", real=True)  # not a user's "_s"
            path = {xi: xe + s * (xi - xe) for xi, xe in zip(x_syms, e_syms)}
            # integrated by quadrature (Gauss-Legendre, SDC_NODES nodes)
            sdc_cache.update(g=lam(fx.jacobian(u_syms).tolist()),
                             a_path=sp.lambdify([s] + x_syms + e_syms + ue_syms + p_syms,
                                                A.xreplace(path).tolist(), modules="math",
                                                dummify=True))
        return sdc_cache

    nodes, weights = unit_gauss(SDC_NODES)

    class SymbolicPlantClass:
        __doc__ = doc or f"The plant {name!r}, written once symbolically (bench.symbolic)."
        n_x, n_u, n_y = len(states), len(inputs), len(outputs)
        state_names = tuple(str(s) for s in states)
        input_names = tuple(str(s) for s in inputs)
        output_names = tuple(str(o) for o in outputs)
        state_units, input_units = tuple(states.values()), tuple(inputs.values())
        output_units = tuple(outputs.values())
        symbolic = model

        def __init__(self, params=None, x0=None):
            self.params = params or Params()
            self._p = tuple(getattr(self.params, n) for n in names)
            self._f = dynamics_at(self._p)
            self.x0 = tuple(float(v) for v in (x0 if x0 is not None else (0.0,) * self.n_x))

        @property
        def _parts(self):
            return parts()

        @property
        def relative_degrees(self):
            return parts()["d"].relative_degrees

        def initial_state(self):
            return self.x0

        def dynamics(self, t, x, u):
            return self._f(x, u)

        def output(self, x):
            if type(x).__module__.startswith("casadi"):  # NMPC's output map, as an expression
                _casadi_ready(model.h)
                h = sp.lambdify(x_syms + p_syms, list(model.h), modules=[_casadi_map()],
                                dummify=True)
                return tuple(h(*[x[i] for i in range(self.n_x)], *self._p))
            return tuple(float(v) for v in basic["h"](*x, *self._p))

        def fl_state(self, x):
            return tuple(float(v) for v in self._parts["z"](*x, *self._p))

        def linearizing_law(self, x):
            return (np.array(self._parts["alpha"](*x, *self._p), float),
                    np.array(self._parts["beta"](*x, *self._p), float))

        def fl_input(self, x, v):
            a, b = self.linearizing_law(x)
            return tuple(float(w) for w in a + b @ np.asarray(v, float))

        def equilibrium(self, y_ref):
            """Return ``(x_e, u_e)`` with ``f(x_e, u_e) = 0`` and ``h(x_e) = y_ref``."""
            from scipy.optimize import root

            def eqs(w):
                x, u = w[:self.n_x], w[self.n_x:]
                return list(self.dynamics(0.0, x, u)) + list(
                    np.subtract(self.output(x), y_ref))

            n = self.n_x + self.n_u
            rng = np.random.default_rng(0)
            starts = [np.zeros(n), np.r_[self.x0, np.zeros(self.n_u)], np.ones(n),
                      *rng.uniform(-2.0, 2.0, size=(8, n))]
            for guess in starts:  # the first that holds: judged by its residual (at this
                sol = root(eqs, guess, tol=1e-14)  # tolerance it says xtol is "too small")
                if np.all(np.isfinite(sol.x)) and np.allclose(eqs(sol.x), 0.0, atol=1e-9):
                    return sol.x[:self.n_x], sol.x[self.n_x:]
            raise ValueError("reference.y", f"a reference plant {name!r} can hold at rest "
                             "(no equilibrium found from 11 starts)",
                             [float(v) for v in y_ref])

        @property
        def sdc_error(self):
            """The SDC factorization (:meth:`_sdc_error`), for an input-affine model only.

            Raises :class:`DerivationError` otherwise, when looked up: SDRE's set-up, and so
            the config check, says why in one line.
            """
            if not input_affine(model):
                raise DerivationError("no SDC form x' = A(x) (x - x_e) + B(x) (u - u_e): f is "
                                      "not affine in the inputs (df/du depends on u)")
            return self._sdc_error

        def _sdc_error(self, x, x_ref, u_ref):
            """Return ``(A(x), B(x))``, ``x' = A (x - x_ref) + B (u - u_ref)``, exactly.

            ``A(x) = int_0^1 df/dx(x_ref + s (x - x_ref), u_ref) ds`` (line integral);
            ``B(x) = df/du`` (the model is input-affine).
            """
            a_path = sdc_parts()["a_path"]
            args = (*x, *x_ref, *u_ref, *self._p)
            A = sum(w * np.array(a_path(s, *args), float) for s, w in zip(nodes, weights))
            return A, np.array(sdc_parts()["g"](*x, *self._p), float)

        def exact_jacobians(self, x, u):
            """Return ``(df/dx, df/du, dh/dx)`` at ``(x, u)``, derived (MPC-JL's)."""
            return tuple(np.array(fn(*x, *u, *self._p), float) for fn in jacobian_parts())

        def symbolic_dynamics(self, x, u):
            return casadi_function(model, dict(zip(names, self._p)))(x, u)

        def ts_model(self, premise_range: float):
            """Return the Takagi-Sugeno model by the sector nonlinearity (:mod:`bench.sector`).

            On the region ``|x_i| <= premise_range``; made once per parameter values and
            range. Raises :class:`DerivationError` where the structure allows none.
            """
            from bench.sector import ts_model

            key = (self._p, premise_range)
            if key not in ts_cache:
                ts_cache[key] = ts_model(model, dict(zip(names, self._p)), premise_range)
            return ts_cache[key]

        def kernel(self):
            """Return the compiled form, generated (:mod:`bench.kernels.generated`)."""
            from bench.kernels.generated import plant_kernel

            return plant_kernel(self)

    held = caller.get(cls_name)
    if held is not None and not hasattr(held, "symbolic"):
        raise DerivationError(f"plant {name!r}: its class is bound in its module as "
                              f"{cls_name!r}, a name taken there by something else; give "
                              "symbolic_plant another class_name")
    caller[cls_name] = SymbolicPlantClass  # pickled by reference: found by this name
    SymbolicPlantClass.name = name
    SymbolicPlantClass.Params = Params
    SymbolicPlantClass.__name__ = SymbolicPlantClass.__qualname__ = cls_name
    SymbolicPlantClass.__module__ = Params.__module__ = module
    Params.__qualname__ = f"{cls_name}.Params"
    return SymbolicPlantClass
