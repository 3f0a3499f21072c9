"""No runaway work: the work of a config is counted before its sweep points are resolved,
refused past a ceiling unless ``--yes``, and a Dask cluster without workers is an error,
not a wait forever (issue 12, items 16 and 18)."""

from __future__ import annotations

import dataclasses
import importlib
import re
import threading
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from bench import config as cfg_mod
from bench import experiments, workload
from bench.cli import app

runner = CliRunner()


def write_config(tmp_path: Path, experiment: str = "", sweep: str = "",
                 levels: str = '["none"]', controllers=("mpc_fl",),
                 t_final: float = 0.2) -> Path:
    path = tmp_path / "c.toml"
    ctrl = "".join(f'[[controller]]\nname = "{c}"\n' for c in controllers)
    path.write_text(f"""
[experiment]
name = "rw"
dt = 0.01
t_final = {t_final}
output = "{(tmp_path / 'o').as_posix()}"
timeseries = false
plots = false
{experiment}
[plant]
name = "flexjoint"
[reference]
y = 0.6
{ctrl}
[constraints]
levels = {levels}
{sweep}
""")
    return path


def ten(start: float) -> str:
    return "[" + ", ".join(str(start + i) for i in range(10)) + "]"


def test_a_million_point_grid_is_refused_before_any_point_is_resolved(tmp_path, monkeypatch):
    grid = ", ".join(f'"mpc_fl.{k}" = {ten(v)}' for k, v in
                     (("N", 1), ("Tp", 1.0), ("Q", 1.0), ("R", 1.0))) + \
        ', "mpc_fl.p" = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95]' \
        f', "plant.K" = {ten(50.0)}'
    path = write_config(tmp_path, sweep=f"[sweep]\ngrid = {{ {grid} }}")
    calls = []
    resolve = cfg_mod.resolve
    monkeypatch.setattr(cfg_mod, "resolve", lambda *a: calls.append(1) or resolve(*a))
    t0 = time.perf_counter()
    res = runner.invoke(app, ["run", str(path), "-q"])
    assert time.perf_counter() - t0 < 5  # a guard against resolving 10^6 points, not a claim
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith(f"{path}: sweep.grid: expected at most 100,000 runs")
    assert "1,000,000 run(s)" in lines[0] and "--yes" in lines[0]
    assert calls == [1]  # the config without its sweep, and none of the points
    assert not (tmp_path / "o").exists()


def test_a_max_step_of_1e_9_is_refused_naming_experiment_max_step(tmp_path):
    path = write_config(tmp_path, "max_step = 1e-9", t_final=100.0)
    res = runner.invoke(app, ["run", str(path), "-q"])
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith(f"{path}: experiment.max_step: expected at most 2e+09 RK4 "
                               "sub-steps in all")
    # 10,000 samples of 10^7 sub-steps each
    assert "1e+11 RK4 sub-steps" in lines[0]
    assert not (tmp_path / "o").exists()


def test_a_fine_switch_step_is_refused_naming_it(tmp_path):
    # the estimate (max_step) is small; only the upper bound, every interval refined, is not
    path = write_config(tmp_path, "switch_step = 1e-8", levels="[1.0]", t_final=100.0)
    res = runner.invoke(app, ["run", str(path), "-q"])
    assert res.exit_code == 2, res.output
    assert res.stderr.startswith(f"{path}: experiment.switch_step: expected at most 2e+09")


def test_yes_runs_past_the_ceiling(tmp_path, monkeypatch):
    # 20 samples of 100 sub-steps: 2000, past a ceiling lowered to 1000 for the test
    monkeypatch.setattr(workload, "MAX_SUBSTEPS", 1000)
    path = write_config(tmp_path, "max_step = 0.0001")
    res = runner.invoke(app, ["run", str(path), "-q"])
    assert res.exit_code == 2
    assert res.stderr.startswith(f"{path}: experiment.max_step: expected at most 1e+03 RK4")
    res = runner.invoke(app, ["run", str(path), "-q", "--yes"])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "o" / "metrics.csv").exists()


