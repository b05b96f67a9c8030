"""Studies: a grid of scenarios run on a dask cluster, resumable (``python -m cosim sweep``).

::

  python -m cosim sweep --config studies/paper.toml [--workers N] [--scheduler tcp://HOST:8786]
                        [--out DIR] [--dry-run] [--no-progress]
  python -m cosim tune  --config studies/tune.toml  (the same, then the ζ × η grid search)

Study file (TOML)
-----------------
::

  name = "paper"                          # folder name of the outputs (default: the file's stem)
  description = "free text"               # optional
  scenario = "../scenarios/shenzhen.toml" # base scenario, relative to this file (default: that one)
  retries = 1                             # extra attempts of a run that failed (default 1)
  timeout_s = 3600                        # wall-time limit of one run, 0 = none (default 0)

  [set]                                   # fixed overrides, applied to every grid point
  duration_s = 10800
  "demand.requests_per_hour" = [400, 800, 400]

  [grid]                                  # the cartesian product of these lists
  policy = ["proposed", "shortest", "noshare"]
  seed = [1, 2, 3]
  "fleet.size" = [100]

  [tune]                                  # optional: also write the ζ × η grid search
  metric = "answer_rate_pct"              # any numeric summary.json field (maximised)

Keys are scenario fields in the ``--set`` spelling (``"fleet.size"``; TOML dotted keys and
sub-tables such as ``[set.planner]`` mean the same). Values keep their TOML types and must have
the field's type: ``"fleet.size" = ["100"]`` is an error, not a string to convert. Several
products are written as an array of tables, ``[[grid]]`` … ``[[grid]]``, and the study is their
union (points resolving to the same scenario are run once): that is how ``studies/paper.toml``
sweeps the fleet of ``noshare`` only. A ``[[grid]]`` may carry ``rung = "label"`` (a string, not a
list): the label of the ablation rung its points belong to (``studies/ablation.toml``; several
grids may share one label, a point may be on several rungs); ``study.json`` lists the rungs in
file order and each point's rungs, which ``python -m analysis ablation`` reads. Relative ``net``
and ``demand.trips_csv`` paths in the study are relative to the study file. Every grid point is
resolved through :func:`cosim.scenario.load_scenario` when the study is loaded, so a bad key or
value is refused before anything runs: :class:`StudyError` names the key and the value.

Outputs (``--out``, default ``runs/<name>/``)
---------------------------------------------
``<run_id>/`` (one folder per grid point, as ``python -m cosim run`` writes it, plus ``sweep.log``,
the run process's output), ``study.toml`` (the study file as run), ``study.csv`` and ``study.json``
(every grid point: run_id, status, attempts, its grid values, the overrides, the error's last
line, wall and CPU seconds of the run process, host and the paper's five metrics; rewritten after
every run), ``groups.csv`` (mean,
95 % CI half-width and count per metric, grouped by the varied keys other than ``seed``), and when
``fleet.size`` varies, ``fleet.png`` / ``fleet_match.json`` (answer rate against fleet size, and the
fleet at which each swept policy reaches the answer rate of each single-fleet policy: the paper's
"noshare needs +20 % taxis"). The tuning writes ``tune.csv`` (zeta, eta, runs, the metric's mean
over seeds, ci95, std), ``tune_best.json`` and ``tune_heatmap.png``.

Execution, retry and resume
---------------------------
The run id is :meth:`Scenario.run_id` of the resolved grid point (a hash of the scenario). A run
whose ``summary.json`` says ``complete`` is skipped; any other run found on disk (``failed``,
``check_failed``, ``interrupted``, ``running`` left by a process that died, or ``outdated``: complete
but simulated by a :data:`cosim.MODEL_VERSION` older than the last one that changed its world,
:func:`cosim.is_current`) is redone in ``.sweep/new/<run_id>/`` and
swapped in when it ends; an outdated run is replaced only by a finished one, so a complete summary
never turns into ``running`` (see :mod:`cosim.experiments.sweep_child`). A folder at a run's
place that is not a run folder, or that a live ``python -m cosim run`` holds, is left alone and the
run fails saying so. ``name`` must match :data:`cosim.scenario.NAME_PATTERN` (one path component).
If nothing is left to run, no cluster is started.
On a new machine, ``python -m analysis restore docs/studies/NAME --into runs/NAME`` first
writes a published study's runs back (summary-only folders, complete), so only the rest runs.

Each run is one dask task (:func:`cosim.experiments.sweep_child.execute_run`), and the task runs
the simulation in a fresh ``python -m cosim.experiments.sweep_child`` subprocess. libsumo holds
global state per process, so the fresh process is the only way to be sure one run cannot leak into
the next; a SUMO crash kills
only the subprocess (the worker records "killed by SIGSEGV" in ``summary.json`` and goes on); and
the per-run cost of a new process (about 1 s of imports) is nothing next to a 5-minute run. The
local cluster is a ``LocalCluster(processes=True, threads_per_worker=1, n_workers=--workers)``: one
run at a time per worker process, and the sweep keeps only as many runs submitted as the cluster has
threads (the rest wait on the submitting side), so a worker that falls idle gets the next run. A run
that ends ``failed``, ``interrupted``, ``timeout`` or whose task was lost is resubmitted, up to
``retries`` more times (``check_failed`` is not: the same seed gives the same run); the error's
traceback stays in that run's ``summary.json`` (``error``) and its last line in ``study.csv``. A
worker that dies (machine lost, OOM-killed) takes only its own run with it: the scheduler
reschedules that task on another worker (dask's ``allowed-failures``) and the other runs go on; the
subprocess of the dead worker gets SIGTERM (``PR_SET_PDEATHSIG``) and holds the run's ``flock``
until it has exited, so the rescheduled copy never writes into a live folder. ``attempts`` counts
every launch of the run's simulation in this sweep, dask's reschedules included (0: complete from an
earlier sweep and skipped).
Ctrl-C stops the sweep: a local cluster is shut down (its runs end ``interrupted`` and are redone
next time); on a remote cluster the runs already started finish on their own.

How long it takes
-----------------
One default run (3 simulated hours, 100 taxis, 10,000 background vehicles/h on the Shenzhen
network) takes 4–6 min of one core here, depending on how busy the shared host is (≈ 12 s of it
set-up: network, demand, background routes). The sweep itself adds ≈ 2 s to start the local
cluster and ≈ 1 s of imports per run process.

Throughput, measured side by side (``studies/throughput.toml``: 4 default runs, each folder its
own ``--out``): 1 worker 4 runs in 1,359 s = 10.6 runs/h (median run 340 s); 2 workers 749 s =
19.2 runs/h (median run 374 s wall, 345 CPU-s: the two runs slow each other by ≈ 10 %); speed-up
1.81, scaling efficiency 91 %. Both give byte-identical ``summary.json`` per run.

``studies/paper.toml`` is 3 policies × 10 seeds at fleet 100 plus ``noshare`` × 10 seeds at fleets
110, 120, 130: 60 runs ≈ 60 × 5.5 min ≈ 5.5 core-hours, so ≈ 3 h on this 2-core machine with
``--workers 2`` (if nothing else runs on it), ≈ 25 min on 16 cores. ``studies/tune.toml``
(4 ζ × 5 η × 3 seeds = 60 runs) is about the same. ``--dry-run`` prints the grid, how many runs are
complete already, and an estimate (which assumes perfect scaling).

On a cluster
------------
Every machine needs the project installed (same version, ``pip install -e .``) and the same paths:
the study's output folder and the network on a shared filesystem, and the Shenzhen data reachable
through ``SHENZHEN_DATA_DIR``. Then::

  dask scheduler                                   # on one machine; listens on tcp://HOST:8786
  SHENZHEN_DATA_DIR=/shared/shenzhen dask worker tcp://HOST:8786 --nthreads 1 --nworkers 8
  python -m cosim sweep --config studies/paper.toml --scheduler tcp://HOST:8786 --out /shared/paper

(``--nthreads 1``: one simulation per worker process; ``--nworkers`` = that machine's cores.) The
sweep builds the default network on the submitting machine if it is missing; workers elsewhere must
see it at the same path (or set ``net`` to a shared path).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import itertools
import json
import logging
import math
import os
import re
import sys
import time
import tomllib
import traceback
import uuid
from collections import deque
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

from cosim.experiments.sweep_child import (
    error_line,
    execute_run,
    read_attempts,
    read_status,
    read_summary,
    reset_attempts,
    stop_runs,
)
from cosim.scenario import (
    DEFAULT_SCENARIO,
    NAME_PATTERN,
    Scenario,
    ScenarioError,
    WorldKind,
    load_scenario,
    scenario_to_toml,
    valid_name,
)
from cosim.schema import METRICS, RunStatus, jsonable

log = logging.getLogger(__name__)

STUDY_FIELDS = ("name", "description", "scenario", "retries", "timeout_s", "set", "grid", "tune")
TUNE_FIELDS = ("metric",)
RUNG_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9 _.+=,()-]{0,59}")
PATH_KEYS = ("net", "demand.trips_csv")  #: relative values are relative to the study file
RETRY_STATUSES = (RunStatus.FAILED, RunStatus.INTERRUPTED, RunStatus.TIMEOUT, RunStatus.LOST)
#: rough CPU minutes of one default 3-h run in each world, for --dry-run's estimate (the
#: sweeps of studies/sumo_ladder.toml and studies/supply.toml on this 2-core machine)
MINUTES_PER_3H_RUN = {WorldKind.SUMO: 5.5, WorldKind.SUMO_MESO: 2.0, WorldKind.PAPER: 0.4}
TUNE_KEYS = ("planner.zeta", "planner.eta")
#: the numeric summary.json fields a tuning may maximise (cosim.run.summarise)
TUNE_METRICS = (*METRICS, "one_aboard_km", "requests", "completed", "picked_up", "cancelled",
                "shared_completed", "mean_detour_ratio_shared", "vehicle_km_per_served",
                "pickup_eta_error_s_median", "pickup_eta_error_s_p90",
                "pickups_later_than_max_wait", "plans", "refused_routes", "planner_errors",
                "teleports", "simulated_s")


class StudyError(ValueError):
    """A study file is malformed or one of its grid points is not a valid scenario."""


@dataclass(frozen=True)
class Point:
    """One grid point: its own grid values, every override applied, the resolved scenario."""

    values: dict[str, Any]
    overrides: tuple[str, ...]
    scenario: Scenario

    @property
    def run_id(self) -> str:
        return self.scenario.run_id()

    def label(self) -> str:
        return " ".join(f"{k}={_show(v)}" for k, v in self.values.items())


@dataclass(frozen=True)
class Study:
    name: str
    path: Path
    text: str
    scenario_path: Path
    fixed: dict[str, Any]
    grids: tuple[dict[str, list], ...]
    points: tuple[Point, ...]
    keys: tuple[str, ...]  #: every key some grid varies, in first-seen order
    retries: int = 1
    timeout_s: float = 0.0
    description: str = ""
    tune: dict | None = None
    duplicates: int = 0  #: grid points that resolved to a scenario already in the study
    #: run id → the ``rung`` labels of the grids that produce it (an ablation study's rungs)
    rungs: dict[str, tuple[str, ...]] = field(default_factory=dict)
    rung_order: tuple[str, ...] = ()  #: the rung labels in the order the file first gives them

    def varied(self) -> list[str]:
        """Keys that take more than one value over the study's points."""
        return [k for k in self.keys
                if len({json.dumps(_plain(field_value(p.scenario, k))) for p in self.points}) > 1]


