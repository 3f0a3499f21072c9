"""Result files: one column schema, and writes that never leave half a file behind.

Every file is written to a temporary name in its destination folder and moved
into place with :func:`os.replace`, which is atomic on POSIX and Windows: an
interrupted run leaves either the old file or the new one, never a torn one.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import tempfile
from collections.abc import Callable
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path

import numpy as np
import pandas as pd

#: Columns of ``metrics.csv``, one row per (run, output), and their dtypes.
METRIC_COLUMNS: dict[str, str] = {
    "experiment": "string",
    "plant": "string",
    "controller": "string",
    "qp": "string",
    "constraint": "string",
    "output": "string",
    "fl_hold": "string",
    "dt": "float64",
    "rise_time_s": "float64",
    "settling_time_s": "float64",
    "overshoot": "float64",  # in the output's unit (rad), as in the paper's tables
    "u_min": "float64",
    "u_max": "float64",
    "u_bound_share": "float64",
    "u_clip_share": "float64",
    "rmse": "float64",
    "y_final": "float64",
    "qp_failures": "int64",  # samples where the QP back end failed (previous input kept)
    "qp_max_iter_hits": "int64",  # samples where it stopped at its iteration cap
    "qp_inaccurate": "int64",  # samples where its solution missed the QP's KKT test (not capped)
    "fallbacks": "int64",  # samples where the controller's method failed, a slower one answered
    "diverged_at_s": "float64",  # when the state left the envelope (NaN: it did not)
    "status": "string",
    "run_key": "string",  # hash of the run's resolved settings (bench.sweep.run_key)
    "timeseries": "string",
    # the only columns that differ between two runs of the same config:
    "engine": "string",  # what ran the loop: compiled, python or python-objects (bench.engine)
    "compile_s": "float64",  # seconds compiling the loop or loading it from the disk cache
    "compute_time_s": "float64",
    "compute_per_step_us": "float64",  # median
    "compute_p90_us": "float64",
}

#: The columns that differ between two runs of the same config (times, not results).
RUN_DEPENDENT = ("compile_s", "compute_time_s", "compute_per_step_us", "compute_p90_us")

PACKAGES = ("bench", "numpy", "scipy", "control", "qpsolvers", "osqp", "proxsuite", "pandas",
            "matplotlib", "typer", "pydantic", "numba")


#: How the temporary files of :func:`atomic_write` end.
TMP_SUFFIX = ".bench.tmp"


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then move it into place.

    The temporary file is named ``.<name>.<pid>.<random>.bench.tmp`` (:data:`TMP_SUFFIX`),
    so that bench's own leftovers can be told from anyone else's ``*.tmp`` files.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=_tmp_prefix(path.name, os.getpid()), suffix=TMP_SUFFIX,
                               dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp_path, 0o666 & ~umask)  # mkstemp makes it private; results are for sharing
    try:
        write(tmp_path)
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def check_destination(path: Path, option: str, folder: bool = True, source=None) -> None:
    """Refuse, before any work, a destination that cannot be written.

    ``path`` is to be a folder (``folder``) or a file; it may not exist yet. An empty path,
    an existing file where a folder is wanted, a folder where a file is wanted, a path
    inside an existing file, one the file system cannot hold (a part longer than its
    ``NAME_MAX``), one under a folder that cannot be written, or a file whose folder does
    not exist (a folder's missing parents are made; a file's are not) is refused.

    Raises
    ------
    ConfigError
        Naming ``option`` (e.g. ``--out``; in config file ``source``, if given) and what
        was expected.
    """
    from bench.errors import ConfigError

    def refuse(expected):
        if source is None:
            raise ConfigError(option, "", expected, str(path))
        raise ConfigError(source, option, expected, str(path))

    what = "a folder (or a path to create one at)" if folder else "a file path"
    if not str(path).strip():
        refuse(f"{what}, not an empty one")
    why = unreachable(path)
    if why:
        refuse(f"{what} the file system can hold ({why})")
    path = Path(path)
    for p in (path, *path.parents):
        exists, is_dir = p.exists(), p.is_dir()
        if not exists:
            continue
        if p == path and is_dir != folder:
            refuse(f"{what}, not an existing {'folder' if is_dir else 'file'}")
        if p != path and not is_dir:
            refuse(f"{what}, not a path inside the existing file {p}")
        if not folder and p not in (path, path.parent):
            refuse(f"{what} in an existing folder ({path.parent} is not one)")
        if not os.access(p if is_dir else p.parent, os.W_OK):
            refuse(f"{what} under a folder that can be written ({p} cannot: read-only, or "
                   "not this user's)")
        return


def unreachable(path) -> str:
    """Return why no file system can hold ``path`` (empty if one may).

    A NUL byte (``Path.exists`` says False, the first write raises), or a part the file
    system refuses (``ENAMETOOLONG``, ...), found by looking at it and at its parents.
    """
    if "\0" in str(path):
        return "a NUL byte"
    try:
        for p in (Path(path), *Path(path).parents):
            p.exists()
    except OSError as exc:
        return exc.strerror or str(exc)
    return ""


def _tmp_prefix(name: str, pid: int) -> str:
    return f".{name}.{pid}."


#: The largest process id, for the longest temporary name (Linux allows up to 2**22).
_PID_MAX = 2**22


def temporary_name(name: str) -> str:
    """Return the longest temporary name :func:`atomic_write` gives a file called ``name``.

    ``.<name>.<pid>.<random>.bench.tmp``: the prefix and suffix it gives mkstemp, the
    largest pid, and the 8 random characters of :mod:`tempfile`. It is longer than
    ``name`` and must fit the file system too.
    """
    return f"{_tmp_prefix(name, _PID_MAX)}{'x' * 8}{TMP_SUFFIX}"


def metrics_frame(rows: list[dict]) -> pd.DataFrame:
    """Return ``rows`` as a frame with the schema's columns and dtypes.

    A sweep's parameters (keys such as ``mpc_fl.p``) follow as further columns.
    """
    extra = list(dict.fromkeys(k for r in rows for k in r if k not in METRIC_COLUMNS))
    df = pd.DataFrame(rows, columns=list(METRIC_COLUMNS) + extra)
    return df.astype(METRIC_COLUMNS)


def write_metrics(path: Path, rows: list[dict]) -> pd.DataFrame:
    """Write ``metrics.csv`` atomically and return the frame."""
    df = metrics_frame(rows)
    atomic_write(path, lambda p: df.to_csv(p, index=False, float_format="%.10g"))
    return df


def read_metrics(path: Path) -> pd.DataFrame:
    """Read a ``metrics.csv`` with the schema's dtypes."""
    df = pd.read_csv(path, dtype={k: v for k, v in METRIC_COLUMNS.items() if v == "string"})
    return df.astype({k: v for k, v in METRIC_COLUMNS.items() if k in df.columns})


