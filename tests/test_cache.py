"""Products kept on disk between runs (sumo_net/cache.py): a kept all-pairs table and a kept
demand model equal what is computed afresh, a changed input is a new entry, ``off`` keeps
nothing, a damaged entry is computed again; and the paper world's T̂ is ω / v to the bit."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from cosim.scenario import TravelTimeSettings
from cosim.traveltime import TravelTimes
from sumo_net import cache, shortest
from sumo_net.shortest import DistanceTable


@pytest.fixture
def cache_dir(tmp_path, monkeypatch):
    folder = tmp_path / "cache"
    monkeypatch.setenv(cache.CACHE_DIR_ENV, str(folder))
    return folder


def random_graph(seed: int, n: int = 60) -> sp.csr_matrix:
    rng = np.random.default_rng(seed)
    dense = rng.random((n, n)) < 0.08
    np.fill_diagonal(dense, False)
    rows, cols = np.nonzero(dense)
    return sp.csr_matrix((rng.uniform(10, 500, len(rows)), (rows, cols)), shape=(n, n))


def test_key_names_every_input(tmp_path):
    f = tmp_path / "source.py"
    f.write_text("a = 1\n")
    a = np.arange(5.0)
    base = cache.key(a, "x", 3, f)
    assert cache.key(np.arange(5.0), "x", 3, f) == base
    assert cache.key(a.astype(np.float32), "x", 3, f) != base  # dtype
    assert cache.key(a.reshape(5, 1), "x", 3, f) != base  # shape
    assert cache.key(a + 1e-12, "x", 3, f) != base  # one bit of one value
    assert cache.key(a, "y", 3, f) != base
    assert cache.key(a, "x", 3.0, f) != base  # 3 and 3.0 are not one setting
    f.write_text("a = 2\n")
    assert cache.key(a, "x", 3, f) != base  # the code that computes it changed


def test_a_kept_table_is_the_computed_one_and_a_changed_graph_is_not_a_hit(cache_dir,
                                                                          monkeypatch):
    monkeypatch.setattr(shortest, "CACHED_ABOVE_NODES", 10)
    g = random_graph(1)
    dist, pred = dijkstra(g, directed=True, return_predecessors=True)
    first = DistanceTable(g, on_demand=False, dtype=np.float32, paths=True)
    assert len(list(cache_dir.glob("all-pairs-*.npy"))) == 2  # matrix and predecessors
    kept = DistanceTable(g, on_demand=False, dtype=np.float32, paths=True)
    assert isinstance(kept.matrix, np.memmap)  # read from the cache, not computed
    for t in (first, kept):
        assert np.array_equal(t.matrix, dist.astype(np.float32))
        assert t.matrix.dtype == np.float32 and not t.matrix.flags.writeable
        a, b = 3, int(np.argmax(np.where(np.isfinite(dist[3]), dist[3], -1)))
        assert t.path(a, b) == first.path(a, b)
        assert np.array_equal(t.predecessors(a), pred[a])
    changed = g.copy()
    changed.data[0] *= 1.5
    other = DistanceTable(changed, on_demand=False, dtype=np.float32, paths=True)
    assert not isinstance(other.matrix, np.memmap)
    assert np.array_equal(other.matrix, dijkstra(changed, directed=True).astype(np.float32))
    assert len(list(cache_dir.glob("all-pairs-*.npy"))) == 4


def test_off_keeps_nothing_and_a_damaged_entry_is_computed_again(cache_dir, monkeypatch):
    monkeypatch.setattr(shortest, "CACHED_ABOVE_NODES", 10)
    g = random_graph(2)
    expect = dijkstra(g, directed=True)
    monkeypatch.setenv(cache.CACHE_DIR_ENV, "off")
    assert np.array_equal(DistanceTable(g, on_demand=False).matrix, expect)
    assert not cache_dir.exists()
    monkeypatch.setenv(cache.CACHE_DIR_ENV, str(cache_dir))
    DistanceTable(g, on_demand=False)
    (entry,) = cache_dir.glob("all-pairs-*.matrix.npy")
    for damage in (entry.read_bytes()[:100], b""):  # a disk that filled up, a crash mid-write
        entry.write_bytes(damage)
        again = DistanceTable(g, on_demand=False)
        assert np.array_equal(again.matrix, expect)
        assert np.array_equal(np.load(entry), expect)  # and kept whole again
    assert [p.name for p in cache_dir.iterdir()] == [entry.name]  # no temporary file left


def test_only_the_last_entries_of_a_kind_are_kept(cache_dir, monkeypatch):
    import os

    monkeypatch.setattr(cache, "KEEP_PER_KIND", 3)
    cache.save("other", "x", {"a": np.zeros(1)})
    for k in range(5):
        cache.save("table", f"e{k}", {"a": np.full(2, k), "b": np.ones(1)})
        for f in cache_dir.glob(f"table-e{k}.*"):  # written k seconds apart
            os.utime(f, (1000.0 + k, 1000.0 + k))
    assert cache.load("table", "e0", ("a", "b")) is None
    assert cache.load("table", "e1", ("a", "b")) is None
    for k in (2, 3, 4):
        assert np.array_equal(cache.load("table", f"e{k}", ("a", "b"))["a"], np.full(2, k))
    assert cache.load("other", "x", ("a",)) is not None  # another kind is not counted


def test_small_graphs_are_not_kept(cache_dir):
    DistanceTable(random_graph(3), on_demand=False)
    assert not cache_dir.exists()


@pytest.mark.shenzhen
def test_a_kept_demand_model_is_the_estimated_one(shenzhen_build, shenzhen_data, cache_dir,
                                                  monkeypatch):
    from cosim.demand import estimate_demand, rates
    from sumo_net.network import load_network

    net = load_network(shenzhen_build)
    fresh = estimate_demand(net, shenzhen_data)
    assert list(cache_dir.glob("demand-model-*"))
    estimate = rates._estimate

    def not_again(*args):
        raise AssertionError("estimated again: the kept model was not used")

    monkeypatch.setattr(rates, "_estimate", not_again)
    kept = estimate_demand(net, shenzhen_data)
    assert kept.share is not fresh.share
    assert np.array_equal(kept.junction_ids, fresh.junction_ids)
    assert (kept.share != fresh.share).nnz == 0
    assert np.array_equal(kept.share.indptr, fresh.share.indptr)
    assert np.array_equal(kept.share.indices, fresh.share.indices)
    assert np.array_equal(kept.profile_pickup_s, fresh.profile_pickup_s)
    assert kept.provenance == fresh.provenance
    assert kept.share.data.flags.writeable  # sampling may sort it in place
    from cosim.demand import Scenario
    scen = Scenario()
    a, b = kept.rates(scen), fresh.rates(scen)
    assert np.array_equal(a.slot_rate_per_s, b.slot_rate_per_s)
    assert np.array_equal(a.share.data, b.share.data)
    # a damaged entry is estimated again, then kept whole
    (prov,) = cache_dir.glob("demand-model-*.provenance.npy")
    np.save(prov, np.array("{not json"))
    calls = []
    monkeypatch.setattr(rates, "_estimate", lambda *a: calls.append(a) or estimate(*a))
    again = estimate_demand(net, shenzhen_data)
    assert len(calls) == 1 and again.provenance == fresh.provenance
    estimate_demand(net, shenzhen_data)
    assert len(calls) == 1  # kept whole again


def test_uniform_speed_gives_exactly_length_over_v_and_no_new_version():
    v = 10.3
    length = np.array([123.4, 77.7, 1000.1, 5.5])
    tt = TravelTimes(TravelTimeSettings(), length, np.full(4, v), uniform_speed_mps=v)
    noisy = TravelTimes(TravelTimeSettings(), length, np.full(4, v))
    rng = np.random.default_rng(0)
    for k in range(50):  # taxis on a few edges every sample, all at v
        n = rng.integers(0, 3, 4).astype(float)
        for t in (tt, noisy):
            t.update(10.0 * k, n, np.where(n > 0, v, 0.0), accumulation=2000.0)
    assert np.array_equal(tt.edge_time_s, length / v)
    assert tt.network_speed_mps == v and tt.version == 0
    # measured as running means, the same speeds come out as v only up to rounding, and T̂
    # changes in its last bits sample after sample (what the paper world used to do)
    assert np.allclose(noisy.edge_time_s, length / v, rtol=1e-12)
    assert noisy.version > 10
