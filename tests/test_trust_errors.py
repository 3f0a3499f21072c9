"""Bad input is one line on stderr and exit code 2, before any work (issue 12, items 9-14)."""

from __future__ import annotations

import json
from pathlib import Path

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


@pytest.mark.parametrize("member", ["n_y", "Params", "input_names", "dynamics"])
def test_a_plant_class_without_a_member_is_one_line_naming_it(tmp_path, monkeypatch, member):
    ns = {k: v for k, v in vars(Pendulum).items()
          if k != member and k not in ("__dict__", "__weakref__")}
    path = _mine(tmp_path, type("Mine", (), ns | {"name": "mine"}), monkeypatch)
    line = _one_line_error(_invoke("run", path, "-q"))
    assert line.startswith(f"{path}: plant.name: ") and f" {member}" in line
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
    assert _drawn_bounds((-float("inf"), 9.0), u) == [9.0]
    # the curves keep a tenth of the axis: 9 ranges (4.5 here) beyond the inputs at most
    assert _drawn_bounds((-41.0, 45.0), u) == [45.0]
    # the joint's ±4.5 beside the g = 1 variant's inputs (0 to 0.57 N m)
    assert _drawn_bounds((-4.5, 4.5), np.array([0.0, 0.57])) == [-4.5, 4.5]
    assert _drawn_bounds((-0.5, 0.5), np.empty(0)) == [-0.5, 0.5]


def test_a_figure_that_fails_keeps_the_metrics_and_says_so(tmp_path, monkeypatch):
    from bench import plots

    def broken(*args, **kw):
        raise ValueError("arange: cannot compute length")

    monkeypatch.setattr(plots, "plot_level", broken)
    path = _small(tmp_path, levels='["none", 4.5]')
    res = _invoke("run", path, "-q")
    assert res.exit_code == 0, res.output
    # one warning line per figure, in bench's form (not Python's two-line warning)
    said = [ln for ln in res.stderr.splitlines() if "figure not written" in ln]
    assert len(said) == 2 and all(ln.startswith("warning: ") for ln in said), res.stderr
    assert "UserWarning" not in res.stderr
    out = tmp_path / "out"
    assert len(pd.read_csv(out / "metrics.csv")) == 2
    meta = json.loads((out / "metrics.meta.json").read_text())
    assert set(meta["figures"]) == {"none", "±4.5"}
    assert all(v.startswith("failed: ValueError") for v in meta["figures"].values())


# --- item 11: bench solvers needs bounded levels and a controller that solves QPs ------------
def test_solvers_on_a_config_without_a_bounded_level_is_one_line(tmp_path):
    from tests.conftest import CONFIGS

    case_a = CONFIGS / "flexjoint_caseA.toml"
    line = _one_line_error(_invoke("solvers", case_a, "--out", tmp_path / "s"))
    assert line.startswith(f"{case_a}: constraints.levels: expected ") and "bounded" in line
    path = _small(tmp_path)
    line = _one_line_error(_invoke("solvers", path, "--out", tmp_path / "s"))
    assert line.startswith(f"{path}: constraints.levels: ")
    assert not (tmp_path / "s").exists()


def test_solvers_on_a_config_without_a_qp_controller_is_one_line(tmp_path):
    path = _small(tmp_path, levels="[4.5]", **{'"mpc_fl"': '"lqt_fl"', "p = 0.5\nN = 3\n"
                                               "Tp = 10.0\n": ""})
    line = _one_line_error(_invoke("solvers", path, "--out", tmp_path / "s"))
    assert line.startswith(f"{path}: controller: ") and "mpc_fl or mpc_tsf" in line
    assert not (tmp_path / "s").exists()


def test_solvers_uses_the_bounded_levels_of_a_config_with_some(tmp_path):
    path = _small(tmp_path, levels='["none", 4.5]')
    res = _invoke("solvers", path, "--out", tmp_path / "s", "--per-run", "2", "--jobs", "1")
    assert res.exit_code == 0, res.output
    solves = pd.read_csv(tmp_path / "s" / "solves.csv")
    assert set(solves.run) == {"small:mpc_fl__pm4.5"}


