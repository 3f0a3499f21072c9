"""Figures that explain themselves: the input bounds in a colour no controller has, with a
legend entry; axis labels with the plant's units; a sweep's figures of each metric against
each swept key (lines, or a heat map for two keys), failed and diverged runs marked."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
from matplotlib.colors import to_rgba
from typer.testing import CliRunner

from bench import config as cfg_mod
from bench import plots
from bench.cli import app
from tests.conftest import CONFIGS

PAPER_FOUR = ("lqt_fl", "mpc_fl", "mpc_tsf", "sdre")


def _curves(plant, k: int, u0: float) -> plots.Curves:
    """A made-up run: outputs rising to 0.6, inputs decaying from ``u0`` (past the bounds)."""
    t = np.linspace(0.0, 20.0, 201)
    y = np.stack([0.6 * (1 - np.exp(-t / (k + 1)))] * plant.n_y, axis=1)
    u = np.stack([u0 * np.exp(-t / (k + 1))] * plant.n_u, axis=1)
    return plots.Curves(t, y, u)


def _level_figure(config: str, level: int = -1):
    cfg = cfg_mod.load(CONFIGS / config)
    plant = cfg.make_plant()
    bounds = cfg.levels[level]
    lim = max(abs(b) for b in (*bounds.u_min, *bounds.u_max) if math.isfinite(b))
    runs = [(c.label, _curves(plant, k, 2 * lim)) for k, c in enumerate(cfg.controllers)]
    names = {c.label: c.name for c in cfg.controllers}
    return cfg, plant, bounds, plots.draw_level(runs, plant, bounds, cfg.reference, "t", names)


@pytest.mark.parametrize("config", ["flexjoint_caseB.toml", "twolink_caseD.toml"])
def test_bounds_have_a_legend_entry_and_a_colour_no_controller_has(config):
    cfg, plant, bounds, fig = _level_figure(config)
    assert sorted(c.name for c in cfg.controllers) == sorted(PAPER_FOUR)
    input_axes = fig.axes[plant.n_y:]  # the second row: one input per output
    assert len(input_axes) == plant.n_y
    for j, ax in enumerate(input_axes):
        legend = ax.get_legend()
        assert legend is not None
        entries = {t.get_text(): h for t, h in zip(legend.get_texts(), legend.legend_handles)}
        assert "input bounds" in entries
        bound_lines = [ln for ln in ax.get_lines() if np.ptp(ln.get_ydata()) == 0
                       and ln.get_linestyle() != "-"]
        # the bound lines sit at this input's bounds (the truth: the config's level)
        got = sorted(float(ln.get_ydata()[0]) for ln in bound_lines)
        assert got == pytest.approx(sorted([bounds.u_min[j], bounds.u_max[j]]))
        controller_lines = [ln for ln in ax.get_lines() if ln.get_label() in
                            {c.label for c in cfg.controllers}]
        assert len(controller_lines) == 4
        ctrl_colours = {to_rgba(ln.get_color()) for ln in controller_lines}
        assert len(ctrl_colours) == 4  # four controllers, four colours
        bound_colours = {to_rgba(ln.get_color()) for ln in bound_lines}
        bound_colours.add(to_rgba(entries["input bounds"].get_color()))
        assert len(bound_colours) == 1
        assert not bound_colours & ctrl_colours  # SDRE's red hid the upper bound before


def test_a_controller_has_the_same_colour_in_every_figure():
    _, _, _, fig_b = _level_figure("flexjoint_caseB.toml")
    _, _, _, fig_d = _level_figure("twolink_caseD.toml")

    def colour_of(fig):
        return {ln.get_label(): to_rgba(ln.get_color()) for ln in fig.axes[0].get_lines()
                if ln.get_label() in PAPER_FOUR}

    assert colour_of(fig_b) == colour_of(fig_d)
    assert colour_of(fig_b)["sdre"] == to_rgba(plots.PALETTE["sdre"])
    # the order of the runs does not change a colour; a second of one name gets another
    assert plots.colours(["sdre", "lqt_fl"]) == [plots.PALETTE["sdre"], plots.PALETTE["lqt_fl"]]
    two = plots.colours(["nmpc", "nmpc"])
    assert two[0] == plots.PALETTE["nmpc"] and two[1] not in plots.PALETTE.values()
    assert to_rgba(plots.BOUND_STYLE["color"]) not in {to_rgba(c) for c in (
        *plots.PALETTE.values(), *plots.EXTRA)}


def test_axis_labels_carry_the_plants_units():
    _, _, _, fig = _level_figure("flexjoint_caseB.toml")
    assert [ax.get_ylabel() for ax in fig.axes] == ["q1 [rad]", "u [N m]"]
    assert fig.axes[1].get_xlabel() == "time [s]"
    _, _, _, fig = _level_figure("twolink_caseD.toml")
    assert [ax.get_ylabel() for ax in fig.axes] == ["theta1 [rad]", "theta2 [rad]",
                                                    "u1 [N m]", "u2 [N m]"]


def test_a_plant_without_units_gets_labels_without_one():
    plant = SimpleNamespace(name="bare", n_x=1, n_u=1, n_y=1, state_names=("s",),
                            input_names=("push",), output_names=("pos",))
    bounds = SimpleNamespace(u_min=(-1.0,), u_max=(1.0,))
    fig = plots.draw_level([("mine", _curves(plant, 0, 2.0))], plant, bounds, (0.6,), "t")
    assert [ax.get_ylabel() for ax in fig.axes] == ["pos", "push"]
    labels = [t.get_text() for t in fig.axes[1].get_legend().get_texts()]
    assert labels == ["mine", "input bounds"]


def _sweep_config(tmp_path: Path, plots_on: bool) -> Path:
    path = tmp_path / "sw.toml"
    path.write_text(f"""
