"""Every QP back end through one adapter, in closed loop, and recorded."""

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from bench.cli import app
from bench.controllers import InputBounds, MpcFl, MpcFlParams
from bench.metrics import output_metrics
from bench.plants import TwoLink
from bench.qp import QP_BACKENDS, installed, setup
from bench.simulate import simulate
from bench.studies.solvers import SETTINGS
from tests.conftest import CONFIGS, active_set_reference, random_qp

BACKENDS = installed()
runner = CliRunner()


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("precondition", [False, True])
def test_adapter_solves_random_qps(backend, precondition):
    rng = np.random.default_rng(5)
    for _ in range(5):
        P, q, G, h = random_qp(rng, 5, 4, "some")
        x_ref, lam_ref = active_set_reference(P, q, G, h)
        R = np.linalg.cholesky(P).T if precondition else None
        res = setup(backend, P, G, R, **SETTINGS.get(backend, lambda e: {})(1e-10)).solve(q, h)
        assert res.converged, res.status
        np.testing.assert_allclose(res.x, x_ref, atol=1e-6)
        np.testing.assert_allclose(res.lam, lam_ref, atol=1e-5)


def test_registry_has_hildreth_and_every_installed_solver():
    assert set(QP_BACKENDS) == {"hildreth", *BACKENDS}


def _arm_run(qp, options):
    # tight coupled bounds so that the QP's rows bind on both joints
    b = InputBounds((-0.3, -0.1), (0.3, 0.1))
    ctrl = MpcFl(MpcFlParams(p=0.9, N=7, Tp=15.0, Q=150.0), qp=qp, qp_options=options)
    return simulate(TwoLink(), ctrl, b, [0.5, 0.5], 0.01, 8.0, 0.0025, "v")


@pytest.fixture(scope="module")
def hildreth_run():
    return _arm_run("hildreth", {"max_iter": 20000, "tol": 1e-14})


#: Active-set solutions (exact once the active set is found) agree to 1e-6; the interior-point
#: back ends stop a hair inside an active bound: with |q| up to 1e5 in the factor's
#: coordinates their absolute tolerance is a loose relative one (docs/solvers.md).
AGREEMENT = {"daqp": 1e-6, "quadprog": 1e-6, "osqp": 1e-6, "proxqp": 1e-3, "clarabel": 1e-3,
             "piqp": 1e-3}


@pytest.mark.parametrize("backend", BACKENDS)
def test_closed_loop_agrees_with_hildreth(hildreth_run, backend):
    ref = hildreth_run
    opts = SETTINGS.get(backend, lambda e: {})(1e-9)
    if backend == "osqp":
        opts["polishing"] = True  # OSQP reaches 1e-9 by polishing on the active set
    tr = _arm_run(backend, opts)
    assert tr.status == "ok"
    assert tr.qp_converged.mean() > 0.95
    np.testing.assert_allclose(tr.u_cmd, ref.u_cmd, atol=AGREEMENT.get(backend, 1e-3))
    assert (np.abs(tr.u_cmd) <= [0.3 + 1e-9, 0.1 + 1e-9]).all()
    for j in range(2):
        a = output_metrics(tr.t, tr.y[:, j], 0.5, tr.u_lo[:, j], tr.u_hi[:, j],
                           tr.bound_share[:, j], tr.compute_s)
        b = output_metrics(ref.t, ref.y[:, j], 0.5, ref.u_lo[:, j], ref.u_hi[:, j],
                           ref.bound_share[:, j], ref.compute_s)
        tol = 1e-6 if AGREEMENT.get(backend, 1e-3) <= 1e-6 else 1e-2
        for k in ("rise_time_s", "settling_time_s", "overshoot", "u_min", "u_max", "rmse"):
            assert a[k] == pytest.approx(b[k], abs=tol), (backend, j, k)


def test_run_with_qp_override_and_recording(tmp_path):
    text = (CONFIGS / "flexjoint_caseB.toml").read_text()
    text = text.replace('output = "results/flexjoint_caseB"',
                        f'output = "{(tmp_path / "o").as_posix()}"')
    text = text.replace("t_final = 100.0", "t_final = 2.0").replace("timeseries = true", "")
    path = tmp_path / "c.toml"
    path.write_text(text)
    backend = BACKENDS[0]
    res = runner.invoke(app, ["run", str(path), "-q", "--qp", backend, "--record-qp"])
    assert res.exit_code == 0, res.output
    df = pd.read_csv(tmp_path / "o" / "metrics.csv")
    mpc = df.controller.isin(["mpc_fl", "mpc_tsf"])
    assert (df.qp[mpc] == backend).all() and df.qp[~mpc].isna().all()  # LQT-FL, SDRE: no QP
    files = sorted((tmp_path / "o" / "qp").glob("*.npz"))
    assert {f.stem.split("__")[0] for f in files} == {"mpc_fl", "mpc_tsf"}
    data = np.load(files[0])
    n = len(data["q"])
    assert n == 200 and data["G"].shape == (n, 2, 5) and set(data["family"]) == {"siso_box"}
    assert data["n_active"].max() >= 1 and data["Omega"].shape[1:] == (5, 5)


def test_unknown_backend_lists_the_installed_ones(tmp_path):
    text = (CONFIGS / "flexjoint_caseA.toml").read_text().replace(
        'backend = "hildreth"', 'backend = "gurobi"')
    path = tmp_path / "c.toml"
    path.write_text(text)
    res = runner.invoke(app, ["run", str(path)])
    assert res.exit_code == 2 and "qp.backend" in res.stderr
    for name in ["hildreth", *BACKENDS]:
        assert name in res.stderr
    assert "installed" in res.stderr
