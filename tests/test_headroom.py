"""The clairvoyant headroom (analysis/headroom.py): a line of junctions with a bound worked out
by hand (and zero where no taxi could have reached), the free (displacing nothing) boundary, a
brute-force check against every walk a taxi could drive on a small grid, the matching against
exhaustive search, and the command line with its bad inputs."""

from __future__ import annotations

import heapq
import itertools
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from analysis.__main__ import main
from analysis.headroom import (
    STOP_FRACTIONS,
    Candidate,
    Roads,
    Rules,
    Spell,
    feasible_pairs,
    max_matching,
    paper_roads_network,
    speed_profile,
)
from cosim.records import NETWORK_COLUMNS, REQUEST_COLUMNS
from sumo_net.network import Network

V = 10.0  # m/s


def line_network(n: int = 11, spacing: float = 1000.0) -> Network:
    """Junctions 0..n-1 on a line, ``spacing`` apart; edges l<k>f (k-1 → k) and l<k>r."""
    ef, et, ids = [], [], []
    for k in range(1, n):
        ef += [k - 1, k]
        et += [k, k - 1]
        ids += [f"l{k}f", f"l{k}r"]
    m = len(ids)
    base = Network(np.array([f"j{i}" for i in range(n)], dtype=object),
                   np.column_stack([np.arange(n) * spacing, np.zeros(n)]),
                   np.array(ids, dtype=object), np.array(ef), np.array(et), np.full(m, spacing),
                   np.full(m, 13.9), np.ones(m, dtype=int), np.zeros(0, dtype=int),
                   np.zeros(0, dtype=int), np.zeros(0), edge_data_length_m=np.full(m, spacing))
    return paper_roads_network(base, base.edge_length_m)


def out_of(j: int, toward: int) -> tuple[int, float]:
    """A paper-world pick-up at junction j: the start of the line's edge from j toward
    ``toward`` (the first link of the rider's shortest path)."""
    return (2 * (j + 1) - 2, 0.0) if toward > j else (2 * j - 1, 0.0)


def into(j: int, coming_from: int) -> tuple[int, float]:
    """A paper-world drop-off at junction j: the end of the line's edge into j from the side of
    ``coming_from`` (the last link of the rider's shortest path)."""
    return (2 * j - 2, 1000.0) if coming_from < j else (2 * (j + 1) - 1, 1000.0)


def const_speed(v: float = V):
    return speed_profile(pd.DataFrame({"time_s": [60.0], "planner_speed_mps": [v]}), Path("x"))


def line_case(max_wait_s: float = 50.0, next_pickup=None):
    """Two spells and four requests on the line (docstring of test_line_bound)."""
    net = line_network()
    roads = Roads(net)
    s1 = Spell("A1", "t1", 0.0, out_of(0, 6), into(6, 0), 6000.0, next_pickup)
    s2 = Spell("A2", "t2", 0.0, out_of(2, 8), into(8, 2), 6000.0)
    c1 = Candidate("C1", 400.0, out_of(4, 7), into(7, 4), 3000.0)
    c2 = Candidate("C2", 100.0, out_of(1, 0), into(0, 1), 1000.0)
    c3 = Candidate("C3", 5000.0, out_of(9, 10), into(10, 9), 1000.0)  # after both budgets
    c4 = Candidate("C4", 0.0, out_of(10, 9), into(9, 10), 1000.0)  # too far in T_m
    rules = Rules(alpha=1.5, max_wait_s=max_wait_s, max_pool_s=60.0, remaining=False,
                  end_s=10800.0)
    return roads, [s1, s2], [c1, c2, c3, c4], rules


