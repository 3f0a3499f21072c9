"""The engines give the same numbers (issue 13, items 4 and 6).

Every paper case (both plants, every controller with a compiled form, every constraint
level, Case B's clipped and switching intervals included) is run for a few seconds by the
compiled loop and by the loop over the objects' methods (:func:`bench.simulate.simulate`,
which runs whatever has no compiled form: the qpsolvers back ends, recorded QPs, users'
own): the metrics must agree to 1e-9 (RMSE, overshoot, inputs) and 1e-6 s (rise and
settling), the trajectories to 1e-9 of their scale. The Python engine runs the compiled
loop's own source interpreted: on a shorter run of each kind it must agree with the
compiled one to rounding (1e-12), without calling machine code. The full-length runs are
compared by ``nox -s engines``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from bench import config, engine, experiments
from bench.experiments import pool
from bench.kernels.base import NoCompiledForm

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
CASES = ("flexjoint_caseA", "flexjoint_caseB", "twolink_caseC", "twolink_caseD")
SECONDS = {"flexjoint_caseA": 6.0, "flexjoint_caseB": 6.0, "twolink_caseC": 3.0,
           "twolink_caseD": 3.0}
FIELDS = ("x", "y", "u_cmd", "u_raw", "u", "u_lo", "u_hi", "u_law_lo", "u_law_hi", "v")
COUNTS = ("clip_share", "bound_share", "qp_iterations", "qp_converged", "qp_failed",
          "fallback", "qp_inaccurate")
TIMES = ("rise_time_s", "settling_time_s")
VALUES = ("overshoot", "u_min", "u_max", "rmse", "y_final", "u_bound_share", "u_clip_share")


def _specs():
    out = []
    for name in CASES:
        cfg = config.load(CONFIGS / f"{name}.toml")
        cfg = dataclasses.replace(cfg, t_final=SECONDS[name], timeseries=False)
        for spec in experiments.plan(cfg):
            out.append(pytest.param(cfg, spec, id=f"{name}-{spec.slug}"))
    return out


def _close(a, b, tol):
    """Whether ``a`` is ``b`` to ``tol`` of ``max(1, |b|)``, NaN where ``b`` is NaN."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape
    assert (np.isnan(a) == np.isnan(b)).all()
    ok = ~np.isnan(b)
    if not ok.any():
        return True
    scale = max(1.0, float(np.abs(b[ok]).max()))
    return float(np.abs(a[ok] - b[ok]).max()) / scale <= tol


def _objects_path(monkeypatch):
    """Make the Python engine take the loop over the objects' methods (no compiled form)."""
    def none(*args, **kwargs):
        raise NoCompiledForm("the objects' path, for the test")

    monkeypatch.setattr(engine, "compiled_form", none)


def _agree(tc, tp, rows_c, rows_p, tol=1e-9):
    assert tc.status == tp.status
    for f in FIELDS:
        assert _close(getattr(tc, f), getattr(tp, f), tol), f
    for f in COUNTS:
        assert np.array_equal(getattr(tc, f), getattr(tp, f)), f
    for rp, rc in zip(rows_p, rows_c):
        assert rc["status"] == rp["status"]
        for k in VALUES:
            a, b = rc.get(k, math.nan), rp.get(k, math.nan)
            assert (math.isnan(a) and math.isnan(b)) or abs(a - b) <= tol * max(1, abs(b)), k
        for k in TIMES:
            a, b = rc.get(k, math.nan), rp.get(k, math.nan)
            assert (math.isnan(a) and math.isnan(b)) or abs(a - b) <= 1e-6, k


@pytest.mark.parametrize(("cfg", "spec"), _specs())
def test_the_compiled_loop_gives_the_objects_numbers(cfg, spec, monkeypatch):
    plant = cfg.make_plant()
    try:
        engine.compiled_form(plant, experiments.build_controller(spec.controller),
                             spec.bounds, cfg.reference, cfg.dt)
    except NoCompiledForm as exc:
        pytest.skip(f"no compiled form: {exc}")
    compiled = experiments.run_one(dataclasses.replace(cfg, engine="compiled"), spec)
    _objects_path(monkeypatch)
    objects = experiments.run_one(dataclasses.replace(cfg, engine="python"), spec)
    tp, tc = objects.trajectory, compiled.trajectory
    assert (tp.engine, tc.engine) == ("python-objects", "compiled")
    _agree(tc, tp, compiled.rows, objects.rows)


