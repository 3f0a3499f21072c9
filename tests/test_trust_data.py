"""Results a user can trust: one writer per output folder, only bench's own files removed,
resumed sweeps as whole as fresh ones, worker processes that die with their parent and
that fail a run they cannot load, and an interrupt hint that resumes where it stopped."""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from bench import config as cfg_mod
from bench.cli import app
from bench.experiments import plan_runs, run_sweep
from tests.conftest import ROOT
from tests.test_sweeps import same_series, sweep_config, without_compute

runner = CliRunner()
BENCH = [sys.executable, "-m", "bench.cli"]

#: The status words of a run that did not run to its end (bench.experiments.STATUS_WORDS).
UNFINISHED = ("failed", "diverged")


def start(args: list[str], **kw) -> subprocess.Popen:
    """Start ``bench`` with ``args`` in its own session, SIGINT at its default."""
    return subprocess.Popen([*BENCH, *args], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
                            **kw)


def wait_for_saved(proc: subprocess.Popen, out: Path, n: int, limit: float = 120) -> None:
    """Wait until ``n`` runs are saved under ``out`` while ``proc`` still runs."""
    t0 = time.time()
    while time.time() - t0 < limit:
        if len(list((out / "runs").glob("*.json"))) >= n:
            return
        if proc.poll() is not None:
            pytest.fail(f"the sweep ended too early: {proc.stderr.read()}")
        time.sleep(0.02)
    pytest.fail("no runs saved in time")


# --- item 5: two writers, one folder -------------------------------------------------------
def test_a_second_writer_is_refused_and_the_first_loses_no_run(tmp_path):
    # The first writer is stopped (SIGSTOP) mid-sweep while the second, a new process that
    # imports and checks before it meets the lock, tries: a stopped process still holds its
    # lock, and the race against a fast sweep on a quiet machine is gone (it finished first
    # once in CI when the runs were timed instead)
    path = sweep_config(tmp_path, t_final=10.0, timeseries=True,
                        grid='{ "mpc_fl.p" = [0.3, 0.4, 0.5, 0.6], "mpc_fl.N" = [3, 4, 5] }')
    n_runs = len(plan_runs(cfg_mod.load(path)))
    out = tmp_path / "o"
    first = start(["run", str(path), "-q", "--jobs", "1"])
    try:
        wait_for_saved(first, out, 2)
        os.killpg(first.pid, signal.SIGSTOP)
        try:
            second = subprocess.run([*BENCH, "run", str(path), "-q", "--jobs", "1",
                                     "--resume"],
                                    cwd=ROOT, capture_output=True, text=True, timeout=120)
            assert first.poll() is None  # refused while the first was writing
        finally:
            os.killpg(first.pid, signal.SIGCONT)
        assert second.returncode == 2, second.stderr
        line = second.stderr.strip()
        assert "\n" not in line
        assert line.startswith(f"{out}: another bench process (pid {first.pid}, started ")
        assert line.endswith("is writing here; wait for it, or use another --out")
        assert first.wait(timeout=300) == 0, first.stderr.read()
    finally:
        if first.poll() is None:
            first.kill()
    df = pd.read_csv(out / "metrics.csv")
    assert len(df) == n_runs and df.run_key.is_unique
    assert not df.status.str.startswith(UNFINISHED).any()
    for ts in df.timeseries:
        assert (out / ts).exists()
    assert not list(out.rglob("*.tmp"))
    # once the first is done, a second writer resumes (the lock went with its process)
    res = runner.invoke(app, ["run", str(path), "-q", "--jobs", "1", "--resume"])
    assert res.exit_code == 0 and f"{n_runs} resumed" in res.output, res.output


def test_a_killed_writers_lock_does_not_block_the_next(tmp_path):
    path = sweep_config(tmp_path, t_final=3.0,
                        grid='{ "mpc_fl.p" = [0.3, 0.4, 0.5, 0.6], "mpc_fl.N" = [3, 4, 5] }')
    out = tmp_path / "o"
    proc = start(["run", str(path), "-q", "--jobs", "1"])
    wait_for_saved(proc, out, 1)
    os.killpg(proc.pid, signal.SIGSTOP)  # held mid-sweep: a fast sweep cannot end first
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
    assert (out / ".bench.lock").exists()
    res = runner.invoke(app, ["run", str(path), "-q", "--jobs", "1", "--resume"])
    assert res.exit_code == 0, res.output


