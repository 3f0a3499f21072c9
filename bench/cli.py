"""The ``bench`` command line: the only module that prints, exits or reads argv."""

from __future__ import annotations

import math
import os
import sys

# The matrices here are tiny (at most 20 x 20): BLAS threads only fight over the cores,
# the more so when runs go to separate processes. Pin them before numpy is imported.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
# ruff: noqa: E402 - the imports below come after the pinning on purpose
import time
import warnings
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from bench.errors import BenchError

try:  # recent Typer carries its own copy of click
    from typer._click import exceptions as _click_exc
except ImportError:  # pragma: no cover - Typer on the click package
    from click import exceptions as _click_exc
#: Plain ``bench`` shows the help (click >= 8.2 raises this usage error for it).
_NoArgsIsHelp = getattr(_click_exc, "NoArgsIsHelpError", ())


def _usage(exc: _click_exc.UsageError, name: str | None = None) -> None:
    """Print a usage error as one line naming the verb, and exit with 2.

    A bad option value, an unknown option or verb, a missing argument:
    ``bench run: Invalid value for '--jobs': ...``. ``name`` is the verb being parsed, for
    the errors that carry no context of their own.
    """
    ctx = exc.ctx
    if ctx is not None and ctx.parent is not None:
        name = ctx.info_name
    verb = f"bench {name}" if name else "bench"
    message = " ".join(exc.format_message().split())
    print(f"{verb}: {message} (see `{verb} --help`)", file=sys.stderr)
    raise typer.Exit(code=2)


class OneLineUsageErrors(typer.core.TyperGroup):
    """The ``bench`` group, whose usage errors are one line (:func:`_usage`).

    Not the boxed Rich message: both from the console script and through ``CliRunner``.
    """

    def make_context(self, info_name, args, parent=None, **extra):
        """Parse the group's own options; a usage error there is one line."""
        try:
            return super().make_context(info_name, args, parent, **extra)
        except _NoArgsIsHelp:
            raise  # plain ``bench``: the help, exit code 2
        except _click_exc.UsageError as exc:
            _usage(exc)

    def invoke(self, ctx):
        """Run the verb; a usage error in its options or arguments is one line."""
        try:
            return super().invoke(ctx)
        except _click_exc.UsageError as exc:  # the verb's options and arguments, an unknown verb
            _usage(exc, ctx.invoked_subcommand)


def _bare_flags(params: list) -> list:
    """Give the flags (``--quiet``, ``--reuse/--no-reuse``, ``--help``) no value in the help.

    Typer's Rich help shows ``<bool>`` beside a flag, as if it took a value; an empty
    metavar shows nothing there, and a flag still refuses a value (``--quiet=yes``).
    """
    for p in params:
        if getattr(p, "is_flag", False) and p.metavar is None:
            p.metavar = ""
    return params


class Verb(typer.core.TyperCommand):
    """A ``bench`` verb, whose help shows no value on a flag (:func:`_bare_flags`)."""

    def get_params(self, ctx):
        """Return the verb's parameters, its flags without a metavar."""
        return _bare_flags(super().get_params(ctx))


class Bench(OneLineUsageErrors):
    """The ``bench`` group: one-line usage errors, and no value shown on a flag."""

    def get_params(self, ctx):
        """Return the group's parameters (``--version``, ``--help``) without a metavar."""
        return _bare_flags(super().get_params(ctx))


app = typer.Typer(add_completion=False, no_args_is_help=True, cls=Bench,
                  help="Benchmark harness for nonlinear MPC tracking control with input "
                       "constraints (Kuo & Pongpanyaporn 2022, reproduced).")


def _version(value: bool) -> None:
    if value:
        from bench import __version__

        print(f"bench {__version__}")
        raise typer.Exit()


@app.callback()
def main(version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                               help="Print bench's version and exit.")]
         = False):
    """Benchmark harness for nonlinear MPC tracking control with input constraints."""