[experiment]
name = "sw"
dt = 0.01
t_final = 0.5
engine = "python"
timeseries = false
plots = {str(plots_on).lower()}
output = "{(tmp_path / 'unused').as_posix()}"
[plant]
name = "flexjoint"
[reference]
y = 0.6
[[controller]]
name = "mpc_fl"
[[controller]]
name = "lqt_fl"
[constraints]
levels = ["none"]
[sweep]
grid = {{ "mpc_fl.p" = [0.3, 0.5], "mpc_fl.N" = [3, 4] }}
""")
    return path


def _run(*args):
    res = CliRunner().invoke(app, ["run", *map(str, args), "-q", "--jobs", "1"])
    assert res.exit_code == 0, res.output
    return res


def _figure_files(out: Path) -> set[str]:
    return {p.name for p in (out / "figures").glob("*.png")} if (out / "figures").is_dir() \
        else set()


def test_a_two_key_sweep_writes_lines_and_heat_maps(tmp_path):
    out = tmp_path / "o"
    _run(_sweep_config(tmp_path, True), "--out", out)
    want = {f"sweep_{m}{s}.png" for m, *_ in plots.SWEEP_METRICS for s in ("", "_heatmap")}
    assert _figure_files(out) == want
    for name in want:
        assert (out / "figures" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    meta = json.loads((out / "metrics.meta.json").read_text())
    assert {k: v for k, v in meta["figures"].items()} == {f"figures/{n}": "ok" for n in want}
    # the stamp lists them, so that --overwrite removes them as bench's own
    assert {f"figures/{n}" for n in want} <= set(json.loads((out / "sweep.json").read_text())
                                                ["files"])

    # their axes, drawn again from the metrics.csv the run wrote
    df = pd.read_csv(out / "metrics.csv")
    cfg = cfg_mod.load(_sweep_config(tmp_path, True))
    figs = dict(plots.sweep_figures(df.to_dict("records"), ["mpc_fl.p", "mpc_fl.N"],
                                    cfg.make_plant(), {"mpc_fl": "mpc_fl", "lqt_fl": "lqt_fl"}))
    assert set(figs) == {f"figures/{n}" for n in want}
    lines = figs["figures/sweep_rmse.png"].axes
    assert [ax.get_xlabel() for ax in lines] == ["mpc_fl.p", "mpc_fl.N"]
    assert {ax.get_ylabel() for ax in lines} == {"RMSE [rad]"}
    assert {ax.get_ylabel() for ax in figs["figures/sweep_rise_time_s.png"].axes} == \
        {"rise time [s]"}
    legend = [t.get_text() for t in lines[0].get_legend().get_texts()]
    assert legend[:2] == ["mpc_fl", "lqt_fl (does not depend on mpc_fl.p)"]
    # mpc_fl's line at p = 0.3 is the median over N of the csv's RMSE
    mpc = next(ln for ln in lines[0].get_lines() if ln.get_label() == "mpc_fl")
    d = df[(df.controller == "mpc_fl") & (df["mpc_fl.p"] == 0.3)]
    assert list(mpc.get_xdata()) == [0.3, 0.5]
    assert mpc.get_ydata()[0] == pytest.approx(d.rmse.median())
    heat = figs["figures/sweep_rmse_heatmap.png"].axes
    maps = [ax for ax in heat if ax.get_images()]
    assert [(ax.get_xlabel(), ax.get_ylabel()) for ax in maps] == [("mpc_fl.N", "mpc_fl.p")] * 2
    assert [t.get_text() for t in maps[0].get_xticklabels()] == ["3", "4"]
    bars = [ax.get_ylabel() for ax in heat if not ax.get_images()]
    assert bars == ["RMSE [rad]"] * 2  # the colour bars


def test_plots_false_draws_no_sweep_figure_unless_asked(tmp_path):
    out = tmp_path / "o"
    cfg = _sweep_config(tmp_path, False)
    _run(cfg, "--out", out)
    assert _figure_files(out) == set()
    _run(cfg, "--out", out, "--resume", "--plots")  # the saved runs, drawn
    assert "sweep_rmse_heatmap.png" in _figure_files(out)


def _rows(statuses: dict, keys=("a.p", "a.N")) -> list[dict]:
    rows = []
    for p in (0.3, 0.5):
        for n in (3, 4):
            st = statuses.get((p, n), "ok")
            good = not st.startswith(("failed", "diverged"))
            rows.append({"controller": "a", "constraint": "none", "output": "q1",
                         keys[0]: p, keys[1]: n, "status": st,
                         "rise_time_s": p * n if good else math.nan,
                         "settling_time_s": math.nan, "overshoot": 0.0,
                         "rmse": 1e9 if not good else 0.1 * p,  # a diverged run's RMSE
                         "compute_per_step_us": 10.0})
    return rows


def _plant():
    return SimpleNamespace(name="bare", n_y=1, n_u=1, output_names=("q1",),
                           input_names=("u",), output_units=("rad",), input_units=("N m",))


def test_failed_and_diverged_runs_are_marked_not_drawn_or_dropped():
    rows = _rows({(0.5, 4): "diverged: at t = 0.2 s", (0.3, 3): "failed: ValueError: x"})
    figs = dict(plots.sweep_figures(rows, ["a.p", "a.N"], _plant(), {"a": "mpc_fl"}, "t"))
    ax = figs["figures/sweep_rmse.png"].axes[0]  # RMSE against a.p, median over a.N
    line = next(ln for ln in ax.get_lines() if ln.get_label() == "a")
    assert list(line.get_ydata()) == pytest.approx([0.1 * 0.3, 0.1 * 0.5])  # not 1e9
    crosses = [ln for ln in ax.get_lines() if ln.get_marker() == "x"]
    assert [float(ln.get_xdata()[0]) for ln in crosses] == [0.3, 0.5]  # one at each p
    assert "1/2" in [t.get_text() for t in ax.texts]  # one of the two runs at each p
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any(t.startswith("failed or diverged") for t in legend)
    # settling time has no value anywhere: an o for every point, said in the legend
    ax = figs["figures/sweep_settling_time_s.png"].axes[0]
    assert len([ln for ln in ax.get_lines() if ln.get_marker() == "o"
                and ln.get_markerfacecolor() == "none"]) == 2
    heat = figs["figures/sweep_rmse_heatmap.png"].axes[0]
    cells = {t.get_text() for t in heat.texts}
    assert {"diverged", "failed"} <= cells
    assert "1e+09" not in cells


def test_one_key_or_three_keys_draw_lines_only():
    one = [r for r in _rows({}) if r["a.N"] == 3]
    for r in one:
        del r["a.N"]
    names = [n for n, f in plots.sweep_figures(one, ["a.p"], _plant())]
    assert names == [f"figures/sweep_{m}.png" for m, *_ in plots.SWEEP_METRICS]
    three = [r | {"plant.K": k} for r in _rows({}) for k in (50.0, 100.0)]
    figs = dict(plots.sweep_figures(three, ["a.p", "a.N", "plant.K"], _plant()))
    assert set(figs) == {f"figures/sweep_{m}.png" for m, *_ in plots.SWEEP_METRICS}
    fig = figs["figures/sweep_rmse.png"]
    assert [ax.get_xlabel() for ax in fig.axes] == ["a.p", "a.N", "plant.K"]
    assert "median over the other swept keys" in fig._suptitle.get_text()