# --- item 6: bench removes only its own files ----------------------------------------------
USER_FILES = ("notes.png", "timeseries/mine.csv", "draft.tmp", ".mine.tmp", "runs/.x.tmp",
              "qp/keep.npz", "timeseries/.scratch.tmp")


@pytest.mark.parametrize("old_stamp", [False, True])
def test_overwrite_and_start_up_remove_only_what_bench_wrote(tmp_path, old_stamp):
    a = sweep_config(tmp_path, t_final=0.3, timeseries=True, grid='{ "mpc_fl.p" = [0.5] }')
    a.write_text(a.read_text().replace("plots = false", "plots = true").replace(
        "[sweep]\ngrid = { \"mpc_fl.p\" = [0.5] }", ""))
    out = tmp_path / "o"
    assert runner.invoke(app, ["run", str(a), "-q", "--jobs", "1",
                               "--record-qp"]).exit_code == 0
    ours = sorted(p.relative_to(out).as_posix() for p in out.rglob("*")
                  if p.is_file() and p.name not in ("sweep.json", ".bench.lock"))
    assert any(f.endswith(".png") for f in ours) and any(f.startswith("qp/") for f in ours)
    assert any(f.startswith("timeseries/") for f in ours)
    if old_stamp:  # a folder stamped before the stamp listed its files
        stamp = json.loads((out / "sweep.json").read_text())
        del stamp["files"]
        (out / "sweep.json").write_text(json.dumps(stamp))
    for f in USER_FILES:
        (out / f).parent.mkdir(parents=True, exist_ok=True)
        (out / f).write_text("the user's")
    if not old_stamp:  # a record that lists a user's files (edited by hand, another tool's)
        stamp = json.loads((out / "sweep.json").read_text())
        stamp["files"] += ["notes.png", "timeseries/mine.csv", "qp/keep.npz", "../x.txt"]
        (out / "sweep.json").write_text(json.dumps(stamp))
    leftover = out / "runs" / ".abc.json.4242.xyz.bench.tmp"  # what a killed bench left
    leftover.write_text("{")
    b = tmp_path / "b.toml"
    b.write_text(a.read_text().replace('name = "sw"', 'name = "other"').replace(
        'levels = ["none", 1.0]', 'levels = [2.0]'))
    res = runner.invoke(app, ["run", str(b), "-q", "--jobs", "1", "--overwrite"])
    assert res.exit_code == 0, res.output
    for f in USER_FILES:
        assert (out / f).read_text() == "the user's", f
    assert not leftover.exists()
    now = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()}
    rewritten = {"metrics.csv", "metrics.meta.json", "metrics.schema.json",
                 "timeseries.schema.json"}  # the new run's own
    assert not set(ours) & now - rewritten  # the old runs went
    assert "'other'" in json.loads((out / "metrics.schema.json").read_text())["description"]
    df = pd.read_csv(out / "metrics.csv")
    assert set(df.experiment) == {"other"} and set(df.constraint) == {"±2"}


# --- item 7: a resumed sweep is as whole as a fresh one --------------------------------------
def drawn(monkeypatch) -> dict:
    """Capture what each figure draws: {figure name: {controller: curves}}."""
    from bench import plots

    seen = {}

    def plot_level(path, runs, *args, **kw):
        seen[Path(path).name] = {label: c for label, c in runs}

    monkeypatch.setattr(plots, "plot_level", plot_level)
    return seen


