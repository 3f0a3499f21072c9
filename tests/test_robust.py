"""``bench robust`` (issue 15, item 3): a robustness study over configs' ``[robustness]`` draws.

Each claim is checked against something computed apart: ``robustness.csv`` against the
sweep runner's own ``metrics.csv`` of the same runs, ``summary.csv`` against a pandas
recomputation from ``robustness.csv`` and the status texts, ``--resume`` against the saved
runs' files. The runs are 2 s of simulated time on the flexible joint, 4 draws of K, two
controllers.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from bench.cli import app
from bench.results import read_metrics
from bench.studies import robust

runner = CliRunner()

TEXT = """
[experiment]
name = "{name}"
dt = 0.01
t_final = 2.0
output = "{out}"
timeseries = false

[plant]
name = "flexjoint"
params = {{ K = 100.0 }}
x0 = [0.0, 0.0, 0.0, 0.0]

[reference]
y = 0.6

[[controller]]
name = "lqt_fl"
Q = 1.0
R = 1.0

[[controller]]
name = "sdre"
Q = 1.0
R = 1.0
{robustness}"""
ROBUST = "\n[robustness]\ndraws = 4\nseed = 3\nparams = { K = 0.2 }\n"
FILES = ("robustness.csv", "summary.csv", "robustness.md", "robustness.schema.json",
         "summary.schema.json", "rmse_box.png", "envelope_quick_none.png", "robust.json")


def _config(where, name="quick", robustness=ROBUST):
    path = where / f"{name}.toml"
    path.write_text(TEXT.format(name=name, out=(where / "unused").as_posix(),
                                robustness=robustness))
    return path


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    where = tmp_path_factory.mktemp("robust")
    path, out = _config(where), where / "study"
    res = runner.invoke(app, ["robust", str(path), "-q", "--jobs", "2", "--out", str(out)])
    assert res.exit_code == 0, res.output
    return path, out, res


def test_the_verb_runs_end_to_end_and_writes_every_file(study):
    _, out, res = study
    for name in FILES:
        assert (out / name).is_file(), name
        assert str(out / name) in res.stdout
    assert (out / "quick" / "metrics.csv").is_file()
    assert (out / "quick" / "nominal" / "metrics.csv").is_file()
    # the envelopes' curves kept as each run's curves file, no time series (timeseries = false)
    assert len(list((out / "quick" / "runs").glob("*.curves.npz"))) == 8
    assert len(list((out / "quick" / "nominal" / "runs").glob("*.curves.npz"))) == 2
    assert not (out / "quick" / "timeseries").exists()
    assert "success" in res.stdout and "median RMSE" in res.stdout
    rob = pd.read_csv(out / "robustness.csv")
    nominal = pd.read_csv(out / "quick" / "nominal" / "metrics.csv")
    statuses = list(rob.status) + list(nominal.status)
    from bench.experiments import status_summary

    assert f"runs: {status_summary(statuses)}" in res.stdout  # every run's status, counted
    md = (out / "robustness.md").read_text()
    assert "## quick" in md and "`ok`" in md and "`rmse_median`" in md


def test_robustness_csv_has_a_row_per_run_and_output_with_metrics_csvs_metrics(study):
    _, out, _ = study
    rob = pd.read_csv(out / "robustness.csv")
    assert len(rob) == 4 * 2 * 1 * 1  # draws x controllers x levels x outputs
    assert sorted(set(rob.draw)) == [0, 1, 2, 3] and set(rob.seed) == {3}
    assert set(rob.controller) == {"lqt_fl", "sdre"} and set(rob.perturbation) == {"quick"}
    met = read_metrics(out / "quick" / "metrics.csv")
    both = rob.merge(met, on=["run_key", "output"], suffixes=("", "_m"))
    assert len(both) == len(rob)
    for col in (*robust.METRICS, "plant.K", "model.K", "draw"):
        pd.testing.assert_series_equal(both[col].astype(float), both[f"{col}_m"].astype(float),
                                       check_names=False)
    assert (both.status == both.status_m).all()
    assert set(rob["model.K"]) == {100.0} and rob["plant.K"].between(80, 120).all()
    import json

    schema = json.loads((out / "robustness.schema.json").read_text())
    assert [f["name"] for f in schema["fields"]] == list(rob.columns)


def test_the_summary_matches_a_recomputation_from_robustness_csv(study):
    _, out, _ = study
    rob = pd.read_csv(out / "robustness.csv", keep_default_na=False, na_values=[""])
    summ = pd.read_csv(out / "summary.csv")
    word = rob.status.str.split(":").str[0]
    rob = rob.assign(ok=word == "ok", kept=~word.isin(["diverged", "failed"]))
    nominal = read_metrics(out / "quick" / "nominal" / "metrics.csv")
    for (ctrl,), g in rob.groupby(["controller"]):
        row = summ[summ.controller == ctrl].iloc[0]
        assert row.draws == 4
        assert row.success_rate == pytest.approx(g.ok.mean())
        assert row.rmse_median == pytest.approx(g.rmse[g.kept].median())
        assert row.n_ok + row.n_not_tracking + row.n_degraded + row.n_diverged + \
            row.n_failed == 4
        nom = nominal[nominal.controller == ctrl].iloc[0]
        assert row.nominal_rmse == pytest.approx(nom.rmse)


def test_resume_reruns_nothing(study):
    path, out, _ = study
    runs = sorted((out / "quick" / "runs").glob("*.json"))
    before = {p: p.stat().st_mtime_ns for p in runs}
    res = runner.invoke(app, ["robust", str(path), "-q", "--out", str(out), "--resume"])
    assert res.exit_code == 0, res.output
    assert "10 runs (10 resumed)" in res.stdout  # 8 draws' runs and 2 nominal
    assert {p: p.stat().st_mtime_ns for p in runs} == before


def test_another_study_in_the_folder_is_refused_without_resume_or_overwrite(study):
    path, out, _ = study
    res = runner.invoke(app, ["robust", str(path), "-q", "--out", str(out), "--draws", "2"])
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "--resume" in lines[0], res.stderr


def test_draws_overrides_robustness_draws_with_the_first_draws(study, tmp_path):
    path, out, _ = study
    res = runner.invoke(app, ["robust", str(path), "-q", "--out", str(tmp_path / "two"),
                              "--draws", "2"])
    assert res.exit_code == 0, res.output
    two = pd.read_csv(tmp_path / "two" / "robustness.csv")
    full = pd.read_csv(out / "robustness.csv")
    assert len(two) == 2 * 2 and sorted(set(two.draw)) == [0, 1]
    keys = ["draw", "controller"]
    pd.testing.assert_frame_equal(two.sort_values(keys).reset_index(drop=True),
                                  full[full.draw < 2].sort_values(keys).reset_index(drop=True))
    assert (pd.read_csv(tmp_path / "two" / "summary.csv").draws == 2).all()


def test_the_envelope_figure_shows_the_nominal_run_and_the_reference(study):
    path, out, _ = study
    [s] = robust.prepare(path)
    done = robust.run([s], out, resume=True)
    fig = robust.envelope_figure(s, done.results["quick"], s.cfg.levels[0], out)
    assert len(fig.axes) == 2  # one per controller
    for ax in fig.axes:
        texts = [t.get_text() for t in ax.get_legend().get_texts()]
        assert "nominal" in texts and "reference" in texts, texts
        assert any(t.startswith("draws, min to max") for t in texts), texts


def test_one_process_writes_the_same_files_as_the_workers_that_save_and_draw(study, tmp_path):
    """--jobs 2 (the study): each worker saves the runs it ran and draws figures; --jobs 1
    does all of it in one process. Same runs, curves and figures, byte for byte."""
    path, out, _ = study
    one = tmp_path / "one"
    res = runner.invoke(app, ["robust", str(path), "-q", "--jobs", "1", "--out", str(one)])
    assert res.exit_code == 0, res.output
    for name in ("rmse_box.png", "envelope_quick_none.png"):
        assert (one / name).read_bytes() == (out / name).read_bytes(), name
    a, b = pd.read_csv(one / "robustness.csv"), pd.read_csv(out / "robustness.csv")
    keep = [c for c in a.columns if not c.startswith("compute") and c != "compile_s"]
    pd.testing.assert_frame_equal(a[keep], b[keep])
    curves = sorted((out / "quick" / "runs").glob("*.curves.npz"))
    assert len(curves) == 8
    for c in curves:
        with np.load(c) as x, np.load(one / "quick" / "runs" / c.name) as y:
            assert all(np.array_equal(x[k], y[k]) for k in ("t", "y", "u"))
    for j in (out / "quick" / "runs").glob("*.json"):  # the rows each worker saved
        rows = [{k: v for k, v in r.items() if not k.startswith("compute") and k != "compile_s"}
                for r in json.loads(j.read_text())["rows"]]
        again = [{k: v for k, v in r.items() if not k.startswith("compute")
                  and k != "compile_s"}
                 for r in json.loads((one / "quick" / "runs" / j.name).read_text())["rows"]]
        assert rows == again


@pytest.mark.parametrize("damage", ["empty", "no outputs", "not a zip"])
def test_a_damaged_curves_file_is_run_again_by_resume(study, tmp_path, damage):
    """A curves file that does not hold this plant's curves (emptied, mis-shaped, torn)
    passed --resume, and the envelope figure then failed with a traceback."""
    import shutil

    path, out, _ = study
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    victim = sorted((copy / "quick" / "runs").glob("*.curves.npz"))[0]
    if damage == "not a zip":
        victim.write_bytes(b"PK\x03\x04 torn")
    else:
        ny = 0 if damage == "no outputs" else 1
        np.savez(victim, t=np.zeros(0 if damage == "empty" else 2),
                 y=np.zeros((0 if damage == "empty" else 2, ny)), u=np.zeros((0, 1)))
    res = runner.invoke(app, ["robust", str(path), "-q", "--jobs", "1", "--out", str(copy),
                              "--resume"])
    assert res.exit_code == 0, res.output
    assert "(1 resumed)" not in res.stdout and "10 runs (9 resumed)" in res.stdout
    with np.load(victim) as z:
        assert z["t"].size > 2 and z["y"].shape == (z["t"].size, 1)
    for name in ("robustness.csv", "rmse_box.png", "envelope_quick_none.png"):
        if name.endswith(".csv"):
            a, b = pd.read_csv(copy / name), pd.read_csv(out / name)
            keep = [c for c in a.columns if not c.startswith("compute") and c != "compile_s"]
            pd.testing.assert_frame_equal(a[keep], b[keep])
        else:
            assert (copy / name).read_bytes() == (out / name).read_bytes()


def test_a_study_and_a_bench_run_do_not_share_a_folder(study, tmp_path):
    """bench robust into a bench run's folder (or one perturbation's folder of a board), and
    bench run into a board's folder, mixed their files; each is one line, exit 2."""
    path, out, _ = study
    res = runner.invoke(app, ["run", str(path), "-q", "--jobs", "1", "--out", str(out)])
    assert res.exit_code == 2 and "robust.json" in res.stderr, res.output
    assert len(res.stderr.strip().splitlines()) == 1
    for where in (out / "quick", out / "quick" / "nominal"):
        before = sorted(p.name for p in where.iterdir())
        res = runner.invoke(app, ["robust", str(path), "-q", "--jobs", "1", "--out",
                                  str(where), "--overwrite"])
        assert res.exit_code == 2 and "--out" in res.stderr, res.output
        assert len(res.stderr.strip().splitlines()) == 1
        assert sorted(p.name for p in where.iterdir()) == before  # nothing written


