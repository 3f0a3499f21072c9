"""Files that explain themselves (issue 14): every column of metrics.csv and of the time series
in a schema with its unit and type, numeric bounds per input, an empty ``qp`` for controllers
that solve no QP, time series with the reference and no gap in the last row, and sweep keys
that keep the type the config gave them."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from types import SimpleNamespace

import pandas as pd
import pytest
from typer.testing import CliRunner

from bench import schema
from bench.cli import app
from bench.controllers import MpcFlParams
from bench.plants.flexjoint import FlexJointParams
from bench.results import METRIC_COLUMNS, read_metrics

runner = CliRunner()

JOINT = """
[experiment]
name = "explained"
dt = 0.01
t_final = 0.2
max_step = 0.0025
fl_hold = "v"
engine = "python"
timeseries = true
plots = false
output = "{out}"
[plant]
name = "flexjoint"
[reference]
y = 0.6
[[controller]]
name = "mpc_fl"
[[controller]]
name = "lqt_fl"
[[controller]]
name = "sdre"
[constraints]
levels = ["none", 4.5, [-1.0, 2.0]]
[sweep]
grid = {{ "mpc_fl.N" = [3, 4], "mpc_fl.Tp" = [50.0] }}
"""

ARM = """
[experiment]
name = "arm"
dt = 0.01
t_final = 0.1
fl_hold = "v"
engine = "python"
timeseries = true
plots = false
output = "{out}"
[plant]
name = "twolink"
[reference]
y = [0.5, 0.5]
[[controller]]
name = "lqt_fl"
Q = 150.0
form = "integral"
[[controller]]
name = "mpc_fl"
p = 0.9
N = 3
Tp = 15.0
Q = 150.0
[constraints]
levels = [{{ lo = [-3.0, -1.5], hi = [2.0, 1.5] }}, "none"]
"""


def run(tmp_path: Path, text: str, name: str) -> Path:
    out = tmp_path / name
    cfg = tmp_path / f"{name}.toml"
    cfg.write_text(text.format(out=out.as_posix()))
    res = runner.invoke(app, ["run", str(cfg), "--quiet", "--jobs", "1"])
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture(scope="module")
def joint(tmp_path_factory) -> Path:
    return run(tmp_path_factory.mktemp("joint"), JOINT, "joint")


@pytest.fixture(scope="module")
def arm(tmp_path_factory) -> Path:
    return run(tmp_path_factory.mktemp("arm"), ARM, "arm")


#: What a cell of each Frictionless type looks like (an empty cell is a missing value).
CELL = {"integer": re.compile(r"-?\d+"), "boolean": re.compile(r"True|False|true|false"),
        "number": re.compile(r"-?(\d+(\.\d*)?|\.\d+)([eE][-+]?\d+)?|-?inf", re.IGNORECASE)}


def check_cells(csv: Path, fields: list[dict]) -> pd.DataFrame:
    """Assert that ``csv``'s columns are the fields, in order, and each cell is of its type."""
    raw = pd.read_csv(csv, dtype=str, keep_default_na=False)
    assert list(raw.columns) == [f["name"] for f in fields]
    for f in fields:
        assert set(f) == {"name", "type", "unit", "description"} and f["description"]
        pattern = CELL.get(f["type"])
        if pattern is None:
            assert f["type"] == "string", f
            continue
        bad = [c for c in raw[f["name"]] if c and not pattern.fullmatch(c)]
        assert not bad, (f["name"], f["type"], bad[:3])
    return raw


