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
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # pandas is imported where a table is made: a worker saving runs needs none
    import pandas as pd

#: Columns of ``metrics.csv``, one row per (run, output), and their dtypes.
METRIC_COLUMNS: dict[str, str] = {
    "experiment": "string",
    "plant": "string",
    "controller": "string",
    "qp": "string",  # the QP back end; empty for a controller that solves no QP
    "constraint": "string",
    "output": "string",
    # the input paired with the output (the i-th; the last for outputs beyond the inputs),
    # whose observed range (u_min, u_max, shares) and bounds (u_lower, u_upper) the row gives
    "input": "string",
    "u_lower": "float64",  # its lower bound (-inf: none), in the input's unit
    "u_upper": "float64",  # its upper bound (inf: none)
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
#: The temporary files of :func:`atomic_write` being written now in this process (a worker
#: stopped by SIGTERM removes them, :func:`bench.experiments.pool._start_worker`).
WRITING: set[Path] = set()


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
    WRITING.add(tmp_path)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_path, 0o666 & ~umask)  # mkstemp makes it private; results are to share
        write(tmp_path)
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise
    finally:
        WRITING.discard(tmp_path)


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

    A sweep's parameters (keys such as ``mpc_fl.p``) follow as further columns, each typed
    by the values the config gave it (:func:`sweep_dtype`): ``mpc_fl.N = [3, 4]`` stays an
    integer column (``Int64``, empty where the key does not apply to the row's run), not
    ``3.0``. A list value (one per input) is written as JSON text.
    """
    extra = list(dict.fromkeys(k for r in rows for k in r if k not in METRIC_COLUMNS))
    rows = [r | {k: json.dumps(r[k]) for k in extra if isinstance(r.get(k), (list, tuple))}
            for r in rows] if extra else rows
    types = {k: sweep_dtype([r.get(k) for r in rows]) for k in extra}  # before pandas
    import pandas as pd

    df = pd.DataFrame(rows, columns=list(METRIC_COLUMNS) + extra)  # makes 3 and NaN floats
    return df.astype(METRIC_COLUMNS | types)


def sweep_dtype(values) -> str:
    """Return the dtype of a sweep column from its values (missing ones ignored).

    ``boolean`` if all are booleans, ``Int64`` (nullable) if all are integers, ``float64``
    if all are numbers, else ``string``.
    """
    import pandas as pd

    vals = [v for v in values if v is not None and not (isinstance(v, float) and v != v)
            and v is not pd.NA]
    if vals and all(isinstance(v, (bool, np.bool_)) for v in vals):
        return "boolean"
    if all(isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))
           for v in vals):
        return "Int64"
    if all(isinstance(v, (int, float, np.integer, np.floating)) for v in vals):
        return "float64"
    return "string"


def write_metrics(path: Path, rows: list[dict]) -> pd.DataFrame:
    """Write ``metrics.csv`` atomically and return the frame."""
    df = metrics_frame(rows)
    atomic_write(path, lambda p: df.to_csv(p, index=False, float_format="%.10g"))
    return df


#: The dtype of each type of a table schema (``metrics.schema.json``, :mod:`bench.schema`).
SCHEMA_DTYPES = {"string": "string", "number": "float64", "integer": "Int64",
                 "boolean": "boolean"}


def read_metrics(path: Path) -> pd.DataFrame:
    """Read a ``metrics.csv`` with the schema's dtypes.

    A sweep column gets the type its ``metrics.schema.json`` beside it gives (an integer
    key stays an integer); without that file, what pandas infers.
    """
    import pandas as pd

    df = pd.read_csv(path, dtype={k: v for k, v in METRIC_COLUMNS.items() if v == "string"})
    types = {k: v for k, v in METRIC_COLUMNS.items() if k in df.columns}
    schema = Path(path).with_name("metrics.schema.json")
    try:
        fields = json.loads(schema.read_text())["fields"]
        types |= {f["name"]: SCHEMA_DTYPES[f["type"]] for f in fields
                  if f["name"] in df.columns and f["name"] not in METRIC_COLUMNS}
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return df.astype(types)


def write_timeseries(path: Path, traj, plant, bounds=None) -> None:
    """Write one run's trajectory as CSV: a row per sample time, the end ``t_n`` included.

    Row ``k < n`` is the sample at ``t_k`` and the control interval ``[t_k, t_{k+1}]``
    after it; the last row (``t_n``) is the end of the run, with no controller step
    (``controller_step`` 0, ``compute_us`` and ``qp_iterations`` 0). Its input columns
    repeat the last interval's, the values held up to ``t_n`` (zero-order hold), so that no
    row has a gap. Each output's reference (``r_<output>``) and each input's bounds
    (``<input>_lower``, ``<input>_upper``; infinite where there is none) are columns too.
    Every column is described in ``timeseries.schema.json`` (:mod:`bench.schema`).
    """
    n = len(traj.t)
    k = len(traj.u)

    def held(a):  # the per-interval values, the last one held to t_n
        a = np.asarray(a)
        return np.concatenate([a, np.repeat(a[-1:], n - k, axis=0)]) if k else \
            np.full(n, np.nan)

    ref = np.broadcast_to(np.asarray(traj.r, float), (len(plant.output_names),))
    lo, hi = ((-np.inf,) * plant.n_u, (np.inf,) * plant.n_u) if bounds is None else \
        (bounds.u_min, bounds.u_max)
    cols = {"t": traj.t}
    for i, s in enumerate(plant.state_names):
        cols[s] = traj.x[:, i]
    for i, s in enumerate(plant.output_names):
        cols[f"y_{s}"] = traj.y[:, i]
        cols[f"r_{s}"] = np.full(n, ref[i])
    for i, s in enumerate(plant.input_names):
        cols[f"{s}_cmd"] = held(traj.u_cmd[:, i])
        cols[s] = held(traj.u[:, i])
        cols[f"v_{s}"] = held(traj.v[:, i])
        cols[f"{s}_law_min"] = held(traj.u_law_lo[:, i])
        cols[f"{s}_law_max"] = held(traj.u_law_hi[:, i])
        cols[f"{s}_clip_share"] = held(traj.clip_share[:, i])
        cols[f"{s}_lower"] = np.full(n, float(lo[i]))
        cols[f"{s}_upper"] = np.full(n, float(hi[i]))
    last = np.zeros(n - k)
    cols["controller_step"] = np.concatenate([np.ones(k, int), last.astype(int)])
    cols["compute_us"] = np.concatenate([traj.compute_s * 1e6, last])
    cols["qp_iterations"] = np.concatenate([np.asarray(traj.qp_iterations, int),
                                            last.astype(int)])
    import pandas as pd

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
