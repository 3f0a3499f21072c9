"""The controllers' model apart from the truth (issue 15, item 1): the ``[model]`` table.

Each claim is checked against something computed apart: a model equal to the truth
against a run without one (bit for bit), a wrong model against the nominal run and
against the loop over the objects' methods, the first applied input against the
plant class's own ``linearizing_law`` evaluated by hand, bad input against the CLI.
The runs are a few seconds of simulated time on the flexible joint.

No test claims that MPC-FL's error integrator removes a constant mismatch: measured over
100 s from rest, a model 20 % off in K, M, I or J (5 % in K or M, 1 % in K) leaves the
joint spinning or diverging. The model's ``z = fl_state(x)`` is then biased (z3, z4 not
zero at the truth's equilibrium), so the loop has no rest point at the reference.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from typer.testing import CliRunner

from bench import config, engine, experiments
from bench.cli import app
from bench.kernels.base import NoCompiledForm
from bench.plants import PLANTS
from tests.conftest import assert_refused

runner = CliRunner()

TEXT = """
[experiment]
name = "model"
dt = 0.01
t_final = {t_final}
output = "{out}"
timeseries = false
plots = false

[plant]
name = "flexjoint"
x0 = {x0}
{model}
[reference]
y = 0.6

[[controller]]
name = "{controller}"
"""
#: The FL law's coefficients depend on the spring: b = K / (I J), a holds K^2 (q1 - q2).
OFF = "[model]\nparams = { K = 80.0 }\n"  # 20 % below the truth's 100
FIELDS = ("x", "y", "u_cmd", "u", "u_lo", "u_hi", "v")
TIMING = ("compile_s", "compute_time_s", "compute_per_step_us", "compute_p90_us", "engine")


def _text(tmp_path, model="", controller="mpc_fl", t_final=3.0, x0=(0.0,) * 4) -> str:
    return TEXT.format(t_final=t_final, out=(tmp_path / "out").as_posix(), model=model,
                       controller=controller, x0=list(x0))


def _load(tmp_path, model="", controller="mpc_fl", t_final=3.0, name="c.toml",
          x0=(0.0,) * 4):
    path = tmp_path / name
    path.write_text(_text(tmp_path, model, controller, t_final, x0))
    return config.load(path)


def _run(cfg, eng="compiled"):
    ((cfg, spec),) = experiments.plan_runs(dataclasses.replace(cfg, engine=eng))
    res = experiments.run_one(cfg, spec)
    assert not res.status.startswith(("failed", "diverged")), res.status
    return res


def _objects_path(monkeypatch):
    """Make the Python engine take the loop over the objects' methods (tests/test_engines)."""
    def none(*args, **kwargs):
        raise NoCompiledForm("the objects' path, for the test")

    monkeypatch.setattr(engine, "compiled_form", none)


def _untimed(rows):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def test_a_model_equal_to_the_truth_changes_no_bit(tmp_path):
    nominal = _load(tmp_path)
    same = _load(tmp_path, "[model]\nparams = { K = 100.0, M = 1.0 }\n", name="same.toml")
    assert same.model_params == nominal.model_params == nominal.plant_params
    assert same.resolved()["model"] == {"params": dataclasses.asdict(nominal.plant_params)}
    a, b = _run(nominal), _run(same)
    assert a.trajectory.engine == b.trajectory.engine == "compiled"
    assert _untimed(a.rows) == _untimed(b.rows)  # the run key too: the same run
    # a model object of its own (not the plant itself) through the compiled loop: same bits
    (spec,) = experiments.plan(nominal)
    ctrl = experiments.build_controller
    args = (spec.bounds, nominal.reference, nominal.dt, nominal.t_final, nominal.max_step,
            nominal.fl_hold)
    t0 = engine.run(nominal.make_plant(), ctrl(spec.controller), *args, engine="compiled")
    t1 = engine.run(nominal.make_plant(), ctrl(spec.controller), *args, engine="compiled",
                    model=nominal.make_model())
    for f in FIELDS:
        assert np.array_equal(getattr(t0, f), getattr(t1, f)), f