def test_a_big_estimate_is_noted_on_stderr_before_the_runs(tmp_path, monkeypatch):
    monkeypatch.setattr(workload, "NOTE_S", 0.0)
    path = write_config(tmp_path)
    res = runner.invoke(app, ["run", str(path), "-q"])
    assert res.exit_code == 0, res.output
    first, *rest = res.stderr.strip().splitlines()
    assert first == (f"{path}: 1 run(s) of 20 samples, 20 samples and 80 RK4 sub-steps in "
                     "all, about under 1 s in one process")
    # then, on an empty compile cache (this test alone), the compile's own note, no other
    assert all(" compiled loops ready in " in line for line in rest), rest


def test_the_estimate_counts_the_runs_as_plan_runs_and_the_steps_by_hand(tmp_path):
    grid = '{ "mpc_fl.p" = [0.3, 0.5], "mpc_fl.N" = [3, 4], "plant.K" = [50.0, 100.0] }'
    path = write_config(tmp_path, "clip_step = 0.00125\nswitch_step = 0.000625",
                        f"[sweep]\ngrid = {grid}", '["none", 1.0]', ("mpc_fl", "lqt_fl"))
    cfg = cfg_mod.load(path)
    w = workload.estimate(cfg)
    # by hand: mpc_fl at 8 points, lqt_fl at the 2 of plant.K, each at 2 levels
    assert (w.points, w.runs) == (8, 2 * (8 + 2)) and w.runs == len(experiments.plan_runs(cfg))
    assert (w.samples_per_run, w.samples) == (20, 20 * 20)
    # dt / max_step = 4 sub-steps; refined at clip_step 8 and switch_step 16 more
    assert (w.substeps_per_sample, w.substeps_per_sample_max) == (4, 4 + 8 + 16)
    assert (w.substeps, w.substeps_max) == (400 * 4, 400 * 28)
    cases = '[{ "mpc_fl.p" = 0.3 }, { "mpc_fl.p" = 0.5, "lqt_fl.Q" = 5.0 }, ' \
        '{ "mpc_fl.p" = 0.3, "lqt_fl.Q" = 5.0 }]'
    path = write_config(tmp_path, sweep=f"[sweep]\ncases = {cases}",
                        controllers=("mpc_fl", "lqt_fl"))
    cfg = cfg_mod.load(path)
    # mpc_fl at p 0.3 and 0.5, lqt_fl at its default Q and at 5
    assert workload.estimate(cfg).runs == 4 == len(experiments.plan_runs(cfg))


def test_the_estimate_is_the_sub_steps_a_run_takes(tmp_path, monkeypatch):
    from bench import simulate as sim

    counted = []
    rk4 = sim.rk4
    monkeypatch.setattr(sim, "rk4", lambda f, t0, x0, dt, n: counted.append(n) or
                        rk4(f, t0, x0, dt, n))
    path = write_config(tmp_path, "max_step = 0.003\nclip_step = 0.002\nswitch_step = 0.001",
                        levels="[0.003]", controllers=("lqt_fl",))
    from bench import engine
    from bench.kernels.base import NoCompiledForm

    def objects_only(*args, **kwargs):  # the loop over the objects' methods, whose rk4
        raise NoCompiledForm("counted")  # is counted here; the kernels' loop takes the same

    monkeypatch.setattr(engine, "compiled_form", objects_only)  # sub-steps (test_engines)
    cfg = dataclasses.replace(cfg_mod.load(path), engine="python")
    w = workload.estimate(cfg)
    (spec,) = experiments.plan(cfg)
    assert not experiments.run_one(cfg, spec).status.startswith(("failed", "diverged"))
    assert len(counted) >= w.samples_per_run == 20 and w.substeps_per_sample == 4  # ceil(10/3)
    assert w.substeps <= sum(counted) <= w.substeps_max == 20 * (4 + 5 + 10)
    assert sum(counted) > w.substeps  # the bound is reached: some intervals were refined


