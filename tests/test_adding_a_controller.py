"""A user adds a controller: a state feedback about the reference, as the README shows it.

``MODULE`` is the README's example, word for word: the test writes it into a package of the
user's own (``mylab``, outside bench), names it in the config as
``mylab.state_feedback:StateFeedback``, and runs it with ``bench run`` on the flexible
joint, with no edit to bench's registry.
"""

import pytest
from typer.testing import CliRunner

from bench.cli import app

MODULE = '''from dataclasses import dataclass, field

import numpy as np

from bench.controllers.base import InputBounds, StepResult, saturate


@dataclass(frozen=True)
class StateFeedbackParams:
    K: list[float] | list[list[float]] = field(default_factory=lambda: [0.0])

    def __post_init__(self):  # ValueError(key, expected, got): a one-line config error
        rows = self.K if isinstance(self.K[0], list) else [self.K]
        if len({len(row) for row in rows}) != 1:
            raise ValueError("K", "rows of equal length", self.K)


@dataclass
class StateFeedback:
    """u = u_ref - K (x - x_ref), saturated; (x_ref, u_ref) the plant's equilibrium at r."""

    params: StateFeedbackParams = field(default_factory=StateFeedbackParams)
    qp: str = "hildreth"  # unused: it solves no QP
    qp_options: dict = field(default_factory=dict)
    name = "state_feedback"
    Params = StateFeedbackParams
    plant_needs = ("equilibrium()",)

    def reset(self, plant, dt, bounds: InputBounds):
        self.plant, self.bounds = plant, bounds
        self.K = np.atleast_2d(np.asarray(self.params.K, float))
        if self.K.shape != (plant.n_u, plant.n_x):
            raise ValueError("K", f"{plant.n_u} x {plant.n_x} gains", self.params.K)

    def step(self, t, x, r):
        x_ref, u_ref = self.plant.equilibrium(r)
        u = u_ref - self.K @ (np.asarray(x, float) - x_ref)
        return StepResult(u=saturate(u, self.bounds), u_raw=u)
'''

CONFIG = """
[experiment]
name = "my_controller"
dt = 0.01
t_final = 20.0
output = "{out}"
[plant]
name = "flexjoint"
[reference]
y = 0.6
[[controller]]
name = "mylab.state_feedback:StateFeedback"
K = [-44.07, 1.19, 45.23, 9.56]
[[controller]]
name = "mpc_fl"
[constraints]
levels = ["none", 6.0]
"""


@pytest.fixture
def with_state_feedback(tmp_path_factory, monkeypatch):
    """The user's package ``mylab`` on the path, as after ``pip install -e .`` of it."""
    where = tmp_path_factory.mktemp("user")
    (where / "mylab").mkdir()
    (where / "mylab" / "__init__.py").write_text("")
    (where / "mylab" / "state_feedback.py").write_text(MODULE)
    monkeypatch.syspath_prepend(str(where))
    yield
    import sys

    from bench import registry

    for name in ("mylab", "mylab.state_feedback"):
        sys.modules.pop(name, None)
    registry.forget()  # the next test's package is another one


def test_a_new_controller_runs_beside_the_shipped_ones(tmp_path, with_state_feedback):
    import pandas as pd

    path = tmp_path / "my_controller.toml"
    path.write_text(CONFIG.format(out=(tmp_path / "out").as_posix()))
    res = CliRunner().invoke(app, ["run", str(path), "-q", "--jobs", "1"])
    assert res.exit_code == 0, res.output
    df = pd.read_csv(tmp_path / "out" / "metrics.csv")
    mine = df[df.controller == "state_feedback"]
    assert len(mine) == 2 and (mine.status == "ok").all(), mine.status.tolist()
    assert (abs(mine.y_final - 0.6) < 0.012).all()  # it tracks, within the 2 % band
    assert (mine.engine == "python-objects").all()  # no compiled form: the objects' loop
    # it ends holding the link with the plant's equilibrium input, M g L sin(0.6) = 5.539
    ts = pd.read_csv(tmp_path / "out" / mine[mine.constraint == "none"].timeseries.iloc[0])
    assert abs(ts.u_cmd.iloc[-2] - 5.539) < 0.01
    bounded = mine[mine.constraint == "±6"]
    assert bounded.u_max.iloc[0] <= 6.0 + 1e-9 and bounded.u_min.iloc[0] >= -6.0 - 1e-9
    assert "state_feedback" in (tmp_path / "out" / "metrics.meta.json").read_text()


def test_a_new_controllers_bad_gains_are_a_one_line_error(tmp_path, with_state_feedback):
    for bad, key in (("K = [-44.07, 1.19, 45.23]", "controller[0].K: expected 1 x 4 gains"),
                     ("K = [[1.0, 1.0, 1.0, 1.0], [1.0]]", "controller[0].K: expected rows"),
                     ("KK = [1.0, 1.0, 1.0, 1.0]", "controller[0].KK")):
        out = tmp_path / "o"
        path = tmp_path / "bad.toml"
        path.write_text(CONFIG.format(out=out.as_posix()).replace(
            "K = [-44.07, 1.19, 45.23, 9.56]", bad))
        res = CliRunner().invoke(app, ["run", str(path)])
        assert res.exit_code == 2, (bad, res.output)
        assert key in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
        assert "Traceback" not in res.output
        assert not out.exists()


@pytest.mark.parametrize("name, word", [
    ("mylab.nope:StateFeedback", "module 'mylab.nope' does not import (ModuleNotFoundError"),
    ("mylab.state_feedback:Nope", "module 'mylab.state_feedback' has no 'Nope'"),
    ("mylab.state_feedback:saturate", "is a function, not a class"),
    ("mylab.state_feedback:StateFeedbackParams",
     "a controller class with Params, reset(), step() (controller"),
    ("state_fedback", "or 'package.module:Name' of a controller class of your own"),
])
def test_a_name_that_does_not_load_is_a_one_line_error(tmp_path, with_state_feedback, name,
                                                       word):
    out = tmp_path / "o"
    path = tmp_path / "bad.toml"
    path.write_text(CONFIG.format(out=out.as_posix()).replace(
        "mylab.state_feedback:StateFeedback", name))
    res = CliRunner().invoke(app, ["run", str(path)])
    assert res.exit_code == 2, res.output
    line = res.stderr.strip()
    assert "controller[0].name" in line and word in line and len(line.splitlines()) == 1, line
    assert not out.exists()
