"""Sweeps that survive: grid points and run keys, parallel and distributed runs that equal
serial ones, kill-and-resume, divergence and QP failures as data, a guarded output folder."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from bench import config as cfg_mod
from bench import qp as qp_mod
from bench.cli import app
from bench.controllers import MpcFlParams
from bench.experiments import plan_runs, run_sweep
from bench.results import METRIC_COLUMNS, RUN_DEPENDENT
from tests.conftest import ROOT

runner = CliRunner()
#: The only columns allowed to differ between two runs of the same config.
COMPUTE = list(RUN_DEPENDENT)


def sweep_config(tmp_path: Path, out: str = "o", t_final: float = 1.0, extra: str = "",
                 timeseries: bool = False,
                 grid: str = '{ "mpc_fl.p" = [0.3, 0.5], "mpc_fl.N" = [3, 4], '
                             '"plant.K" = [50.0, 100.0] }') -> Path:
    path = tmp_path / f"{out}.toml"
    path.write_text(f"""
[experiment]
name = "sw"
dt = 0.01
t_final = {t_final}
output = "{(tmp_path / out).as_posix()}"
timeseries = {str(timeseries).lower()}
plots = false
{extra}
[plant]
name = "flexjoint"
[reference]
y = 0.6
[[controller]]
name = "mpc_fl"
[[controller]]
name = "lqt_fl"
[constraints]
levels = ["none", 1.0]
[sweep]
grid = {grid}
""")
    return path


def without_compute(path: Path) -> bytes:
    """Return ``metrics.csv`` without its compute-time columns, as bytes."""
    df = pd.read_csv(path, dtype=str, keep_default_na=False)
    assert set(COMPUTE) <= set(df.columns)
    buf = io.StringIO()
    df.drop(columns=COMPUTE).to_csv(buf, index=False)
    return buf.getvalue().encode()


def same_series(a: Path, b: Path) -> bool:
    """Whether two time-series files agree apart from the controller's wall time."""
    x, y = (pd.read_csv(p, dtype=str).drop(columns=["compute_us"]) for p in (a, b))
    return x.equals(y)


def test_grid_is_the_product_and_keys_are_stable(tmp_path):
    cfg = cfg_mod.load(sweep_config(tmp_path))
    runs = plan_runs(cfg)
    # mpc_fl: 2 p x 2 N x 2 K x 2 levels; lqt_fl does not depend on p, N: 2 K x 2 levels
    assert len(runs) == 16 + 4
    keys = [s.key for _, s in runs]
    assert len(set(keys)) == len(keys)
    # the same settings give the same key, whatever the sweep around them
    cases = sweep_config(tmp_path, "c", grid='{ "mpc_fl.p" = [0.5] }').read_text().replace(
        'grid = { "mpc_fl.p" = [0.5] }',
        'cases = [{ "mpc_fl.p" = 0.5, "mpc_fl.N" = 4, "plant.K" = 100.0 }]')
    (tmp_path / "c.toml").write_text(cases)
    other = {(s.controller.label, s.bounds.label): s.key
             for _, s in plan_runs(cfg_mod.load(tmp_path / "c.toml"))}
    assert other[("mpc_fl", "±1")] in keys and other[("lqt_fl", "none")] in keys
    # and a different setting a different key
    assert other[("mpc_fl", "±1")] != other[("mpc_fl", "none")]


@pytest.mark.parametrize("text,key", [
    ('{ "mpc_fl.p" = [0.3, -0.5] }', "sweep.grid.mpc_fl.p"),
    ('{ "mpc_fl.NN" = [3] }', "sweep.grid.mpc_fl.NN"),
    ('{ "mpc_fl.p" = [] }', "sweep.grid.mpc_fl.p"),
    ('{ "nosuch.p" = [1.0] }', "sweep.grid.nosuch.p"),
    ('{ "plant.K" = ["stiff"] }', "sweep.grid.plant.K"),
])
def test_bad_sweeps_name_the_sweep_key(tmp_path, text, key):
    path = sweep_config(tmp_path, grid=text)
    res = runner.invoke(app, ["run", str(path), "-q"])
    assert res.exit_code == 2
    line = res.stderr.strip()
    assert "\n" not in line and line.startswith(f"{path}: {key}")
    assert not (tmp_path / "o").exists()


