"""Experiment configuration: TOML in, typed and frozen objects out.

All checking happens here, once. The file is read with :mod:`tomllib`, checked
by pydantic models that forbid unknown keys, and turned into an
:class:`ExperimentConfig`; any problem becomes a :class:`~bench.errors.ConfigError`
whose one-line message names the file, the key path and what was expected
(with a "did you mean" for a mistyped key or name). Nothing downstream sees a
raw dict.

Plant and controller parameters are the fields of each plant's and controller's
parameter dataclass (``FlexJointParams``, ``MpcFlParams``); their types are
checked here and their ranges by the dataclasses themselves.
"""

from __future__ import annotations

import difflib
import functools
import math
import os
import tomllib
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model

from bench import registry, sampling
from bench.controllers import InputBounds
from bench.errors import ConfigError, quiet_checks
from bench.plants.base import lacking
from bench.qp import QP_BACKENDS, backend_options, check_options
from bench.simulate import STATE_LIMIT, intervals

_STRICT = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)
#: Names and labels become parts of file names: letters, digits and ``_ . - [ ]`` only.
_SAFE_NAME = r"^[A-Za-z0-9_\[\]][A-Za-z0-9_.\-\[\]]*$"  # not "..", nor hidden
#: Largest RK4 sub-step unless the config says otherwise [s].
DEFAULT_MAX_STEP = 0.0025
#: Largest config file read [bytes]: the shipped ones are a few kB; more is not a config.
MAX_CONFIG_BYTES = 1 << 20


class _Section(BaseModel):
    model_config = _STRICT


class ExperimentSection(_Section):
    """``[experiment]``: what to call the experiment, how to sample it, where to write."""

    name: str = Field(pattern=_SAFE_NAME)
    dt: float = Field(gt=0)
    t_final: float = Field(gt=0)
    output: str | None = None
    max_step: float | None = Field(default=None, gt=0)
    clip_step: float | None = Field(default=None, gt=0)
    switch_step: float | None = Field(default=None, gt=0)
    state_limit: float = Field(default=STATE_LIMIT, gt=0)
    fl_hold: Literal["u", "v"] = "v"
    engine: Literal["auto", "compiled", "python"] = "auto"
    timeseries: bool = True
    plots: bool = True


class PlantSection(_Section):
    """``[plant]``: which plant, its parameters and initial state."""

    name: str
    params: dict[str, Any] = Field(default_factory=dict)
    x0: list[float] | None = None


class ModelSection(_Section):
    """``[model]``: the plant the controllers are built on, where it is not the truth.

    ``params`` overrides parameters of ``[plant].params`` (the same names); the plant
    integrated is still the one of ``[plant]``.
    """

    params: dict[str, Any] = Field(default_factory=dict)


class ReferenceSection(_Section):
    """``[reference]``: the constant output set point."""

    y: float | list[float]


class QPSection(_Section):
    """``[qp]``: the default QP back end and its options."""

    backend: str = "hildreth"
    options: dict[str, Any] = Field(default_factory=dict)


class ControllerSection(BaseModel):
    """``[[controller]]``: a controller name, its QP back end and its own parameters."""

    model_config = ConfigDict(extra="allow", strict=True, frozen=True, allow_inf_nan=False)
    name: str
    label: str | None = Field(default=None, pattern=_SAFE_NAME)
    qp: str | None = None
    qp_options: dict[str, Any] | None = None


Level = Literal["none"] | float | list[float] | dict[str, list[float]]


class ConstraintsSection(_Section):
    """``[constraints]``: the input-constraint sweep."""

    levels: list[Level] = Field(default_factory=lambda: ["none"], min_length=1)


class MetricsSection(_Section):
    """``[metrics]``: the metric definitions that are choices."""

    settling_band: float = Field(default=0.02, gt=0, lt=1)
    rise_limits: list[float] = Field(default_factory=lambda: [0.1, 0.9])


class RawConfig(_Section):
    """The whole file."""

    experiment: ExperimentSection
    plant: PlantSection
    model: ModelSection | None = None
    reference: ReferenceSection
    controller: list[ControllerSection] = Field(min_length=1)
    constraints: ConstraintsSection = Field(default_factory=ConstraintsSection)
    qp: QPSection = Field(default_factory=QPSection)
    metrics: MetricsSection = Field(default_factory=MetricsSection)
    sweep: dict[str, Any] | None = None
    robustness: dict[str, Any] | None = None


@dataclass(frozen=True)
class ControllerConfig:
    """A resolved controller entry."""

    name: str
    label: str
    params: Any
    qp: str
    qp_options: dict


