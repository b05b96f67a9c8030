"""The co-simulation: SUMO (through :mod:`cosim.world`) driven by the taxi controller."""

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
MODEL_VERSION = 5

WORLDS = ("sumo", "sumo-meso", "paper")
#: the worlds a version changed, where it left the others as they were (any other version
#: changed them all): a run is outdated only when a later version changed its world
CHANGED_WORLDS: dict[int, tuple[str, ...]] = {5: ("sumo-meso",)}


def current_version(world: str) -> int:
    """The oldest model version whose runs of ``world`` are what the code simulates today."""
    for version in range(MODEL_VERSION, 1, -1):
        if world in CHANGED_WORLDS.get(version, WORLDS):
            return version
    return 1


def is_current(model_version: int, world: str) -> bool:
    """Whether a run of ``world`` made by ``model_version`` is what the code simulates today."""
    return current_version(world) <= model_version <= MODEL_VERSION
