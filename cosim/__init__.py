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
MODEL_VERSION = 4