def test_a_config_without_robustness_and_an_unknown_path_are_one_line_exit_2(tmp_path):
    plain = _config(tmp_path, "plain", robustness="")
    for arg, words in ((plain, (str(plain), "robustness")),
                       (tmp_path / "nowhere.toml", (str(tmp_path / "nowhere.toml"),))):
        res = runner.invoke(app, ["robust", str(arg), "-q", "--out", str(tmp_path / "o")])
        assert res.exit_code == 2, res.output
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and "Traceback" not in res.output, res.stderr
        assert all(w in lines[0] for w in words), lines[0]
        assert not (tmp_path / "o").exists()



def test_too_many_draws_are_refused_before_any_is_drawn(tmp_path):
    import time

    t0 = time.perf_counter()
    res = runner.invoke(app, ["robust", str(_config(tmp_path)), "-q", "--draws", "1000000",
                              "--out", str(tmp_path / "o")])
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("--draws: ") and "runs" in lines[0], lines
    assert time.perf_counter() - t0 < 10  # a million draws resolved would take minutes
    assert not (tmp_path / "o").exists()


def test_two_configs_are_two_perturbations_and_one_name_twice_is_refused(tmp_path):
    one = _config(tmp_path)
    two = _config(tmp_path, "other", "\n[robustness]\ndraws = 4\nseed = 5\n"
                  "params = { M = 0.1 }\n")
    out = tmp_path / "two"
    res = runner.invoke(app, ["robust", str(one), str(two), "-q", "--draws", "2", "--out",
                              str(out)])
    assert res.exit_code == 0, res.output
    rob = pd.read_csv(out / "robustness.csv")
    assert len(rob) == 2 * 2 * 2 and set(rob.perturbation) == {"quick", "other"}
    other = rob[rob.perturbation == "other"]
    assert other["plant.K"].isna().all() and other["plant.M"].notna().all()
    assert len(pd.read_csv(out / "summary.csv")) == 2 * 2
    assert (out / "envelope_other_none.png").is_file() and "## other" in \
        (out / "robustness.md").read_text()
    res = runner.invoke(app, ["robust", str(one), str(one), "-q", "--out", str(tmp_path / "x")])
    assert res.exit_code == 2 and "experiment.name" in res.stderr, res.output
    assert len([ln for ln in res.stderr.splitlines() if ln.strip()]) == 1


