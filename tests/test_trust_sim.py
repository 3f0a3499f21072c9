"""Numbers a user can trust: run lengths, bounds, file names, config size, stderr (issue 12)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from bench import config as cfg_mod
from bench import results
from bench import simulate as sim
from bench.cli import app
from bench.controllers import CONTROLLERS, InputBounds
from bench.errors import ConfigError
from bench.plants import PLANTS
from bench.simulate import simulate
from bench.studies.hold import hold_study
from tests.conftest import CONFIGS, load_shipped

runner = CliRunner()

BASE = """
[experiment]
name = "trust"
dt = 0.01
t_final = {t_final}
output = "{out}"
timeseries = false
plots = false

[plant]
name = "flexjoint"

[reference]
y = 0.6

[[controller]]
name = "mpc_fl"
p = 0.5
N = 5
Tp = 100.0

[constraints]
levels = [4.5]
"""


def write(tmp_path, t_final=0.2, text=None, name="c.toml"):
    path = tmp_path / name
    path.write_text(text or BASE.format(t_final=t_final, out=(tmp_path / "out").as_posix()))
    return path


# --- item 3: a run length that is not a whole number of intervals is refused -----------------
@pytest.mark.parametrize("t_final,near", [(0.025, ("0.02", "0.03")), (0.035, ("0.03", "0.04")),
                                          (0.2049, ("0.2", "0.21"))])
def test_t_final_off_the_sample_grid_is_refused_naming_the_nearest_lengths(tmp_path, t_final,
                                                                           near):
    path = write(tmp_path, t_final)
    with pytest.raises(ConfigError) as info:
        cfg_mod.load(path)
    assert info.value.key == "experiment.t_final"
    assert all(n in info.value.expected for n in near), info.value.expected


@pytest.mark.parametrize("t_final,dt,n", [(100.0, 0.01, 10000), (200.0, 0.01, 20000),
                                          (0.3, 0.1, 3), (0.7, 0.1, 7), (2.0, 0.005, 400)])
def test_whole_lengths_pass_despite_float_division(t_final, dt, n):
    # in floats 0.3 / 0.1 is 2.9999999999999996 and 0.7 / 0.1 is 6.999999999999999
    assert sim.intervals(t_final, dt) == n


def test_shipped_configs_still_load():
    for f in sorted(CONFIGS.glob("*.toml")):
        for cfg in load_shipped(f):
            for c in [cfg] + [c for _, c in cfg.points]:
                assert sim.intervals(c.t_final, c.dt) * c.dt == pytest.approx(c.t_final)


def test_simulate_refuses_rather_than_rounds():
    with pytest.raises(ValueError, match="nearest valid lengths are 0.02 or 0.03"):
        simulate(PLANTS["flexjoint"](), CONTROLLERS["lqt_fl"](), InputBounds.none(1), [0.6],
                 0.01, 0.025, 0.0025)
    tr = simulate(PLANTS["flexjoint"](), CONTROLLERS["lqt_fl"](), InputBounds.none(1), [0.6],
                  0.01, 0.03, 0.0025)
    assert len(tr.u) == 3 and tr.t[-1] == pytest.approx(0.03)


def test_bench_run_refuses_it_in_one_line(tmp_path):
    path = write(tmp_path, 0.035)
    res = runner.invoke(app, ["run", str(path), "-q"])
    assert res.exit_code == 2
    assert res.stderr.splitlines() == [
        f"{path}: experiment.t_final: expected a whole number of intervals dt = 0.01 "
        "(t_final / dt = 3.5; the nearest valid lengths are 0.03 or 0.04), got 0.035"]
    assert not (tmp_path / "out").exists()


def test_hold_study_refuses_a_dt_that_does_not_divide_t_final(tmp_path):
    cfg = cfg_mod.load(write(tmp_path, 0.2))
    with pytest.raises(ConfigError, match="nearest valid lengths") as info:
        hold_study(cfg, dts=(0.01, 0.003))  # 0.2 / 0.003 = 66.7: checked before any run
    assert info.value.file == "--dt"


# --- item 4: the applied input never leaves the bounds, however narrow ----------------------
@pytest.mark.parametrize("lo,hi", [(0.0, 1e-12), (0.3, 0.3 + 1e-11)])
@pytest.mark.parametrize("hold", ["u", "v"])
def test_a_bound_narrower_than_the_tolerance_is_never_exceeded(lo, hi, hold):
    b = InputBounds((lo,), (hi,))
    tr = simulate(PLANTS["flexjoint"](), CONTROLLERS["mpc_fl"](), b, [0.6], 0.01, 0.5, 0.0025,
                  hold)
    assert tr.status == "ok" and len(tr.u) == 50
    for a in (tr.u, tr.u_lo, tr.u_hi):
        assert (a >= lo).all() and (a <= hi).all(), (a.min() - lo, a.max() - hi)
    assert tr.bound_share.min() == 1.0  # the input sat on the bound throughout
    if hold == "v":  # the linearizing law asked for more than the bound allows
        assert tr.u_law_hi.max() > hi


def test_a_narrow_level_is_accepted_and_an_empty_one_refused(tmp_path):
    text = BASE.format(t_final=0.2, out=(tmp_path / "out").as_posix())
    cfg = cfg_mod.load(write(tmp_path, text=text.replace("[4.5]", "[[0.0, 1e-12]]")))
    assert cfg.levels == (InputBounds((0.0,), (1e-12,)),)
    with pytest.raises(ConfigError, match="lo < hi"):
        cfg_mod.load(write(tmp_path, text=text.replace("[4.5]", "[[0.3, 0.3]]")))


# --- item 13: what is read of a config file is capped ---------------------------------------
def test_a_config_that_never_ends_is_refused_in_one_line():
    with pytest.raises(ConfigError) as info:
        cfg_mod.load("/dev/zero")
    assert str(info.value) == "/dev/zero: expected a config file of at most 1 MiB"
    res = runner.invoke(app, ["run", "/dev/zero"])
    assert res.exit_code == 2
    assert res.stderr.splitlines() == ["/dev/zero: expected a config file of at most 1 MiB"]


def test_a_config_above_the_cap_is_refused_and_one_at_it_read(tmp_path):
    text = BASE.format(t_final=0.2, out=(tmp_path / "out").as_posix()) + "#"
    pad = cfg_mod.MAX_CONFIG_BYTES - len(text.encode())
    at_cap = write(tmp_path, text=text + "#" * pad, name="at.toml")
    assert at_cap.stat().st_size == 1 << 20
    assert cfg_mod.load(at_cap).name == "trust"
    above = write(tmp_path, text=text + "#" * (pad + 1), name="above.toml")
    with pytest.raises(ConfigError, match="at most 1 MiB"):
        cfg_mod.load(above)


# --- item 8: names that become file names are checked against the file system's limit -------
def _with(tmp_path, name="trust", label=None, timeseries=False):
    text = BASE.format(t_final=0.2, out=(tmp_path / "out").as_posix()).replace(
        'name = "trust"', f'name = "{name}"')
    if label:
        text = text.replace('name = "mpc_fl"', f'name = "mpc_fl"\nlabel = "{label}"')
    if timeseries:
        text = text.replace("timeseries = false", "timeseries = true")
    return write(tmp_path, text=text)


#: What a label's longest file name adds to it: ``<label>__pm4.5__<12-digit key>.npz`` under
#: its temporary name (bench.results.temporary_name).
EXTRA = len(results.temporary_name("__pm4.5__" + "k" * 12 + ".npz"))


def test_a_250_character_label_is_refused_when_the_config_is_read(tmp_path):
    path = _with(tmp_path, label="a" * 250)
    res = runner.invoke(app, ["run", str(path), "-q"])
    assert res.exit_code == 2
    (line,) = res.stderr.splitlines()
    limit = os.pathconf(tmp_path, "PC_NAME_MAX")
    assert line.startswith(f"{path}: controller[0].label: expected at most {limit - EXTRA} "
                           "characters"), line
    assert f"have at most {limit})" in line and line.endswith("got one of 250")
    assert not (tmp_path / "out").exists()  # refused before any work


def test_the_longest_label_allowed_runs_and_writes_its_files(tmp_path):
    # the file system's limit less what the longest file name adds is the longest label
    most = os.pathconf(tmp_path, "PC_NAME_MAX") - EXTRA
    with pytest.raises(ConfigError, match=f"at most {most} characters"):
        cfg_mod.load(_with(tmp_path, label="a" * (most + 1), timeseries=True))
    path = _with(tmp_path, label="a" * most, timeseries=True)
    res = runner.invoke(app, ["run", str(path), "-q", "--record-qp"])
    assert res.exit_code == 0, res.stderr
    assert len(list((tmp_path / "out" / "timeseries").glob("a*__pm4.5__*.csv"))) == 1
    assert len(list((tmp_path / "out" / "qp").glob("a*.npz"))) == 1


def test_a_long_experiment_name_is_refused_naming_it(tmp_path):
    most = os.pathconf(tmp_path, "PC_NAME_MAX") - len(results.temporary_name("__pm4.5.png"))
    assert cfg_mod.load(_with(tmp_path, name="b" * most)).name == "b" * most
    with pytest.raises(ConfigError) as info:
        cfg_mod.load(_with(tmp_path, name="b" * (most + 1)))
    assert info.value.key == "experiment.name" and f"at most {most} " in info.value.expected


def test_the_temporary_name_is_the_one_atomic_write_uses(tmp_path):
    seen = []
    results.atomic_write(tmp_path / "x__pm4.5.csv", lambda p: seen.append(p.name) or
                         p.write_text(""))
    longest = results.temporary_name("x__pm4.5.csv")
    # the same name but for the pid, which temporary_name takes at its largest
    assert len(seen[0]) - len(str(os.getpid())) == len(longest) - len(str(results._PID_MAX))
    assert seen[0].startswith(".x__pm4.5.csv.") and seen[0].endswith(".tmp")


# --- item 15: the one-line error is the first line of stderr --------------------------------
def _bench(*args, cwd):
    """Run the command in a process of its own, stderr a pipe (not a terminal), as in CI."""
    env = {**os.environ, "PYTHONPATH": str(CONFIGS.parent), "PYTHONWARNINGS": "default"}
    return subprocess.run([sys.executable, "-m", "bench.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=120)


def test_warnings_while_checking_do_not_come_before_the_error(tmp_path):
    # Q = 1e308 overflows when the Gramian is built (RuntimeWarnings), and the controller
    # cannot be built on the plant: a config error, found by experiments.check, its one line
    # alone on stderr (a scalar weight is no longer checked by an eigensolve, which failed
    # first with "Eigenvalues did not converge")
    text = BASE.format(t_final=0.2, out=(tmp_path / "out").as_posix()).replace(
        "Tp = 100.0", "Tp = 100.0\nQ = 1e308")
    path = write(tmp_path, text=text)
    res = _bench("run", str(path), cwd=tmp_path)
    assert res.returncode == 2
    assert res.stderr.splitlines() == [
        f"{path}: controller[0]: expected settings that fit plant 'flexjoint' (array must not "
        "contain infs or NaNs)"], res.stderr


def test_an_error_after_the_progress_bar_is_the_first_line(tmp_path):
    # the second config finds the first one's results in its output folder: refused after
    # the progress bar has started, which on a pipe printed a blank line before the error
    path = write(tmp_path, 0.05)
    first = _bench("run", str(path), cwd=tmp_path)
    # a success prints nothing on stderr but its warnings (±4.5 cannot hold 0.6 rad), each
    # one line, and, if it compiled a loop, the line that says so: no blank line from the
    # progress bar
    assert first.returncode == 0
    assert all(ln.startswith(("warning: ", "trust: compiled loops ready in "))
               for ln in first.stderr.splitlines()), first.stderr
    write(tmp_path, 0.06)
    res = _bench("run", str(path), cwd=tmp_path)
    assert res.returncode == 2
    assert res.stderr.startswith(f"{path}: experiment.output: expected a folder without "
                                 "another config's results"), repr(res.stderr[:200])
    assert len(res.stderr.splitlines()) == 1


@pytest.mark.parametrize("depth", [100, 900])
def test_a_deeply_nested_config_is_one_line(tmp_path, depth):
    # 900 levels was a RecursionError with 1,100 lines of traceback
    path = tmp_path / "deep.toml"
    path.write_text("a = " + "[" * depth + "]" * depth + "\n")
    res = runner.invoke(app, ["run", str(path), "-q"])
    assert res.exit_code == 2
    assert res.stderr.splitlines() == [f"{path}: expected TOML nested at most "
                                       f"{cfg_mod.MAX_DEPTH} levels deep"]


def test_a_pipe_as_config_is_refused_not_waited_on(tmp_path):
    path = tmp_path / "fifo.toml"
    os.mkfifo(path)
    res = subprocess.run([sys.executable, "-m", "bench.cli", "run", str(path)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert res.stderr.splitlines() == [f"{path}: expected a TOML file, not a pipe or a socket"]


def test_levels_that_differ_beyond_six_digits_are_two_levels():
    # both were labelled ±1 (six digits), the second refused as a repeat of the first
    a, b = (cfg_mod._level(v, 1, Path("c.toml"), "constraints.levels[0]")
            for v in (1.000001, 1.000002))
    assert (a.label, b.label) == ("±1.000001", "±1.000002") and a.slug != b.slug
    assert cfg_mod._level(4.5, 1, Path("c.toml"), "k").label == "±4.5"  # the paper's as before


def test_names_are_checked_against_the_file_system_of_out(tmp_path, monkeypatch):
    # the config checked them against its own output folder's file system only; --out may be
    # on another, with a shorter NAME_MAX (a 60-byte one is played here)
    small = tmp_path / "small"
    small.mkdir()
    real = cfg_mod._name_max
    monkeypatch.setattr(cfg_mod, "_name_max", lambda p: 60 if str(p).startswith(str(small))
                        else real(p))
    path = _with(tmp_path, label="a" * 20)
    assert runner.invoke(app, ["run", str(path), "-q", "--jobs", "1"]).exit_code == 0
    res = runner.invoke(app, ["run", str(path), "-q", "--out", str(small / "o")])
    assert res.exit_code == 2 and "controller[0].label: expected at most" in res.stderr
    assert "have at most 60" in res.stderr and not (small / "o").exists()


@pytest.mark.parametrize("output", ["", "b" * 300])
def test_an_empty_or_impossible_experiment_output_is_one_line(tmp_path, output):
    # "" wrote to results/<name>; a 300-character part was an OSError traceback
    path = write(tmp_path)
    path.write_text(path.read_text().replace(f'output = "{(tmp_path / "out").as_posix()}"',
                                             f'output = "{output}"'))
    res = runner.invoke(app, ["run", str(path), "-q"], catch_exceptions=False)
    assert res.exit_code == 2 and res.stderr.startswith(f"{path}: experiment.output: ")
    assert len(res.stderr.splitlines()) == 1


def test_a_config_saved_with_a_byte_order_mark_reads(tmp_path):
    # Windows editors write one; TOML's parser called it an "Invalid statement"
    path = write(tmp_path)
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    assert cfg_mod.load(path).name == "trust"