@dataclass(frozen=True)
class ExperimentConfig:
    """A resolved, validated experiment."""

    source: Path
    name: str
    dt: float
    t_final: float
    max_step: float
    fl_hold: str
    output: Path
    timeseries: bool
    plots: bool
    plant: str
    plant_params: Any
    x0: tuple[float, ...] | None
    reference: tuple[float, ...]
    controllers: tuple[ControllerConfig, ...]
    levels: tuple[InputBounds, ...]
    settling_band: float
    rise_limits: tuple[float, float]
    raw: dict
    #: Largest RK4 sub-step in an interval where the linearizing law reaches a bound.
    clip_step: float | None = None
    #: Largest RK4 sub-step in an interval where the law moves onto or off a bound.
    switch_step: float | None = None
    #: A run whose state has an entry beyond this magnitude stops as diverged.
    state_limit: float = STATE_LIMIT
    #: ``"auto"``, ``"compiled"`` or ``"python"``: which engine runs the loop
    #: (:mod:`bench.engine`).
    engine: str = "auto"
    #: The sweep points (see :mod:`bench.sweep`): ``(point, config)`` pairs, each point a
    #: tuple of ``(key, value)``; empty without a ``[sweep]`` section.
    points: tuple = ()
    #: Per point, where it is in the file and which resolved keys it set (for messages).
    point_keys: tuple = ()
    #: The parameters of the model the controllers are built on: the plant's, with the
    #: overrides of ``[model].params`` (the plant's own without a ``[model]`` table).
    model_params: Any = None
    #: A robustness draw (:mod:`bench.sampling`): ``{"seed": seed, "index": d}``; empty
    #: for any other config.
    draw: dict = field(default_factory=dict)
    #: A robustness draw's measurement noise, input delay and disturbance as checked
    #: (:mod:`bench.perturb`, :func:`bench.sampling.checked`); empty for none.
    perturb: dict = field(default_factory=dict)
    #: Why every run of this config fails without running: a drawn plant parameter that is
    #: not physical (a normal draw of a spring constant <= 0); empty for any other config.
    refused: str = ""
    #: What the check found that is allowed but worth saying, one line each (``bench``
    #: prints them on stderr): options that ``--qp`` dropped, a bound that cannot hold the
    #: reference at rest.
    warnings: tuple[str, ...] = ()

    def __post_init__(self):
        if self.model_params is None:
            object.__setattr__(self, "model_params", self.plant_params)
        if self.clip_step is None:
            object.__setattr__(self, "clip_step", self.max_step)
        if self.switch_step is None:
            object.__setattr__(self, "switch_step", self.clip_step)

    def make_plant(self):
        """Return a fresh plant object."""
        return registry.get("plant", self.plant)(self.plant_params, self.x0)

    @property
    def has_model(self) -> bool:
        """Whether the controllers' model differs from the plant integrated (the truth)."""
        return self.model_params != self.plant_params

    def make_model(self):
        """Return a fresh plant object with the model's parameters, what controllers see."""
        return registry.get("plant", self.plant)(self.model_params, self.x0)

    def resolved(self) -> dict:
        """Return every setting as used, defaults filled in, for the metadata file."""
        from dataclasses import asdict

        return {
            "name": self.name, "dt": self.dt, "t_final": self.t_final,
            "max_step": self.max_step, "clip_step": self.clip_step,
            "switch_step": self.switch_step, "fl_hold": self.fl_hold,
            "engine": self.engine, "state_limit": self.state_limit, "output": str(self.output),
            "plant": {"name": self.plant, "params": asdict(self.plant_params),
                      "x0": list(self.make_plant().initial_state())},
            "model": {"params": asdict(self.model_params)},
            "reference": list(self.reference),
            "controllers": [{"name": c.name, "label": c.label, "qp": c.qp,
                             "qp_options": c.qp_options, "params": asdict(c.params)}
                            for c in self.controllers],
            "levels": [{"label": b.label, "u_min": list(b.u_min), "u_max": list(b.u_max)}
                       for b in self.levels],
            "settling_band": self.settling_band, "rise_limits": list(self.rise_limits),
            **({"draw": dict(self.draw)} if self.draw else {}),
            **({"perturb": dict(self.perturb)} if self.perturb else {}),
            **({"refused": self.refused} if self.refused else {}),
        }


# --- reading -------------------------------------------------------------------------------
@quiet_checks
def load(path: str | Path, qp_override: str | None = None,
         progress: Callable[[int, int], None] | None = None,
         budget: Callable[[ExperimentConfig], None] | None = None,
         engine: str | None = None) -> ExperimentConfig:
    """Read, check and resolve a config file.

    ``qp_override`` (``bench run --qp NAME``) replaces every controller's QP back end; the
    QP options of the config (``qp.options``, each ``controller[i].qp_options``) written for
    the new back end are kept and the others dropped, each drop said in
    :attr:`ExperimentConfig.warnings`. ``progress(done, total)`` is called as each sweep
    point is resolved. ``budget(cfg)`` is called with the config resolved without its sweep
    points (its ``raw`` holds the ``[sweep]`` section), before any point is: ``bench run``
    passes one that estimates the work (:func:`bench.workload.estimate`) and refuses it past
    the ceiling. ``engine`` (``--engine``) replaces ``experiment.engine``.

    Raises
    ------
    ConfigError
        On any problem, with a one-line message.
    """
    path = Path(path)
    return load_data(read(path), path, qp_override, progress, budget, engine)


def read(path: Path) -> dict:
    """Return a config file's TOML document, unchecked (see :func:`load`).

    Raises
    ------
    ConfigError
        On a file that is missing, too large, not UTF-8, not TOML or nested too deep.
    """
    path = Path(path)
    try:
        data = tomllib.loads(_read_capped(path).decode("utf-8-sig"))  # a BOM is no error
    except RecursionError:
        raise ConfigError(path, "", f"TOML nested at most {MAX_DEPTH} levels deep",
                          show_got=False) from None
    except FileNotFoundError:
        raise ConfigError(path, "", "an existing config file", show_got=False) from None
    except IsADirectoryError:
        raise ConfigError(path, "", "a TOML file, not a folder", show_got=False) from None
    except UnicodeDecodeError as exc:
        raise ConfigError(path, "", f"UTF-8 text ({exc.reason} at byte {exc.start})",
                          show_got=False) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "", f"valid TOML ({exc})", show_got=False) from None
    except OSError as exc:
        raise ConfigError(path, "", f"a readable file ({exc.strerror})", show_got=False) from None
    if _depth(data) > MAX_DEPTH:  # deep enough to exhaust the checks' recursion
        raise ConfigError(path, "", f"TOML nested at most {MAX_DEPTH} levels deep",
                          show_got=False)
    return data


