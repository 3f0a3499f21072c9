"""A symbolic plant's kernels, generated: its expressions printed as numba source.

A plant written with :func:`bench.symbolic.symbolic_plant` has no hand-written kernels
(:mod:`bench.kernels.flexjoint` is the joint's). :func:`plant_kernel` prints the plant's
expressions, and what :func:`bench.symbolic.derive` finds from them, as the kernel
functions of :mod:`bench.kernels.base` (``dynamics``, ``output``, ``fl_state``,
``linearizing_law``, ``fl_input``, ``sdc_error``), with common subexpressions shared
(sympy's ``cse``) and the parameters read from ``p``: the model's values, one array, so
that every draw of a robustness board runs the one compiled loop. The module is written
once, under the compile cache (:func:`bench.codekey.cache_dir`), named by a hash of
the model, and imported from there; the engine binds its functions into the loop like a
hand-written plant's (:mod:`bench.engine.build`).

What is left out: a feedback linearization whose derivation fails (a plant for SDRE and
NMPC only), and ``ts_memberships``: the premise bounds of a derived Takagi-Sugeno model
are found numerically for each premise range (:func:`bench.symbolic.ts_model`), so
MPC-TSF on a symbolic plant runs on the Python engine. An expression with a function the
printer does not know (a user's own ``sympy.Function``) leaves the plant without a
compiled form (:class:`~bench.kernels.base.NoCompiledForm`), and ``auto`` runs it in Python.
"""

from __future__ import annotations

import sympy as sp

from bench.kernels.base import NoCompiledForm, PlantKernel
from bench.symbolic import SDC_NODES, model_key, unit_gauss

#: Gauss-Legendre nodes on [0, 1] of the SDC's line integral: those that
#: :func:`bench.symbolic.symbolic_plant`'s ``sdc_error`` sums.
NODES = SDC_NODES


def _printer():
    from sympy.printing.pycode import PythonCodePrinter

    return PythonCodePrinter({"fully_qualified_modules": True})


def _hoist(e, params: frozenset, table: dict, first: int):
    """Return ``e`` with its parameter-only parts (not single symbols) read from ``p``.

    ``table`` maps each such part to ``p[first + k]``, its place in the kernels' parameter
    array: computed once a plant (the module's ``parameters``), not at every call.
    """
    if e.is_Atom:
        return e
    if isinstance(e, (sp.logic.boolalg.Boolean, sp.functions.elementary.piecewise.ExprCondPair)):
        # a Piecewise's (expression, condition) pair, a condition: its parts, not the whole
        return e.func(*(_hoist(a, params, table, first) for a in e.args))
    if e.free_symbols <= params:
        return table.setdefault(e, sp.IndexedBase("p")[first + len(table)])
    if isinstance(e, (sp.Add, sp.Mul)):
        fixed = [a for a in e.args if a.free_symbols <= params]
        args = [_hoist(a, params, table, first) for a in e.args
                if not a.free_symbols <= params]
        if len(fixed) > 1 or (fixed and not fixed[0].is_Atom):
            args.append(_hoist(e.func(*fixed), params, table, first))
        else:
            args += fixed
        return e.func(*args)
    return e.func(*(_hoist(a, params, table, first) for a in e.args))


def _fewer_divisions(e):
    """Return ``e`` over one denominator (sympy's ``cancel``) where that has fewer operations.

    A mass matrix solved by ``LUsolve`` nests its divisions, each waiting on the one before:
    the arm's ``x'`` costs twice the hand-written kernel's that way, the same (1.0-1.2x,
    ``nox -s symbolic_speed``) over one denominator, which ``cse`` then shares.
    """
    try:
        c = sp.cancel(e)
    except Exception:  # noqa: BLE001 - what cancel cannot take is printed as written
        return e
    return c if sp.count_ops(c) < sp.count_ops(e) else e