@dataclass
class StudyRun:
    """What a sweep did: one record per grid point (as in study.csv)."""

    study: Study
    out: Path
    records: dict[str, dict] = field(default_factory=dict)
    wall_s: float = 0.0
    executed: int = 0
    #: names this sweep's tasks on the workers, so that a stop touches only its own runs
    token: str = field(default_factory=lambda: uuid.uuid4().hex)

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for r in self.records.values():
            out[r["status"]] = out.get(r["status"], 0) + 1
        return out

    @property
    def all_complete(self) -> bool:
        return all(r["status"] == RunStatus.COMPLETE for r in self.records.values())


# ----------------------------------------------------------------------------- the study file

def _show(v) -> str:
    return json.dumps(v) if isinstance(v, list) else str(v)


def _plain(v):
    if isinstance(v, Enum):
        return v.value
    if isinstance(v, tuple):
        return list(v)
    return v


def field_value(s: Scenario, key: str):
    """The value of a dotted scenario field, e.g. ``field_value(s, "fleet.size")``; a user
    policy's own setting ``policy.<field>`` (None where the point's policy does not set it)."""
    if key.startswith("policy."):
        return _plain(dict(s.policy_settings).get(key.removeprefix("policy.")))
    obj: Any = s
    for part in key.split("."):
        obj = getattr(obj, part)
    return _plain(obj)