@quiet_checks
def load_data(data: dict, path: Path, qp_override: str | None = None,
              progress: Callable[[int, int], None] | None = None,
              budget: Callable[[ExperimentConfig], None] | None = None,
              engine: str | None = None) -> ExperimentConfig:
    """:func:`load` of a TOML document already read from ``path`` (:func:`read`)."""
    path = Path(path)
    notes: list[str] = []
    if qp_override is not None:
        data, notes = _override_qp(data, qp_override, path)
    if engine is not None:
        if isinstance(data.get("experiment"), dict):
            data = dict(data, experiment=dict(data["experiment"], engine=engine))
    if "sweep" not in data and "robustness" not in data:
        cfg = resolve(data, path)
        if budget is not None:
            budget(cfg)
    else:
        cfg = _resolve_sweep(data, path, progress, budget)
    if notes:
        from dataclasses import replace

        cfg = replace(cfg, warnings=tuple(notes) + cfg.warnings)
    return cfg


def _override_qp(data: dict, name: str, path: Path) -> tuple[dict, list[str]]:
    """Return the document with every QP back end replaced by ``name``, and what that did.

    Options written for back end ``name`` are kept, the others dropped (see :func:`_kept`).
    A key that is wrong in itself (not a table, an unknown back end) is left for
    :func:`resolve` to report.
    """
    _lookup(QP_BACKENDS, name, path, "--qp", "QP back end")
    notes: list[str] = []
    data = dict(data)
    qp = data.get("qp", {})
    if not isinstance(qp, dict) or not isinstance(data.get("controller", []), list):
        return data, notes  # not tables: resolve says so
    default = qp.get("backend", "hildreth")
    shared = qp.get("options", {})
    if isinstance(shared, dict):
        shared = _kept(shared, default, name, path, "qp.options", notes)
    # the shared options go to the controllers that used the default back end, as before
    data["qp"] = {**qp, "backend": name, "options": {}}
    ctrls = []
    for i, c in enumerate(data.get("controller", [])):
        if isinstance(c, dict):
            c = dict(c)
            own = c.pop("qp", None)
            opts = dict(shared) if own in (None, default) and isinstance(shared, dict) else {}
            mine = c.get("qp_options", {})
            if isinstance(mine, dict):
                opts.update(_kept(mine, own or default, name, path,
                                  f"controller[{i}].qp_options", notes))
                c["qp_options"] = opts
            if not isinstance(shared, dict):
                data["qp"]["options"] = shared  # resolve says what is wrong with it
        ctrls.append(c)
    data["controller"] = ctrls
    return data, notes


def _kept(options: dict, was: str, name: str, path: Path, key: str, notes: list) -> dict:
    """Return the ``options`` (written for back end ``was``) that back end ``name`` keeps.

    A back end's options are its own settings: kept when ``--qp`` names the back end they
    were written for, dropped otherwise, even where another back end has a setting of the
    same name (Hildreth's ``max_iter`` counts sweeps, OSQP's ADMM iterations; carried over,
    38 would starve OSQP, whose own default is 4000). What is dropped goes to ``notes``.
    """
    if not options or was == name:
        return options  # its own options: checked, as ever, by resolve
    notes.append(f"{path}: {key}: --qp {name} drops {', '.join(map(str, options))} "
                 f"(written for {was}; {name} runs with its own defaults)")
    return {}


#: How deep tables and lists may nest in a config (the deepest real key is 4 levels down).
MAX_DEPTH = 32


def _depth(data) -> int:
    """Return how deep tables and lists nest in ``data``, without recursion."""
    deepest, todo = 0, [(data, 0)]
    while todo:
        d, level = todo.pop()
        deepest = max(deepest, level)
        if deepest > MAX_DEPTH:
            break
        if isinstance(d, dict):
            todo += [(v, level + 1) for v in d.values()]
        elif isinstance(d, list):
            todo += [(v, level + 1) for v in d]
    return deepest


def _read_capped(path: Path) -> bytes:
    """Return the bytes of ``path``, refusing more than :data:`MAX_CONFIG_BYTES` of them.

    At most one byte beyond the cap is read, so that a stream that never ends
    (``/dev/zero``) is refused as soon as it is known to be too long.
    """
    import stat

    try:
        mode = path.stat().st_mode
    except OSError:
        mode = 0  # open says what is wrong
    if stat.S_ISFIFO(mode) or stat.S_ISSOCK(mode):  # reading one waits for a writer
        raise ConfigError(path, "", "a TOML file, not a pipe or a socket", show_got=False)
    with path.open("rb") as f:
        text = f.read(MAX_CONFIG_BYTES + 1)
    if len(text) > MAX_CONFIG_BYTES:
        raise ConfigError(path, "", f"a config file of at most {MAX_CONFIG_BYTES >> 20} MiB",
                          show_got=False)
    return text


