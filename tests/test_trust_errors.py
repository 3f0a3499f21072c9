"""Bad input is one line on stderr and exit code 2, before any work (issue 12, items 9-14)."""

from __future__ import annotations

import json

import pandas as pd
import pytest
from typer.testing import CliRunner

from bench import plants
from bench.cli import app
from tests.test_adding_a_plant import CONFIG as PENDULUM_CONFIG
from tests.test_adding_a_plant import Pendulum

SMALL = """
[experiment]
name = "small"
dt = 0.01
t_final = 0.2
output = "{out}"
timeseries = false
[plant]
name = "flexjoint"
[reference]
y = 0.6
[[controller]]
name = "mpc_fl"
p = 0.5
N = 3
Tp = 10.0
[constraints]
levels = {levels}
"""


def _invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def _one_line_error(res) -> str:
    """Assert exit 2 with one line on stderr and no traceback; return the line."""
    assert res.exit_code == 2, (res.exit_code, res.output, res.exception)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert "Traceback" not in res.output
    return lines[0]


def _small(tmp_path, levels='["none"]', name="small.toml", **over) -> str:
    text = SMALL.format(out=(tmp_path / "out").as_posix(), levels=levels)
    for k, v in over.items():
        text = text.replace(k, v)
    path = tmp_path / name
    path.write_text(text)
    return str(path)


# --- item 14: a plant lacking a member the run needs ----------------------------------------
class _NoInitialState(Pendulum):
    name = "mine"
    initial_state = None  # removed: not a method any more


class _NoFlInput(Pendulum):
    name = "mine"
    fl_input = None


def _mine(tmp_path, cls, monkeypatch) -> str:
    monkeypatch.setitem(plants.PLANTS, "mine", cls)
    text = PENDULUM_CONFIG.format(out=(tmp_path / "out").as_posix())
    text = text.replace('name = "pendulum"\ndt', 'name = "mine"\ndt').replace(
        '[plant]\nname = "pendulum"', '[plant]\nname = "mine"').replace("15.0", "0.2")
    path = tmp_path / "mine.toml"
    path.write_text(text)
    return str(path)


def test_a_plant_without_initial_state_is_one_line_before_any_run(tmp_path, monkeypatch):
    path = _mine(tmp_path, _NoInitialState, monkeypatch)
    line = _one_line_error(_invoke("run", path, "-q"))
    assert line.startswith(f"{path}: plant.name: ")
    assert "initial_state()" in line and "every run needs" in line and "'mine'" in line
    assert not (tmp_path / "out").exists()


def test_a_plant_without_what_a_controller_needs_names_the_controller(tmp_path, monkeypatch):
    path = _mine(tmp_path, _NoFlInput, monkeypatch)
    line = _one_line_error(_invoke("run", path, "-q"))
    assert line.startswith(f"{path}: controller[0]: ")
    assert "fl_input()" in line and "mpc_fl" in line
    assert not (tmp_path / "out").exists()


# --- item 9: bounds beyond what can be drawn ------------------------------------------------
@pytest.mark.parametrize("bound", ["1e308", "1e6"])
def test_a_huge_bound_draws_its_figure_and_writes_the_metrics(tmp_path, bound):
    path = _small(tmp_path, levels=f"[[-{bound}, {bound}]]")
    res = _invoke("run", path, "-q")
    assert res.exit_code == 0, res.output
    out = tmp_path / "out"
    df = pd.read_csv(out / "metrics.csv")
    assert list(df.constraint) == [f"±{float(bound):g}"]
    assert (df.u_max.abs() < 100).all()  # the bound never bites: the inputs stay small
    assert len(list(out.glob("*.png"))) == 1
    meta = json.loads((out / "metrics.meta.json").read_text())
    assert meta["figures"] == {f"±{float(bound):g}": "ok"}


def test_bound_lines_are_drawn_only_near_the_inputs():
    import numpy as np

    from bench.plots import _drawn_bounds

    u = np.array([0.0, 2.0, 4.5])
    assert _drawn_bounds((-4.5, 4.5), u) == [-4.5, 4.5]
    assert _drawn_bounds((-1e6, 1e6), u) == []
    assert _drawn_bounds((-1e308, 1e308), u) == []
    assert _drawn_bounds((-float("inf"), 9.0), u) == [9.0]  # within one range of the inputs
    assert _drawn_bounds((-0.5, 0.5), np.empty(0)) == [-0.5, 0.5]


def test_a_figure_that_fails_keeps_the_metrics_and_says_so(tmp_path, monkeypatch):
    from bench import plots

    def broken(*args, **kw):
        raise ValueError("arange: cannot compute length")

    monkeypatch.setattr(plots, "plot_level", broken)
    path = _small(tmp_path, levels='["none", 4.5]')
    with pytest.warns(UserWarning, match="figure not written"):
        res = _invoke("run", path, "-q")
    assert res.exit_code == 0, res.output
    out = tmp_path / "out"
    assert len(pd.read_csv(out / "metrics.csv")) == 2
    meta = json.loads((out / "metrics.meta.json").read_text())
    assert set(meta["figures"]) == {"none", "±4.5"}
    assert all(v.startswith("failed: ValueError") for v in meta["figures"].values())
