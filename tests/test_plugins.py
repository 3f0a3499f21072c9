"""A user's own plant and controller, in a package outside bench, run by name alone.

The package ``mylab`` (written below into a temporary folder put on ``PYTHONPATH``, as an
install would) holds the README's pendulum plant and state feedback. Configs name them as
``mylab.pendulum:Pendulum`` and ``mylab.state_feedback:StateFeedback``, or by the entry
points of the package's metadata, and ``bench run`` (with worker processes), a sweep,
``bench robust`` and a Dask cluster run them with no edit to bench.
"""

from __future__ import annotations

import inspect
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

import tests.test_adding_a_plant as plant_test
from tests.conftest import ROOT
from tests.test_adding_a_controller import MODULE as CONTROLLER

BENCH = [sys.executable, "-m", "bench.cli"]

#: The pendulum of tests/test_adding_a_plant.py, as the user's own module.
PLANT = "import math\nfrom dataclasses import dataclass\n\nimport numpy as np\n\n\n" + \
    inspect.getsource(plant_test.PendulumParams) + "\n\n" + inspect.getsource(plant_test.Pendulum)

ENTRY_POINTS = """[bench.plants]
pendulum_ep = mylab.pendulum:Pendulum

[bench.controllers]
gain = mylab.state_feedback:StateFeedback
"""

CONFIG = """
[experiment]
name = "{name}"
dt = 0.01
t_final = 8.0
output = "{out}"
timeseries = false
[plant]
name = "{plant}"
params = {{ b = 0.2 }}
[reference]
y = 1.0
[[controller]]
name = "{controller}"
K = [5.0, 1.0]
[[controller]]
name = "mpc_fl"
p = 1.0
N = 3
Tp = 10.0
[constraints]
levels = ["none", 6.0]
{more}"""


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """The folder that holds the user's package ``mylab`` and its metadata."""
    where = tmp_path_factory.mktemp("site")
    (where / "mylab").mkdir()
    (where / "mylab" / "__init__.py").write_text("")
    (where / "mylab" / "pendulum.py").write_text(PLANT)
    (where / "mylab" / "state_feedback.py").write_text(CONTROLLER)
    info = where / "mylab-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: mylab\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(ENTRY_POINTS)
    return where


def config(where: Path, name="lab", plant="mylab.pendulum:Pendulum",
           controller="mylab.state_feedback:StateFeedback", more="") -> Path:
    path = where / f"{name}.toml"
    path.write_text(CONFIG.format(name=name, out=(where / name).as_posix(), plant=plant,
                                  controller=controller, more=more))
    return path


def bench(lab: Path, *args) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(lab), str(ROOT)]))
    return subprocess.run([*BENCH, *map(str, args)], cwd=lab, env=env, capture_output=True,
                          text=True, timeout=600)


def test_a_plugin_plant_and_controller_run_in_worker_processes(lab, tmp_path):
    done = bench(lab, "run", config(tmp_path), "-q", "--jobs", "2")
    assert done.returncode == 0, done.stderr
    df = pd.read_csv(tmp_path / "lab" / "metrics.csv")
    assert set(df.controller) == {"state_feedback", "mpc_fl"}  # the class's name: its label
    assert set(df.plant) == {"mylab.pendulum:Pendulum"}
    assert (df.status == "ok").all(), df.status.tolist()
    assert (abs(df.y_final - 1.0) < 0.02).all()  # both hold the pendulum at 1 rad
    names = [p.name for p in (tmp_path / "lab").rglob("*")]
    assert not any(":" in n or "mylab" in n for n in names), names  # no dotted path in a file


def test_entry_points_name_them_in_a_sweep_and_a_robustness_board(lab, tmp_path):
    sweep = config(tmp_path, "ep", "pendulum_ep", "gain",
                   '[sweep]\ngrid = { "mpc_fl.N" = [3, 4] }\n')
    done = bench(lab, "run", sweep, "-q", "--jobs", "2")
    assert done.returncode == 0, done.stderr
    df = pd.read_csv(tmp_path / "ep" / "metrics.csv")
    assert set(df.controller) == {"gain", "mpc_fl"} and (df.status == "ok").all()
    board = config(tmp_path, "rob", more="[robustness]\ndraws = 2\nseed = 1\n"
                                          "params = { b = 0.5 }\n")
    done = bench(lab, "robust", board, "-q", "--jobs", "2", "--out", tmp_path / "board")
    assert done.returncode == 0, done.stderr
    rob = pd.read_csv(tmp_path / "board" / "robustness.csv")
    assert len(rob) == 2 * 2 * 2  # draws x controllers x levels
    assert rob["plant.b"].nunique() == 2  # each draw its own truth of the user's parameter


def test_a_dask_worker_imports_the_plugin_itself(lab, tmp_path, monkeypatch):
    distributed = pytest.importorskip("distributed")
    from bench import config as cfg_mod
    from bench.experiments import run_sweep

    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(lab), str(ROOT)]))
    monkeypatch.syspath_prepend(str(lab))
    cfg = cfg_mod.load(config(tmp_path))
    try:
        with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                      host="127.0.0.1", dashboard_address=None) as cluster:
            results, _ = run_sweep(cfg, scheduler=cluster.scheduler_address)
    finally:
        from bench import registry

        for name in [m for m in sys.modules if m == "mylab" or m.startswith("mylab.")]:
            sys.modules.pop(name)
        registry.forget()
    assert [r.status for r in results] == ["ok"] * 4