def _resolve_sweep(data: dict, path: Path, progress=None, budget=None) -> ExperimentConfig:
    """Resolve the config without its sweep, then every sweep point (see bench.sweep)."""
    from dataclasses import replace

    from bench import sweep as sw

    base_data = {k: v for k, v in data.items() if k not in ("sweep", "robustness")}
    section = data.get("sweep")
    n = sw.count(section, path)  # checks the section; the points come after the budget
    base = resolve(base_data, path)
    plan = None
    if "robustness" in data:
        cls = registry.get("plant", base.plant)
        plan = sampling.checked(data["robustness"], path, base.plant_params, base.plant,
                                cls.state_names, cls.n_u, base.t_final,
                                intervals(base.t_final, base.dt))
        _check_drawn_not_swept(plan, section, path)
        n *= plan.draws
    if budget is not None:
        budget(replace(base, raw=data))
    pts = sw.points(section, path)
    resolved = []
    for j, (pt, (i, draw)) in enumerate(_with_draws(pts, plan, base)):
        where = ("sweep.grid" if "grid" in section else f"sweep.cases[{i}]") if section \
            else "robustness"
        d, keys = sw.apply(base_data, pt, path, where)
        try:
            c = resolve(d, path)
        except ConfigError as exc:
            skey = sw.sweep_key_of(exc.key, keys)
            if skey is not None and skey in draw:  # a normal draw the plant refuses
                c = _refused(base_data, pt, draw, skey, exc, path, where)
            elif skey is not None:  # the value came from the sweep: name the sweep key
                raise ConfigError(path, f"{where}.{skey}", exc.expected, exc.got,
                                  show_got=exc.show_got, unknown=exc.unknown) from None
            else:
                raise
        if plan is not None:
            c = replace(c, draw={"seed": plan.seed, "index": pt["draw"]},
                        perturb=dict(plan.perturb))
        resolved.append((tuple(pt.items()), c, where, keys))
        if progress is not None:
            progress(j + 1, n)
    notes = list(base.warnings)
    for pt, c, where, _ in resolved:  # a point whose plant or reference needs another input
        at = ", ".join(f"{k} = {v}" for k, v in pt)
        notes += [f"{w} (at {where}: {at})" for w in c.warnings if w not in base.warnings]
    return replace(base, points=tuple((pt, c) for pt, c, _, _ in resolved), raw=data,
                   point_keys=tuple((where, keys) for _, _, where, keys in resolved),
                   warnings=tuple(dict.fromkeys(notes)))


def _check_drawn_not_swept(plan, section: dict | None, path: Path) -> None:
    """Refuse a ``[sweep]`` key that sets a parameter the ``[robustness]`` section draws."""
    from bench import sweep as sw

    if section is None:
        return
    kind, value = sw.checked(section, path)
    keys = list(value) if kind == "grid" else [k for c in value for k in c]
    drawn = {f"{head}.{name}" for name, _ in plan.params for head in ("plant", "model")}
    for k in keys:
        if k in drawn or k in sampling.META_KEYS:
            raise ConfigError(path, f"sweep.{kind}.{k}", "a key that [robustness] does not "
                              "set (it draws plant parameters and fixes the model's)", k,
                              show_got=False)


def _with_draws(pts: list[dict], plan, base: ExperimentConfig):
    """Yield ``(point, (sweep index, drawn keys))``: every sweep point at every draw."""
    for i, pt in enumerate(pts):
        if plan is None:
            yield pt, (i, {})
            continue
        for d in range(plan.draws):
            draw = sampling.point(plan, base.plant_params, base.model_params, d)
            yield {**pt, **draw}, (i, {k for k in draw if k.startswith("plant.")})


def _refused(base_data: dict, pt: dict, drawn: set, skey: str, exc: ConfigError,
             path: Path, where: str) -> ExperimentConfig:
    """Return a draw's config whose drawn plant is not physical: its runs fail, saying why.

    The point is resolved without its drawn plant values (the runs do not run); the reason
    names the value drawn, and goes into the run key.
    """
    from dataclasses import replace

    from bench import sweep as sw

    d, _ = sw.apply(base_data, {k: v for k, v in pt.items() if k not in drawn}, path, where)
    why = f"drawn {skey} = {pt[skey]!r} is not physical (expected {exc.expected})"
    return replace(resolve(d, path), refused=why)


