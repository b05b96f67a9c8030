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
    assert sorted(p.name for p in cache_dir.iterdir()) == sorted(  # no temporary file left
        [entry.name, entry.name.replace(".matrix.npy", f".{cache.MANIFEST}")])


def _flip(path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x01
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("where", ["body-first", "body-middle", "body-last", "header-shape",
                                   "header-dtype", "manifest", "no-manifest", "one-file-gone",
                                   "other-entry's-file"])
@pytest.mark.parametrize("mmap", [True, False], ids=["mapped", "read"])
def test_a_damaged_entry_is_never_used(where, mmap, cache_dir, caplog):
    """A byte flipped anywhere in an entry (its header intact or not) is found by the sha256 of
    the payload: the entry is not used, the event is logged, and the entry is deleted."""
    arrays = {"a": np.arange(1000, dtype=np.float64), "b": np.arange(12, dtype=np.int32)}
    cache.save("k", "e1", arrays)
    cache.save("k", "e2", {"a": np.ones(1000), "b": np.zeros(12, dtype=np.int32)})
    a = cache_dir / "k-e1.a.npy"
    body = len(a.read_bytes()) - arrays["a"].nbytes
    manifest = cache_dir / f"k-e1.{cache.MANIFEST}"
    if where.startswith("body"):
        _flip(a, {"body-first": body, "body-middle": body + 4003, "body-last": -1}[where])
    elif where == "header-shape":  # "(1000,)" becomes "(1001,)"? no: the digit 0 → 1 of 1000
        text = a.read_bytes()
        a.write_bytes(text.replace(b"(1000,)", b"(999,) "))
    elif where == "header-dtype":
        a.write_bytes(a.read_bytes().replace(b"<f8", b"<i8"))
    elif where == "manifest":
        manifest.write_text(manifest.read_text().replace('"a": "', '"a": "0'))
    elif where == "no-manifest":
        manifest.unlink()
    elif where == "one-file-gone":
        (cache_dir / "k-e1.b.npy").unlink()
    else:  # an entry's file replaced by another entry's (same dtype and shape)
        a.write_bytes((cache_dir / "k-e2.a.npy").read_bytes())
    caplog.clear()
    assert cache.load("k", "e1", ("a", "b"), mmap=mmap) is None
    if where != "no-manifest":
        assert "k-e1 is damaged" in caplog.text
        assert not list(cache_dir.glob("k-e1.*"))  # deleted: computed and kept whole next time
    kept = cache.load("k", "e2", ("a", "b"), mmap=mmap)  # the other entry is untouched
    assert kept is not None and np.array_equal(kept["a"], np.ones(1000))
    cache.save("k", "e1", arrays)
    again = cache.load("k", "e1", ("a", "b"), mmap=mmap)
    assert again is not None and np.array_equal(again["a"], arrays["a"])


@pytest.mark.parametrize("err", ["EROFS", "EACCES", "ENOSPC", "EFBIG"])
def test_a_read_only_or_full_cache_is_skipped(err, cache_dir, monkeypatch, caplog):
    """A read-only cache folder (or one root may not write either), a full disk, a file-size
    limit: the entry is not kept (a warning), no temporary file is left, the run goes on; an
    entry already there is still read, and a damaged one that cannot be deleted is still not
    used."""
    import errno
    import os

    cache.save("k", "e", {"a": np.arange(3.0)})
    cache.save("k", "d", {"a": np.arange(3.0)})
    _flip(cache_dir / "k-d.a.npy", -1)
    code = getattr(errno, err)

    def refused(*a, **k):
        raise OSError(code, os.strerror(code))

    real_save = np.save
    if err in ("EROFS", "EACCES"):
        monkeypatch.setattr(cache.tempfile, "mkstemp", refused)
        monkeypatch.setattr(cache.Path, "unlink", refused)
    else:  # the temporary file is created, then writing it fails
        monkeypatch.setattr(np, "save", lambda fh, *a, **k: (real_save(fh, np.zeros(10)),
                                                             refused()))
    cache.save("k", "f", {"a": np.arange(4.0)})
    assert "could not keep k-f" in caplog.text and os.strerror(code) in caplog.text
    assert np.array_equal(cache.load("k", "e", ("a",))["a"], np.arange(3.0))
    assert cache.load("k", "d", ("a",)) is None
    monkeypatch.undo()
    assert not [p for p in cache_dir.iterdir() if p.name.startswith((".", "k-f"))]


def test_a_cache_folder_that_is_a_file_is_skipped(tmp_path, monkeypatch, caplog):
    target = tmp_path / "file"
    target.write_text("x")
    monkeypatch.setenv(cache.CACHE_DIR_ENV, str(target))
    cache.save("k", "e", {"a": np.arange(3.0)})
    assert cache.load("k", "e", ("a",)) is None and "could not keep" in caplog.text
    assert target.read_text() == "x"


def test_concurrent_writers_leave_one_whole_entry(cache_dir):
    """Processes writing and reading one entry at once: every read is None or the whole entry."""
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_write_many, args=(str(cache_dir), k)) for k in range(3)]
    for p in procs:
        p.start()
    seen = 0
    while any(p.is_alive() for p in procs):
        found = cache.load("k", "e", ("a", "b"))
        if found is not None:
            seen += 1
            assert np.array_equal(found["a"], np.arange(50_000.0))
            assert np.array_equal(found["b"], np.arange(7))
    for p in procs:
        p.join()
        assert p.exitcode == 0
    assert cache.load("k", "e", ("a", "b")) is not None
    assert not [p for p in cache_dir.iterdir() if p.name.startswith(".")]


