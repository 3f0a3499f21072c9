"""Automation: tests, lint, a smoke run, and the benchmarks quoted in the README.

Run ``nox -l`` to list the sessions, ``nox -s speed`` for one of them.
"""

import nox

nox.options.sessions = ["lint", "tests", "smoke"]
PY = "3.11"


@nox.session(python=PY)
def tests(session):
    session.install("-e", ".[test]")
    session.run("python", "-m", "pytest", "-q", *session.posargs)


@nox.session(python=PY)
def lint(session):
    session.install("ruff")
    session.run("ruff", "check", "bench", "tests", "noxfile.py")


@nox.session(python=PY)
def smoke(session):
    """A short bench run: Case B cut to 5 s, written to a temporary folder."""
    session.install("-e", ".")
    tmp = session.create_tmp()
    src = open("configs/flexjoint_caseB.toml").read()
    cfg = src.replace("t_final = 100.0", "t_final = 5.0").replace(
        'output = "results/flexjoint_caseB"', f'output = "{tmp}/smoke"')
    path = f"{tmp}/smoke.toml"
    with open(path, "w") as fh:
        fh.write(cfg)
    session.run("bench", "run", path)


@nox.session(python=PY)
def speed(session):
    """The README's speed figures: both engines side by side, cold and warm compile caches,
    and the committed results/paper/timing.md (see :func:`committed_timing`)."""
    import time

    session.install("-e", ".[nmpc]")  # NMPC: the timing of the runs beyond the paper
    tmp = session.create_tmp()
    cold = f"{tmp}/cache"
    for label, env in (("cold cache, compile included", {"BENCH_CACHE_DIR": cold}),
                       ("warm cache", {"BENCH_CACHE_DIR": cold})):
        for engine in ("compiled", "python"):
            if engine == "python" and label.startswith("cold"):
                continue
            t0 = time.perf_counter()
            session.run("bench", "run", "-q", "configs/flexjoint_caseB.toml", "--engine",
                        engine, "--out", f"{tmp}/caseB_{engine}", "--overwrite", env=env,
                        silent=True)
            session.log(f"bench run configs/flexjoint_caseB.toml --engine {engine} ({label}): "
                        f"{time.perf_counter() - t0:.2f} s wall, start-up and files included")
    session.run("bench", "speed", "configs/flexjoint_caseB.toml")
    session.run("bench", "speed", "configs/flexjoint_caseA.toml")
    committed_timing(session, tmp)


def committed_timing(session, tmp):
    """Write the committed results/paper/timing.md from a fresh bench compare of its own.

    bench compare writes its run's times to timing.local.md, which is not committed, so
    that a clone stays clean; this is the one writer of timing.md. The variants are left
    out: the timing tables hold the stated cases and the runs beyond the paper.
    """
    import datetime
    import os
    from pathlib import Path

    session.run("bench", "compare", "--no-reuse", "--no-variant", "--out", f"{tmp}/compare",
                silent=True)
    title, source, rest = Path(tmp, "compare", "timing.local.md").read_text().split("\n\n", 2)
    if "this run of `bench compare`" not in source:
        session.error(f"timing.local.md: its second paragraph changed: {source!r}")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    stamp = (f"Written by `nox -s speed` on {datetime.date.today():%Y-%m-%d} ({cores} cores), "
             "from a `bench compare --no-reuse --no-variant` of its own; `bench compare` "
             "writes its own run's times to `timing.local.md`, which is not committed.")
    Path("results/paper/timing.md").write_text(f"{title}\n\n{stamp}\n\n{rest}")
    session.log("wrote results/paper/timing.md")


@nox.session(python=PY)
def hold_study(session):
    """The README's table on holding u or v between samples, at dt = 0.01, 0.005, 0.001."""
    session.install("-e", ".")
    session.run("bench", "hold-study", "configs/flexjoint_caseA.toml", "--csv",
                "results/hold_study_caseA.csv")


