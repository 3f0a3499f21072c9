"""The output folder: a guard, a lock, and one file per finished run.

:func:`guard_output` refuses a folder with another config's results (unless resumed or
overwritten); :func:`lock_output` keeps a second writer out while one writes; each
finished run is saved at once, atomically (:func:`_save_run`, ``runs/<key>.json``), and
read back by ``--resume`` (:func:`_load_run`). The stamp (``sweep.json``) lists the files
bench writes, which are all that ``--overwrite`` removes.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from bench.config import ExperimentConfig
from bench.errors import BenchError, ConfigError
from bench.experiments.plan import RunResult, RunSpec, figure_keys
from bench.experiments.runs import STATUS_RULES, _rows

# --- sweeps that survive: per-run files, resume, and a guard on the output folder ------------
#: The folder, under the output, with one file per finished run, named by its run key.
RUNS_DIR = "runs"
#: The file that says which config the folder's results come from.
STAMP = "sweep.json"
#: The data dictionaries beside ``metrics.csv`` and of the time series (:mod:`bench.schema`).
SCHEMA, TIMESERIES_SCHEMA = "metrics.schema.json", "timeseries.schema.json"
def guard_output(cfg: ExperimentConfig, out: Path, resume: bool, overwrite: bool,
                 config: str) -> None:
    """Refuse to write over results of another config unless told to.

    ``config`` is the config's :func:`config_hash`.

    Raises
    ------
    ConfigError
        When ``out`` holds results whose stamp names other settings (or results with
        no stamp), and neither ``resume`` nor ``overwrite`` is set.
    """
    import json

    if (out / "robust.json").exists():  # even with --overwrite: a study's, not a config's
        raise ConfigError(cfg.source, "experiment.output", "a folder that is not a bench "
                          f"robust study's ({out} holds its robust.json; give another "
                          "--out)", show_got=False)
    if resume or overwrite or not out.is_dir():
        return
    stamp = out / STAMP
    if stamp.exists():
        try:
            old = json.loads(stamp.read_text())
        except (OSError, ValueError):
            old = {}
        if old.get("config") == config:
            return
        what = f"those of {old.get('source', 'another config')} with other settings"
        if old.get("source") == str(cfg.source):
            what += " (the file was edited since, or --qp changed its runs)"
    elif (out / "metrics.csv").exists():
        what = "results without a stamp"
    else:
        return
    raise ConfigError(cfg.source, "experiment.output", f"a folder without another config's "
                      f"results ({out} holds {what}; pass --resume to reuse the runs that "
                      f"match, --overwrite to replace them, or another --out)", show_got=False)


#: The lock file that keeps a second writer out of an output folder while one writes there.
LOCK = ".bench.lock"
#: The sub-folders that bench writes files into (besides the output folder itself).
WRITTEN_DIRS = (RUNS_DIR, "timeseries", "qp", "figures")


def lock_output(out: Path, cfg: ExperimentConfig):
    """Take the output folder's lock (``<out>/.bench.lock``) and return its open file.

    The lock is an exclusive :func:`fcntl.flock` that the caller holds while it writes; the
    OS releases it when the process ends, however it ends, so a killed writer leaves no
    stale lock. Without ``fcntl`` (Windows) there is no lock and ``None`` is returned.

    Raises
    ------
    BenchError
        When another process holds the lock, naming its pid and when it started.
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not on POSIX
        return None
    import json
    import sys
    from datetime import datetime

    fh = open(out / LOCK, "a+")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        _refuse_locked(out, fh)
    fh.seek(0)
    fh.truncate()
    fh.write(json.dumps({"pid": os.getpid(), "started": datetime.now().isoformat(
        timespec="seconds"), "command": sys.argv, "config": str(cfg.source)}) + "\n")
    fh.flush()
    return fh


def check_unlocked(out: Path) -> None:
    """Refuse, before anything is printed or written, a folder another bench writes in.

    A look only (a shared lock tried and let go at once); :func:`lock_output`, which takes
    the lock, still decides. Nothing is created.

    Raises
    ------
    BenchError
        As :func:`lock_output`.
    """
    try:
        import fcntl

        fh = open(Path(out) / LOCK)
    except (ImportError, OSError):  # no lock file, no folder, not POSIX: nobody writes
        return
    with fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            _refuse_locked(out, fh)


def _refuse_locked(out: Path, fh) -> None:
    """Raise the one-line error of a folder whose lock another process holds."""
    import json

    fh.seek(0)
    try:
        other = json.loads(fh.read())
    except ValueError:
        other = {}
    fh.close()
    raise BenchError(f"{out}: another bench process (pid {other.get('pid', '?')}, started "
                     f"{other.get('started', '?')}) is writing here; wait for it, or use "
                     f"another --out") from None