@pytest.mark.parametrize("where", ["file", "inside"])
def test_solvers_out_in_a_file_is_one_line_before_any_run(tmp_path, where):
    path = _small(tmp_path, levels="[4.5]")
    (tmp_path / "f").write_text("x")
    out = tmp_path / "f" if where == "file" else tmp_path / "f" / "sub"
    line = _one_line_error(_invoke("solvers", path, "--out", out))
    assert line.startswith("--out: expected a folder")


# --- item 12: hold-study and speed ------------------------------------------------------------
@pytest.mark.parametrize("dt", ["inf", "nan", "-0.01", "0", "0.3", "0.03"])
def test_hold_study_refuses_an_interval_it_cannot_use(tmp_path, dt):
    path = _small(tmp_path)
    line = _one_line_error(_invoke("hold-study", path, "--dt", "0.01", "--dt", dt))
    assert line.startswith("--dt: expected ")


def test_hold_study_takes_intervals_that_divide_t_final(tmp_path):
    path = _small(tmp_path)  # t_final = 0.2 s: 0.2 / 0.02 = 10.000000000000002 intervals
    res = _invoke("hold-study", path, "--dt", "0.02", "--dt", "0.2", "--csv", tmp_path / "h.csv")
    assert res.exit_code == 0, res.output
    df = pd.read_csv(tmp_path / "h.csv")
    assert sorted(set(df.dt)) == [0.02, 0.2] and len(df) == 4


@pytest.mark.parametrize("where", ["folder", "inside"])
def test_hold_study_csv_that_cannot_be_a_file_is_one_line(tmp_path, where):
    path = _small(tmp_path)
    (tmp_path / "f").write_text("x")
    csv = tmp_path if where == "folder" else tmp_path / "f" / "h.csv"
    line = _one_line_error(_invoke("hold-study", path, "--csv", csv))
    assert line.startswith("--csv: expected a file path")


@pytest.mark.parametrize("command", ["speed", "hold-study"])
def test_speed_and_hold_study_without_mpc_fl_name_the_controller(tmp_path, command):
    path = _small(tmp_path, **{'"mpc_fl"': '"lqt_fl"', "p = 0.5\nN = 3\nTp = 10.0\n": ""})
    line = _one_line_error(_invoke(command, path))
    assert line.startswith(f"{path}: controller: expected an mpc_fl controller")


@pytest.mark.parametrize("command", ["speed", "hold-study", "solvers"])
def test_a_missing_config_or_a_folder_is_one_line(tmp_path, command):
    line = _one_line_error(_invoke(command, tmp_path / "nope.toml"))
    assert "expected an existing config file" in line
    line = _one_line_error(_invoke(command, tmp_path))
    assert "not a folder" in line


# --- item 10: bench compare's --out, --configs and its cache ---------------------------------
def _no_runs(monkeypatch):
    from bench.studies import compare as cmp

    def refuse(*args, **kw):
        raise AssertionError("a run started")

    monkeypatch.setattr(cmp, "run_cases", refuse)


@pytest.mark.parametrize("where", ["file", "inside"])
def test_compare_out_in_a_file_is_one_line_before_any_run(tmp_path, monkeypatch, where):
    _no_runs(monkeypatch)
    (tmp_path / "f").write_text("x")
    out = tmp_path / "f" if where == "file" else tmp_path / "f" / "paper"
    res = _invoke("compare", "--study", "joint", "--no-variant", "--no-beyond", "--out", out)
    assert _one_line_error(res).startswith("--out: expected a folder")


@pytest.mark.parametrize("configs", ["nope", "f"])
def test_compare_configs_not_a_folder_is_one_line_before_any_run(tmp_path, monkeypatch,
                                                                   configs):
    _no_runs(monkeypatch)
    (tmp_path / "f").write_text("x")
    res = _invoke("compare", "--study", "joint", "--no-variant", "--no-beyond", "--configs",
                  tmp_path / configs, "--out", tmp_path / "paper")
    assert _one_line_error(res).startswith("--configs: expected an existing folder")


def test_compare_study_nope_is_one_line(tmp_path):
    res = _invoke("compare", "--study", "nope", "--out", tmp_path / "paper")
    assert _one_line_error(res).startswith("--study: expected joint, arm or all")