def _kinds():
    """One run of each plant and controller with a compiled form, the most constrained."""
    out = []
    for name in (*CASES, "beyond_flexjoint"):
        cfg = config.load(CONFIGS / f"{name}.toml")
        cfg = dataclasses.replace(cfg, t_final=1.0, timeseries=False)
        level = cfg.levels[-1]
        for spec in experiments.plan(cfg):
            if spec.bounds == level and spec.controller.name != "nmpc":
                out.append(pytest.param(cfg, spec, id=f"{name}-{spec.slug}"))
    return out


@pytest.mark.parametrize(("cfg", "spec"), _kinds())
def test_the_python_engine_is_the_compiled_loop_interpreted(cfg, spec):
    """One source: the Python engine interprets the kernels the compiled engine compiles."""
    runs = {e: experiments.run_one(dataclasses.replace(cfg, engine=e), spec)
            for e in ("python", "compiled")}
    tp, tc = runs["python"].trajectory, runs["compiled"].trajectory
    assert (tp.engine, tc.engine) == ("python", "compiled")
    # MPC-TSF's matrix products and Cholesky factor go to scipy's BLAS and LAPACK when
    # compiled and to NumPy's when interpreted: other rounding, which the arm's Van Loan
    # exponential (Omega's condition number) lifts to 2e-10 of u; elsewhere 1e-16
    tol = 1e-9 if spec.controller.name == "mpc_tsf" and cfg.plant == "twolink" else 1e-12
    _agree(tc, tp, runs["compiled"].rows, runs["python"].rows, tol=tol)