# Rich falls back to 80 columns when not on a terminal (CI logs, pipes): too narrow for tables.
#: bench prints names, labels, paths and prose as they are: never as Rich markup, in which
#: ``nmpc[sqp-qrqp]`` read as ``nmpc`` and ``chi = [x'; e]`` lost its brackets.
out = Console(width=None if sys.stdout.isatty() else 150, markup=False)
err = Console(stderr=True, markup=False)


def _fail(exc: BenchError) -> None:
    print(str(exc).splitlines()[0], file=sys.stderr)
    raise typer.Exit(code=2)


def _warn(*cfgs) -> None:
    """Print each config's warnings, one line each on stderr, after a successful check."""
    for cfg in cfgs:
        for w in cfg.warnings:
            print(f"warning: {w}", file=sys.stderr)


def _fmt(v, digits=4) -> str:
    if isinstance(v, float):
        return "—" if math.isnan(v) else f"{v:.{digits}f}"
    return str(v)


def _fmt_swept(v) -> str:
    """Format a sweep key's value as the config wrote it (``3``, ``50.0``; ``—``: not set)."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "—"
    if isinstance(v, float):
        return repr(v)  # the shortest form that reads back as the same float: 50.0, 0.0001
    return str(v)


def _path(value: str | Path) -> Path:
    """Parse a path option; an empty one (``--out ""``, an unset variable) is refused."""
    value = str(value)  # the defaults come as paths
    if not value.strip():
        raise typer.BadParameter("expected a path, got an empty one")
    if "\0" in value:
        raise typer.BadParameter("expected a path without a NUL byte")
    return Path(value)


def _config(value: str | Path) -> Path:
    """Parse a config argument: a path, or the name of a shipped config (``flexjoint_caseB``)."""
    from bench import shipped

    if "\0" in str(value):
        raise typer.BadParameter("expected a path without a NUL byte")
    if not str(value).strip():
        raise typer.BadParameter("expected a config file or a shipped config's name, got an "
                                 "empty one")
    return shipped.resolve(str(value))


ConfigArg = Annotated[Path, typer.Argument(parser=_config, help="Experiment config (TOML), or "
                                           "the name of one of the paper's (flexjoint_caseB).")]
EngineOpt = Annotated[str | None, typer.Option(
    "--engine", help="auto, compiled or python: which engine runs the closed loop, overriding "
    "the config's experiment.engine (auto: compiled where every part has a compiled form).")]


def _interrupted_at_start():
    """Say that a Ctrl-C came while bench started (its imports), and exit 130."""
    print("interrupted before any run (bench was starting); nothing was written",
          file=sys.stderr)
    raise typer.Exit(code=130) from None


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _warn_other_code(results) -> None:
    """Say on stderr how many resumed runs were saved by other code than this one's."""
    stale = sum(getattr(r, "other_code", False) for r in results)
    if stale:
        print(f"warning: {stale} resumed run(s) were saved by other code (bench's or a "
              f"plugin's sources changed since): reused as they are; --overwrite runs them "
              f"again", file=sys.stderr)


