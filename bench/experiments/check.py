"""Every controller built once before any run, so that a bad setting fails first.

:func:`check` builds each distinct controller of the config, and of every sweep point, on
its model at each level, and refuses what the plant rejects with a one-line error naming
the entry (or the sweep key that set the value); under ``engine = "compiled"`` a run
without a compiled form is refused too.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from bench import engine, registry
from bench.config import ControllerConfig, ExperimentConfig, require_members
from bench.errors import ConfigError, DerivationError, quiet_checks
from bench.experiments.plan import build_controller
from bench.experiments.pool import _pin_blas_threads
from bench.experiments.runs import model_of
from bench.plants.base import RUN_NEEDS, lacking

#: Fewest sweep points checked in worker processes (fewer: here, faster than a pool starts).
#: 2,016 points: 2.5 s here, 1.6 s in two workers; 1,100 points: 2.9 s here, 3.5 s there.
PARALLEL_POINTS = 2000
#: Most points in one task of a check in workers (the progress moves a task at a time).
CHUNK_POINTS = 32


@quiet_checks
def check(cfg: ExperimentConfig, out: Path | None = None,
          progress: Callable[[int, int], None] | None = None, jobs: int = 1) -> None:
    """Build every controller on the plant once, so that a bad setting fails before any run.

    With a sweep, every point's controllers are built too (each distinct one once), and a
    failure names the sweep key that set the value; ``progress(done, total)`` is called as
    each point is checked. With ``jobs > 1`` and at least :data:`PARALLEL_POINTS` points
    that build a controller no earlier point builds, those are checked in that many worker
    processes (:func:`_check_in_workers`); the error raised is the same, that of the first
    point in the config's order that fails.

    Raises
    ------
    ConfigError
        Naming the controller entry (or sweep key) whose settings the plant rejects, or an
        output path (``out``, that is ``--out``, else ``experiment.output``) in a file.
    """
    from bench.results import check_destination

    _pin_blas_threads()  # it builds every controller: a small solve on two BLAS threads
    # that another process holds took 6 ms instead of 10 us
    key = "experiment.output" if out is None else "--out"
    check_destination(cfg.output if out is None else out, key, source=cfg.source)
    if out is not None:  # the config checked its names against its own folder's file system
        from bench.config import _check_name_lengths

        _check_name_lengths(cfg.source, cfg.name, cfg.controllers, cfg.levels, Path(out))
    seen: set[str] = set()
    _check_point(cfg, None, None, seen)
    points = [(c, where, keys) for (_, c), (where, keys) in zip(cfg.points, cfg.point_keys)]
    there = _new_builds(points, seen) if jobs > 1 and len(points) >= PARALLEL_POINTS else []
    if len(there) >= PARALLEL_POINTS:
        _check_in_workers(points, there, seen, jobs, progress)
        return
    for j, (c, where, keys) in enumerate(points):
        _check_point(c, where, keys, seen)
        if progress is not None:
            progress(j + 1, len(points))


def _signature(c: ExperimentConfig, cc: ControllerConfig) -> str:
    """Return what tells a built controller apart: its settings and the model it is on."""
    return repr((c.model_params, cc))


def _signatures(c: ExperimentConfig) -> list[str]:
    """Return the signatures of a point's controllers (:func:`_signature`)."""
    return [_signature(c, cc) for cc in c.controllers]


def _new_builds(points: list, seen: set[str]) -> list[int]:
    """Return the points that build a controller no point before them builds."""
    known, out = set(seen), []
    for j, (c, _, _) in enumerate(points):
        new = set(_signatures(c)) - known
        if new:
            out.append(j)
            known |= new
    return out