def _block(targets: list[str], exprs: list, subs: dict, hoist: tuple,
           indent: str = "    ") -> list[str]:
    """Return lines assigning each expression to its target, common subexpressions shared.

    ``hoist = (params, table, first)``: see :func:`_hoist`.
    """
    pr = _printer()
    reps, reduced = sp.cse([_hoist(sp.sympify(e), *hoist).xreplace(subs) for e in exprs],
                           symbols=sp.numbered_symbols("_c"))
    lines = [f"{indent}{s} = {pr.doprint(v)}" for s, v in reps]
    return lines + [f"{indent}{t} = {pr.doprint(v)}" for t, v in zip(targets, reduced)]


def _function(head: str, doc: str, body: list[str]) -> list[str]:
    return ["", "", "@template", f"def {head}:", f'    """{doc}"""', *body]


def source(cls) -> str:
    """Return the text of the kernel module of the symbolic plant class ``cls``."""
    from bench.errors import DerivationError
    from bench.symbolic import SymbolicModel, derive, input_affine

    mine = cls.symbolic
    # the user's symbols renamed, so that none is taken for a name the printer uses (a
    # parameter "p", a state "_v0"): every one of them is then replaced by x[i], u[j], p[k]
    ren = {s: sp.Dummy(str(s)) for s in (*mine.states, *mine.inputs, *mine.params)}
    m = SymbolicModel(tuple(ren[s] for s in mine.states), tuple(ren[s] for s in mine.inputs),
                      tuple(sp.sympify(e).xreplace(ren) for e in mine.f),
                      tuple(sp.sympify(e).xreplace(ren) for e in mine.h),
                      {ren[k]: v for k, v in mine.params.items()})
    X, U, V, P = (sp.IndexedBase(n) for n in ("x", "u", "v", "p"))
    xs = {s: X[i] for i, s in enumerate(m.states)}
    us = {s: U[j] for j, s in enumerate(m.inputs)}
    ps = {s: P[k] for k, s in enumerate(m.params)}
    f = sp.Matrix(m.f)
    nx, nu = len(m.states), len(m.inputs)
    nodes, weights = unit_gauss(NODES)
    table: dict = {}
    hoist = (frozenset(m.params), table, len(m.params))
    lines = [f"# generated by bench.kernels.generated: the kernels of plant {cls.name!r}",
             "import math", "", "import numpy as np", "",
             "from bench.kernels.base import template", "",
             f"_S = np.array({[float(v) for v in nodes]!r})",
             f"_W = np.array({[float(v) for v in weights]!r})"]
    lines += _function("dynamics(t, x, u, p, xdot)", "x' = f(x, u).",
                       _block([f"xdot[{i}]" for i in range(nx)], [_fewer_divisions(e) for e in f],
                              xs | us | ps, hoist))
    lines += _function("output(x, p, y)", "y = h(x).",
                       _block([f"y[{i}]" for i in range(len(m.h))], list(m.h), xs | ps, hoist))
    try:
        d = derive(mine)  # cached on disk by the user's symbols
    except DerivationError:
        d = None  # no feedback linearization: SDRE and NMPC need none
    if d is not None:
        d = type(d)(d.relative_degrees, tuple(e.xreplace(ren) for e in d.z),
                    d.alpha.xreplace(ren), d.beta.xreplace(ren), d.decoupling, d.jacobian_x,
                    d.jacobian_u)
        n_out = len(d.relative_degrees)
        lines += _function("fl_state(x, p, z)", "The Brunovsky coordinates z(x) (Eq. 5).",
                           _block([f"z[{i}]" for i in range(nx)], list(d.z), xs | ps, hoist))
        cells = [(i, j) for i in range(nu) for j in range(n_out)]
        lines += _function(
            "linearizing_law(x, p, alpha, beta)", "alpha(x) and beta(x) (Eq. 7).",
            _block([f"alpha[{i}]" for i in range(nu)] + [f"beta[{i}, {j}]" for i, j in cells],
                   list(d.alpha) + [d.beta[i, j] for i, j in cells], xs | ps, hoist))
        vs = [sp.Dummy(f"v{j}") for j in range(n_out)]
        law = d.alpha + d.beta * sp.Matrix(vs)
        lines += _function("fl_input(x, v, p, u)", "u = alpha(x) + beta(x) v (Eq. 6).",
                           _block([f"u[{i}]" for i in range(nu)], list(law),
                                  xs | ps | {s: V[j] for j, s in enumerate(vs)}, hoist))
    # SDC: A(x) = sum_k w_k df/dx(x_ref + s_k (x - x_ref), u_ref), B(x) = df/du (x)
    on_path = [sp.Symbol(f"_xs{i}") for i in range(nx)]
    UR = sp.IndexedBase("u_ref")
    on_u = [sp.Dummy(f"ur{j}") for j in range(nu)]
    jac = f.jacobian(m.states).xreplace(dict(zip(m.inputs, on_u)))
    cells = [(i, j) for i in range(nx) for j in range(nx) if jac[i, j] != 0]
    g = f.jacobian(m.inputs)
    bcells = [(i, j) for i in range(nx) for j in range(nu) if g[i, j] != 0]
    if not input_affine(mine):  # no SDC form (SDRE refuses the plant when it is set up)
        return _finish(lines, table, ps)
    lines += _function("sdc_error(x, x_ref, u_ref, p, A, B)",
                       "x' = A(x) (x - x_ref) + B(x) (u - u_ref): the line integral's SDC.",
                       _sdc_body(jac, cells, on_path, m.states,
                                 ps | {q: UR[j] for j, q in enumerate(on_u)}, hoist)
                       + _block([f"B[{i}, {j}]" for i, j in bcells],
                                [g[i, j] for i, j in bcells], xs | ps, hoist))
    return _finish(lines, table, ps)


