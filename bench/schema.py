"""Data dictionaries of the files ``bench run`` writes: every column's meaning, unit and type.

Beside ``metrics.csv`` goes ``metrics.schema.json``, and beside the ``timeseries/`` folder
``timeseries.schema.json``: each a Frictionless-style table schema, ``{"fields": [{"name",
"type", "unit", "description"}, ...]}``, listing every column of the file in order. Types are
Frictionless' ``string``, ``number``, ``integer`` and ``boolean``; an empty cell is a missing
value (NaN: a metric that does not exist), and ``inf``/``-inf`` an absent bound.

Units come from the plant's own metadata (``state_units``, ``input_units``,
``output_units``, :func:`bench.plants.base.units`); a plant without them (a user's own) gets
``""``, and the description says that the plant declares none. ``""`` is also the unit of
text, counts and shares (0 to 1). A column whose rows are of several signals (``overshoot``
of a two-output plant) has their common unit, or each one's (``"q1: rad; x: m"``) if they
differ. A sweep column's unit is the one its parameter's docstring gives in brackets
(``Tp : prediction horizon [s]``), else ``""``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from bench.plants.base import units
from bench.results import METRIC_COLUMNS, atomic_write

#: Frictionless type of each dtype of :data:`bench.results.METRIC_COLUMNS` and of a sweep.
TYPES = {"string": "string", "float64": "number", "int64": "integer", "Int64": "integer",
         "boolean": "boolean", "bool": "boolean"}

#: What each column of ``metrics.csv`` is, and what its unit is: ``""`` (none), a unit, or
#: ``"output"``/``"input"`` (that of the row's output, or of its paired input).
METRIC_FIELDS: dict[str, tuple[str, str]] = {
    "experiment": ("", "experiment.name of the config"),
    "plant": ("", "plant.name of the config"),
    "controller": ("", "the controller's label (its name, or controller.label)"),
    "qp": ("", "the QP back end the controller solves its QP with; empty for a controller "
               "that solves no QP (lqt_fl, sdre, nmpc: NMPC's NLP solver is its own "
               "`solver` setting)"),
    "constraint": ("input", "the constraint level as text: none, ±4.5, [-1, 2], or one per "
                            "input joined by /"),
    "output": ("", "the output this row measures (a row per run and output)"),
    "input": ("", "the input paired with this output (the i-th output's is the i-th input, "
                  "the last input for outputs beyond the inputs): the input of u_min, u_max, "
                  "u_bound_share, u_clip_share, u_lower and u_upper. An input beyond the "
                  "outputs has no row: its bounds are in the time series and in "
                  "metrics.meta.json (resolved.levels)"),
    "u_lower": ("input", "lower bound of the row's input at this constraint level (-inf: "
                         "none)"),
    "u_upper": ("input", "upper bound of the row's input at this constraint level (inf: "
                         "none)"),
    "fl_hold": ("", "what is held over a control interval: u (the input) or v (the new "
                    "input of feedback linearization, the law evaluated at every RK4 stage)"),
    "dt": ("s", "control interval (sampling period)"),
    "rise_time_s": ("s", "rise time, 10 % to 90 % of the step (metrics.rise_limits), "
                         "interpolated; empty if the output never reaches 90 %"),
    "settling_time_s": ("s", "time after which |y - r| stays within the settling band "
                             "(metrics.settling_band of |r - y0|) to the end; empty if never"),
    "overshoot": ("output", "maximum overshoot beyond the reference, max(0, max s (y - r)) "
                            "with s the step's sign, in the output's unit (not percent)"),
    "u_min": ("input", "least applied input over the run (within intervals too)"),
    "u_max": ("input", "greatest applied input over the run (within intervals too)"),
    "u_bound_share": ("", "share (0 to 1) of the input evaluations at which the applied "
                          "input sat on a bound"),
    "u_clip_share": ("", "share (0 to 1) of the input evaluations that the actuator clipped "
                         "(by more than 1e-9)"),
    "rmse": ("output", "root-mean-square tracking error over all samples, t = 0 included"),
    "y_final": ("output", "the output at the end of the run"),
    "qp_failures": ("", "samples where the QP back end failed (the previous input kept; "
                        "for nmpc, its NLP solver)"),
    "qp_max_iter_hits": ("", "samples where the QP back end stopped at its iteration cap"),
    "qp_inaccurate": ("", "samples where the QP solution missed the QP's KKT test (not "
                          "capped)"),
    "fallbacks": ("", "samples where the controller's own method failed and another "
                      "answered: SDRE's Newton-Kleinman solve, replaced by scipy's Riccati "
                      "solve; MPC-FL's QP with the bounds along the horizon, solved again "
                      "with the first sample's rows alone"),
    "diverged_at_s": ("s", "when the state left the envelope (experiment.state_limit); "
                           "empty: it did not"),
    "status": ("", "the run's (this output's) status; its first word is one of failed, "
                   "diverged, degraded, not tracking, ok, the details after the colon"),
    "run_key": ("", "hash of the run's resolved settings (bench.sweep.run_key): names its "
                    "files, the same in any sweep"),
    "timeseries": ("", "the run's time-series file, relative to this folder (empty: none "
                       "written); its columns in timeseries.schema.json"),
    "engine": ("", "what ran the loop: compiled, python or python-objects"),
    "compile_s": ("s", "time compiling the loop or loading it from the disk cache (empty on "
                       "the Python engine)"),
    "compute_time_s": ("s", "controller wall time summed over the run's samples"),
    "compute_per_step_us": ("µs", "median controller wall time per sample"),
    "compute_p90_us": ("µs", "90th percentile of the controller wall time per sample"),
}


def _joined(names, unit_of) -> str:
    """Return the one unit of some signals, or each one's, ``"q1: rad; x: m"``."""
    got = dict(zip(names, unit_of))
    if len(set(got.values())) <= 1:
        return next(iter(got.values()), "")
    return "; ".join(f"{n}: {u}" for n, u in got.items())