def _write_many(folder: str, k: int) -> None:
    import os

    os.environ[cache.CACHE_DIR_ENV] = folder
    for _ in range(20):
        cache.save("k", "e", {"a": np.arange(50_000.0), "b": np.arange(7)})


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


CLOCK_COLUMNS = ("plan_time_ms", "probabilities_ms", "solve_ms", "plan_cpu_ms")


def _outputs(out) -> dict[str, object]:
    """A run's outputs (CSVs and summary.json) without what the wall clock writes."""
    import json

    import pandas as pd

    (run_dir,) = [p for p in out.iterdir() if p.is_dir()]
    found: dict[str, object] = {"summary": json.loads((run_dir / "summary.json").read_text())}
    for f in sorted(run_dir.glob("*.csv")):
        if f.name == "plans.csv":
            found[f.name] = pd.read_csv(f).drop(columns=list(CLOCK_COLUMNS)).to_csv()
        else:
            found[f.name] = f.read_bytes()
    return found


def _damage_bodies(path, every: int = 4093) -> None:
    """Flip one bit in every ``every`` bytes of an .npy body, its header left as it was (the
    damage a header check alone lets through)."""
    data = bytearray(path.read_bytes())
    header = 10 + int.from_bytes(data[8:10], "little")  # .npy version 1: magic, version, length
    for k in range(header, len(data), every):
        data[k] ^= 0x10
    path.write_bytes(bytes(data))


def _run(argv, out, folder):
    """One run in its own process (a run's planner keeps state in its process: the Gurobi
    licence found too small, say), its log on stderr."""
    import os
    import subprocess
    import sys

    env = {**os.environ, cache.CACHE_DIR_ENV: str(folder)}
    proc = subprocess.run([sys.executable, "-m", "cosim", *argv, "--out", str(out)], env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    return proc.stderr


@pytest.mark.shenzhen
@pytest.mark.parametrize("kind", ["all-pairs", "demand-model"])
def test_a_run_on_a_damaged_cache_gives_the_clean_runs_outputs(kind, shenzhen_build,
                                                               shenzhen_data, tmp_path):
    """Every file of every entry of one kind damaged inside its body (header intact): the run
    recomputes those entries (and says so in its log) and its outputs equal a run's on a clean
    cache; the entries are kept whole again."""
    net = shenzhen_build / "shenzhen.net.xml.gz"
    # no time limit on the planner: what it finds must not depend on how loaded the machine is
    argv = ["run", "--world", "paper", "--duration", "600", "--net", str(net), "--no-progress",
            "--set", "planner.time_limit_s=3600"]
    folder = tmp_path / "cache"
    _run(argv, tmp_path / "clean", folder)  # fills the cache
    clean = _outputs(tmp_path / "clean")
    # all-pairs: the edge graph's matrix and predecessors, the junction graph's matrix;
    # demand-model: its six arrays
    entries = sorted(folder.glob(f"{kind}-*.npy"))
    assert len(entries) >= 3, f"no {kind} entries were kept"
    for f in entries:
        _damage_bodies(f)
    log = _run(argv, tmp_path / "damaged", folder)
    assert _outputs(tmp_path / "damaged") == clean
    damaged = {f.name.split(".")[0] for f in entries}
    assert {e for e in damaged if f"{e} is damaged" in log} == damaged
    assert {f.name.split(".")[0] for f in folder.glob(f"{kind}-*.{cache.MANIFEST}")} == damaged
    log = _run(argv, tmp_path / "again", folder)  # kept whole again
    assert "damaged" not in log and _outputs(tmp_path / "again") == clean