def _flatten(table: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in table.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _override(key: str, value) -> str:
    """A TOML value as the ``FIELD=VALUE`` text :func:`load_scenario` parses."""
    def scalar(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int | float):
            return repr(v)
        if isinstance(v, str):
            return v
        raise StudyError(f"{key} = {v!r}: expected a string, number, boolean or list of numbers")
    if isinstance(value, list):
        return f"{key}=[" + ", ".join(scalar(v) for v in value) + "]"
    return f"{key}={scalar(value)}"


def _check_type(where: str, key: str, value, current) -> None:
    """Refuse a value whose TOML type is not the field's (load_scenario would convert it)."""
    if isinstance(current, bool):
        ok, what = isinstance(value, bool), "true or false"
    elif isinstance(current, str):  # str and the StrEnum fields
        ok, what = isinstance(value, str), "a string"
    elif isinstance(current, int | float):
        ok, what = isinstance(value, int | float) and not isinstance(value, bool), "a number"
    elif isinstance(current, list):
        ok = isinstance(value, list) and all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in value)
        what = "a list of numbers"
    else:  # pragma: no cover - every scenario field is one of the above
        ok, what = True, ""
    if not ok:
        raise StudyError(f"{where} {key} = {value!r}: expected {what} "
                         f"(the field's type; its default is {current!r})")


def _absolute(key: str, value, base: Path):
    """A relative path value of a PATH_KEYS field, or of a user policy's file
    (``policy = "path/to/file.py:Name"``), made absolute against the study's folder."""
    if key in PATH_KEYS and isinstance(value, str) and value and not Path(value).is_absolute():
        return str((base / value).resolve())
    if key == "policy" and isinstance(value, str) and ".py:" in value:
        where, _, name = value.rpartition(":")
        if not Path(where).is_absolute():
            return f"{(base / where).resolve()}:{name}"
    return value


def _resolve(scenario_path: Path, overrides: list[str]) -> tuple[Scenario, tuple[str, ...]]:
    """The scenario with overrides; paths the base scenario leaves relative become absolute (the
    workers may run elsewhere), relative to the current folder as ``cosim run`` reads them."""
    s = load_scenario(scenario_path, overrides)
    extra = [f"{k}={Path(field_value(s, k)).resolve()}" for k in PATH_KEYS
             if field_value(s, k) and not Path(field_value(s, k)).is_absolute()]
    if extra:
        overrides = [*overrides, *extra]
        s = load_scenario(scenario_path, overrides)
    return s, tuple(overrides)


def _read_grids(raw, where: str) -> tuple[list[dict[str, list]], list[str]]:
    """The grid tables, and each one's ``rung`` label ("" when it has none)."""
    if raw is None:
        raise StudyError(f"{where}: no [grid] table (the product of scenario values to run)")
    tables = raw if isinstance(raw, list) else [raw]
    if not tables:
        raise StudyError(f"{where}: grid is empty")
    grids, rungs = [], []
    for n, table in enumerate(tables, 1):
        name = "[grid]" if len(tables) == 1 else f"[[grid]] number {n}"
        if not isinstance(table, dict):
            raise StudyError(f"{where}: {name} must be a table of lists, got {table!r}")
        table = dict(table)
        rung = table.pop("rung", "")
        if not isinstance(rung, str) or (rung and not RUNG_PATTERN.fullmatch(rung)):
            raise StudyError(f"{where}: {name} rung = {rung!r}: expected a label of letters, "
                             "digits, spaces and '-_.+=,()' (at most 60 characters)")
        flat = _flatten(table)
        if not flat:
            raise StudyError(f"{where}: {name} is empty: give at least one key with a list of "
                             "values, e.g. seed = [1, 2, 3]")
        for k, v in flat.items():
            if not isinstance(v, list):
                raise StudyError(f"{where}: grid key {k} = {v!r}: expected a list of values "
                                 f"(put a fixed value in [set])")
            if not v:
                raise StudyError(f"{where}: grid key {k} is an empty list")
        grids.append(flat)
        rungs.append(rung)
    return grids, rungs