def _check_in_workers(points: list, there: list[int], seen: set[str], jobs: int,
                      progress: Callable[[int, int], None] | None) -> None:
    """Check sweep points in ``jobs`` worker processes; raise the first point's error.

    The points that build a controller no earlier point builds (``there``) go to the
    workers, :data:`CHUNK_POINTS` a task; the others (a board's draws, which perturb the
    truth and not the model) are checked here, where their builds are skipped as in a
    check in one process. The error raised is that of the first point in the config's
    order that fails, wherever it was found. What the workers computed on the way (the
    Laguerre Gramians, :mod:`bench.memo`) comes back to this process, whose pool of run
    workers starts with it: a point's run does not compute it again. A task that could
    not be done there is done here (:func:`~bench.experiments.pool.map_in_workers`).
    """
    import pickle

    from bench import memo
    from bench.experiments.pool import map_in_workers

    chunks = [there[i:i + CHUNK_POINTS] for i in range(0, len(there), CHUNK_POINTS)]
    calls = [(pickle.dumps([(j, *points[j]) for j in chunk]),) for chunk in chunks]
    errors: dict[int, ConfigError] = {}
    done = 0

    def finished(k, got):
        """Take task ``k``'s result; stop at its error: the tasks come in the points' order."""
        nonlocal done
        failed, entries = got
        memo.seed(entries)
        done += len(chunks[k])
        if failed is not None:
            errors.setdefault(*failed)
        if progress is not None:
            progress(done, len(points))
        return failed is not None
    map_in_workers(_check_chunk, calls, jobs, finished)
    for j in there:
        seen.update(_signatures(points[j][0]))  # built there: skipped here
    at_workers = set(there)
    for j, (c, where, keys) in enumerate(points):
        if errors and j > min(errors):
            break
        if j in at_workers:
            continue
        try:
            _check_point(c, where, keys, seen)
        except ConfigError as exc:
            errors[j] = exc
            break
        done += 1
        if progress is not None:
            progress(done, len(points))
    if errors:
        raise errors[min(errors)]


@quiet_checks
def _check_chunk(blob: bytes) -> tuple[tuple[int, ConfigError] | None, bytes]:
    """Check pickled ``(index, config, where, keys)`` points in turn, up to the first error.

    Returns ``(index, error)`` of that one (or ``None``) and the memo entries computed
    meanwhile.
    """
    import pickle

    from bench import memo

    _pin_blas_threads()
    memo.journal()
    seen: set[str] = set()
    for j, c, where, keys in pickle.loads(blob):
        try:
            _check_point(c, where, keys, seen)
        except ConfigError as exc:
            return (j, exc), memo.journaled()
    return None, memo.journaled()


