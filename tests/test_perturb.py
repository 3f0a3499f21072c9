"""Measurement noise, input delay and disturbance (issue 15, item 2, second part).

Each claim is checked against something computed apart: the compiled loop against the loop
over the objects' methods (to 1e-9), the delayed input against the command recorded
``delay`` samples before in the same run, the noise the controller saw against the true
state and the stated spread, a disturbance from ``T`` against the undisturbed run before
``T``, a draw's noise against the same draw in a fresh process, bad input against the CLI.
The runs are 2 s of simulated time on the flexible joint (Case B's bounds).
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from bench import config, engine, experiments, sampling
from bench.cli import app
from bench.kernels.base import NoCompiledForm
from bench.perturb import NONE, Perturbation
from tests.conftest import assert_refused

runner = CliRunner()
CONFIGS = Path(__file__).resolve().parent.parent / "configs"
FIELDS = ("x", "y", "u_cmd", "u_raw", "u", "u_lo", "u_hi", "u_law_lo", "u_law_hi", "v")
COUNTS = ("clip_share", "bound_share", "qp_iterations", "qp_converged", "qp_failed")
#: MPC-FL (v held) and SDRE (u held), each on a bound it reaches.
KINDS = (("mpc_fl", "±1.8"), ("sdre", "±0.59"))
NOISE = (1e-3, 1e-2, 0.0, 0.0)
WORLDS = {"noise": Perturbation(noise=NOISE, seed=7, draw=3),
          "delay1": Perturbation(delay=1), "delay2": Perturbation(delay=2),
          "disturbance": Perturbation(disturbance=(0.3,), start=1.0),
          "all": Perturbation(noise=NOISE, delay=1, disturbance=(-0.2,), start=0.5)}


@pytest.fixture(scope="module")
def case_b():
    return dataclasses.replace(config.load(CONFIGS / "flexjoint_caseB.toml"), t_final=2.0)


def _spec(cfg, name, level):
    return next(s for s in experiments.plan(cfg)
                if s.controller.name == name and s.bounds.label == level)


def _run(cfg, spec, world, eng="compiled", t_final=None):
    plant, ctrl = cfg.make_plant(), experiments.build_controller(spec.controller)
    traj = engine.run(plant, ctrl, spec.bounds, cfg.reference, cfg.dt,
                      t_final or cfg.t_final, cfg.max_step, cfg.fl_hold, cfg.clip_step,
                      cfg.state_limit, cfg.switch_step, eng, perturb=world)
    return traj, ctrl


def _objects(cfg, spec, world, monkeypatch):
    def none(*args, **kwargs):
        raise NoCompiledForm("the objects' path, for the test")

    with monkeypatch.context() as m:
        m.setattr(engine, "compiled_form", none)
        traj, ctrl = _run(cfg, spec, world, "python")
    assert traj.engine == "python-objects"
    return traj, ctrl


def _close(a, b, tol=1e-9):
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape
    assert (np.isnan(a) == np.isnan(b)).all()
    ok = ~np.isnan(b)
    return not ok.any() or np.abs(a[ok] - b[ok]).max() <= tol * max(1.0, np.abs(b[ok]).max())


@pytest.mark.parametrize("world", list(WORLDS))
@pytest.mark.parametrize(("name", "level"), KINDS)
def test_the_engines_agree_under_noise_delay_and_disturbance(case_b, name, level, world,
                                                             monkeypatch):
    spec = _spec(case_b, name, level)
    tc, _ = _run(case_b, spec, WORLDS[world])
    tp, _ = _objects(case_b, spec, WORLDS[world], monkeypatch)
    assert tc.engine == "compiled" and tc.status == tp.status
    for f in FIELDS:
        assert _close(getattr(tc, f), getattr(tp, f)), f
    for f in COUNTS:
        assert np.array_equal(getattr(tc, f), getattr(tp, f)), f
    plain, _ = _run(case_b, spec, NONE)
    assert not (np.array_equal(tc.x, plain.x) and np.array_equal(tc.u_raw, plain.u_raw))


@pytest.mark.parametrize("delay", [1, 2])
def test_a_delayed_held_input_is_the_command_of_delay_samples_before(case_b, delay):
    spec = _spec(case_b, "sdre", "±4.5")
    t, _ = _run(case_b, spec, Perturbation(delay=delay))
    assert (t.u[:delay] == 0.0).all()  # the input of rest, before the first command arrives
    assert np.array_equal(t.u[delay:], np.clip(t.u_cmd[:-delay], -4.5, 4.5))
    assert not np.array_equal(t.u[delay:], t.u_cmd[delay:])  # the delay shows


@pytest.mark.parametrize("delay", [1, 2])
def test_a_delayed_held_v_is_the_models_law_at_the_true_state(case_b, delay):
    spec = _spec(case_b, "mpc_fl", "±1.8")
    t, ctrl = _run(case_b, spec, Perturbation(delay=delay))
    law = ctrl.hold_law()
    rest = np.array([law(x, (0.0,)) for x in t.x[:delay]]).reshape(delay, 1)
    assert _close(t.u[:delay], np.clip(rest, -1.8, 1.8), 1e-12)
    want = np.array([law(x, v) for x, v in zip(t.x[delay:-1], t.v[:-delay])])
    assert _close(t.u[delay:], np.clip(want.reshape(-1, 1), -1.8, 1.8), 1e-12)


class _Spy:
    """A controller that records the state it is given (no compiled form: the objects' loop)."""

    def __init__(self, ctrl):
        self.ctrl, self.name, self.seen = ctrl, ctrl.name, []

    def reset(self, plant, dt, bounds):
        self.ctrl.reset(plant, dt, bounds)

    def step(self, t, x, r):
        self.seen.append(np.array(x, float))
        return self.ctrl.step(t, x, r)


def test_the_controller_sees_the_noise_and_the_truth_does_not(case_b):
    spec = _spec(case_b, "sdre", "±0.59")
    world = WORLDS["noise"]
    spy = _Spy(experiments.build_controller(spec.controller))
    t = engine.run(case_b.make_plant(), spy, spec.bounds, case_b.reference, case_b.dt,
                   case_b.t_final, case_b.max_step, "u", perturb=world)
    n = len(t.u)
    seen = np.array(spy.seen) - t.x[:-1]
    assert np.array_equal(seen, (t.x[:-1] + world.noise_samples(n, 4)) - t.x[:-1])
    assert (seen[:, 2:] == 0).all() and (seen[:, :2] != 0).all()
    long = world.noise_samples(40000, 4)  # the stated spread, over a long run
    assert np.allclose(long.std(axis=0), NOISE, rtol=0.02)
    assert np.allclose(long.mean(axis=0), 0.0, atol=3e-4)


def test_a_noise_of_zero_and_a_delay_of_zero_change_no_bit(case_b):
    spec = _spec(case_b, "mpc_fl", "±1.8")
    plain, _ = _run(case_b, spec, NONE)
    for world in (Perturbation(noise=(0.0,) * 4, seed=7), Perturbation(delay=0)):
        t, _ = _run(case_b, spec, world)
        for f in FIELDS:
            assert np.array_equal(getattr(t, f), getattr(plain, f), equal_nan=True), f


@pytest.mark.parametrize(("name", "level"), KINDS)
def test_a_disturbance_from_t_leaves_the_run_before_t_alone(case_b, name, level):
    spec = _spec(case_b, name, level)
    plain, _ = _run(case_b, spec, NONE)
    t, _ = _run(case_b, spec, Perturbation(disturbance=(0.3,), start=1.0))
    k = 100  # t = 1.0: the intervals before it are untouched, every one after is not
    assert np.array_equal(t.x[:k], plain.x[:k]) and np.array_equal(t.u[:k], plain.u[:k])
    assert (np.abs(t.x[k + 1:] - plain.x[k + 1:]).max(axis=1) > 0).all()


def test_a_draws_noise_is_its_seed_and_index_alone():
    here = Perturbation(noise=NOISE, seed=7, draw=3).noise_samples(50, 4)
    code = ("from bench.perturb import Perturbation; import sys; sys.stdout.write("
            "Perturbation(noise=(1e-3, 1e-2, 0.0, 0.0), seed=7, draw=3)"
            ".noise_samples(50, 4).tobytes().hex())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert bytes.fromhex(out) == here.tobytes()
    other = Perturbation(noise=NOISE, seed=7, draw=4).noise_samples(50, 4)
    assert not np.array_equal(here, other)


TEXT = """
[experiment]
name = "perturb"
dt = 0.01
t_final = {t_final}
output = "{out}"
timeseries = false
plots = false

[plant]
name = "flexjoint"
x0 = [0.0, 0.0, 0.0, 0.0]

[reference]
y = 0.6

[[controller]]
name = "sdre"
Q = 1.0
R = 1.0
{robustness}"""


def _path(tmp_path, robustness, name="c.toml", t_final="1.0"):
    path = tmp_path / name
    path.write_text(TEXT.format(out=(tmp_path / "out").as_posix(), robustness=robustness,
                                t_final=t_final))
    return path


def test_noise_leaves_the_drawn_parameters_and_goes_into_the_key(tmp_path):
    base = "\n[robustness]\ndraws = 3\nseed = 7\nparams = { K = 0.2 }\n"
    plain = config.load(_path(tmp_path, base, "a.toml"))
    noisy = config.load(_path(tmp_path, base + "noise = { q1 = 1e-3 }\ndelay = 1\n"
                              "disturbance = { input = [0.5], from = 0.5 }\n", "b.toml"))
    assert [p for p, _ in plain.points] == [p for p, _ in noisy.points]
    assert noisy.points[0][1].perturb == {"noise": {"q1": 1e-3}, "delay": 1,
                                          "disturbance": {"input": [0.5], "from": 0.5}}
    keys = {s.key for _, s in experiments.plan_runs(plain)}
    assert keys.isdisjoint(s.key for _, s in experiments.plan_runs(noisy))
    world = experiments.perturbation_of(noisy.points[2][1], noisy.make_plant())
    assert (world.noise, world.delay, world.seed, world.draw) == ((1e-3, 0, 0, 0), 1, 7, 2)


def test_a_table_of_noise_alone_runs_every_draw(tmp_path):
    path = _path(tmp_path, "\n[robustness]\ndraws = 2\nseed = 1\nnoise = { q1 = 1e-3 }\n")
    res = runner.invoke(app, ["run", str(path), "-q"])
    assert res.exit_code == 0, res.output
    results = list((tmp_path / "out").glob("metrics.csv"))
    rows = results[0].read_text().splitlines()
    assert len(rows) == 3 and rows[1] != rows[2]


@pytest.mark.parametrize("body,key,word", [
    ("noise = { q9 = 1e-3 }", "robustness.noise.q9", "unknown key"),
    ("noise = { q1 = -1e-3 }", "robustness.noise.q1", "non-negative"),
    ("noise = { q1 = nan }", "robustness.noise.q1", "finite"),
    ("noise = { q1 = inf }", "robustness.noise.q1", "finite"),
    ("noise = 0.1", "robustness.noise", "table"),
    ("delay = 1.5", "robustness.delay", "whole number"),
    ("delay = -1", "robustness.delay", "non-negative"),
    ("delay = true", "robustness.delay", "whole number"),
    ("disturbance = { input = [0.5, 0.1] }", "robustness.disturbance.input", "1 torque"),
    ("disturbance = { input = [nan] }", "robustness.disturbance.input", "finite"),
    ("disturbance = { input = [0.5], from = -1.0 }", "robustness.disturbance.from",
     "non-negative"),
    ("disturbance = { input = [0.5], at = 1.0 }", "robustness.disturbance.at", "unknown key"),
    ("disturbance = { from = 1.0 }", "robustness.disturbance.input", "a value"),
    ("", "robustness.params", "noise, delay and disturbance"),
])
def test_bad_perturbation_is_one_line_exit_2_and_writes_nothing(tmp_path, body, key, word):
    path = _path(tmp_path, f"\n[robustness]\ndraws = 2\nseed = 7\n{body}\n", "bad.toml")
    res = runner.invoke(app, ["run", str(path), "-q"])
    assert_refused(res, path, key, word, tmp_path / "out")


def test_a_run_too_long_for_memory_is_refused_when_read(tmp_path):
    path = _path(tmp_path, "", t_final="1e11")
    with pytest.raises(config.ConfigError) as exc:
        config.load(path)
    msg = str(exc.value)
    assert "experiment.t_final" in msg and "1e+13 samples" in msg and "PiB" in msg, msg
    assert "\n" not in msg
    res = runner.invoke(app, ["run", str(path), "-q"])
    assert res.exit_code == 2 and "experiment.t_final" in res.stderr, res.output
    assert not (tmp_path / "out").exists()
    most = config.MAX_RECORD_BYTES // config.record_bytes(1, 4, 1, 1)
    config.load(_path(tmp_path, "", "ok.toml", t_final=f"{most // 100 * 0.01}"))


def test_the_parameter_stream_is_unchanged():
    plan = sampling.Plan(3, 7, "uniform", (("K", 0.2),))
    assert np.array_equal(sampling.xi(plan, 1), np.random.default_rng([7, 1]).uniform(-1, 1, 1))


@pytest.mark.parametrize(("name", "level"), KINDS)
def test_the_python_engine_runs_the_compiled_loops_source_under_all_three(case_b, name,
                                                                          level):
    spec = _spec(case_b, name, level)
    tc, _ = _run(case_b, spec, WORLDS["all"], t_final=0.6)
    ti, _ = _run(case_b, spec, WORLDS["all"], "python", t_final=0.6)
    assert ti.engine == "python"
    for f in FIELDS:
        assert _close(getattr(ti, f), getattr(tc, f), 1e-12), f