def test_line_bound():
    """v = 10 m/s, junctions 1 km apart, T_w = 50 s (500 m: a taxi must be at B's junction),
    T_m = 60 s, α = 1.5 (A's budget 9 km). As in the paper world, a rider boards at the start of
    the first link of their shortest path and alights at the end of its last (so a drop-off at
    6 from the left is reached through 5 → 6). A1 is picked up at junction 0 at t = 0 for
    junction 6, A2 at junction 2 for junction 8.
    C1 (t = 400 s, 4 → 7): A1 reaches 4 at 400 s, ride at pick-up 4 km, A first (4→6→7: 3 km;
    B first 4→7→5→6: 6 km), A rides 4 + 2 = 6 km, B 3 km ≤ 4.5: yes. A2 has driven 4 km by
    then (relaxed: round trips), B first (4→7→8: 4 km; A first 4→8→6→7: 7 km), A rides
    4 + 3 + 1 = 8 km ≤ 9: yes.
    C2 (t = 100 s, 1 → 0): A1 at 1 at 100 s, B first (1→0→6 = 7 km), A rides 1 + 1 + 6 = 8 km:
    yes; A2 (first along 2 → 3) cannot be at 1 before 300 s: no.
    C3 comes after both budgets; C4's junction 10 km away cannot be reached within T_m.
    So the pairs are C1–A1, C1–A2, C2–A1 and the maximum matching is 2 (greedy C1–A1 gives 1)."""
    roads, spells, cands, rules = line_case()
    pairs = feasible_pairs(roads, spells, cands, rules, *const_speed())
    got = {(cands[p.candidate].trip, spells[p.spell].trip): p for p in pairs}
    assert set(got) == {("C1", "A1"), ("C1", "A2"), ("C2", "A1")}
    assert got["C1", "A1"].ride_a_at_pickup_m == pytest.approx(4000.0)
    assert got["C1", "A1"].a_first and not got["C1", "A2"].a_first
    assert got["C2", "A1"].ride_a_at_pickup_m == pytest.approx(1000.0)
    assert max_matching(2, 4, [(p.candidate, p.spell) for p in pairs]) == 2
    assert max_matching(2, 4, [(0, 0)]) == 1


def test_line_zero_where_nothing_reaches():
    """Only C3 and C4 (nobody could reach them): no pair, bound 0."""
    roads, spells, cands, rules = line_case()
    pairs = feasible_pairs(roads, spells, cands[2:], rules, *const_speed())
    assert pairs == []
    assert max_matching(len(spells), 2, []) == 0


def test_pickup_limit_edge():
    """B at t = 0 at junction 3 (→ 4): A1 stands at junction 0 at t = 0, 3 km away. B first
    (3→4→6 = 3 km), A rides 0 + 3 + 1 + 2 = 6 km ≤ 9: feasible iff T_w·v ≥ 3 km."""
    roads, spells, _, _ = line_case()
    c = Candidate("C5", 0.0, out_of(3, 4), into(4, 3), 1000.0)
    for t_w, n in ((300.0, 1), (299.0, 0)):
        rules = Rules(1.5, t_w, 60.0, False, 10800.0)
        assert len(feasible_pairs(roads, spells[:1], [c], rules, *const_speed())) == n


@pytest.mark.parametrize("t_next, free", [(800.0, True), (799.0, False), (None, True)])
def test_free_needs_the_next_pickup_in_time(t_next, free):
    """C2–A1 ends at A's drop-off (junction 6) after 1 + 1 + 6 = 8 km, at t = 800 s: free iff the
    taxi's next pick-up in the run, at junction 6, was at 800 s or later (or there was none)."""
    nxt = None if t_next is None else (t_next, *out_of(6, 9))
    roads, spells, cands, rules = line_case(next_pickup=nxt)
    pairs = feasible_pairs(roads, spells[:1], [cands[1]], rules, *const_speed())
    assert len(pairs) == 1 and pairs[0].free is free


def test_stop_fractions_are_the_worlds():
    from cosim.paper_world import PaperWorld
    from cosim.world import SumoMesoWorld, SumoWorld

    assert STOP_FRACTIONS["paper"] == (PaperWorld.pickup_fraction, PaperWorld.dropoff_fraction)
    for world, cls in (("sumo", SumoWorld), ("sumo-meso", SumoMesoWorld)):
        assert STOP_FRACTIONS[world] == (cls.pickup_fraction, cls.dropoff_fraction)