def paired_inputs(plant) -> list[int]:
    """Return, per output, the index of the input paired with it (as in the metric rows)."""
    return [min(i, plant.n_u - 1) for i in range(len(plant.output_names))]


def _signal_unit(plant, kind: str, names: list[str], unit_of: tuple[str, ...]
                 ) -> tuple[str, str]:
    """Return a column's unit and the note that the plant declares none (if it does not)."""
    unit = _joined(names, unit_of)
    if any(not u for u in unit_of):
        return unit, f" (plant {plant.name!r} declares no unit for its {kind}s: " \
                     f"{kind}_units)"
    return unit, ""


def metrics_fields(cfg, plant, columns) -> list[dict]:
    """Return the fields of a ``metrics.csv`` whose columns are ``columns`` (a frame's dtypes).

    ``columns`` maps each column name to its dtype, in file order; those beyond
    :data:`~bench.results.METRIC_COLUMNS` are the sweep's keys.
    """
    outs = list(plant.output_names)
    ins = [plant.input_names[j] for j in paired_inputs(plant)]
    in_units = units(plant, "input")
    kinds = {"output": _signal_unit(plant, "output", outs, units(plant, "output")),
             "input": _signal_unit(plant, "input", ins,
                                   tuple(in_units[j] for j in paired_inputs(plant)))}
    fields = []
    for name, dtype in columns.items():
        if name in METRIC_COLUMNS:  # every one has its entry (a test says so)
            unit, text = METRIC_FIELDS[name]
            note = ""
            if unit in kinds:
                unit, note = kinds[unit]
            fields.append(_field(name, TYPES.get(str(dtype), "string"), unit, text + note))
        else:
            unit, text = sweep_key_doc(cfg, name)
            fields.append(_field(name, TYPES.get(str(dtype), "string"), unit,
                                 f"sweep key {name}: {text}; this run's value at its sweep "
                                 "point (empty where the key does not apply: another "
                                 "controller's parameter)"))
    return fields


def timeseries_fields(plant) -> list[dict]:
    """Return the fields of every time-series file of a run on ``plant``, in file order.

    The columns of :func:`bench.results.write_timeseries`.
    """
    s_units, y_units, u_units = (units(plant, k) for k in ("state", "output", "input"))
    try:  # a symbolic plant without a linearization raises here (SDRE runs it all the same)
        degrees = getattr(plant, "relative_degrees", None)
    except Exception:  # noqa: BLE001 - no Brunovsky coordinates to name
        degrees = None
    end = " The last row (t_n, the end) repeats the last interval's value: held to t_n " \
          "(zero-order hold)."
    out = [_field("t", "number", "s", "time of the row: the sample times t_0 .. t_{n-1}, "
                  "then the end of the run t_n")]
    for s, u in zip(plant.state_names, s_units):
        out.append(_field(s, "number", u, f"state {s} at t"))
    for s, u in zip(plant.output_names, y_units):
        out.append(_field(f"y_{s}", "number", u, f"output {s} at t"))
        out.append(_field(f"r_{s}", "number", u, f"reference of output {s}"))
    for i, (s, u) in enumerate(zip(plant.input_names, u_units)):
        vu = ""
        if degrees is not None and i < len(degrees) and i < len(y_units) and y_units[i]:
            vu = f"{y_units[i]}/s^{degrees[i]}"  # v_i = y_i^(r_i)
        out += [
            _field(f"{s}_cmd", "number", u, f"input {s} that the controller returned at t "
                   "(before the actuator's clipping)." + end),
            _field(s, "number", u, f"input {s} applied at t (the command clipped to its "
                   "bounds); with fl_hold = v it varies within the interval, between "
                   f"{s}_law_min and {s}_law_max clipped." + end),
            _field(f"v_{s}", "number", vu, f"new input v of feedback linearization for "
                   f"{s} (v_i = y_i^(r_i)); empty in every row for a controller without one "
                   "(sdre, mpc_tsf, nmpc)." + end),
            _field(f"{s}_law_min", "number", u, f"least input {s} before clipping over the "
                   "interval from t (the command with fl_hold = u, the law at every RK4 "
                   "stage with fl_hold = v)." + end),
            _field(f"{s}_law_max", "number", u, f"greatest input {s} before clipping over "
                   "the interval from t." + end),
            _field(f"{s}_clip_share", "number", "", f"share (0 to 1) of the interval's "
                   f"evaluations of {s} that were clipped." + end),
            _field(f"{s}_lower", "number", u, f"lower bound of {s} (-inf: none)"),
            _field(f"{s}_upper", "number", u, f"upper bound of {s} (inf: none)"),
        ]
    out += [
        _field("controller_step", "integer", "", "1 where the controller computed an input "
               "at t, 0 on the last row (t_n: the run ends, no step)"),
        _field("compute_us", "number", "µs", "controller wall time of the step at t (0 on "
               "the last row)"),
        _field("qp_iterations", "integer", "", "QP iterations of the step at t (for nmpc "
               "its NLP solver's; 0 for lqt_fl and sdre, and on the last row)"),
    ]
    if any(not u for u in s_units + y_units + u_units):
        for f in out:
            if not f["unit"] and f["name"] not in ("controller_step", "qp_iterations") \
                    and not f["name"].endswith("_clip_share"):
                f["description"] += f" (plant {plant.name!r} declares no unit here: " \
                                    "state_units, input_units, output_units)"
    return out