def write_timeseries(path: Path, traj, plant) -> None:
    """Write one run's trajectory as CSV: a row per sample, inputs NaN on the last row."""
    n = len(traj.t)
    cols = {"t": traj.t}
    for i, s in enumerate(plant.state_names):
        cols[s] = traj.x[:, i]
    for i, s in enumerate(plant.output_names):
        cols[f"y_{s}"] = traj.y[:, i]
    pad = np.full(n - len(traj.u), np.nan)
    for i, s in enumerate(plant.input_names):
        cols[f"{s}_cmd"] = np.concatenate([traj.u_cmd[:, i], pad])
        cols[s] = np.concatenate([traj.u[:, i], pad])
        cols[f"v_{s}"] = np.concatenate([traj.v[:, i], pad])
        cols[f"{s}_law_min"] = np.concatenate([traj.u_law_lo[:, i], pad])
        cols[f"{s}_law_max"] = np.concatenate([traj.u_law_hi[:, i], pad])
        cols[f"{s}_clip_share"] = np.concatenate([traj.clip_share[:, i], pad])
    cols["compute_us"] = np.concatenate([traj.compute_s * 1e6, pad])
    cols["qp_iterations"] = np.concatenate([traj.qp_iterations.astype(float), pad])
    df = pd.DataFrame(cols)
    atomic_write(path, lambda p: df.to_csv(p, index=False, float_format="%.10g"))


def _git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=5, cwd=Path(__file__).parent)
        return out.stdout.strip() or None if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def versions() -> dict[str, str | None]:
    """Return the installed versions of the packages that shape the results."""
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def write_metadata(path: Path, config: dict, extra: dict | None = None) -> None:
    """Write the run's metadata: machine, versions, git commit, UTC time, resolved config."""
    meta = {
        "utc_time": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "git_commit": _git_commit(),
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "python": platform.python_version(), "cpu_count": os.cpu_count()},
        "versions": versions(),
        "config": config,
    }
    meta.update(extra or {})
    atomic_write(path, lambda p: p.write_text(json.dumps(meta, indent=2, default=str) + "\n"))
