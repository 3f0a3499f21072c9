"""The plants written once, symbolically: what bench.symbolic derives from Eq. (42) and
Eqs. (47-48) against what the plants' methods write by hand, at 1,000 random states."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import sympy as sp

import tests.test_adding_a_plant as plant_test
from bench import symbolic
from bench.plants import FlexJoint, TwoLink, TwoLinkParams

PLANTS = {"flexjoint": FlexJoint(), "twolink": TwoLink(),
          "twolink textbook": TwoLink(TwoLinkParams(coriolis="textbook"))}


@pytest.fixture(scope="module", params=list(PLANTS))
def derived(request):
    plant = PLANTS[request.param]
    model = plant.symbolic_model()
    return plant, model, symbolic.derive(model)


def states(n=1000, seed=7):
    rng = np.random.default_rng(seed)
    return rng.uniform([-3, -3, -3, -3], [3, 3, 3, 3], size=(n, 4))


def test_the_relative_degrees_z_alpha_and_beta_are_the_hand_written_ones(derived):
    plant, model, d = derived
    assert d.relative_degrees == plant.relative_degrees
    z, alpha, beta = (symbolic.numeric(e, model) for e in
                      (sp.Matrix(d.z), d.alpha, d.beta))
    for x in states():
        a_hand, b_hand = plant.linearizing_law(x)
        np.testing.assert_allclose(np.ravel(z(x)), plant.fl_state(x), rtol=1e-10, atol=1e-10)
        scale = max(1.0, np.abs(a_hand).max())
        np.testing.assert_allclose(np.ravel(alpha(x)), a_hand, rtol=1e-10, atol=1e-10 * scale)
        np.testing.assert_allclose(np.asarray(beta(x), float), b_hand, rtol=1e-10,
                                   atol=1e-12)


def test_the_jacobian_is_the_dynamics_derivative_and_at_rest_the_sdc_matrix(derived):
    plant, model, d = derived
    jx = symbolic.numeric(d.jacobian_x.subs({u: 0 for u in model.inputs}), model)
    eps = 1e-6
    for x in states(50):
        num = np.column_stack([(np.subtract(plant.dynamics(0, x + eps * e, [0.0] * plant.n_u),
                                            plant.dynamics(0, x - eps * e, [0.0] * plant.n_u)))
                               / (2 * eps) for e in np.eye(4)])
        np.testing.assert_allclose(np.asarray(jx(x), float), num, rtol=1e-6, atol=1e-6)
    for r in np.linspace(-1.0, 1.0, 5):  # at an equilibrium, A of the SDC is the Jacobian
        x_e, u_e = plant.equilibrium(np.full(plant.n_y, r))
        A, _ = plant.sdc_error(x_e, x_e, u_e)
        jeq = symbolic.numeric(d.jacobian_x.subs(dict(zip(model.inputs, u_e))), model)
        np.testing.assert_allclose(np.asarray(jeq(x_e), float), A, rtol=1e-10, atol=1e-10)


def test_the_line_integral_sdc_is_exact_on_the_joint():
    """``f(x, u_e) - f(x_e, u_e) = A(x) (x - x_e)`` at random states, A in closed form."""
    plant = PLANTS["flexjoint"]
    model = plant.symbolic_model()
    x_e, u_e = plant.equilibrium([0.6])
    A = symbolic.numeric(symbolic.sdc(model, x_e, u_e), model)
    assert not symbolic.sdc(model, x_e, u_e).has(sp.Integral)  # integrated in closed form
    for x in states(200):
        lhs = np.subtract(plant.dynamics(0, x, u_e), plant.dynamics(0, x_e, u_e))
        np.testing.assert_allclose(np.asarray(A(x), float) @ (x - x_e), lhs, rtol=1e-10,
                                   atol=1e-10)


x1, x2, u1, u2 = sp.symbols("x1 x2 u1 u2", real=True)


@pytest.mark.parametrize("model, word", [
    (symbolic.SymbolicModel((x1, x2), (u1,), (x2, u1), (x2,)), "internal dynamics"),
    (symbolic.SymbolicModel((x1, x2), (u1,), (x1, u1), (x1,)), "has no relative degree"),
    (symbolic.SymbolicModel((x1, x2), (u1, u2), (u1 + u2, 2 * u1 + 2 * u2), (x1, x2)),
     "singular"),
    (symbolic.SymbolicModel((x1, x2), (u1,), (x2, u1**2), (x1,)), "not affine"),
])
def test_what_cannot_be_linearized_is_one_line_saying_why(model, word):
    with pytest.raises(symbolic.DerivationError) as err:
        symbolic.derive(model)
    assert word in str(err.value) and "\n" not in str(err.value)


#: A user's plant in about 20 lines: the pendulum of tests/test_adding_a_plant.py, written
#: once; everything the controllers ask of it is derived.
SYMBOLIC_PENDULUM = '''import sympy as sp

from bench.symbolic import symbolic_plant

q, q_dot, u = sp.symbols("q q_dot u", real=True)
m, l, b, g = sp.symbols("m l b g", positive=True)

Pendulum = symbolic_plant(
    "pendulum",
    states={q: "rad", q_dot: "rad/s"},
    inputs={u: "N m"},
    f=[q_dot, (u - b * q_dot - m * g * l * sp.sin(q)) / (m * l**2)],
    outputs={q: "rad"},
    params={m: 1.0, l: 0.5, b: 0.1, g: 9.81},
)
'''

#: The hand-written pendulum's config (tests/test_adding_a_plant.py), for either plant, with
#: no files but metrics.csv and room for more controllers.
PENDULUM_CONFIG = plant_test.CONFIG.replace(
    'output = "{out}"', 'output = "{out}"\ntimeseries = false\nplots = false').replace(
    '[plant]\nname = "pendulum"', '[plant]\nname = "{plant}"').replace(
    "[constraints]", "{more}\n[constraints]")


def test_a_plant_written_once_runs_as_the_hand_written_one(tmp_path, monkeypatch):
    """The symbolic pendulum (a plugin of 20 lines) against the hand-written one: the same
    metrics from bench run to 1e-9; and SDRE and NMPC, which the hand-written one cannot
    run (no SDC factorization, no CasADi copy), run on the derived ones."""
    import casadi as ca
    import pandas as pd
    from typer.testing import CliRunner

    from bench import registry
    from bench.cli import app

    (tmp_path / "mylab").mkdir()
    (tmp_path / "mylab" / "__init__.py").write_text("")
    (tmp_path / "mylab" / "sympend.py").write_text(SYMBOLIC_PENDULUM)
    monkeypatch.syspath_prepend(str(tmp_path))
    frames = {}
    try:
        for who, plant, more in (
                ("symbolic", "mylab.sympend:Pendulum",
                 '[[controller]]\nname = "sdre"\n[[controller]]\nname = "nmpc"\nintervals = 10'),
                ("hand", "tests.test_adding_a_plant:Pendulum", "")):
            path = tmp_path / f"{who}.toml"
            path.write_text(PENDULUM_CONFIG.format(out=(tmp_path / who).as_posix(),
                                                   plant=plant, more=more))
            res = CliRunner().invoke(app, ["run", str(path), "-q", "--jobs", "1"])
            assert res.exit_code == 0, res.output
            frames[who] = pd.read_csv(tmp_path / who / "metrics.csv")
        pendulum = registry.get("plant", "mylab.sympend:Pendulum")()
    finally:
        registry.forget()
        for name in ("mylab", "mylab.sympend"):
            sys.modules.pop(name, None)
    sym, hand = frames["symbolic"], frames["hand"]
    assert set(sym.controller) == {"mpc_fl", "lqt_fl", "sdre", "nmpc"}
    runs = sym[sym.controller != "nmpc"]
    assert (runs.status == "ok").all(), runs[["controller", "constraint", "status"]]
    assert not sym.status.str.startswith(("failed", "diverged")).any()  # NMPC ran on it
    fl = sym[sym.controller.isin(["mpc_fl", "lqt_fl"])].reset_index(drop=True)
    for col in ("rmse", "y_final", "overshoot", "u_min", "u_max", "rise_time_s",
                "settling_time_s"):
        np.testing.assert_allclose(fl[col], hand[col], rtol=1e-9, atol=1e-9, err_msg=col)
    # what NMPC ran on: the derived CasADi f is f
    xs, us = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f = ca.Function("f", [xs, us], [pendulum.symbolic_dynamics(xs, us)])
    for x in states(100):
        np.testing.assert_allclose(f(x[:2], [x[2]]).full().ravel(),
                                   pendulum.dynamics(0, x[:2], [x[2]]), rtol=1e-12,
                                   atol=1e-12)


INTERNAL = '''import sympy as sp

from bench.symbolic import symbolic_plant

x1, x2, u = sp.symbols("x1 x2 u", real=True)
k = sp.Symbol("k", positive=True)
Internal = symbolic_plant("internal", {x1: "", x2: ""}, {u: ""}, [x2, u - k * x1],
                          {x2: ""}, {k: 1.0})
'''


def test_a_plant_whose_linearization_fails_is_one_line_and_sdre_still_runs(tmp_path,
                                                                          monkeypatch):
    """y = x2 reaches u at once: relative degree 1 of 2 states, internal dynamics. MPC-FL
    on it is refused at plant.name with the reason; SDRE (no linearization) runs on it."""
    from typer.testing import CliRunner

    from bench import registry
    from bench.cli import app

    (tmp_path / "badlab").mkdir()
    (tmp_path / "badlab" / "__init__.py").write_text("")
    (tmp_path / "badlab" / "internal.py").write_text(INTERNAL)
    monkeypatch.syspath_prepend(str(tmp_path))
    text = """[experiment]