@app.command(cls=Verb)
def run(config: ConfigArg,
        out_dir: Annotated[Path | None, typer.Option("--out", parser=_path, help="Output folder "
                           "(default: the config's experiment.output).")] = None,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
        qp: Annotated[str | None, typer.Option("--qp", help="QP back end for every "
                      "controller, overriding the config (hildreth or an installed "
                      "qpsolvers solver).")] = None,
        record_qp: Annotated[bool, typer.Option("--record-qp", help="Save every QP the MPC "
                             "controllers solve to <output>/qp/*.npz.")] = False,
        engine: EngineOpt = None,
        jobs: Annotated[int | None, typer.Option(min=1, help="Processes (default: the "
                        "number of cores).")] = None,
        scheduler: Annotated[str | None, typer.Option(help="Address of a Dask scheduler "
                             "(tcp://host:8786): run there instead of in local processes; "
                             "needs the dask extra.")] = None,
        resume: Annotated[bool, typer.Option("--resume", help="Skip the runs that already "
                          "have results in the output folder.")] = False,
        overwrite: Annotated[bool, typer.Option("--overwrite", help="Write over results of "
                             "another config in the output folder.")] = False,
        yes: Annotated[bool, typer.Option("--yes", help="Run a config past the ceiling on "
                       "work (100,000 runs, 2e8 samples or 2e9 RK4 sub-steps).")] = False,
        plots: Annotated[bool | None, typer.Option("--plots/--no-plots", help="Draw the "
                         "figures, or not, overriding experiment.plots (a sweep's: each "
                         "metric against each swept key, under <output>/figures).")] = None):
    """Run every controller at every constraint level (and sweep point) of CONFIG."""
    if engine not in (None, "auto", "compiled", "python"):
        print(f"--engine: expected auto, compiled or python, got {engine!r}", file=sys.stderr)
        raise typer.Exit(code=2)
    try:  # a Ctrl-C while bench starts is one line too
        if scheduler is None:  # the workers' imports while this process imports, reads, checks
            from bench.forkserver import start_workers_early

            start_workers_early(jobs or _cores())
        from bench import config as cfg_mod
        from bench import experiments, workload
    except KeyboardInterrupt:
        _interrupted_at_start()

    def budget(c):  # before any sweep point is resolved
        work = workload.estimate(c)
        if not yes:
            workload.refuse(work, c.source)
        if work.seconds > workload.NOTE_S:
            print(f"{config}: {work.describe()}", file=sys.stderr)

    try:
        with Progress(TextColumn("{task.description}", markup=False), BarColumn(),
                      MofNCompleteColumn(),
                      TimeElapsedColumn(), console=err, disable=quiet or not err.is_terminal,
                      transient=True) as bar:
            task = bar.add_task(f"{config}: reading", total=None)

            def step(what):
                return lambda i, n: bar.update(task, description=f"{config}: {what}",
                                               completed=i, total=n)
            cfg = cfg_mod.load(config, qp, step("resolving sweep points"), budget, engine)
            experiments.preload_loops([cfg])
            experiments.check(cfg, out_dir, step("checking sweep points"),
                              1 if scheduler else jobs or _cores())
            if plots is not None:
                import dataclasses

                cfg = dataclasses.replace(cfg, plots=plots)
    except KeyboardInterrupt:  # reading or checking: nothing written yet
        print(f"interrupted before any run ({config} was being read and checked); nothing "
              "was written", file=sys.stderr)
        raise typer.Exit(code=130) from None
    except BenchError as exc:
        if engine is not None and getattr(exc, "key", None) == "experiment.engine":
            print(f"--engine: expected {exc.expected} (in {config}), got {engine!r}",
                  file=sys.stderr)
            raise typer.Exit(code=2) from None  # the value came from the command line
        _fail(exc)
    if record_qp and cfg.engine == "compiled":
        said = "--engine" if engine is not None else "experiment.engine"
        print(f"{config}: --record-qp: QPs are recorded on the Python engine only, and "
              f"{said} is 'compiled' (use --engine auto or python)", file=sys.stderr)
        raise typer.Exit(code=2)
    if cfg.engine != "python" and not record_qp:
        from bench.codekey import cache_problem

        why = cache_problem()
        if why:
            print(f"compile cache: expected a folder bench can write ({why}); set "
                  "BENCH_CACHE_DIR to one, or run with --engine python", file=sys.stderr)
            raise typer.Exit(code=2)
    pairs = experiments.plan_runs(cfg)
    n_runs, where = len(pairs), Path(out_dir or cfg.output)
    try:  # refused input first (a scheduler that is not there too), then the warnings
        experiments.guard_output(cfg, where, resume, overwrite,
                                 experiments.config_hash(cfg, pairs))
        experiments.check_unlocked(where)
        if scheduler is not None:
            from bench.distributed import connect

            client = connect(scheduler)
    except BenchError as exc:
        _fail(exc)
    _warn(cfg)
    t0 = time.perf_counter()

    def saved() -> int:
        return sum((where / experiments.RUNS_DIR / f"{s.key}.json").exists() for _, s in pairs)
    try:
        with Progress(TextColumn("{task.description}", markup=False), BarColumn(),
                      MofNCompleteColumn(),
                      TimeElapsedColumn(), console=err, disable=quiet or not err.is_terminal,
                      transient=True) as bar:
            task = bar.add_task(f"{cfg.name}", total=n_runs,
                                completed=saved() if resume else 0)

            def tick(spec, res):
                bar.update(task, advance=1, description=f"{cfg.name}: "
                           f"{spec.controller.label} {spec.bounds.label}")

            if scheduler is None:  # the compiled loops first, said (cold: seconds a kind)
                bar.update(task, description=f"{cfg.name}: compiling or loading the compiled "
                           "loops (compiled once after an install, then cached)")
                cold = experiments.uncached(pairs) if not record_qp else 0
                warm_s = experiments.warm(pairs, record_qp, min(jobs or _cores(), n_runs))
                bar.update(task, description=f"{cfg.name}")
                if cold:  # a compile, not a load (a load on a busy machine took 1.8 s)
                    print(f"{cfg.name}: compiled loops ready in {warm_s:.1f} s (compiled once "
                          "after an install or a change of bench, then loaded from the "
                          "cache)", file=sys.stderr)
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("default")  # each distinct one once, as a line below
                results, written = experiments.run_sweep(cfg, out_dir, jobs or _cores(),
                                                         client if scheduler else None,
                                                         resume, overwrite, tick, record_qp)
    except BenchError as exc:
        _fail(exc)
    except KeyboardInterrupt:
        import shlex

        again = ["bench", "run", str(config)]  # the command as given, and --resume
        for flag, value in (("--out", out_dir), ("--qp", qp), ("--engine", engine),
                            ("--jobs", jobs),
                            ("--scheduler", scheduler)):
            if value is not None:
                again += [flag, str(value)]
        again += ["--record-qp"] * record_qp + ["-q"] * quiet + ["--yes"] * yes + ["--resume"]
        again += [] if plots is None else ["--plots" if plots else "--no-plots"]
        print(f"interrupted: {saved()} of {n_runs} runs saved under {where}; "
              f"`{shlex.join(again)}` does the rest", file=sys.stderr)
        raise typer.Exit(code=130) from None
    except OSError as exc:
        key = "--out" if out_dir is not None else "experiment.output"
        print(f"{config}: {key}: could not write under {where} ({exc})", file=sys.stderr)
        raise typer.Exit(code=2) from None
    wall = time.perf_counter() - t0
    said = list(dict.fromkeys(str(w.message).splitlines()[0] for w in caught))
    for w in said[:10]:  # a figure not written, a numpy warning of a run in this process
        print(f"warning: {w}", file=sys.stderr)
    if len(said) > 10:
        print(f"warning: and {len(said) - 10} more", file=sys.stderr)
    reused = sum(r.resumed for r in results)
    _warn_other_code(results)
    title = f"{cfg.name} ({len(results)} runs" + (f", {reused} resumed" if reused else "") + \
        f", {wall:.2f} s)"
    if len(results) <= 60:
        table = Table(title=title)
        cols = {"controller": "controller", "constraint": "bound", "output": "output",
                "rise_time_s": "rise [s]", "settling_time_s": "settle [s]",
                "overshoot": "overshoot", "u_min": "u min", "u_max": "u max", "rmse": "RMSE",
                "y_final": "y end", "compute_per_step_us": "µs/step", "status": "status"}
        # a sweep's points told apart: a column per sweep key, after the output
        swept = experiments.sweep_keys(cfg)
        at = list(cols).index("output") + 1
        cols = dict([*list(cols.items())[:at], *((k, k) for k in swept),
                     *list(cols.items())[at:]])
        for c, head in cols.items():
            table.add_column(head, overflow="fold",
                             max_width=60 if c == "status" else None)
        for r in results:
            for row in r.rows:
                table.add_row(*[_fmt_swept(row.get(c)) if c in swept else
                                _fmt(row.get(c, math.nan), 1 if c.endswith("_us") else 4)
                                for c in cols])
        out.print(table)
    else:
        out.print(title)
    out.print(f"runs: {experiments.status_summary(r.status for r in results)}")
    out.print(f"wrote {written['metrics']} and {len(written) - 1} more file(s) under "
              f"{written['metrics'].parent}")