@pytest.fixture
def cache(tmp_path):
    """A config's saved runs, made by a first run_cases; returns (cfgs, cache, first)."""
    from bench.config import load
    from bench.studies import compare as cmp

    cfgs = {"small": load(_small(tmp_path, levels='["none", 4.5]'))}
    first = cmp.run_cases(cfgs, tmp_path / "runs", jobs=1)
    assert first["small"].ran_now and first["small"].reused == 0
    again = cmp.run_cases(cfgs, tmp_path / "runs", jobs=1)["small"]
    assert not again.ran_now and again.reused == 2  # intact: every run reused
    pd.testing.assert_frame_equal(again.metrics, first["small"].metrics)
    return cfgs, tmp_path / "runs", first["small"].metrics


_COLS = ["controller", "constraint", "output", "y_final", "rmse", "u_max", "run_key", "engine"]


@pytest.mark.parametrize("damage", ["not json {", "[1, 2]", '{"key": "x"}', "", "\x00\xff",
                                    "other key", "no rows", "no curves", "gone"])
def test_a_damaged_saved_run_is_a_miss_and_only_that_run_is_redone(cache, damage):
    from bench.studies import compare as cmp

    cfgs, where, first = cache
    runs = where / "small" / "runs"
    key = first.run_key.iloc[-1]  # the run at ±4.5
    path = runs / f"{key}.json"
    record = json.loads(path.read_text())
    if damage == "other key":
        path.write_text(json.dumps(record | {"key": first.run_key.iloc[0]}))
    elif damage == "no rows":
        path.write_text(json.dumps(record | {"rows": []}))
    elif damage == "no curves":  # a figure could not draw it
        (runs / f"{key}.curves.npz").unlink()
    elif damage == "gone":
        path.unlink()
    else:
        path.write_bytes(damage.encode("latin-1"))
    redone = cmp.run_cases(cfgs, where, jobs=1)["small"]
    assert redone.reused == 1 and [r.spec.key for r in redone.runs if not r.resumed] == [key]
    pd.testing.assert_frame_equal(redone.metrics[_COLS], first[_COLS])
    assert not cmp.run_cases(cfgs, where, jobs=1)["small"].ran_now  # the cache is whole again


def test_runs_saved_by_other_code_or_another_engine_are_not_reused(cache, monkeypatch):
    import dataclasses

    from bench import codekey
    from bench.studies import compare as cmp

    cfgs, where, first = cache
    monkeypatch.setattr(codekey, "code_key", lambda: "0123456789abcdef")
    redone = cmp.run_cases(cfgs, where, jobs=1)["small"]
    assert redone.reused == 0 and len(redone.runs) == 2
    pd.testing.assert_frame_equal(redone.metrics[_COLS], first[_COLS])
    assert not cmp.run_cases(cfgs, where, jobs=1)["small"].ran_now  # saved by this "code"
    python = {"small": dataclasses.replace(cfgs["small"], engine="python")}
    assert cmp.run_cases(python, where, jobs=1)["small"].reused == 0


def test_a_figure_draws_the_reused_runs_beside_the_redone_one(cache):
    from bench.studies import compare as cmp

    cfgs, where, first = cache
    (where / "small" / "runs" / f"{first.run_key.iloc[0]}.json").unlink()  # the unbounded run
    res = cmp.run_cases(cfgs, where, jobs=1)["small"]
    for b in cfgs["small"].levels:
        _, runs, *_ = cmp._level_task(where / "f.png", res, b, "")
        assert [label for label, _ in runs] == ["mpc_fl"] and len(runs[0][1].t) == 21