@nox.session(python=PY)
def sweep(session):
    """The README's sweep figures: 504 short MPC-FL runs with 1 and 2 processes."""
    session.install("-e", ".[dask]")
    tmp = session.create_tmp()
    for jobs in ("1", "2"):
        session.run("bench", "run", "configs/sweep_flexjoint_mpcfl.toml", "-q", "--jobs", jobs,
                    "--out", f"{tmp}/jobs{jobs}", "--overwrite")


@nox.session(python=PY)
def compare_speed(session):
    """The README's bench compare timing: the paper's 42 runs N times (default 5), each wall
    time and the median (the target is 30 s on 2 cores). ``nox -s compare_speed -- 10``."""
    import statistics
    import time

    n = int(session.posargs[0]) if session.posargs else 5
    session.install(".")
    tmp = session.create_tmp()
    walls = []
    for i in range(n):
        t0 = time.perf_counter()
        session.run("bench", "compare", "--no-reuse", "--no-variant", "--no-beyond", "--out",
                    f"{tmp}/compare", silent=True)
        walls.append(time.perf_counter() - t0)
        session.log(f"bench compare --no-variant --no-beyond, run {i + 1}: {walls[-1]:.1f} s")
    session.log(f"median of {n}: {statistics.median(walls):.1f} s; all: "
                + ", ".join(f"{w:.1f}" for w in sorted(walls)) + " s")


def _parallel_ceiling(session) -> float:
    """Return how much faster two CPU-bound processes get through twice the work of one.

    ``2 x t1 / t2``, a pure-Python loop of about a second: 2.0 on two free cores; less
    when the host's other tenants share them, which no ``--jobs`` can beat.
    """
    import subprocess
    import sys
    import time

    loop = [sys.executable, "-c", "s = 0\nfor i in range(15_000_000): s += i"]
    t0 = time.perf_counter()
    subprocess.run(loop, check=True)
    t1 = time.perf_counter() - t0
    t0 = time.perf_counter()
    procs = [subprocess.Popen(loop) for _ in range(2)]
    for p in procs:
        p.wait()
    t2 = time.perf_counter() - t0
    session.log(f"one CPU-bound process {t1:.2f} s, two at once {t2:.2f} s")
    return 2 * t1 / t2


@nox.session(python=PY)
def robust_speed(session):
    """Issue 15's targets for ``bench robust``: a 100-draw board of the joint's four
    controllers (400 runs of 30 s) with ``--jobs 1`` and ``--jobs 2``, interleaved, N times
    each (default 2); the walls, their medians, the ratio, and whether the two
    ``robustness.csv`` agree apart from the compute columns; before each pair, the machine's
    own parallel ceiling (:func:`_parallel_ceiling`). ``nox -s robust_speed -- 3``; a second
    number sets the draws (``-- 3 500``: 2,000 runs, where the pool's fixed 4 s of start and
    writing weigh less)."""
    import re
    import statistics
    import time
    from pathlib import Path

    n = int(session.posargs[0]) if session.posargs else 2
    draws = int(session.posargs[1]) if len(session.posargs) > 1 else 100
    session.install(".")
    tmp = Path(session.create_tmp())
    text = Path("configs/robust_flexjoint_caseA.toml").read_text()
    text = re.sub(r"^t_final = .*$", "t_final = 30.0", text, count=1, flags=re.M)
    text = re.sub(r"^draws = .*$", f"draws = {draws}", text, count=1, flags=re.M)
    text = text.split("\n[robustness.perturbations]\n")[0] + \
        "\n[robustness.perturbations]\nK_10 = { params = { K = 0.1 } }\n"
    cfg = tmp / "board_30s.toml"
    cfg.write_text(text)
    walls = {"1": [], "2": []}
    ceilings = []
    for i in range(n):
        ceilings.append(_parallel_ceiling(session))
        for jobs in ("1", "2"):
            out = tmp / f"jobs{jobs}_{i}"
            t0 = time.perf_counter()
            session.run("bench", "robust", str(cfg), "-q", "--jobs", jobs, "--out", str(out),
                        "--overwrite", silent=True)
            walls[jobs].append(time.perf_counter() - t0)
            session.log(f"--jobs {jobs}, run {i + 1}: {walls[jobs][-1]:.1f} s")
    m1, m2 = (statistics.median(walls[j]) for j in ("1", "2"))
    session.log(f"{4 * draws} runs of 30 s: median --jobs 1 {m1:.1f} s, --jobs 2 {m2:.1f} s, "
                f"ratio {m1 / m2:.2f}")
    session.log(f"this machine's own ceiling meanwhile (two CPU-bound processes against one, "
                f"2 x t1 / t2): {', '.join(f'{c:.2f}' for c in ceilings)}")
    import csv

    def rows(path):
        with open(path) as fh:
            return [{k: v for k, v in r.items() if not k.startswith("compute")
                     and k != "compile_s"} for r in csv.DictReader(fh)]
    same = rows(tmp / "jobs1_0" / "robustness.csv") == rows(tmp / "jobs2_0" / "robustness.csv")
    session.log(f"robustness.csv with --jobs 1 and --jobs 2 identical apart from compute "
                f"columns: {same}")
    if not same:
        session.error("the two boards differ")