def _check_point(cfg: ExperimentConfig, where: str | None, keys: dict | None,
                 seen: set[str]) -> None:
    """Build each controller of one point on its model, skipping those built before."""
    from bench import sweep

    try:
        plant = cfg.make_plant()
        model = cfg.make_model()  # what the controllers are built on (the plant, without one)
    except Exception as exc:  # noqa: BLE001 - a plugin's plant that cannot be made, in a line
        raise ConfigError(cfg.source, "plant.name", f"a plant that can be made with these "
                          f"settings ({type(exc).__name__}: {' '.join(str(exc).split())})",
                          show_got=False) from None
    require_members(cfg.source, cfg.plant, plant, RUN_NEEDS)
    for i, cc in enumerate(cfg.controllers):
        sig = _signature(cfg, cc)
        if sig in seen:
            continue
        seen.add(sig)
        needs = getattr(registry.get("controller", cc.name), "plant_needs", ())
        missing = lacking(model, needs)
        for b in {b.label: b for b in cfg.levels}.values():
            try:
                build_controller(cc).reset(model, cfg.dt, b)
            except DerivationError as exc:  # a symbolic plant (bench.symbolic)
                raise ConfigError(cfg.source, "plant.name", f"a plant whose model gives "
                                  f"what {cc.name} (controller[{i}]) needs ({exc})",
                                  cfg.plant) from None
            except AttributeError as exc:
                if missing:
                    break  # a member the controller needs: said below
                raise ConfigError(cfg.source, f"controller[{i}]", f"a controller that can be "
                                  f"set up on plant {cfg.plant!r} (AttributeError: "
                                  f"{' '.join(str(exc).split())})", show_got=False) from None
            except Exception as exc:  # noqa: BLE001 - a bad setting, or a plugin's failure
                why = str(exc) if isinstance(exc, (ValueError, TypeError, MemoryError,
                                                   np.linalg.LinAlgError)) else \
                    f"{type(exc).__name__}: {exc}"
                key, expected, got, show = f"controller[{i}]", \
                    f"settings that fit plant {cfg.plant!r} ({' '.join(why.split())})", None, \
                    False
                if isinstance(exc, ValueError) and len(exc.args) == 3:
                    k, expected, got = exc.args  # (key, expected, got) from a parameter check
                    key, show = f"controller[{i}].{k}", True
                if keys:
                    skey = sweep.sweep_key_of(key, keys) or next(
                        (v for p, v in keys.items() if p.startswith(f"controller[{i}].")
                         or p.startswith(("plant.", "model."))), None)
                    if skey is not None:
                        key = f"{where}.{skey}"
                raise ConfigError(cfg.source, key, expected, got, show_got=show) from None
        if missing:
            raise ConfigError(cfg.source, f"controller[{i}]", f"a plant with "
                              f"{', '.join(missing)}, which {cc.name} needs (plant "
                              f"{cfg.plant!r} lacks it)", show_got=False)
        if "equilibrium()" in needs:  # SDRE, MPC-JL: the run starts from it
            _check_equilibrium(cfg, model, cc, where, keys)
        if cfg.engine == "compiled":
            _check_compiled(cfg, plant, cc, i)


def _check_equilibrium(cfg: ExperimentConfig, model, cc: ControllerConfig,
                       where: str | None, keys: dict | None) -> None:
    """Refuse a reference the model cannot hold at rest, for a controller built about it.

    A symbolic plant finds its equilibrium by a root solve that can fail (no equilibrium
    there): otherwise every run of that controller failed at its first sample, each saying
    so in its status, and the sweep reported nothing wrong with the config.
    """
    from bench import sweep

    try:
        model.equilibrium(cfg.reference)
    except Exception as exc:  # noqa: BLE001 - a plugin's failure, in a line
        key, expected, got = "reference.y", f"a reference the model of plant {cfg.plant!r} " \
            f"can hold at rest, which {cc.name} needs ({' '.join(str(exc).split())})", \
            cfg.reference
        if isinstance(exc, ValueError) and len(exc.args) == 3:
            key, expected, got = exc.args
            expected = f"{expected}, which {cc.name} needs"
        if keys:
            skey = sweep.sweep_key_of(key, keys)
            if skey is not None:
                key = f"{where}.{skey}"
        raise ConfigError(cfg.source, key, expected, got) from None


def _check_compiled(cfg: ExperimentConfig, plant, cc: ControllerConfig, i: int) -> None:
    """Refuse ``engine = "compiled"`` for a controller (or plant) without a compiled form."""
    from bench.kernels.base import NoCompiledForm

    for b in {b.label: b for b in cfg.levels}.values():
        try:
            engine.compiled_form(plant, build_controller(cc), b, cfg.reference, cfg.dt,
                                 model_of(cfg))
        except NoCompiledForm as exc:
            raise ConfigError(cfg.source, "experiment.engine", f"a run with a compiled form "
                              f"for engine = 'compiled' (controller[{i}]: {exc}); 'auto' runs "
                              f"it on the Python engine", "compiled") from None
        except Exception as exc:  # noqa: BLE001 - its set-up (at x0, the reference) fails
            raise ConfigError(cfg.source, f"controller[{i}]", f"a run that can be set up on "
                              f"plant {cfg.plant!r} ({type(exc).__name__}: "
                              f"{' '.join(str(exc).split())})"[:400], show_got=False) from None