def _finish(lines: list[str], table: dict, ps: dict) -> str:
    """Return the module's text: ``lines`` and the function that makes its parameters."""
    pr = _printer()  # the parameter-only parts, computed once a plant
    lines = lines + ["", "", "def parameters(p):",
              '    """The kernels\' parameter array: the plant\'s values, then the parts of the',
              '    expressions that depend on them alone (bench.kernels.generated._hoist)."""',
              "    return np.array([*(float(v) for v in p), "
              + "".join(f"{pr.doprint(e.xreplace(ps))}, " for e in table) + "], float)"]
    return "\n".join(lines) + "\n"


def _sdc_body(jac, cells, on_path, states, ps, hoist) -> list[str]:
    """Lines summing the Jacobian along the segment from ``x_ref`` into ``A``."""
    body = ["    A[:, :] = 0.0", "    B[:, :] = 0.0", f"    for k in range({NODES}):",
            "        s, w = _S[k], _W[k]"]
    body += [f"        {q} = x_ref[{i}] + s * (x[{i}] - x_ref[{i}])"
             for i, q in enumerate(on_path)]
    names = [f"_a{i}_{j}" for i, j in cells]
    body += _block(names, [jac[i, j] for i, j in cells], dict(zip(states, on_path)) | ps,
                   hoist, indent="        ")
    return body + [f"        A[{i}, {j}] += w * {n}" for (i, j), n in zip(cells, names)]


def plant_kernel(plant) -> PlantKernel:
    """Return the compiled form of ``plant``, an instance of a symbolic plant class.

    Raises :class:`NoCompiledForm` if an expression has no numba form.
    """
    from bench.engine.build import load_module

    cls = type(plant)
    module = getattr(cls, "_kernel_module", None)
    if module is None:
        try:
            module = load_module(f"bench_plant_{model_key(cls.symbolic)}", lambda: source(cls))
        except Exception as exc:  # noqa: BLE001 - a function the printer lacks: no form
            raise NoCompiledForm(f"plant {cls.name!r} has no compiled form: its "
                                 f"expressions do not print as numba code "
                                 f"({' '.join(str(exc).split())[:200]})") from None
        cls._kernel_module = module
    fns = {n: getattr(module, n, None) for n in ("dynamics", "output", "fl_state",
                                                 "linearizing_law", "fl_input", "sdc_error")}
    return PlantKernel(cls.name, module.parameters(plant._p), **fns)