def test_a_dask_local_cluster_gives_the_same_robustness_csv(study, tmp_path):
    distributed = pytest.importorskip("distributed")
    path, out, _ = study
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        res = runner.invoke(app, ["robust", str(path), "-q", "--scheduler",
                                  cluster.scheduler_address, "--out", str(tmp_path / "dask")])
    assert res.exit_code == 0, res.output
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "dask" / "robustness.csv"),
                                  pd.read_csv(out / "robustness.csv"))


@pytest.mark.parametrize("what", ["noise = { q1 = 1e-3 }", "delay = 1",
                                  "disturbance = { input = [0.5], from = 1.0 }",
                                  "disturbance = { input = 0.5, from = 1.0 }"])
def test_a_study_of_noise_delay_or_disturbance_alone_runs(tmp_path, what):
    """A ``[robustness]`` without ``params`` (a traceback before): the study runs, its rows
    differ from the nominal run's, and ``bench run`` of it draws no sweep figure (nothing
    is swept) and says nothing of one."""
    path = _config(tmp_path, robustness=f"\n[robustness]\ndraws = 2\nseed = 3\n{what}\n")
    out = tmp_path / "study"
    res = runner.invoke(app, ["robust", str(path), "-q", "--jobs", "1", "--out", str(out)])
    assert res.exit_code == 0, res.output
    rows = pd.read_csv(out / "robustness.csv")
    assert len(rows) == 2 * 2 and set(rows.draw) == {0, 1}
    nominal = pd.read_csv(out / "quick" / "nominal" / "metrics.csv")
    for ctrl in ("lqt_fl", "sdre"):
        assert not np.isclose(rows[rows.controller == ctrl].rmse,
                              nominal[nominal.controller == ctrl].rmse.iloc[0],
                              rtol=1e-12, atol=0).all()
    res = runner.invoke(app, ["run", str(path), "-q", "--jobs", "1", "--out",
                              str(tmp_path / "run")])
    assert res.exit_code == 0 and "sweep figures not written" not in res.output, res.output
    assert not (tmp_path / "run" / "figures").exists()


