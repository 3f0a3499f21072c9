"""The ``bench`` command end to end, and its answer to bad input."""

import json
import math
import re

import pandas as pd
import pytest
from typer.testing import CliRunner

from bench import config as cfg_mod
from bench.cli import app
from bench.results import METRIC_COLUMNS
from tests.conftest import CONFIGS, load_shipped

runner = CliRunner()

BASE = """
[experiment]
name = "smoke"
dt = 0.01
t_final = {t_final}
output = "{out}"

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
levels = ["none", 4.5, [-1.0, 2.0]]
"""


def write(tmp_path, text, name="c.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def base(tmp_path, t_final=1.0):
    return BASE.format(t_final=t_final, out=(tmp_path / "out").as_posix())


def test_smoke_run_writes_every_file(tmp_path):
    path = write(tmp_path, base(tmp_path))
    res = runner.invoke(app, ["run", str(path), "--quiet"])
    assert res.exit_code == 0, res.output
    out = tmp_path / "out"
    df = pd.read_csv(out / "metrics.csv")
    assert list(df.columns) == list(METRIC_COLUMNS)
    assert len(df) == 3 and set(df["constraint"]) == {"none", "±4.5", "[-1, 2]"}
    assert (df["controller"] == "mpc_fl").all() and (df["qp"] == "hildreth").all()
    for ts in df["timeseries"]:
        series = pd.read_csv(out / ts)
        assert len(series) == 101 and {"t", "q1", "u", "u_cmd", "v_u"} <= set(series.columns)
    assert len(list(out.glob("*.png"))) == 3
    meta = json.loads((out / "metrics.meta.json").read_text())
    assert meta["versions"]["numpy"] and meta["config"]["experiment"]["name"] == "smoke"
    assert not list(out.rglob("*.tmp"))


def test_labels_and_paths_print_as_they_are_not_as_rich_markup(tmp_path):
    """``mpc_fl[b]`` printed as ``mpc_fl`` when the console read it as markup, and escaping
    it by hand left a backslash wherever a call forgot; the console reads no markup."""
    text = base(tmp_path).replace('name = "mpc_fl"', 'name = "mpc_fl"\nlabel = "mpc_fl[b]"')
    text = text.replace((tmp_path / "out").as_posix(), (tmp_path / "out[1]").as_posix())
    res = runner.invoke(app, ["run", str(write(tmp_path, text)), "--quiet"])
    assert res.exit_code == 0, res.output
    assert "mpc_fl[b]" in res.stdout and "[-1, 2]" in res.stdout
    assert str(tmp_path / "out[1]" / "metrics.csv") in res.stdout.replace("\n", "")
    assert "\\[" not in res.stdout


def test_every_help_text_prints_its_words_and_brackets():
    """Typer reads help texts as Rich markup: an unescaped ``[robustness]`` vanished from
    ``bench robust --help``. Each option's and argument's help prints whole."""
    from typer.main import get_command

    group = get_command(app)
    for name, cmd in group.commands.items():
        res = runner.invoke(app, [name, "--help"], terminal_width=400)
        assert res.exit_code == 0, name
        shown = " ".join(res.stdout.replace("│", " ").split())
        for param in cmd.params:
            help_text = (getattr(param, "help", None) or "").replace("\\[", "[")
            for word in (w for w in help_text.split() if "[" in w):
                assert word in shown, (name, param.name, word)


def test_case_a_settles_with_small_overshoot(tmp_path):
    text = (CONFIGS / "flexjoint_caseA.toml").read_text().replace(
        'output = "results/flexjoint_caseA"', f'output = "{(tmp_path / "a").as_posix()}"')
    path = write(tmp_path, text.replace("timeseries = true", "timeseries = false"))
    assert runner.invoke(app, ["run", str(path), "-q"]).exit_code == 0
    df = pd.read_csv(tmp_path / "a" / "metrics.csv")
    assert set(df.controller) == {"mpc_fl", "lqt_fl", "mpc_tsf", "sdre"}
    assert (df.status == "ok").all()
    row = df[df.controller == "mpc_fl"].iloc[0]
    assert 0 <= row["overshoot"] < 0.005
    assert 0 < row["settling_time_s"] < 30 and abs(row["y_final"] - 0.6) < 1e-4
    assert row["u_max"] == pytest.approx(9.81 * math.sin(0.6), rel=0.01)  # holds 5.54 N m


def _one_line_error(res, path, key):
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert "Traceback" not in res.output + res.stderr
    assert str(path) in lines[0] and key in lines[0], lines[0]
    return lines[0]


BAD = [
    # (what to replace, with what, the key the message must name, a word it must hold)
    ('dt = 0.01', 'dtt = 0.01', "experiment.dtt", "did you mean 'dt'"),
    ('dt = 0.01', 'dt = -0.01', "experiment.dt", "greater than 0"),
    ('dt = 0.01', 'dt = "fast"', "experiment.dt", "a number"),
    ('dt = 0.01', 'dt = nan', "experiment.dt", "finite"),
    ('name = "flexjoint"', 'name = "flexjiont"', "plant.name", "did you mean 'flexjoint'"),
    ('name = "mpc_fl"', 'name = "mpcfl"', "controller[0].name", "did you mean 'mpc_fl'"),
    ('N = 5', 'N = 5.5', "controller[0].N", "integer"),
    ('N = 5', 'N = 0', "controller[0].N", "from 1 to 50"),
    ('N = 5', 'N = 100000', "controller[0].N", "from 1 to 50"),
    ('N = 5', 'N = [5, 5]', "controller[0].N", "one per input (1)"),
    ('Tp = 100.0', 'Tp = 100.0\nQ = -1.0', "controller[0].Q", "non-negative"),
    ('Tp = 100.0', 'Tp = 100.0\nR = 0.0', "controller[0].R", "positive weight"),
    ('name = "smoke"', 'name = "../../etc/x"', "experiment.name", "letters, digits"),
    ('name = "mpc_fl"', 'name = "mpc_fl"\nlabel = "a/b"', "controller[0].label", "letters, digits"),
    ('name = "smoke"', 'name = ".."', "experiment.name", "letters, digits"),
    ('name = "mpc_fl"', 'name = "mpc_fl"\nlabel = ".hidden"', "controller[0].label",
     "letters, digits"),
    ('levels = ["none", 4.5, [-1.0, 2.0]]', 'levels = [1.0, [-1.0, 1.0]]',
     "constraints.levels[1]", "repeats ±1"),
    ('Tp = 100.0', 'Tp = 100.0\nqp_options = { tol = inf }', "controller[0].qp_options.tol",
     "positive number"),
    ('Tp = 100.0', 'Tpp = 100.0', "controller[0].Tpp", "did you mean 'Tp'"),
    ('y = 0.6', 'y = [0.6, 0.5]', "reference.y", "1 number"),
    ('levels = ["none", 4.5, [-1.0, 2.0]]', 'levels = []', "constraints.levels", "at least 1"),
    ('levels = ["none", 4.5, [-1.0, 2.0]]', 'levels = [-4.5]', "constraints.levels[0]", "positive"),
    ('levels = ["none", 4.5, [-1.0, 2.0]]', 'levels = [[2.0, 1.0]]', "constraints.levels[0]",
     "lo < hi"),
    ('levels = ["none", 4.5, [-1.0, 2.0]]', 'levels = ["nnoe"]', "constraints.levels[0]", "none"),
    ('[reference]', '[referense]', "referense", "did you mean 'reference'"),
    ('t_final = 1.0', 't_final = 0.001', "experiment.t_final", "at least dt"),
    ('[plant]\nname = "flexjoint"', '[plant]\nname = "flexjoint"\nparams = { KK = 1.0 }',
     "plant.params.KK", "did you mean 'K'"),
    ('[plant]\nname = "flexjoint"', '[plant]\nname = "flexjoint"\nparams = { K = -1.0 }',
     "plant.params.K", "positive"),
    ('[plant]\nname = "flexjoint"', '[plant]\nname = "flexjoint"\nx0 = [0.0]',
     "plant.x0", "4 numbers"),
    ('Tp = 100.0', 'Tp = 100.0\nqp = "osqpp"', "controller[0].qp", "QP back end"),
    ('Tp = 100.0', 'Tp = 100.0\nqp_options = { max_iterations = 3 }',
     "controller[0].qp_options.max_iterations", "did you mean 'max_iter'"),
    ('Tp = 100.0', 'Tp = 100.0\nQ = [1.0, 2.0]', "controller[0].Q", "5 diagonal entries"),
]


@pytest.mark.parametrize("old,new,key,word", BAD, ids=[b[2] + ":" + b[1][:12] for b in BAD])
def test_bad_config_is_one_line_exit_2_and_writes_nothing(tmp_path, old, new, key, word):
    text = base(tmp_path)
    assert old in text
    path = write(tmp_path, text.replace(old, new, 1))
    res = runner.invoke(app, ["run", str(path), "-q"])
    line = _one_line_error(res, path, key)
    assert word in line, line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("content,word", [
    (b"[experiment\nname = 1", "valid TOML"),
    (b"\xff\xfe\x00garbage", "UTF-8"),
])
def test_unreadable_files(tmp_path, content, word):
    path = tmp_path / "bad.toml"
    path.write_bytes(content)
    res = runner.invoke(app, ["run", str(path)])
    assert word in _one_line_error(res, path, "")


def test_missing_file_and_missing_section(tmp_path):
    res = runner.invoke(app, ["run", str(tmp_path / "nope.toml")])
    assert "existing config file" in _one_line_error(res, tmp_path / "nope.toml", "")
    text = re.sub(r"\[reference\]\ny = 0.6\n", "", base(tmp_path))
    path = write(tmp_path, text)
    line = _one_line_error(runner.invoke(app, ["run", str(path)]), path, "reference")
    assert "required" in line


def test_output_that_is_a_file_is_refused_before_any_run(tmp_path):
    (tmp_path / "out").write_text("not a folder")
    path = write(tmp_path, base(tmp_path))
    line = _one_line_error(runner.invoke(app, ["run", str(path)]), path, "experiment.output")
    assert "not an existing file" in line
    assert (tmp_path / "out").read_text() == "not a folder"


def test_small_dt_gets_a_matching_default_max_step(tmp_path):
    path = write(tmp_path, base(tmp_path).replace("dt = 0.01", "dt = 0.001"))
    assert cfg_mod.load(path).max_step == 0.001
    assert cfg_mod.load(path).clip_step == 0.001
    assert cfg_mod.load(path).switch_step == 0.001


def test_clip_step_above_max_step_is_refused(tmp_path):
    path = write(tmp_path, base(tmp_path).replace("dt = 0.01", "dt = 0.01\nclip_step = 0.005"))
    with pytest.raises(cfg_mod.ConfigError, match="experiment.clip_step: expected at most"):
        cfg_mod.load(path)


def test_switch_step_above_clip_step_is_refused(tmp_path):
    path = write(tmp_path, base(tmp_path).replace(
        "dt = 0.01", "dt = 0.01\nmax_step = 0.005\nclip_step = 0.001\nswitch_step = 0.002"))
    with pytest.raises(cfg_mod.ConfigError,
                       match="experiment.switch_step: expected at most clip_step = 0.001"):
        cfg_mod.load(path)


@pytest.mark.parametrize("args,word", [(["hold-study", "--dt", "0"], "--dt"),
                                       (["speed", "--repeats", "0"], "--repeats")])
def test_bad_cli_options(args, word):
    res = runner.invoke(app, [args[0], str(CONFIGS / "flexjoint_caseA.toml"), *args[1:]])
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert word in res.output + res.stderr


def test_shipped_configs_load():
    for path in sorted(CONFIGS.glob("*.toml")):
        for cfg in load_shipped(path):
            assert cfg.controllers and cfg.levels


def test_case_b_uses_the_texts_levels():
    cfg = cfg_mod.load(CONFIGS / "flexjoint_caseB.toml")
    assert [b.u_max[0] for b in cfg.levels] == [4.5, 1.9, 1.8, 0.59, 0.56]
    assert all(b.u_min[0] == -b.u_max[0] for b in cfg.levels)