def _check_scalar(data: dict, key: str, types, default, where: str, allowed: str, ok=None):
    v = data.get(key, default)
    if not isinstance(v, types) or isinstance(v, bool) or (ok is not None and not ok(v)):
        raise StudyError(f"{where}: study field {key} = {v!r}: expected {allowed}")
    return v


def load_study(path: str | Path) -> Study:
    """Read and validate a study file; every grid point is resolved into a scenario."""
    path = Path(path)
    where = f"study {path}"
    if path.is_dir():
        raise StudyError(f"{where} is a directory: expected a study TOML file")
    if not path.is_file():
        raise StudyError(f"{where} not found")
    try:
        text = path.read_text(encoding="utf-8")
        data = tomllib.loads(text)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise StudyError(f"{where} is not valid TOML: {exc}") from None
    except OSError as exc:
        raise StudyError(f"{where} cannot be read: {exc.strerror}") from None
    unknown = sorted(set(data) - set(STUDY_FIELDS))
    if unknown:
        raise StudyError(f"{where}: unknown study field {unknown[0]} "
                         f"(known: {', '.join(STUDY_FIELDS)})")
    base = path.resolve().parent
    name = _check_scalar(data, "name", str, path.stem, where,
                         f"a folder name matching {NAME_PATTERN} (letters, digits, '.', '_', "
                         "'-'; no '/'; the default is the file's stem)", valid_name)
    description = _check_scalar(data, "description", str, "", where, "a string")
    retries = _check_scalar(data, "retries", int, 1, where, "a whole number in [0, 100]",
                            lambda v: 0 <= v <= 100)
    timeout_s = float(_check_scalar(data, "timeout_s", int | float, 0, where,
                                    "seconds in [0, 604800] (0 = no limit)",
                                    lambda v: math.isfinite(v) and 0 <= v <= 604800))
    scen = data.get("scenario")
    if scen is not None and not isinstance(scen, str):
        raise StudyError(f"{where}: study field scenario = {scen!r}: expected a path")
    scenario_path = (base / scen).resolve() if scen else DEFAULT_SCENARIO
    if scenario_path.is_dir():
        raise StudyError(f"{where}: scenario file {scenario_path} is a directory")
    if not scenario_path.is_file():
        raise StudyError(f"{where}: scenario file {scenario_path} not found")
    fixed_raw = data.get("set", {})
    if not isinstance(fixed_raw, dict):
        raise StudyError(f"{where}: [set] must be a table of scenario fields")
    fixed = {k: _absolute(k, v, base) for k, v in _flatten(fixed_raw).items()}
    raw_grids, grid_rungs = _read_grids(data.get("grid"), where)
    grids = [{k: [_absolute(k, v, base) for v in values] for k, values in g.items()}
             for g in raw_grids]
    tune = data.get("tune")
    if tune is not None:
        if not isinstance(tune, dict):
            raise StudyError(f"{where}: [tune] must be a table")
        bad = sorted(set(tune) - set(TUNE_FIELDS))
        if bad:
            raise StudyError(f"{where}: unknown [tune] field {bad[0]} (known: metric)")
        tune = {"metric": _check_scalar(tune, "metric", str, "answer_rate_pct", f"{where} [tune]",
                                        "a numeric summary.json field: "
                                        + ", ".join(TUNE_METRICS),
                                        lambda v: v in TUNE_METRICS)}
    points, keys, dups, rungs = _points(where, scenario_path, fixed, grids, grid_rungs)
    return Study(name=name, path=path.resolve(), text=text, scenario_path=scenario_path,
                 fixed=fixed, grids=tuple(grids), points=tuple(points), keys=tuple(keys),
                 retries=retries, timeout_s=timeout_s, description=description, tune=tune,
                 duplicates=dups, rungs=rungs,
                 rung_order=tuple(dict.fromkeys(r for r in grid_rungs if r)))


def _points(where: str, scenario_path: Path, fixed: dict, grids: list[dict], grid_rungs: list[str]):
    fixed_over = [_override(k, v) for k, v in fixed.items()]
    try:
        base, _ = _resolve(scenario_path, fixed_over)
    except ScenarioError as exc:
        raise StudyError(f"{where}: [set]: {exc}") from None
    for k, v in fixed.items():
        _check_type(f"{where}: [set]", k, v, field_value(base, k))
    keys: list[str] = []
    for g in grids:
        for k, values in g.items():
            if k in fixed:
                raise StudyError(f"{where}: grid key {k} is also in [set]")
            if k not in keys:
                keys.append(k)
            for v in values:  # each value alone first, so an error names its key and value
                _check_grid_value(where, scenario_path, fixed_over, base, k, v)
    points: list[Point] = []
    seen: set[str] = set()
    rungs: dict[str, tuple[str, ...]] = {}
    dups = 0
    for g, rung in zip(grids, grid_rungs, strict=True):
        names = list(g)
        for combo in itertools.product(*(g[k] for k in names)):
            values = dict(zip(names, combo, strict=True))
            label = " ".join(f"{k}={_show(v)}" for k, v in values.items())
            try:
                s, over = _resolve(scenario_path,
                                   [*fixed_over, *(_override(k, v) for k, v in values.items())])
            except ScenarioError as exc:
                raise StudyError(f"{where}: grid point {label}: {exc}") from None
            if rung and rung not in rungs.get(s.run_id(), ()):
                rungs[s.run_id()] = (*rungs.get(s.run_id(), ()), rung)
            for key in PATH_KEYS:  # a missing file would fail every run that uses it
                value = field_value(s, key)
                if value and not Path(value).is_file():
                    raise StudyError(f"{where}: grid point {label}: {key} = {value!r}: file "
                                     "not found")
            if s.run_id() in seen:
                dups += 1
                continue
            seen.add(s.run_id())
            points.append(Point(values=values, overrides=over, scenario=s))
    # seed by seed across all grids (file order within a seed): a study stopped half-way has
    # every policy and every rung at the same seeds, so its partial results are still paired
    points.sort(key=lambda p: p.scenario.seed)
    return points, keys, dups, rungs