def test_load_and_check_report_progress_point_by_point(tmp_path):
    grid = '{ "mpc_fl.p" = [0.3, 0.5, 0.7] }'
    path = write_config(tmp_path, sweep=f"[sweep]\ngrid = {grid}")
    loaded, checked = [], []
    cfg = cfg_mod.load(path, progress=lambda i, n: loaded.append((i, n)))
    experiments.check(cfg, progress=lambda i, n: checked.append((i, n)))
    assert loaded == checked == [(1, 3), (2, 3), (3, 3)]


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_check_in_workers_raises_the_first_bad_points_error_and_keeps_the_gramians(
        tmp_path, monkeypatch, jobs):
    """Points checked in worker processes, a few a task: the error is the serial check's,
    that of the first point in the config's order that fails, and the Gramians computed
    there come back to this process (for the runs' workers to start with)."""
    from bench import memo
    from bench.controllers import laguerre
    chk = importlib.import_module("bench.experiments.check")  # the module, not the function
    monkeypatch.setattr(chk, "PARALLEL_POINTS", 4)
    monkeypatch.setattr(chk, "CHUNK_POINTS", 3)
    grid = '{ "mpc_fl.N" = [3, 4, 5], "mpc_fl.Q" = [1.0, 2.0, 3.0, [1.0, 2.0], 4.0, [1.0]] }'
    path = write_config(tmp_path, sweep=f"[sweep]\ngrid = {grid}")
    cfg = cfg_mod.load(path)
    memo.clear()
    seen, here = [], []
    point = chk._check_point
    monkeypatch.setattr(chk, "_check_point", lambda *a: here.append(1) or point(*a))
    with pytest.raises(cfg_mod.ConfigError) as err:
        experiments.check(cfg, progress=lambda i, n: seen.append((i, n)), jobs=jobs)
    assert len(here) == (1 if jobs > 1 else 5)  # the config itself here; its points there
    assert str(err.value) == f"{path}: sweep.grid.mpc_fl.Q: expected a scalar, 5 diagonal " \
        "entries or an 5x5 matrix (the size of this controller's state), got [1.0, 2.0]"
    assert seen == sorted(seen) and {n for _, n in seen} == {18}
    assert seen[-1][0] == 3 if jobs == 1 else seen[-1][0] >= 4  # serial: stops at the 4th
    good = [(p, c) for p, c in cfg.points if not isinstance(dict(p)["mpc_fl.Q"], list)]
    cfg_ok = dataclasses.replace(cfg, points=tuple(good), point_keys=tuple(
        k for (p, _), k in zip(cfg.points, cfg.point_keys) if (p, _) in good))
    memo.clear()
    experiments.check(cfg_ok, jobs=jobs)
    table = memo._TABLES[f"{laguerre.__name__}._kept_gramian_factor"]
    assert len(table) == len(good) == 12  # one Gramian a point (N and Q differ), here too
    assert len(memo._TABLES[f"{laguerre.__name__}.node_exponentials"]) == 3  # one an N