BOARD = """
[robustness]
draws = 2
seed = 5
[robustness.perturbations]
K_20 = {{ params = {{ K = 0.2 }} }}
late = {{ delay = 1 }}
{extra}"""


def test_a_board_is_the_same_study_as_one_config_per_perturbation(tmp_path):
    """``robustness.perturbations``: each entry runs as the config of its own keys would."""
    board = _config(tmp_path, "board", BOARD.format(extra=""))
    k20 = _config(tmp_path, "K_20", "\n[robustness]\ndraws = 2\nseed = 5\n"
                  "params = { K = 0.2 }\n")
    late = _config(tmp_path, "late", "\n[robustness]\ndraws = 2\nseed = 5\ndelay = 1\n")
    got, want = tmp_path / "board_out", tmp_path / "apart_out"
    for args, out in (([board], got), ([k20, late], want)):
        res = runner.invoke(app, ["robust", *map(str, args), "-q", "--jobs", "1", "--out",
                                  str(out)])
        assert res.exit_code == 0, res.output
    a, b = (pd.read_csv(p / "robustness.csv") for p in (got, want))
    assert set(a.perturbation) == {"K_20", "late"} and len(a) == 2 * 2 * 2
    cols = [c for c in a.columns if not c.startswith("compute") and c != "compile_s"]
    pd.testing.assert_frame_equal(a[cols], b[cols])
    assert (got / "envelope_late_none.png").is_file()
    # the table at the head of robustness.md says what summary.csv says, a row a perturbation
    summ = pd.read_csv(got / "summary.csv")
    md = (got / "robustness.md").read_text()
    head = md.split("## At a glance", 1)[1].split("\n## ", 1)[0]
    rows = [ln for ln in head.splitlines() if ln.startswith("| ") and "---" not in ln][1:]
    assert [r.split(" | ")[0][2:] for r in rows] == ["K_20", "late"]
    for r in rows:
        name, *cells = [c.strip() for c in r.strip("| ").split(" | ")]
        for lb, cell in zip(["lqt_fl", "sdre"], cells):
            want = summ[(summ.perturbation == name) & (summ.controller == lb)].iloc[0]
            assert cell.split()[0] == f"{want.success_rate:.0%}"
            assert ("div." in cell) == bool(want.n_diverged)
    assert "2 draws (uniform relative spread K ±0.2; seed 5)" in md
    assert "1 draw" not in md and "input delay 1 sample(s)" in md