def _check_grid_value(where: str, scenario_path: Path, fixed_over: list[str], base: Scenario,
                      key: str, value) -> None:
    """One grid value alone with the fixed overrides: a valid scenario, of the field's type. A
    user policy's setting (``policy.<field>``) needs its policy: it is checked at each point."""
    if key.startswith("policy."):
        return
    try:
        one, _ = _resolve(scenario_path, [*fixed_over, _override(key, value)])
    except (ScenarioError, StudyError) as exc:
        if f"field {key} " not in str(exc):  # an error about another field: the type first
            with contextlib.suppress(AttributeError):
                current = field_value(base, key)
                _check_type(f"{where}: grid key", key, value, current)
        raise StudyError(f"{where}: grid key {key} value {value!r}: {exc}") from None
    _check_type(f"{where}: grid key", key, value, field_value(one, key))


def check_tunable(study: Study) -> None:
    """The ζ × η grid search runs ``proposed`` and varies nothing but ζ, η and the seed."""
    where = f"study {study.path}"
    missing = [k for k in TUNE_KEYS if k not in study.keys]
    if missing:
        raise StudyError(f"{where}: tuning needs grid keys planner.zeta and planner.eta "
                         f"(missing: {', '.join(missing)})")
    other = [k for k in study.varied() if k not in (*TUNE_KEYS, "seed")]
    if other:
        raise StudyError(f"{where}: tuning varies only planner.zeta, planner.eta and seed; "
                         f"the grid also varies {', '.join(other)}")
    policies = {field_value(p.scenario, "policy") for p in study.points}
    if policies != {"proposed"}:
        raise StudyError(f"{where}: tuning runs policy proposed (ζ and η matter only there), "
                         f"the grid has {', '.join(sorted(policies))}")


# ----------------------------------------------------------------------------- running

def _record(study: Study, p: Point, out: Path) -> dict:
    """The study.csv row of a grid point, from what is on disk."""
    run_dir = out / p.run_id
    summary = read_summary(run_dir)
    status = read_status(run_dir)
    rec = {"run_id": p.run_id,
           "status": RunStatus.COMPLETE if status == RunStatus.COMPLETE else RunStatus.PENDING,
           "on_disk": status, "attempts": 0,
           "values": {k: field_value(p.scenario, k) for k in study.keys},
           "overrides": p.label(), "error": error_line(str(summary.get("error") or "")),
           "wall_s": None, "cpu_s": None, "host": "", "run_dir": str(run_dir)}
    if status == RunStatus.COMPLETE:  # how the earlier sweep ran it
        try:
            info = json.loads((run_dir / "sweep.json").read_text())
            rec.update(wall_s=info.get("wall_s"), cpu_s=info.get("cpu_s"),
                       host=info.get("host", ""))
        except (OSError, ValueError):
            pass
        rec.update({m: summary.get(m) for m in METRICS})
    else:
        rec.update(dict.fromkeys(METRICS))
    return rec


def _spec(p: Point, out: Path, timeout_s: float, token: str) -> dict:
    return {"run_id": p.run_id, "run_dir": str(out / p.run_id),
            "scenario_toml": scenario_to_toml(p.scenario), "timeout_s": timeout_s,
            "sweep_token": token}


SCHEDULER_TIMEOUT_S = 30.0  #: how long a sweep waits for ``--scheduler`` to answer


class SchedulerError(RuntimeError):
    """The dask scheduler named by ``--scheduler`` cannot be reached."""


@contextlib.contextmanager
def open_client(scheduler: str | None = None, workers: int = 2):
    """A dask client: on an existing scheduler, or on a LocalCluster of ``workers`` processes
    with one thread each (libsumo: one simulation per process), closed on exit."""
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout=SCHEDULER_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError, TypeError) as exc:
            raise SchedulerError(f"--scheduler {scheduler}: no dask scheduler answered within "
                                 f"{SCHEDULER_TIMEOUT_S:g} s ({' '.join(str(exc).split())}); "
                                 "expected the address of a running `dask scheduler`, e.g. "
                                 "tcp://HOST:8786") from None
        try:
            yield client
        finally:
            client.close()
        return
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                           host="127.0.0.1", dashboard_address=None, memory_limit=0,
                           silence_logs=logging.ERROR,
                           # no fixed port: the scheduler's HTTP routes otherwise take :8787
                           scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})
    try:
        with Client(cluster) as client:
            # Ctrl-C in a terminal reaches the whole process group: the driver stops the
            # runs itself (stop_runs), so a worker must not die of it first (its running
            # run could then not be kept)
            client.run(_ignore_sigint)  # (the nannies live in this process)
            yield client
    finally:
        cluster.close()


