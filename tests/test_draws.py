"""Seeded parameter draws (issue 15, item 2, first part): the ``[robustness]`` table.

Each claim is checked against something computed apart: a draw against the same draw in a
fresh process and in a plan of another length, the drawn values against their
distribution's mean and spread, a draw's run against a plain run with the drawn plant and
the nominal ``[model]`` (bit for bit), ``--jobs 1`` against ``--jobs 2``, bad input
against the CLI. The runs are 1 s of simulated time on the flexible joint.
"""

from __future__ import annotations

import csv
import dataclasses
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from bench import config, experiments, sampling
from bench.cli import app
from bench.plants import PLANTS
from bench.results import read_metrics
from tests.conftest import assert_refused

runner = CliRunner()

TEXT = """
[experiment]
name = "draws"
dt = 0.01
t_final = 1.0
output = "{out}"
timeseries = false
plots = false

[plant]
name = "flexjoint"
params = {{ {plant} }}
x0 = [0.0, 0.0, 0.0, 0.0]
{model}
[reference]
y = 0.6

[[controller]]
name = "lqt_fl"
Q = 1.0
R = 1.0

[[controller]]
name = "sdre"
Q = 1.0
R = 1.0
{robustness}"""
ROBUST = "\n[robustness]\ndraws = {draws}\nseed = 7\nparams = {{ K = 0.2, M = 0.1 }}\n"
TIMING = ("compile_s", "compute_time_s", "compute_per_step_us", "compute_p90_us", "engine")
DRAWN = ("draw", "seed", "plant.K", "model.K", "plant.M", "model.M")


def _path(tmp_path, robustness=ROBUST.format(draws=3), model="", name="c.toml",
          plant="K = 100.0, M = 1.0", out="out"):
    path = tmp_path / name
    path.write_text(TEXT.format(out=(tmp_path / out).as_posix(), model=model,
                                robustness=robustness, plant=plant))
    return path


def _plan(**kw):
    params = kw.pop("params", (("K", 0.2), ("M", 0.1)))
    return sampling.Plan(kw.pop("draws", 3), kw.pop("seed", 7),
                         kw.pop("distribution", "uniform"), params)


NOMINAL = PLANTS["flexjoint"].Params()