def test_metrics_schema_lists_every_column_with_its_type_and_unit(joint):
    meta = json.loads((joint / "metrics.schema.json").read_text(encoding="utf-8"))
    raw = check_cells(joint / "metrics.csv", meta["fields"])
    fields = {f["name"]: f for f in meta["fields"]}
    # the paper's units of the joint: the link angle in rad, the torque in N m
    for col, unit in [("overshoot", "rad"), ("rmse", "rad"), ("y_final", "rad"),
                      ("u_min", "N m"), ("u_max", "N m"), ("u_lower", "N m"), ("dt", "s"),
                      ("rise_time_s", "s"), ("compute_per_step_us", "µs"), ("status", ""),
                      ("mpc_fl.Tp", "s"), ("mpc_fl.N", "")]:
        assert fields[col]["unit"] == unit, col
    for col, dtype in METRIC_COLUMNS.items():
        assert fields[col]["type"] == {"string": "string", "float64": "number",
                                       "int64": "integer"}[dtype], col
    assert fields["mpc_fl.N"]["type"] == "integer" and fields["mpc_fl.Tp"]["type"] == "number"
    # 3 controllers at 3 levels, mpc_fl at 2 points: 12 runs, one output; the key is unique
    assert len(raw) == 12 and not raw.duplicated(meta["primaryKey"]).any()
    ts = json.loads((joint / "timeseries.schema.json").read_text(encoding="utf-8"))["fields"]
    for p in sorted((joint / "timeseries").glob("*.csv")):
        check_cells(p, ts)
    units = {f["name"]: f["unit"] for f in ts}
    assert units["q1"] == "rad" and units["q1_dot"] == "rad/s" and units["r_q1"] == "rad"
    assert units["u"] == "N m" and units["v_u"] == "rad/s^4" and units["t"] == "s"


def test_every_metric_column_has_a_meaning():
    assert set(schema.METRIC_FIELDS) == set(METRIC_COLUMNS)


def test_a_plant_without_units_gets_none_and_says_so():
    plant = SimpleNamespace(name="mine", n_u=1, state_names=("a", "b"), input_names=("f",),
                            output_names=("a",))
    cfg = SimpleNamespace(plant="mine", controllers=())
    fields = {f["name"]: f for f in schema.metrics_fields(
        cfg, plant, {c: d for c, d in METRIC_COLUMNS.items()})}
    assert fields["overshoot"]["unit"] == "" and "declares no unit" in \
        fields["overshoot"]["description"]
    assert fields["dt"]["unit"] == "s"
    ts = {f["name"]: f for f in schema.timeseries_fields(plant)}
    assert ts["a"]["unit"] == "" and "declares no unit" in ts["a"]["description"]
    assert ts["t"]["unit"] == "s"


def test_parameter_units_come_from_the_docstrings():
    assert schema.param_doc(MpcFlParams, "Tp")[0] == "s"
    assert schema.param_doc(MpcFlParams, "p")[0] == "1/s"
    assert schema.param_doc(MpcFlParams, "Q")[0] == ""  # ``chi = [z'; e]`` is no unit
    assert schema.param_doc(FlexJointParams, "K")[0] == "N m/rad"


def test_numeric_bounds_match_the_config_siso(joint):
    df = read_metrics(joint / "metrics.csv")
    assert (df["input"] == "u").all()
    bounds = {"none": (-math.inf, math.inf), "±4.5": (-4.5, 4.5), "[-1, 2]": (-1.0, 2.0)}
    for label, (lo, hi) in bounds.items():
        rows = df[df["constraint"] == label]
        assert len(rows) == 4 and (rows["u_lower"] == lo).all() and (rows["u_upper"] == hi).all()


def test_numeric_bounds_match_the_config_mimo(arm):
    df = read_metrics(arm / "metrics.csv")
    b = df[df["constraint"] != "none"]
    assert set(b["constraint"]) == {"[-3, 2]/±1.5"}
    got = {(r.controller, r.output): (r.input, r.u_lower, r.u_upper) for r in b.itertuples()}
    for c in ("lqt_fl", "mpc_fl"):
        assert got[c, "theta1"] == ("u1", -3.0, 2.0)
        assert got[c, "theta2"] == ("u2", -1.5, 1.5)
    assert (df[df["constraint"] == "none"]["u_upper"] == math.inf).all()
    # the applied input stays within the numeric bounds, as the file says
    assert (b["u_min"] >= b["u_lower"] - 1e-9).all() and (b["u_max"] <= b["u_upper"] + 1e-9).all()
    for ts in b["timeseries"]:
        series = pd.read_csv(arm / ts)
        assert (series["u1_lower"] == -3.0).all() and (series["u2_upper"] == 1.5).all()
        assert (series["r_theta1"] == 0.5).all() and (series["r_theta2"] == 0.5).all()