@app.command(cls=Verb)
def robust(configs: Annotated[list[Path], typer.Argument(
               parser=_config, show_default=False,
               help="Configs with a \\[robustness] table: one perturbation each (its "
                    "experiment.name names it), or a board of them "
                    "(robustness.perturbations).")],
           draws: Annotated[int | None, typer.Option(min=1, help="Draws per "
                            "perturbation, overriding robustness.draws (the first N of its "
                            "plan); a board entry with fewer draws of its own keeps them.")]
           = None,
           out_dir: Annotated[Path | None, typer.Option("--out", parser=_path, help="Output "
                              "folder (default: a board's experiment.output, else "
                              "results/robust/<first config's name>).")]
           = None,
           jobs: Annotated[int | None, typer.Option(min=1, help="Processes (default: the "
                           "number of cores).")] = None,
           scheduler: Annotated[str | None, typer.Option(help="Address of a Dask scheduler "
                                "to run on instead of local processes.")] = None,
           resume: Annotated[bool, typer.Option(help="Reuse the runs already saved under "
                                                "the output folder.")] = False,
           overwrite: Annotated[bool, typer.Option(help="Replace the results of another "
                                                   "study in the output folder.")] = False,
           quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")]
           = False):
    """Run each config's draws and nominal run; write robustness.csv, a summary, figures."""
    import dataclasses

    try:  # a Ctrl-C while bench starts is one line too
        if scheduler is None:  # the workers' imports while this process imports, reads, checks
            from bench.forkserver import start_workers_early

            start_workers_early(jobs or _cores())
        from bench import experiments, workload
        from bench.studies import robust as rb
    except KeyboardInterrupt:
        _interrupted_at_start()

    works: list = []

    def budget(c):  # before any draw is resolved: the ceiling of bench run, on the whole study
        work = workload.estimate(c)
        total = dataclasses.replace(work, runs=work.runs + sum(w.runs for w in works),
                                    points=work.points + sum(w.points for w in works))
        try:
            workload.refuse(total, c.source, "bench robust has no --yes: give fewer draws "
                            "or perturbations")
        except BenchError as exc:
            if draws is not None and exc.key == "robustness.draws":
                print(f"--draws: {exc.expected}, got {draws}", file=sys.stderr)
                raise typer.Exit(code=2) from None
            raise
        works.append(work)

    try:
        studies = [s for c in configs for s in rb.prepare(c, draws, budget)]
        seconds = sum(w.seconds for w in works)  # the draws' (the nominal runs are few)
        if seconds > workload.NOTE_S:
            print(f"bench robust: {len(rb.pairs(studies)):,} runs (draws and nominal runs), "
                  f"about {workload._duration(seconds)} in one process", file=sys.stderr)
        out_path = Path(out_dir or rb.default_output(studies))
        rb.check(studies, out_path, resume, overwrite, 1 if scheduler else jobs or _cores())
        if scheduler is not None:  # there before anything is written
            from bench.distributed import connect

            connect(scheduler).close()
    except KeyboardInterrupt:  # reading or checking: nothing written yet
        print("interrupted before any run (the boards were being read and checked); "
              "nothing was written", file=sys.stderr)
        raise typer.Exit(code=130) from None
    except BenchError as exc:
        _fail(exc)
    _warn(*(s.cfg for s in studies))
    pairs = rb.pairs(studies)
    t0 = time.perf_counter()
    try:
        with Progress(TextColumn("{task.description}", markup=False), BarColumn(),
                      MofNCompleteColumn(),
                      TimeElapsedColumn(), console=err, disable=quiet or not err.is_terminal,
                      transient=True) as bar:
            task = bar.add_task("bench robust", total=len(pairs),
                                completed=rb.saved(studies, out_path) if resume else 0)

            def tick(spec, res):
                bar.update(task, advance=1, description=f"bench robust: "
                           f"{spec.controller.label} {spec.bounds.label}")

            if scheduler is None:
                bar.update(task, description="bench robust: compiling or loading the "
                           "compiled loops")
                experiments.warm(pairs, False, min(jobs or _cores(), len(pairs)))
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("default")
                done = rb.run(studies, out_path, jobs or _cores(), scheduler, resume,
                              overwrite, tick)
    except BenchError as exc:
        _fail(exc)
    except KeyboardInterrupt:
        kept = rb.saved(studies, out_path)
        if kept:
            print(f"interrupted: {kept} runs saved under {out_path}; the same command with "
                  "--resume does the rest", file=sys.stderr)
        else:
            print("interrupted before any run was saved; the same command starts again",
                  file=sys.stderr)
        raise typer.Exit(code=130) from None
    except OSError as exc:
        print(f"--out: could not write under {out_path} ({exc})", file=sys.stderr)
        raise typer.Exit(code=2) from None
    wall = time.perf_counter() - t0
    for w in list(dict.fromkeys(str(w.message).splitlines()[0] for w in caught))[:10]:
        print(f"warning: {w}", file=sys.stderr)
    summ = done.summary
    for s in studies:
        d = summ[summ.perturbation == s.name]
        n = len(s.cfg.points)
        table = Table(title=f"{s.name}: {n} draw{'s' * (n != 1)}")
        many = d.constraint.nunique() > 1 or d.output.nunique() > 1
        heads = ["controller"] + (["level", "output"] if many else []) + \
            ["success", "median RMSE", "p90 RMSE", "worst overshoot", "nominal RMSE"]
        for h in heads:
            table.add_column(h)
        for r in d.itertuples():
            table.add_row(*([r.controller] +
                            ([r.constraint, r.output] if many else []) +
                            [f"{r.success_rate:.0%} ({r.n_ok}/{r.draws})", _fmt(r.rmse_median),
                             _fmt(r.rmse_p90), _fmt(r.overshoot_worst), _fmt(r.nominal_rmse)]))
        out.print(table)
    n = sum(len(a) + len(b) for a, b in done.results.values())
    reused = sum(r.resumed for a, b in done.results.values() for r in (*a, *b))
    out.print(f"bench robust: {n} runs" + (f" ({reused} resumed)" if reused else "") +
              f" in {wall:.1f} s")
    every = [r for a, b in done.results.values() for r in (*a, *b)]
    _warn_other_code(every)
    out.print(f"runs: {experiments.status_summary(r.status for r in every)}")
    lost = sum(r.lost for r in every)
    if lost:
        print(f"bench robust: {lost} run(s) lost with their worker process (recorded as "
              "failed); the same command with --resume runs them again", file=sys.stderr)
    for p in done.written.values():
        out.print(f"wrote {p}")


