"""A symbolic plant's compiled form (bench.kernels.generated): the kernels printed from its
expressions against the hand-written kernels of the joint and the arm, at random states;
and a run of the third plant on the compiled engine against the loop over its methods."""

from __future__ import annotations

import numpy as np
import pytest

from bench import engine, registry
from bench.controllers.base import InputBounds
from bench.kernels import flexjoint as kfj
from bench.kernels import twolink as ktl
from bench.plants import FlexJoint, TwoLink
from bench.symbolic import symbolic_plant


def symbolic_twin(plant):
    """The plant's own symbolic model (``symbolic_model()``) as a symbolic plant class."""
    m = plant.symbolic_model()
    cls = symbolic_plant(f"{plant.name}_sym", {s: "" for s in m.states},
                         {s: "" for s in m.inputs}, m.f, {h: "" for h in m.h}, m.params)
    return cls()


CASES = {"flexjoint": (FlexJoint(), kfj), "twolink": (TwoLink(), ktl)}


@pytest.fixture(scope="module", params=list(CASES))
def pair(request):
    plant, module = CASES[request.param]
    twin = symbolic_twin(plant)
    return plant, module.plant_kernel(plant), twin, twin.kernel()


def test_the_generated_kernels_are_the_hand_written_ones(pair):
    plant, hand, twin, gen = pair
    nx, nu = plant.n_x, plant.n_u
    rng = np.random.default_rng(2)
    for _ in range(1000):
        x, u, v = rng.uniform(-3, 3, nx), rng.uniform(-5, 5, nu), rng.uniform(-9, 9, nu)
        for k, (fn, args, shape) in {"xdot": ("dynamics", (0.0, x, u), nx),
                                     "z": ("fl_state", (x,), nx),
                                     "u": ("fl_input", (x, v), nu)}.items():
            a, b = np.zeros(shape), np.zeros(shape)
            getattr(hand, fn)(*args, hand.params, a)
            getattr(gen, fn)(*args, gen.params, b)
            np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-10 * max(1, abs(a).max()))
        al, be, al2, be2 = np.zeros(nu), np.zeros((nu, nu)), np.zeros(nu), np.zeros((nu, nu))
        hand.linearizing_law(x, hand.params, al, be)
        gen.linearizing_law(x, gen.params, al2, be2)
        np.testing.assert_allclose(al2, al, rtol=1e-10, atol=1e-10 * max(1, abs(al).max()))
        np.testing.assert_allclose(be2, be, rtol=1e-10, atol=1e-12)


