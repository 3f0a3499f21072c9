"""Which runs a config makes: one controller at one constraint level, at each sweep point.

:func:`plan_runs` gives each run its :class:`RunSpec` with its run key (:mod:`bench.sweep`),
the name its saved result goes by; :func:`config_hash` hashes the settings of them all,
for the output folder's stamp. :func:`sweep_keys` and :func:`figure_keys` are the keys a
sweep sets and those its figures are drawn against.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from bench import registry
from bench.config import ControllerConfig, ExperimentConfig
from bench.controllers import InputBounds
from bench.simulate import Trajectory


@dataclass(frozen=True)
class RunSpec:
    """One controller at one constraint level (at one sweep point, if the config has any).

    ``point`` is the sweep point, ``((key, value), ...)``, and ``key`` the run key (see
    :mod:`bench.sweep`), filled in by :func:`plan_runs`.
    """

    controller: ControllerConfig
    bounds: InputBounds
    point: tuple = ()
    key: str = ""

    @property
    def slug(self) -> str:
        """File-name stem of this run, with its run key when it has one."""
        stem = f"{self.controller.label}__{self.bounds.slug}"
        return f"{stem}__{self.key}" if self.key else stem


@dataclass
class RunResult:
    """A finished run: its trajectory (if it got one), its metric rows and wall time."""

    spec: RunSpec
    trajectory: Trajectory | None
    rows: list[dict] = field(default_factory=list)
    status: str = "ok"
    wall_s: float = 0.0
    traceback: str = ""
    qps: list | None = None
    resumed: bool = False  # read back from a saved run (``--resume``), not run now
    lost: bool = False  # failed for want of a worker process, not by itself: not saved
    saved: bool = False  # saved in its output folder already, by the worker that ran it
    other_code: bool = False  # resumed, but saved by other code (bench's or a plugin's)


def build_controller(cc: ControllerConfig):
    """Return a new controller object for a config entry."""
    cls = registry.get("controller", cc.name)  # a plugin's imported here, in any process
    return cls(params=cc.params, qp=cc.qp, qp_options=dict(cc.qp_options))


def plan(cfg: ExperimentConfig) -> list[RunSpec]:
    """Return the runs of one config: every controller at every constraint level."""
    return [RunSpec(c, b) for b in cfg.levels for c in cfg.controllers]


def plan_runs(cfg: ExperimentConfig) -> list[tuple[ExperimentConfig, RunSpec]]:
    """Return every run of the config, sweep points included, each with its run key.

    Without a ``[sweep]`` the runs are those of :func:`plan`; with one, every controller at
    every level at every point, point by point. A run's point keeps only the sweep keys
    that apply to it (its own controller's, the plant's and the model's), and a run met again at a
    later point (a controller the sweep does not vary) is the same run, with the same
    key, and is run once.
    """
    from bench import sweep

    out, seen = [], set()
    swept = sweep_keys(cfg)
    for point, c in (cfg.points or (((), cfg),)):
        resolved = c.resolved()
        given = dict(point)
        for spec in plan(c):
            key = sweep.run_key(resolved, spec.controller.label, spec.bounds.label)
            if key in seen:
                continue
            seen.add(key)
            own = []
            for k in swept:  # a key that a `cases` point leaves out: the value the run used
                if str(k).rpartition(".")[0] not in ("", "plant", "model",
                                                     spec.controller.label):
                    continue
                v = given[k] if k in given else sweep.value_of(resolved, k)
                if v is not sweep.UNSET:
                    own.append((k, v))
            out.append((c, RunSpec(spec.controller, spec.bounds, tuple(own), key)))
    return out


def config_hash(cfg: ExperimentConfig, pairs: Sequence) -> str:
    """Return a hash of the resolved settings of every run (``pairs = plan_runs(cfg)``)."""
    import hashlib
    import json

    keys = [spec.key for _, spec in pairs]
    return hashlib.sha256(json.dumps([cfg.name, keys]).encode()).hexdigest()[:16]


def sweep_keys(cfg: ExperimentConfig) -> list[str]:
    """Return the swept keys of a config, in the order of its ``[sweep]`` section."""
    return list(dict.fromkeys(k for point, _ in (cfg.points or ()) for k, _ in point))


def figure_keys(cfg: ExperimentConfig) -> list[str]:
    """Return the sweep keys the sweep figures are drawn against.

    Those of :func:`sweep_keys` but a robustness draw's index, seed and the model's
    parameters it holds at their nominal values (:mod:`bench.sampling`).
    """
    from bench.sampling import META_KEYS

    drawn = (cfg.raw or {}).get("robustness")
    held = {f"model.{n}" for n in (drawn.get("params") or {})} if isinstance(drawn, dict) \
        else set()
    return [k for k in sweep_keys(cfg) if k not in META_KEYS and k not in held]