# -- brute force on a small grid with turn restrictions and mid-edge stops ------------------------
def grid_network(nx: int = 4, ny: int = 4, spacing: float = 300.0, via: float = 8.0) -> Network:
    """A grid, every turn but the U-turn allowed, internal lanes ``via`` m (SUMO-like)."""
    jid = {(i, j): k for k, (i, j) in enumerate(itertools.product(range(nx), range(ny)))}
    ef, et = [], []
    for (i, j), a in jid.items():
        for di, dj in ((1, 0), (0, 1)):
            b = jid.get((i + di, j + dj))
            if b is not None:
                ef += [a, b]
                et += [b, a]
    m = len(ef)
    rng = np.random.default_rng(3)
    length = spacing * rng.uniform(0.8, 1.2, m)
    cf, ct = [], []
    for e in range(m):
        for f in range(m):
            if ef[f] == et[e] and et[f] != ef[e]:
                cf.append(e)
                ct.append(f)
    n = len(jid)
    xy = np.array([(i * spacing, j * spacing) for (i, j) in jid], dtype=float)
    return Network(np.array([f"j{k}" for k in range(n)], dtype=object), xy,
                   np.array([f"e{k}" for k in range(m)], dtype=object), np.array(ef),
                   np.array(et), length, np.full(m, 13.9), np.ones(m, dtype=int),
                   np.array(cf), np.array(ct), np.full(len(cf), via))


def _dijkstra_points(net: Network, a: int, pa: float, b: int, pb: float) -> float:
    """Metres from (a, pa) to (b, pb), by a plain Dijkstra over edges (independent of Roads)."""
    if a == b and pb >= pa:
        return pb - pa
    succ: dict[int, list[tuple[int, float]]] = {}
    for e, f, c in zip(net.conn_from, net.conn_to, net.conn_length_m, strict=True):
        succ.setdefault(int(e), []).append((int(f), float(c)))
    best = {a: net.edge_length_m[a] - pa}  # metres to the end of each edge
    heap = [(best[a], a)]
    out = np.inf
    while heap:
        d, e = heapq.heappop(heap)
        if d > best.get(e, np.inf):
            continue
        for f, c in succ.get(e, []):
            if f == b:
                out = min(out, d + c + pb)
            nd = d + c + net.edge_length_m[f]
            if nd < best.get(f, np.inf):
                best[f] = nd
                heapq.heappush(heap, (nd, f))
    return out


def brute_force_pairs(net: Network, spells, cands, rules: Rules) -> set[tuple[int, int]]:
    """Every walk a taxi could drive from A's pick-up at V without stopping, checked at A's
    pick-up and at every edge end it reaches at a time in B's window, as the matcher would."""
    succ: dict[int, list[tuple[int, float]]] = {}
    for e, f, c in zip(net.conn_from, net.conn_to, net.conn_length_m, strict=True):
        succ.setdefault(int(e), []).append((int(f), float(c)))
    d = functools_cache(net)
    out = set()
    for i, s in enumerate(spells):
        budget = rules.alpha * s.direct_m
        oa, pa = s.origin
        # (position, metres driven) of every walk prefix up to A's budget
        states = [((oa, pa), 0.0)]
        stack = [(oa, net.edge_length_m[oa] - pa)]
        while stack:
            e, driven = stack.pop()
            if driven > budget:
                continue
            states.append(((e, float(net.edge_length_m[e])), driven))
            for f, c in succ.get(e, []):
                stack.append((f, driven + c + net.edge_length_m[f]))
        for j, c in enumerate(cands):
            for (e, pos), driven in states:
                t = s.pickup_s + driven / V
                if pos == pa and e == oa and driven == 0.0:
                    t = max(s.pickup_s, c.request_s)  # standing at A's pick-up as A boards
                    if t > s.pickup_s:
                        continue
                if not (c.request_s <= t < c.request_s + rules.max_pool_s):
                    continue
                to_b = d(e, pos, *c.origin)
                if to_b > V * rules.max_wait_s + 1e-6:
                    continue
                b_da, da_db = d(*c.origin, *s.destination), d(*s.destination, *c.destination)
                b_db, db_da = d(*c.origin, *c.destination), d(*c.destination, *s.destination)
                a_first = b_da + da_db <= b_db + db_da
                rest_a = to_b + (b_da if a_first else b_db + db_da)
                ride_b = b_da + da_db if a_first else b_db
                if rules.remaining:  # from here, and A's solo route within α × direct
                    here_da = d(e, pos, *s.destination)
                    ok_a = rest_a <= rules.alpha * here_da + 1e-6 \
                        and driven + here_da <= budget + 1e-6
                else:
                    ok_a = driven + rest_a <= budget + 1e-6
                if ok_a and ride_b <= rules.alpha * c.direct_m + 1e-6:
                    out.add((i, j))
                    break
    return out