def _clean_partials(out: Path) -> None:
    """Remove bench's temporary files that a killed writer left (``.*.bench.tmp``).

    Only in the folders bench writes (the output folder, ``runs/``, ``timeseries/``,
    ``qp/``), and only with the folder's lock held, so that no live writer's file goes.
    """
    from bench.results import TMP_SUFFIX

    for sub in (".", *WRITTEN_DIRS):
        if (out / sub).is_dir():
            for p in (out / sub).glob(f".*{TMP_SUFFIX}"):
                p.unlink(missing_ok=True)


def _planned_files(cfg: ExperimentConfig, pairs: Sequence, record_qp: bool,
                   curves: bool = False) -> list[str]:
    """Return the files (relative to the output folder) that a sweep of ``pairs`` writes."""
    files = ["metrics.csv", "metrics.meta.json", SCHEMA]
    if cfg.timeseries:
        files.append(TIMESERIES_SCHEMA)
    for c, spec in pairs:
        files.append(f"{RUNS_DIR}/{spec.key}.json")
        if (curves or cfg.plots and not cfg.points) and not c.timeseries:
            files.append(f"{RUNS_DIR}/{spec.key}{CURVES}")
        if c.timeseries:
            files.append(f"timeseries/{spec.slug}.csv")
        if record_qp:
            files.append(f"qp/{spec.slug}.npz")
    if cfg.plots and not cfg.points:
        files += [f"{cfg.name}__{b.slug}.png" for b in cfg.levels]
    if cfg.plots and cfg.points:
        from bench.plots import SWEEP_METRICS  # drawn next, in this process

        for metric, *_ in SWEEP_METRICS:
            files.append(f"figures/sweep_{metric}.png")
            if len(figure_keys(cfg)) == 2:
                files.append(f"figures/sweep_{metric}_heatmap.png")
    return files


def _recorded_files(out: Path, old: dict) -> list[str]:
    """Return the files that the folder's stamp ``old`` says bench wrote there.

    A stamp written before the stamp listed them (no ``files``) implies them from the saved
    runs (``runs/*.json``, each naming its key and slug) and the experiment's name.
    """
    import json

    if isinstance(old.get("files"), list):
        return [str(f) for f in old["files"]]
    files = ["metrics.csv", "metrics.meta.json", SCHEMA, TIMESERIES_SCHEMA]
    for p in (out / RUNS_DIR).glob("*.json"):
        try:
            rec = json.loads(p.read_text())
            key, slug = str(rec["key"]), str(rec["run"])
        except (OSError, ValueError, KeyError, TypeError):
            continue
        files += [f"{RUNS_DIR}/{p.name}", f"timeseries/{slug}.csv", f"qp/{slug}.npz"]
        parts = slug.rsplit("__", 2)
        if "name" in old and len(parts) == 3 and parts[2] == key:
            files.append(f"{old['name']}__{parts[1]}.png")
    return files


def _remove_recorded(out: Path, files: Sequence[str]) -> None:
    """Remove the listed files (bench's own) from the output folder, and nothing else.

    Only paths inside the folder, and of the shapes bench writes: a listed file of another
    shape is not bench's, whatever the folder's record says (a record edited by hand, or
    another tool's), and stays.
    """
    shapes = re.compile(r"(metrics\.csv|metrics\.meta\.json|(metrics|timeseries)\.schema\.json|"
                        r"[^/]+__[^/]+\.png|"
                        rf"{RUNS_DIR}/[0-9a-f]+(\.json|{re.escape(CURVES)})|"
                        r"timeseries/[^/]+__[^/]+\.csv|qp/[^/]+__[^/]+\.npz|"
                        r"figures/sweep_[a-z0-9_]+\.png)")
    root = out.resolve()
    for f in files:
        p = (out / f).resolve()
        if root not in p.parents or p.name in (STAMP, LOCK):  # never outside the folder
            continue
        if shapes.fullmatch(p.relative_to(root).as_posix()):
            p.unlink(missing_ok=True)


def _save_run(out: Path, cfg: ExperimentConfig, res: RunResult, plant,
              figures: bool = False) -> None:
    """Write a finished run's time series (if configured), then its rows.

    With ``figures`` (the sweep draws figures) and no time series, the curves a figure
    needs go to ``runs/<key>.curves.npz``, so that a resumed run is drawn too. The rows
    last, so that a run counts as done only when all its files are in place. The record
    names the code that made it (:func:`bench.registry.runs_code_key`) and the config's
    engine setting, for a reader that reuses only what this code would make now.
    """
    import json

    from bench import registry
    from bench import results as res_io

    if cfg.timeseries and res.trajectory is not None:
        res_io.write_timeseries(out / "timeseries" / f"{res.spec.slug}.csv", res.trajectory,
                                plant, res.spec.bounds)
    elif figures and res.trajectory is not None:
        tr = res.trajectory

        def write(p):
            with open(p, "wb") as fh:
                np.savez(fh, t=tr.t, y=tr.y, u=tr.u)

        res_io.atomic_write(out / RUNS_DIR / f"{res.spec.key}{CURVES}", write)
    record = {"key": res.spec.key, "run": res.spec.slug, "status": res.status,
              "wall_s": res.wall_s, "rows": res.rows,
              "has_timeseries": bool(cfg.timeseries and res.trajectory is not None),
              "status_rules": STATUS_RULES, "code": registry.runs_code_key(_names(cfg, res.spec)),
              "engine": cfg.engine}
    res_io.atomic_write(out / RUNS_DIR / f"{res.spec.key}.json",
                        lambda p: p.write_text(json.dumps(record, default=float)))