def test_the_python_engine_calls_no_machine_code():
    """Interpreted all the way down: no kernel's machine code runs on the Python engine."""
    import subprocess
    import sys

    code = (
        "import dataclasses, sys\n"
        "from bench import config, experiments\n"
        "from bench.qp import hildreth\n"
        "hildreth._compiled()  # the objects' QP workspace warms its solve up: before the guard\n"
        "from numba.core.registry import CPUDispatcher\n"
        "def refuse(self, *a, **k):\n"
        "    raise RuntimeError('machine code: ' + self.py_func.__qualname__)\n"
        "CPUDispatcher.__call__ = refuse\n"
        "for name in sys.argv[1:]:\n"
        "    cfg = config.load(name, engine='python')\n"
        "    cfg = dataclasses.replace(cfg, t_final=0.05)\n"
        "    for c, s in experiments.plan_runs(cfg):\n"
        "        if s.controller.name == 'nmpc':\n"
        "            continue\n"
        "        r = experiments.run_one(c, s)\n"
        "        assert r.rows[0]['engine'] == 'python' and not r.status.startswith('failed'),"
        " (s.slug, r.status)\n"
        "print('ok')\n")
    files = [str(CONFIGS / f"{n}.toml") for n in ("flexjoint_caseB", "twolink_caseD",
                                                    "beyond_flexjoint")]
    out = subprocess.run([sys.executable, "-c", code, *files], capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


SMALL = """
[experiment]
name = "small"
dt = 0.01
t_final = 0.2
output = "{out}"
timeseries = false
plots = false
{engine}
[plant]
name = "flexjoint"
[reference]
y = 0.6
[qp]
backend = "{qp}"
[[controller]]
name = "mpc_fl"
p = 0.5
N = 3
Tp = 10.0
[[controller]]
name = "lqt_fl"
[constraints]
levels = [4.5]
"""


def _write(tmp_path, engine="", qp="hildreth"):
    path = tmp_path / "small.toml"
    path.write_text(SMALL.format(out=tmp_path / "out", engine=engine, qp=qp))
    return path


def _invoke(*args):
    from typer.testing import CliRunner

    from bench.cli import app

    return CliRunner().invoke(app, [str(a) for a in args])


def test_engine_is_recorded(tmp_path):
    """Each row names its engine, and the metadata the config's engine and the compiler."""
    import json

    import pandas as pd

    res = _invoke("run", _write(tmp_path), "-q", "--jobs", "1")
    assert res.exit_code == 0, res.output
    df = pd.read_csv(tmp_path / "out" / "metrics.csv")
    assert set(df.engine) == {"compiled"} and (df.compile_s >= 0).all()
    meta = json.loads((tmp_path / "out" / "metrics.meta.json").read_text())
    assert meta["engine"] == "auto" and meta["compiler"].startswith("numba ")
    assert {r["engine"] for r in meta["runs"]} == {"compiled"}
    res = _invoke("run", _write(tmp_path), "-q", "--jobs", "1", "--engine", "python",
                  "--overwrite")
    assert res.exit_code == 0, res.output
    assert set(pd.read_csv(tmp_path / "out" / "metrics.csv").engine) == {"python"}
    # resumed under another engine, the saved runs keep theirs, and the metadata agrees
    res = _invoke("run", _write(tmp_path), "-q", "--jobs", "1", "--resume")
    assert res.exit_code == 0, res.output
    assert set(pd.read_csv(tmp_path / "out" / "metrics.csv").engine) == {"python"}
    meta = json.loads((tmp_path / "out" / "metrics.meta.json").read_text())
    assert {r["engine"] for r in meta["runs"]} == {"python"}
    res = _invoke("run", _write(tmp_path), "--engine", "numba")
    assert res.exit_code == 2 and res.output.strip() == \
        "--engine: expected auto, compiled or python, got 'numba'"


def test_compiled_data_is_writable():
    """A read-only array (the bounds' own) compiles as another type than its pickled copy
    in a pool's worker: the engine hands the loop writable arrays, one signature a kind."""
    cfg = config.load(CONFIGS / "flexjoint_caseB.toml")
    for spec in experiments.plan(cfg)[:4]:
        _, ck = engine.compiled_form(cfg.make_plant(), experiments.build_controller(
            spec.controller), spec.bounds, cfg.reference, cfg.dt)
        assert all(a.flags.writeable for a in ck.data if isinstance(a, np.ndarray))


def test_auto_takes_python_where_no_compiled_form(tmp_path):
    """A qpsolvers back end has no compiled form: auto runs it on the Python engine."""
    import pandas as pd

    res = _invoke("run", _write(tmp_path, qp="daqp"), "-q", "--jobs", "1")
    assert res.exit_code == 0, res.output
    df = pd.read_csv(tmp_path / "out" / "metrics.csv")
    assert dict(zip(df.controller, df.engine)) == {"mpc_fl": "python-objects",
                                                   "lqt_fl": "compiled"}


def test_compiled_without_a_compiled_form_is_one_line(tmp_path):
    """engine = "compiled" with a controller that has no compiled form: one line, exit 2."""
    res = _invoke("run", _write(tmp_path, engine='engine = "compiled"', qp="daqp"), "-q")
    assert res.exit_code == 2
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and "experiment.engine" in lines[0] and "daqp" in lines[0]
    assert not (tmp_path / "out").exists()
    res = _invoke("run", _write(tmp_path), "--engine", "fast")
    assert res.exit_code == 2 and res.output.startswith("--engine: expected auto")
    assert len(res.output.strip().splitlines()) == 1


def test_a_compile_failure_is_the_runs_status(tmp_path, monkeypatch):
    """A loop that fails to compile fails its run, recorded; the other runs go on."""
    from bench import experiments
    from bench.engine import build

    def broken(*args, **kwargs):
        raise RuntimeError("numba could not compile the loop")

    monkeypatch.setattr(build, "compiled_loop", broken)
    cfg = config.load(_write(tmp_path))
    res = [experiments.run_one(cfg, spec) for spec in experiments.plan(cfg)]
    assert [r.status.split(":")[0] for r in res] == ["failed", "failed"]
    assert "could not compile" in res[0].status
    py = dataclasses.replace(cfg, engine="python")
    assert not any(experiments.run_one(py, s).status.startswith("failed")
               for s in experiments.plan(py))


def test_timer_floor_is_small():
    """The compiled loop's timer: an empty step timed as a step is timed costs under 1 µs."""
    from bench.engine.loop import timer_floor_ns

    assert 0 < timer_floor_ns(1001) < 1000


def test_a_subclass_runs_its_own_methods_on_the_python_engine():
    """A user's subclass of a shipped plant inherits kernel(), but its own dynamics are not
    compiled: auto must run it on the Python engine, where its methods are called."""
    from bench.controllers import InputBounds
    from bench.plants.flexjoint import FlexJoint

    class Damped(FlexJoint):
        def dynamics(self, t, x, u):
            d = list(super().dynamics(t, x, u))
            d[3] -= 5.0 * x[3]
            return tuple(d)

    cfg = config.load(CONFIGS / "flexjoint_caseB.toml")
    spec = next(s for s in experiments.plan(cfg) if s.controller.name == "lqt_fl")
    with pytest.raises(NoCompiledForm, match="subclass"):
        engine.compiled_form(Damped(), experiments.build_controller(spec.controller),
                             InputBounds.none(1), cfg.reference, cfg.dt)
    runs = {e: engine.run(p, experiments.build_controller(spec.controller), spec.bounds,
                          cfg.reference, cfg.dt, 1.0, cfg.max_step, cfg.fl_hold, engine=e)
            for e, p in (("auto", Damped()), ("python", Damped()), ("compiled", FlexJoint()))}
    assert runs["auto"].engine == runs["python"].engine == "python-objects"
    assert np.array_equal(runs["auto"].x, runs["python"].x)
    assert not np.allclose(runs["auto"].x, runs["compiled"].x)  # the damping is there


def test_record_qp_with_the_compiled_engine_and_a_bad_cache_are_one_line(tmp_path, monkeypatch):
    res = _invoke("run", _write(tmp_path, engine='engine = "compiled"'), "--record-qp", "-q")
    assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1
    assert "--record-qp" in res.output
    afile = tmp_path / "afile"
    afile.write_text("x")
    monkeypatch.setenv("BENCH_CACHE_DIR", str(afile))
    res = _invoke("run", _write(tmp_path), "-q")
    assert res.exit_code == 2 and res.output.startswith("compile cache: expected a folder")
    assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "out").exists()


