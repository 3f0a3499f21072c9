"""Seeded parameter draws: a config's ``[robustness]`` section as a sampling plan.

A robustness study runs the controllers, built on the nominal model, against plants whose
parameters are drawn about their nominal values::

    [robustness]
    draws = 100                     # number of draws (>= 1)
    seed = 7                        # a non-negative integer
    distribution = "uniform"        # or "normal" (the default is "uniform")
    params = { K = 0.2, M = 0.1 }   # relative spread per plant parameter

Draw ``d`` (``0 <= d < draws``) sets the truth's parameter to ``K * (1 + 0.2 * xi)``, with
``xi ~ U(-1, 1)`` for ``"uniform"`` (0.2 the relative half-width) or ``xi ~ N(0, 1)`` for
``"normal"`` (0.2 the relative standard deviation), independently per parameter; the
controllers' model keeps the nominal values (``[model].params`` where given, else
``[plant].params``). Each draw is a sweep point (:mod:`bench.sweep`) that sets
``plant.<parameter>`` to the drawn value and ``model.<parameter>`` to the nominal one, and
records ``draw`` (its index) and ``seed``: all four are columns of ``metrics.csv``, and the
run key covers them.

A draw depends on ``(seed, d)`` alone: its numbers come from
``numpy.random.default_rng([seed, d])``, one per parameter in sorted name order, so that
draw 3 is the same in a plan of 5 draws or of 100, in any order, on any number of jobs or
a Dask cluster. With a ``[sweep]`` the points are the product: every sweep point at every
draw (a sweep may not set a drawn parameter).

A uniform spread of 1 or more could make a parameter reach 0 and is refused when the config
is read. A normal draw can land anywhere: a drawn value that the plant refuses (a spring
constant <= 0) makes a point whose runs fail, each with a status that says which value was
drawn and why it is not physical; the other draws run.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from bench.errors import ConfigError

#: The keys of a ``[robustness]`` section.
ROBUSTNESS_KEYS = ("draws", "seed", "distribution", "params", "noise", "delay", "disturbance")
#: The keys of ``robustness.disturbance``.
DISTURBANCE_KEYS = ("input", "from")
#: The distributions of ``robustness.distribution``.
DISTRIBUTIONS = ("uniform", "normal")
#: The keys of a draw's point that record it and set nothing (see :func:`bench.sweep.apply`).
META_KEYS = ("draw", "seed")


@dataclass(frozen=True)
class Plan:
    """A checked ``[robustness]`` section: ``params`` is ``((name, spread), ...)``, sorted.

    ``perturb`` holds the noise, delay and disturbance as given (:mod:`bench.perturb`),
    only the keys set: it goes into each draw's resolved config and so into its run key.
    """

    draws: int
    seed: int
    distribution: str
    params: tuple
    perturb: dict = field(default_factory=dict)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def checked(section, path: Path, plant_params, plant: str = "", states=(),
            n_u: int | None = None, t_final: float | None = None,
            samples: int | None = None) -> Plan:
    """Check a ``[robustness]`` section against the nominal plant parameters (a dataclass).

    ``states`` (the plant's state names) and ``n_u`` (its number of inputs) check
    ``noise`` and ``disturbance``; the run's ``t_final`` and its number of ``samples``
    check that a delay and a disturbance act within it (a delay of the whole run, or a
    disturbance from its end on, would leave the nominal run).

    Raises
    ------
    ConfigError
        Naming the key of the section that is wrong.
    """
    if not isinstance(section, dict):
        raise ConfigError(path, "robustness", "a table with draws, seed and params", section)
    if "perturbations" in section:
        raise ConfigError(path, "robustness.perturbations", "no table of perturbations here "
                          "(bench robust runs each of them; bench run takes one "
                          "perturbation's keys in [robustness] itself)", show_got=False)
    unknown = sorted(set(section) - set(ROBUSTNESS_KEYS))
    if unknown:
        raise ConfigError(path, f"robustness.{unknown[0]}", f" (known keys here: "
                          f"{', '.join(ROBUSTNESS_KEYS)})", unknown=True)
    for key in ("draws", "seed"):
        if key not in section:
            raise ConfigError(path, f"robustness.{key}", "a value (the section has none)",
                              show_got=False)
    draws, seed = section["draws"], section["seed"]
    if not _is_int(draws) or draws < 1:
        raise ConfigError(path, "robustness.draws", "an integer of at least 1", draws)
    if not _is_int(seed) or seed < 0:
        raise ConfigError(path, "robustness.seed", "a non-negative integer", seed)
    dist = section.get("distribution", "uniform")
    if dist not in DISTRIBUTIONS:
        raise ConfigError(path, "robustness.distribution", "one of "
                          f"{', '.join(map(repr, DISTRIBUTIONS))}", dist)
    perturb = _perturb(section, path, tuple(states), n_u)
    if samples is not None and perturb.get("delay", 0) >= samples:
        raise ConfigError(path, "robustness.delay", f"fewer samples than the run has "
                          f"({samples}: experiment.t_final / dt), else no command reaches "
                          "the plant", section["delay"])
    start = perturb.get("disturbance", {}).get("from")
    if t_final is not None and start is not None and start >= t_final:
        raise ConfigError(path, "robustness.disturbance.from", f"a time before "
                          f"experiment.t_final = {t_final:g} s, else it never acts", start)
    if "params" not in section and not perturb:
        raise ConfigError(path, "robustness.params", "a value, or one of noise, delay and "
                          "disturbance (the section has none)", show_got=False)
    params = section.get("params", {})
    if not isinstance(params, dict) or (not params and "params" in section):
        raise ConfigError(path, "robustness.params", "a non-empty table of parameter = "
                          "relative spread", params)
    names = [f.name for f in fields(plant_params)]
    what = f"plant {plant!r}" if plant else "the plant"
    for name in sorted(params):
        s, key = params[name], f"robustness.params.{name}"
        if name not in names:
            raise ConfigError(path, key, f"; parameters of {what}: {', '.join(names)}",
                              unknown=True)
        nominal = getattr(plant_params, name)
        if not isinstance(nominal, (int, float)) or isinstance(nominal, bool):
            raise ConfigError(path, key, f"a parameter with a number for its value ({name} "
                              f"is {nominal!r})", show_got=False)
        if not isinstance(s, (int, float)) or isinstance(s, bool) or not s >= 0 \
                or not np.isfinite(s):
            raise ConfigError(path, key, "a non-negative relative spread", s)
        if dist == "uniform" and s >= 1:
            raise ConfigError(path, key, f"a relative spread below 1 ({name} would reach 0)", s)
    return Plan(draws, seed, dist, tuple((n, float(params[n])) for n in sorted(params)),
                perturb)


def _perturb(section: dict, path: Path, states: tuple, n_u: int | None) -> dict:
    """Check ``noise``, ``delay`` and ``disturbance``; return those set, as floats and ints."""
    from bench.perturb import finite

    out: dict = {}
    if "noise" in section:
        noise = section["noise"]
        if not isinstance(noise, dict) or not noise:
            raise ConfigError(path, "robustness.noise", "a non-empty table of state = "
                              "standard deviation", noise)
        for name in sorted(noise):
            key, s = f"robustness.noise.{name}", noise[name]
            if states and name not in states:
                raise ConfigError(path, key, f"; states of the plant: {', '.join(states)}",
                                  unknown=True)
            if not finite(s) or s < 0:
                raise ConfigError(path, key, "a finite, non-negative standard deviation", s)
        out["noise"] = {n: float(noise[n]) for n in sorted(noise)}
    if "delay" in section:
        d = section["delay"]
        if not _is_int(d) or d < 0:
            raise ConfigError(path, "robustness.delay", "a non-negative whole number of "
                              "samples", d)
        out["delay"] = d
    if "disturbance" in section:
        out["disturbance"] = _disturbance(section["disturbance"], path, n_u)
    return out


def _disturbance(dist, path: Path, n_u: int | None) -> dict:
    """Check ``robustness.disturbance``: ``{ input = [one per input], from = t >= 0 }``."""
    from bench.perturb import finite

    key = "robustness.disturbance"
    if not isinstance(dist, dict):
        raise ConfigError(path, key, "a table { input = [...], from = t }", dist)
    unknown = sorted(set(dist) - set(DISTURBANCE_KEYS))
    if unknown:
        raise ConfigError(path, f"{key}.{unknown[0]}", " (known keys here: input, from)",
                          unknown=True)
    if "input" not in dist:
        raise ConfigError(path, f"{key}.input", "a value (the table has none)", show_got=False)
    u = dist["input"]
    if isinstance(u, (int, float)) and not isinstance(u, bool):
        u = [u]  # one input: a number will do
    if not isinstance(u, list) or (n_u is not None and len(u) != n_u) or not u:
        raise ConfigError(path, f"{key}.input", f"a list of {n_u or 'the'} torque(s), one per "
                          "input", dist["input"])
    if not all(finite(v) for v in u):
        raise ConfigError(path, f"{key}.input", "finite numbers", dist["input"])
    start = dist.get("from", 0.0)
    if not finite(start) or start < 0:
        raise ConfigError(path, f"{key}.from", "a finite, non-negative time [s]", start)
    return {"input": [float(v) for v in u], "from": float(start)}


def count(section) -> int:
    """Return the number of draws of a ``[robustness]`` section (1 without one, or if bad)."""
    if section is None:
        return 1
    n = section.get("draws") if isinstance(section, dict) else None
    return n if _is_int(n) and n >= 1 else 1


def xi(plan: Plan, d: int) -> np.ndarray:
    """Return the standard numbers of draw ``d``, one per parameter of ``plan.params``."""
    rng = np.random.default_rng([plan.seed, d])
    n = len(plan.params)
    return rng.uniform(-1.0, 1.0, n) if plan.distribution == "uniform" \
        else rng.standard_normal(n)


def drawn(plan: Plan, plant_params, d: int) -> dict[str, float]:
    """Return the truth's drawn parameters of draw ``d``, by name."""
    return {name: float(getattr(plant_params, name)) * (1.0 + s * float(x))
            for (name, s), x in zip(plan.params, xi(plan, d))}


def point(plan: Plan, plant_params, model_params, d: int) -> dict:
    """Return the sweep point of draw ``d``: its index and seed, the truth and the model."""
    pt = {"draw": d, "seed": plan.seed}
    values = drawn(plan, plant_params, d)
    for name, _ in plan.params:
        pt[f"plant.{name}"] = values[name]
        pt[f"model.{name}"] = float(getattr(model_params, name))
    return pt


def points(plan: Plan, plant_params, model_params) -> list[dict]:
    """Return the sweep points of every draw of a plan, in draw order."""
    return [point(plan, plant_params, model_params, d) for d in range(plan.draws)]
