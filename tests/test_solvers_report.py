"""`bench solvers`' report, conclusions and figure, and OSQP's renamed settings (issue 14)."""

from __future__ import annotations

import dataclasses
import math
import re
import warnings
from importlib import metadata

import numpy as np
import pandas as pd
import pytest

from bench import config as cfg_mod
from bench import plots
from bench.qp import check_options, installed, setup
from bench.qp.qpsolvers_backend import osqp_settings
from bench.studies import solvers
from tests.conftest import CONFIGS, active_set_reference, random_qp

SCI = re.compile(r"^-?\d\.\de[+-]\d\d$")
INT = re.compile(r"^\d+$")


def _sgm(t, shift=10e-6):
    """qpbenchmark's shifted geometric mean, written out here."""
    t = np.asarray(t, float)
    return math.exp(np.mean(np.log(t + shift))) - shift


# --- a real report ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """``bench solvers``' writer on 1 s of Case B's tightest level and the binding arm."""
    cfgs = []
    for name in ("flexjoint_caseB", "twolink_binding"):
        c = cfg_mod.load(CONFIGS / f"{name}.toml")
        cfgs.append(dataclasses.replace(c, t_final=1.0, levels=c.levels[-1:]))
    out = tmp_path_factory.mktemp("solvers")
    written = solvers.run(cfgs, out, jobs=1, per_run=6, groups=("1e-6",))
    raw = pd.read_csv(written["solves"])
    return out, raw, written["report"].read_text()


def _tables(text: str) -> dict[str, pd.DataFrame]:
    """Return the report's per-family tables, cells as printed (strings)."""
    out = {}
    for sec in re.split(r"^## ", text, flags=re.M)[1:]:
        fam, *body = sec.splitlines()
        rows = [ln for ln in body if ln.startswith("|")]
        if len(rows) < 3:
            continue
        cols = [c.strip() for c in rows[0].strip("|").split("|")]
        data = [[c.strip() for c in r.strip("|").split("|")] for r in rows[2:]]
        out[fam.strip()] = pd.DataFrame(data, columns=cols)
    return out


def test_report_prints_counts_as_integers_and_errors_in_scientific_notation(report):
    _, raw, text = report
    tables = _tables(text)
    assert set(tables) == set(raw.family)
    for fam, t in tables.items():
        for row in t.itertuples(index=False):
            d = raw[(raw.family == fam) & (raw.method == row.method) & (raw.group == row.group)]
            assert INT.match(row.instances) and int(row.instances) == len(d)
            assert INT.match(row.failed) and int(row.failed) == int((~d.success).sum())
            assert INT.match(row.skipped) and int(row.skipped) == int(
                (d.status == "skipped").sum())
            err = d.error.replace(np.inf, np.nan).max()
            if math.isnan(err):
                assert row.max_error == "n/a"
            else:
                assert SCI.match(row.max_error), row.max_error
                assert float(row.max_error) == pytest.approx(err, rel=0.06, abs=1e-300)
            its = d.iterations[d.iterations >= 0]
            assert row.p90_iterations == ("n/a" if its.empty else row.p90_iterations)
            assert row.p90_iterations == "n/a" or INT.match(row.p90_iterations)
            assert (row.cap_hits == "n/a") == (not row.method.startswith("hildreth"))
    errors = [float(e) for t in tables.values() for e in t.max_error if e != "n/a"]
    # the exact active-set methods' 1e-14 and the closed form's 1e-2 are both visible
    assert min(errors) < 1e-10 and max(errors) > 1e-4
    assert "-1.000" not in text


def test_report_explains_every_column_and_placeholder(report):
    _, _, text = report
    legend = text.split("## Columns", 1)[1].split("\n## ", 1)[0]
    for fam, t in _tables(text).items():
        for col in t.columns:
            assert f"* `{col}`:" in legend, col
            if (t[col] == "n/a").any():
                line = next(ln for ln in legend.splitlines() if ln.startswith(f"* `{col}`:"))
                assert "n/a:" in line, col


