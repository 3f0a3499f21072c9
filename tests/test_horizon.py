"""MPC-FL's input bounds along the horizon (issue 17, item 2; bench.controllers.horizon):
the predicted ``z`` and ``v`` against an ODE solver, the linearized rows against the exact
input, the inverse of the Brunovsky coordinates, one QP against a second solver, the
engines against each other, and what Case B then does."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.integrate as si
from typer.testing import CliRunner

from bench import engine
from bench.cli import app
from bench.controllers import horizon
from bench.controllers.base import InputBounds
from bench.controllers.mpc_fl import MpcFl, MpcFlParams
from bench.plants import FlexJoint, TwoLink
from bench.plants.twolink import TwoLinkParams
from tests.conftest import ROOT, assert_one_line, case_b_with

QP = {"max_iter": 38, "tol": 1e-10}


def _joint(P=3, s=0.5, **kw):
    ctrl = MpcFl(MpcFlParams(constraint_points=P, constraint_spacing=s, **kw), qp_options=QP)
    ctrl.reset(FlexJoint(), 0.01, InputBounds((-4.5,), (4.5,)))
    return ctrl


@pytest.mark.parametrize("plant", [FlexJoint(), TwoLink()])
def test_the_inverse_of_the_brunovsky_coordinates_is_one(plant):
    rng = np.random.default_rng(1)
    for _ in range(50):
        x = rng.uniform(-2, 2, plant.n_x)
        np.testing.assert_allclose(plant.fl_state(plant.fl_state_inverse(plant.fl_state(x))),
                                   plant.fl_state(x), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(plant.fl_state_inverse(plant.fl_state(x)), x, rtol=1e-10,
                                   atol=1e-10)


def test_the_predicted_z_and_v_are_the_models_as_an_ode_solver_integrates_it():
    """``z(tau_j)`` and ``v(tau_j)`` from the matrices made once per run, against
    ``z' = A z + B v``, ``v' = L(tau)^T eta`` integrated from ``v(t_i) = v_prev + dt L0^T eta``."""
    ctrl = _joint(P=4, s=0.7)
    Z, E, V, F = ctrl._horizon
    rng = np.random.default_rng(2)
    z0, v_prev, eta = rng.normal(size=4), rng.normal(size=1), rng.normal(size=5)
    Al, L0 = ctrl.mpc.build.Al, ctrl.mpc.build.L0
    A, B = np.diag(np.ones(3), 1), np.array([[0.0], [0], [0], [1]])

    def f(t, s):
        z, v, xi = s[:4], s[4:5], s[5:]
        return np.concatenate((A @ z + B @ v, L0.T @ xi, Al.T @ xi))

    s0 = np.concatenate((z0, v_prev + 0.01 * L0.T @ eta, eta))
    sol = si.solve_ivp(f, (0, 2.1), s0, t_eval=[0.7, 1.4, 2.1], rtol=1e-12, atol=1e-12)
    w = np.concatenate((z0, v_prev))
    for j in range(3):
        np.testing.assert_allclose(Z[j] @ w + E[j] @ eta, sol.y[:4, j], rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(V[j] @ w + F[j] @ eta, sol.y[4:5, j], rtol=1e-8, atol=1e-9)


@pytest.mark.parametrize("plant", [FlexJoint(), TwoLink(),
                                   TwoLink(TwoLinkParams(coriolis="textbook"))])
def test_the_plants_input_jacobian_is_its_derivative(plant):
    """``fl_input_jacobian`` (written by hand) against central differences of ``u(z, v) =
    fl_input(fl_state_inverse(z), v)``; the generic forward differences (a plant without
    one) agree with it too."""
    rng = np.random.default_rng(3)

    def u_of(z, v):
        return np.array(plant.fl_input(plant.fl_state_inverse(list(z)), list(v)))

    class Bare:  # the plant without its Jacobian: the generic path
        def __getattr__(self, name):
            if name == "fl_input_jacobian":
                raise AttributeError(name)
            return getattr(plant, name)

    for _ in range(20):
        z, v = rng.uniform(-1.5, 1.5, plant.n_x), rng.uniform(-5, 5, plant.n_u)
        D = plant.fl_input_jacobian(z, v)
        num = np.empty_like(D)
        for k in range(len(z)):
            e = np.zeros(len(z))
            e[k] = 1e-6
            num[:, k] = (u_of(z + e, v) - u_of(z - e, v)) / 2e-6
        np.testing.assert_allclose(D, num, rtol=1e-6, atol=1e-6 * max(1, np.abs(num).max()))
        u, D_fd, beta = horizon.input_jacobian(Bare(), z, v)
        np.testing.assert_allclose(u, u_of(z, v), rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(D_fd, D, rtol=1e-5, atol=1e-5 * max(1, np.abs(D).max()))
        np.testing.assert_array_equal(horizon.input_jacobian(plant, z, v)[1], D)


@pytest.mark.parametrize("plant, lo, hi", [(FlexJoint(), (-4.5,), (4.5,)),
                                           (TwoLink(), (-0.3, -0.1), (0.3, 0.1))])
def test_each_points_row_is_the_exact_input_at_the_previous_optimum(plant, lo, hi):
    """At ``eta = eta_bar`` the linearized rows give the input the plant's law gives at the
    predicted state; elsewhere they differ by second order in ``eta - eta_bar``."""
    n_in = plant.n_u
    ctrl = MpcFl(MpcFlParams(p=0.9, N=5, Tp=15.0, constraint_points=3, constraint_spacing=0.5),
                 qp_options=QP)
    ctrl.reset(plant, 0.01, InputBounds(lo, hi))
    rng = np.random.default_rng(4)
    x = rng.uniform(-0.5, 0.5, plant.n_x)
    ctrl.v = rng.uniform(-1, 1, n_in)
    ctrl._eta = rng.normal(scale=0.1, size=ctrl.mpc.build.n_eta)
    z0 = np.array(plant.fl_state(x))
    alpha, beta = plant.linearizing_law(x)
    G, h = horizon.rows(ctrl, z0, *ctrl.coupled_rows(alpha, beta))
    Z, E, V, F = ctrl._horizon
    S, b = ctrl._row_select, ctrl._row_bound
    w = np.concatenate((z0, ctrl.v))
    rows0 = S.shape[0]

    def exact(eta, j):  # S u(z_j, v_j) - b at the predicted point: <= 0 is within the bounds
        xj = plant.fl_state_inverse((Z[j] @ w + E[j] @ eta).tolist())
        return S @ np.array(plant.fl_input(xj, (V[j] @ w + F[j] @ eta).tolist())) - b

    for scale in (0.0, 1e-3, 1e-2):
        eta = ctrl._eta + scale * rng.normal(size=ctrl._eta.shape)
        for j in range(2):
            sl = slice(rows0 * (j + 1), rows0 * (j + 2))
            lin = G[sl] @ eta - h[sl]
            err = np.abs(lin - exact(eta, j)).max()
            assert err <= 1e-6 + 1e3 * scale**2, (scale, j, err)


def test_the_qps_with_the_points_rows_are_the_second_solvers():
    """Case B at +-4.5, target on the bound, 3 points, the first 20 s on the loop over the
    objects' methods with every QP recorded: each one whose rows act, Hildreth's solution is
    the exact one (its active sets enumerated, as ``bench solvers`` takes its reference) to
    1e-6 relative."""
    from scipy.linalg.lapack import dtrtri

    from bench.experiments.runs import _Recording
    from bench.studies.solvers import _reference

    ctrl = _Recording(MpcFl(MpcFlParams(target="reachable", target_margin=0.0,
                                        constraint_points=3), qp_options=QP))
    engine.run(FlexJoint(), ctrl, InputBounds((-4.5,), (4.5,)), [0.6], 0.01, 20.0, 0.0025,
               "v", switch_step=0.000625)
    acting = [r for r in ctrl.qps if r["family"] == "siso_points" and r["n_active"]
              and r["converged"]]
    assert len(acting) > 100 and {r["G"].shape[0] for r in acting} == {6}
    for r in acting[:: len(acting) // 40]:
        Rinv = dtrtri(r["R11"], lower=0)[0]
        x = Rinv @ _reference(Rinv.T @ r["q"], r["G"] @ Rinv, r["h"])
        np.testing.assert_allclose(r["x"], x, rtol=1e-6, atol=1e-6 * np.abs(x).max())


def test_case_b_at_4_5_on_the_bound_without_swinging_over_and_the_engines_agree():
    """100 s at +-4.5 with the target on the bound (margin 0) and 3 points: |q1| < pi/2 all
    along, it ends at asin(4.5 / MgL), the input never leaves the bounds, and its RMSE is
    below the first-sample-only run's (0.2022 against 0.2378 when written). The Python
    engine (the kernel interpreted) and the loop over the objects' methods (Hildreth in
    Python) give the compiled run's first 5 s."""
    plant, bounds = FlexJoint(), InputBounds((-4.5,), (4.5,))

    def run(P, t_final=100.0, kind="auto", **qp):
        ctrl = MpcFl(MpcFlParams(target="reachable", target_margin=0.0, constraint_points=P,
                                 constraint_spacing=0.5), qp_options={**QP, **qp})
        return engine.run(plant, ctrl, bounds, [0.6], 0.01, t_final, 0.0025, "v",
                          switch_step=0.000625, engine=kind)

    full, first = run(3), run(1)
    y = full.y[:, 0]
    assert np.abs(y).max() < math.pi / 2 and np.abs(full.u).max() <= 4.5 + 1e-9
    assert abs(y[-1] - math.asin(4.5 / 9.81)) < 1e-3
    rmse = lambda tr: float(np.sqrt(np.mean((tr.y[:, 0] - 0.6) ** 2)))  # noqa: E731
    assert rmse(full) < rmse(first) - 0.02
    assert full.engine == "compiled"
    for kind, qp in (("python", {}), ("python", {"impl": "python"})):
        short = run(3, 5.0, kind, **qp)
        assert short.engine == ("python" if not qp else "python-objects")
        np.testing.assert_allclose(short.y, full.y[: len(short.y)], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("g, bound", [(1.0, 1.9), (9.81, math.inf)])
def test_where_the_bounds_hold_the_reference_the_options_are_the_paper_controller(g, bound):
    """The g = 1 variant of Case B at +-1.9, and Case A (no bounds), hold the reference: with
    the target on the bound and 3 points the run is the paper's MPC-FL's to 1e-9 (the target
    is the reference, and no point's row acts)."""
    from bench.plants.flexjoint import FlexJointParams

    plant, bounds = FlexJoint(FlexJointParams(g=g)), InputBounds((-bound,), (bound,))
    opts = {"target": "reachable", "target_margin": 0.0, "constraint_points": 3}
    runs = [engine.run(plant, MpcFl(MpcFlParams(**kw), qp_options=QP), bounds, [0.6], 0.01,
                       100.0, 0.0025, "v", switch_step=0.000625) for kw in ({}, opts)]
    np.testing.assert_allclose(runs[1].y, runs[0].y, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(runs[1].u, runs[0].u, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("line, word", [
    ("constraint_points = 0", "controller[0].constraint_points: expected a number of points"),
    ("constraint_points = 2.5", "controller[0].constraint_points: expected an integer"),
    ("constraint_spacing = -1.0", "controller[0].constraint_spacing: expected a positive"),
])
def test_bad_points_are_one_line(tmp_path, line, word):
    assert_one_line(case_b_with(tmp_path, line), tmp_path, word)


def test_points_for_mpc_jl_are_refused():
    with pytest.raises(ValueError) as e:
        from bench.controllers.mpc_jl import MpcJlParams

        MpcJlParams(constraint_points=3)
    assert e.value.args[0] == "constraint_points"


def test_recorded_qps_of_a_run_with_fallbacks_keep_both_kinds(tmp_path):
    """A fallback sample solves two QPs (the points' rows, then the first sample's alone) and
    records both: ``write_qps`` pads the shorter with rows ``0 <= inf`` and says each QP's
    row count (the arm at its tighter binding level had 32 fallbacks; ``metrics.csv`` was lost
    to a traceback when the G matrices of both kinds were stacked)."""
    text = (ROOT / "configs" / "reachable_twolink.toml").read_text()
    text = text[:text.index('[[controller]]\nname = "mpc_jl"')] + text[text.index(
        "[constraints]"):]
    text = text.replace('output = "results/reachable_twolink"',
                        f'output = "{(tmp_path / "o").as_posix()}"').replace(
        "levels = [{ pm = [0.6, 0.2] }, { pm = [0.3, 0.1] }]", "levels = [{ pm = [0.3, 0.1] }]")
    path = tmp_path / "arm.toml"
    path.write_text(text)
    res = CliRunner().invoke(app, ["run", str(path), "-q", "--record-qp", "--jobs", "1"])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "o" / "metrics.csv").exists()
    [f] = sorted((tmp_path / "o" / "qp").glob("mpc_fl[[]points[]]*.npz"))
    with np.load(f) as z:
        rows, G, h, lam = z["rows"], z["G"], z["h"], z["lam"]
        assert set(rows) == {4, 12} and G.shape[1] == 12
        short = rows == 4
        assert set(z["family"][short]) == {"mimo_coupled"}
        assert set(z["family"][~short]) == {"mimo_points"}
        assert np.isinf(h[short][:, 4:]).all() and not G[short][:, 4:].any()
        assert not lam[short][:, 4:].any() and np.isfinite(h[~short]).all()


def test_points_beyond_the_horizon_and_unused_settings(tmp_path):
    """Points past ``Tp`` are refused in one line (1e300 s apart made the prediction NaN);
    a spacing without points, or a margin without a reachable target, is a warning."""
    base = (ROOT / "configs" / "flexjoint_caseB.toml").read_text().replace(
        'output = "results/flexjoint_caseB"', f'output = "{(tmp_path / "o").as_posix()}"')
    path = tmp_path / "c.toml"
    path.write_text(base.replace('R = 1.0             # r = 1',
                                 'R = 1.0\nconstraint_points = 3\nconstraint_spacing = 60.0', 1))
    res = CliRunner().invoke(app, ["run", str(path), "-q"])
    assert res.exit_code == 2 and len(res.stderr.strip().splitlines()) == 1
    assert "controller[0].constraint_spacing: expected points within the prediction " \
           "horizon" in res.stderr and not (tmp_path / "o").exists()
    from bench import config

    path.write_text(base.replace('R = 1.0             # r = 1',
                                 'R = 1.0\nconstraint_spacing = 0.2\ntarget_margin = 0.1', 1))
    said = [w for w in config.load(path).warnings if "unused" in w]
    assert len(said) == 2 and "controller[0].target_margin" in said[0]
    assert "controller[0].constraint_spacing" in said[1]
