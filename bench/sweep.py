"""Parameter sweeps: a config's ``[sweep]`` section expanded into sweep points.

A sweep varies controller and plant parameters over the runs of one config (the
input bounds are already a sweep: ``constraints.levels``)::

    [sweep]
    grid = { "mpc_fl.p" = [0.3, 0.5], "mpc_fl.N" = [3, 5], "plant.K" = [50.0, 100.0] }

runs the product of the lists (here 8 points, each at every level, for every
controller), and::

    [sweep]
    cases = [{ "mpc_fl.p" = 0.3, "mpc_fl.N" = 3 }, { "mpc_fl.p" = 0.5, "mpc_fl.N" = 5 }]

runs exactly the cases listed. A key is ``<controller label>.<parameter>``,
``plant.<parameter>`` or ``model.<parameter>`` (a parameter of the model the controllers
are built on, ``[model].params``; the plant integrated keeps its own). Each point is the
config's own data with those values put in, resolved and checked like any config; a
value that a parameter rejects is reported with the sweep key that produced it.

Each run gets a *run key*: a hash of everything that determines its result (the
resolved plant, the controllers' model where it differs from the plant, reference,
sampling, integrator, its controller's settings and its bounds; a robustness draw's seed
and index and its noise, delay and disturbance, see :mod:`bench.sampling`), so that the same run
has the same key in any sweep, in any order, on any machine. The key names the run's
files and is a column of ``metrics.csv``.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
from pathlib import Path

from bench.errors import ConfigError
from bench.sampling import META_KEYS

#: Hex digits of the run key.
KEY_LENGTH = 12
#: The keys of a ``[sweep]`` section.
SWEEP_KEYS = ("grid", "cases")


def points(sweep: dict | None, path: Path) -> list[dict]:
    """Return the sweep points of a ``[sweep]`` section (``[{}]`` without one)."""
    if sweep is None:
        return [{}]
    kind, value = checked(sweep, path)
    if kind == "grid":
        keys = list(value)
        return [dict(zip(keys, combo)) for combo in itertools.product(*value.values())]
    return [dict(c) for c in value]


def count(sweep: dict | None, path: Path) -> int:
    """Return the number of sweep points of a ``[sweep]`` section, without listing them."""
    if sweep is None:
        return 1
    kind, value = checked(sweep, path)
    return math.prod(len(v) for v in value.values()) if kind == "grid" else len(value)


def checked(sweep: dict, path: Path) -> tuple[str, dict | list]:
    """Check a ``[sweep]`` section; return ``("grid", grid)`` or ``("cases", cases)``."""
    if not isinstance(sweep, dict) or not sweep:
        raise ConfigError(path, "sweep", "a table with `grid` or `cases`", sweep)
    unknown = set(sweep) - set(SWEEP_KEYS)
    if unknown:
        raise ConfigError(path, f"sweep.{sorted(unknown)[0]}", " (known keys here: grid, "
                          "cases)", unknown=True)
    if ("grid" in sweep) == ("cases" in sweep):
        raise ConfigError(path, "sweep", "exactly one of `grid` (a product of lists) or "
                          "`cases` (a list of tables)", sorted(sweep))
    if "grid" in sweep:
        grid = sweep["grid"]
        if not isinstance(grid, dict) or not grid:
            raise ConfigError(path, "sweep.grid", "a non-empty table of key = [values]", grid)
        for k, vals in grid.items():
            if not isinstance(vals, list) or not vals:
                raise ConfigError(path, f"sweep.grid.{k}", "a non-empty list of values", vals)
            seen = []
            for v in vals:  # [3, 3] ran the point once and said nothing
                if any(v == w and isinstance(v, bool) == isinstance(w, bool) for w in seen):
                    raise ConfigError(path, f"sweep.grid.{k}", "a list of distinct values "
                                      f"({v!r} is there twice)", vals)
                seen.append(v)
        return "grid", grid
    cases = sweep["cases"]
    if not isinstance(cases, list) or not cases or not all(
            isinstance(c, dict) and c for c in cases):
        raise ConfigError(path, "sweep.cases", "a non-empty list of non-empty tables", cases)
    return "cases", cases


def apply(data: dict, point: dict, path: Path, where: str) -> tuple[dict, dict]:
    """Return a copy of the config data with the point's values put in, and the keys.

    ``where`` is the key path of the point in the file, for messages. The second value
    maps each key path of the resolved config that the point set (``controller[0].p``,
    ``plant.params.K``) to the sweep key that set it; an error at that path or below it
    (``controller[0].qp_options.max_iter``) is the sweep key's.
    """
    out, keys = copy.deepcopy(data), {}
    labels = {}
    for i, c in enumerate(out.get("controller", [])):
        if isinstance(c, dict):
            labels.setdefault(c.get("label") or c.get("name"), i)
    for key, value in point.items():
        if key in META_KEYS:  # a draw's index and seed (bench.sampling): recorded, not set
            continue
        head, _, param = str(key).rpartition(".")  # labels may hold dots, parameters not
        if not head or not param:
            raise ConfigError(path, f"{where}.{key}", "a key `<controller label>.<parameter>`, "
                              "`plant.<parameter>` or `model.<parameter>`", key, show_got=False)
        if head in ("plant", "model") and head in labels:
            raise ConfigError(path, f"{where}.{key}", f"a controller label other than `{head}` "
                              f"(it would be taken for the {head}'s parameters)", key,
                              show_got=False)
        if head in ("plant", "model"):
            table = out.setdefault(head, {})
            if not isinstance(table, dict):
                raise ConfigError(path, head, "a table", table)
            params = table.setdefault("params", {})
            if not isinstance(params, dict):
                raise ConfigError(path, f"{head}.params", "a table", params)
            params[param] = value
            keys[f"{head}.params.{param}"] = key
        elif head in labels:
            if param in ("name", "label"):
                raise ConfigError(path, f"{where}.{key}", "a controller parameter, not its "
                                  f"{param}", key, show_got=False)
            out["controller"][labels[head]][param] = value
            keys[f"controller[{labels[head]}].{param}"] = key
        else:
            raise ConfigError(path, f"{where}.{key}", "a key starting with `plant.`, `model.` "
                              f"or a controller label ({', '.join(map(str, labels))})", head)
    return out, keys


#: What :func:`value_of` returns for a key the resolved config does not have.
UNSET = object()


def value_of(resolved: dict, key: str):
    """Return the value a resolved config (``ExperimentConfig.resolved``) has at a sweep key.

    ``plant.<parameter>``, ``model.<parameter>`` or ``<controller label>.<parameter>`` (its
    ``qp`` and ``qp_options`` too); :data:`UNSET` when there is none.
    """
    head, _, param = str(key).rpartition(".")
    if head in ("plant", "model"):
        return resolved[head]["params"].get(param, UNSET)
    for c in resolved["controllers"]:
        if c["label"] == head:
            return c[param] if param in ("qp", "qp_options") else c["params"].get(param, UNSET)
    return UNSET


#: Controller settings added after runs were first keyed: at their default (the first) they
#: are left out of the key, with the settings they bring (the second), so that the keys of
#: runs that do not use them stay as they were. MPC-FL's ``target`` ("reference": the
#: paper's controller, whose ``target_margin`` is unused), ``constraint_points`` (1: the
#: paper's first-sample bounds, whose ``constraint_spacing`` is unused) and ``observer``
#: ("none": no observer, whose bandwidth and order are unused).
LATER = {"target": ("reference", ("target", "target_margin")),
         "constraint_points": (1, ("constraint_points", "constraint_spacing")),
         "observer": ("none", ("observer", "observer_bandwidth", "observer_order"))}


def run_key(resolved: dict, controller_label: str, bounds_label: str) -> str:
    """Return the stable key of one run of a resolved config (see the module docstring)."""
    ctrl = next(c for c in resolved["controllers"] if c["label"] == controller_label)
    params = ctrl["params"]
    for key, (default, brought) in LATER.items():
        if isinstance(params, dict) and key in params and params[key] == default:
            params = {k: v for k, v in params.items() if k not in brought}
    ctrl = dict(ctrl, params=params)
    level = next(b for b in resolved["levels"] if b["label"] == bounds_label)
    what = {k: resolved[k] for k in ("dt", "t_final", "max_step", "clip_step", "state_limit",
                                     "fl_hold", "plant", "reference", "settling_band",
                                     "rise_limits")}
    if resolved["switch_step"] != resolved["clip_step"]:  # set apart: it shapes the run
        what["switch_step"] = resolved["switch_step"]  # (keys without it stay as they were)
    if resolved["model"]["params"] != resolved["plant"]["params"]:  # a model apart from
        what["model"] = resolved["model"]  # the truth (keys without one stay as they were)
    for k in ("draw", "refused", "perturb"):  # a robustness draw (bench.sampling), a drawn
        if resolved.get(k):  # plant that is not physical, noise, delay or disturbance
            what[k] = resolved[k]
    what.update(controller=ctrl, level=level)
    text = json.dumps(what, sort_keys=True, default=str, allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()[:KEY_LENGTH]


def sweep_key_of(error_key: str, keys: dict) -> str | None:
    """Return the sweep key behind a resolved-config error key (see :func:`apply`), if any."""
    for path, key in keys.items():
        if error_key == path or error_key.startswith(path + ".") or \
                error_key.startswith(path + "["):
            return key
    return None