def test_conclusions_are_the_fastest_accurate_method_in_the_table(report):
    _, raw, text = report
    lines = [ln for ln in text.splitlines() if ln.startswith("* **")]
    assert {re.match(r"\* \*\*(\w+)\*\*", ln).group(1) for ln in lines} == set(raw.family)
    for ln in lines:
        fam = re.match(r"\* \*\*(\w+)\*\*", ln).group(1)
        d = raw[(raw.family == fam) & (raw.group == "1e-6") & (raw.api != "floor")]
        sgm = {}
        for m, dm in d.groupby("method"):
            if dm.success.all() and dm.error.max() <= 1e-6:
                sgm[m] = _sgm(dm.solve_s)
        ranked = sorted(sgm, key=sgm.get)
        assert ranked, fam  # DAQP and quadprog are exact on every family
        chosen = re.search(r"choose `([^`]+)`", ln).group(1)
        assert chosen == ranked[0], (fam, ln)
        if len(ranked) > 1:
            nxt = re.search(r"faster than the next, `([^`]+)`", ln).group(1)
            assert nxt == ranked[1]
            ratio = float(re.search(r"([\d.]+)x faster", ln).group(1))
            assert ratio == pytest.approx(sgm[ranked[1]] / sgm[ranked[0]], abs=0.006)
        assert f"{len(sgm)} of {d.method.nunique()} back ends" in ln


def test_figure_times_are_the_successful_solves_only(report):
    _, raw, _ = report
    fig = plots.solvers_figure(solvers.summarize(raw), "1e-6")
    try:
        fams = sorted(raw.family.unique())
        for (at, af), fam in zip(np.asarray(fig.axes).reshape(-1, 2), fams):
            labels = [t.get_text() for t in at.get_yticklabels()]
            bars = {round(p.get_y() + p.get_height() / 2): p.get_width()
                    for p in at.containers[0].patches}
            fails = [p.get_width() for p in af.containers[0].patches]
            for k, label in enumerate(labels):
                m, g = re.match(r"(.*) \[(.*)\]$", label).groups()
                d = raw[(raw.family == fam) & (raw.method == m) & (raw.group == g)]
                ok = d[d.success]
                if ok.empty:
                    assert k not in bars
                else:
                    assert bars[k] == pytest.approx(_sgm(ok.solve_s) * 1e6, rel=1e-9)
                assert fails[k] == int((~d.success).sum())
    finally:
        plots.plt.close(fig)


def test_figure_charges_failures_nothing_on_the_time_axis():
    # A fails twice at 1 s, B fails every time: A's bar is its successes' 10 µs alone
    rows = []
    for m, times, ok in (("A", [1e-5, 1e-5, 1e-5, 1.0, 1.0], [1, 1, 1, 0, 0]),
                         ("B", [2e-5] * 5, [0] * 5)):
        for t, s in zip(times, ok):
            rows.append({"method": m, "group": "1e-6", "api": "native", "family": "f",
                         "run": "r", "n": 2, "m": 1, "n_active": 1, "solve_s": t,
                         "setup_s": 1e-6, "success": bool(s), "converged": bool(s),
                         "error": 1e-12 if s else 1.0, "iterations": 3, "cap_hit": False,
                         "status": "solved" if s else "max_iter"})
    fig = plots.solvers_figure(solvers.summarize(pd.DataFrame(rows)), "1e-6")
    try:
        at, af = fig.axes
        assert [t.get_text() for t in at.get_yticklabels()] == ["A [1e-6]", "B [1e-6]"]
        assert [p.get_width() for p in at.containers[0].patches] == pytest.approx([10.0])
        assert max(at.get_xlim()) < 1e5  # no 1 s failure, no 10 ms charge on the axis
        assert [p.get_width() for p in af.containers[0].patches] == [2, 5]
        assert "no successful solve" in [t.get_text() for t in at.texts]
    finally:
        plots.plt.close(fig)


def _summary_row(method, sgm, failed=0, err=1e-12, api="native", group="1e-6"):
    return {"method": method, "group": group, "api": api, "family": "f", "instances": 10,
            "failed": failed, "skipped": 0, "median_us": sgm, "sgm_us": sgm,
            "success_rate": 1 - failed / 10, "max_error": err}