@pytest.mark.parametrize("controller", ["mpc_fl", "sdre"])
def test_a_wrong_model_is_used_and_both_engines_agree(tmp_path, monkeypatch, controller):
    """MPC-FL's FL law (held v) and SDRE's step (the plant's SDC factors) take the model."""
    nominal = _load(tmp_path, controller=controller)
    off = _load(tmp_path, OFF, controller=controller, name="off.toml")
    assert off.has_model and off.model_params.K == 80.0 and off.plant_params.K == 100.0
    a, c = _run(nominal), _run(off)
    assert c.trajectory.engine == "compiled"
    assert c.rows[0]["run_key"] != a.rows[0]["run_key"]
    gap = np.abs(c.trajectory.u - a.trajectory.u).max()
    assert gap > 1e-3, gap  # the model is really used
    _objects_path(monkeypatch)
    o = _run(off, "python")
    assert o.trajectory.engine == "python-objects"
    for f in ("x", "y", "u", "u_cmd"):
        tc, to = getattr(c.trajectory, f), getattr(o.trajectory, f)
        scale = max(1.0, float(np.abs(to).max()))
        assert float(np.abs(tc - to).max()) / scale <= 1e-9, f


def test_the_first_input_is_the_models_fl_law(tmp_path):
    cfg = _load(tmp_path, OFF, t_final=0.05, x0=(0.2, 0.0, 0.1, 0.0))  # the spring stretched
    traj = _run(cfg).trajectory
    x0 = np.array(cfg.make_plant().initial_state())
    v0 = traj.v[0]
    model = PLANTS["flexjoint"](cfg.model_params, cfg.x0)
    truth = PLANTS["flexjoint"](cfg.plant_params, cfg.x0)
    alpha, beta = model.linearizing_law(x0)
    u_model = alpha + beta @ v0
    assert traj.u[0] == pytest.approx(u_model, rel=1e-12, abs=1e-12)
    alpha_t, beta_t = truth.linearizing_law(x0)
    assert abs(traj.u[0, 0] - (alpha_t + beta_t @ v0)[0]) > 1e-2


def test_a_model_sweep_key_runs_each_model_once(tmp_path):
    path = tmp_path / "s.toml"
    sweep = '\n[sweep]\ngrid = { "model.K" = [80.0, 100.0] }\n'
    path.write_text(_text(tmp_path, t_final=1.0) + sweep)
    cfg = config.load(path)
    pairs = experiments.plan_runs(cfg)
    assert [c.model_params.K for c, _ in pairs] == [80.0, 100.0]
    assert [c.plant_params.K for c, _ in pairs] == [100.0, 100.0]
    assert [s.point for _, s in pairs] == [(("model.K", 80.0),), (("model.K", 100.0),)]
    plain = experiments.plan_runs(_load(tmp_path, t_final=1.0))
    assert pairs[1][1].key == plain[0][1].key != pairs[0][1].key  # K = 100: no model apart


@pytest.mark.parametrize("params,key,word", [
    ("{ KK = 80.0 }", "model.params.KK", "did you mean 'K'"),
    ("{ K = -1.0 }", "model.params.K", "positive"),
    ('{ K = "stiff" }', "model.params.K", "a number"),
    ("{ K = 80.0 }\nx0 = [0.0, 0.0, 0.0, 0.0]", "model.x0", "unknown key; known keys here: "
     "params"),  # was "model: unknown key (did you mean 'model'?)", the top level's keys
])
def test_bad_model_params_are_one_line_exit_2_and_write_nothing(tmp_path, params, key, word):
    path = tmp_path / "bad.toml"
    path.write_text(_text(tmp_path, f"[model]\nparams = {params}\n", t_final=1.0))
    res = runner.invoke(app, ["run", str(path), "-q"])
    assert_refused(res, path, key, word, tmp_path / "out")