def test_the_generated_sdc_is_the_python_one_and_exact(pair):
    plant, _, twin, gen = pair
    nx, nu = plant.n_x, plant.n_u
    rng = np.random.default_rng(4)
    for _ in range(300):
        x_e, u_e = twin.equilibrium(rng.uniform(-1, 1, plant.n_y))
        x = rng.uniform(-3, 3, nx)
        A, B = np.zeros((nx, nx)), np.zeros((nx, nu))
        gen.sdc_error(x, x_e, u_e, gen.params, A, B)
        A_py, B_py = twin.sdc_error(x, x_e, u_e)
        np.testing.assert_allclose(A, A_py, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(B, B_py, rtol=1e-12, atol=1e-12)
        lhs = np.subtract(plant.dynamics(0, x, u_e), plant.dynamics(0, x_e, u_e))
        np.testing.assert_allclose(A @ (x - x_e), lhs, rtol=1e-10, atol=1e-10)


def test_the_third_plant_runs_compiled_as_it_runs_on_its_methods():
    from bench.controllers.mpc_fl import MpcFl, MpcFlParams

    Maglev = registry.get("plant", "maglev")
    plant = Maglev(x0=(0.03, 0.0, 5.0113))  # configs/maglev_caseB.toml, 0.3 s of it
    bounds = InputBounds((5.0,), (6.6,))
    runs = {}
    for kind in ("compiled", "objects"):
        ctrl = MpcFl(MpcFlParams(p=10.0, N=4, Tp=1.0, Q=[1.0, 1.0, 1.0, 1e8], R=1.0))
        if kind == "objects":  # the loop over the plant's methods: no generated code
            from bench import simulate

            runs[kind] = simulate.simulate(plant, ctrl, bounds, [0.05], 0.002, 0.3, 0.0005,
                                           "v")
        else:
            runs[kind] = engine.run(plant, ctrl, bounds, [0.05], 0.002, 0.3, 0.0005, "v",
                                    engine="compiled")
    assert runs["compiled"].engine == "compiled" and runs["compiled"].status == "ok"
    np.testing.assert_allclose(runs["compiled"].y, runs["objects"].y, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(runs["compiled"].u, runs["objects"].u, rtol=1e-7, atol=1e-8)


def test_names_the_printer_uses_are_names_a_user_may_give():
    """A parameter "p", a state "x" and a parameter "_v0" with no assumptions (the printer's
    own names: the parameter array, the state, fl_input's placeholder); an undeclared
    symbol is refused; a Piecewise keeps its compiled form. The generated kernels, run by
    the interpreter, against the plant's own methods."""
    import sympy as sp

    from bench.errors import DerivationError
    from bench.kernels.interpreted import interpreted

    x, w, u = sp.symbols("x w u")
    p, v0, m = sp.symbols("p _v0 m")
    Odd = symbolic_plant("odd", {x: "", w: ""}, {u: ""},
                         [w, (u - v0 * w - m * p * sp.sin(x)) / m + sp.Piecewise(
                             (-p * x, x > 1), (0, True))], {x: ""},
                         {m: 2.0, p: 9.81, v0: 0.3})
    plant = Odd()
    pk = plant.kernel()
    rng = np.random.default_rng(8)
    fns = {n: interpreted(getattr(pk, n)) for n in ("dynamics", "fl_input")}
    for _ in range(200):
        s, uu, v = rng.uniform(-2, 2, 2), rng.uniform(-5, 5, 1), rng.uniform(-5, 5, 1)
        got = np.zeros(2)
        fns["dynamics"](0.0, s, uu, pk.params, got)
        np.testing.assert_allclose(got, plant.dynamics(0.0, s, uu), rtol=1e-12, atol=1e-12)
        got = np.zeros(1)
        fns["fl_input"](s, v, pk.params, got)
        np.testing.assert_allclose(got, plant.fl_input(s, v), rtol=1e-10, atol=1e-10)
    with pytest.raises(DerivationError, match="t appear"):
        symbolic_plant("timed", {x: "", w: ""}, {u: ""}, [w, u - sp.Symbol("t")], {x: ""}, {})


def test_a_damaged_generated_module_is_written_again(tmp_path, monkeypatch):
    import sys

    import sympy as sp

    from bench.kernels import generated

    monkeypatch.setenv("BENCH_CACHE_DIR", str(tmp_path))
    from bench.kernels.base import cache_dir

    q, w, u, k = sp.symbols("q w u k", real=True)
    Spring = symbolic_plant("spring_damaged", {q: "", w: ""}, {u: ""}, [w, u - k * q**3],
                            {q: ""}, {k: 1.5})
    first = generated.plant_kernel(Spring())
    path = next(cache_dir().glob("bench_plant_*.py"))
    path.write_text(path.read_text()[:300])  # cut short, as a full disk leaves it
    sys.modules.pop(path.stem)
    del Spring._kernel_module
    again = generated.plant_kernel(Spring())
    assert again.sdc_error is not None and again.fl_input is not None
    np.testing.assert_array_equal(again.params, first.params)
    from bench.engine.build import _intact

    assert _intact(path) and "def sdc_error(" in path.read_text()


def test_a_parameter_named_as_a_math_constant_or_function_keeps_its_value():
    """A parameter "pi" beside sympy's pi, one "e", one "_s" (a name bench used for the SDC's
    path): the plant's Python methods, which lambdify builds, against the hand-computed
    law; a keyword is refused in one line."""
    import sympy as sp

    from bench.errors import DerivationError

    q, qd, u = sp.symbols("q qd u")
    pi_, e_, s_ = sp.symbols("pi e _s", real=True)
    Names = symbolic_plant("names", {q: "", qd: ""}, {u: ""},
                           [qd, u - pi_ * qd - sp.pi * sp.sin(q) - e_ * q - s_ * q**3],
                           {q: ""}, {pi_: 0.5, e_: 2.0, s_: 0.1})
    plant = Names()
    rng = np.random.default_rng(9)
    for x in rng.uniform(-2, 2, size=(100, 2)):
        alpha, beta = plant.linearizing_law(x)  # u = v - f2(x, 0): q'' = v
        drift = -0.5 * x[1] - np.pi * np.sin(x[0]) - 2.0 * x[0] - 0.1 * x[0] ** 3
        np.testing.assert_allclose(alpha, [-drift], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(beta, [[1.0]])
        x_e, u_e = plant.equilibrium([0.3])
        A, B = plant.sdc_error(x, x_e, u_e)
        lhs = np.subtract(plant.dynamics(0, x, u_e), plant.dynamics(0, x_e, u_e))
        np.testing.assert_allclose(A @ (x - x_e), lhs, rtol=1e-10, atol=1e-10)
    with pytest.raises(DerivationError, match="not Python identifiers"):
        symbolic_plant("kw", {q: "", qd: ""}, {u: ""}, [qd, u - sp.Symbol("lambda") * q],
                       {q: ""}, {sp.Symbol("lambda"): 1.0})