def test_conclusion_skips_fast_methods_that_fail_or_are_inaccurate():
    s = pd.DataFrame([_summary_row("floor", 1.0, failed=3, api="floor", group="-"),
                      _summary_row("fails once", 2.0, failed=1),
                      _summary_row("inaccurate", 3.0, err=2e-6),
                      _summary_row("exact", 8.0), _summary_row("slower", 20.0),
                      _summary_row("coarse", 0.5, group="1e-3")])
    (c,) = solvers.conclusions(s)
    assert (c.method, c.next_method, c.qualified, c.compared) == ("exact", "slower", 2, 4)
    assert c.ratio == pytest.approx(2.5)
    assert "choose `exact`" in c.text() and "2.50x faster" in c.text()
    assert "8.00x the closed-form floor" in c.text() and "tie" not in c.text()
    (tie,) = solvers.conclusions(pd.concat([s, pd.DataFrame([_summary_row("close", 8.4)])]))
    assert (tie.method, tie.next_method) == ("exact", "close") and "a tie" in tie.text()
    (none,) = solvers.conclusions(s[s.method.isin(["floor", "fails once", "inaccurate"])])
    assert none.method is None and "no back end" in none.text()
    assert "`inaccurate`" in none.text()  # the highest success rate, 1.000


# --- OSQP's renamed settings --------------------------------------------------------------
needs_osqp = pytest.mark.skipif("osqp" not in installed(), reason="OSQP not installed")


@needs_osqp
def test_osqp_settings_use_the_installed_versions_names():
    new = int(metadata.version("osqp").split(".")[0]) >= 1
    want = "polishing" if new else "polish"
    for given in ("polish", "polishing"):
        assert osqp_settings({given: True, "eps_abs": 1e-3}) == {want: True, "eps_abs": 1e-3}
    assert osqp_settings({"polish": True, "polishing": True}) == {want: True}
    with pytest.raises(ValueError, match="one setting"):
        osqp_settings({"polish": True, "polishing": False})


@needs_osqp
@pytest.mark.parametrize("name", ["polish", "polishing"])
def test_osqp_polishing_is_applied_without_a_deprecation_warning(name):
    rng = np.random.default_rng(7)
    for _ in range(3):
        P, q, G, h = random_qp(rng, 5, 4, "all")
        x_ref, _ = active_set_reference(P, q, G, h)
        R = np.linalg.cholesky(P).T
        loose = {"eps_abs": 1e-3, "eps_rel": 0.0}
        with warnings.catch_warnings():
            warnings.simplefilter("error", DeprecationWarning)
            plain = setup("osqp", P, G, R, **loose).solve(q, h)
            polished = setup("osqp", P, G, R, **loose, **{name: True}).solve(q, h)
            native = solvers.NativeOSQP(P, G, R, True, loose | {name: True}).solve(q, h)
        assert polished.status == "solved" and native.converged
        # polishing on the active set is what makes the answer exact: it was not dropped
        assert np.abs(plain.x - x_ref).max() > 1e-10
        assert np.abs(polished.x - x_ref).max() < 1e-12
        assert np.abs(native.x - x_ref).max() < 1e-12


@needs_osqp
def test_native_osqp_warns_nothing():
    P, q, G, h = random_qp(np.random.default_rng(1), 4, 3, "some")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ws = solvers.NativeOSQP(P, G, np.linalg.cholesky(P).T, True,
                                {"eps_abs": 1e-6, "polish": True})
        ws.solve(q, h)
    assert [str(w.message) for w in caught] == []


@needs_osqp
def test_osqp_options_from_a_config_are_kept_or_refused(tmp_path):
    text = (CONFIGS / "flexjoint_caseB.toml").read_text()
    for opts, ok in (("{ polish = true, eps_abs = 1e-9 }", True),
                     ("{ polishing = true }", True), ("{ polishh = true }", False)):
        path = tmp_path / "c.toml"
        path.write_text(re.sub(r"(?ms)^\[qp\].*?(?=^\[)", f'[qp]\nbackend = "osqp"\n'
                               f"options = {opts}\n\n", text, count=1))
        if ok:
            cfg = cfg_mod.load(path, qp_override="osqp")
            cc = next(c for c in cfg.controllers if c.name == "mpc_fl")
            assert cc.qp == "osqp" and set(cc.qp_options) == set(
                re.findall(r"(\w+) =", opts))
        else:
            with pytest.raises(cfg_mod.ConfigError, match="polishh"):
                cfg_mod.load(path, qp_override="osqp")
    with pytest.raises(ValueError, match="polishh"):
        check_options("osqp", {"polishh": True})
