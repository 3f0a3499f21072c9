"""Shared small problems and helpers."""

from __future__ import annotations

import itertools
from pathlib import Path

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


def case_b_with(tmp_path: Path, line: str):
    """Run ``bench run`` on Case B with ``line`` added to MPC-FL's settings; return the result.

    The output goes under ``tmp_path / "o"``.
    """
    from typer.testing import CliRunner

    from bench.cli import app

    text = (CONFIGS / "flexjoint_caseB.toml").read_text().replace(
        'R = 1.0             # r = 1', f'R = 1.0\n{line}', 1).replace(
        'output = "results/flexjoint_caseB"', f'output = "{(tmp_path / "o").as_posix()}"')
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return CliRunner().invoke(app, ["run", str(path), "-q"])


def assert_one_line(res, tmp_path: Path, word: str) -> None:
    """:func:`assert_refused` for :func:`case_b_with`'s run: ``word`` names the key too."""
    assert_refused(res, tmp_path / "bad.toml", "", word, tmp_path / "o")


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    import matplotlib.pyplot as plt

    plt.close("all")


def random_qp(rng: np.random.Generator, n: int, m: int, active: str):
    """Return a random strictly convex QP (P, q, G, h) with none, some or all rows active.

    ``active`` is ``"none"`` (the unconstrained optimum is strictly feasible), ``"all"``
    (``m <= n`` independent rows, each violated by the unconstrained optimum and active at
    the solution) or ``"some"``.
    """
    A = rng.standard_normal((n, n))
    P = A @ A.T + n * np.eye(n)
    q = rng.standard_normal(n)
    G = rng.standard_normal((m, n))
    x_unc = -np.linalg.solve(P, q)
    g = G @ x_unc
    if active == "none":
        h = g + rng.uniform(0.5, 1.0, m)
    elif active == "some":
        h = g + rng.uniform(-1.0, 1.0, m)
    elif active == "all":
        # choose the solution x* on all faces with positive multipliers: KKT by construction
        lam = rng.uniform(0.5, 1.5, m)
        x_star = -np.linalg.solve(P, q + G.T @ lam)
        h = G @ x_star
    else:
        raise ValueError(active)
    return P, q, G, h


def active_set_reference(P, q, G, h, tol=1e-10):
    """Solve a small QP exactly by enumerating active sets (KKT)."""
    n, m = len(q), len(h)
    best = None
    for k in range(m + 1):
        for S in itertools.combinations(range(m), k):
            S = list(S)
            Gs = G[S]
            K = np.block([[P, Gs.T], [Gs, np.zeros((k, k))]])
            rhs = np.concatenate([-q, h[S]])
            try:
                sol = np.linalg.solve(K, rhs)
            except np.linalg.LinAlgError:
                continue
            x, lam_s = sol[:n], sol[n:]
            if np.all(lam_s >= -tol) and np.all(G @ x <= h + tol):
                lam = np.zeros(m)
                lam[S] = lam_s
                f = 0.5 * x @ P @ x + q @ x
                if best is None or f < best[2] - 1e-12:
                    best = (x, lam, f)
    if best is None:
        raise ValueError("infeasible")
    return best[0], best[1]


def assert_refused(res, path: Path, key: str, word: str, out: Path) -> None:
    """Assert that a CLI result (typer's ``CliRunner``) is the refusal of a bad config.

    Exit code 2; one line on stderr, no traceback, naming the file ``path``, the ``key``
    and ``word`` of what was expected; nothing written under ``out``.
    """
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in res.output, res.stderr
    assert str(path) in lines[0] and key in lines[0] and word in lines[0], lines[0]
    assert not out.exists()


def load_shipped(path: Path, draws: int = 2) -> list:
    """Return a shipped config as the verb that runs it reads it: a list of configs.

    A robustness board (``robustness.perturbations``) is what ``bench robust`` reads: each
    perturbation's draws (the first ``draws`` of them) and its nominal config; any other
    config is what ``bench run`` reads.
    """
    import tomllib

    from bench import config as cfg_mod
    from bench.studies import robust

    section = tomllib.loads(Path(path).read_text()).get("robustness") or {}
    if "perturbations" in section:
        return [c for s in robust.prepare(path, draws) for c in (s.cfg, s.nominal)]
    return [cfg_mod.load(path)]