def _ignore_sigint() -> None:
    """On a worker of the sweep's own cluster (its main thread): SIGINT is the driver's."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _prepare_network(points: list[Point]) -> None:
    """Build the default Shenzhen network once here, not in every run at the same time."""
    if any(not p.scenario.net for p in points):
        from cosim.run import resolve_net

        resolve_net(next(p.scenario for p in points if not p.scenario.net))


def run_study(study: Study, out: Path | None = None, scheduler: str | None = None,
              workers: int = 2, progress: bool = True) -> StudyRun:
    """Run every grid point not complete yet; write study.csv/json; return the records."""
    out = Path(out or default_out(study)).resolve()
    out.mkdir(parents=True, exist_ok=True)
    (out / "study.toml").write_text(study.text)
    result = StudyRun(study, out, {p.run_id: _record(study, p, out) for p in study.points})
    todo = [p for p in study.points if result.records[p.run_id]["status"] != RunStatus.COMPLETE]
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(study.points), initial=len(study.points) - len(todo), unit="run",
                   desc=study.name, dynamic_ncols=True)
    try:
        if todo:
            _prepare_network(todo)
            with open_client(scheduler, workers) as client:
                _execute(client, study, todo, result, bar)
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM (main): once the cluster is closed
        _settle_interrupted(study, result)
        raise
    finally:
        result.wall_s = time.perf_counter() - t0
        if bar is not None:
            bar.close()
        write_study_files(result)
    return result


def _settle_interrupted(study: Study, result: StudyRun) -> None:
    """What an interrupted sweep leaves, read from disk once its cluster is closed (a run that
    was running has been stopped by then): complete if the run finished and was installed,
    interrupted if it started in this sweep (its attempts), pending if it never started."""
    reason = f"sweep interrupted ({_STOP_SIGNAL.get('name') or 'Ctrl-C'})"
    for p in study.points:
        rec = result.records[p.run_id]
        if rec["status"] == RunStatus.COMPLETE:
            continue
        run_dir = result.out / p.run_id
        attempts = read_attempts(run_dir)
        if read_status(run_dir) == RunStatus.COMPLETE and attempts:  # finished as it stopped
            rec.update({**_record(study, p, result.out), "attempts": attempts})
            continue
        if rec["status"] in ("queued", "retrying", RunStatus.PENDING, RunStatus.INTERRUPTED):
            rec["attempts"] = attempts
            rec["status"] = RunStatus.INTERRUPTED if attempts else RunStatus.PENDING
            rec["error"] = reason if attempts else ""


#: the signal that stopped the sweep, if not Ctrl-C; ``waiting``: the driver is waiting for
#: runs (then a signal only sets ``requested`` and the wait notices it within a second)
_STOP_SIGNAL: dict[str, Any] = {}


@contextlib.contextmanager
def _sigterm_interrupts():
    """SIGTERM stops the sweep as Ctrl-C does (it used to kill the driver at once: no
    study.csv, or one that still said queued). While the driver waits for runs neither raises
    at a random place (inside dask, where it could be lost): the wait sees the request."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame):
        if signum == signal.SIGTERM:
            _STOP_SIGNAL["name"] = signal.Signals(signum).name
        if _STOP_SIGNAL.get("waiting"):
            _STOP_SIGNAL["requested"] = True
            return
        raise KeyboardInterrupt

    _STOP_SIGNAL.clear()
    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _next_done(live: dict) -> Any:
    """The first finished future of ``live``, waiting for one; KeyboardInterrupt once a stop
    was requested (checked every half second)."""
    from distributed import wait

    _STOP_SIGNAL["waiting"] = True
    try:
        while True:
            if _STOP_SIGNAL.get("requested"):
                raise KeyboardInterrupt
            for fut, _ in live.values():
                if fut.done():
                    return fut
            try:
                wait([f for f, _ in live.values()], timeout=0.5, return_when="FIRST_COMPLETED")
            except TimeoutError:
                pass
    finally:
        _STOP_SIGNAL["waiting"] = False


def _execute(client, study: Study, todo: list[Point], result: StudyRun, bar) -> None:
    live: dict[str, tuple[Any, Point]] = {}  # future key -> (future, grid point)
    submissions: dict[str, int] = {}

    def submit(p: Point) -> None:
        n = submissions.get(p.run_id, 0) + 1
        submissions[p.run_id] = n
        fut = client.submit(execute_run, _spec(p, result.out, study.timeout_s, result.token),
                            key=f"cosim-run-{p.run_id}-{n}", pure=False)
        live[fut.key] = (fut, p)

    waiting = deque(todo)

    def top_up() -> None:
        # Hand the cluster no more runs than it has threads: dask places a task on a worker
        # when it is submitted and, not knowing that a run takes minutes, does not always move
        # it to a worker that falls idle (seen: two of four runs in a row on one of two
        # workers). Re-read each time, so workers that join a remote cluster get work.
        free = max(1, sum(client.nthreads().values())) - len(live)
        while waiting and free > 0:
            submit(waiting.popleft())
            free -= 1

    for p in todo:
        reset_attempts(result.out / p.run_id)
        result.records[p.run_id]["status"] = "queued"
    write_study_files(result)  # from the start: what is queued
    top_up()
    try:
        while live:
            fut = _next_done(live)
            _, p = live.pop(fut.key)
            rec = result.records[p.run_id]
            try:
                res = fut.result()
            except Exception as exc:  # the task itself failed: lost workers, a lock timeout
                res = {"status": RunStatus.LOST, "error": "".join(traceback.format_exception(exc)),
                       "attempts": read_attempts(result.out / p.run_id), "wall_s": None,
                       "host": "", "summary": {}, "skipped": False}
            result.executed += 0 if res.get("skipped") else 1
            # metrics of finished runs only: an interrupted or failed run's are partial
            finished = res["status"] in (RunStatus.COMPLETE, RunStatus.CHECK_FAILED)
            summary = (res.get("summary") or {}) if finished else {}
            rec.update(status=res["status"], attempts=res["attempts"], host=res.get("host", ""),
                       wall_s=res.get("wall_s"), cpu_s=res.get("cpu_s"),
                       error=error_line(res.get("error", "")),
                       **{m: summary.get(m) for m in METRICS})
            retry = (res["status"] in RETRY_STATUSES and submissions[p.run_id] <= study.retries
                     and res["attempts"] <= study.retries)
            if retry:
                log.warning("run %s %s (%s); retrying", p.run_id, res["status"], rec["error"])
                rec["status"] = "retrying"
                submit(p)
            elif bar is not None:
                bar.update(1)
            top_up()
            if bar is not None:
                c = result.counts()
                bar.set_postfix_str(" ".join(f"{k} {v}" for k, v in sorted(c.items())))
            write_study_files(result)
    except KeyboardInterrupt:
        _mark_interrupted(result)
        write_study_files(result)  # at once: a supervisor may kill the driver while it waits
        _stop_live_runs(client, result.token, live)
        client.cancel([f for f, _ in live.values()])
        raise