@app.command(cls=Verb)
def compare(configs: Annotated[Path | None, typer.Option(
                parser=_path, show_default="the paper's, shipped with bench",
                help="Folder with the paper's configs.")] = None,
            out_dir: Annotated[Path, typer.Option("--out", parser=_path, help="Output folder.")]
            = Path("results/paper"),
            jobs: Annotated[int, typer.Option(min=1, help="Processes.")] = 2,
            reuse: Annotated[bool, typer.Option(help="Reuse cached runs whose code and "
                                                     "settings are unchanged.")] = True,
            variant: Annotated[bool, typer.Option(help="Also run the variants (the joint with "
                                                       "g = 1, the arm with the textbook "
                                                       "Coriolis vector).")] = True,
            study: Annotated[str, typer.Option(help="joint, arm or all.")] = "all",
            beyond: Annotated[bool, typer.Option(help="Also run NMPC and MPC-JL beside "
                                                      "MPC-FL and write beyond.md (needs "
                                                      "the nmpc extra).")] = True,
            engine: EngineOpt = None):
    """Regenerate the paper's Tables 3, 4, 6 and 7, its claims and figures beside its values."""
    from bench.studies import compare as cmp
    from bench.studies import timing

    chosen = {"joint": (cmp.JOINT,), "arm": (cmp.ARM,), "all": cmp.STUDIES}.get(study)
    if chosen is None:
        print(f"--study: expected joint, arm or all, got {study!r}", file=sys.stderr)
        raise typer.Exit(code=2)
    if engine not in (None, "auto", "compiled", "python"):
        print(f"--engine: expected auto, compiled or python, got {engine!r}", file=sys.stderr)
        raise typer.Exit(code=2)
    t0 = time.perf_counter()
    from bench import experiments

    experiments.start_workers_early(jobs)  # the workers' imports while this process reads
    try:
        if configs is None:
            from bench import shipped

            configs = shipped.configs_dir()
        with Progress(TextColumn("{task.description}", markup=False), BarColumn(),
                      MofNCompleteColumn(),
                      TimeElapsedColumn(), console=err, disable=not err.is_terminal,
                      transient=True) as bar:
            task = bar.add_task("bench compare", total=None)
            written, res = cmp.compare(configs, out_dir, jobs, reuse,
                                       lambda i, n: bar.update(task, completed=i, total=n),
                                       variant, chosen, beyond, engine or "auto")
    except BenchError as exc:
        _fail(exc)
    wall = time.perf_counter() - t0
    for name in ("table3.md", "table4.md", "table6.md", "table7.md", "claims.md", cmp.TIMING,
                 "beyond.md"):
        if name in written:
            out.print(written[name].read_text(), markup=False, highlight=False)
    n_runs = sum(not run.resumed for r in res.values() for run in r.runs)
    out.print(f"bench compare: {n_runs} runs ({len(res)} configs, "
              f"{sum(r.reused for r in res.values())} runs reused) in {wall:.1f} s with {jobs} "
              f"process(es); wrote {len(written)} files under {out_dir}")
    out.print(f"runs by status: {cmp.status_counts(res)} (the tables say which)")
    spent = timing.time_by_controller(res)
    if spent:
        out.print("where the time went (run wall time, summed over the workers): "
                  + ", ".join(f"{c} {s:.1f} s ({n} runs)" for c, n, s in spent)
                  + f"; total {sum(s for _, _, s in spent):.1f} s")


