"""Exceptions raised by bench.

Library code raises these; only :mod:`bench.cli` catches :class:`BenchError`,
prints its one-line message and exits with code 2.
"""

from __future__ import annotations

import functools
import warnings
from pathlib import Path


class BenchError(Exception):
    """Base class for bench errors."""


class ConfigError(BenchError, ValueError):
    """A configuration file is unreadable or holds a value of the wrong kind.

    Parameters
    ----------
    file
        The configuration file.
    key
        Dotted key path, e.g. ``controller[0].N``.
    expected
        What was expected, in words.
    got
        What was found (left out of the message when ``show_got`` is false).
    unknown
        The key is not known: ``expected`` is then the tail of "unknown key...".
    """

    def __init__(self, file: Path | str, key: str, expected: str, got: object = None,
                 *, show_got: bool = True, unknown: bool = False):
        self.file, self.key, self.expected, self.got = str(file), key, expected, got
        self.show_got, self.unknown = show_got, unknown
        tail = f", got {got!r}" if show_got else ""
        where = f"{file}: {key}: " if key else f"{file}: "
        what = f"unknown key{expected}" if unknown else f"expected {expected}{tail}"
        super().__init__(f"{where}{what}")

    def __reduce__(self):
        """Pickle it by its fields (a config checked in a worker process raises it here)."""
        return _config_error, (self.file, self.key, self.expected, self.got, self.show_got,
                               self.unknown)


def _config_error(file, key, expected, got, show_got, unknown) -> ConfigError:
    return ConfigError(file, key, expected, got, show_got=show_got, unknown=unknown)



class DerivationError(ValueError):
    """What :mod:`bench.symbolic` cannot derive from a plant's model, in one line."""


def quiet_checks(check):
    """Run ``check`` (reading or trying out a config) with warnings held back.

    What a check computes is a trial: a config's controllers built once, a QP back end's
    options tried on a small QP. The warnings numpy, scipy or a solver give there would
    come before the one-line error on stderr, and if the config passes, the runs meet the
    same values again and warn then.
    """
    @functools.wraps(check)
    def quiet(*args, **kwargs):
        import numpy as np

        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore")
            return check(*args, **kwargs)
    return quiet