def functools_cache(net: Network):
    memo: dict = {}

    def d(a, pa, b, pb):
        key = (a, pa, b, pb)
        if key not in memo:
            memo[key] = _dijkstra_points(net, int(a), float(pa), int(b), float(pb))
        return memo[key]
    return d


def random_case(seed: int, n_spells: int = 10, n_cands: int = 14):
    net = grid_network()
    rng = np.random.default_rng(seed)
    m = net.n_edges

    def point():
        e = int(rng.integers(m))
        return e, 0.5 * float(net.edge_length_m[e])
    spells, cands = [], []
    d = functools_cache(net)
    while len(spells) < n_spells:
        o, t = point(), point()
        if o[0] != t[0]:
            spells.append(Spell(f"A{len(spells)}", f"t{len(spells)}", float(rng.uniform(0, 200)),
                                o, t, d(*o, *t)))
    while len(cands) < n_cands:
        o, t = point(), point()
        if o[0] != t[0]:
            cands.append(Candidate(f"B{len(cands)}", float(rng.uniform(0, 250)), o, t, d(*o, *t)))
    return net, spells, cands


@pytest.mark.parametrize("remaining", [False, True])
@pytest.mark.parametrize("seed", range(5))
def test_brute_force_walks(seed, remaining):
    """On a 4×4 grid without U-turns, mid-edge stops: every pair some real walk makes feasible is
    in the bound (the bound relaxes walk lengths), and where B was requested before A's pick-up
    (no metres to burn) the bound is exactly the walks'."""
    net, spells, cands = random_case(seed)
    rules = Rules(alpha=1.5, max_wait_s=60.0, max_pool_s=60.0, remaining=remaining,
                  end_s=10800.0)
    roads = Roads(net)
    got = {(p.spell, p.candidate) for p in
           feasible_pairs(roads, spells, cands, rules, *const_speed())}
    walks = brute_force_pairs(net, spells, cands, rules)
    assert walks <= got
    early = {(i, j) for i in range(len(spells)) for j in range(len(cands))
             if cands[j].request_s <= spells[i].pickup_s}
    assert got & early == walks & early
    assert len(got) > 0  # the case is not empty


def test_roads_against_plain_dijkstra():
    net = grid_network()
    roads = Roads(net)
    rng = np.random.default_rng(0)
    for _ in range(40):
        a, b = (int(x) for x in rng.integers(net.n_edges, size=2))
        pa, pb = (float(x) for x in rng.uniform(0, 200, size=2))
        assert float(roads.between(a, pa, b, pb)) == pytest.approx(
            _dijkstra_points(net, a, pa, b, pb), abs=1e-6)


@pytest.mark.parametrize("seed", range(20))
def test_matching_against_exhaustive_search(seed):
    rng = np.random.default_rng(seed)
    n_s, n_c = int(rng.integers(1, 6)), int(rng.integers(1, 6))
    edges = [(c, s) for c in range(n_c) for s in range(n_s) if rng.random() < 0.35]
    best = 0
    for k in range(min(n_s, n_c), 0, -1):
        if any(len({s for _, s in combo}) == k and len({c for c, _ in combo}) == k
               for combo in itertools.combinations(edges, k)):
            best = k
            break
    assert max_matching(n_s, n_c, edges) == best


# -- the command line on a run folder --------------------------------------------------------
def write_line_tables(directory: Path) -> Path:
    net = line_network()
    directory.mkdir(parents=True, exist_ok=True)
    pd.DataFrame({"id": net.junction_ids, "lon": 114.0, "lat": 22.5,
                  "x_m": net.junction_xy[:, 0], "y_m": net.junction_xy[:, 1]}
                 ).to_csv(directory / "junctions.csv", index=False)
    pd.DataFrame({"id": net.edge_ids, "from": net.junction_ids[net.edge_from],
                  "to": net.junction_ids[net.edge_to], "length_m": net.edge_length_m,
                  "data_length_m": net.edge_length_m, "class_code": 49002, "lanes": 1,
                  "speed_limit_mps": 13.9}).to_csv(directory / "edges.csv", index=False)
    # the SUMO build's connections: none needed, the paper world allows every turn
    pd.DataFrame({"from_edge": [], "to_edge": [], "via_length_m": []}
                 ).to_csv(directory / "connections.csv", index=False)
    return directory


