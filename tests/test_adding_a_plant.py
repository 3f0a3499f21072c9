"""A user adds a third plant: a pendulum, defined here, run through the public interface."""

import math
from dataclasses import dataclass

import numpy as np
import pytest
from typer.testing import CliRunner

from bench import plants
from bench.cli import app


@dataclass(frozen=True)
class PendulumParams:
    """A damped pendulum ``m l^2 q'' + b q' + m g l sin q = u``."""

    m: float = 1.0
    l: float = 0.5  # noqa: E741
    b: float = 0.1
    g: float = 9.81


class Pendulum:
    """The whole plant: dynamics, output, equilibrium and its feedback linearization."""

    name = "pendulum"
    n_x, n_u, n_y = 2, 1, 1
    state_names, input_names, output_names = ("q", "q_dot"), ("u",), ("q",)
    relative_degrees = (2,)
    Params = PendulumParams

    def __init__(self, params=None, x0=None):
        self.params = params or PendulumParams()
        self.x0 = tuple(x0) if x0 is not None else (0.0, 0.0)

    def initial_state(self):
        return self.x0

    def dynamics(self, t, x, u):
        p = self.params
        ml2 = p.m * p.l**2
        return (x[1], (u[0] - p.b * x[1] - p.m * p.g * p.l * math.sin(x[0])) / ml2)

    def output(self, x):
        return (x[0],)

    def equilibrium(self, y_ref):
        p = self.params
        return np.array([y_ref[0], 0.0]), np.array([p.m * p.g * p.l * math.sin(y_ref[0])])

    def fl_state(self, x):
        return (x[0], x[1])

    def linearizing_law(self, x):
        p = self.params
        alpha = p.b * x[1] + p.m * p.g * p.l * math.sin(x[0])
        return np.array([alpha]), np.array([[p.m * p.l**2]])

    def fl_input(self, x, v):
        a, b = self.linearizing_law(x)
        return (a[0] + b[0, 0] * v[0],)


CONFIG = """
[experiment]
name = "pendulum"
dt = 0.01
t_final = 15.0
output = "{out}"
[plant]
name = "pendulum"
params = {{ b = 0.2 }}
[reference]
y = 1.0
[[controller]]
name = "mpc_fl"
p = 1.0
N = 3
Tp = 10.0
[[controller]]
name = "lqt_fl"
form = "error"
[constraints]
levels = ["none", 6.0]
"""


@pytest.fixture
def with_pendulum(monkeypatch):
    monkeypatch.setitem(plants.PLANTS, "pendulum", Pendulum)


def test_mpc_fl_and_lqt_fl_run_on_a_new_plant(tmp_path, with_pendulum):
    import pandas as pd

    path = tmp_path / "pendulum.toml"
    path.write_text(CONFIG.format(out=(tmp_path / "out").as_posix()))
    res = CliRunner().invoke(app, ["run", str(path), "-q"])
    assert res.exit_code == 0, res.output
    df = pd.read_csv(tmp_path / "out" / "metrics.csv")
    assert set(df.controller) == {"mpc_fl", "lqt_fl"} and (df.status == "ok").all()
    assert (abs(df.y_final - 1.0) < 0.01).all()  # both hold q = 1 rad against gravity
    rest = 1.0 * 9.81 * 0.5 * math.sin(1.0)
    assert (df.u_max >= rest - 1e-3).all()
    # MPC-FL meets the bound by its QP (it applies no saturation of its own)
    from bench.controllers import InputBounds, MpcFl, MpcFlParams
    from bench.simulate import simulate

    tight = InputBounds((-3.0,), (3.0,))  # below the 4.13 N m that holds 1 rad
    tr = simulate(Pendulum(PendulumParams(b=0.2)), MpcFl(MpcFlParams(p=1.0, N=3, Tp=10.0)),
                  tight, [1.0], 0.01, 15.0, 0.0025, "u")
    assert np.abs(tr.u_cmd).max() <= 3.0 + 1e-9
    assert np.isclose(np.abs(tr.u_cmd).max(), 3.0, atol=1e-9)  # the bound binds
    # a controller that needs a method the plant lacks is a one-line error
    bad = CONFIG.format(out=(tmp_path / "o3").as_posix()).replace('name = "lqt_fl"',
                                                                   'name = "sdre"')
    bad = bad.replace('form = "error"', "")
    path.write_text(bad)
    res = CliRunner().invoke(app, ["run", str(path)])
    assert res.exit_code == 2 and "no SDC factorization" in res.stderr
    assert not (tmp_path / "o3").exists()
    # a bad parameter of the new plant is a one-line error naming it
    path.write_text(CONFIG.format(out=(tmp_path / "o2").as_posix()).replace("b = 0.2", "bb = 1.0"))
    res = CliRunner().invoke(app, ["run", str(path)])
    assert res.exit_code == 2 and "plant.params.bb" in res.stderr
    assert "did you mean 'b'" in res.stderr