def test_time_series_have_the_reference_and_no_gap_at_the_end(joint):
    df = read_metrics(joint / "metrics.csv")
    for r in df.itertuples():
        series = pd.read_csv(joint / r.timeseries)
        assert len(series) == 21 and series["t"].iloc[-1] == pytest.approx(0.2)
        assert (series["r_q1"] == 0.6).all()
        assert (series["u_lower"] == r.u_lower).all() and (series["u_upper"] == r.u_upper).all()
        last, before = series.iloc[-1], series.iloc[-2]
        empty = [c for c in series.columns if series[c].isna().all()]
        assert last.drop(empty).notna().all(), r.timeseries
        # SDRE has no new input v: its column is empty in every row, the others in none
        assert empty == (["v_u"] if r.controller == "sdre" else [])
        held = ["u_cmd", "u", "u_law_min", "u_law_max", "u_clip_share"]
        assert (last[held] == before[held]).all()  # the last interval's input held to t_n
        assert list(series["controller_step"]) == [1] * 20 + [0]
        assert last["compute_us"] == 0 and last["qp_iterations"] == 0
        assert (series["y_q1"].iloc[-1] == pytest.approx(r.y_final))


def test_sweep_keys_keep_their_types(joint):
    raw = pd.read_csv(joint / "metrics.csv", dtype=str, keep_default_na=False)
    mpc = raw[raw["controller"] == "mpc_fl"]
    assert sorted(set(mpc["mpc_fl.N"])) == ["3", "4"]  # not 3.0
    assert set(raw[raw["controller"] != "mpc_fl"]["mpc_fl.N"]) == {""}  # not its parameter
    df = read_metrics(joint / "metrics.csv")
    assert str(df["mpc_fl.N"].dtype) == "Int64" and str(df["mpc_fl.Tp"].dtype) == "float64"
    stamp = json.loads((joint / "sweep.json").read_text())
    assert stamp["sweep"] == [{"mpc_fl.N": 3, "mpc_fl.Tp": 50.0},
                              {"mpc_fl.N": 4, "mpc_fl.Tp": 50.0}]
    assert [type(p["mpc_fl.N"]) for p in stamp["sweep"]] == [int, int]
    assert all(type(p["mpc_fl.Tp"]) is float for p in stamp["sweep"])


def test_qp_is_empty_for_controllers_that_solve_none(joint, arm):
    for out in (joint, arm):
        df = pd.read_csv(out / "metrics.csv", dtype=str, keep_default_na=False)
        qp = dict(zip(df["controller"], df["qp"]))
        assert qp["mpc_fl"] == "hildreth" and qp["lqt_fl"] == ""
        if "sdre" in qp:
            assert qp["sdre"] == ""


def test_a_plant_whose_units_do_not_fit_its_signals_is_refused_before_any_run(tmp_path,
                                                                              monkeypatch):
    # units of the wrong length failed after every run, in the middle of writing the files
    from bench.plants import PLANTS
    from bench.plants.flexjoint import FlexJoint

    for bad, said in ((("rad",), "state_units: one unit per state name (4), got 1"),
                      ("rad", "state_units: a tuple of strings"),
                      ((1, None, "rad", "rad/s"), "state_units: a tuple of strings")):
        monkeypatch.setitem(PLANTS, "flexjoint", type("Odd", (FlexJoint,),
                                                      {"state_units": bad}))
        out = tmp_path / "o"
        path = tmp_path / "c.toml"
        path.write_text(JOINT.format(out=out.as_posix()))
        res = runner.invoke(app, ["run", str(path), "-q"])
        assert res.exit_code == 2, res.output
        assert said in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
        assert not out.exists()


def test_resumed_time_series_of_an_older_layout_are_said(tmp_path):
    out = tmp_path / "o"
    path = tmp_path / "c.toml"
    path.write_text(JOINT.format(out=out.as_posix()).replace('"sdre"', '"lqt_fl"\nlabel = "b"'))
    assert runner.invoke(app, ["run", str(path), "-q"]).exit_code == 0
    res = runner.invoke(app, ["run", str(path), "-q", "--resume"])
    assert res.exit_code == 0 and "older bench" not in res.stderr, res.stderr
    first = sorted((out / "timeseries").glob("*.csv"))[0]
    lines = first.read_text().splitlines()  # as an older bench wrote it: no reference
    cols = lines[0].split(",")
    drop = cols.index("r_q1")
    first.write_text("\n".join(",".join(c for k, c in enumerate(ln.split(",")) if k != drop)
                               for ln in lines) + "\n")
    res = runner.invoke(app, ["run", str(path), "-q", "--resume"])
    assert res.exit_code == 0, res.output
    assert ("warning: 1 resumed run(s) have time series from an older bench, without columns "
            "that timeseries.schema.json lists; --overwrite runs them again") in res.stderr
