"""The memo of pure numerical results (bench.memo) and the Gramian's own QR step."""

import numpy as np
import pytest
import scipy.linalg as sla

from bench import memo
from bench.controllers import laguerre


def _factor_inputs(seed=0):
    rng = np.random.default_rng(seed)
    F = rng.standard_normal((6, 6)) - 3 * np.eye(6)
    Qh = rng.standard_normal((3, 6))
    return F, Qh, 7.5


def test_a_hit_is_the_computed_array_and_a_copy():
    memo.clear()
    F, Qh, T = _factor_inputs()
    first = laguerre.gramian_factor(F, Qh, T)
    first[0, 0] = 1e9  # the caller's copy: the memo keeps its own
    again = laguerre.gramian_factor(F, Qh, T)
    fresh = laguerre.gramian_factor.__wrapped__(F, Qh, T)
    assert np.array_equal(again, fresh) and again[0, 0] != 1e9
    again[0, 0] = -1.0
    assert np.array_equal(laguerre.gramian_factor(F, Qh, T), fresh)


def test_the_key_is_every_byte_of_the_arguments():
    memo.clear()
    F, Qh, T = _factor_inputs()
    S = laguerre.gramian_factor(F, Qh, T)
    G = F.copy()
    G[2, 3] = np.nextafter(G[2, 3], np.inf)  # one ulp apart: another Gramian
    assert np.array_equal(laguerre.gramian_factor(G, Qh, T),
                          laguerre.gramian_factor.__wrapped__(G, Qh, T))
    assert np.array_equal(laguerre.gramian_factor(F, Qh, np.nextafter(T, 0.0)),
                          laguerre.gramian_factor.__wrapped__(F, Qh, np.nextafter(T, 0.0)))
    assert np.array_equal(laguerre.gramian_factor(F, Qh, T), S)


def test_snapshot_and_seed_carry_the_entries():
    """A worker seeded with the parent's tables answers without computing."""
    calls = []

    @memo.memoized
    def slow_square(a):
        calls.append(1)
        return a * a

    memo.clear()
    x = np.arange(4.0)
    y = slow_square(x)
    blob = memo.snapshot()
    memo.clear()
    memo.seed(blob)
    assert np.array_equal(slow_square(x), y) and len(calls) == 1
    memo.clear()
    assert np.array_equal(slow_square(x), y) and len(calls) == 2


def test_old_entries_go_first(monkeypatch):
    memo.clear()
    monkeypatch.setattr(memo, "MAX_ENTRIES", 3)

    @memo.memoized
    def square(a):
        return a * a

    for k in range(5):
        square(np.array([float(k)]))
    table = memo._TABLES[f"{square.__module__}.{square.__qualname__}"]
    assert [np.frombuffer(k[0][2])[0] for k in table] == [2.0, 3.0, 4.0]


@pytest.mark.parametrize("shape", [(30, 10), (10, 10), (4, 7), (25, 16)])
def test_triangularise_is_scipys_qr(shape):
    """The Gramian's QR step calls LAPACK directly: bit for bit scipy.linalg.qr's ``R``."""
    rng = np.random.default_rng(sum(shape))
    for _ in range(50):
        W = rng.standard_normal(shape) * 10.0 ** rng.uniform(-8, 8, (1, shape[1]))
        n = shape[1]
        padded = W if shape[0] >= n else np.vstack([W, np.zeros((n - shape[0], n))])
        assert np.array_equal(laguerre._triangularise(W, n), sla.qr(padded, mode="r")[0][:n])
    with pytest.raises(ValueError, match="infs or NaNs"):
        laguerre._triangularise(np.full(shape, np.nan), shape[1])