def test_a_scheduler_without_workers_is_a_one_line_error(tmp_path, monkeypatch):
    distributed = pytest.importorskip("distributed")
    monkeypatch.setenv("BENCH_WORKER_WAIT_S", "1")
    path = write_config(tmp_path)
    with distributed.LocalCluster(n_workers=0, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        addr = cluster.scheduler_address
        box = []
        th = threading.Thread(target=lambda: box.append(
            runner.invoke(app, ["run", str(path), "-q", "--scheduler", addr])), daemon=True)
        th.start()
        th.join(60)
        assert box, "bench run --scheduler still waits for a worker after 60 s"
    res = box[0]
    assert res.exit_code == 2, res.output
    assert res.stderr.strip() == (f"--scheduler: the Dask scheduler at {addr} has no workers "
                                  f"(waited 1 s); start some with dask worker {addr}")
    assert not (tmp_path / "o" / "sweep.json").exists()


_LOSE_WORKERS = """
import subprocess, sys, time
import distributed
from bench import config as cfg_mod, experiments
from bench.distributed import run_on_cluster
from bench.errors import BenchError

if __name__ == "__main__":
    cfg = cfg_mod.load(sys.argv[1])
    jobs = [(cfg, spec) for spec in experiments.plan(cfg)] * 6
    experiments.warm(jobs)  # compiled here, so that the worker only loads the cache
    with distributed.LocalCluster(n_workers=0, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        addr = cluster.scheduler_address
        worker = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", addr,
                                   "--nthreads", "1", "--no-nanny", "--no-dashboard"],
                                  stderr=subprocess.DEVNULL)
        try:
            with distributed.Client(addr) as client:
                client.wait_for_workers(1, timeout=120)

            def finished(spec, res):  # the first run back: the only worker dies, once the
                time.sleep(2.0)           # others have finished there but not been fetched
                worker.kill()

            try:
                run_on_cluster(jobs, addr, finished)
            except BenchError as exc:
                print(exc)
        finally:
            worker.kill()
            worker.wait()
"""


def test_a_cluster_that_loses_its_workers_mid_run_is_an_error_not_a_wait(tmp_path):
    # The hang of 2026-12-16 (twice over 20 minutes, once in .ci/run): a run that had
    # finished on a worker gone before its result was fetched was waited for without a
    # timeout. The worker here dies two seconds after the first run is back, when the others
    # are done there too, so the old code hangs every time; the child process is bounded, so
    # that a hang fails this test instead of the whole suite.
    import os
    import subprocess
    import sys

    pytest.importorskip("distributed")
    (tmp_path / "child.py").write_text(_LOSE_WORKERS)
    cfg = write_config(tmp_path, t_final=20.0)
    env = {**os.environ, "BENCH_WORKER_WAIT_S": "1"}
    try:
        res = subprocess.run([sys.executable, str(tmp_path / "child.py"), str(cfg)], env=env,
                             capture_output=True, text=True, timeout=600)
    except subprocess.TimeoutExpired as exc:
        err = exc.stderr.decode(errors="replace") if isinstance(exc.stderr, bytes) else exc.stderr
        pytest.fail(f"still waiting after {exc.timeout:g} s: {err}")
    assert res.returncode == 0, res.stderr
    assert re.fullmatch(r"--scheduler: the Dask cluster at tcp://127\.0\.0\.1:\d+ lost all its "
                        r"workers \(none for 1 s\), \d+ run\(s\) not finished; \d+ of 6 runs "
                        r"finished and saved \(--resume does the rest\)\n", res.stdout), (
        res.stdout, res.stderr[-2000:])


def test_messages_name_things_as_the_config_does_and_stay_short(tmp_path):
    # "parameters of MpcFlParams" named a class of bench's; t_final = 1e300 printed a
    # 300-digit duration
    import re

    from bench import config as cfg_mod
    from bench.errors import ConfigError

    base = ('[experiment]\nname = "x"\ndt = 0.01\nt_final = {t}\n[plant]\nname = "flexjoint"\n'
            '[reference]\ny = 0.6\n[[controller]]\nname = "mpc_fl"\n{extra}')
    path = tmp_path / "c.toml"
    path.write_text(base.format(t="1.0", extra="Np = 3\n"))
    with pytest.raises(ConfigError, match="parameters of controller 'mpc_fl': p, N, Tp"):
        cfg_mod.load(path)
    path.write_text(base.format(t="1e300", extra=""))
    res = runner.invoke(app, ["run", str(path), "-q"])
    assert res.exit_code == 2 and "1e+302 samples" in res.stderr
    assert not re.search(r"\d{16}", res.stderr), res.stderr


def test_the_estimate_takes_each_runs_engine_and_controller(tmp_path):
    """A compiled run is timed at the compiled engine's costs, NMPC's at its CasADi solve's:
    a board of NMPC runs was announced as "about 4 min" and took an hour."""
    path = write_config(tmp_path, controllers=("mpc_fl", "nmpc"))
    cfg = cfg_mod.load(path)
    auto, python = (workload.estimate(dataclasses.replace(cfg, engine=e))
                    for e in ("auto", "python"))
    run, sample, sub = workload.costs(cfg, "mpc_fl")
    assert (run, sample, sub) == (workload.COMPILED_RUN_S, workload.COMPILED_SAMPLE_S[
        "mpc_fl"], workload.COMPILED_SUBSTEP_S)
    assert workload.costs(dataclasses.replace(cfg, engine="python"), "mpc_fl")[1] > 10 * sample
    nmpc = workload.costs(cfg, "nmpc")  # no compiled form: on any engine, its own cost
    assert nmpc == workload.costs(dataclasses.replace(cfg, engine="python"), "nmpc")
    assert nmpc[1] >= 1e-3  # 1.6-12 ms a step (results/paper/timing.md)
    # the mean of the two controllers' runs, one each
    assert auto.sample_s == pytest.approx((sample + nmpc[1]) / 2)
    assert python.seconds > auto.seconds
    # a plant bench does not know has no compiled form here: the Python costs
    assert workload.costs(dataclasses.replace(cfg, plant="no_such_plant"), "mpc_fl") == \
        (workload.RUN_S, workload.SAMPLE_S, workload.SUBSTEP_S)