def test_a_resumed_figure_draws_every_run_of_its_level(tmp_path, monkeypatch):
    path = sweep_config(tmp_path, t_final=0.5, grid='{ "mpc_fl.p" = [0.5] }')
    path.write_text(path.read_text().replace("plots = false", "plots = true").replace(
        "[sweep]\ngrid = { \"mpc_fl.p\" = [0.5] }", ""))
    cfg = cfg_mod.load(path)
    seen = drawn(monkeypatch)
    results, _ = run_sweep(cfg, jobs=1)
    fresh = {k: dict(v) for k, v in seen.items()}
    assert len(fresh) == 2 and all(set(v) == {"mpc_fl", "lqt_fl"} for v in fresh.values())
    gone = next(r for r in results if r.spec.controller.label == "lqt_fl")
    (tmp_path / "o" / "runs" / f"{gone.spec.key}.json").unlink()  # one run to do again
    seen.clear()
    results, _ = run_sweep(cfg, jobs=1, resume=True)
    assert sum(r.resumed for r in results) == 3
    assert seen.keys() == fresh.keys()
    for name, runs in fresh.items():
        assert set(seen[name]) == set(runs), name
        for label, c in runs.items():
            for a in ("t", "y", "u"):
                assert getattr(seen[name][label], a) == pytest.approx(getattr(c, a)), a


def test_switching_timeseries_on_reruns_the_runs_that_have_none(tmp_path):
    path = sweep_config(tmp_path, t_final=0.3, grid='{ "mpc_fl.p" = [0.3, 0.5] }')
    assert runner.invoke(app, ["run", str(path), "-q", "--jobs", "1"]).exit_code == 0
    path.write_text(path.read_text().replace("timeseries = false", "timeseries = true"))
    res = runner.invoke(app, ["run", str(path), "-q", "--jobs", "1", "--resume"])
    assert res.exit_code == 0 and "resumed" not in res.output, res.output
    fresh = tmp_path / "fresh"
    assert runner.invoke(app, ["run", str(path), "-q", "--jobs", "1", "--out",
                               str(fresh)]).exit_code == 0
    df = pd.read_csv(tmp_path / "o" / "metrics.csv")
    assert (df.timeseries == pd.read_csv(fresh / "metrics.csv").timeseries).all()
    for ts in df.timeseries:
        assert same_series(tmp_path / "o" / ts, fresh / ts)
    # and once written, they resume
    res = runner.invoke(app, ["run", str(path), "-q", "--jobs", "1", "--resume"])
    assert res.exit_code == 0 and f"{len(df)} resumed" in res.output


@pytest.mark.parametrize("rows", ["empty", "twice", "not a row"])
def test_a_run_file_without_one_row_per_output_is_run_again(tmp_path, rows):
    path = sweep_config(tmp_path, t_final=0.3, grid='{ "mpc_fl.p" = [0.3, 0.5] }')
    assert runner.invoke(app, ["run", str(path), "-q", "--jobs", "1"]).exit_code == 0
    before = without_compute(tmp_path / "o" / "metrics.csv")
    saved = sorted((tmp_path / "o" / "runs").glob("*.json"))
    record = json.loads(saved[0].read_text())
    record["rows"] = {"empty": [], "twice": record["rows"] * 2, "not a row": ["x"]}[rows]
    saved[0].write_text(json.dumps(record))
    res = runner.invoke(app, ["run", str(path), "-q", "--jobs", "1", "--resume"])
    assert res.exit_code == 0 and f"{len(saved) - 1} resumed" in res.output, res.output
    assert without_compute(tmp_path / "o" / "metrics.csv") == before


# --- item 17: workers die with their parent ------------------------------------------------
def test_the_workers_die_with_a_killed_parent(tmp_path):
    psutil = pytest.importorskip("psutil")
    # runs of tens of seconds each on the Python engine (compiled, they end in a tenth of a
    # second, before a loaded machine shows a worker at work): one left behind would still
    # be computing
    path = sweep_config(tmp_path, t_final=200.0, grid='{ "mpc_fl.p" = [0.3, 0.5] }',
                        extra='engine = "python"')
    proc = start(["run", str(path), "-q", "--jobs", "2"])
    parent = psutil.Process(proc.pid)
    kids = []
    try:
        t0 = time.time()
        while time.time() - t0 < 60:
            kids = [k for k in parent.children(recursive=True)
                    if k.cpu_times().user > 0.5]  # workers at work, not just started
            if len(kids) >= 2:
                break
            time.sleep(0.1)
        assert len(kids) >= 2, "no workers at work"
        kids = parent.children(recursive=True)
        os.kill(proc.pid, signal.SIGKILL)  # the parent alone, not its process group
        proc.wait(timeout=30)
        t0 = time.time()
        while time.time() - t0 < 10:
            alive = [k for k in kids if k.is_running() and k.status() != psutil.STATUS_ZOMBIE]
            if not alive:
                break
            time.sleep(0.1)
        assert not alive, f"orphaned: {[(k.pid, k.name()) for k in alive]}"
    finally:
        for k in kids:  # the processes this test started, by their pids
            try:
                k.kill()
            except psutil.Error:
                pass