def test_each_capability_is_a_declared_protocol_that_names_what_to_implement():
    """A plugin author reads what SDRE, MPC-TSF, NMPC and the FL controllers ask of a plant
    in bench.plants.base; the controllers ask exactly that, and the built-in plants have it."""
    from bench.controllers import CONTROLLERS
    from bench.plants import PLANTS
    from bench.plants import base as pb

    assert pb.needs(pb.FeedbackLinearizable) == ("relative_degrees", "fl_state()",
                                                 "linearizing_law()", "fl_input()")
    asked = {"mpc_fl": pb.FeedbackLinearizable, "lqt_fl": pb.FeedbackLinearizable,
             "sdre": pb.SdcFactorizable, "mpc_tsf": pb.TakagiSugeno, "nmpc": pb.Symbolic}
    for name, protocol in asked.items():
        assert set(pb.needs(protocol)) <= set(CONTROLLERS[name].plant_needs), name
        for plant in PLANTS.values():
            assert isinstance(plant(), protocol), (plant.__name__, protocol.__name__)
    pendulum = plant_test.Pendulum()
    assert isinstance(pendulum, pb.FeedbackLinearizable)
    assert not isinstance(pendulum, pb.SdcFactorizable)
    assert pb.lacking(pendulum, CONTROLLERS["sdre"].plant_needs) == ["sdc_error()"]


def test_another_packages_entry_point_does_not_take_over_a_name_of_benchs(tmp_path,
                                                                         monkeypatch):
    """A package that declares its own `maglev` does not replace bench's; two other
    packages giving one name is refused, naming both."""
    from bench import registry
    from bench.plants.maglev import Maglev

    for dist, body in (("other-0.1", "[bench.plants]\nmaglev = mylab.pendulum:Pendulum\n"
                                     "twice = mylab.pendulum:Pendulum\n"),
                       ("third-0.1", "[bench.plants]\ntwice = mylab.state_feedback:X\n")):
        info = tmp_path / f"{dist}.dist-info"
        info.mkdir()
        (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist[:-4]}\n"
                                       "Version: 0.1\n")
        (info / "entry_points.txt").write_text(body)
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        assert registry.find("plant", "maglev") is Maglev
        with pytest.raises(registry.PluginError, match="several packages"):
            registry.find("plant", "twice")
    finally:
        registry.forget()


def test_a_change_to_a_plugins_base_class_changes_the_code_key(tmp_path, monkeypatch):
    """--resume and bench compare's reuse key on the plugins' sources: the file of a base
    class counts too (a subclass's own file did not change when its base's step did)."""
    from bench import registry

    (tmp_path / "mybase.py").write_text("class Base:\n    gain = 1.0\n")
    (tmp_path / "mysub.py").write_text("from mybase import Base\n\n\nclass Sub(Base):\n"
                                       "    name = 'sub'\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        registry.find("controller", "mysub:Sub")
        before = registry.plugins_key()
        (tmp_path / "mybase.py").write_text("class Base:\n    gain = 0.5\n")
        assert registry.plugins_key() != before
    finally:
        registry.forget()
        for name in ("mybase", "mysub"):
            sys.modules.pop(name, None)


BAD_CONTROLLERS = '''from dataclasses import dataclass


class NotADataclass:
    pass


@dataclass(frozen=True)
class NoParams:
    pass


class PlainParams:
    name = "plain"
    Params = NotADataclass

    def __init__(self, params=None, qp=None, qp_options=None):
        pass

    def reset(self, plant, dt, bounds):
        pass

    def step(self, t, x, r):
        return [0.0]


class ResetRaises(PlainParams):
    name = "raises"
    Params = NoParams

    def reset(self, plant, dt, bounds):
        raise RuntimeError("reset exploded")


class ResetAttr(ResetRaises):
    def reset(self, plant, dt, bounds):
        return self.nonexistent
'''


@pytest.mark.parametrize("cls, key, word", [
    ("PlainParams", "controller[0]", "whose Params is a dataclass"),
    ("ResetRaises", "controller[0]", "RuntimeError: reset exploded"),
    ("ResetAttr", "controller[0]", "AttributeError"),
])
def test_a_plugin_that_fails_when_checked_is_one_line(tmp_path, monkeypatch, cls, key, word):
    from typer.testing import CliRunner

    from bench import registry
    from bench.cli import app

    (tmp_path / "badctl.py").write_text(BAD_CONTROLLERS)
    monkeypatch.syspath_prepend(str(tmp_path))
    path = tmp_path / "c.toml"
    path.write_text(f'[experiment]\nname = "c"\ndt = 0.01\nt_final = 0.1\n'
                    f'output = "{(tmp_path / "o").as_posix()}"\n[plant]\nname = "flexjoint"\n'
                    f'[reference]\ny = 0.6\n[[controller]]\nname = "badctl:{cls}"\n'
                    '[constraints]\nlevels = ["none"]\n')
    try:
        res = CliRunner().invoke(app, ["run", str(path), "-q"])
    finally:
        registry.forget()
        sys.modules.pop("badctl", None)
    assert res.exit_code == 2, res.output
    line = res.stderr.strip()
    assert f"{key}" in line and word in line and len(line.splitlines()) == 1, line
    assert not (tmp_path / "o").exists()