def _mark_interrupted(result: StudyRun) -> None:
    """Runs queued or retrying when the sweep was stopped: interrupted if started in this
    sweep (attempts), else pending."""
    for rec in result.records.values():
        if rec["status"] in ("queued", "retrying"):
            rec["attempts"] = read_attempts(Path(rec["run_dir"]))
            rec["status"] = RunStatus.INTERRUPTED if rec["attempts"] else RunStatus.PENDING
            rec["error"] = f"sweep interrupted ({_STOP_SIGNAL.get('name') or 'Ctrl-C'})"


STOP_WAIT_S = 60.0  #: how long an interrupted sweep waits for its stopped runs to write their end


def _stop_live_runs(client, token: str, live: dict) -> None:
    """Stop this sweep's runs on every worker (:func:`stop_runs`: the running ones get SIGTERM,
    the tasks still to come start none) and wait (at most STOP_WAIT_S) for their tasks to keep
    what the runs wrote. Closing the cluster alone stops them too, but only once each worker
    process has been killed (seconds later: a short run could finish first), and a worker of
    a remote scheduler is not closed at all."""
    from distributed import wait

    if not live:
        return
    try:
        answers = client.run(stop_runs, token, on_error="return")
        for worker, answer in answers.items():
            if isinstance(answer, BaseException):
                log.warning("worker %s could not stop its runs: %s", worker, answer)
        wait([f for f, _ in live.values()], timeout=STOP_WAIT_S)
    except Exception as exc:  # noqa: BLE001 - a stop must not fail: the cluster's close follows
        log.warning("stopping the running runs: %s", " ".join(str(exc).split()))


STUDY_COLUMNS = ("run_id", "status", "attempts")
TAIL_COLUMNS = ("overrides", "error", "wall_s", "cpu_s", "host", *METRICS, "run_dir")


def write_study_files(result: StudyRun) -> None:
    """study.csv (one row per grid point) and study.json, replaced atomically."""
    keys = list(result.study.keys)
    rows = []
    for p in result.study.points:
        rec = result.records[p.run_id]
        rows.append({**{c: rec[c] for c in STUDY_COLUMNS}, **rec["values"],
                     **{c: rec.get(c) for c in TAIL_COLUMNS}})
    tmp = result.out / "study.csv.tmp"
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=[*STUDY_COLUMNS, *keys, *TAIL_COLUMNS])
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if v is None else json.dumps(v) if isinstance(v, list) else v)
                        for k, v in r.items()})
    tmp.replace(result.out / "study.csv")
    doc = {"name": result.study.name, "description": result.study.description,
           "study_file": str(result.study.path), "scenario": str(result.study.scenario_path),
           "set": result.study.fixed, "grid": list(result.study.grids),
           "counts": result.counts(), "updated": time.strftime("%Y-%m-%dT%H:%M:%S"),
           "rungs": list(result.study.rung_order),
           "points": [{**result.records[p.run_id], "all_overrides": list(p.overrides),
                       "rungs": list(result.study.rungs.get(p.run_id, ()))}
                      for p in result.study.points]}
    tmp = result.out / "study.json.tmp"
    tmp.write_text(json.dumps(jsonable(doc), indent=2))
    tmp.replace(result.out / "study.json")


def stale_runs(study: Study, out: Path) -> list[str]:
    """Run folders in ``out`` that are no grid point of the study (e.g. from before the base
    scenario changed, which changes every run id): an analysis of the folder would count them."""
    ids = {p.run_id for p in study.points}
    if not out.is_dir():
        return []
    return sorted(d.name for d in out.iterdir()
                  if d.is_dir() and d.name not in ids and (d / "summary.json").is_file())


def default_out(study: Study) -> Path:
    from cosim.run import DEFAULT_RUNS

    return DEFAULT_RUNS / study.name


# ----------------------------------------------------------------------------- command line

