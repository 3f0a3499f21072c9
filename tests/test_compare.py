"""bench compare end to end: the committed results/paper/ is what the code produces now."""

import re

import numpy as np
import pandas as pd
import pytest

from bench import paper
from bench.experiments import status_word
from bench.studies import compare as cmp
from bench.studies import tables, timing
from tests.conftest import CONFIGS, ROOT

COMMITTED = ROOT / "results" / "paper"


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    written, results = cmp.compare(CONFIGS, out, jobs=2, reuse=False, beyond=False,
                                   python_timing=False)  # the timing is not compared
    return out, written, results


def _numbers(text):
    return [float(x) for x in re.findall(r"-?\d+\.\d+", text)]


@pytest.mark.parametrize("name", ["table3.csv", "table4.csv", "table6.csv", "table7.csv"])
def test_committed_tables_are_what_the_code_produces(study, name):
    out, _, _ = study
    new, old = pd.read_csv(out / name), pd.read_csv(COMMITTED / name)
    assert list(new.columns) == list(old.columns) and len(new) == len(old)
    for col in new.columns:
        if new[col].dtype.kind == "f":
            np.testing.assert_allclose(new[col], old[col], atol=2e-4, equal_nan=True,
                                       err_msg=col)
        else:
            assert new[col].fillna("").tolist() == old[col].fillna("").tolist(), col


@pytest.mark.parametrize("name", ["claims.md", "audit.md", "lqt_forms.md"])
def test_committed_reports_are_what_the_code_produces(study, name):
    out, _, _ = study
    new, old = (out / name).read_text(), (COMMITTED / name).read_text()
    assert re.sub(r"-?\d+\.\d+", "#", new) == re.sub(r"-?\d+\.\d+", "#", old)
    np.testing.assert_allclose(_numbers(new), _numbers(old), atol=2e-4)


def test_every_figure_is_written(study):
    out, written, _ = study
    for n in range(3, 9):
        assert (out / f"fig{n}.png").stat().st_size > 10_000
        assert (out / f"fig{n}_variant_g1.png").exists()
    for n in range(10, 14):
        assert (out / f"fig{n}.png").stat().st_size > 10_000
        assert (out / f"fig{n}_variant_textbook.png").exists()


def test_every_controller_keeps_u_within_the_bound_in_every_constrained_run(study):
    _, _, results = study
    checked = 0
    for res in results.values():
        for run in res.runs:
            b = run.spec.bounds
            # no QP failure, cap hit, inaccurate solve or fallback (Case B cannot track)
            assert status_word(run.status) in ("ok", "not tracking"), run.spec.slug
            if not b.active:
                continue
            tr = run.trajectory
            lo, hi = np.array(b.u_min), np.array(b.u_max)
            assert (tr.u_cmd >= lo - 1e-9).all() and (tr.u_cmd <= hi + 1e-9).all(), run.spec.slug
            if run.spec.controller.name in ("mpc_fl", "mpc_tsf"):
                # the MPCs meet the bounds by their QP, before any saturation or clipping
                assert (tr.u_raw >= lo - 1e-9).all() and (tr.u_raw <= hi + 1e-9).all()
            assert tr.qp_converged.all()
            checked += 1
    # joint: stated and variant, five levels, four controllers; arm: likewise, three levels
    assert checked == 2 * 5 * 4 + 2 * 3 * 4


def test_comparison_marks_na_cells():
    ours = pd.DataFrame([{"controller": c, "constraint": "±0.56", "output": "q1",
                          "rise_time_s": 1.0, "settling_time_s": float("nan"),
                          "overshoot": 0.1, "u_min": -0.56, "u_max": 0.56, "rmse": 0.2}
                         for c in tables.CONTROLLERS])
    t = tables.comparison_table(4, ours, None)
    t = t[t.constraint == "±0.56"]
    sdre = t[(t.controller == "sdre") & (t.metric == "rise_time_s")].iloc[0]
    assert sdre["paper"] == paper.NA and sdre["mark"] == "paper N/A, ours a value"
    fl = t[(t.controller == "mpc_fl") & (t.metric == "settling_time_s")].iloc[0]
    assert fl["mark"] == "ours N/A (does not exist)"
    both = t[(t.controller == "sdre") & (t.metric == "settling_time_s")].iloc[0]
    assert both["mark"] == "both N/A"
    ok = t[(t.controller == "mpc_fl") & (t.metric == "rmse")].iloc[0]
    assert ok["mark"] == "" and ok["diff"] == pytest.approx(0.2 - 0.1840)


def test_paper_values_are_complete_and_typos_noted():
    df = paper.load()
    assert set(df.table) == {3, 4, 6, 7}
    assert len(df[df.table == 6]) == 4 * 2 * 7 - 4 and len(df[df.table == 7]) == 3 * 4 * 2 * 4
    assert set(df[df.table == 7].constraint) == {"±6.1", "±6", "±1.5/±0.3"}
    assert len(df[df.table == 3]) == 4 * 7 and len(df[df.table == 4]) == 5 * 4 * 4
    t4 = df[df.table == 4]
    assert set(t4.constraint) == {"±4.5", "±1.9", "±1.8", "±0.59", "±0.56"}
    assert t4[t4.constraint == "±4.5"].note.str.contains("±4.3").all()
    assert t4[t4.constraint == "±0.56"].note.str.contains("±0.36").all()
    values = df.value[df.value != paper.NA].astype(float)
    assert np.isfinite(values).all()

    def cell(table, constraint, controller, output, metric):
        row = df[(df.table == table) & (df.constraint == constraint) & (df.controller == controller)
                 & (df.output == output) & (df.metric == metric)]
        return row.value.iloc[0]

    # spot checks against the paper's printed tables
    assert cell(3, "none", "mpc_fl", "q1", "settling_time_s") == "12.6885"
    assert cell(3, "none", "sdre", "q1", "u_min") == "-1.9091"
    assert cell(4, "±0.56", "mpc_fl", "q1", "rmse") == "0.1840"
    assert cell(4, "±1.8", "sdre", "q1", "settling_time_s") == paper.NA
    assert cell(6, "none", "mpc_tsf", "theta2", "rise_time_s") == "107.8150"
    assert cell(6, "none", "sdre", "theta1", "compute_time_s") == "167.4830"
    assert cell(7, "±6", "mpc_tsf", "theta1", "settling_time_s") == "156.7362"
    assert cell(7, "±1.5/±0.3", "lqt_fl", "theta2", "overshoot") == "0.9551"


def test_time_by_controller_accounts_for_every_run(study):
    _, _, results = study
    runs = [r for c in results.values() for r in c.runs or ()]
    spent = timing.time_by_controller(results)
    names = [c for c, _, _ in spent]
    assert sorted(names) == sorted({r.spec.controller.name for r in runs})
    assert "lqt_fl" in names and not any("[" in c for c in names)  # the forms fold in
    assert sum(n for _, n, _ in spent) == len(runs)
    assert np.isclose(sum(s for _, _, s in spent), sum(r.wall_s for r in runs))
    assert [s for _, _, s in spent] == sorted((s for _, _, s in spent), reverse=True)
