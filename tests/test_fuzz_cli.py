"""Bad input on every verb and every option, generated (hypothesis).

Each case gives one verb (``run``, ``compare``, ``solvers``, ``speed``, ``hold-study``, or
none) one bad thing: a broken config (:func:`tests.test_fuzz_configs.broken`), a config path
that is no config file, a bad value for one of the verb's options, an unknown option, a
missing or a surplus argument. Every such case must end with exit code 2, the first line on
stderr one line that says what is wrong and starts with what it names (the file, the option
or ``bench VERB``), no traceback anywhere, and nothing written: the case's folder (also the
working folder) holds exactly the files it held before. A few cases are valid (a run of two
samples, a speed or hold study of it) and must end with 0 and their output.

``compare`` and ``solvers`` only ever get inputs they are to refuse before any work: their
work functions are replaced by ones that fail the test. ``N_CONFIG_CASES + N_OPTION_CASES``
cases are tried per run, each with its own file names (spaces, accents and punctuation
included).
"""

from __future__ import annotations

import copy
import itertools
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from bench.cli import app  # noqa: E402
from tests.test_fuzz_configs import BASE, broken, dump  # noqa: E402

#: Cases per run: broken configs and bad config paths, and bad command lines.
N_CONFIG_CASES = 150
N_OPTION_CASES = 200
REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()

#: A valid config that costs next to nothing: two samples, one controller, one level.
OK = copy.deepcopy(BASE)
OK["experiment"]["t_final"] = 0.02
OK["controller"] = [{"name": "mpc_fl", "p": 0.5, "N": 3}]
OK["constraints"]["levels"] = [4.5]

#: The paper's configs ``compare --study joint --no-variant`` reads.
PAPER = ("flexjoint_caseA", "flexjoint_caseB")

#: Option values that are not integers at all, or not >= 1, for --jobs, --per-run, --repeats.
BAD_INTS = ["0", "-1", "abc", "1e9", "1.5", "", " ", "0x10", "inf", "nan", "--", "1,2"]
#: Values --dt refuses: not numbers, not positive and finite, or t_final = 0.02 s is not a
#: whole number of them, or so small that the study is past the ceiling on work (1e-300 s
#: would be 2e298 samples).
BAD_DTS = ["inf", "-inf", "nan", "-1", "0", "0.0", "-0.01", "abc", "", "1e9", "0.007", "0.03",
           "1e-300", "1e-12"]
#: A path component longer than any file system's NAME_MAX.
LONG = "a" * 300
#: Flags given a value, unknown options.
UNKNOWN = ["--bogus", "-x", "--Out", "---out", "--out_dir", "--jobs-max", "--help-me"]
VALUED_FLAGS = {"run": ["--quiet=yes", "--resume=1", "--record-qp=no", "--overwrite=x"],
                "compare": ["--reuse=x", "--no-variant=1", "--beyond=0"],
                "solvers": [], "speed": [], "hold-study": []}


class Case:
    """One command line on one verb, what it is to end with, and where it may write."""

    def __init__(self, verb: str, where: Path, cfg: Path):
        self.verb, self.where, self.cfg = verb, where, cfg
        self.positional: list[str] = {
            "run": [str(cfg)], "compare": [], "solvers": [str(cfg)], "speed": [str(cfg)],
            "hold-study": [str(cfg)]}[verb]
        self.options: dict[str, list[str]] = {
            "run": {"--out": [str(where / "out")], "--jobs": ["1"]},
            "compare": {"--configs": [str(where / "paper")], "--out": [str(where / "out")],
                        "--jobs": ["1"], "--study": ["joint"]},
            "solvers": {"--out": [str(where / "out")], "--per-run": ["1"], "--jobs": ["1"]},
            "speed": {"--repeats": ["1"]},
            "hold-study": {"--dt": ["0.01"], "--csv": [str(where / "hold.csv")]},
        }[verb]
        self.flags = {"run": ["-q"], "compare": ["--no-variant", "--no-beyond", "--no-reuse"]
                      }.get(verb, [])
        self.tail: list[str] = []
        self.expect: tuple[str, ...] | None = None  # prefixes of the error; None: valid

    def args(self) -> list[str]:
        """Return the command line."""
        opts = [a for k, vs in self.options.items() for v in vs for a in (k, v)]
        return [self.verb, *self.positional, *opts, *self.flags, *self.tail]

    def refused(self, *prefixes: str) -> Case:
        """Say the case is to be refused with a line starting with one of ``prefixes``."""
        self.expect = prefixes
        return self

    @property
    def usage(self) -> str:
        return f"bench {self.verb}: "