def _field(name: str, type_: str, unit: str, description: str) -> dict:
    return {"name": name, "type": type_, "unit": unit, "description": description}


_ATTRIBUTE = re.compile(r"^    ([A-Za-z_][\w, ]*?) : (.*)$")


def param_doc(cls, name: str) -> tuple[str, str]:
    """Return a parameter's unit and description from its dataclass's docstring.

    The ``Attributes`` lines ``name : what it is [unit]`` (``m1, m2 : link masses [kg]``)
    of the class and its bases; the unit is the first bracket outside double backquotes.
    ``("", "")`` if none says.
    """
    for klass in getattr(cls, "__mro__", (cls,)):
        lines = (klass.__doc__ or "").splitlines()
        for j, line in enumerate(lines):
            m = _ATTRIBUTE.match(line)
            if not m or name not in [n.strip() for n in m.group(1).split(",")]:
                continue
            text = m.group(2)
            for more in lines[j + 1:]:
                if not more.startswith("        "):
                    break
                text += " " + more.strip()
            bare = re.sub(r"``[^`]*``", "", text)
            unit = re.search(r"\[([^\]]+)\]", bare)
            return (unit.group(1) if unit else ""), text.replace("``", "")
    return "", ""


def sweep_key_doc(cfg, key: str) -> tuple[str, str]:
    """Return a sweep key's unit and what it sets (``mpc_fl.Tp``: ``s``, the horizon)."""
    from bench import registry

    if key == "draw":
        return "", "index of the robustness draw (bench.sampling): with the seed, all it depends on"
    if key == "seed":
        return "", "seed of the robustness draws (robustness.seed)"
    head, _, param = key.rpartition(".")
    if head in ("plant", "model"):
        what = "plant parameter" if head == "plant" else "parameter of the controllers' model"
        cls, what = getattr(registry.find("plant", cfg.plant), "Params", None), \
            f"{what} {param}"
    else:
        name = next((c.name for c in cfg.controllers if c.label == head), None)
        cls = getattr(registry.find("controller", name), "Params", None) if name else None
        what = f"parameter {param} of controller {head}"
    unit, text = param_doc(cls, param) if cls is not None else ("", "")
    return unit, f"{what}" + (f" ({text})" if text else "")


def table_schema(fields: list[dict], path: str, description: str,
                 key: list[str] | None = None) -> dict:
    """Return a Frictionless table schema of a CSV file."""
    schema = {"path": path, "description": description, "fields": fields,
              "missingValues": [""]}
    if key:
        schema["primaryKey"] = key
    return schema


def write_metrics_schema(path: Path, cfg, plant, frame) -> None:
    """Write ``metrics.schema.json``: every column of the ``metrics.csv`` ``frame``."""
    fields = metrics_fields(cfg, plant, {c: str(t) for c, t in frame.dtypes.items()})
    schema = table_schema(fields, "metrics.csv", "One row per (run, output) of "
                          f"{cfg.name!r} on plant {cfg.plant!r}: the tracking metrics of the "
                          "output, those of its paired input, and the run's counts and "
                          "timings. Empty cells are missing values (a metric that does not "
                          "exist); inf and -inf are absent bounds.", ["run_key", "output"])
    _write(path, schema)


def write_timeseries_schema(path: Path, cfg, plant) -> None:
    """Write ``timeseries.schema.json``: every column of each file under ``timeseries/``."""
    schema = table_schema(timeseries_fields(plant), "timeseries/*.csv", "One file per run "
                          f"of {cfg.name!r} on plant {cfg.plant!r}, a row per sample time "
                          "and one for the end t_n. Row k < n is the sample at t_k and the "
                          "control interval after it. Empty cells are missing values; inf "
                          "and -inf are absent bounds.", ["t"])
    _write(path, schema)


def _write(path: Path, schema: dict) -> None:
    text = json.dumps(schema, indent=2, ensure_ascii=False) + "\n"
    atomic_write(path, lambda p: p.write_text(text, encoding="utf-8"))
