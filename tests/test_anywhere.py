"""bench from any folder: the shipped configs, ``--version``, the help, a clone left clean."""

import os
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

import bench
from bench import shipped
from bench.cli import app
from bench.errors import BenchError, ConfigError
from tests.conftest import CONFIGS, ROOT

runner = CliRunner()
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
#: The files ``bench compare --study joint --no-variant --no-beyond`` writes.
JOINT_FILES = {"table3.csv", "table3.md", "table4.csv", "table4.md", "claims.md", "audit.md",
               "lqt_forms.md", "timing.local.md", *(f"fig{n}.png" for n in range(3, 9))}


def _git(*args) -> subprocess.CompletedProcess | None:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        return None
    return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True)


# --- the shipped configs --------------------------------------------------------------------
def test_the_shipped_configs_are_the_repositorys_in_a_checkout():
    assert shipped.configs_dir() == CONFIGS.resolve()


def test_the_shipped_configs_are_found_in_a_wheels_layout_and_a_checkouts(tmp_path):
    wheel = tmp_path / "site-packages" / "bench"
    (wheel / "configs").mkdir(parents=True)
    (wheel / "configs" / shipped.MARKER).write_text("")
    assert shipped.configs_dir(wheel) == wheel / "configs"
    repo = tmp_path / "repo"
    (repo / "bench").mkdir(parents=True)
    (repo / "configs").mkdir()
    (repo / "configs" / shipped.MARKER).write_text("")
    assert shipped.configs_dir(repo / "bench") == repo / "configs"
    with pytest.raises(ConfigError, match="^--configs: expected a folder with the paper's"):
        shipped.configs_dir(tmp_path / "nowhere" / "bench")


def test_the_wheel_ships_every_package_and_the_configs():
    tool = PYPROJECT["tool"]["setuptools"]
    packages = {".".join(p.parent.relative_to(ROOT).parts)
                for p in (ROOT / "bench").rglob("__init__.py")}
    assert set(tool["packages"]) == packages | {"bench.configs"}
    assert tool["package-dir"] == {"bench.configs": "configs"}
    assert tool["package-data"]["bench.configs"] == ["*.toml"]
    assert (ROOT / "configs" / shipped.MARKER).is_file()


def test_a_bare_name_is_the_shipped_config_unless_a_file_has_it(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert shipped.resolve("flexjoint_caseB") == CONFIGS.resolve() / "flexjoint_caseB.toml"
    (tmp_path / "flexjoint_caseB.toml").write_text("")  # a user's copy here wins
    assert shipped.resolve("flexjoint_caseB") == Path("flexjoint_caseB.toml")
    (tmp_path / "flexjoint_caseB").write_text("")  # and a file of that very name first
    assert shipped.resolve("flexjoint_caseB") == Path("flexjoint_caseB")
    for value in ("nope", "flexjoint_caseA.toml", "configs/flexjoint_caseA", "", "a\0b",
                  "x" * 300):
        assert shipped.resolve(value) == Path(value)


def test_bench_run_reads_a_shipped_config_by_name_from_any_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("")
    res = runner.invoke(app, ["run", "flexjoint_caseB", "--out", "afile"])
    assert res.exit_code == 2, res.output
    # read and checked, and refused only at --out, a file
    assert res.stderr.startswith(f"{CONFIGS.resolve() / 'flexjoint_caseB.toml'}: --out: ")
    res = runner.invoke(app, ["run", "no_such_case"])
    assert res.exit_code == 2 and res.stderr.startswith("no_such_case: expected an existing")


def test_bench_solvers_defaults_to_the_shipped_configs_from_any_folder(tmp_path, monkeypatch):
    from bench.studies import solvers

    seen = []

    def stop(cfgs, *args):
        seen.extend(cfgs)
        raise BenchError("stopped before the runs")

    monkeypatch.setattr(solvers, "run", stop)
    monkeypatch.chdir(tmp_path)
    res = runner.invoke(app, ["solvers", "--out", "solv"])
    assert res.exit_code == 2 and res.stderr.splitlines()[-1] == "stopped before the runs"
    assert [Path(c.source) for c in seen] == [
        CONFIGS.resolve() / f"{n}.toml" for n in ("flexjoint_caseB", "twolink_caseD",
                                                   "twolink_binding")]


def test_bench_compare_from_an_empty_folder_outside_the_repository(tmp_path):
    """The quick start's job, from a folder with no configs: it writes under ./results/paper.

    And it leaves a clone clean: every file it writes is one the repository commits (the
    deterministic tables, claims and figures, which tests/test_compare.py checks against
    the committed ones), or the timing file that git ignores.
    """
    where = tmp_path / "empty"
    where.mkdir()
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(Path(bench.__file__).resolve().parents[1]), os.environ.get("PYTHONPATH", "")]))
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "bench.cli", "compare", "--study", "joint",
                          "--no-variant", "--no-beyond"], cwd=where, env=env,
                         capture_output=True, text=True, timeout=900)
    wall = time.perf_counter() - t0
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr
    out = where / "results" / "paper"
    assert {p.name for p in out.iterdir() if p.is_file()} == JOINT_FILES, wall
    assert "bench compare: " in res.stdout and "under results/paper" in res.stdout
    # the times are in the timing file alone; the committed files have none
    assert "µs" in (out / "timing.local.md").read_text()
    assert "Python engine" in (out / "timing.local.md").read_text()
    for p in out.glob("*.md"):
        if p.name != "timing.local.md":
            assert "µs" not in p.read_text(), p.name
    if _git("rev-parse") is None:
        pytest.skip("not a git checkout: which files are committed is not known")
    tracked = set(_git("ls-files", "results/paper").stdout.split())
    for name in JOINT_FILES - {"timing.local.md"}:
        assert f"results/paper/{name}" in tracked, name
    assert _git("check-ignore", "-q", "results/paper/timing.local.md").returncode == 0
    assert "results/paper/timing.md" in tracked  # the committed one, from nox -s speed
    assert "nox -s speed" in (ROOT / "results" / "paper" / "timing.md").read_text()


# --- --version and the help ---------------------------------------------------------------
def test_version_prints_the_packages_version_and_exits_0():
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0, res.output
    assert res.stdout == f"bench {PYPROJECT['project']['version']}\n"
    assert bench.__version__ == PYPROJECT["project"]["version"]


def _verbs():
    group = typer.main.get_command(app)
    return [([], group), *(([name], cmd) for name, cmd in group.commands.items())]


@pytest.mark.parametrize("verb,cmd", _verbs(), ids=lambda v: " ".join(v) if isinstance(v, list)
                         else "")
def test_help_shows_a_value_on_options_that_take_one_and_none_on_flags(verb, cmd):
    res = runner.invoke(app, [*verb, "--help"], terminal_width=100)
    assert res.exit_code == 0, res.output
    assert "<bool>" not in res.output
    lines = res.output.splitlines()
    options = [p for p in cmd.get_params(typer.Context(cmd)) if p.param_type_name == "option"]
    assert any(p.is_flag for p in options) and "--help" in {p.opts[0] for p in options}
    for p in options:
        line = next(ln for ln in lines if ln.lstrip("│ ").startswith(p.opts[0] + " "))
        assert ("<" in line) == (not p.is_flag), line