def _fixtures(where: Path) -> dict[str, Path]:
    """Make the files and folders the cases point at; return them by role."""
    where.mkdir(parents=True)
    f = {"file": where / "afile.txt", "empty": where / "empty.toml",
         "folder": where / "adir", "latin1": where / "latin1.toml",
         "paper": where / "paper", "bare": where / "bare"}
    f["file"].write_text("not a folder\n")
    f["empty"].write_text("")
    f["latin1"].write_bytes(b"[experiment]\nname = \"caf\xe9\"\n")
    for d in ("folder", "paper", "bare"):
        f[d].mkdir()
    for n in PAPER:
        shutil.copy(REPO / "configs" / f"{n}.toml", f["paper"] / f"{n}.toml")
    return f


def _bad_paths(where: Path, f: dict[str, Path]) -> list[tuple[str, bool]]:
    """Return config paths that are no config file, and whether the error names the path."""
    return [(str(where / "missing.toml"), True), (str(f["folder"]), True),
            ("/dev/null", True), ("/dev/zero", True), (str(f["empty"]), True),
            (str(f["latin1"]), True), (str(f["file"] / "x.toml"), True),
            (str(where / "a\0b.toml"), False)]


def _snapshot(where: Path) -> set[str]:
    return {str(p.relative_to(where)) for p in where.rglob("*")}


def _check(case: Case, monkeypatch) -> None:
    """Run ``case`` in its folder and check how it ends."""
    before = _snapshot(case.where)
    monkeypatch.chdir(case.where)
    res = runner.invoke(app, case.args())
    where = (case.args(), res.exit_code, res.stdout[-2000:], res.stderr, res.exception)
    assert "Traceback" not in res.output and "Traceback" not in res.stderr, where
    assert isinstance(res.exception, (SystemExit, type(None))), where
    if case.expect is None:
        assert res.exit_code == 0, where
        return
    assert res.exit_code == 2, where
    first = res.stderr.splitlines()[0] if res.stderr.strip() else ""
    assert first.startswith(case.expect), where
    assert len(first) > len(max(case.expect, key=len)) + 5, where  # says what is wrong
    assert "╭" not in res.stderr and "Usage:" not in res.stderr, where  # no boxed help
    assert _snapshot(case.where) == before, where  # nothing written, anywhere in it


@pytest.fixture
def no_work(monkeypatch):
    """Make compare's and solvers' work fail the test: they are only to refuse."""
    from bench.studies import compare, solvers

    def work(*args, **kwargs):
        raise AssertionError("work started on an input that was to be refused")

    monkeypatch.setattr(compare, "run_cases", work)
    monkeypatch.setattr(solvers, "run", work)


STEMS = st.text(st.characters(codec="utf-8", categories=["L", "N", "P", "Zs"],
                              exclude_characters="/\\"), min_size=1, max_size=24)
VERBS = ["run", "compare", "solvers", "speed", "hold-study"]


