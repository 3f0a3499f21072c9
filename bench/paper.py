"""The paper's published values (Tables 3, 4, 6 and 7), for ``bench compare``.

The values live in ``bench/data/paper_tables.csv``, one row per (table, case,
constraint level, controller, output, metric), transcribed by hand. Levels are
given as corrected; the ``note`` column says where a table prints something else.
``N/A`` is kept as a string: the paper's note defines it as "values much greater
than the others or non-existent".
"""

from __future__ import annotations

import math
from pathlib import Path

import pandas as pd

NA = "N/A"

#: Paper metric names as in our ``metrics.csv``, and how the paper labels them.
METRICS = {
    "rise_time_s": "rise time [s]",
    "settling_time_s": "settling time [s]",
    "overshoot": "max. overshoot [rad]",
    "u_min": "input min [N m]",
    "u_max": "input max [N m]",
    "compute_time_s": "computational time [s]",
    "rmse": "RMSE [rad]",
}


def load() -> pd.DataFrame:
    """Return the published values as a frame; ``value`` is a string (a number or N/A)."""
    path = Path(__file__).parent / "data" / "paper_tables.csv"
    df = pd.read_csv(path, comment="#", dtype=str, keep_default_na=False)
    df["table"] = df["table"].astype(int)
    return df


def as_number(value: str) -> float:
    """Return a published value as a float, NaN for N/A."""
    return math.nan if value == NA else float(value)