def test_a_pool_compiles_the_loops_missing_from_the_cache_in_its_workers(tmp_path):
    """``warm(..., jobs=2)`` on an empty cache: the loops of two controllers are compiled by
    the workers (one controller each) into the disk cache, not by the parent, and
    ``is_cached`` tells an empty cache from a filled one."""
    import subprocess
    import sys

    code = textwrap.dedent(f"""
        import dataclasses
        from bench import config, engine, experiments
        from bench.engine.build import bound_loop, source
        from bench.experiments import pool

        if __name__ == "__main__":
            cfg = config.load({str(CONFIGS / "flexjoint_caseA.toml")!r})
            cfg = dataclasses.replace(cfg, controllers=[c for c in cfg.controllers
                                                        if c.name in ("lqt_fl", "mpc_fl")])
            pairs = experiments.plan_runs(cfg)
            assert len(pairs) == 2
            before = [pool._cached(c, s) for c, s in pairs]
            experiments.warm(pairs, jobs=2)
            after = [pool._cached(c, s) for c, s in pairs]
            loops = []
            for c, s in pairs:
                pk, ck = engine.compiled_form(c.make_plant(), experiments.build_controller(
                    s.controller), s.bounds, c.reference, c.dt)
                loops.append(bound_loop(source(*engine._kernels(pk, ck, c.fl_hold))))
            print(before, after, [len(run.signatures) for run in loops])
            # an index whose data file is gone is no cache (each worker would compile)
            from bench.kernels.base import cache_dir
            name = loops[0].py_func.__module__
            gone = [p.unlink() for p in cache_dir().rglob(f"{{name}}*.nbc")]
            print(len(gone) > 0, [pool._cached(c, s) for c, s in pairs])
        """)
    script = tmp_path / "warm_pool.py"
    script.write_text(code)
    env = {**os.environ, "BENCH_CACHE_DIR": str(tmp_path / "cache")}
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                         env=env, timeout=600, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["[False,", "False]", "[True,", "True]", "[0,", "0]",
                                  "True", "[False,", "True]"], out.stdout