def test_broken_configs_and_bad_config_paths_on_every_verb(tmp_path, monkeypatch, no_work):
    counter = itertools.count()
    tried = []

    @settings(max_examples=N_CONFIG_CASES, deadline=None, database=None,
              suppress_health_check=[HealthCheck.too_slow])
    @given(verb=st.sampled_from(VERBS), data=broken(), stem=STEMS, pick=st.integers(0, 99),
           as_path=st.integers(0, 3))
    def one(verb, data, stem, pick, as_path):
        where = tmp_path / f"e{next(counter)}"
        f = _fixtures(where)
        cfg = where / f"c{stem}.toml"
        cfg.write_text(dump(data))
        if verb == "compare":  # the broken config as one of the paper's
            target = f["paper"] / f"{PAPER[pick % 2]}.toml"
            target.write_text(dump(data))
            case = Case(verb, where, cfg).refused(f"{target}: ")
        elif as_path == 0:  # one time in four: a path that is no config file
            path, named = _bad_paths(where, f)[pick % 8]
            case = Case(verb, where, Path(path))
            case.refused(f"{path}: " if named else case.usage)
        else:
            case = Case(verb, where, cfg).refused(f"{cfg}: ")
        if verb == "solvers" and pick % 3 == 0:  # a good config beside the bad one
            ok = where / "ok.toml"
            ok.write_text(dump(OK))
            case.positional.insert(0, str(ok))
        tried.append(verb)
        _check(case, monkeypatch)

    one()
    assert len(tried) >= N_CONFIG_CASES and set(tried) == set(VERBS)


def _option_case(verb: str, where: Path, cfg: Path, f: dict[str, Path], pick: int) -> Case:
    """Return the case number ``pick`` (modulo their number) of ``verb``: one bad thing each,
    a few valid command lines."""
    makers = _option_makers(verb, where, cfg, f)
    return makers[pick % len(makers)](Case(verb, where, cfg))


def _set(opt: str, value: str, *prefixes: str):
    def make(c: Case) -> Case:
        c.options[opt] = [value]
        return c.refused(*(prefixes or (c.usage,)))
    return make


def _tail(*args: str, prefix: str | None = None):
    def make(c: Case) -> Case:
        c.tail += list(args)
        return c.refused(prefix or c.usage)
    return make


def _valid(**over):
    def make(c: Case) -> Case:
        for k, v in over.items():
            c.options[k] = v
        c.expect = None
        return c
    return make


def _option_makers(verb, where, cfg, f):
    inside = str(f["file"] / "x")
    nul = str(where / "a\0b")
    out_bad = [str(f["file"]), inside, str(where / LONG)]
    makers = [_tail(u) for u in UNKNOWN] + [_tail(v) for v in VALUED_FLAGS[verb]]
    ints = {"run": ["--jobs"], "compare": ["--jobs"], "solvers": ["--jobs", "--per-run"],
            "speed": ["--repeats"], "hold-study": []}[verb]
    makers += [_set(o, v) for o in ints for v in BAD_INTS]
    makers += [_tail(o) for o in (*ints, *(["--out"] if verb != "speed" else []))]  # no value
    if verb in ("run", "speed", "hold-study"):
        def missing(c):
            c.positional = []
            return c.refused(c.usage)
        makers += [missing, _tail("surplus.toml"), _tail("-")]
    if verb == "run":
        makers += [_set("--out", p, f"{cfg}: --out: ") for p in out_bad]
        makers += [_set("--out", nul), _set("--out", "")]
        makers += [_set("--qp", q, f"{cfg}: --qp: ", f"{cfg}: qp.backend: ") for q in
                   ("nope", "", "HILDRETH", "hildreth ", "../osqp", "osqp,daqp")]
        # --scheduler: in test_a_bad_scheduler_is_one_line (in this process, dask's Client
        # that failed to connect blocks 20 s in its __del__)
        makers += [_valid(), _valid(**{"--jobs": ["1000000000"]}), _valid(**{"--qp": ["hildreth"]})]
        makers += [_valid(**{"--jobs": ["2"]})]
        for flag in ("--resume", "--record-qp", "--overwrite"):
            makers += [lambda c, flag=flag: (c.flags.append(flag), _valid()(c))[1]]
    if verb in ("compare", "solvers"):
        makers += [_set("--out", p, "--out: ") for p in out_bad]
        makers += [_set("--out", nul), _set("--out", "")]
    if verb == "compare":
        makers += [_set("--configs", p, "--configs: ") for p in
                   (str(f["file"]), str(where / "nope"), inside)]
        makers += [_set("--configs", str(f["bare"]), f"{f['bare'] / PAPER[0]}.toml: "),
                   _set("--configs", nul)]
        makers += [_set("--study", s, "--study: ") for s in ("nope", "", "JOINT", "joint,arm")]
        makers += [_tail("extra")]
    # solvers without configs: the shipped ones (tests/test_anywhere.py)
    if verb == "speed":
        makers += [_valid(), _valid(**{"--repeats": ["2"]})]
        makers += [_set("--repeats", "1000000000", "--repeats: ")]  # past the ceiling
    if verb == "hold-study":
        makers += [_set("--dt", d, "--dt: " if d not in ("abc", "") else
                        "bench hold-study: ") for d in BAD_DTS]
        makers += [lambda c, d=d: (c.options["--dt"].append(d), c.refused("--dt: "))[1]
                   for d in ("nan", "-1", "0.007")]
        makers += [_set("--csv", p, "--csv: ") for p in (str(f["folder"]), inside, ".",
                                                          str(where / LONG))]
        makers += [_set("--csv", nul), _set("--csv", "")]
        makers += [_valid(), _valid(**{"--dt": ["0.02", "0.005"]}),
                   _valid(**{"--csv": [str(f["file"])]})]  # an existing file is replaced
    return makers