def test_a_draw_depends_on_its_seed_and_index_alone(tmp_path):
    five = config.load(_path(tmp_path, ROBUST.format(draws=5), name="five.toml"))
    three = config.load(_path(tmp_path, ROBUST.format(draws=3), name="three.toml"))
    assert [p for p, _ in five.points[:3]] == [p for p, _ in three.points]
    assert len({p for p, _ in five.points}) == 5
    plan = _plan(draws=5)
    backwards = [sampling.drawn(plan, NOMINAL, d) for d in reversed(range(5))][::-1]
    assert backwards == [sampling.drawn(plan, NOMINAL, d) for d in range(5)]
    assert [dict(p)["plant.K"] for p, _ in five.points] == [b["K"] for b in backwards]
    code = ("from bench import sampling; from bench.plants import PLANTS; "
            "p = sampling.Plan(5, 7, 'uniform', (('K', 0.2), ('M', 0.1))); "
            "print(repr([sampling.drawn(p, PLANTS['flexjoint'].Params(), d) "
            "for d in (4, 0, 2)]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == repr([backwards[d] for d in (4, 0, 2)])
    # another seed, other numbers; the model keeps the nominal values at every draw
    assert sampling.drawn(_plan(seed=8), NOMINAL, 0) != backwards[0]
    for point, c in five.points:
        assert c.model_params == NOMINAL and c.plant_params.K == dict(point)["plant.K"]
        assert c.draw == {"seed": 7, "index": dict(point)["draw"]}


@pytest.mark.parametrize("distribution", ["uniform", "normal"])
def test_the_drawn_values_have_their_distribution(distribution):
    """Over 2000 draws: the mean within 4 standard errors of the nominal, the spread 5 %."""
    n, s = 2000, 0.2
    plan = _plan(draws=n, distribution=distribution, params=(("K", s),))
    rel = np.array([sampling.drawn(plan, NOMINAL, d)["K"] for d in range(n)]) / 100.0 - 1
    sd = s / np.sqrt(3) if distribution == "uniform" else s
    assert abs(rel.mean()) < 4 * sd / np.sqrt(n)
    assert abs(rel.std(ddof=1) / sd - 1) < 0.05
    if distribution == "uniform":
        assert rel.min() >= -s and rel.max() <= s and rel.min() < -0.99 * s < 0.99 * s < rel.max()
    else:
        assert rel.min() < -2 * s and rel.max() > 2 * s  # unbounded, as drawn


def test_a_draw_runs_as_the_drawn_plant_against_the_nominal_model(tmp_path):
    cfg = config.load(_path(tmp_path))
    pairs = [(c, s) for c, s in experiments.plan_runs(cfg) if s.controller.name == "lqt_fl"]
    c, spec = pairs[1]
    point = dict(spec.point)
    assert point["draw"] == 1 and point["model.K"] == 100.0 != point["plant.K"]
    plain = config.load(_path(tmp_path, "", "[model]\nparams = { K = 100.0, M = 1.0 }\n",
                              "plain.toml", f"K = {point['plant.K']!r}, "
                              f"M = {point['plant.M']!r}", "plain"))
    assert plain.plant_params == c.plant_params and plain.model_params == NOMINAL
    (pc, ps), _ = experiments.plan_runs(plain)
    a, b = experiments.run_one(c, spec), experiments.run_one(pc, ps)
    assert a.trajectory.engine == b.trajectory.engine == "compiled"
    assert a.trajectory.status == b.trajectory.status
    for f in ("x", "y", "u"):
        assert np.array_equal(getattr(a.trajectory, f), getattr(b.trajectory, f)), f
    skip = TIMING + DRAWN + ("run_key",)
    assert [{k: v for k, v in r.items() if k not in skip} for r in a.rows] == \
        [{k: v for k, v in r.items() if k not in skip} for r in b.rows]
    assert spec.key != ps.key  # the draw's seed and index are in its key


def _rows(path):
    with open(path, newline="") as fh:
        return [{k: v for k, v in r.items() if k not in TIMING + ("wall_s",)}
                for r in csv.DictReader(fh)]


def test_jobs_1_and_2_agree_and_resume_reruns_nothing(tmp_path):
    path = _path(tmp_path)
    one, two = tmp_path / "one", tmp_path / "two"
    for out, jobs in ((one, "1"), (two, "2")):
        res = runner.invoke(app, ["run", str(path), "-q", "--jobs", jobs, "--out", str(out)])
        assert res.exit_code == 0, res.output
    assert _rows(one / "metrics.csv") == _rows(two / "metrics.csv")
    assert len(_rows(one / "metrics.csv")) == 6  # 3 draws x 2 controllers
    df = read_metrics(one / "metrics.csv")
    for k in ("plant.K", "model.K", "plant.M", "model.M"):
        assert df[k].dtype == "float64", (k, df[k].dtype)
    assert str(df["draw"].dtype) == "Int64" and sorted(set(df["draw"])) == [0, 1, 2]
    assert len(set(df["run_key"])) == 6
    res = runner.invoke(app, ["run", str(path), "-q", "--jobs", "2", "--out", str(two),
                              "--resume"])
    assert res.exit_code == 0 and "6 resumed" in res.output, res.output


def test_a_normal_draw_that_is_not_physical_fails_its_runs_and_the_rest_run(tmp_path):
    text = "\n[robustness]\ndraws = 4\nseed = 7\ndistribution = \"normal\"\n" \
           "params = { M = 3.0 }\n"
    cfg = config.load(_path(tmp_path, text))
    values = [dict(p)["plant.M"] for p, _ in cfg.points]
    assert any(v < 0 for v in values) and any(v > 0 for v in values), values
    results = experiments.run_many(experiments.plan_runs(cfg))
    for r in results:
        m = dict(r.spec.point)["plant.M"]
        if m < 0:
            assert r.status.startswith(f"failed: drawn plant.M = {m!r} is not physical"), \
                r.status
            assert r.rows[0]["plant.M"] == m
        else:
            assert not r.status.startswith("failed"), r.status
    assert len({r.spec.key for r in results}) == len(results)


@pytest.mark.parametrize("body,key,word", [
    ("draws = 3\nseed = 7\nparams = { K = 0.1 }\nspread = 2", "robustness.spread",
     "unknown key"),
    ("draws = 3\nseed = 7\nparams = { KK = 0.1 }", "robustness.params.KK", "unknown key"),
    ("draws = 3\nseed = 7\nparams = { K = -0.1 }", "robustness.params.K", "non-negative"),
    ("draws = 0\nseed = 7\nparams = { K = 0.1 }", "robustness.draws", "at least 1"),
    ("draws = 2.5\nseed = 7\nparams = { K = 0.1 }", "robustness.draws", "integer"),
    ("draws = 3\nseed = 7.5\nparams = { K = 0.1 }", "robustness.seed", "integer"),
    ("draws = 3\nseed = \"x\"\nparams = { K = 0.1 }", "robustness.seed", "integer"),
    ("draws = 3\nseed = 7\ndistribution = \"cauchy\"\nparams = { K = 0.1 }",
     "robustness.distribution", "'uniform', 'normal'"),
    ("draws = 3\nseed = 7\nparams = { K = 1.0 }", "robustness.params.K",
     "a relative spread below 1 (K would reach 0)"),
    ("draws = 3\nseed = 7\nparams = { K = 0.1 }\n[sweep]\ngrid = { \"plant.K\" = [90.0] }",
     "sweep.grid.plant.K", "[robustness] does not set"),
])
def test_bad_robustness_is_one_line_exit_2_and_writes_nothing(tmp_path, body, key, word):
    path = _path(tmp_path, f"\n[robustness]\n{body}\n", name="bad.toml")
    res = runner.invoke(app, ["run", str(path), "-q"])
    assert_refused(res, path, key, word, tmp_path / "out")


def test_a_sweep_runs_at_every_draw(tmp_path):
    text = ROBUST.format(draws=2) + "\n[sweep]\ngrid = { \"lqt_fl.R\" = [1.0, 2.0] }\n"
    cfg = config.load(_path(tmp_path, text))
    pts = [dict(p) for p, _ in cfg.points]
    assert [(p["lqt_fl.R"], p["draw"]) for p in pts] == [(1.0, 0), (1.0, 1), (2.0, 0),
                                                         (2.0, 1)]
    assert pts[0]["plant.K"] == pts[2]["plant.K"] != pts[1]["plant.K"]
    pairs = experiments.plan_runs(cfg)
    assert len(pairs) == 6  # sdre's runs at lqt_fl.R = 2.0 are those at 1.0
    assert dataclasses.asdict(cfg.points[3][1].model_params) == dataclasses.asdict(NOMINAL)


def test_the_estimate_counts_the_draws_and_refuses_too_many_before_drawing(tmp_path):
    from bench import workload

    cfg = config.load(_path(tmp_path, ROBUST.format(draws=3)))
    assert workload.estimate(cfg).runs == len(experiments.plan_runs(cfg)) == 6
    path = _path(tmp_path, ROBUST.format(draws=10**7), name="many.toml")
    res = runner.invoke(app, ["run", str(path), "-q"])
    assert res.exit_code == 2 and "robustness.draws" in res.stderr, res.output
    assert not (tmp_path / "out").exists()
