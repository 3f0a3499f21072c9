"""A sweep records failures and goes on; result files are never half-written."""

import os
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import pytest

from bench import config as cfg_mod
from bench import controllers
from bench.controllers import StepResult
from bench.experiments import run_experiment, write_outputs
from bench.results import METRIC_COLUMNS, atomic_write, read_metrics


@dataclass(frozen=True)
class _NoParams:
    mode: str = "raise"


@dataclass
class Broken:
    """A controller that raises at t = 0.05 s, or returns NaN there."""

    params: _NoParams = field(default_factory=_NoParams)
    qp: str = "hildreth"
    qp_options: dict = field(default_factory=dict)
    name = "broken"
    Params = _NoParams

    def reset(self, plant, dt, bounds):
        self.n_u = plant.n_u

    def step(self, t, x, r):
        if t >= 0.05:
            if self.params.mode == "raise":
                raise RuntimeError("solver exploded")
            return StepResult(np.full(self.n_u, np.nan))
        return StepResult(np.zeros(self.n_u))


@pytest.fixture
def with_broken(monkeypatch):
    monkeypatch.setitem(controllers.CONTROLLERS, "broken", Broken)


def test_failed_and_diverged_runs_are_recorded_and_the_sweep_goes_on(tmp_path, with_broken):
    text = f"""
[experiment]
name = "mixed"
dt = 0.01
t_final = 0.5
output = "{(tmp_path / 'o').as_posix()}"
[plant]
name = "flexjoint"
[reference]
y = 0.6
[[controller]]
name = "broken"
label = "raises"
[[controller]]
name = "broken"
label = "nan"
mode = "nan"
[[controller]]
name = "mpc_fl"
[constraints]
levels = ["none", 1.0]
"""
    path = tmp_path / "c.toml"
    path.write_text(text)
    cfg = cfg_mod.load(path)
    results = run_experiment(cfg)
    assert len(results) == 6
    status = {(r.spec.controller.label, r.spec.bounds.label): r.status for r in results}
    assert status[("raises", "none")].startswith("failed: controller failed at t=0.05")
    assert status[("nan", "±1")].startswith("diverged: at t = ")
    assert status[("mpc_fl", "±1")].startswith("not tracking: ")  # t_final too short to settle
    write_outputs(cfg, results)
    df = read_metrics(tmp_path / "o" / "metrics.csv")
    assert list(df.columns) == list(METRIC_COLUMNS) and len(df) == 6
    assert df.loc[df.controller == "raises", "status"].str.contains("solver exploded").all()


def test_atomic_write_keeps_the_old_file_when_writing_fails(tmp_path):
    target = tmp_path / "metrics.csv"
    target.write_text("old\n")

    def half(p):
        p.write_text("half a fi")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, half)
    assert target.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.csv"]
    atomic_write(target, lambda p: pd.DataFrame({"a": [1]}).to_csv(p, index=False))
    assert target.read_text() == "a\n1\n"


def _twice_where(x: int) -> tuple[int, int]:
    return os.getpid(), 2 * x


def _fails_in_a_worker(x: int) -> int:
    if os.getpid() != int(os.environ["BENCH_TEST_PARENT"]):
        raise RuntimeError("not here")
    return x + 1


def test_map_in_workers_keeps_the_order_and_redoes_here_what_failed_there(monkeypatch):
    from bench.experiments import map_in_workers

    got = map_in_workers(_twice_where, [(1,), (2,), (3,)], 2)
    assert [v for _, v in got] == [2, 4, 6]
    assert {pid for pid, _ in got} - {os.getpid()}  # made in other processes
    monkeypatch.setenv("BENCH_TEST_PARENT", str(os.getpid()))
    assert map_in_workers(_fails_in_a_worker, [(1,), (2,)], 2) == [2, 3]  # made here again
    assert map_in_workers(_twice_where, [(5,)], 2) == [(os.getpid(), 10)]  # one call: here
