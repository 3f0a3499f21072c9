"""Numbers a user can trust: what --qp keeps, inaccurate QP solves, and the run statuses."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from bench import config as cfg_mod
from bench import experiments
from bench.cli import app
from bench.experiments import runs
from bench.qp import setup
from bench.qp.hildreth import HildrethWorkspace
from bench.qp.problem import GAP_TOL, KKT_TOL, is_inaccurate, kkt_residuals
from tests.conftest import CONFIGS

# The reported case: Case B's MPC-FL at the joint's ±4.5 level over 1 s.
JOINT = """
[experiment]
name = "j"
dt = 0.01
t_final = {t_final}
max_step = 0.0025
switch_step = 0.000625
output = "{out}"
timeseries = false
plots = false
[plant]
name = "flexjoint"
params = {{ I = 1.0, J = 1.0, M = 1.0, L = 1.0, K = 100.0, g = 9.81 }}
[reference]
y = 0.6
[qp]
{qp}
[[controller]]
name = "mpc_fl"
p = 0.5
N = 5
Tp = 100.0
Q = 1.0
R = 1.0
[constraints]
levels = [{level}]
"""


def _joint(tmp_path, qp: str, level: str = "4.5", t_final: float = 1.0, name: str = "j.toml"):
    path = tmp_path / name
    path.write_text(JOINT.format(t_final=t_final, out=(tmp_path / "o").as_posix(), qp=qp,
                                 level=level))
    return path


def _run(path, qp_override=None, record_qp=False):
    cfg = cfg_mod.load(path, qp_override=qp_override)
    (c, spec), = experiments.plan_runs(cfg)
    return cfg, experiments.run_one(c, spec, record_qp)


# --- item 1: --qp keeps the options that apply ---------------------------------------------
def test_qp_osqp_keeps_the_configs_osqp_options_and_matches_hildreth(tmp_path):
    # Before: --qp osqp dropped eps_abs/eps_rel; OSQP at its defaults gave u_max 4.96e-4
    # where Hildreth gives 7.90e-3 (16 times less), status ok.
    tight = _joint(tmp_path, 'backend = "osqp"\noptions = { eps_abs = 1e-10, eps_rel = 1e-10 }')
    cfg = cfg_mod.load(tight, qp_override="osqp")
    assert cfg.controllers[0].qp_options == {"eps_abs": 1e-10, "eps_rel": 1e-10}
    assert not [w for w in cfg.warnings if "--qp" in w]  # its own options: nothing dropped
    _, osqp = _run(tight, "osqp")
    _, hild = _run(tight, "hildreth")
    # the closed loops differ by what OSQP's 4000 iterations leave (0.6 % here); the
    # defaults' answer is 94 % off
    assert osqp.rows[0]["u_max"] == pytest.approx(hild.rows[0]["u_max"], rel=0.02)
    assert osqp.rows[0]["qp_inaccurate"] == 0


def test_qp_hildreth_keeps_max_iter(tmp_path):
    path = _joint(tmp_path, 'backend = "hildreth"\noptions = { max_iter = 3, tol = 1e-9 }')
    cfg = cfg_mod.load(path, qp_override="hildreth")
    assert cfg.controllers[0].qp_options == {"max_iter": 3, "tol": 1e-9}


def test_qp_from_another_back_end_drops_its_options_and_says_so(tmp_path):
    path = _joint(tmp_path, 'backend = "hildreth"\noptions = { max_iter = 3, tol = 1e-9 }')
    cfg = cfg_mod.load(path, qp_override="osqp")
    # OSQP has a max_iter of its own, but it counts ADMM iterations, not Hildreth's sweeps:
    # Hildreth's options never go to another back end
    assert cfg.controllers[0].qp == "osqp" and cfg.controllers[0].qp_options == {}
    said = [w for w in cfg.warnings if "--qp" in w]
    assert said == [f"{path}: qp.options: --qp osqp drops max_iter, tol (written for "
                    "hildreth; osqp runs with its own defaults)"]
    res = CliRunner().invoke(app, ["run", str(path), "--qp", "daqp", "-q", "--jobs", "1"])
    assert res.exit_code == 0, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("warning: ")]
    assert f"warning: {path}: qp.options: --qp daqp drops max_iter, tol (written for " \
           "hildreth; daqp runs with its own defaults)" in lines


def test_a_controllers_own_back_end_does_not_take_the_shared_options(tmp_path):
    path = _joint(tmp_path, 'backend = "hildreth"\noptions = { max_iter = 3 }')
    path.write_text(path.read_text().replace('name = "mpc_fl"\n', 'name = "mpc_fl"\nqp = "osqp"'
                                             '\nqp_options = { eps_abs = 1e-9 }\n', 1))
    cfg = cfg_mod.load(path, qp_override="osqp")
    assert cfg.controllers[0].qp_options == {"eps_abs": 1e-9}  # as without --qp


# --- item 1: inaccurate solves -------------------------------------------------------------
def test_osqp_at_its_defaults_is_counted_inaccurate_and_is_wrong(tmp_path):
    # With OSQP's default tolerances every one of the 100 QPs (none with an active row) is
    # "solved", and each misses the QP's stationarity test (relative residual 2.8e-6 against
    # 1e-11 for an exact answer): the solutions are far from Hildreth's on the same QPs.
    path = _joint(tmp_path, 'backend = "osqp"')
    _, res = _run(path, record_qp=True)
    row = res.rows[0]
    assert row["qp_inaccurate"] == 100 and row["qp_max_iter_hits"] == 0
    assert res.status.startswith("degraded: 100 inaccurate solves of 100 samples")
    assert row["status"].startswith("degraded: 100 inaccurate solves")
    errors = []
    for d in res.qps:
        ref = HildrethWorkspace(d["Omega"], d["G"], d["R11"], impl="python").solve(d["q"],
                                                                                   d["h"])
        errors.append(np.abs(d["x"] - ref.x).max() / np.abs(ref.x).max())
    # every answer after t = 0 is more than 50 % off; the first is close (1.5e-7) but misses
    # the test all the same (a residual this size cannot vouch for it, cond(Omega) = 2.5e11)
    assert min(errors[1:]) > 0.5 and errors[0] > 1e-8


def test_kkt_residuals_against_the_closed_form():
    # min 1/2 |x|^2 - x1 s.t. x1 <= 0.25: x* = (0.25, 0), lam* = 0.75
    P, q = np.eye(2), np.array([-1.0, 0.0])
    G, h = np.array([[1.0, 0.0]]), np.array([0.25])
    exact = kkt_residuals(P, q, G, h, np.array([0.25, 0.0]), np.array([0.75]))
    assert max(exact.values()) < 1e-15 and not is_inaccurate(exact)
    off = kkt_residuals(P, q, G, h, np.array([0.25, 1e-6]), np.array([0.75]))
    assert off["stationarity"] == pytest.approx(1e-6) and is_inaccurate(off)
    infeasible = kkt_residuals(P, q, G, h, np.array([0.25 + 1e-6, 0.0]), np.array([0.75 - 1e-6]))
    assert infeasible["primal"] == pytest.approx(1e-6) and is_inaccurate(infeasible)
    slack = kkt_residuals(P, q, G, h, np.array([0.0, 0.0]), np.array([1.0]))  # lam > 0, s > 0
    assert slack["gap"] == pytest.approx(0.25) and is_inaccurate(slack)
    assert KKT_TOL < GAP_TOL < 1e-3


@pytest.mark.parametrize("impl", ["python", "auto"])
def test_a_converged_hildreth_that_has_not_arrived_is_inaccurate(impl):
    # a loose stopping test (tol = 0.5) "converges" after a sweep on two coupled active rows,
    # where the multipliers are still far from the solution: G x > h
    P = np.array([[1.0, 0.9], [0.9, 1.0]])
    q = np.array([-1.0, -1.0])
    G, h = np.eye(2), np.array([0.1, 0.1])
    loose = HildrethWorkspace(P, G, tol=0.5, impl=impl).solve(q, h)
    assert loose.converged and np.max(G @ loose.x - h) > 1e-3 and loose.inaccurate
    tight = HildrethWorkspace(P, G, max_iter=10_000, tol=1e-14, impl=impl).solve(q, h)
    assert tight.converged and not tight.inaccurate
    np.testing.assert_allclose(tight.x, [0.1, 0.1], atol=1e-12)  # both rows active


def test_a_qpsolvers_answer_is_checked_in_the_callers_coordinates():
    P = np.diag([1e6, 1.0])
    ws = setup("osqp", P, np.zeros((0, 2)), np.sqrt(P))
    good = ws.solve(np.array([-1e6, 1.0]), np.zeros(0))
    np.testing.assert_allclose(good.x, [1.0, -1.0], atol=1e-3)
    # the residuals are worked out when first asked for (after the step is timed), then kept
    assert "kkt" not in good.extras
    assert good.inaccurate == is_inaccurate(good.extras["kkt"])


# --- item 2: statuses ----------------------------------------------------------------------
OK_RUN = """
[experiment]
name = "ok"
dt = 0.01
t_final = 6.0
output = "{out}"
timeseries = false
plots = false
[plant]
name = "flexjoint"
params = {{ g = 1.0 }}
[reference]
y = 0.6
[[controller]]
name = "mpc_fl"
p = 2.0
N = 5
Tp = 5.0
Q = [1.0, 1.0, 1.0, 1.0, 1000.0]
R = 1.0
"""


def test_ok_is_a_run_that_settles_with_every_qp_solved(tmp_path):
    path = tmp_path / "ok.toml"
    path.write_text(OK_RUN.format(out=(tmp_path / "o").as_posix()))
    _, res = _run(path)
    row = res.rows[0]
    assert res.status == row["status"] == "ok"
    assert abs(row["y_final"] - 0.6) <= 0.02 * 0.6 and row["settling_time_s"] < 6.0


def test_a_run_that_cannot_hold_the_reference_is_not_tracking(tmp_path):
    # ±0.56 holds q1 = 0.6 only with 5.539 N m: it cannot end in the band
    path = _joint(tmp_path, 'backend = "hildreth"', level="0.56")
    _, res = _run(path)
    row = res.rows[0]
    assert abs(row["y_final"] - 0.6) > 0.02 * 0.6
    assert row["status"] == res.status
    assert res.status.startswith("not tracking: ") and "not within the 2% band" in res.status
    assert row["qp_failures"] == row["qp_max_iter_hits"] == row["qp_inaccurate"] == 0


def test_cap_hits_make_a_run_degraded_and_keep_its_not_tracking(tmp_path):
    path = _joint(tmp_path, 'backend = "hildreth"\noptions = { max_iter = 1 }', level="0.56",
                  t_final=5.0)
    _, res = _run(path, record_qp=True)
    capped = sum(not d["converged"] for d in res.qps)  # the QPs as solved, kept by the recorder
    assert capped > 0 and res.rows[0]["qp_max_iter_hits"] == capped
    assert res.status == (f"degraded: {capped} cap hit{'s' if capped > 1 else ''} of 500 "
                          "samples; not tracking: never reached 90% of the reference; not "
                          "within the 2% band at the end of the run")


def test_a_run_that_leaves_the_envelope_is_diverged_with_the_time(tmp_path):
    path = _joint(tmp_path, 'backend = "hildreth"', level='"none"')
    path.write_text(path.read_text().replace("plots = false", "plots = false\nstate_limit = 1e-4"))
    cfg, res = _run(path)
    x = res.trajectory.x
    k = int(np.argmax(np.abs(x).max(axis=1) >= 1e-4))  # the first sample beyond the envelope
    assert k == len(x) - 1 and res.status == f"diverged: at t = {k * cfg.dt:g} s"
    assert res.rows[0]["status"] == res.status


def test_a_run_that_raises_is_failed(tmp_path, monkeypatch):
    from bench import qp as qp_mod

    class Raises(HildrethWorkspace):
        def solve(self, q, h, x_unc=None):
            raise KeyError("no such row")

    monkeypatch.setitem(qp_mod.QP_BACKENDS, "raises", Raises)
    path = _joint(tmp_path, 'backend = "raises"', level="0.56")
    _, res = _run(path)
    assert res.status == "failed: KeyError: 'no such row'" == res.rows[0]["status"]


def test_the_status_words_are_written_once(tmp_path):
    counts = {"qp_failures": 1, "qp_max_iter_hits": 0, "qp_inaccurate": 2, "fallbacks": 3}
    assert experiments.status_of(counts, 10) == \
        "degraded: 1 QP failure, 2 inaccurate solves, 3 fallbacks of 10 samples"
    assert experiments.status_of({}, 10, ["no step: the output starts at the reference"]) == \
        "ok: no step: the output starts at the reference"
    assert experiments.status_of(counts, 10, (), "diverged", 0.25).startswith(
        "diverged: at t = 0.25 s; 1 QP failure")
    assert experiments.status_summary(["ok", "degraded: 1 cap hit of 2 samples", "ok",
                                       "not tracking: x"]) == "1 degraded, 1 not tracking, 2 ok"


# --- the metrics file and resume -----------------------------------------------------------
def test_metrics_csv_counts_inaccurate_solves_and_resume_reruns_an_older_run(tmp_path):
    path = _joint(tmp_path, 'backend = "osqp"', level="0.56")
    cfg = cfg_mod.load(path)
    experiments.run_sweep(cfg, jobs=1)
    df = pd.read_csv(tmp_path / "o" / "metrics.csv")
    cols = list(df.columns)
    assert cols.index("qp_inaccurate") == cols.index("qp_max_iter_hits") + 1
    assert df.qp_inaccurate.iloc[0] == 100
    fresh = df.status.iloc[0]
    # a run saved under older status rules ("ok" whatever its counts, no qp_inaccurate):
    # its status cannot be trusted, so it runs again and gets today's
    (saved,) = (tmp_path / "o" / "runs").glob("*.json")
    record = json.loads(saved.read_text())
    for row in record["rows"]:
        del row["qp_inaccurate"]
        row["status"] = "ok: not within the 2% band at the end of the run"
    record["status"] = "ok"
    del record["status_rules"]
    saved.write_text(json.dumps(record))
    results, _ = experiments.run_sweep(cfg, jobs=1, resume=True)
    assert not results[0].resumed
    df = pd.read_csv(tmp_path / "o" / "metrics.csv")
    assert df.status.iloc[0] == results[0].status == fresh
    assert fresh.startswith("degraded: 100 inaccurate solves of 100 samples")
    # saved under today's rules, it is read back as it is
    results, _ = experiments.run_sweep(cfg, jobs=1, resume=True)
    assert results[0].resumed and results[0].status == fresh


# --- the bound warning, and where statuses are shown ---------------------------------------
def test_case_b_warns_that_no_level_can_hold_the_reference():
    cfg = cfg_mod.load(CONFIGS / "flexjoint_caseB.toml")
    u_rest = 1.0 * 9.81 * 1.0 * math.sin(0.6)  # M g L sin(q1): the spring holds the link
    assert f"{u_rest:.4g}" == "5.539"
    assert list(cfg.warnings) == [
        f"{CONFIGS / 'flexjoint_caseB.toml'}: constraints.levels[{i}]: ±{a} cannot hold "
        f"reference.y = 0.6 at rest (needs u = 5.539)"
        for i, a in enumerate(["4.5", "1.9", "1.8", "0.59", "0.56"])]
    g1 = cfg_mod.load(CONFIGS / "flexjoint_caseB_variant_g1.toml")  # 0.5646 N m with g = 1
    assert [w.split(": ")[1] for w in g1.warnings] == ["constraints.levels[4]"]
    assert cfg_mod.load(CONFIGS / "twolink_caseD.toml").warnings == ()  # no gravity


def test_bench_run_prints_warnings_and_the_status_counts(tmp_path):
    from bench import config, experiments

    path = _joint(tmp_path, 'backend = "hildreth"', level="0.56", t_final=0.2)
    # its loop compiled first: run alone on a cold compile cache, bench run says how long
    # the compile took, on stderr too
    experiments.warm(experiments.plan_runs(config.load(path)))
    res = CliRunner().invoke(app, ["run", str(path), "-q", "--jobs", "1"])
    assert res.exit_code == 0
    assert res.stderr.splitlines() == [f"warning: {path}: constraints.levels[0]: ±0.56 cannot "
                                       "hold reference.y = 0.6 at rest (needs u = 5.539)"]
    assert "runs: 1 not tracking" in res.stdout and "not tracking:" in res.stdout


def test_the_comparison_tables_mark_runs_that_are_not_ok():
    from bench.studies import compare as cmp
    from bench.studies import tables

    ours = pd.DataFrame([{"controller": c, "constraint": "±0.56", "output": "q1",
                          "rise_time_s": 1.0, "settling_time_s": float("nan"),
                          "overshoot": 0.1, "u_min": -0.56, "u_max": 0.56, "rmse": 0.2,
                          "status": "ok" if c != "sdre" else
                          "degraded: 3 fallbacks of 10 samples; not tracking: x"}
                         for c in tables.CONTROLLERS])
    table, notes = tables.with_status(tables.comparison_table(4, ours, None), ours, None)
    t = table[table.constraint == "±0.56"]
    assert set(t[t.controller == "sdre"].status) == {"degraded"}
    assert set(t[t.controller != "sdre"].status) == {""}
    assert notes == ("Runs whose status is not `ok`:\n\n- sdre ±0.56: `degraded: 3 fallbacks "
                     "of 10 samples; not tracking: x`\n")
    res = {"x": cmp.CaseResult(None, ours, [])}
    assert cmp.status_counts(res) == "1 degraded, 3 ok"
    cut = ours.assign(status="not tracking: cut short")  # the Python engine's timing runs
    res[f"x{cmp.PYTHON_TIMING}"] = cmp.CaseResult(None, cut, [])
    assert cmp.status_counts(res) == "1 degraded, 3 ok"


def test_a_solvers_own_warnings_do_not_flood_stderr(tmp_path):
    # OSQP at its defaults says "solved inaccurate" as a warning at every sample; the run
    # records it (status, qp_inaccurate) and stderr carries only bench's own warning lines
    import subprocess
    import sys

    path = _joint(tmp_path, 'backend = "osqp"\noptions = { max_iter = 5, eps_abs = 1e-12, '
                  'eps_rel = 1e-12 }', t_final=0.3)
    res = subprocess.run([sys.executable, "-m", "bench.cli", "run", str(path), "-q",
                          "--jobs", "1"], capture_output=True, text=True, cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert all(ln.startswith("warning: ") for ln in res.stderr.splitlines()), res.stderr
    df = pd.read_csv(tmp_path / "o" / "metrics.csv")
    assert df.status[0].startswith("degraded: ")
    assert df.qp_max_iter_hits[0] + df.qp_inaccurate[0] > 0


def test_ctrl_c_caught_by_osqp_is_passed_on(monkeypatch):
    # OSQP catches SIGINT during a solve and returns "interrupted": the run went on with
    # that solve (counted as a failure) and Ctrl-C never stopped bench
    import types

    import qpsolvers

    from bench.qp.qpsolvers_backend import QpsolversWorkspace

    def interrupted(problem, solver, **kw):
        sol = qpsolvers.Solution(problem)
        sol.extras = {"info": types.SimpleNamespace(status="interrupted", iter=3)}
        sol.found = False
        return sol

    ws = QpsolversWorkspace(np.eye(2), np.ones((1, 2)), solver="osqp")
    assert ws.solve(np.array([1.0, 1.0]), np.array([1.0])).x is not None
    monkeypatch.setattr(qpsolvers, "solve_problem", interrupted)
    with pytest.raises(KeyboardInterrupt):
        ws.solve(np.array([1.0, 1.0]), np.array([1.0]))


_STATUS_CFG = """
[experiment]
name = "st"
dt = 0.01
t_final = {t_final}
output = "{out}"
timeseries = false
plots = false
[plant]
name = "flexjoint"
x0 = {x0}
[reference]
y = 0.6
[[controller]]
name = "lqt_fl"
[constraints]
levels = [{level}]
"""


def _status(tmp_path, **kw):
    path = tmp_path / "st.toml"
    path.write_text(_STATUS_CFG.format(out=(tmp_path / "o").as_posix(), **kw))
    return _run(path)[1].status


def test_a_run_that_starts_at_its_reference_and_leaves_it_is_not_ok(tmp_path):
    # "no step" made every such run ok, though the link ended 77 rad away
    st = _status(tmp_path, t_final=3.0, x0="[0.6, 8.0, 0.6, 0.0]", level='"none"')
    assert st.startswith("not tracking: ") and "not within the 2% band at the end" in st
    # at rest there: the spring carries M g L sin(0.6) = 5.539 N m, q2 = q1 + 5.539 / K
    rest = f"[0.6, 0.0, {0.6 + 9.81 * math.sin(0.6) / 100.0!r}, 0.0]"
    assert _status(tmp_path, t_final=3.0, x0=rest, level='"none"').startswith("ok: no step")


def test_a_level_that_cannot_hold_the_band_is_not_ok_however_long_the_output_stays(tmp_path):
    # a link at the top of its swing stayed in the band for 0.15 s of a 1.55 s run: ok
    st = _status(tmp_path, t_final=1.55, x0="[-0.6, 0.0, -0.6, 0.0]", level="0.01")
    # the band is 0.6 ± 0.024 rad: u = M g L sin(q1) from 9.81 sin(0.576) to 9.81 sin(0.624)
    low, high = 9.81 * math.sin(0.576), 9.81 * math.sin(0.624)
    assert st.startswith("not tracking: the bounds cannot hold the output at rest anywhere "
                         f"in the band (u = {low:.4g} to {high:.4g} needed)"), st


def test_an_output_without_a_step_is_not_a_tracking_failure_on_a_mimo_plant():
    # "theta1: no step: ..." was read as a tracking failure (the output's name before it)
    assert runs._is_tracking_reason("theta1: never reached 90% of the reference")
    assert not runs._is_tracking_reason("theta1: no step: the output starts at the "
                                               "reference")
    assert not runs._is_tracking_reason("no step: the output starts at the reference")


def test_resume_with_record_qp_reruns_the_runs_whose_qps_are_missing(tmp_path):
    # a folder written without --record-qp (or interrupted before the QP files, written at
    # the end): --resume --record-qp said every run was done and wrote no QP file
    cfg = cfg_mod.load(_joint(tmp_path, 'backend = "hildreth"', t_final=0.3))
    experiments.run_sweep(cfg, jobs=1)
    results, _ = experiments.run_sweep(cfg, jobs=1, resume=True, record_qp=True)
    assert not results[0].resumed
    assert len(list((tmp_path / "o" / "qp").glob("*.npz"))) == 1
    results, _ = experiments.run_sweep(cfg, jobs=1, resume=True, record_qp=True)
    assert results[0].resumed  # now it has them


def test_the_accuracy_check_is_left_out_of_the_timed_step():
    # the KKT check is a measurement: done inside the step it was timed as the controller's
    # work (MPC-FL's constrained step went from 14 to 35 us); the loop does it after timing
    from bench.controllers import MpcFl
    from bench.controllers.base import InputBounds
    from bench.plants import FlexJoint

    ctrl, plant = MpcFl(), FlexJoint()
    ctrl.reset(plant, 0.01, InputBounds((-0.56,), (0.56,)))
    # far from the reference the bound is active and Hildreth sweeps
    res = ctrl.step(0.0, np.array([-3.0, 0.0, -3.0, 0.0]), np.array([0.6]))
    assert res.qp_iterations > 1
    assert callable(res.qp_inaccurate)  # left for later, not done in the step
    assert res.inaccurate() in (True, False)
