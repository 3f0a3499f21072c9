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
    first = laguerre.kept_gramian_factor(F, Qh, T)
    first[0, 0] = 1e9  # the caller's copy: the memo keeps its own
    again = laguerre.kept_gramian_factor(F, Qh, T)
    fresh = laguerre.gramian_factor(F, Qh, T)
    assert np.array_equal(again, fresh) and again[0, 0] != 1e9
    again[0, 0] = -1.0
    assert np.array_equal(laguerre.kept_gramian_factor(F, Qh, T), fresh)


def test_the_key_is_every_byte_of_the_arguments():
    memo.clear()
    F, Qh, T = _factor_inputs()
    S = laguerre.kept_gramian_factor(F, Qh, T)
    G = F.copy()
    G[2, 3] = np.nextafter(G[2, 3], np.inf)  # one ulp apart: another Gramian
    assert np.array_equal(laguerre.kept_gramian_factor(G, Qh, T),
                          laguerre.gramian_factor(G, Qh, T))
    assert np.array_equal(laguerre.kept_gramian_factor(F, Qh, np.nextafter(T, 0.0)),
                          laguerre.gramian_factor(F, Qh, np.nextafter(T, 0.0)))
    assert np.array_equal(laguerre.kept_gramian_factor(F, Qh, T=T), S)  # keywords too
    assert np.array_equal(laguerre.kept_gramian_factor(F, Qh, T), S)


def test_another_weight_takes_the_kept_exponentials_and_gives_a_fresh_gramians_bits(
        monkeypatch):
    """A sweep over the weights (``Q``, ``R``: ``Qh``) changes the Gramian but not its
    exponentials, which are computed once; each Gramian is a fresh one's to the bit, and one
    ulp of ``F`` or ``T`` is another entry."""
    memo.clear()
    F, Qh, T = _factor_inputs()
    calls = []
    expm = laguerre.sla.expm
    monkeypatch.setattr(laguerre.sla, "expm", lambda A: calls.append(1) or expm(A))
    weights = [Qh, 10 * Qh, Qh[:2], np.vstack([Qh, Qh[:1]])]
    kept = [laguerre.kept_gramian_factor(F, W, T) for W in weights]
    assert len(calls) == 1  # one batched call for the four Gramians
    fresh = [laguerre.gramian_factor(F, W, T) for W in weights]
    assert len(calls) == 5 and all(np.array_equal(a, b) for a, b in zip(kept, fresh))
    G = F.copy()
    G[1, 0] = np.nextafter(G[1, 0], -np.inf)
    assert np.array_equal(laguerre.kept_gramian_factor(G, Qh, T),
                          laguerre.gramian_factor(G, Qh, T))
    laguerre.kept_gramian_factor(F, 2 * Qh, np.nextafter(T, np.inf))
    assert len(calls) == 5 + 2 + 1  # G kept and fresh, then the new T
    memo.clear()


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


def test_the_table_is_bounded_in_bytes_too(monkeypatch):
    memo.clear()
    monkeypatch.setattr(memo, "MAX_BYTES", 10_000)

    @memo.memoized
    def big(a):
        return np.zeros(400) + a  # 3.2 kB a result, plus its key

    for k in range(10):
        big(np.array([float(k)]))
    table = memo._TABLES[f"{big.__module__}.{big.__qualname__}"]
    assert 1 <= len(table) <= 3 and memo._BYTES[f"{big.__module__}.{big.__qualname__}"] <= 10_000


def test_threads_share_a_full_table(monkeypatch):
    """A hit, an insertion and an eviction from several threads at once (Dask's workers)."""
    import threading

    memo.clear()
    monkeypatch.setattr(memo, "MAX_ENTRIES", 2)

    @memo.memoized
    def double(a):
        return 2 * a

    errors = []

    def work(seed):
        rng = np.random.default_rng(seed)
        try:
            for _ in range(3000):
                x = np.array([float(rng.integers(4))])
                assert np.array_equal(double(x), 2 * x)
        except Exception as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors


def test_a_model_that_changes_every_sample_is_not_kept():
    """MPC-TSF builds its prediction at every sample: those Gramians are not kept (they
    would only fill the table); MPC-FL's, fixed over the run, are."""
    from bench.controllers.base import InputBounds
    from bench.controllers.mpc_fl import MpcFl
    from bench.controllers.mpc_tsf import MpcTsf, MpcTsfParams
    from bench.plants.flexjoint import FlexJoint

    plant = FlexJoint()
    memo.clear()
    tsf = MpcTsf(MpcTsfParams(gramian="square-root"))
    tsf.reset(plant, 0.01, InputBounds.none(1))
    for k in range(5):
        tsf.step(0.01 * k, np.array([0.1 * k, 0.0, 0.05 * k, 0.0]), np.array([0.6]))
    table = next(t for n, t in memo._TABLES.items() if n.endswith("gramian_factor"))
    assert len(table) == 0
    MpcFl().reset(plant, 0.01, InputBounds.none(1))
    assert len(table) == 1