def resolve(data: dict, path: Path) -> ExperimentConfig:
    """Check a parsed TOML document and resolve it into an :class:`ExperimentConfig`."""
    try:
        raw = RawConfig.model_validate(data)
    except ValidationError as exc:
        raise _from_validation(exc, path, RawConfig) from None

    plant_cls = _component("plant", raw.plant.name, path, "plant.name")
    # what is read here of the class itself; bench.experiments.check looks for the rest
    require_members(path, raw.plant.name, plant_cls,
                    ("Params", "n_x", "n_u", "n_y", "state_names", "output_names"))
    plant_params = _dataclass_from(plant_cls.Params, raw.plant.params, path, "plant.params",
                                   what=f"plant {raw.plant.name!r}")
    model_params = plant_params
    if raw.model is not None:  # the plant's parameters, some of them overridden
        model_params = _dataclass_from(plant_cls.Params, {**raw.plant.params,
                                                          **raw.model.params}, path,
                                       "model.params", what=f"plant {raw.plant.name!r}")
    x0 = None
    if raw.plant.x0 is not None:
        if len(raw.plant.x0) != plant_cls.n_x:
            raise ConfigError(path, "plant.x0", f"{plant_cls.n_x} numbers "
                              f"({', '.join(plant_cls.state_names)})", raw.plant.x0)
        x0 = tuple(raw.plant.x0)
    ref = raw.reference.y if isinstance(raw.reference.y, list) else [raw.reference.y]
    if len(ref) != plant_cls.n_y:
        raise ConfigError(path, "reference.y", f"{plant_cls.n_y} number(s), one per output "
                          f"({', '.join(plant_cls.output_names)})", raw.reference.y)

    e = raw.experiment
    if e.t_final < e.dt:
        raise ConfigError(path, "experiment.t_final", f"at least dt = {e.dt}", e.t_final)
    try:
        n_samples = intervals(e.t_final, e.dt)
    except ValueError as exc:
        raise ConfigError(path, "experiment.t_final", exc.args[1], e.t_final) from None
    _check_records(n_samples, plant_cls, path, e.t_final)
    max_step = min(DEFAULT_MAX_STEP, e.dt) if e.max_step is None else e.max_step
    if max_step > e.dt:
        raise ConfigError(path, "experiment.max_step", f"at most dt = {e.dt}", e.max_step)
    clip_step = max_step if e.clip_step is None else e.clip_step
    if clip_step > max_step:
        raise ConfigError(path, "experiment.clip_step", f"at most max_step = {max_step}",
                          e.clip_step)
    switch_step = clip_step if e.switch_step is None else e.switch_step
    if switch_step > clip_step:
        raise ConfigError(path, "experiment.switch_step", f"at most clip_step = {clip_step}",
                          e.switch_step)
    _lookup(QP_BACKENDS, raw.qp.backend, path, "qp.backend", "QP back end")
    _check_options(raw.qp.backend, raw.qp.options, path, "qp.options")

    controllers, unused = [], []
    for i, c in enumerate(raw.controller):
        key = f"controller[{i}]"
        cls = _component("controller", c.name, path, f"{key}.name")
        missing = lacking(cls, ("Params", "reset()", "step()"))
        if missing:
            raise ConfigError(path, f"{key}.name", f"a controller class with "
                              f"{', '.join(missing)} (controller {c.name!r} lacks "
                              f"{'it' if len(missing) == 1 else 'them'})",
                              show_got=False)
        qp = c.qp or raw.qp.backend
        _lookup(QP_BACKENDS, qp, path, f"{key}.qp", "QP back end")
        opts = dict(raw.qp.options if qp == raw.qp.backend else {})
        opts.update(c.qp_options or {})
        _check_options(qp, opts, path, f"{key}.qp_options")
        params = _dataclass_from(cls.Params, dict(c.model_extra or {}), path,
                                 key, extra_keys=("name", "label", "qp", "qp_options"),
                                 what=f"controller {c.name!r}")
        controllers.append(ControllerConfig(c.name, c.label or registry.default_label(c.name, cls),
                                            params, qp, opts))
        unused += _unused_settings(dict(c.model_extra or {}), params, key, path)
    labels = [c.label for c in controllers]
    for i, lab in enumerate(labels):
        if labels.index(lab) != i:
            raise ConfigError(path, f"controller[{i}].label", "a label not used by another "
                              "controller (set `label` to tell them apart)", lab)

    levels = tuple(_level(lv, plant_cls.n_u, path, f"constraints.levels[{i}]")
                   for i, lv in enumerate(raw.constraints.levels))
    labels_l = [b.label for b in levels]
    for i, lab in enumerate(labels_l):
        if labels_l.index(lab) != i:
            raise ConfigError(path, f"constraints.levels[{i}]", "a level not listed before "
                              f"(it repeats {lab})", raw.constraints.levels[i])
    limits = raw.metrics.rise_limits
    lo, hi = (limits + [math.nan, math.nan])[:2]
    if len(limits) != 2 or not 0 <= lo < hi <= 1:
        raise ConfigError(path, "metrics.rise_limits", "two fractions 0 <= lo < hi <= 1",
                          [lo, hi])
    if e.output is not None and not e.output.strip():
        raise ConfigError(path, "experiment.output", "a folder, not an empty path (leave the "
                          "key out for results/<name>)", e.output)
    output = Path(e.output) if e.output else Path("results") / e.name
    from bench.results import unreachable

    why = unreachable(output)  # whether it may be written is bench run's check (--out)
    if why:
        raise ConfigError(path, "experiment.output", "a folder path the file system can hold "
                          f"({why})", str(output))
    _check_name_lengths(path, e.name, controllers, levels, output)
    notes = tuple(unused) + _unholdable(plant_cls, plant_params, x0, levels, raw.reference.y,
                                        path)
    return ExperimentConfig(
        source=path, name=e.name, dt=e.dt, t_final=e.t_final, max_step=max_step,
        clip_step=clip_step, switch_step=switch_step, state_limit=e.state_limit,
        fl_hold=e.fl_hold, engine=e.engine, output=output, timeseries=e.timeseries,
        plots=e.plots,
        plant=raw.plant.name, plant_params=plant_params, model_params=model_params, x0=x0,
        reference=tuple(ref),
        controllers=tuple(controllers), levels=levels,
        settling_band=raw.metrics.settling_band, rise_limits=(lo, hi),
        raw=raw.model_dump(mode="json"), warnings=notes)


#: The most bytes a run's records may take (:func:`record_bytes`): 4 GiB.
MAX_RECORD_BYTES = 4 << 30


def record_bytes(n_samples: int, n_x: int, n_u: int, n_y: int) -> int:
    """Return the bytes of a run's records (``records()`` of :mod:`bench.engine`).

    Per sample: the state and the output, ten input rows, the compute time and the QP
    iterations (8 bytes each), four flags (1 byte each); and a row of noise the length of
    the state (counted whether or not the run has noise). The loop over the objects'
    methods holds the same rows as Python floats, several times more: a floor for it.
    """
    return n_samples * (8 * (2 * n_x + n_y + 10 * n_u + 2) + 4)