def test_warnings_come_when_the_config_is_read_and_the_hint_keeps_yes(tmp_path, monkeypatch):
    # the warnings came only after every run, so an interrupted sweep never showed them;
    # the interrupt hint dropped --yes, and the command it printed was then refused
    from bench import experiments

    def interrupted(*args, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(experiments, "run_sweep", interrupted)
    path = _small(tmp_path, levels="[4.5]")
    res = _invoke("run", path, "-q", "--yes")
    assert res.exit_code == 130
    lines = res.stderr.splitlines()
    assert lines[0].startswith(f"warning: {path}: constraints.levels[0]: ±4.5 cannot hold")
    assert lines[-1].startswith("interrupted: ") and "--yes --resume`" in lines[-1]


@pytest.mark.parametrize("verb", ["run", "robust"])
def test_ctrl_c_while_the_config_is_checked_is_one_line_and_writes_nothing(
        tmp_path, monkeypatch, verb):
    # a Ctrl-C before the first run (a big sweep's points being checked) ended bench with
    # exit 130 and not a word
    from bench import experiments
    from bench.studies import robust

    def interrupted(*args, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(experiments, "check", interrupted)
    monkeypatch.setattr(robust, "check", interrupted)
    path = _small(tmp_path, levels="[4.5]")
    if verb == "robust":
        path = Path(path)
        path.write_text(path.read_text() + "\n[robustness]\ndraws = 2\nseed = 1\n"
                        "[robustness.perturbations]\nK_10 = { params = { K = 0.1 } }\n")
    res = _invoke(verb, path, "-q", "--out", tmp_path / "out")
    assert res.exit_code == 130
    assert res.stderr.strip().startswith("interrupted before any run") and \
        len(res.stderr.strip().splitlines()) == 1 and "nothing was written" in res.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("verb", ["run", "robust"])
def test_ctrl_c_while_bench_starts_is_one_line_too(tmp_path, monkeypatch, verb):
    # the fork server and bench's imports come first, before the config is read: a
    # Ctrl-C there ended bench with exit 130 and not a word
    from bench import forkserver

    def interrupted(*args, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(forkserver, "start_workers_early", interrupted)
    path = _small(tmp_path, levels="[4.5]")
    res = _invoke(verb, path, "-q", "--out", tmp_path / "out", "--jobs", "2")
    assert res.exit_code == 130
    assert res.stderr.strip() == "interrupted before any run (bench was starting); nothing " \
        "was written"
    assert not (tmp_path / "out").exists()


def test_hold_study_csv_in_a_missing_or_read_only_folder_is_refused_before_any_run(tmp_path):
    # --csv /nonexistent/dir/x.csv made /nonexistent/dir; a read-only folder was a
    # traceback after the whole study
    path = _small(tmp_path, levels="[4.5]")
    res = _invoke("hold-study", path, "--dt", "0.01", "--csv", tmp_path / "no" / "dir" / "x.csv")
    assert res.exit_code == 2 and res.stderr.startswith("--csv: ") and "existing folder" in \
        res.stderr and len(res.stderr.splitlines()) == 1
    assert not (tmp_path / "no").exists()


def test_a_destination_in_a_read_only_folder_is_refused(tmp_path, monkeypatch):
    # root writes anywhere but on a read-only mount (EROFS), which a test cannot make: the
    # access check is told the folder is not writable, as access(2) says of such a mount
    import os

    path = _small(tmp_path, levels="[4.5]")
    ro = tmp_path / "ro"
    ro.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: False if str(p) == str(ro) and
                        mode == os.W_OK else real(p, mode))
    res = _invoke("hold-study", path, "--dt", "0.01", "--csv", ro / "x.csv")
    assert res.exit_code == 2 and "cannot: read-only" in res.stderr, res.stderr
    res = _invoke("run", path, "-q", "--out", ro / "out")
    assert res.exit_code == 2 and "cannot: read-only" in res.stderr, res.stderr
    assert not (ro / "out").exists()


def test_hold_study_refuses_a_dt_given_twice():
    from bench import config as cfg_mod
    from bench.errors import ConfigError
    from bench.studies import hold
    from tests.conftest import CONFIGS

    cfg = cfg_mod.load(CONFIGS / "flexjoint_caseB.toml")
    with pytest.raises(ConfigError, match="given once each"):
        hold.check_hold_study(cfg, (0.01, 0.005, 0.01))


def test_a_read_only_subfolder_of_out_is_refused_before_any_run(tmp_path, monkeypatch):
    # found after the first run was computed, leaving sweep.json and the lock file behind
    import os

    path = _small(tmp_path, levels="[4.5]")
    ts = tmp_path / "out" / "timeseries"
    ts.mkdir(parents=True)
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: False if str(p) == str(ts) and
                        mode == os.W_OK else real(p, mode))
    res = _invoke("run", path, "-q")
    assert res.exit_code == 2 and "timeseries/ can be written" in res.stderr, res.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["timeseries"]