def add_arguments(p: argparse.ArgumentParser, tune: bool = False) -> None:
    p.add_argument("--config", type=Path, required=True, help="study TOML (see cosim/sweep.py)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="an existing dask scheduler, e.g. tcp://host:8786 (default: a local "
                        "cluster)")
    p.add_argument("--workers", type=int, default=2,
                   help="local cluster: worker processes, one run each at a time (default 2)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default runs/<name>/)")
    p.add_argument("--dry-run", action="store_true",
                   help="print the grid points and how many are complete; run nothing")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--report", action="store_true",
                   help="write and print the report of the runs already on disk; run nothing")
    if tune:
        p.add_argument("--screen", type=int, metavar="TRIPS", default=0,
                       help="no simulation: plan TRIPS real trips at every (ζ, η) of the grid "
                            "and print how the routes differ (see cosim/tune_screen.py)")


def dry_run(study: Study, out: Path, workers: int) -> str:
    """The grid points, their state on disk and a rough cost estimate."""
    from cosim.experiments.sweep_child import sweep_dir

    lines = [f"study {study.name}: {len(study.points)} runs from {len(study.grids)} grid(s)"
             + (f" ({study.duplicates} duplicate points dropped)" if study.duplicates else ""),
             f"  file      {study.path}",
             f"  scenario  {study.scenario_path}",
             f"  out       {out}",
             f"  set       {' '.join(_override(k, v) for k, v in study.fixed.items()) or '-'}",
             f"  varies    {', '.join(study.varied()) or '-'}",
             f"  retries   {study.retries}, timeout_s {study.timeout_s:g}", ""]
    width = max(len(p.run_id) for p in study.points)
    lines.append(f"{'on disk':<12} {'run_id':<{width}}  grid values")
    states: dict[str, int] = {}
    cost_min = 0.0
    for p in study.points:
        state = read_status(out / p.run_id)
        if state == RunStatus.RUNNING:
            state = RunStatus.RUNNING if _locked(sweep_dir(out / p.run_id) / f"{p.run_id}.lock") \
                else "dead"
        states[state] = states.get(state, 0) + 1
        if state != RunStatus.COMPLETE:
            cost_min += MINUTES_PER_3H_RUN[p.scenario.world] * p.scenario.duration_s / 10800.0
        lines.append(f"{state:<12} {p.run_id:<{width}}  {p.label()}")
    todo = len(study.points) - states.get(RunStatus.COMPLETE, 0)
    lines += ["", "on disk: " + ", ".join(f"{k} {v}" for k, v in sorted(states.items())),
              f"complete {states.get('complete', 0)} of {len(study.points)}; to run {todo}",
              *_stale_note(study, out),
              f"estimate: {todo} runs ≈ {cost_min:.1f} core-min ≈ {cost_min / 60:.1f} core-h "
              "(per simulated 3 h, rough: " + ", ".join(
                  f"{w.value} ~{m:g} min" for w, m in MINUTES_PER_3H_RUN.items()) + "), ≈ "
              f"{cost_min / 60 / max(workers, 1):.1f} h on {workers} workers"]
    return "\n".join(lines)


def _stale_note(study: Study, out: Path) -> list[str]:
    stale = stale_runs(study, out)
    if not stale:
        return []
    return [f"note: {len(stale)} run folder(s) in {out} are not in this study (an earlier "
            f"version of it or of its scenario?), e.g. {stale[0]}; `python -m analysis table "
            f"{out}` would count them: move them away"]


def _locked(path: Path) -> bool:
    import fcntl

    if not path.is_file():
        return False
    fd = os.open(path, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)


def main(args: argparse.Namespace, tune: bool = False) -> int:
    """``python -m cosim sweep`` / ``tune``; exit 0 when every run is complete."""
    from analysis import sweep_report

    if not getattr(args, "verbose", False):  # dask's INFO lines would bury the progress bar
        import distributed  # noqa: F401 - importing it sets up its loggers (at INFO)

        logging.getLogger("distributed").setLevel(logging.WARNING)
    try:
        if args.workers < 1:
            raise StudyError(f"--workers {args.workers}: expected at least 1 worker")
        study = load_study(args.config)
        if tune or study.tune is not None:
            check_tunable(study)
    except StudyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if getattr(args, "screen", 0):
        from cosim.experiments.tune_screen import format_screen, screen

        try:
            print(format_screen(screen(study, args.screen)))
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        return 0
    out = Path(args.out or default_out(study)).resolve()
    from cosim.run import RunInputError, check_out_dir

    try:
        check_out_dir(out)
    except RunInputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.dry_run:
        print(dry_run(study, out, args.workers))
        return 0
    if args.report:
        out.mkdir(parents=True, exist_ok=True)
        result = StudyRun(study, out, {p.run_id: _record(study, p, out) for p in study.points})
        write_study_files(result)  # study.csv / study.json of this study, whatever ran before
        print(sweep_report.report(result, tune=tune or study.tune is not None))
        return 0
    if args.scheduler and args.workers != 2:
        print("note: --workers applies to the local cluster only", file=sys.stderr)
    from sumo_net.data import DataError
    from sumo_net.network import NetworkError

    try:
        with _sigterm_interrupts():
            result = run_study(study, out, args.scheduler, args.workers,
                               progress=not args.no_progress)
    except (DataError, NetworkError, RunInputError, SchedulerError) as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)  # (the default network)
        return 2
    except KeyboardInterrupt:
        name = _STOP_SIGNAL.get("name")
        print(f"interrupted{f' ({name})' if name else ''}; what finished is in {out}, "
              f"study.csv says which runs were interrupted and which are pending (rerun to "
              "resume)", file=sys.stderr)
        return 143 if name == "SIGTERM" else 130
    print(sweep_report.report(result, tune=tune or study.tune is not None))
    for line in _stale_note(study, out):
        print(line)
    return 0 if result.all_complete else 1