@pytest.mark.skipif(pool.START_METHOD != "forkserver", reason="a fork server's preload")
def test_the_fork_server_loads_the_cached_loops_before_it_forks_the_workers(tmp_path):
    """``preload_loops`` names the runs to come to the fork server started before the config
    was read: it loads their cached loop once, and every worker forked from it has the loop
    before its first run (without it, each worker loaded it, 0.3-0.4 s). Not named (a pool
    asked first): the server goes on without, and the workers load their own. The file it
    was named in is gone either way, with its folder; a file that cannot be written does not
    keep the pool waiting."""
    import subprocess
    import sys

    code = textwrap.dedent(f"""
        import dataclasses, glob, os, sys
        from bench import config, experiments, forkserver

        def loaded():
            return sorted(m for m in sys.modules if m.startswith("bench_loop_"))

        if __name__ == "__main__":
            preload = sys.argv[1] == "preload"
            experiments.start_workers_early(2)  # before the config is read, as bench run
            cfg = config.load({str(CONFIGS / "flexjoint_caseA.toml")!r})
            cfg = dataclasses.replace(cfg, controllers=[c for c in cfg.controllers
                                                        if c.name == "mpc_fl"])
            pairs = experiments.plan_runs(cfg)
            if sys.argv[2] == "compile":
                experiments.warm(pairs)  # into the disk cache, in this process
            elif sys.argv[2] == "taken":  # its folder made by another: not written there
                os.mkdir(os.path.dirname(forkserver._PRELOAD_PATH))
                experiments.preload_loops([cfg])
            elif preload:
                experiments.preload_loops([cfg])
            if sys.argv[2] == "killed":  # once the server answered, before it is read
                import signal, time
                answer = forkserver._ANSWER[0]
                while not os.path.exists(answer):
                    time.sleep(0.01)
                os.kill(os.getpid(), signal.SIGKILL)
            got = experiments.map_in_workers(loaded, [(), ()], 2)
            left = glob.glob(os.path.join(os.environ["TMPDIR"], "bench-preload-*"))
            print(len(loaded()), [len(g) for g in got], len(left))
        """)
    script = tmp_path / "preload.py"
    script.write_text(code)
    (tmp_path / "tmp").mkdir()
    env = {**os.environ, "BENCH_CACHE_DIR": str(tmp_path / "cache"),
           "TMPDIR": str(tmp_path / "tmp")}

    def run(*args):
        out = subprocess.run([sys.executable, str(script), *args], capture_output=True,
                             text=True, env=env, timeout=600, cwd=tmp_path)
        assert out.returncode == 0, out.stderr
        return out.stdout.split()

    assert run("none", "compile") == ["1", "[0,", "0]", "0"]  # the parent's own, compiled
    assert run("preload", "-") == ["0", "[1,", "1]", "0"]  # the server's, in both workers
    assert run("none", "-") == ["0", "[0,", "0]", "0"]
    # the file cannot be written: the waiting server is stopped, the pool starts another
    # (it waited 600 s), without the loops; the folder that was not bench's is left
    assert run("preload", "taken") == ["0", "[0,", "0]", "1"]
    for left in (tmp_path / "tmp").glob("bench-preload-*"):
        left.rmdir()
    # killed once the server answered, before the answer was read: the server's exit (it
    # ends with its parent) removes the folder
    out = subprocess.run([sys.executable, str(script), "preload", "killed"],
                         capture_output=True, text=True, env=env, timeout=600, cwd=tmp_path)
    assert out.returncode == -9, out.stderr
    for _ in range(200):  # the server ends within a moment of its parent
        if not list((tmp_path / "tmp").glob("bench-preload-*")):
            break
        time.sleep(0.05)
    assert not list((tmp_path / "tmp").glob("bench-preload-*"))