#: How the file with a run's curves for its figure ends (``runs/<key>.curves.npz``).
CURVES = ".curves.npz"


def _load_run(out: Path, cfg: ExperimentConfig, spec: RunSpec, plant,
              figures: bool = False, record_qp: bool = False,
              code: str | None = None) -> RunResult | None:
    """Return the saved result of a run, or ``None`` if it has none (or a damaged one).

    What the run key does not cover (the experiment's name, the file names, the sweep
    columns) is taken from the current config, as a fresh run would write it. A run is not
    done when it lacks what the current config wants written: a time series the config
    wants (saved while ``timeseries`` was false, or its file gone), or, with ``figures``,
    the curves its figure needs, or with ``record_qp`` its recorded QPs; nor when its rows
    are not one per output (damaged); nor when it was saved under older status rules
    (:data:`STATUS_RULES`), whose statuses would not say what a fresh run's say. With
    ``code`` (a :func:`bench.registry.runs_code_key`), a run saved by other code or under
    another ``experiment.engine`` setting is not done either (``bench compare``'s reuse;
    ``--resume`` trusts the run key alone).
    """
    import json

    path = out / RUNS_DIR / f"{spec.key}.json"
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    rows = record.get("rows") if isinstance(record, dict) else None
    if not isinstance(record, dict) or record.get("key") != spec.key or \
            not isinstance(rows, list) or len(rows) != len(plant.output_names) or \
            not all(isinstance(r, dict) for r in rows):
        return None
    if record.get("status_rules") != STATUS_RULES:  # its status says what it said then
        return None
    if code is not None and (record.get("code"), record.get("engine")) != (code, cfg.engine):
        return None
    if record_qp and not (out / "qp" / f"{spec.slug}.npz").exists() and \
            not str(record.get("status", "")).startswith("failed"):
        return None  # its recorded QPs were asked for and are not there
    ts = out / "timeseries" / f"{spec.slug}.csv"
    ran = not str(record.get("status", "")).startswith("failed")  # it has a trajectory
    if cfg.timeseries and ran and not (record.get("has_timeseries") and ts.exists()):
        return None
    if figures and ran and not ts.exists() and not _curves_readable(
            out / RUNS_DIR / f"{spec.key}{CURVES}", plant.n_y, plant.n_u):
        return None  # its figure's curves are missing or damaged: it runs again
    from bench.results import METRIC_COLUMNS

    fresh = _rows(cfg, spec, plant, None, "ok")
    rows = []
    for old, new in zip(record["rows"], fresh):
        # the fresh row, with the saved run's metrics and results over it (a result it
        # lacks, from a column added since, keeps the fresh default)
        row = new | {k: v for k, v in old.items()
                     if k in METRIC_COLUMNS and (k not in new or k in _RESULT_KEYS)}
        row["timeseries"] = f"timeseries/{spec.slug}.csv" if cfg.timeseries and \
            record.get("has_timeseries") else ""
        rows.append(row)
    status = record.get("status", "ok")
    from bench import registry

    return RunResult(spec, None, rows, status, float(record.get("wall_s", 0.0)), resumed=True,
                     other_code=record.get("code") != registry.runs_code_key(_names(cfg, spec)))


def _names(cfg: ExperimentConfig, spec) -> set:
    """Return the ``(kind, name)`` of a run's plant and controller (its plugins' key)."""
    return {("plant", cfg.plant), ("controller", spec.controller.name)}


def _curves_readable(path: Path, n_y: int, n_u: int) -> bool:
    """Whether ``path`` is a whole curves file of :func:`_save_run` for this plant.

    ``t`` the sample times (at least one, finite, increasing), ``y`` a row of ``n_y``
    outputs at each, ``u`` a row of ``n_u`` inputs per interval (one fewer, or fewer still
    for a run that diverged); anything else (empty, mis-shaped, not a zip) is a miss, and
    the run runs again.
    """
    try:
        with np.load(path) as z:
            t, y, u = z["t"], z["y"], z["u"]
    except Exception:  # noqa: BLE001 - missing, truncated, not a zip, not ours: a miss
        return False
    return (t.ndim == 1 and t.size >= 1 and bool(np.all(np.isfinite(t)))
            and bool(np.all(np.diff(t) > 0)) and y.shape == (t.size, n_y)
            and u.ndim == 2 and u.shape[1] == n_u and u.shape[0] < t.size)


#: Row entries that are results of the run (kept from a saved run on resume); the others
#: (names, labels, sweep values) are rebuilt from the current config.
_RESULT_KEYS = frozenset({"status", "qp_failures", "qp_max_iter_hits", "qp_inaccurate",
                          "fallbacks", "diverged_at_s", "timeseries"})
