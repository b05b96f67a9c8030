"""The co-simulation: SUMO (through :mod:`cosim.world`) driven by the taxi controller."""

import csv
import json
from collections.abc import Callable
from pathlib import Path

#: What a run simulates for a given scenario, as a number kept in every summary.json. Bump it
#: when a change alters the outcome of a run (the same scenario and seed giving other requests,
#: routes or metrics): the sweep then redoes complete runs of an older version instead of
#: skipping them, and the analysis warns when it mixes versions.
#: 1: up to commit 01500bc. 2: a stop less than the taxi's braking distance ahead is behind it.
#: 3: one direct distance and one budget: the planner's budget is planner.budget_factor × the
#: rider's direct distance (internal lanes included), else the shortest drivable route.
#: 4: in SUMO, the competition term n(i) reads a partial taxi's remaining planned route from the
#: taxi's edge on (SUMO keeps driven edges in front of a replaced route; the paper world is as in 3).
#: 5: sumo-meso only: the odometer follows the pass of an edge the taxi's route is on (a route
#: round the block holds edges twice; before, a second pass could add the loop once more).
#: 6: sumo and sumo-meso: a request whose pick-up and drop-off are one point (a ride within one
#: edge, mid-edge to mid-edge) is recorded as zero_length and never offered to a taxi (SUMO's
#: taxi device merged the two stops into one where the rider never alighted).
#: 7: sumo and sumo-meso: the default world is the calibrated one (background.calibrated: per-edge
#: speed limits fitted to the observed speeds, sumo_net/shenzhen_calibration.csv).
MODEL_VERSION = 7

WORLDS = ("sumo", "sumo-meso", "paper")
#: the worlds a version changed, where it left the others as they were (any other version
#: changed them all): a run is outdated only when a later version changed its world
CHANGED_WORLDS: dict[int, tuple[str, ...]] = {5: ("sumo-meso",), 6: ("sumo", "sumo-meso"),
                                              7: ("sumo", "sumo-meso")}


def _has_a_ride_within_one_edge(run_dir: Path) -> bool:
    """Whether the run's requests.csv holds a request whose two ends are on one edge (in the
    SUMO worlds, one point); a run folder without a readable requests.csv counts as holding one."""
    try:
        with open(run_dir / "requests.csv", newline="", encoding="utf-8") as f:
            return any(r["origin_edge"] == r["destination_edge"] for r in csv.DictReader(f))
    except (OSError, KeyError, ValueError, csv.Error):  # ValueError: not UTF-8
        return True


def _on_the_default_network(run_dir: Path) -> bool:
    """Whether the run drove the default Shenzhen network (its scenario's ``net`` empty), the one
    version 7 calibrated; a run folder whose summary.json does not say counts as one."""
    try:
        doc = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
        return not doc["scenario"]["net"]
    except (OSError, ValueError, KeyError, TypeError):
        return True


#: the versions that changed only the runs holding what they are about, with the test on a run
#: folder that says whether they changed it (the runs without it came out byte for byte the same)
CHANGED_RUNS: dict[int, Callable[[Path], bool]] = {6: _has_a_ride_within_one_edge,
                                                   7: _on_the_default_network}
#: a run folder written back from a published study (``analysis restore``): no CSV records,
#: but, under ``unchanged_by``, the versions of CHANGED_RUNS that the publish found had left
#: the run as it was (read while the run's files were there)
RESTORED_FILE = "restored.json"


def _unchanged_when_published(run_dir: Path) -> set[int]:
    try:
        doc = json.loads((run_dir / RESTORED_FILE).read_text(encoding="utf-8"))
        return {int(v) for v in doc.get("unchanged_by", [])}
    except (OSError, ValueError, TypeError, AttributeError):
        return set()


def _changed(version: int, run_dir: Path) -> bool:
    return version not in _unchanged_when_published(run_dir) and CHANGED_RUNS[version](run_dir)


def unchanged_by(model_version: int, world: str, run_dir: Path) -> list[int]:
    """The later versions of :data:`CHANGED_RUNS` that changed some runs of ``world`` and left
    the run in ``run_dir`` (made by ``model_version``) as it was: what a published study keeps
    so that its restored runs, which lack the files the tests read, stay current."""
    return [v for v in sorted(CHANGED_RUNS) if v > model_version
            and world in CHANGED_WORLDS.get(v, WORLDS) and not _changed(v, run_dir)]


def current_version(world: str) -> int:
    """The oldest model version whose runs of ``world`` are all what the code simulates today."""
    for version in range(MODEL_VERSION, 1, -1):
        if world in CHANGED_WORLDS.get(version, WORLDS):
            return version
    return 1


def is_current(model_version: int, world: str, run_dir: Path | None = None) -> bool:
    """Whether a run of ``world`` made by ``model_version`` is what the code simulates today;
    with its ``run_dir``, a version that changed only some runs (:data:`CHANGED_RUNS`) asks
    the run's files whether it is one of them."""
    try:
        model_version = int(model_version)
    except (TypeError, ValueError):
        return False
    if not 1 <= model_version <= MODEL_VERSION:
        return False
    for version in range(model_version + 1, MODEL_VERSION + 1):
        if world in CHANGED_WORLDS.get(version, WORLDS):
            if version not in CHANGED_RUNS or run_dir is None \
                    or _changed(version, Path(run_dir)):
                return False
    return True