@app.command(cls=Verb)
def solvers(configs: Annotated[list[Path] | None, typer.Argument(
                parser=_config, show_default=False,
                help="Configs (or names of the paper's) whose MPC controllers give the QPs "
                     "(default: the paper's constrained cases, Case B and Case D, and "
                     "twolink_binding, where the arm's rows bind; shipped with bench).")]
            = None,
            out_dir: Annotated[Path, typer.Option("--out", parser=_path, help="Output folder.")]
            = Path("results/solvers"),
            per_run: Annotated[int, typer.Option(min=1, help="Instances kept per run, evenly "
                               "spaced (and as many capped ones).")] = 20,
            jobs: Annotated[int, typer.Option(min=1, help="Processes for the runs.")] = 2):
    """Replay the QPs the MPC controllers solve on every QP back end, and report."""
    import warnings

    from bench import config as cfg_mod
    from bench import experiments
    from bench import results as res_io
    from bench.studies import solvers as slv

    try:
        if configs:
            paths = configs
        else:
            from bench import shipped

            paths = [shipped.configs_dir() / f"{n}.toml" for n in
                     ("flexjoint_caseB", "twolink_caseD", "twolink_binding")]
        res_io.check_destination(out_dir, "--out")
        cfgs = [cfg_mod.load(p) for p in paths]
        slv.check(cfgs)
        for c in cfgs:
            experiments.check(c, out_dir)
    except BenchError as exc:
        _fail(exc)
    _warn(*cfgs)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            written = slv.run(cfgs, out_dir, jobs, per_run)
        except BenchError as exc:
            _fail(exc)
    summary = __import__("pandas").read_csv(written["summary"])
    chosen = slv.conclusions(summary)
    group = chosen[0].group if chosen else slv.CONCLUDE
    table = Table(title=f"bench solvers ({time.perf_counter() - t0:.0f} s): eps {group} group "
                        f"and the closed form (n/a: does not apply; see report.md)")
    for c in ("family", "method", "median [µs]", "p90 [µs]", "sgm [µs]", "failed",
              "success", "max error", "cap hits"):
        table.add_column(c)
    d = summary[summary.group.isin(["-", group])].sort_values(["family", "sgm_us"])
    f = slv.FORMATS

    def cell(col, v):
        return slv.NA if v != v else f[col](v)
    for r in d.itertuples():
        table.add_row(r.family, r.method, cell("median_us", r.median_us),
                      cell("p90_us", r.p90_us), cell("sgm_us", r.sgm_us),
                      f"{r.failed}/{r.instances}", cell("success_rate", r.success_rate),
                      cell("max_error", r.max_error), cell("cap_hits", r.cap_hits))
    out.print(table)
    for c in chosen:
        out.print(c.text().replace("**", "").replace("`", ""))
    out.print(f"wrote {', '.join(str(p) for p in written.values())}")