def test_jobs_2_equals_jobs_1_row_for_row_and_runs_are_deterministic(tmp_path):
    path = sweep_config(tmp_path)
    for out, jobs in (("j1", 1), ("j2", 2), ("j1b", 1)):
        res = runner.invoke(app, ["run", str(path), "-q", "--jobs", str(jobs), "--out",
                                  str(tmp_path / out)])
        assert res.exit_code == 0, res.output
    a, b, c = (without_compute(tmp_path / o / "metrics.csv") for o in ("j1", "j2", "j1b"))
    assert a == b == c
    df = pd.read_csv(tmp_path / "j1" / "metrics.csv")
    assert list(df.columns[:len(METRIC_COLUMNS)]) == list(METRIC_COLUMNS)
    assert list(df.columns[len(METRIC_COLUMNS):]) == ["mpc_fl.p", "mpc_fl.N", "plant.K"]
    assert len(df) == 20 and df.run_key.is_unique


def test_a_dask_local_cluster_gives_the_serial_results(tmp_path):
    distributed = pytest.importorskip("distributed")
    path = sweep_config(tmp_path)
    assert runner.invoke(app, ["run", str(path), "-q", "--jobs", "1", "--out",
                               str(tmp_path / "serial")]).exit_code == 0
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        res = runner.invoke(app, ["run", str(path), "-q", "--scheduler",
                                  cluster.scheduler_address, "--out", str(tmp_path / "dask")])
    assert res.exit_code == 0, res.output
    assert without_compute(tmp_path / "dask" / "metrics.csv") == \
        without_compute(tmp_path / "serial" / "metrics.csv")