def test_bad_command_lines_on_every_verb(tmp_path, monkeypatch, no_work):
    counter = itertools.count()
    tried = []

    @settings(max_examples=N_OPTION_CASES, deadline=None, database=None,
              suppress_health_check=[HealthCheck.too_slow])
    @given(verb=st.sampled_from([*VERBS, ""]), stem=STEMS, pick=st.integers(0, 999))
    def one(verb, stem, pick):
        where = tmp_path / f"e{next(counter)}"
        f = _fixtures(where)
        cfg = where / f"c{stem}.toml"
        cfg.write_text(dump(OK))
        if not verb:  # no verb, or an unknown one
            args = [["nope"], ["--bogus", "run"], ["Run", str(cfg)], ["run-", str(cfg)],
                    [f"x{stem}"]][pick % 5]
            case = Case("speed", where, cfg).refused("bench: ")
            case.args = lambda: args
        else:
            case = _option_case(verb, where, cfg, f, pick)
        tried.append(verb)
        valid_before = case.expect is None
        _check(case, monkeypatch)
        if valid_before and verb == "run":
            assert (where / "out" / "metrics.csv").is_file()
        if valid_before and verb == "hold-study":
            assert Path(case.options["--csv"][0]).read_text().startswith("constraint,")

    one()
    assert len(tried) >= N_OPTION_CASES and set(tried) == {*VERBS, ""}


# --- the fixes these cases found, each alone ------------------------------------------------
def test_usage_errors_are_one_line_from_the_console_script(tmp_path):
    """Typer's boxed usage message was 7 lines; the console script goes through the same
    group as CliRunner does."""
    res = subprocess.run([sys.executable, "-m", "bench.cli", "run", "x.toml", "--jobs", "0"],
                         capture_output=True, text=True, cwd=tmp_path, check=False)
    assert res.returncode == 2
    assert res.stderr.splitlines() == [
        "bench run: Invalid value for '--jobs': Input should be greater than or equal to 1 "
        "(see `bench run --help`)"] or (
        len(res.stderr.splitlines()) == 1 and res.stderr.startswith("bench run: ")
        and "'--jobs'" in res.stderr), res.stderr


@pytest.mark.parametrize("args, start", [
    (["run", "x.toml", "--jobs", "abc"], "bench run: Invalid value for '--jobs'"),
    (["run", "x.toml", "--bogus"], "bench run: No such option: --bogus"),
    (["run"], "bench run: Missing argument"),
    (["hold-study", "x.toml", "--dt"], "bench hold-study: Option '--dt' requires an argument"),
    (["nope"], "bench: No such command 'nope'"),
])
def test_usage_errors_are_one_line_naming_the_verb(args, start):
    res = runner.invoke(app, args)
    assert res.exit_code == 2
    assert res.stderr.startswith(start) and len(res.stderr.splitlines()) == 1, res.stderr


def test_help_is_still_help():
    for args, code in ((["--help"], 0), (["run", "--help"], 0), ([], 2)):
        res = runner.invoke(app, args)
        assert res.exit_code == code and "Usage" in res.stdout and "run" in res.stdout


