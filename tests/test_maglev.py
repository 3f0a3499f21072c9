"""The third plant, magnetic levitation, added only through the symbolic and plugin route:
written once (bench/plants/maglev.py), found by its entry point, every applicable
controller run on it; checked against Khalil's model by hand, not against itself."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from bench import registry
from bench.cli import app
from tests.conftest import ROOT

COMPUTE = ("compute_time_s", "compute_per_step_us", "compute_p90_us", "compile_s")


def test_the_entry_point_finds_it_and_its_linearization_is_exact():
    Maglev = registry.get("plant", "maglev")  # by the entry point: not in bench's registry
    plant = Maglev()
    assert plant.relative_degrees == (3,)
    p = plant.params
    rng = np.random.default_rng(3)
    for _ in range(200):  # y''' = v under u = alpha + beta v, where the current is not 0
        x = rng.uniform([0.01, -0.5, 1.0], [0.09, 0.5, 10.0])
        v = rng.uniform(-50, 50)
        u = plant.fl_input(x, [v])
        xd = np.array(plant.dynamics(0, x, u))
        eps = 1e-7
        dz = (np.array(plant.fl_state(x + eps * xd)) - np.array(plant.fl_state(x - eps * xd)))
        np.testing.assert_allclose(dz / (2 * eps), [*plant.fl_state(x)[1:], v], rtol=1e-6,
                                   atol=1e-6)
    for r in (0.02, 0.05, 0.08):  # at rest: m g = L0 a i^2 / (2 (a + r)^2), u = R i
        x_e, u_e = plant.equilibrium([r])
        i_e = (p.a + r) * math.sqrt(2 * p.m * p.g / (p.L0 * p.a))
        np.testing.assert_allclose(x_e, [r, 0.0, i_e], atol=1e-9)
        np.testing.assert_allclose(u_e, [p.R * i_e], atol=1e-9)


def test_mpc_tsf_on_it_is_one_line_saying_what_is_missing(tmp_path):
    text = (ROOT / "configs" / "maglev_caseA.toml").read_text()
    text = text.replace('name = "nmpc"', 'name = "mpc_tsf"').replace(
        "horizon = 0.5\nintervals = 25\n", "").replace(
        'output = "results/maglev/caseA"', f'output = "{(tmp_path / "o").as_posix()}"')
    path = tmp_path / "tsf.toml"
    path.write_text(text)
    res = CliRunner().invoke(app, ["run", str(path)])
    assert res.exit_code == 2 and "Takagi-Sugeno" in res.stderr, res.output
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "o").exists()


@pytest.mark.parametrize("case", ["caseA", "caseB"])
def test_the_committed_cases_are_what_their_configs_give(tmp_path, case):
    """results/maglev/<case>/metrics.csv, run again (all five controllers, 2 s each)."""
    out = tmp_path / case
    res = CliRunner().invoke(app, ["run", str(ROOT / "configs" / f"maglev_{case}.toml"),
                                   "-q", "--jobs", "2", "--out", str(out), "--no-plots"])
    assert res.exit_code == 0, res.output
    fresh = pd.read_csv(out / "metrics.csv").drop(columns=list(COMPUTE))
    kept = pd.read_csv(ROOT / "results" / "maglev" / case / "metrics.csv").drop(
        columns=list(COMPUTE))
    pd.testing.assert_frame_equal(fresh.drop(columns=["timeseries"]),
                                  kept.drop(columns=["timeseries"]), rtol=1e-9, atol=1e-12)
    assert (fresh.status == "ok").all()
    if case == "caseB":  # the bound holds, MPC-FL by its QP on the v-bounds
        assert (fresh.u_min >= 5.0 - 1e-9).all() and (fresh.u_max <= 6.6 + 1e-9).all()


def test_mpc_jl_takes_the_derived_jacobians_not_central_differences():
    from bench.plants import base

    plant = registry.get("plant", "maglev")()
    x_e, u_e = plant.equilibrium([0.05])
    A, B, C = base.jacobians(plant, x_e, u_e)  # what MPC-JL linearizes with
    exact = plant.exact_jacobians(x_e, u_e)
    for got, want in zip((A, B, C), exact):
        np.testing.assert_array_equal(got, want)
    p = plant.params  # by hand: d(y'')/dy at rest = L0 a i^2 / (m (a + y)^3)
    i_e = x_e[2]
    assert math.isclose(A[1, 0], p.L0 * p.a * i_e**2 / (p.m * (p.a + 0.05) ** 3),
                        rel_tol=1e-12)
    assert math.isclose(A[1, 2], -p.L0 * p.a * i_e / (p.m * (p.a + 0.05) ** 2), rel_tol=1e-12)
    L = p.L1 + p.L0 / (1 + 0.05 / p.a)
    assert math.isclose(B[2, 0], 1 / L, rel_tol=1e-12) and B[:2].tolist() == [[0.0], [0.0]]


def test_a_reference_it_cannot_hold_is_refused_when_checked_not_run(tmp_path):
    """y = -a puts the ball in the magnet's core (the force's 1/(a + y)^2): no equilibrium,
    which SDRE and MPC-JL start from. One line at reference.y, before anything runs."""
    text = (ROOT / "configs" / "maglev_caseA.toml").read_text().replace(
        "y = 0.05", "y = -0.05").replace(
        'output = "results/maglev/caseA"', f'output = "{(tmp_path / "o").as_posix()}"')
    path = tmp_path / "core.toml"
    path.write_text(text)
    res = CliRunner().invoke(app, ["run", str(path), "-q"])
    assert res.exit_code == 2, res.output
    line = res.stderr.strip()
    assert line.startswith(f"{path}: reference.y: ") and "sdre needs" in line, line
    assert len(line.splitlines()) == 1 and not (tmp_path / "o").exists()