def write_line_run(root: Path, seed: int = 1, direct_c1: float = 3000.0) -> Path:
    """The line case as a paper-world run: A1, A2 completed alone, C1, C2, C3, C4 cancelled,
    E and F served by empty taxis, F being C2 answered; P1 by an empty taxi too, P2 pooled
    with P1 (so 10 requests)."""
    net = line_network()
    eid = net.edge_ids

    def row(rid, t, o, d, direct, status, taxi="", pick=np.nan, drop=np.nan, shared=False):
        return {c: np.nan for c in REQUEST_COLUMNS} | {
            "request_id": rid, "request_time_s": t, "origin_junction": f"j{o}",
            "destination_junction": f"j{d}", "origin_edge": eid[out_of(o, d)[0]],
            "destination_edge": eid[into(d, o)[0]], "shares": True, "status": status,
            "taxi": taxi, "match_time_s": pick, "pickup_time_s": pick, "dropoff_time_s": drop,
            "shared": shared, "direct_distance_m": direct, "partial_stage_steps": 0}
    rows = [row("A1", 0.0, 0, 6, 6000.0, "completed", "t1", 0.0, 600.0),
            row("A2", 0.0, 2, 8, 6000.0, "completed", "t2", 0.0, 600.0),
            row("C1", 400.0, 4, 7, direct_c1, "cancelled"),
            row("C2", 100.0, 1, 0, 1000.0, "cancelled"),
            row("C3", 5000.0, 9, 10, 1000.0, "cancelled"),
            row("C4", 0.0, 10, 9, 1000.0, "cancelled"),
            row("E", 2000.0, 5, 3, 2000.0, "completed", "t3", 2010.0, 2210.0),
            row("F", 100.0, 1, 0, 1000.0, "completed", "t4", 150.0, 250.0),
            row("P1", 3000.0, 5, 3, 2000.0, "completed", "t5", 3010.0, 3300.0, shared=True),
            row("P2", 3050.0, 4, 3, 1000.0, "completed", "t5", 3100.0, 3300.0, shared=True)]
    run = root / f"run-s{seed}"
    run.mkdir(parents=True)
    pd.DataFrame(rows, columns=REQUEST_COLUMNS).to_csv(run / "requests.csv", index=False)
    net_rows = [{c: 0 for c in NETWORK_COLUMNS} | {"time_s": t, "planner_speed_mps": V}
                for t in range(60, 10860, 60)]
    pd.DataFrame(net_rows, columns=NETWORK_COLUMNS).to_csv(run / "network.csv", index=False)
    scenario = {"name": "line", "net": "", "duration_s": 10800.0, "seed": seed,
                "policy": "shortest", "world": "paper", "fleet": {"size": 3, "capacity": 2},
                "matching": {"alpha": 1.5, "max_wait_s": 50.0, "max_pool_s": 60.0,
                             "detour_rule": "cumulative"}}
    (run / "summary.json").write_text(json.dumps(
        {"status": "complete", "model_version": 6, "scenario": scenario, "policy": "shortest",
         "seed": seed, "fleet": 3, "simulated_s": 10800.0}))
    return run