@app.command(cls=Verb)
def speed(config: ConfigArg,
          repeats: Annotated[int, typer.Option(min=1, help="Whole-run repeats (median).")] = 3):
    """Time the MPC-FL step against the closed-form floor (Eq. 40), and whole runs."""
    from bench import config as cfg_mod
    from bench.studies import speed as spd

    try:
        cfg = cfg_mod.load(config)
        spd.check_speed(cfg, repeats)
    except BenchError as exc:
        _fail(exc)
    _warn(cfg)
    engines = ("compiled", "python")
    table = Table(title=f"MPC-FL speed, {cfg.name}: dt = {cfg.dt} s, t_final = {cfg.t_final} s, "
                        f"fl_hold = {cfg.fl_hold}; medians of {repeats} runs per engine, "
                        "interleaved")
    for c in ("bound", "engine", "samples", "QP active", "run wall [ms]", "step [µs]",
              "closed form (Eq. 40) [µs]", "ratio", "compile or load [s]"):
        table.add_column(c)
    floor = None
    for b in cfg.levels:
        s = spd.speed(cfg, b, repeats, engines)
        floor = s["timer_floor_us"]
        for e in engines:
            d = s[e]
            table.add_row(b.label, e, str(s["samples"]), f"{s['active_share']:.2f}",
                          f"{d['run_wall_s'] * 1e3:.1f}", f"{d['step_qp_us']:.2f}",
                          f"{d['step_closed_form_us']:.2f}",
                          f"{d['step_qp_us'] / d['step_closed_form_us']:.2f}",
                          "-" if d["compile_s"] != d["compile_s"] else f"{d['compile_s']:.2f}")
        c, p = s["compiled"], s["python"]
        table.add_row(b.label, "python / compiled", "", "",
                      f"{p['run_wall_s'] / c['run_wall_s']:.0f}x",
                      f"{p['step_qp_us'] / c['step_qp_us']:.0f}x",
                      f"{p['step_closed_form_us'] / c['step_closed_form_us']:.0f}x", "", "")
    out.print(table)
    out.print(f"timer floor (an empty step timed as the compiled loop times one): {floor:.3f} µs; "
              "step times include it")


