"""NMPC (CasADi): LQR near the equilibrium, exact bounds, failures as data."""

import numpy as np
import pytest

pytest.importorskip("casadi")

import control  # noqa: E402

from bench import config as cfg_mod  # noqa: E402
from bench.controllers import InputBounds, Nmpc, NmpcParams  # noqa: E402
from bench.experiments import run_sweep  # noqa: E402
from bench.plants import FlexJoint, TwoLink  # noqa: E402
from bench.plants.base import jacobians  # noqa: E402
from bench.simulate import simulate  # noqa: E402


def _first_rate(plant, x_e, u_e, r, horizon, intervals, Q):
    c = Nmpc(NmpcParams(horizon=horizon, intervals=intervals, Q=Q, R=1.0, tol=1e-10))
    h = horizon / intervals
    c.reset(plant, h, InputBounds.none(plant.n_u))
    c.u = np.asarray(u_e, float).copy()
    res = c.step(0.0, x_e, r)
    assert res.qp_converged
    return (res.u - u_e) / h


def test_nmpc_with_a_long_horizon_tends_to_lqr_on_the_jacobian():
    # a 0.01 rad step from the joint's equilibrium: the NMPC's first input rate against
    # u' = -K chi of the LQR of the same cost on the Jacobian's augmented model; the
    # rectangle rule makes the difference first order in the interval h
    p = FlexJoint()
    x_e, u_e = p.equilibrium([0.6])
    A, B, C = jacobians(p, x_e, u_e)
    Ag = np.block([[A, np.zeros((4, 1))], [C, np.zeros((1, 1))]])
    Bg = np.vstack([B, np.zeros((1, 1))])
    K, _, _ = control.lqr(Ag, Bg, np.eye(5), np.eye(1))
    r = np.array([0.61])
    chi0 = np.concatenate([np.zeros(4), np.asarray(p.output(x_e)) - r])
    lqr = -K @ chi0
    coarse = _first_rate(p, x_e, u_e, r, 20.0, 400, 1.0)
    fine = _first_rate(p, x_e, u_e, r, 20.0, 800, 1.0)
    e_coarse, e_fine = (np.abs(v - lqr).max() / np.abs(lqr).max() for v in (coarse, fine))
    assert e_fine < 0.05
    assert 1.5 < e_coarse / e_fine < 3.0  # first order: halving h halves the difference


@pytest.mark.parametrize("solver", ["ipopt", "sqp-qrqp"])
def test_nmpc_stays_within_the_arms_bounds_and_tracks(solver):
    b = InputBounds((-0.3, -0.1), (0.3, 0.1))  # configs/twolink_binding.toml's tighter level
    tr = simulate(TwoLink(), Nmpc(NmpcParams(Q=150.0, R=1.0, solver=solver)), b, [0.5, 0.5],
                  0.01, 4.0, 0.01, "v")
    assert tr.status == "ok" and not tr.qp_failed.any()
    assert np.all(tr.u_raw <= np.array(b.u_max) + 1e-8)
    assert np.all(tr.u_raw >= np.array(b.u_min) - 1e-8)
    assert np.isclose(np.abs(tr.u).max(axis=0), [0.3, 0.1], atol=1e-6).any()  # a bound binds
    assert np.abs(tr.y[-1] - 0.5).max() < 0.25


def test_an_nmpc_solver_failure_is_recorded_and_the_sweep_goes_on(tmp_path):
    # one IPOPT iteration per sample cannot converge: every sample is a failure, handled
    # by the fallback (the previous plan's next input), and the other runs go on
    path = tmp_path / "c.toml"
    path.write_text(f"""
[experiment]
name = "nmpc_fail"
dt = 0.01
t_final = 0.3
output = "{(tmp_path / 'o').as_posix()}"
timeseries = false
plots = false
[plant]
name = "flexjoint"
[reference]
y = 0.6
[[controller]]
name = "nmpc"
label = "capped"
max_iter = 1
[[controller]]
name = "nmpc"
intervals = 10
[constraints]
levels = [4.5]
""")
    results, _ = run_sweep(cfg_mod.load(path), jobs=1)
    by = {r.spec.controller.label: r for r in results}
    assert by["capped"].status.startswith("degraded: 30 QP failures of 30 samples")
    assert by["capped"].rows[0]["qp_failures"] == 30
    assert by["nmpc"].rows[0]["qp_failures"] == 0
    assert np.all(np.abs(by["capped"].trajectory.u) <= 4.5)


def test_the_beyond_table_prices_each_controller_against_mpc_fl(tmp_path):
    from bench.studies.beyond import beyond_table
    from tests.conftest import CONFIGS

    text = (CONFIGS / "beyond_twolink.toml").read_text().replace(
        "t_final = 10.0", "t_final = 0.3").replace(
        'output = "results/beyond_twolink"', f'output = "{(tmp_path / "o").as_posix()}"')
    path = tmp_path / "beyond_twolink.toml"
    path.write_text(text)
    cfg = cfg_mod.load(path)
    run_sweep(cfg, jobs=1)
    import pandas as pd

    df = pd.read_csv(tmp_path / "o" / "metrics.csv")
    t = beyond_table({"beyond_twolink": df})
    assert set(t.case) == {"C", "D"} and len(t) == len(df)
    assert set(t.controller) == {"mpc_fl", "mpc_jl", "nmpc", "nmpc[sqp-qrqp]"}
    for (case, out), d in t.groupby(["case", "output"]):
        ref = d[d.controller == "mpc_fl"]["median [µs]"].iloc[0]
        np.testing.assert_allclose(d["x MPC-FL"], d["median [µs]"] / ref)
        assert (d["p90 [µs]"] >= d["median [µs]"]).all()


class _Refuses:
    """Stands in for the NLP solver: every call fails."""

    def __call__(self, **args):
        raise RuntimeError("solver down")

    def stats(self):
        return {"success": False}


def test_after_a_failure_nmpc_applies_the_last_plans_input_for_the_present_time():
    p = FlexJoint()
    c = Nmpc(NmpcParams(horizon=0.5, intervals=10))  # h = 0.05 s, dt = 0.01 s
    b = InputBounds((-4.5,), (4.5,))
    c.reset(p, 0.01, b)
    x, r = np.array(p.initial_state(), float), np.array([0.6])
    for _ in range(3):
        assert c.step(0.0, x, r).qp_converged
    nX = p.n_x * 11
    plan_u = c._plan[0][nX:].copy()  # U_0 .. U_9
    c.solver = _Refuses()
    for m in range(1, 13):  # m samples after the last good plan: interval floor(m dt / h)
        res = c.step(0.0, x, r)  # the loop counts each in qp_failures (the capped-solver test)
        assert res.qp_failed and not res.qp_converged
        assert res.u[0] == pytest.approx(plan_u[min(m // 5, 9)], abs=1e-15)


@pytest.mark.parametrize("plant", [FlexJoint(), TwoLink(),
                                   TwoLink(TwoLink.Params(coriolis="textbook"))])
def test_symbolic_dynamics_are_the_float_dynamics(plant):
    import casadi as ca

    xs, us = ca.SX.sym("x", plant.n_x), ca.SX.sym("u", plant.n_u)
    f = ca.Function("f", [xs, us], [plant.symbolic_dynamics(xs, us)])
    rng = np.random.default_rng(3)
    for _ in range(50):
        x, u = rng.normal(size=plant.n_x) * 2, rng.normal(size=plant.n_u) * 3
        np.testing.assert_allclose(np.asarray(f(x, u)).ravel(), plant.dynamics(0.0, x, u),
                                   rtol=1e-13, atol=1e-13)