def test_no_answer_from_the_fork_server_leaves_it_the_file_it_is_to_read(tmp_path,
                                                                           monkeypatch):
    """The parent waits :data:`bench.forkserver.ANSWER_WAIT_S` for the server's answer; a
    server stalled longer (stopped, swapping) must still find the runs it is to load when
    it goes on: removing them kept it waiting 600 s, and the first pool with it. An answer
    read is removed, and the folder with it once the server has taken its file."""
    import pickle

    from bench import forkserver

    folder = tmp_path / "bench-preload-0123456789abcdef"
    folder.mkdir()
    runs, answer = folder / "runs.pkl", folder / forkserver.ANSWER
    runs.write_bytes(pickle.dumps([]))
    monkeypatch.setattr(forkserver, "ANSWER_WAIT_S", 0.2)
    monkeypatch.setattr(forkserver, "_ANSWER", (str(answer), ["a", "b"], os.getpid()))
    forkserver._take_answer()
    assert runs.exists() and forkserver._ANSWER is None  # left for the server; not waited again
    runs.unlink()  # the server took it, and answered
    answer.write_bytes(pickle.dumps([True, False]))
    monkeypatch.setattr(forkserver, "_SERVER_CACHED", {})
    monkeypatch.setattr(forkserver, "_ANSWER", (str(answer), ["a", "b"], os.getpid()))
    forkserver._take_answer()
    assert forkserver._SERVER_CACHED == {"a": True, "b": False} and not folder.exists()


@pytest.mark.skipif(pool.START_METHOD != "forkserver", reason="a fork server's preload")
def test_a_config_refused_at_once_does_not_keep_the_waiting_fork_server(tmp_path):
    """The fork server starts before the config is read and waits for the runs to load. A
    config refused before that (here a missing key's value) ended its process before the
    server's imports did: the server waited on for its parent, holding the terminal's pipes,
    and ``bench run`` seemed to hang for minutes after its one-line error. It exits with
    its parent, and removes the folder it was to read from."""
    import subprocess
    import sys

    bad = tmp_path / "bad.toml"
    bad.write_text('[experiment]\nname = "x"\ndt = "fast"\n')
    (tmp_path / "tmp").mkdir()
    env = {**os.environ, "TMPDIR": str(tmp_path / "tmp")}
    for args in (["run", str(bad)], ["run", str(tmp_path / "missing.toml")]):
        out = subprocess.run([sys.executable, "-m", "bench.cli", *args, "--jobs", "2"],
                             capture_output=True, text=True, env=env, timeout=60)
        # run() returns once the pipes are closed: the server is gone too
        assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert list((tmp_path / "tmp").iterdir()) == []


@pytest.mark.skipif(pool.START_METHOD != "forkserver", reason="a fork server's preload")
def test_at_exit_a_server_still_waiting_for_runs_is_stopped_and_a_named_one_is_not(tmp_path):
    """A config refused before its runs were named: the server, still in its imports, held
    the terminal's pipes after bench's one-line error (``bench run bad.toml --jobs 2 |
    cat`` took 1.6 s, 0.65 s with one job). At exit bench stops a server that still waits;
    one told the runs (here none) goes on serving the pools."""
    import subprocess
    import sys

    code = textwrap.dedent("""
        import os, sys
        from multiprocessing import forkserver as mp_forkserver
        from bench import forkserver

        if __name__ == "__main__":
            forkserver.start_workers_early(2)
            pid = mp_forkserver._forkserver._forkserver_pid
            if sys.argv[1] == "named":
                forkserver.preload_loops([])
            forkserver._stop_if_waiting()  # what bench's exit does
            try:
                os.kill(pid, 0)
                print("running")
            except ProcessLookupError:
                print("stopped")
        """)
    script = tmp_path / "stop.py"
    script.write_text(code)
    (tmp_path / "tmp").mkdir()
    env = {**os.environ, "TMPDIR": str(tmp_path / "tmp")}
    for mode, want in (("waiting", "stopped"), ("named", "running")):
        out = subprocess.run([sys.executable, str(script), mode], capture_output=True,
                             text=True, env=env, timeout=120, cwd=tmp_path)
        assert out.stdout.split() == [want], out.stderr
    assert list((tmp_path / "tmp").iterdir()) == []