@app.command("hold-study", cls=Verb)
def hold_study(config: ConfigArg,
               dt: Annotated[list[float] | None, typer.Option(
                   help="Control intervals in s, repeated (default 0.01, 0.005 and 0.001).")]
               = None,
               csv: Annotated[Path | None, typer.Option(parser=_path,
                                                        help="Also write the table here.")]
               = None):
    """Compare holding u and holding v (FL law in the integration) at several dt."""
    from bench import config as cfg_mod
    from bench import results as res_io
    from bench.studies import hold

    dts = tuple(dt or (0.01, 0.005, 0.001))
    try:
        if csv is not None:
            res_io.check_destination(csv, "--csv", folder=False)
        cfg = cfg_mod.load(config)
        hold.check_hold_study(cfg, dts)
    except BenchError as exc:
        _fail(exc)
    _warn(cfg)
    rows = hold.hold_study(cfg, dts)
    table = Table(title=f"FL hold study, {cfg.name}")
    cols = list(rows[0])
    for c in cols:
        table.add_column(c)
    for row in rows:
        table.add_row(*[_fmt(row[c], 6 if c == "chain_drift" else 4) for c in cols])
    out.print(table)
    if csv is not None:
        import pandas as pd

        df = pd.DataFrame(rows)
        res_io.atomic_write(csv, lambda p: df.to_csv(p, index=False, float_format="%.6g"))


if __name__ == "__main__":  # python -m bench.cli
    app()