@pytest.mark.parametrize("extra, key", [
    ("odd = { params = { Z = 0.1 } }", "robustness.perturbations.odd.params.Z"),
    ("odd = { delay = 0.5 }", "robustness.perturbations.odd.delay"),
    ("odd = { seed = 3 }", "robustness.perturbations.odd.seed"),
    ("odd = { delay = 1, draws = 0 }", "robustness.perturbations.odd.draws"),
    ("'a b' = { delay = 1 }", "robustness.perturbations.a b"),
    ("odd = 3", "robustness.perturbations.odd"),
    ("odd = { draws = 2 }", "robustness.perturbations.odd"),
    ("'robustness.csv' = { delay = 1 }", "robustness.perturbations.robustness.csv"),
    ("envelope_x_none = { delay = 1 }", "robustness.perturbations.envelope_x_none"),
    ("odd = { delay = 200 }", "robustness.perturbations.odd.delay"),  # the whole run
    ("odd = { disturbance = { input = [0.5], from = 2.0 } }",  # from the end on
     "robustness.perturbations.odd.disturbance.from"),
])
def test_a_bad_board_entry_is_one_line_naming_its_key(tmp_path, extra, key):
    path = _config(tmp_path, "board", BOARD.format(extra=extra))
    res = runner.invoke(app, ["robust", str(path), "-q", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and f"{path}: {key}" in lines[0], res.stderr
    assert not (tmp_path / "o").exists()


def test_a_perturbation_beside_the_board_and_bench_run_of_a_board_are_refused(tmp_path):
    beside = _config(tmp_path, "beside", BOARD.format(extra="").replace(
        "seed = 5\n", "seed = 5\nnoise = { q1 = 1e-3 }\n"))
    res = runner.invoke(app, ["robust", str(beside), "-q", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "robustness.noise" in res.stderr, res.output
    odd = _config(tmp_path, "odd", BOARD.format(extra="").replace("seed = 5\n",
                                                                  "seed = 5\nfoo = 1\n"))
    res = runner.invoke(app, ["robust", str(odd), "-q", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "robustness.foo" in res.stderr, res.output
    assert "perturbations" in res.stderr and "noise" not in res.stderr
    board = _config(tmp_path, "board", BOARD.format(extra=""))
    res = runner.invoke(app, ["run", str(board), "-q", "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "robustness.perturbations" in res.stderr, res.output
    assert "bench robust" in res.stderr and not (tmp_path / "r").exists()


def test_the_box_figure_wraps_a_board_into_rows_of_panels_and_counts_broken_draws():
    """A panel a perturbation, rows of ``BOX_COLUMNS``; the diverged draws are not boxed but
    counted under the box, as robustness.csv has them."""
    from bench.plants import PLANTS

    rows, summ = [], []
    for i in range(7):
        for c in ("lqt_fl", "sdre"):
            for d in range(5):
                broken = c == "sdre" and d < i % 3
                rows.append({"perturbation": f"p{i}", "constraint": "none", "controller": c,
                             "output": "q1", "draw": d, "rmse": 0.1 * (d + 1),
                             "outcome": "diverged" if broken else "ok"})
            summ.append({"perturbation": f"p{i}", "constraint": "none", "controller": c,
                         "output": "q1", "nominal_rmse": 0.05})
    rob = pd.DataFrame(rows)
    fig = robust.rmse_box_figure(rob, pd.DataFrame(summ), PLANTS["flexjoint"]())
    shown = [ax for ax in fig.axes if ax.get_visible()]
    assert len(shown) == 7 and len(fig.axes) == 2 * robust.BOX_COLUMNS
    for i, ax in enumerate(shown):
        assert ax.get_title() == f"p{i}"
        labels = [t.get_text() for t in ax.get_xticklabels()]
        n = int(((rob.perturbation == f"p{i}") & (rob.controller == "sdre") &
                 (rob.outcome == "diverged")).sum())
        assert labels[0] == "lqt_fl"
        assert labels[1] == ("sdre" + (f"\n{n} div./\nfailed" if n else ""))


def test_a_killed_study_resumes_to_the_same_board(tmp_path):
    """``bench robust`` killed mid-way (SIGKILL: no clean-up) and run again with
    ``--resume`` writes the board an uninterrupted run writes, running only what was not
    saved. The Python engine, so that the runs last long enough to be killed among."""
    import os
    import signal
    import subprocess
    import sys
    import time

    path = _config(tmp_path, robustness="\n[robustness]\ndraws = 6\nseed = 3\n"
                   "params = { K = 0.2 }\n")
    path.write_text(path.read_text().replace("t_final = 2.0", "t_final = 4.0\n"
                                             "engine = \"python\""))
    out, whole = tmp_path / "killed", tmp_path / "whole"
    proc = subprocess.Popen([sys.executable, "-m", "bench.cli", "robust", str(path), "-q",
                             "--jobs", "1", "--out", str(out)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True)
    t0 = time.time()
    while len(list((out / "quick" / "runs").glob("*.json"))) < 2:
        assert proc.poll() is None and time.time() - t0 < 300, "no runs saved in time"
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGSTOP)  # held: it cannot finish before the kill
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
    saved = len(list((out / "quick" / "runs").glob("*.json")))
    assert 2 <= saved < 12 and not (out / "robustness.csv").exists()
    res = runner.invoke(app, ["robust", str(path), "-q", "--jobs", "1", "--out", str(out),
                              "--resume"])
    assert res.exit_code == 0 and f"({saved} resumed)" in res.output, res.output
    assert runner.invoke(app, ["robust", str(path), "-q", "--jobs", "2", "--out",
                               str(whole)]).exit_code == 0
    a, b = (pd.read_csv(p / "robustness.csv") for p in (out, whole))
    keep = [c for c in a.columns if not c.startswith("compute") and c != "compile_s"]
    pd.testing.assert_frame_equal(a[keep], b[keep])


@pytest.mark.parametrize("board", ["robust_flexjoint_caseA", "robust_flexjoint_caseB_g1",
                                   "robust_twolink_caseC", "robust_twolink_caseD",
                                   "robust_flexjoint_observer", "robust_twolink_observer",
                                   "robust_flexjoint_observer_nmpc",
                                   "robust_twolink_observer_nmpc"])
def test_a_committed_boards_summary_and_table_are_its_robustness_csv(board):
    """The committed boards (results/robustness/, 3,000-9,000 runs each: too long to run
    here): their summary.csv and robustness.md's table recomputed from their
    robustness.csv, and the draws those of the shipped config."""
    import tomllib

    from tests.conftest import ROOT

    where = ROOT / "results" / "robustness" / board
    rob = pd.read_csv(where / "robustness.csv", keep_default_na=False, na_values=[""])
    summ = pd.read_csv(where / "summary.csv")
    config = ROOT / "configs" / f"{board}.toml"
    studies = robust.prepare(config, draws=1)
    draws = tomllib.loads(config.read_text())["robustness"]["draws"]
    assert list(dict.fromkeys(rob.perturbation)) == [s.name for s in studies]
    n_out = rob.output.nunique()
    assert len(summ) == len(studies) * len(studies[0].cfg.controllers) * n_out
    word = rob.status.str.split(":").str[0]
    rob = rob.assign(ok=word == "ok", kept=~word.isin(["diverged", "failed"]))
    md = (where / "robustness.md").read_text()
    for (per, ctrl, out), g in rob.groupby(["perturbation", "controller", "output"],
                                           sort=False):
        row = summ[(summ.perturbation == per) & (summ.controller == ctrl) &
                   (summ.output == out)].iloc[0]
        assert row.draws == len(g) == (1 if per in ("delay_1", "disturbance") else draws)
        assert row.success_rate == pytest.approx(g.ok.mean())
        assert row.rmse_median == pytest.approx(g.rmse[g.kept].median(), nan_ok=True)
        assert row.n_diverged == (word[g.index] == "diverged").sum()
    for s in studies:  # the glance table's row of each perturbation (and level, output)
        for (lev, out), d in summ[summ.perturbation == s.name].groupby(
                ["constraint", "output"], sort=False):
            cells = [f"{r.success_rate:.0%}" + (f" ({r.n_diverged} div.)" if r.n_diverged
                                                 else "") for r in d.itertuples()]
            head = f"| {s.name} | " + (f"{lev} | {out} | " if n_out > 1 else "")
            assert head + " | ".join(cells) + " |" in md


def test_a_boards_draws_default_folder_and_ceiling_are_the_whole_boards(tmp_path):
    """``--draws`` sets the draws, but not past an entry's own count (a one-draw entry stays one);
    without ``experiment.output`` a board writes under results/robust/<its name>; the
    ceiling on work counts every perturbation's runs together."""
    board = _config(tmp_path, "board", BOARD.format(extra="").replace(
        "late = { delay = 1 }", "late = { delay = 1, draws = 1 }"))
    studies = robust.prepare(board, draws=5)
    assert [len(s.cfg.points) for s in studies] == [5, 1]
    studies = robust.prepare(board, draws=1)
    assert [len(s.cfg.points) for s in studies] == [1, 1]
    text = board.read_text().replace('output = "', 'xoutput = "')
    board.write_text("\n".join(ln for ln in text.splitlines() if "xoutput" not in ln))
    assert robust.default_output(robust.prepare(board)) == Path("results/robust/board")
    big = _config(tmp_path, "big", BOARD.format(extra="").replace("draws = 2", "draws = 30000"))
    res = runner.invoke(app, ["robust", str(big), "-q", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "robustness.draws" in res.stderr, res.output
    assert "bench robust has no --yes" in res.stderr and "--yes` runs" not in res.stderr
    res = runner.invoke(app, ["robust", str(board), "-q", "--draws", "100000000", "--out",
                              str(tmp_path / "o")])
    assert res.exit_code == 2 and res.stderr.startswith("--draws: "), res.output
    assert not (tmp_path / "o").exists()


def test_a_study_folder_another_writer_holds_is_refused_and_order_does_not_matter(tmp_path):
    from bench.experiments import lock_output

    board = _config(tmp_path, "board", BOARD.format(extra=""))
    out = tmp_path / "o"
    out.mkdir()
    held = lock_output(out, robust.prepare(board)[0].cfg)
    try:
        res = runner.invoke(app, ["robust", str(board), "-q", "--out", str(out)])
        assert res.exit_code == 2 and "another bench process" in res.stderr, res.output
        assert len([ln for ln in res.stderr.splitlines() if ln.strip()]) == 1
    finally:
        held.close()
    one = _config(tmp_path, "one", "\n[robustness]\ndraws = 1\nseed = 2\n"
                  "params = { J = 0.1 }\n")
    for order in ([board, one], [one, board]):  # the same study, given either way
        res = runner.invoke(app, ["robust", *map(str, order), "-q", "--draws", "1",
                                  "--jobs", "1", "--out", str(out)])
        assert res.exit_code == 0, res.output


def test_overwrite_with_fewer_perturbations_removes_the_others_but_no_users_file(tmp_path):
    """``--overwrite`` of a study by one with fewer perturbations: the one left out goes
    (its folders and envelope figure, bench's own files), but a file of the user's in its
    folder stays, and with it the folder."""
    board = _config(tmp_path, "board", BOARD.format(extra="mine = { delay = 1 }"))
    out = tmp_path / "o"
    args = ["-q", "--jobs", "1", "--draws", "1", "--out", str(out)]
    assert runner.invoke(app, ["robust", str(board), *args]).exit_code == 0
    assert (out / "late").is_dir() and (out / "envelope_late_none.png").is_file()
    (out / "mine" / "notes.txt").write_text("mine")
    fewer = _config(tmp_path, "fewer", BOARD.format(extra="").replace(
        "late = { delay = 1 }\n", ""))
    res = runner.invoke(app, ["robust", str(fewer), *args, "--overwrite"])
    assert res.exit_code == 0, res.output
    assert not (out / "late").exists() and not (out / "envelope_late_none.png").exists()
    assert (out / "mine" / "notes.txt").read_text() == "mine"
    assert not (out / "mine" / "runs").exists() and not (out / "mine" / "nominal").exists()
    assert not (out / "envelope_mine_none.png").exists()
    assert set(pd.read_csv(out / "robustness.csv").perturbation) == {"K_20"}


def test_overwrite_removes_a_bracketed_perturbation_too(tmp_path):
    """A config's experiment.name may hold brackets (a board key may not): --overwrite
    without it left its folder and envelope behind."""
    one, two = _config(tmp_path, "one[1]"), _config(tmp_path, "two")
    out = tmp_path / "o"
    args = ["-q", "--jobs", "1", "--draws", "1", "--out", str(out)]
    assert runner.invoke(app, ["robust", str(one), str(two), *args]).exit_code == 0
    assert (out / "one[1]").is_dir() and (out / "envelope_one[1]_none.png").is_file()
    assert runner.invoke(app, ["robust", str(two), *args, "--overwrite"]).exit_code == 0
    assert not (out / "one[1]").exists() and not (out / "envelope_one[1]_none.png").exists()
    assert (out / "two").is_dir()


def test_an_interrupt_says_how_many_runs_are_saved(tmp_path, monkeypatch):
    board = _config(tmp_path, "board", BOARD.format(extra=""))
    out = tmp_path / "o"

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr(robust, "run", interrupted)
    res = runner.invoke(app, ["robust", str(board), "-q", "--out", str(out)])
    assert res.exit_code == 130
    assert res.stderr.splitlines() == ["interrupted before any run was saved; the same "
                                       "command starts again"]
    monkeypatch.undo()
    assert runner.invoke(app, ["robust", str(board), "-q", "--jobs", "1", "--draws", "1",
                               "--out", str(out)]).exit_code == 0
    monkeypatch.setattr(robust, "run", interrupted)
    res = runner.invoke(app, ["robust", str(board), "-q", "--draws", "1", "--out", str(out),
                              "--resume"])
    # 2 perturbations x (1 draw + the nominal run) x 2 controllers
    assert res.exit_code == 130 and res.stderr.startswith("interrupted: 8 runs saved under")