def test_a_kind_tried_for_a_pool_is_not_tried_again(monkeypatch):
    """A loop numba will not cache (``NUMBA_OPT=0``) stays out of the cache after its
    compile: a second ``warm`` in the same process (``bench run``'s, then ``run_many``'s)
    must not compile it once more."""
    cfg = config.load(CONFIGS / "flexjoint_caseA.toml")
    pairs = experiments.plan_runs(cfg)
    calls = []
    monkeypatch.setattr(pool, "_WARMED", set())
    monkeypatch.setattr(pool, "_cached", lambda c, s: False)
    monkeypatch.setattr(pool, "_compile_in_pool",
                        lambda todo, workers: calls.append(len(todo)) or [])
    experiments.warm(pairs, jobs=2)
    experiments.warm(pairs, jobs=2)
    assert calls == [len({s.controller.name for _, s in pairs})]


def test_a_worker_forked_after_its_pool_went_is_quiet_and_other_errors_are_not(capsys):
    """A Ctrl-C while a pool starts: the parent unlinks the pool's semaphores while the fork
    server forks a worker for it, which then cannot open them and printed a traceback under
    bench's one-line message. The server's children stay quiet on exactly that error
    (a semaphore's ``__setstate__`` raising ``FileNotFoundError``), and print any other."""
    import sys
    from multiprocessing import synchronize

    from bench.experiments import preload

    lock = synchronize.Lock.__new__(synchronize.Lock)
    try:  # a semaphore of a pool that is gone: its name unlinked
        lock.__setstate__((0, 1, 1, "/bench-test-no-such-semaphore"))
    except FileNotFoundError:
        preload._quiet_late_worker(*sys.exc_info())
    else:
        pytest.skip("this platform opens semaphores by handle")
    assert capsys.readouterr().err == ""
    try:
        open("/no/such/file/for/bench")
    except FileNotFoundError:
        preload._quiet_late_worker(*sys.exc_info())
    err = capsys.readouterr().err
    assert err.startswith("Traceback") and "/no/such/file/for/bench" in err, err
    assert sys.excepthook is not preload._quiet_late_worker  # only the server's
    # the other kind: the parent stopped writing the worker's process object
    import pickle
    from multiprocessing import spawn

    r, w = os.pipe()
    os.write(w, pickle.dumps({"a": list(range(100))})[:-20])
    os.close(w)
    try:
        spawn._main(r, os.open(os.devnull, os.O_RDONLY))
    except pickle.UnpicklingError:
        preload._quiet_late_worker(*sys.exc_info())
    assert capsys.readouterr().err == ""


@pytest.mark.skipif(not os.path.exists("/proc/self/stat"), reason="Linux's /proc")
def test_a_zombie_is_not_alive():
    """A parent killed and not yet reaped (a caller that reads bench's output to its end
    before it waits) is a zombie: the workers' watchdog took it for alive, and the workers
    and the fork server kept the caller's pipe open for ever."""
    import subprocess
    import sys

    from bench.forkserver import _alive

    p = subprocess.Popen([sys.executable, "-c", "pass"])
    for _ in range(400):  # until it has ended, not reaped
        with open(f"/proc/{p.pid}/stat") as f:
            if f.read().rpartition(")")[2].split()[0] == "Z":
                break
        time.sleep(0.01)
    try:
        assert _alive(p.pid) is False and _alive(os.getpid()) is True
    finally:
        p.wait()
    assert _alive(p.pid) is False


@pytest.mark.skipif(pool.START_METHOD != "forkserver", reason="a fork server's children")
def test_the_fork_servers_children_have_the_quiet_hook(tmp_path):
    import subprocess
    import sys

    code = textwrap.dedent("""
        import multiprocessing, sys

        def hook():
            return getattr(sys.excepthook, "__name__", "")

        if __name__ == "__main__":
            ctx = multiprocessing.get_context("forkserver")
            ctx.set_forkserver_preload(["bench.experiments.preload"])
            with ctx.Pool(1) as p:
                print(p.apply(hook))
        """)
    script = tmp_path / "hook.py"
    script.write_text(code)
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                         timeout=300, cwd=tmp_path)
    assert out.stdout.split() == ["_quiet_late_worker"], out.stderr