# --- item 19: a worker that cannot load a run fails that run ------------------------------
PLANT_MODULE = '''
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Params:
    m: float = 1.0
    l: float = 0.5  # noqa: E741
    b: float = 0.2
    g: float = 9.81


class Pendulum:
    name = "pendulum"
    n_x, n_u, n_y = 2, 1, 1
    state_names, input_names, output_names = ("q", "q_dot"), ("u",), ("q",)
    relative_degrees = (2,)
    Params = Params

    def __init__(self, params=None, x0=None):
        self.params = params or Params()
        self.x0 = tuple(x0) if x0 is not None else (0.0, 0.0)

    def initial_state(self):
        return self.x0

    def dynamics(self, t, x, u):
        p = self.params
        return (x[1], (u[0] - p.b * x[1] - p.m * p.g * p.l * np.sin(x[0])) / (p.m * p.l**2))

    def output(self, x):
        return (x[0],)

    def equilibrium(self, y_ref):
        p = self.params
        return np.array([y_ref[0], 0.0]), np.array([p.m * p.g * p.l * np.sin(y_ref[0])])

    def fl_state(self, x):
        return (x[0], x[1])

    def linearizing_law(self, x):
        p = self.params
        return np.array([p.b * x[1] + p.m * p.g * p.l * np.sin(x[0])]), \\
            np.array([[p.m * p.l**2]])

    def fl_input(self, x, v):
        a, b = self.linearizing_law(x)
        return (a[0] + b[0, 0] * v[0],)
'''

SCRIPT = '''
import importlib.util
import sys

from bench import config, experiments, plants
{top}

if __name__ == "__main__":
{main}
    plants.PLANTS["mine"] = Pendulum
    cfg = config.load(sys.argv[1])
    results, _ = experiments.run_sweep(cfg, jobs=2)
    for r in results:
        print(r.status)
'''

FROM_A_PATH = '''
    spec = importlib.util.spec_from_file_location("mine", sys.argv[2])
    mod = importlib.util.module_from_spec(spec)
    sys.modules["mine"] = mod
    spec.loader.exec_module(mod)
    Pendulum = mod.Pendulum'''


@pytest.mark.parametrize("how", ["module from a path", "local class", "top of the script"])
def test_a_plant_the_workers_cannot_load_fails_its_runs_and_nothing_hangs(tmp_path, how):
    lib = tmp_path / "lib"
    lib.mkdir()
    (lib / "mine.py").write_text(PLANT_MODULE)
    top, main = "", FROM_A_PATH
    if how == "local class":
        main = FROM_A_PATH + textwrap.indent(textwrap.dedent("""

            def local(base):
                class Params(base.Params):
                    pass

                class Pendulum(base):
                    pass

                Pendulum.Params = Params
                return Pendulum

            Pendulum = local(mod.Pendulum)"""), "    ")
    elif how == "top of the script":
        top, main = PLANT_MODULE, "    pass"
    (tmp_path / "user.py").write_text(SCRIPT.format(top=top, main=main))
    (tmp_path / "p.toml").write_text(textwrap.dedent(f"""
        [experiment]
        name = "p"
        dt = 0.01
        t_final = 0.5
        output = "{(tmp_path / 'out').as_posix()}"
        plots = false
        [plant]
        name = "mine"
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
        """))
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    done = subprocess.run([sys.executable, str(tmp_path / "user.py"), str(tmp_path / "p.toml"),
                           str(lib / "mine.py")], cwd=tmp_path, capture_output=True, text=True,
                          timeout=120, env=env)
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
    statuses = done.stdout.split("\n")[:-1]
    df = pd.read_csv(tmp_path / "out" / "metrics.csv")
    assert len(statuses) == len(df) == 4
    if how == "top of the script":  # importable by the workers: the runs run
        assert not any(s.startswith(UNFINISHED) for s in statuses), statuses
        return
    assert list(df.status) == statuses
    why = {"module from a path": "the worker process could not load what the run needs "
                                 "(ModuleNotFoundError: No module named 'mine'",
           "local class": "cannot send the run to a worker process"}[how]
    assert all(s.startswith(f"failed: {why}") for s in statuses), statuses
    assert all("--jobs 1" in s for s in statuses)
    # not saved as done: a resume (once the module is importable) runs them
    assert not list((tmp_path / "out" / "runs").glob("*.json"))


