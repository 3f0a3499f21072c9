"""What the speed and hold studies share: the checks of a config before any run.

:mod:`bench.studies.speed` (``bench speed``) and :mod:`bench.studies.hold`
(``bench hold-study``) both study a config's MPC-FL at its own settings: each refuses a
config without one, a controller its plant rejects, a ``[sweep]``, and work past the
ceiling of ``bench run``.
"""

from __future__ import annotations

import dataclasses

from bench.config import ExperimentConfig
from bench.errors import ConfigError
from bench.experiments.check import _check_point


def _mpc_fl(cfg: ExperimentConfig):
    for cc in cfg.controllers:
        if cc.name == "mpc_fl":
            return cc
    raise ConfigError(cfg.source, "controller", "an mpc_fl controller to study",
                      [c.name for c in cfg.controllers])


def _builds(cfg: ExperimentConfig) -> None:
    """Build the config's controllers on its plant at each level, as ``bench run`` does.

    Sweep points too (a config ``bench run`` refuses is refused here), but not the output
    folder, which the studies do not write.
    """
    seen: set[str] = set()
    _check_point(cfg, None, None, seen)
    for (_, c), (where, keys) in zip(cfg.points, cfg.point_keys):
        _check_point(c, where, keys, seen)


def _within_ceiling(parts, option: str, value) -> None:
    """Refuse ``(runs, config)`` parts whose samples or RK4 sub-steps pass the ceiling.

    Raises
    ------
    ConfigError
        Naming ``option``, with the totals.
    """
    from bench import workload

    samples = substeps = 0
    for runs, c in parts:
        w = workload.estimate(dataclasses.replace(c, raw={}, points=()))
        samples += runs * w.samples_per_run
        substeps += runs * w.samples_per_run * w.substeps_per_sample_max
    if samples > workload.MAX_SAMPLES or substeps > workload.MAX_SUBSTEPS:
        raise ConfigError(option, "", f"a study of at most {workload.MAX_SAMPLES:.3g} samples "
                          f"and {workload.MAX_SUBSTEPS:.3g} RK4 sub-steps in all (the ceiling "
                          f"of bench run), not {samples:.3g} samples and {substeps:.3g} "
                          "sub-steps", value)


def _no_sweep(cfg: ExperimentConfig, verb: str) -> None:
    """Refuse a config with a ``[sweep]``: the study runs the config's own settings only."""
    if cfg.points:
        raise ConfigError(cfg.source, "sweep", f"a config without [sweep] (bench {verb} runs "
                          "the config's own settings, which no sweep point is; run one "
                          "point's settings as a config of its own)", show_got=False)