SYMBOLIC_SPEED = """
import statistics, timeit
from bench.plants import FlexJoint, TwoLink
from bench.symbolic import symbolic_plant

for plant in (FlexJoint(), TwoLink()):
    m = plant.symbolic_model()
    Generated = symbolic_plant(plant.name + "_generated", {s: "" for s in m.states},
                               {s: "" for s in m.inputs}, list(m.f), {h: "" for h in m.h},
                               m.params)
    gen = Generated()
    x, u = [0.3, 0.1, 0.2, -0.1], [1.0] * plant.n_u
    walls = {"hand-written": [], "generated": []}
    for _ in range(7):  # interleaved rounds; each the best of 3 x 20,000 calls
        for name, f in (("hand-written", plant.dynamics), ("generated", gen.dynamics)):
            walls[name].append(min(timeit.repeat(lambda: f(0.0, x, u), number=20000,
                                                 repeat=3)) / 20000)
    h, g = (statistics.median(walls[k]) for k in ("hand-written", "generated"))
    print(f"{plant.name}: dynamics per call, hand-written {h * 1e6:.3f} us, generated "
          f"{g * 1e6:.3f} us (medians of 7 rounds), ratio {g / h:.2f} (target <= 1.5)")
    # compiled: each kernel called 1e6 times inside a compiled loop (its own x each time)
    import time
    import numpy as np
    from numba import njit

    def looped(dyn):
        @njit
        def loop(x, u, p, xdot, n):
            acc = 0.0
            for i in range(n):
                x[0] = 0.3 + 1e-9 * i
                dyn(0.0, x, u, p, xdot)
                acc += xdot[-1]
            return acc
        return loop

    kernels = {"hand-written": plant.kernel(), "generated": gen.kernel()}
    loops = {k: looped(pk.dynamics) for k, pk in kernels.items()}
    walls = {k: [] for k in loops}
    args = (np.array(x), np.array(u))
    for _ in range(7):
        for name, loop in loops.items():
            pk = kernels[name]
            loop(*args, pk.params, np.zeros(len(x)), 10)  # compiled first
            t0 = time.perf_counter()
            loop(*args, pk.params, np.zeros(len(x)), 1_000_000)
            walls[name].append((time.perf_counter() - t0) / 1e6)
    h, g = (statistics.median(walls[k]) for k in ("hand-written", "generated"))
    print(f"{plant.name}: compiled dynamics per call, hand-written {h * 1e9:.1f} ns, "
          f"generated {g * 1e9:.1f} ns (medians of 7 rounds), ratio {g / h:.2f} "
          f"(target <= 1.5)")
"""


@nox.session(python=PY)
def symbolic_speed(session):
    """Issue 16's target: a plant's generated dynamics (bench.symbolic, from the built-ins'
    symbolic models) against the hand-written ones, per evaluation, side by side."""
    session.install(".")
    session.run("python", "-c", SYMBOLIC_SPEED)