def test_a_worker_that_dies_fails_only_its_own_run(tmp_path, monkeypatch):
    from bench.controllers import CONTROLLERS

    path = sweep_config(tmp_path, t_final=0.3, grid='{ "mpc_fl.p" = [0.3, 0.5] }')
    path.write_text(path.read_text().replace('name = "lqt_fl"', 'name = "lqt_fl"\n'
                                             '[[controller]]\nname = "dies"'))
    monkeypatch.setitem(CONTROLLERS, "dies", Dies)
    monkeypatch.setenv("BENCH_TEST_PARENT", str(os.getpid()))
    cfg = cfg_mod.load(path)
    (cfg.output / "runs").mkdir(parents=True)
    monkeypatch.setenv("BENCH_TEST_STRAY", str(cfg.output / "runs"))
    results, _ = run_sweep(cfg, jobs=2)
    dead = [r for r in results if r.spec.controller.label == "dies"]
    assert dead and all(r.status.startswith("failed: its worker process died") for r in dead)
    assert not any(r.status.startswith(UNFINISHED) for r in results if r not in dead)
    # the killed workers' temporary files are gone once the sweep is done
    assert not list(cfg.output.rglob("*.bench.tmp"))


def test_a_run_a_dask_worker_cannot_load_fails_alone(tmp_path, monkeypatch):
    distributed = pytest.importorskip("distributed")
    from bench.controllers import CONTROLLERS

    path = sweep_config(tmp_path, t_final=0.3, grid='{ "mpc_fl.p" = [0.5] }')
    path.write_text(path.read_text().replace('name = "lqt_fl"', 'name = "lqt_fl"\n'
                                             '[[controller]]\nname = "dies"'))
    monkeypatch.setitem(CONTROLLERS, "dies", Dies)  # in this process only, not on Dask's
    monkeypatch.setenv("BENCH_TEST_PARENT", str(os.getpid()))
    cfg = cfg_mod.load(path)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        results, _ = run_sweep(cfg, scheduler=cluster.scheduler_address)
    dead = [r for r in results if r.spec.controller.label == "dies"]
    assert dead and all(r.status.startswith("failed: the Dask worker failed") for r in dead)
    assert not any(r.status.startswith(UNFINISHED) for r in results if r not in dead)


@dataclass(frozen=True)
class DiesParams:
    """No parameters."""


class Dies:
    """A controller whose worker process dies as its run starts (as if killed)."""

    name = "dies"
    Params = DiesParams

    def __init__(self, params=None, qp=None, qp_options=None):
        self.params = params

    def reset(self, plant, dt, bounds):
        if os.environ.get("BENCH_TEST_PARENT") != str(os.getpid()):
            stray = os.environ.get("BENCH_TEST_STRAY")
            if stray:  # as if killed while it saved a run: its temporary file stays
                Path(stray, f".x.json.{os.getpid()}.abc.bench.tmp").write_text("half")
            os._exit(9)

    def step(self, t, x, r):  # pragma: no cover - never reached
        return [0.0]


