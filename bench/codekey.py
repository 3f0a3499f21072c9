"""The one code hash, and the compile cache's folder that it names.

Kept apart from the kernels (:mod:`bench.kernels.base`), and without numba's import
(0.25 s): a process that runs nothing compiled (a sweep's parent, which reads, checks,
hands out the runs and writes the tables) still names the code of the runs it saves.
"""

from __future__ import annotations

import functools
import hashlib
import os
from importlib import metadata
from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent


@functools.cache
def code_key() -> str:
    """Return a hash of bench's sources, its data (the paper's values) and numba's version.

    The one code hash: the compile cache's folder (:func:`cache_dir`) and the saved runs
    ``bench compare`` reuses both expire with it. All of bench's sources, not only the
    kernels': a kernel freezes the constants it imports (tolerances, iteration caps) into
    its machine code, and numba checks only a function's own file. The ``.csv`` files are
    the paper's values that ``bench compare`` sets beside its runs. numba's version is
    read from its installed metadata, the string ``numba.__version__`` gives.
    """
    h = hashlib.sha256(metadata.version("numba").encode())
    for path in sorted(_PACKAGE.rglob("*")):
        if path.suffix in (".py", ".csv") and "__pycache__" not in path.parts:
            h.update(str(path.relative_to(_PACKAGE)).encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


def cache_problem() -> str | None:
    """Return why the compile cache cannot be written (``None``: it can)."""
    folder = cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return f"{folder}: {exc.strerror or exc}"
    if not os.access(folder, os.W_OK):
        return f"{folder}: not writable"
    return None


def cache_dir() -> Path:
    """Return where compiled kernels and the generated loops live.

    ``BENCH_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/bench`` (``~/.cache/bench``); in it
    one folder per :func:`code_key`, so that an edit of any source cannot replay stale
    machine code (numba checks only a function's own file). numba's cache is pointed there
    (unless ``NUMBA_CACHE_DIR`` is set) by :mod:`bench.kernels.base`, before any kernel is
    decorated.
    """
    root = os.environ.get("BENCH_CACHE_DIR") or \
        Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "bench"
    return Path(root) / code_key()