def test_cli_json_on_a_run(tmp_path, capsys):
    tables = write_line_tables(tmp_path / "net")
    run = write_line_run(tmp_path / "runs")
    assert main(["headroom", str(run), "--network-dir", str(tables), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["headroom_points"] == pytest.approx(100.0 * 2 / 10)
    # E and F, served alone, are spells too: E too late for every request; F, picked up at
    # junction 1 at 150 s for 0, could have taken C2 (same trip, in its window) as well
    assert out["unanswered"] == 4 and out["candidates"] == 4 and out["spells"] == 4
    assert out["feasible_pairs"] == 4 and out["reachable"] == 2
    # A1's and A2's taxis have no next job: both pairs of the matching end by the run's end
    assert out["headroom_free_points"] == pytest.approx(100.0 * 2 / 10)
    # every served rider but P2 came by an empty taxi; A1's spell could have taken F (as C2)
    assert out["answered_by_empty"] == 5 and out["swappable"] == 1
    assert out["headroom_chain_points"] is None  # the run has no positions.csv


def test_cli_study_ci_over_seeds(tmp_path, capsys):
    tables = write_line_tables(tmp_path / "net")
    for seed in (1, 2, 3):
        write_line_run(tmp_path / "study", seed)
    assert main(["headroom", str(tmp_path / "study"), "--network-dir", str(tables),
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["headroom_points"] == pytest.approx(100.0 * 2 / 10)
    assert out["headroom_points_ci95"] == pytest.approx(0.0)
    assert out["seeds"] == [1, 2, 3] and len(out["runs"]) == 3
    assert main(["headroom", str(tmp_path / "study"), "--network-dir", str(tables)]) == 0
    text = capsys.readouterr().out
    assert "headroom, first-order (points)" in text and "20.00 ± 0.00" in text


def _one_error(capsys, argv) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ")
    return err[0]


def test_cli_bad_inputs(tmp_path, capsys):
    tables = write_line_tables(tmp_path / "net")
    empty = tmp_path / "empty"
    (empty / "sub").mkdir(parents=True)
    assert "neither a run directory" in _one_error(capsys, ["headroom", str(empty)])
    # a run recorded before requests.csv had the stop edges
    old = write_line_run(tmp_path / "old")
    req = pd.read_csv(old / "requests.csv").drop(columns=["origin_edge"])
    req.to_csv(old / "requests.csv", index=False)
    assert "lacks the column(s) origin_edge" in _one_error(
        capsys, ["headroom", str(old), "--network-dir", str(tables)])
    # direct distances another network's (or an older model version's)
    other = write_line_run(tmp_path / "other", direct_c1=3100.0)
    assert "direct_distance_m are not the network's" in _one_error(
        capsys, ["headroom", str(other), "--network-dir", str(tables)])
    # a restored run keeps no records
    restored = write_line_run(tmp_path / "restored")
    (restored / "requests.csv").unlink()
    assert "requests.csv not found" in _one_error(
        capsys, ["headroom", str(restored), "--network-dir", str(tables)])


def test_speed_profile_holds_each_row_to_the_next():
    """planner_speed_mps 10 m/s at t = 60 s, 20 m/s at 120 s: 10 m/s until 120 s (and before the
    first row), then 20 m/s; the pick-up limit is v at the request × T_w."""
    times, x = speed_profile(pd.DataFrame({"time_s": [60.0, 120.0],
                                           "planner_speed_mps": [10.0, 20.0]}), Path("x"))
    assert np.interp([30.0, 120.0, 130.0], times, x) == pytest.approx([300.0, 1200.0, 1400.0])
    roads, spells, _, _ = line_case()
    # A1 picked up at junction 0 at t = 0 (for 6); B at junction 3 (→ 4) at 130 s, window to
    # 190 s: A1 has driven 1.4 km by 130 s and 2.6 km by 190 s, so it cannot be at 3 (3 km) in
    # time, but at 2 (2 km, at 160 s) it is within T_w × v = 50 s × 20 m/s = 1 km of B (at
    # 10 m/s it would not be): A has ridden 2 + 1 km at B's pick-up, B first, A rides 6 km
    c = Candidate("C6", 130.0, out_of(3, 4), into(4, 3), 1000.0)
    pairs = feasible_pairs(roads, spells[:1], [c], Rules(1.5, 50.0, 60.0, False, 10800.0),
                           times, x)
    assert len(pairs) == 1 and pairs[0].ride_a_at_pickup_m == pytest.approx(3000.0)


def test_chain_bound_by_hand():
    """Spell 0 can take unanswered U0 directly or answered R0, whose freed taxi can take U1;
    spell 1 can take only U0. Spell 1 on U0 and spell 0 on R0, freeing a taxi for U1: 2.
    Without the freed arc, 1 (both spells want U0)."""
    from analysis.headroom import chain_bound

    direct, swaps = [(0, 0), (1, 0)], [(0, 0)]
    assert chain_bound(2, 1, 2, direct, swaps, [(0, 1)]) == 2
    assert chain_bound(2, 1, 2, direct, swaps, []) == 1
    # a freed taxi takes one request only, and an answered request frees one taxi
    assert chain_bound(2, 1, 3, [], [(0, 0), (1, 0)], [(0, 1), (0, 2)]) == 1
    assert chain_bound(1, 0, 1, [], [], []) == 0
    # R0 is spell 0's own rider: given to spell 1 (freeing its taxi for U1), spell 0 is gone,
    # so spell 0 → U0 and spell 1 → R0 → U1 cannot both be: 1
    assert chain_bound(2, 1, 2, [(0, 0)], [(1, 0)], [(0, 1)]) == 2
    assert chain_bound(2, 1, 2, [(0, 0)], [(1, 0)], [(0, 1)], own_spell={0: 0}) == 1


@pytest.mark.parametrize("seed", range(8))
def test_chain_bound_against_exhaustive_search(seed):
    """Small random instances: the integer program against every choice of arcs."""
    from analysis.headroom import chain_bound

    rng = np.random.default_rng(seed)
    n_s, n_r, n_u = 3, 2, 3
    pick = [(a, b) for a in range(n_s) for b in range(n_u) if rng.random() < 0.3]
    swaps = [(a, b) for a in range(n_s) for b in range(n_r) if rng.random() < 0.4]
    freed = [(a, b) for a in range(n_r) for b in range(n_u) if rng.random() < 0.4]
    own = {0: 2} if seed % 2 else {}
    best = 0
    for dx in itertools.product([0, 1], repeat=len(pick)):
        for dy in itertools.product([0, 1], repeat=len(swaps)):
            for dz in itertools.product([0, 1], repeat=len(freed)):
                xs = [p for p, on in zip(pick, dx, strict=True) if on]
                ys = [p for p, on in zip(swaps, dy, strict=True) if on]
                zs = [p for p, on in zip(freed, dz, strict=True) if on]
                used = [i for i, _ in xs] + [i for i, _ in ys] + [own[r] for _, r in ys
                                                                   if r in own]
                riders = [r for _, r in ys]
                if len(used) != len(set(used)) or len(riders) != len(set(riders)):
                    continue
                if any(r not in riders for r, _ in zs) or len({r for r, _ in zs}) != len(zs):
                    continue
                served = [u for _, u in xs] + [u for _, u in zs]
                if len(served) == len(set(served)):
                    best = max(best, len(served))
    assert chain_bound(n_s, n_r, n_u, pick, swaps, freed, own) == best


@pytest.mark.parametrize("junction, request_s, free_until, arc", [
    (4, 220.0, 10800.0, True), (5, 220.0, 10800.0, False), (4, 220.0, 200.0, False),
    (4, 100.0, 10800.0, True), (4, 80.0, 10800.0, False)])
def test_freed_taxi_reach(junction, request_s, free_until, arc):
    """F's taxi was at the end of 3 → 4 (junction 4) at its last record, 120 s, before F's match
    at 150 s, so within 300 m of there when freed, and stays. An unanswered U at junction 4 is
    within T_w × v = 500 m; one at 5 (1 km) is not; nor one requested after F's drop-off in the
    run (200 s), when the taxi was free anyway; nor one whose window (T_m = 60 s) closed before
    the match (at 80 s); one requested at 100 s still waits at 150 s."""
    from analysis.headroom import RunRecords, freed_arcs

    roads, _, _, rules = line_case()
    f = Candidate("F", 100.0, out_of(1, 0), into(0, 1), 1000.0)
    u = Candidate("U", request_s, out_of(junction, 9), into(9, junction), 1000.0)
    rec = RunRecords(pd.DataFrame(), [], [u], [u], [f], [("t4", 150.0, free_until)])
    assert roads.net.edge_ids[6] == "l4f"
    positions = pd.DataFrame({"time_s": [120.0, 180.0], "taxi": ["t4", "t4"],
                              "edge": ["l4f", "l1f"]})
    assert freed_arcs(roads, rec, [0], positions, rules, *const_speed()) == ([(0, 0)] if arc
                                                                             else [])


# -- a real run: the paper world on a 5×5 grid, every pooling the matcher made is in the bound -----
def test_every_real_pooling_is_in_the_bound(tmp_path):
    """A 25-min `shortest` run of the paper world (4 taxis, 90 requests, matching pool-first so
    that a partial taxi takes a rider only within T_w, the ETA factor off): the run's recorded
    direct distances are the bound's network's, and every second rider the matcher gave a
    partially occupied taxi is a pair of the bound for that taxi's first rider (the real taxi
    did it; it was mid-edge, the bound looks at junctions, so the pairs whose window leaves the
    taxi less than one edge's time to its next junction are left out)."""
    from analysis.headroom import read_run
    from analysis.runs import load_run
    from cosim.demand.source import DemandInputs, Request
    from cosim.paper_world import as_paper_network, junction_stop_edges
    from cosim.run import close_run, open_run
    from cosim.scenario import load_scenario

    v, side, n = 10.0, 200.0, 5
    jid = [f"J{c}{r}" for c in range(n) for r in range(n)]
    index = {j: k for k, j in enumerate(jid)}
    pairs = [(f"J{c}{r}", f"J{c + dc}{r + dr}") for c in range(n) for r in range(n)
             for dc, dr in ((1, 0), (0, 1)) if c + dc < n and r + dr < n]
    pairs += [(b, a) for a, b in pairs]
    m = len(pairs)
    base = Network(np.array(jid, dtype=object),
                   np.array([[side * int(j[1]), side * int(j[2])] for j in jid]),
                   np.array([a + b for a, b in pairs], dtype=object),
                   np.array([index[a] for a, _ in pairs]), np.array([index[b] for _, b in pairs]),
                   np.full(m, side), np.full(m, v), np.ones(m, dtype=int), np.zeros(0, dtype=int),
                   np.zeros(0, dtype=int), np.zeros(0), source="grid5")
    net = as_paper_network(base, v)
    rng = np.random.default_rng(7)
    reqs = []
    for k, t in enumerate(np.sort(rng.uniform(0, 1400, 90))):
        o, d = (int(x) for x in rng.choice(len(jid), 2, replace=False))
        reqs.append(Request(f"r{k}", float(t), o, d, -1, -1, True))
    reqs = junction_stop_edges(net, reqs)
    sc = load_scenario(None, ["world=paper", "policy=shortest", "fleet.size=4",
                              "fleet.idle=stop", "background.vehicles_per_hour=0",
                              "paper_world.speed=fixed", f"paper_world.fixed_speed_mps={v}",
                              "matching.alpha=1.5", "matching.max_wait_s=90",
                              "matching.max_pool_s=300", "matching.order=pool-first",
                              "matching.eta_learning_pickups=0", "duration_s=1500",
                              "record_interval_s=60"])
    run_dir = tmp_path / "run"
    ctl = open_run(sc, None, net, DemandInputs(reqs, lambda t: None, []), run_dir,
                   np.random.default_rng(0))
    ctl.add_fleet([int(e) for e in rng.choice(m, 4, replace=False)])
    while ctl.world.time_s < 1500:
        ctl.step()
    ctl.finish()
    close_run(ctl, run_dir, "complete", {})

    roads = Roads(net)
    rec = read_run(load_run(run_dir), roads)  # checks every direct distance against roads
    req = rec.requests
    times, x = speed_profile(pd.read_csv(run_dir / "network.csv"), run_dir / "network.csv")
    rules = Rules(1.5, 90.0, 300.0, False, 1500.0)
    eid = net.edge_index
    shared = req[req.shared.astype(bool) & req.pickup_time_s.notna()]
    checked = 0
    for b in shared.itertuples():
        firsts = shared[(shared.taxi == b.taxi) & (shared.pickup_time_s <= b.match_time_s)
                        & (shared.dropoff_time_s.fillna(np.inf) > b.match_time_s)
                        & (shared.request_id != b.request_id)]
        if firsts.empty or b.match_time_s + side / v >= b.request_time_s + rules.max_pool_s:
            continue
        a = firsts.iloc[0]
        oa, da, ob, db = (eid[e] for e in (a.origin_edge, a.destination_edge, b.origin_edge,
                                            b.destination_edge))
        spell = Spell(a.request_id, a.taxi, float(a.pickup_time_s), (oa, 0.0),
                      (da, float(net.edge_length_m[da])), float(a.direct_distance_m))
        cand = Candidate(b.request_id, float(b.request_time_s), (ob, 0.0),
                         (db, float(net.edge_length_m[db])), float(b.direct_distance_m))
        assert feasible_pairs(roads, [spell], [cand], rules, times, x), (a.request_id,
                                                                         b.request_id)
        checked += 1
    assert checked >= 3
    assert len(rec.candidates) > 0 and len(rec.spells) > 0