# --- item 20: the interrupt hint resumes where it stopped ----------------------------------
def test_the_interrupt_hint_resumes_into_the_same_folder(tmp_path):
    path = sweep_config(tmp_path, t_final=3.0, timeseries=True,
                        grid='{ "mpc_fl.p" = [0.3, 0.4, 0.5, 0.6], "mpc_fl.N" = [3, 4, 5] }')
    n_runs = len(plan_runs(cfg_mod.load(path)))
    mine = tmp_path / "my work"  # a space: the hint must quote it
    proc = start(["run", str(path), "--out", str(mine), "--qp", "hildreth", "--jobs", "2"])
    wait_for_saved(proc, mine, 3)
    os.killpg(proc.pid, signal.SIGSTOP)  # held mid-sweep: a fast sweep cannot end first
    os.killpg(proc.pid, signal.SIGINT)  # delivered when the group goes on
    os.killpg(proc.pid, signal.SIGCONT)
    assert proc.wait(timeout=60) == 130
    hint = proc.stderr.read().strip().splitlines()[-1]
    command = hint.split("`")[1]
    words = shlex.split(command)
    assert words[:2] == ["bench", "run"] and words[-1] == "--resume"
    assert ["--out", str(mine)] == words[words.index("--out"):words.index("--out") + 2]
    assert "--qp" in words and "--jobs" in words
    saved = len(list((mine / "runs").glob("*.json")))
    done = subprocess.run([*BENCH, *words[1:]], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    assert f"{saved} resumed" in done.stdout
    assert len(pd.read_csv(mine / "metrics.csv")) == n_runs
    assert not (tmp_path / "o").exists()  # not into the config's own folder


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads /proc (Linux)")
def test_the_fork_server_ignores_ctrl_c_from_its_start(tmp_path):
    """A Ctrl-C in the first seconds hit the fork server while it imported bench, and its
    KeyboardInterrupt traceback followed bench's one-line message. It is started with
    SIGINT ignored: seen in its signal mask from its first moments, before its imports end."""
    psutil = pytest.importorskip("psutil")  # with distributed, in the test extra

    path = sweep_config(tmp_path, t_final=3.0, grid='{ "mpc_fl.p" = [0.3, 0.4] }')
    proc = start(["run", str(path), "--out", str(tmp_path / "o"), "--jobs", "2", "-q"])
    try:
        server, t0 = None, time.time()
        while server is None and time.time() - t0 < 60 and proc.poll() is None:
            for child in psutil.Process(proc.pid).children():
                try:
                    if "forkserver" in " ".join(child.cmdline()):
                        server = child
                except psutil.Error:
                    pass
            time.sleep(0.005)
        assert server is not None, "no fork server started"
        status = Path(f"/proc/{server.pid}/status").read_text()
        ignored = int(next(ln for ln in status.splitlines()
                           if ln.startswith("SigIgn:")).split()[1], 16)
        assert ignored & (1 << (signal.SIGINT - 1)), status
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)


# --- workers that save their own runs ---------------------------------------------------------
def _save_slowly(path: str, ready: str) -> None:
    """In a process set up as a pool's worker: start writing ``path``, say so, and hang."""
    from bench.experiments import pool
    from bench.results import atomic_write

    pool._start_worker(os.getppid(), pool._registry_blob())

    def write(tmp):
        tmp.write_text("half a run")
        Path(ready).touch()
        time.sleep(60)

    atomic_write(Path(path), write)


def test_a_worker_stopped_while_it_saves_a_run_leaves_no_temporary_file(tmp_path):
    """The parent stops its workers with SIGTERM (Ctrl-C, :func:`pool._stop_pool`); a worker
    stopped in the middle of saving a run removes its temporary file, and the run's file
    is not there (half a run is never a result)."""
    import multiprocessing

    from bench.results import TMP_SUFFIX

    target, ready = tmp_path / "runs" / "key.json", tmp_path / "ready"
    proc = multiprocessing.get_context("spawn").Process(
        target=_save_slowly, args=(str(target), str(ready)))
    proc.start()
    t0 = time.time()
    while not ready.exists() and time.time() - t0 < 60 and proc.is_alive():
        time.sleep(0.02)
    assert ready.exists() and list(target.parent.glob(f".*{TMP_SUFFIX}"))  # it is writing
    proc.terminate()  # SIGTERM, as _stop_pool sends
    proc.join(30)
    assert proc.exitcode == 128 + signal.SIGTERM
    assert not target.exists()
    assert not list(target.parent.glob(f".*{TMP_SUFFIX}"))