@pytest.mark.parametrize("verb", ["speed", "hold-study"])
@pytest.mark.parametrize("where", ["controller", "sweep"])
def test_speed_and_hold_study_refuse_a_controller_the_plant_rejects(tmp_path, verb, where):
    """The config loads (Q is a list), but Q has 2 entries for a 5-state controller: this
    was a traceback from inside the first run."""
    data = copy.deepcopy(OK)
    if where == "controller":
        data["controller"][0]["Q"] = [1.0, 2.0]
    else:
        data["sweep"] = {"grid": {"mpc_fl.Q": [1.0, [1.0, 2.0, 3.0]]}}
    cfg = tmp_path / "q.toml"
    cfg.write_text(dump(data))
    res = runner.invoke(app, [verb, str(cfg)])
    assert res.exit_code == 2, res.output
    key = "controller[0].Q" if where == "controller" else "sweep.grid.mpc_fl.Q"
    assert res.stderr.splitlines()[0].startswith(f"{cfg}: {key}: expected "), res.stderr


def test_compare_refuses_a_controller_the_plant_rejects_before_any_run(tmp_path, no_work):
    f = _fixtures(tmp_path / "w")
    caseb = f["paper"] / "flexjoint_caseB.toml"
    caseb.write_text(caseb.read_text().replace("Q = 1.0\n", "Q = [1.0, 2.0]\n", 1))
    assert "Q = [1.0, 2.0]" in caseb.read_text()
    res = runner.invoke(app, ["compare", "--configs", str(f["paper"]), "--out",
                              str(tmp_path / "out"), "--study", "joint", "--no-variant",
                              "--no-beyond"])
    assert res.exit_code == 2, (res.output, res.exception)
    assert res.stderr.startswith(f"{caseb}: controller[1].Q: expected "), res.stderr
    assert not (tmp_path / "out").exists()


def _bad_scheduler(tmp_path, address):
    """Run with ``address`` in a process of its own, as from the shell (in this process,
    dask's Client that failed to connect blocks 20 s in its __del__)."""
    (tmp_path / "ok.toml").write_text(dump(OK))
    return subprocess.run([sys.executable, "-m", "bench.cli", "run", "ok.toml", "-q", "--out",
                           "out", "--scheduler", address], capture_output=True, text=True,
                          cwd=tmp_path, check=False)


@pytest.mark.parametrize("address", ["tcp://", "garbage"])
def test_a_bad_scheduler_is_one_line(tmp_path, address):
    res = _bad_scheduler(tmp_path, address)
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    assert res.stderr.startswith("--scheduler: "), res.stderr




@pytest.mark.parametrize("verb", ["run", "solvers", "compare", "hold-study"])
def test_a_too_long_path_component(tmp_path, verb, no_work):
    case = Case(verb, tmp_path, tmp_path / "ok.toml")
    (tmp_path / "ok.toml").write_text(dump(OK))
    (tmp_path / "paper").mkdir()
    case.options["--csv" if verb == "hold-study" else "--out"] = [str(tmp_path / LONG)]
    res = runner.invoke(app, case.args())
    assert res.exit_code == 2 and "Traceback" not in res.output, res.exception
    assert "the file system can hold (File name too long)" in res.stderr.splitlines()[0]
    assert LONG not in os.listdir(tmp_path)


def test_an_empty_out_is_refused(tmp_path, monkeypatch):
    (tmp_path / "ok.toml").write_text(dump(OK))
    monkeypatch.chdir(tmp_path)
    res = runner.invoke(app, ["run", "ok.toml", "-q", "--out", ""])
    assert res.exit_code == 2 and not (tmp_path / "metrics.csv").exists()
    assert res.stderr.splitlines() == ["bench run: Invalid value for '--out': expected a path, "
                                       "got an empty one (see `bench run --help`)"]


def test_a_bad_scheduler_leaves_no_out_folder(tmp_path):
    assert _bad_scheduler(tmp_path, "garbage").returncode == 2
    assert not (tmp_path / "out").exists()