def test_without_a_scheduler_nothing_of_dask_is_imported(tmp_path):
    path = sweep_config(tmp_path, grid='{ "mpc_fl.p" = [0.5] }')
    code = ("import sys; from typer.testing import CliRunner; from bench.cli import app; "
            f"r = CliRunner().invoke(app, ['run', {str(path)!r}, '-q', '--jobs', '1']); "
            "assert r.exit_code == 0, r.output; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('dask', 'distributed')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_an_unreachable_scheduler_is_a_one_line_error(tmp_path):
    pytest.importorskip("distributed")
    path = sweep_config(tmp_path, grid='{ "mpc_fl.p" = [0.5] }')
    res = runner.invoke(app, ["run", str(path), "-q", "--scheduler", "tcp://127.0.0.1:9"])
    assert res.exit_code == 2
    assert res.stderr.strip().startswith("--scheduler: expected the address")
    assert not (tmp_path / "o" / "sweep.json").exists()


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT])
def test_a_killed_sweep_resumes_to_the_uninterrupted_result(tmp_path, sig):
    # 52 runs of 3 s (48 of MPC-FL, 4 of LQT-FL, which the grid does not vary); the sweep
    # is killed (a real signal to the real process group) once a few runs are saved,
    # then resumed
    path = sweep_config(tmp_path, t_final=3.0, timeseries=True,
                        grid='{ "mpc_fl.p" = [0.3, 0.4, 0.5, 0.6], "mpc_fl.N" = [3, 4, 5], '
                             '"plant.K" = [50.0, 100.0] }')
    n_runs = len(plan_runs(cfg_mod.load(path)))
    assert n_runs == 52
    out = tmp_path / "o"
    # a shell that started the tests in the background may have left SIGINT ignored, and a
    # Python started so installs no handler for it: give the sweep the default disposition
    proc = subprocess.Popen([sys.executable, "-m", "bench.cli", "run", str(path), "-q",
                             "--jobs", "2"], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    t0 = time.time()
    while time.time() - t0 < 120:
        if out.is_dir() and len(list((out / "runs").glob("*.json"))) >= 5:
            break
        if proc.poll() is not None:
            pytest.fail(f"the sweep ended before it could be killed: {proc.stderr.read()}")
        time.sleep(0.02)
    os.killpg(proc.pid, sig)
    rc = proc.wait(timeout=60)
    saved = len(list((out / "runs").glob("*.json")))
    assert 5 <= saved < n_runs
    assert not (out / "metrics.csv").exists()
    if sig == signal.SIGINT:
        assert rc == 130
        assert b"--resume" in proc.stderr.read()
    # no file is torn: every saved run reads back whole, with its time series beside it
    import json

    for p in (out / "runs").glob("*.json"):
        rec = json.loads(p.read_text())
        assert rec["key"] == p.stem and len(rec["rows"]) == 1
        assert (out / "timeseries" / f"{rec['run']}.csv").exists()
    res = runner.invoke(app, ["run", str(path), "-q", "--jobs", "2", "--resume"])
    assert res.exit_code == 0, res.output
    assert f"{saved} resumed" in res.output
    assert not list(out.rglob("*.tmp"))
    whole = runner.invoke(app, ["run", str(path), "-q", "--jobs", "2", "--out",
                                str(tmp_path / "whole")])
    assert whole.exit_code == 0
    assert without_compute(out / "metrics.csv") == \
        without_compute(tmp_path / "whole" / "metrics.csv")
    for p in (tmp_path / "whole" / "timeseries").glob("*.csv"):
        assert same_series(out / "timeseries" / p.name, p)


def test_every_setting_that_shapes_a_run_changes_its_key(tmp_path):
    import copy

    from bench.sweep import run_key

    cfg = cfg_mod.load(sweep_config(tmp_path, grid='{ "mpc_fl.p" = [0.5] }'))
    base = cfg.points[0][1].resolved()
    key = run_key(base, "mpc_fl", "±1")
    changes = {"dt": 0.005, "t_final": 2.0, "max_step": 0.001, "clip_step": 0.001,
               "switch_step": 0.0005, "state_limit": 10.0, "fl_hold": "u", "reference": [0.5],
               "settling_band": 0.05, "rise_limits": [0.05, 0.95]}
    for k, v in changes.items():
        r = copy.deepcopy(base)
        r[k] = v
        assert run_key(r, "mpc_fl", "±1") != key, k
    for path, v in ((("plant", "params", "K"), 99.0), (("plant", "x0"), [0.1, 0, 0, 0]),
                    (("controllers", 0, "params", "p"), 0.6),
                    (("controllers", 0, "qp"), "osqp"),
                    (("controllers", 0, "qp_options"), {"max_iter": 5}),
                    (("levels", 1, "u_max"), [2.0])):
        r = copy.deepcopy(base)
        d = r
        for p in path[:-1]:
            d = d[p]
        d[path[-1]] = v
        assert run_key(r, "mpc_fl", "±1") != key, path
    # and what does not shape it does not
    r = copy.deepcopy(base)
    r.update(name="other", output="elsewhere")
    assert run_key(r, "mpc_fl", "±1") == key


def test_resuming_after_another_config_keeps_each_runs_own_files(tmp_path):
    a = sweep_config(tmp_path, grid='{ "mpc_fl.p" = [0.3] }', timeseries=True)
    b = tmp_path / "b.toml"
    b.write_text(a.read_text().replace("[0.3]", "[0.8]"))
    for path, flag in ((a, []), (b, ["--resume"]), (a, ["--resume"])):
        res = runner.invoke(app, ["run", str(path), "-q", "--jobs", "1", *flag])
        assert res.exit_code == 0, res.output
    fresh = tmp_path / "fresh"
    assert runner.invoke(app, ["run", str(a), "-q", "--jobs", "1", "--out",
                               str(fresh)]).exit_code == 0
    assert without_compute(tmp_path / "o" / "metrics.csv") == \
        without_compute(fresh / "metrics.csv")
    df = pd.read_csv(tmp_path / "o" / "metrics.csv")
    for ts in df.timeseries:
        assert same_series(tmp_path / "o" / ts, fresh / ts)


def test_a_run_saved_before_a_result_column_existed_resumes_with_its_default(tmp_path):
    import json

    path = sweep_config(tmp_path, grid='{ "mpc_fl.p" = [0.3, 0.8] }')
    assert runner.invoke(app, ["run", str(path), "-q", "--jobs", "1"]).exit_code == 0
    before = without_compute(tmp_path / "o" / "metrics.csv")
    saved = sorted((tmp_path / "o" / "runs").glob("*.json"))
    for p in saved:  # as a run saved before `fallbacks` was a column
        record = json.loads(p.read_text())
        for row in record["rows"]:
            del row["fallbacks"]
        p.write_text(json.dumps(record))
    res = runner.invoke(app, ["run", str(path), "-q", "--jobs", "1", "--resume"])
    assert res.exit_code == 0 and f"{len(saved)} resumed" in res.output, res.output
    assert without_compute(tmp_path / "o" / "metrics.csv") == before


def test_another_configs_folder_is_not_overwritten(tmp_path):
    a = sweep_config(tmp_path, grid='{ "mpc_fl.p" = [0.5] }')
    assert runner.invoke(app, ["run", str(a), "-q", "--jobs", "1"]).exit_code == 0
    assert runner.invoke(app, ["run", str(a), "-q", "--jobs", "1"]).exit_code == 0  # same
    before = (tmp_path / "o" / "metrics.csv").read_bytes()
    b = tmp_path / "b.toml"
    b.write_text(a.read_text().replace("[0.5]", "[0.7]"))
    res = runner.invoke(app, ["run", str(b), "-q", "--jobs", "1"])
    assert res.exit_code == 2
    assert res.stderr.strip().startswith(f"{b}: experiment.output: expected a folder without")
    assert (tmp_path / "o" / "metrics.csv").read_bytes() == before
    assert runner.invoke(app, ["run", str(b), "-q", "--jobs", "1",
                               "--overwrite"]).exit_code == 0
    assert (tmp_path / "o" / "metrics.csv").read_bytes() != before


def test_an_unstable_setting_is_recorded_as_diverged_and_the_sweep_goes_on(tmp_path):
    # with u held between samples MPC-FL destabilises the joint at dt = 0.01 and the link
    # spins (docs/controllers.md, the FL hold study); the envelope |x_i| <= 5 ends that run
    path = sweep_config(tmp_path, t_final=100.0, grid='{ "mpc_fl.p" = [0.5] }',
                        extra='fl_hold = "u"\nstate_limit = 5.0')
    cfg = cfg_mod.load(path)
    results, _ = run_sweep(cfg, jobs=1)
    df = pd.read_csv(tmp_path / "o" / "metrics.csv")
    assert len(df) == 4  # every run of the sweep has its row
    div = df[df.status.str.startswith("diverged: at t = ")]
    assert "mpc_fl" in set(div.controller)
    assert np.all((div.diverged_at_s > 0) & (div.diverged_at_s < 100.0))
    assert df[~df.status.str.startswith("diverged")].diverged_at_s.isna().all()
    r = next(r for r in results if r.status.startswith("diverged"))
    tr = r.trajectory
    assert np.abs(tr.x[-1]).max() >= 5.0 > np.abs(tr.x[:-1]).max()
    row = df[df.run_key == r.spec.key].iloc[0]
    assert tr.t[-1] == pytest.approx(row.diverged_at_s)


class _Flaky:
    """A QP back end that fails at every third solve (raises, or returns NaN)."""

    def __init__(self, P, G, R=None, **options):
        self.inner = qp_mod.setup("hildreth", P, G, R)
        self.n = 0

    def set_rows(self, G):
        self.inner.set_rows(G)

    def solve(self, q, h, x_unc=None):
        self.n += 1
        if self.n % 3 == 1:
            raise RuntimeError("the solver gave up")
        res = self.inner.solve(q, h, x_unc=x_unc)
        if self.n % 3 == 2:
            res.x[:] = np.nan
        return res


def test_a_failing_qp_back_end_is_counted_and_the_previous_input_kept(tmp_path, monkeypatch):
    monkeypatch.setitem(qp_mod.QP_BACKENDS, "flaky", _Flaky)
    path = tmp_path / "f.toml"
    path.write_text(sweep_config(tmp_path, t_final=2.0, grid='{ "mpc_fl.p" = [0.5] }')
                    .read_text().replace('[[controller]]\nname = "mpc_fl"',
                                         '[[controller]]\nname = "mpc_fl"\nqp = "flaky"'))
    cfg = cfg_mod.load(path)
    results, _ = run_sweep(cfg, jobs=1)
    df = pd.read_csv(tmp_path / "o" / "metrics.csv")
    row = df[(df.controller == "mpc_fl") & (df.constraint == "±1")].iloc[0]
    assert row.qp_failures == sum(1 for n in range(1, 201) if n % 3)  # 2 of 3 of 200 solves
    assert row.status.startswith(f"degraded: {row.qp_failures} QP failures of 200 samples")
    tr = next(r.trajectory for r in results
              if r.spec.controller.label == "mpc_fl" and r.spec.bounds.label == "±1")
    assert tr.qp_failed.sum() == row.qp_failures
    k = np.nonzero(tr.qp_failed)[0]
    k = k[k > 0]
    np.testing.assert_array_equal(tr.v[k], tr.v[k - 1])  # the previous v, kept


def test_the_console_table_shows_each_points_sweep_values(tmp_path):
    # a sweep printed rows that looked alike ("mpc_fl none q1" each time): which point is
    # which must be on the row, with the value as the config wrote it (3, not 3.0)
    path = sweep_config(tmp_path, t_final=0.2,
                        grid='{ "mpc_fl.N" = [3, 4], "plant.K" = [50.0, 100.0] }')
    res = runner.invoke(app, ["run", str(path)], env={"COLUMNS": "300"})
    assert res.exit_code == 0, res.output
    lines = res.stdout.splitlines()
    head = next(ln for ln in lines if "controller" in ln and "bound" in ln)
    cells = [c.strip() for c in head.split("┃")[1:-1]]
    assert cells[:5] == ["controller", "bound", "output", "mpc_fl.N", "plant.K"]
    seen = set()
    for ln in lines:
        row = [c.strip() for c in ln.split("│")[1:-1]]
        if len(row) == len(cells) and row[0] in ("mpc_fl", "lqt_fl"):
            seen.add((row[0], row[1], row[3], row[4]))
    # MPC-FL at every point; LQT-FL has no N, at each K
    assert seen == {("mpc_fl", b, n, k) for b in ("none", "±1") for n in ("3", "4")
                    for k in ("50.0", "100.0")} | {("lqt_fl", b, "—", k) for b in ("none", "±1")
                                                   for k in ("50.0", "100.0")}



def test_a_cases_point_records_the_values_its_runs_used_for_the_keys_it_leaves_out(tmp_path):
    # cases = [{N = 3}, {p = 0.3}]: the N = 3 runs used p = 0.5 (the config's), the p = 0.3
    # ones N = 5; they were written empty, and the figures took the points for one
    path = sweep_config(tmp_path, t_final=0.2)
    text = path.read_text()
    text = text[:text.index("grid = ")] + \
        'cases = [{ "mpc_fl.N" = 3 }, { "mpc_fl.p" = 0.3, "plant.K" = 50.0 }]\n'
    path.write_text(text)
    cfg = cfg_mod.load(path)
    got = {(spec.controller.label, spec.bounds.label, spec.point) for _, spec in plan_runs(cfg)}
    base = MpcFlParams()
    want = set()
    for b in ("none", "±1"):
        want |= {("mpc_fl", b, (("mpc_fl.N", 3), ("mpc_fl.p", base.p), ("plant.K", 100.0))),
                 ("mpc_fl", b, (("mpc_fl.N", base.N), ("mpc_fl.p", 0.3), ("plant.K", 50.0))),
                 ("lqt_fl", b, (("plant.K", 100.0),)), ("lqt_fl", b, (("plant.K", 50.0),))}
    assert got == want


def test_a_grid_value_given_twice_is_refused(tmp_path):
    path = sweep_config(tmp_path, grid='{ "mpc_fl.N" = [3, 4, 3] }')
    res = runner.invoke(app, ["run", str(path)])
    assert res.exit_code == 2
    assert "sweep.grid.mpc_fl.N: expected a list of distinct values (3 is there twice)" in \
        res.stderr
    path = sweep_config(tmp_path, grid='{ "mpc_fl.Tp" = [5, 5.0] }')  # the same run
    assert "(5.0 is there twice)" in runner.invoke(app, ["run", str(path)]).stderr
    path = sweep_config(tmp_path, grid='{ "lqt_fl.R" = [1, true] }')  # not the same
    assert "is there twice" not in runner.invoke(app, ["run", str(path)]).stderr
