"""Broken configs, generated as a new user would write them (hypothesis).

Every one must end with exit code 2 and a single line that names the file and the key,
with no traceback and nothing written to the output folder. ``N_CONFIGS`` generated
configs are tried in each of the two tests below.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from bench.cli import app  # noqa: E402

#: How many broken configs each test generates.
N_CONFIGS = 150
runner = CliRunner()

BASE = {
    "experiment": {"name": "fz", "dt": 0.01, "t_final": 0.2, "timeseries": False,
                   "plots": False},
    "plant": {"name": "flexjoint", "params": {"K": 100.0}},
    "reference": {"y": 0.6},
    "controller": [{"name": "mpc_fl", "p": 0.5, "N": 5}, {"name": "lqt_fl"}],
    "constraints": {"levels": ["none", 4.5]},
    "metrics": {"settling_band": 0.02},
}

#: (path, a value that is wrong there): wrong types, NaN, negative and zero numbers,
#: inconsistent sizes, empty lists, t_final below dt.
BAD_VALUES = [
    (("experiment", "dt"), "fast"), (("experiment", "dt"), -0.01), (("experiment", "dt"), 0.0),
    (("experiment", "dt"), math.nan), (("experiment", "t_final"), 0.001),
    (("experiment", "t_final"), math.inf), (("experiment", "name"), "../escape"),
    (("experiment", "name"), "a/b"), (("experiment", "max_step"), 0.5),
    (("experiment", "state_limit"), -1.0), (("experiment", "fl_hold"), "w"),
    (("plant", "name"), "flexjoin"), (("plant", "params", "K"), -5.0),
    (("plant", "params", "K"), "stiff"), (("plant", "params", "g"), math.nan),
    (("plant", "x0"), [0.0, 0.0]), (("reference", "y"), [0.6, 0.5]),
    (("reference", "y"), "up"), (("controller", 0, "p"), -0.5), (("controller", 0, "N"), 0),
    (("controller", 0, "N"), 2.5), (("controller", 0, "Q"), [1.0, 2.0]),
    (("controller", 0, "R"), -1.0), (("controller", 0, "qp"), "osqpp"),
    (("controller", 1, "name"), "lqr"), (("constraints", "levels"), []),
    (("constraints", "levels"), [{"pm": [1.0, 2.0]}]), (("constraints", "levels"), [-1.0]),
    (("constraints", "levels"), [[2.0, 1.0]]),
    (("constraints", "levels"), [4.5, 4.5]), (("constraints", "levels"), ["nope"]),
    (("metrics", "settling_band"), 2.0), (("metrics", "rise_limits"), [0.9, 0.1]),
    (("experiment", "clip_step"), 0.02), (("experiment", "switch_step"), 0.02),
    (("sweep",), False), (("sweep",), []), (("sweep",), {}),
    (("sweep",), {"grid": {"mpc_fl.p": [0.3, -1.0]}}),
    (("sweep",), {"grid": {"mpc_fl.Q": [1.0, [1.0, 2.0, 3.0]]}}),
    (("sweep",), {"grid": {"mpc_fl.qp_options": [{"max_iter": -1}]}}),
    (("sweep",), {"grid": {"plant.K": []}}), (("sweep",), {"cases": []}),
    (("sweep",), {"grid": {"lqt.Q": [1.0]}}), (("sweep",), {"grid": {"mpc_fl.p": 0.5}}),
    (("sweep",), {"grid": {"mpc_fl.p": [0.5]}, "cases": [{"mpc_fl.N": 3}]}),
]
SECTIONS = ["experiment", "plant", "reference", "controller"]
UNKNOWN = [("experiment", "dtt"), ("plant", "params", "KK"), ("controller", 0, "Np"),
           ("constraints", "level"), ("metrics", "band"), ("sweeps",)]


def _put(data: dict, path: tuple, value) -> None:
    d = data
    for k in path[:-1]:
        d = d[k]
    d[path[-1]] = value


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v == math.inf else repr(v))
    if isinstance(v, (int, str)):
        return repr(v).replace("'", '"') if isinstance(v, str) else str(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_toml(x)}" for k, x in v.items()) + " }"
    raise TypeError(v)


def _key(k) -> str:
    return f'"{k}"' if "." in str(k) else str(k)


def dump(data: dict) -> str:
    lines = [f"{k} = {_toml(v)}" for k, v in data.items() if not isinstance(v, (dict, list))]
    for section, body in data.items():
        if not isinstance(body, (dict, list)):
            continue
        if isinstance(body, list) and (not body or not all(isinstance(b, dict) for b in body)):
            lines.insert(0, f"{section} = {_toml(body)}")
        elif isinstance(body, list):
            for item in body:
                lines.append(f"[[{section}]]")
                lines += [f"{k} = {_toml(v)}" for k, v in item.items()]
        else:
            lines.append(f"[{section}]")
            lines += [f"{k} = {_toml(v)}" for k, v in body.items()]
    return "\n".join(lines) + "\n"


@st.composite
def broken(draw):
    import copy

    data = copy.deepcopy(BASE)
    kind = draw(st.sampled_from(["value", "missing", "unknown", "mixed"]))
    if kind in ("value", "mixed"):
        path, value = draw(st.sampled_from(BAD_VALUES))
        _put(data, path, value)
    if kind in ("missing", "mixed"):
        del data[draw(st.sampled_from(SECTIONS))]
    if kind == "unknown":
        path = draw(st.sampled_from(UNKNOWN))
        if len(path) == 1:
            data[path[0]] = {"x": 1}
        else:
            _put(data, path, 1.0)
    return data


def _check(tmp_path: Path, path: Path, out: Path, use_out: bool = True) -> str:
    if not use_out:  # the config's own experiment.output
        text = path.read_text()
        path.write_text(text.replace("[experiment]\n", f"[experiment]\noutput = "
                                     f"\"{out.as_posix()}\"\n", 1))
    args = ["--out", str(out)] if use_out else []
    res = runner.invoke(app, ["run", str(path), "-q", "--jobs", "1", *args])
    assert res.exit_code == 2, (path.read_bytes(), res.output, res.stderr)
    line = res.stderr.strip()
    assert line and "\n" not in line and "Traceback" not in line, line
    assert line.startswith(f"{path}: "), line
    assert not out.exists(), line
    return line


@settings(max_examples=N_CONFIGS, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=broken(), n=st.integers(0, 10**9), use_out=st.booleans())
def test_broken_configs_fail_cleanly(tmp_path, data, n, use_out):
    path = tmp_path / f"c{n}.toml"
    text = dump(data)
    tomllib.loads(text)  # the generator writes valid TOML: what is broken is the content
    path.write_text(text)
    line = _check(tmp_path, path, tmp_path / f"out{n}", use_out)
    key = line[len(f"{path}: "):].split(":")[0]
    assert key and " " not in key, line  # a key path, e.g. controller[0].N


@settings(max_examples=N_CONFIGS, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(raw=st.one_of(
    st.binary(min_size=1, max_size=200).filter(lambda b: not _is_utf8(b)),
    st.text(min_size=1, max_size=200).map(lambda t: ("[experiment\n" + t).encode()),
    st.sampled_from([b"", b"\xff\xfe[experiment]", b"[[controller]]\nname = 1\n",
                     b"x = = 1\n", b"[experiment]\nname = \"a\"\n"])),
    n=st.integers(0, 10**9))
def test_unreadable_or_non_utf8_files_fail_cleanly(tmp_path, raw, n):
    path = tmp_path / f"r{n}.toml"
    path.write_bytes(raw)
    _check(tmp_path, path, tmp_path / f"out{n}")


def _is_utf8(b: bytes) -> bool:
    try:
        b.decode("utf-8")
        return True
    except UnicodeDecodeError:
        return False


def test_a_folder_or_a_missing_file_as_config(tmp_path):
    for path in (tmp_path, tmp_path / "missing.toml"):
        res = runner.invoke(app, ["run", str(path), "-q"])
        assert res.exit_code == 2 and res.stderr.strip().startswith(f"{path}: ")