def _check_records(n: int, plant_cls, path: Path, t_final) -> None:
    """Refuse a run whose records would not fit :data:`MAX_RECORD_BYTES`."""
    nx, nu, ny = plant_cls.n_x, plant_cls.n_u, plant_cls.n_y
    size = record_bytes(n, nx, nu, ny)
    if size <= MAX_RECORD_BYTES:
        return
    most = MAX_RECORD_BYTES // record_bytes(1, nx, nu, ny)
    raise ConfigError(path, "experiment.t_final", f"a run of at most {most} samples "
                      f"({MAX_RECORD_BYTES >> 30} GiB of records; t_final / dt is {n:.3g} "
                      f"samples, about {_bytes(size)} of records)", t_final)


def _bytes(n: float) -> str:
    """Return a byte count in words: ``72 TiB``."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024 or unit == "PiB":
            return f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} EiB"


def require_members(path: Path, name: str, plant, needs) -> None:
    """Refuse a plant (or plant class) ``name`` that lacks one of ``needs``.

    ``needs`` as :data:`bench.plants.base.RUN_NEEDS`; the error is one line at ``plant.name``.
    """
    missing = lacking(plant, needs)
    if missing:
        raise ConfigError(path, "plant.name", f"a plant with {', '.join(missing)}, which every "
                          f"run needs (plant {name!r} lacks it)", show_got=False)
    from bench.plants.base import SIGNAL_KINDS, units

    for kind in SIGNAL_KINDS:  # the files and figures label every signal with its unit
        if not hasattr(plant, f"{kind}_names"):  # a member missing: said where it is needed
            continue
        try:
            units(plant, kind)
        except (ValueError, TypeError) as exc:
            raise ConfigError(path, "plant.name", f"a plant whose {exc} (plant {name!r})",
                              show_got=False) from None


#: Settings a controller takes only with another one: (setting, needs, needs' value that
#: leaves it unused). A config that writes one where it is unused gets a warning.
USED_ONLY_WITH = (("target_margin", "target", "reference"),
                  ("constraint_spacing", "constraint_points", 1))


def _unused_settings(given: dict, params, key: str, path: Path) -> list[str]:
    """Say which settings written in a controller entry its other settings leave unused."""
    out = []
    for name, needs, off in USED_ONLY_WITH:
        if name in given and getattr(params, needs, off) == off and hasattr(params, name):
            out.append(f"{path}: {key}.{name}: unused with {needs} = {off!r} (the default); "
                       f"it changes nothing")
    return out


def _unholdable(plant_cls, params, x0, levels, y_ref, path: Path) -> tuple[str, ...]:
    """Say which constraint levels cannot hold the reference at rest.

    The plant knows the input that holds its output at the reference at rest
    (``equilibrium``); a level whose bounds exclude it cannot end at the reference, whatever
    the controller does (the paper's Case B: 5.539 N m for the joint, above all five levels).
    A plant that cannot say (no equilibrium there, or members missing, which
    :func:`bench.experiments.check` reports) gets no warning.
    """
    ref = y_ref if isinstance(y_ref, list) else [y_ref]
    try:
        plant = plant_cls(params, x0)
        _, u_e = plant.equilibrium(ref)
        names = plant.input_names
    except Exception:  # noqa: BLE001 - a warning only: the run's own checks say what is wrong
        return ()
    out = []
    for i, b in enumerate(levels):
        need = [f"{name} = {u:.4g}" for name, u, lo, hi in
                zip(names, np.ravel(u_e), b.u_min, b.u_max) if not lo <= u <= hi]
        if need:
            out.append(f"{path}: constraints.levels[{i}]: {b.label} cannot hold reference.y = "
                       f"{y_ref} at rest (needs {', '.join(need)})")
    return tuple(out)


# --- helpers -------------------------------------------------------------------------------
def _did_you_mean(word: str, options) -> str:
    close = difflib.get_close_matches(word, list(options), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _component(kind: str, name: str, path: Path, key: str) -> type:
    """Return the plant or controller class a config names (:mod:`bench.registry`)."""
    try:
        cls = registry.find(kind, name)
    except registry.PluginError as exc:
        raise ConfigError(path, key, f"a {kind} that loads: {exc}", name) from None
    if cls is None:
        names = registry.known(kind)
        raise ConfigError(path, key, f"a {kind} name, one of {', '.join(names)}, or "
                          f"'package.module:Name' of a {kind} class of your own"
                          f"{_did_you_mean(name, names)}", name)
    return cls


def _lookup(table: dict, name: str, path: Path, key: str, what: str):
    if name not in table:
        installed = " (the ones installed here)" if table is QP_BACKENDS else ""
        raise ConfigError(path, key, f"a {what} name, one of {', '.join(sorted(table))}"
                          f"{installed}{_did_you_mean(name, table)}", name)
    return table[name]


def _check_options(backend: str, options: dict, path: Path, key: str) -> None:
    known = backend_options(backend)
    if known is None:  # a qpsolvers back end: the solver's own settings, tried on a small QP
        try:
            check_options(backend, options)
        except (TypeError, ValueError) as exc:
            raise ConfigError(path, key, f"settings that {backend} accepts ({exc})".replace(
                "\n", " "), options) from None
        return
    for k, v in options.items():
        if k not in known:
            raise ConfigError(path, f"{key}.{k}", f"{_did_you_mean(k, known)}; options of "
                              f"{backend!r}: {', '.join(sorted(known))}", unknown=True)
        default = known[k]
        if isinstance(default, (int, float)) and (isinstance(v, bool) or not isinstance(
                v, (int, float)) or not math.isfinite(v) or not v > 0 or
                (isinstance(default, int) and not isinstance(v, int))):
            kind = "a positive integer" if isinstance(default, int) else "a positive number"
            raise ConfigError(path, f"{key}.{k}", kind, v)


@functools.cache
def _check_model(cls):
    """Return the strict pydantic model of a parameter dataclass's fields, once a class.

    Building one takes milliseconds, and a sweep resolves every point's parameters.
    """
    hints = typing.get_type_hints(cls)
    return create_model(f"{cls.__name__}Check", __config__=_STRICT,
                        **{f.name: (hints[f.name], None) for f in fields(cls)})


def _dataclass_from(cls, values: dict, path: Path, key: str, extra_keys=(), what: str = ""):
    """Check ``values`` against the fields of dataclass ``cls`` and build it.

    ``what`` names the thing whose parameters they are in messages (``controller 'mpc_fl'``).
    """
    import dataclasses

    if not dataclasses.is_dataclass(cls):
        raise ConfigError(path, key, f"a {what or 'component'} whose Params is a dataclass "
                          f"(it is {cls!r})", show_got=False)
    names = [f.name for f in fields(cls)]
    for k in values:
        if k not in names:
            raise ConfigError(path, f"{key}.{k}", f"{_did_you_mean(k, names + list(extra_keys))}"
                              f"; parameters of {what or cls.__name__}: {', '.join(names)}",
                              unknown=True)
    try:
        model = _check_model(cls)
    except Exception as exc:  # noqa: BLE001 - a plugin's field types bench cannot check
        raise ConfigError(path, key, f"a {what or 'component'} whose Params fields have types "
                          f"bench can check ({type(exc).__name__}: "
                          f"{' '.join(str(exc).split())[:300]})",
                          show_got=False) from None
    try:
        checked = model.model_validate(values)
    except ValidationError as exc:
        raise _from_validation(exc, path, model, prefix=key) from None
    kwargs = {n: getattr(checked, n) for n in values}
    try:
        return cls(**kwargs)
    except ValueError as exc:
        if len(exc.args) == 3:
            k, expected, got = exc.args
            raise ConfigError(path, f"{key}.{k}", expected, got) from None
        raise ConfigError(path, key, str(exc), show_got=False) from None
    except Exception as exc:  # noqa: BLE001 - a plugin's __post_init__ that fails otherwise
        raise ConfigError(path, key, f"parameters its __post_init__ accepts "
                          f"({type(exc).__name__}: {' '.join(str(exc).split())})",
                          show_got=False) from None


def _name_max(output: Path) -> int:
    """Return the longest file name the file system of ``output`` allows [bytes] (or 255)."""
    for p in (output, *output.parents):
        if p.exists():
            try:
                return os.pathconf(p, "PC_NAME_MAX")
            except (OSError, ValueError, AttributeError):  # not known, or not POSIX
                break
    return 255


def _check_name_lengths(path: Path, name: str, controllers, levels, output: Path) -> None:
    """Refuse a name or label that would make a result file name too long, before any run.

    The names are those a run writes (``<label>__<level>__<run key>`` ``.csv`` for its time
    series and ``.npz`` for its QPs, whether or not they are switched on) and the figures
    (``<experiment>__<level>.png``), each under the temporary name of
    :func:`bench.results.atomic_write`, against the limit of the output folder's file system.
    The key named is the longer of the two parts of the name: the label or experiment
    name, or the level.
    """
    from bench.results import temporary_name
    from bench.sweep import KEY_LENGTH

    limit = _name_max(output)
    run_key = "k" * KEY_LENGTH
    for j, b in enumerate(levels):
        named = [(f"{name}__{b.slug}.png", "experiment.name", name, f"<name>__{b.slug}.png")]
        named += [(f"{c.label}__{b.slug}__{run_key}.npz", f"controller[{i}].label", c.label,
                   f"timeseries/<label>__{b.slug}__<run key>.csv")
                  for i, c in enumerate(controllers)]
        for file_name, key, part, example in named:
            size = len(os.fsencode(temporary_name(file_name)))
            if size <= limit:
                continue
            if len(b.slug) > len(part):  # the level makes the name long
                key, part, example = f"constraints.levels[{j}]", b.slug, file_name.replace(
                    b.slug, "<level>")
            most = limit - (size - len(os.fsencode(part)))
            raise ConfigError(path, key, f"at most {max(most, 0)} characters (it becomes part "
                              f"of file names such as {example}, written first under a name "
                              f"{size - len(file_name)} longer, and file names under {output} "
                              f"have at most {limit}), got one of {len(part)}", show_got=False)


def _level(level, n_u: int, path: Path, key: str) -> InputBounds:
    """Turn one constraint level into :class:`InputBounds`."""
    if level == "none":
        return InputBounds.none(n_u)
    if isinstance(level, float):
        if not level > 0:
            raise ConfigError(path, key, "a positive bound a (meaning ±a)", level)
        return InputBounds((-level,) * n_u, (level,) * n_u)
    if isinstance(level, list):
        if len(level) != 2 or not level[0] < level[1]:
            raise ConfigError(path, key, "[lo, hi] with lo < hi", level)
        return InputBounds((level[0],) * n_u, (level[1],) * n_u)
    # a table: per-input bounds
    allowed = {"pm", "lo", "hi"}
    for k in level:
        if k not in allowed:
            raise ConfigError(path, f"{key}.{k}", f"{_did_you_mean(k, allowed)}; a per-input "
                              "level has pm (symmetric) or lo and hi", unknown=True)
    if "pm" in level:
        if set(level) != {"pm"}:
            raise ConfigError(path, key, "either pm or lo and hi, not both", level)
        pm = level["pm"]
        if len(pm) != n_u or not all(a > 0 for a in pm):
            raise ConfigError(path, f"{key}.pm", f"{n_u} positive bound(s), one per input", pm)
        return InputBounds(tuple(-a for a in pm), tuple(pm))
    lo, hi = level.get("lo"), level.get("hi")
    if lo is None or hi is None:
        raise ConfigError(path, key, "both lo and hi", level)
    if len(lo) != n_u or len(hi) != n_u or not all(a < b for a, b in zip(lo, hi)):
        raise ConfigError(path, key, f"lo and hi with {n_u} entries each, lo < hi", level)
    return InputBounds(tuple(lo), tuple(hi))


_KIND = {float: "a number", int: "an integer", str: "a string", bool: "true or false",
         dict: "a table", Any: "a value"}


def _describe(tp) -> str:
    """Describe a type annotation in words."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in typing.get_args(tp) if a is not type(None))
    if origin is Literal:
        return " or ".join(repr(a) for a in typing.get_args(tp))
    if origin is list:
        (inner,) = typing.get_args(tp) or (Any,)
        return f"a list of {_plural(_describe(inner))}"
    if origin is tuple:
        return f"a list of {len(typing.get_args(tp))} {_plural(_describe(typing.get_args(tp)[0]))}"
    if origin is dict:
        return "a table"
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return "a table"
    return _KIND.get(tp, getattr(tp, "__name__", str(tp)))


def _plural(words: str) -> str:
    for a, b in (("a number", "numbers"), ("an integer", "integers"), ("a string", "strings"),
                 ("a list of", "lists of"), ("a table", "tables")):
        words = words.replace(a, b)
    return words


def _optional_section(tp):
    """Return the section of ``Section | None`` (``[model]``: a key in it is the section's)."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and isinstance(args[0], type) and issubclass(args[0], BaseModel):
            return args[0]
    return tp


def _annotation_at(model, loc):
    """Return the annotation and the field names at ``loc`` of a pydantic model, if known."""
    tp, names = model, list(model.model_fields)
    for part in loc:
        if isinstance(tp, type) and issubclass(tp, BaseModel):
            if part not in tp.model_fields:
                return None, names
            tp = _optional_section(tp.model_fields[part].annotation)
            if isinstance(tp, type) and issubclass(tp, BaseModel):
                names = list(tp.model_fields)
            continue
        origin = typing.get_origin(tp)
        if isinstance(part, int) and origin is list:
            tp = typing.get_args(tp)[0]
            if isinstance(tp, type) and issubclass(tp, BaseModel):
                names = list(tp.model_fields)
            continue
        if origin in (typing.Union, types.UnionType):
            for a in typing.get_args(tp):
                if isinstance(a, type) and issubclass(a, BaseModel) and part in a.model_fields:
                    names, tp = list(a.model_fields), a.model_fields[part].annotation
                    break
            else:
                return tp, names
            continue
        return tp, names
    return tp, names


def _format_loc(loc) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _from_validation(exc: ValidationError, path: Path, model, prefix: str = "") -> ConfigError:
    """Turn the first problem of a pydantic ``ValidationError`` into a ConfigError."""
    errors = exc.errors()
    # A mistyped key shows up twice, as an unknown key and as a missing one: the unknown
    # key, with its "did you mean", says more.
    err = next((e for e in errors if e["type"] == "extra_forbidden"), errors[0])
    loc = list(err["loc"])
    # pydantic tags union members in the location ('y', 'float'); keep only real keys.
    field_loc = []
    for part in loc:
        tp, _ = _annotation_at(model, field_loc)
        if isinstance(part, str) and tp is not None and typing.get_origin(tp) in (
                typing.Union, types.UnionType, Literal) or part in ("function-after",):
            break
        field_loc.append(part)
    key = _format_loc(field_loc)
    key = f"{prefix}.{key}" if prefix and key else (prefix or key)
    kind = err["type"]
    if kind == "extra_forbidden":
        _, names = _annotation_at(model, field_loc[:-1])
        return ConfigError(path, key, f"{_did_you_mean(str(field_loc[-1]), names)}; known keys "
                           f"here: {', '.join(names)}", unknown=True)
    if kind == "missing":
        tp, _ = _annotation_at(model, field_loc)
        what = _describe(tp) if tp is not None else "a value"
        return ConfigError(path, key, f"{what} (this key is required)", show_got=False)
    tp, _ = _annotation_at(model, field_loc)
    if kind == "string_pattern_mismatch":
        return ConfigError(path, key, "a name of letters, digits and _ . - [ ] only (it "
                           "becomes part of file names)", err.get("input"))
    if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal",
                "too_short", "finite_number", "string_too_short"):
        what = err["msg"].replace("Input should be ", "").replace("Value should have ", "")
        what = {"finite_number": "a finite number"}.get(kind, what)
        if kind == "too_short":
            what = f"at least {err.get('ctx', {}).get('min_length', 1)} entry"
        return ConfigError(path, key, what, err.get("input"))
    what = _describe(tp) if tp is not None else err["msg"]
    got = err.get("input")
    if isinstance(got, float) and not math.isfinite(got):
        what = "a finite number"
    return ConfigError(path, key, what, got)