name = "internal"
dt = 0.01
t_final = 2.0
output = "{out}"
plots = false
engine = "python"  # its generated kernels, interpreted: no loop compiled for one test
[plant]
name = "badlab.internal:Internal"
x0 = [0.5, 0.0]
[reference]
y = 0.0
[[controller]]
name = "{ctrl}"
[constraints]
levels = ["none"]
"""
    try:
        for ctrl in ("mpc_fl", "sdre"):
            path = tmp_path / f"{ctrl}.toml"
            path.write_text(text.format(out=(tmp_path / ctrl).as_posix(), ctrl=ctrl))
            res = CliRunner().invoke(app, ["run", str(path), "-q", "--jobs", "1"])
            if ctrl == "mpc_fl":
                assert res.exit_code == 2, res.output
                line = res.stderr.strip()
                assert "plant.name" in line and "internal dynamics" in line, line
                assert len(line.splitlines()) == 1 and "Traceback" not in res.output
                assert not (tmp_path / ctrl).exists()
            else:  # with its time series, whose columns name no Brunovsky coordinates
                assert res.exit_code == 0, res.output
                assert (tmp_path / ctrl / "timeseries").is_dir()
        (tmp_path / "badlab" / "big.py").write_text(INTERNAL.replace(
            "u - k * x1", "u - k * x1 * sp.exp(x1**2)"))
        path.write_text(path.read_text().replace('engine = "python"', 'engine = "compiled"')
                        .replace("x0 = [0.5, 0.0]", "x0 = [27.0, 0.0]").replace(
                            "badlab.internal:", "badlab.big:"))
        # SDRE's set-up takes its SDC at x0, where exp(x1^2) overflows
        res = CliRunner().invoke(app, ["run", str(path), "-q", "--overwrite"])
        line = res.stderr.strip()
        assert res.exit_code == 2 and "controller[0]: expected a run that can be set up" in \
            line and len(line.splitlines()) == 1, res.output
    finally:
        registry.forget()
        for name in ("badlab", "badlab.internal", "badlab.big"):
            sys.modules.pop(name, None)


def test_a_derivation_is_cached_on_disk_and_a_torn_cache_is_derived_again(tmp_path,
                                                                        monkeypatch):
    monkeypatch.setenv("BENCH_CACHE_DIR", str(tmp_path))
    model = PLANTS["flexjoint"].symbolic_model()
    first = symbolic.derive(model)
    (cached,) = tmp_path.glob("*/symbolic/*.pkl")
    again = symbolic.derive(model)
    assert again.relative_degrees == first.relative_degrees
    assert sp.simplify(again.alpha - first.alpha) == sp.zeros(1, 1)
    cached.write_bytes(b"torn")
    assert symbolic.derive(model).relative_degrees == (4,)  # derived again, not a failure
    assert cached.read_bytes() != b"torn"


def test_what_a_symbolic_plant_cannot_be_is_said_in_one_line():
    """A name given twice (a parameter named like a state), a function NMPC's CasADi
    model has no form for (it gave NaN), and an equilibrium away from the zero start."""
    import casadi as ca

    from bench.symbolic import DerivationError, symbolic_plant

    q, w, u = sp.symbols("q q_dot u", real=True)
    with pytest.raises(DerivationError, match="q named twice"):
        symbolic_plant("clash", {q: "", w: ""}, {u: ""}, [w, u], {q: ""}, {sp.Symbol("q"): 1})
    erf = symbolic_plant("erf", {q: "", w: ""}, {u: ""}, [w, u - sp.erf(q)], {q: ""}, {})()
    with pytest.raises(DerivationError, match="no CasADi form for erf"):
        erf.symbolic_dynamics(ca.SX.sym("x", 2), ca.SX.sym("u", 1))
    atan = symbolic_plant("atan", {q: "", w: ""}, {u: ""}, [w, u - sp.atan(q)], {q: ""}, {})()
    f = ca.Function("f", [xs := ca.SX.sym("x", 2), us := ca.SX.sym("u", 1)],
                    [atan.symbolic_dynamics(xs, us)])
    np.testing.assert_allclose(f([0.3, 0.1], [0.2]).full().ravel(),
                               atan.dynamics(0, [0.3, 0.1], [0.2]), rtol=1e-14)
    square = symbolic_plant("square", {q: "", w: ""}, {u: ""}, [w, u - q], {q**2: ""}, {})()
    x_e, u_e = square.equilibrium([0.25])  # q = 0.5 (or -0.5): not from q = 0, where d/dq = 0
    assert abs(x_e[0] ** 2 - 0.25) < 1e-12 and abs(u_e[0] - x_e[0]) < 1e-12
    with pytest.raises(ValueError) as err:
        square.equilibrium([-1.0])  # no real q with q^2 = -1
    assert err.value.args[0] == "reference.y"


def test_a_plant_bound_to_another_name_an_input_inside_a_tanh_and_an_edit_since(
        tmp_path, monkeypatch):
    """What a newcomer met: the class assigned to a name other than its own still reaches
    worker processes; SDRE on a model whose input is inside a tanh is one line when checked
    (it failed each run with a NameError); ``--resume`` after an edit of the plant says that
    the runs it reuses were made by other code."""
    from typer.testing import CliRunner

    from bench import registry
    from bench.cli import app

    lab = tmp_path / "editlab"
    lab.mkdir()
    (lab / "__init__.py").write_text("")
    (lab / "pend.py").write_text(SYMBOLIC_PENDULUM.replace('"pendulum",', '"pend_edit",'))
    (lab / "tanh.py").write_text(SYMBOLIC_PENDULUM.replace("(u - b", "(sp.tanh(u) - b"))
    monkeypatch.syspath_prepend(str(tmp_path))
    base = PENDULUM_CONFIG.replace("t_final = 15.0", "t_final = 2.0").replace(
        "[experiment]", '[experiment]\nengine = "python"')

    def run(plant, more, out, *args):
        path = tmp_path / f"{out}.toml"
        text = base.format(out=(tmp_path / out).as_posix(), plant=plant, more=more)
        if more:  # that controller alone
            text = text[:text.index("[[controller]]")] + text[text.index(more):]
        path.write_text(text)
        return CliRunner().invoke(app, ["run", str(path), "-q", *args])

    try:
        res = run("editlab.pend:Pendulum", "", "two", "--jobs", "2")
        assert res.exit_code == 0 and "failed" not in res.output, res.output
        res = run("editlab.tanh:Pendulum", '[[controller]]\nname = "sdre"', "tanh")
        line = res.stderr.strip()
        assert res.exit_code == 2 and "not affine in the inputs" in line, res.output
        assert "sdre" in line and len(line.splitlines()) == 1
        assert not (tmp_path / "tanh").exists()
        res = run("editlab.pend:Pendulum", "", "two", "--resume")
        assert res.exit_code == 0 and "saved by other code" not in res.stderr, res.output
        (lab / "pend.py").write_text((lab / "pend.py").read_text().replace("b: 0.1", "b: 0.3"))
        registry.forget()
        sys.modules.pop("editlab.pend", None)
        res = run("editlab.pend:Pendulum", "", "two", "--resume")
        assert res.exit_code == 0, res.output
        assert "4 resumed run(s) were saved by other code" in res.stderr, res.stderr
    finally:
        registry.forget()
        for name in ("editlab", "editlab.pend", "editlab.tanh"):
            sys.modules.pop(name, None)
