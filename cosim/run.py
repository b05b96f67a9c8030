"""One co-simulation run: set up files, drive SUMO with the controller, write the outputs.

Outputs in ``runs/<run_id>/`` (written as the run goes): ``scenario.toml`` (resolved),
``requests.csv``, ``plans.csv``, ``network.csv``, ``edge_speeds.csv``, ``taxi_distance.csv``,
``positions.csv`` (taxi positions every ``record_positions_s``; none when 0) and
``summary.json`` whose ``status`` is ``running`` until the run ends as ``complete``,
``interrupted`` (Ctrl-C / SIGTERM), ``failed`` (an exception) or ``check_failed`` (an end-of-run
invariant did not hold; the failed checks are listed).

Safety of the outputs: a run writes only inside its own folder; the folder is locked
(``run.lock``, ``flock``) while the run is alive, and a second run on it is refused; a folder that
already holds a complete run (of any model version) is never written again, nor a folder that is
not a run folder. A signal during set-up ends the run ``interrupted`` at once (a child such as
duarouter is killed with it); during stepping and while the outputs are written it takes effect
at the next step boundary. Whatever ends the run, ``summary.json`` never stays ``running``: if
even the final summary cannot be written (disk full), the ``running`` one, written with spare
room, is overwritten in place with ``failed``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import resource
import signal
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from filelock import FileLock, Timeout

from cosim import MODEL_VERSION, RESTORED_FILE, records
from cosim.controller import Controller
from cosim.policy import PolicyEnv, is_reference, make_policy
from cosim.recorder import Recorder
from cosim.records import CsvLog
from cosim.scenario import (
    PROJECT_ROOT,
    Scenario,
    input_record,
    scenario_to_dict,
    scenario_to_toml,
    sumo_dispatch,
)
from cosim.schema import RunStatus
from cosim.state import Trip, TripStatus
from cosim.traveltime import TravelTimes
from cosim.world import close_stray_simulation
from cosim.worlds import (  # noqa: F401  (resolve_net, COMPONENT_NET: re-exported)
    COMPONENT_NET,
    DEFAULT_NET,
    RunInputError,
    make_world,
    resolve_net,
    routable_world_network,
    world_demand,
    world_network,
    write_world_outputs,
)
from sumo_net.network import Network
from sumo_net.shortest import RoadGraph

log = logging.getLogger(__name__)

DEFAULT_RUNS = PROJECT_ROOT / "runs"
LOCK_FILE = "run.lock"
SUMMARY_ROOM = 4096  #: bytes the "running" summary.json reserves for an in-place "failed"


class RunInterrupted(BaseException):
    """SIGTERM or Ctrl-C arrived; the run stops and keeps what it has written. A BaseException,
    as KeyboardInterrupt is: raised by the signal handler wherever set-up happens to be, it must
    pass the ``except Exception`` that turn a library's error into a clear one (SUMO's start)."""


class RunRefused(RunInputError):
    """The run folder holds a complete run, is locked by a live run, or is not a run folder."""


@dataclass(frozen=True)
class RunResult:
    run_dir: Path
    status: str
    summary: dict


class _StopRequest:
    """Set by SIGTERM/SIGINT; the step loop stops at the next step boundary, so no step (and
    no row of the records) is ever cut in half."""

    def __init__(self):
        self.signal: int | None = None
        self.immediate = True  #: during set-up a signal stops the run at once

    def __call__(self, signum, frame):
        self.signal = signum
        if self.immediate:
            self.immediate = False
            raise RunInterrupted(f"{signal.Signals(signum).name} during set-up")


def summarise(trips: list[Trip], controller: Controller, scenario: Scenario) -> dict:
    """The paper's five metrics and the counts behind them."""
    issued = [t for t in trips if t.status is not TripStatus.PENDING]
    done = [t for t in issued if t.status is TripStatus.COMPLETED]
    waits = [t.pickup_time_s - t.request.time_s for t in issued if np.isfinite(t.pickup_time_s)]
    km = np.sum([tx.km_by_occupancy for tx in controller.taxis], axis=0)
    shared_done = [t for t in done if t.shared]
    detours = [(t.odometer_dropoff_m - t.odometer_pickup_m) / t.direct_m for t in shared_done
               if t.direct_m > 0]
    counts = {s.value: sum(1 for t in issued if t.status is s) for s in TripStatus
              if s is not TripStatus.PENDING}
    if not counts[TripStatus.LOST]:  # as before there were any: summary.json byte for byte
        del counts[TripStatus.LOST]
    put_back = controller.counters.taxis_put_back
    plan_ms = np.array(controller.counters.plan_times_ms)
    inserted = controller.inserted_at_s
    completed_wait = [t.pickup_time_s - t.request.time_s for t in done]
    # how far the matching ETA was off: actual pickup time minus the ETA at the match
    eta_err = np.array([t.pickup_time_s - t.predicted_pickup_s for t in issued
                        if np.isfinite(t.pickup_time_s) and np.isfinite(t.predicted_pickup_s)])
    late = [t for t in issued if np.isfinite(t.pickup_time_s)
            and t.pickup_time_s - t.match_time_s > scenario.matching.max_wait_s]
    ratio = {s: [(t.odometer_dropoff_m - t.odometer_pickup_m) / t.direct_m for t in done
                 if t.shared is s and t.direct_m > 0] for s in (True, False)}
    tol = scenario.matching.ride_tolerance_m
    alone = [t for t in done if not t.shared and t.direct_m > 0]
    alone_over = sum(1 for t in alone if t.odometer_dropoff_m - t.odometer_pickup_m
                     > scenario.matching.alpha * t.direct_m + tol)
    # the paper's answer rate counts the riders delivered by the end of the demand window; with
    # a wind-down (demand.wind_down_s) served_pct counts those delivered after it too
    end = controller.window_end_s  # None: no wind-down, the run ended with the window
    window_end = float("inf") if end is None else end + 1e-9
    in_window = [t for t in done if t.dropoff_time_s <= window_end]
    riding_at_end = sum(1 for t in issued if t.pickup_time_s <= window_end
                        and not t.dropoff_time_s <= window_end
                        and t.status is not TripStatus.LOST)
    # due within the window but after the last step began: never issued, counted here (only
    # when there is one, so that runs without keep their summary.json byte for byte)
    unissued = sum(1 for t in trips[controller.issued:]
                   if t.request.time_s < scenario.duration_s)
    return {
        **({"requests_after_last_step": unissued} if unissued else {}),
        "answer_rate_pct": 100.0 * len(in_window) / len(issued) if issued else float("nan"),
        "served_pct": 100.0 * len(done) / len(issued) if issued else float("nan"),
        "riding_at_end": riding_at_end,
        "completed_in_window": len(in_window),
        "avg_wait_s": float(np.sum(completed_wait) / len(done)) if done else float("nan"),
        "shared_orders": sum(1 for t in issued if t.shared),
        "shared_km": float(km[2]),
        "empty_km": float(km[0]),
        "one_aboard_km": float(km[1]),
        "requests": len(issued),
        "completed": len(done),
        "picked_up": len(waits),
        "status_counts": counts,
        "cancelled": counts.get("cancelled", 0),
        "shared_completed": len(shared_done),
        "mean_detour_ratio_shared": float(np.mean(detours)) if detours else float("nan"),
        # largest ride / direct distance, whatever the detour rule bounds
        "max_detour_ratio_shared": max(ratio[True], default=float("nan")),
        "max_detour_ratio_alone": max(ratio[False], default=float("nan")),
        "alone_over_alpha_pct": 100.0 * alone_over / len(alone) if alone else float("nan"),
        "vehicle_km_per_served": float(km.sum() / len(done)) if done else float("nan"),
        "pickup_eta_error_s_median": float(np.median(eta_err)) if len(eta_err) else float("nan"),
        "pickup_eta_error_s_p90": float(np.percentile(eta_err, 90)) if len(eta_err)
        else float("nan"),
        "pickups_later_than_max_wait": len(late),
        "plans": int(len(plan_ms)),
        "refused_routes": controller.counters.refused_routes,
        "planner_errors": controller.counters.planner_errors,
        "teleports": controller.world.teleports,
        # SUMO took them out (with their riders: status lost), the world put them back
        **({"taxis_put_back": put_back} if put_back else {}),
        # SUMO inserts a taxi only when its start lane has room: large fleets wait a little
        "taxis_never_inserted": int(np.isnan(inserted).sum()),
        "last_taxi_inserted_s": float(np.nanmax(inserted)) if np.isfinite(inserted).any()
        else float("nan"),
        "policy": str(scenario.policy),
        "fleet": scenario.fleet.size,
        "seed": scenario.seed,
    }


def run_checks(controller: Controller, scenario: Scenario) -> dict[str, str]:
    """End-of-run invariants; returns the failed ones (name → what went wrong)."""
    failed: dict[str, str] = {}
    final = {TripStatus.COMPLETED, TripStatus.CANCELLED, TripStatus.WAITING_AT_END,
             TripStatus.ASSIGNED_AT_END, TripStatus.RIDING_AT_END, TripStatus.ZERO_LENGTH,
             TripStatus.LOST}
    issued = controller.trips[:controller.issued]
    open_ = [t.request.id for t in issued if t.status not in final]
    if open_:
        failed["request_states"] = f"{len(open_)} requests without a final state, e.g. {open_[0]}"
    if controller.counters.max_aboard > scenario.fleet.capacity:
        failed["capacity"] = (f"{controller.counters.max_aboard} riders aboard one taxi, "
                              f"capacity {scenario.fleet.capacity}")
    # each rider's bound (Trip.ride_bound_m): α × direct distance (RoadGraph.direct_distance_m);
    # under the "remaining" rule, a pooled rider A's ride so far + α × A's remaining shortest
    # distance when B joined; for a planned ride, the planner's budget_factor × direct distance
    tol = scenario.matching.ride_tolerance_m
    rule = scenario.matching.detour_rule.value
    # SUMO's own dispatchers bound no ride by α (greedyShared bounds time losses): not checked
    bounded = () if sumo_dispatch(scenario.policy) is not None else (
        (True, "detour", "shared"), (False, "detour_alone", "solo"))
    for shared, name, who in bounded:
        over = [t.request.id for t in controller.trips if t.status is TripStatus.COMPLETED
                and t.shared is shared
                and t.odometer_dropoff_m - t.odometer_pickup_m > t.ride_bound_m + tol]
        if over:
            failed[name] = (f"{len(over)} {who} riders rode more than their bound "
                            f"(detour rule {rule}) + {tol:g} m, e.g. {over[0]}")
    snap = controller.world.taxis()
    bad = [tx for tx in controller.taxis
           if not (np.isfinite(tx.km_by_occupancy).all() and (tx.km_by_occupancy >= 0).all())]
    if bad:
        failed["distance_sign"] = (f"{len(bad)} taxis with a negative or non-finite distance, "
                                   f"e.g. {bad[0].id}: km by occupancy "
                                   f"{bad[0].km_by_occupancy.tolist()}")
    for k, tx in enumerate(controller.taxis):
        if abs(tx.km_by_occupancy.sum() - snap.odometer_m[k] / 1000.0) > 1e-6:
            failed["distance"] = (f"{tx.id}: distances by occupancy add to "
                                  f"{tx.km_by_occupancy.sum():.4f} km, odometer "
                                  f"{snap.odometer_m[k] / 1000:.4f} km")
            break
    return failed


def open_run(scenario: Scenario, net_path: Path | None, net: Network, demand, run_dir: Path,
             rng: np.random.Generator, gui: bool = False) -> Controller:
    """Write the run's header files, start SUMO (in sumo-gui with ``gui``) and return a
    controller ready to step."""
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "scenario.toml").write_text(scenario_to_toml(scenario))
    _write_json(run_dir / "summary.json", {"status": RunStatus.RUNNING, "model_version": MODEL_VERSION,
                                           "scenario": scenario_to_dict(scenario)})
    graph = RoadGraph(net, scenario.routing)
    logs = {
        "requests": CsvLog(run_dir / "requests.csv", records.REQUEST_COLUMNS),
        "plans": CsvLog(run_dir / "plans.csv", records.PLAN_COLUMNS),
        "network": CsvLog(run_dir / "network.csv", records.NETWORK_COLUMNS),
        "edge_speeds": CsvLog(run_dir / "edge_speeds.csv", records.EDGE_SPEED_COLUMNS),
    }
    if scenario.record_positions_s > 0:
        logs["positions"] = records.PositionLog(run_dir / "positions.csv",
                                                scenario.record_positions_s)
    world = make_world(scenario, net_path, net, graph, demand, run_dir, gui=gui)
    tt = TravelTimes(scenario.travel_time, net.edge_length_m, net.edge_speed_mps,
                     world.uniform_speed_mps)
    recorder = Recorder(net, logs, tt, scenario.travel_time.sample_period_s,
                        scenario.record_interval_s, str(scenario.policy))
    if sumo_dispatch(scenario.policy) is not None:
        from cosim.native import NativeDispatchController
        from cosim.policy import NoShare

        return NativeDispatchController(scenario, net, graph, world, demand.requests,
                                        demand.rates_at, NoShare(), recorder, rng)
    env = PolicyEnv(net=net, planner_settings=scenario.planner,
                    make_planner=lambda aware: route_planner(scenario, net, aware))
    policy = make_policy(str(scenario.policy), dict(scenario.policy_settings), env)
    return Controller(scenario, net, graph, world, demand.requests, demand.rates_at, policy,
                      recorder, rng, trusted=not is_reference(str(scenario.policy)))


def route_planner(scenario: Scenario, net: Network, aware: bool):
    """The paper's route planner with the scenario's ``[planner]`` settings; ``aware``: with
    ``proposed-aware``'s detour price and budget-aware attraction."""
    from planner import PlannerParams, RoutePlanner
    from planner.params import Backend, Competition, Objective

    p = scenario.planner
    return RoutePlanner(net, PlannerParams(
        zeta=p.zeta, eta=p.eta, alpha=scenario.matching.alpha,
        wait_s=scenario.matching.max_wait_s, radius_factor=p.competition_radius_factor,
        objective=Objective(p.objective), backend=Backend(p.backend),
        time_limit_s=p.time_limit_s,
        detour_price_per_m=p.detour_price_per_km / 1000.0 if aware else 0.0,
        budget_aware=aware and p.aware_attraction, competition=Competition(p.competition),
        competition_spread_s=p.competition_spread_s, hazard_scale=p.hazard_scale,
        base_hazard=p.base_hazard, paths=scenario.routing))


def close_run(controller: Controller, run_dir: Path, status: str, extra: dict,
              timing: dict | None = None) -> dict:
    """Write taxi distances, summary.json and timing.json, stop SUMO, close the logs.

    summary.json holds only what the scenario and seed determine (same seed, same bytes);
    wall-clock figures go to timing.json. Returns the summary with the timings merged in."""
    simulated_s = controller.world.time_s
    timing = dict(timing or {})
    for key, times in (("plan_ms", controller.counters.plan_times_ms),
                       ("plan_cpu_ms", controller.counters.plan_cpu_ms)):
        ms = np.array(times)
        timing.update({f"{key}_p50": float(np.percentile(ms, 50)) if len(ms) else None,
                       f"{key}_p95": float(np.percentile(ms, 95)) if len(ms) else None,
                       f"{key}_max": float(ms.max()) if len(ms) else None})
    try:
        _write_taxi_distance(run_dir, controller)
        write_world_outputs(controller, run_dir)
    finally:
        controller.world.close()
        for lg in controller.recorder.logs.values():
            with contextlib.suppress(OSError):  # a failed write has raised already
                lg.close()
    summary = {"status": status, "model_version": MODEL_VERSION,
               **summarise(controller.trips, controller, controller.s),
               **extra, "simulated_s": simulated_s, "scenario": scenario_to_dict(controller.s)}
    _write_json(run_dir / "timing.json", timing)
    _write_json(run_dir / "summary.json", summary)  # last: "complete" only once all is written
    return {**summary, **timing}


def check_out_dir(run_dir: Path, run_folder: bool = False) -> None:
    """Refuse an output location the run cannot or must not use (before anything is written):
    a file, a path with ',', a folder inside a run's folder. ``run_folder``: ``run_dir`` is the
    run's own folder (it may hold a run: this one's), else a runs folder."""
    for parent in [run_dir, *run_dir.parents]:
        if parent.exists():
            if not parent.is_dir():
                raise RunInputError(f"output folder {parent} is a file: expected a folder "
                                    "(--out)")
            break
    for parent in (run_dir.resolve().parents if run_folder else
                   [run_dir.resolve(), *run_dir.resolve().parents]):
        if (parent / "summary.json").is_file() and ((parent / "scenario.toml").is_file()
                                                    or (parent / RESTORED_FILE).is_file()):
            raise RunInputError(f"output folder {run_dir} is inside the folder of run "
                                f"{parent.name} ({parent}, {_existing_state(parent)}): expected "
                                "a runs folder beside it, e.g. its parent (--out)")
    if "," in str(run_dir.resolve()):
        raise RunInputError(f"output folder {run_dir.resolve()} contains ',': SUMO splits its "
                            "file lists on commas; choose a path without one (--out)")


def _existing_state(run_dir: Path) -> str:
    """``absent``, ``empty``, a run's status, or ``foreign`` (a folder that is no run folder)."""
    if not run_dir.exists():
        return "absent"
    names = {p.name for p in run_dir.iterdir()} - {LOCK_FILE}
    if not names:
        return "empty"
    if "summary.json" in names:
        try:
            return str(json.loads((run_dir / "summary.json").read_text()).get("status"))
        except (OSError, ValueError, AttributeError):
            return "unreadable"
    return "started" if "scenario.toml" in names else "foreign"


@contextlib.contextmanager
def run_lock(run_dir: Path):
    """Create ``run_dir`` if needed and hold its ``run.lock`` for as long as the run lives; refuse
    (:class:`RunRefused`) a folder locked by another run, one holding a complete run and one
    that is not a run folder."""
    state = _existing_state(run_dir)
    if state == "foreign":
        raise RunRefused(f"run folder {run_dir} exists and is not a run folder (no summary.json "
                         "or scenario.toml): nothing is written there; move it away or choose "
                         "another --out")
    _refuse_complete(run_dir, state)  # before the lock, which would touch run.lock's mtime
    # an flock on the file (as the sweep's children take it), kept when released
    lock = FileLock(run_dir / LOCK_FILE, mode=0o644, blocking=False, preserve_lock_file=True)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        lock.acquire()
    except Timeout:
        raise RunRefused(f"run folder {run_dir} is in use by another run ({LOCK_FILE} is "
                         "locked); nothing was written") from None
    except OSError as exc:
        raise RunInputError(f"cannot create the run folder {run_dir}: {exc.strerror}") from None
    try:
        _refuse_complete(run_dir, _existing_state(run_dir))  # again, now that no one else can
        yield
    finally:
        lock.release()


def _refuse_complete(run_dir: Path, state: str) -> None:
    if state == RunStatus.COMPLETE:
        raise RunRefused(f"run folder {run_dir} holds a complete run, which is never "
                         "overwritten: refused; move it away or change the scenario "
                         "(e.g. --set name=NEW) to run it again")


def run(scenario: Scenario, out_root: Path = DEFAULT_RUNS, progress: bool = False,
        run_dir: Path | None = None, gui: bool = False,
        screenshot: Path | None = None) -> RunResult:
    """Run one scenario to the end (or until interrupted) and return where its outputs are.
    ``gui``: in a sumo-gui window (through traci), for watching a short run; ``screenshot``:
    save the view there just before the last step (gui only).

    Bad inputs and unusable output folders raise :class:`RunInputError` (or the loader's own
    error) before anything is written, or, if found during set-up, after summary.json says
    ``failed``; an internal fault during set-up is raised likewise; one during stepping ends the
    run ``failed`` (traceback in summary.json)."""
    run_dir = Path(run_dir) if run_dir else Path(out_root) / scenario.run_id()
    check_out_dir(run_dir, run_folder=True)
    stop = _StopRequest()
    previous = {}
    if threading.current_thread() is threading.main_thread():  # signals need the main thread
        previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        net_path, net = world_network(scenario)
        with run_lock(run_dir):
            return _run_locked(scenario, net_path, net, run_dir, progress, stop, gui, screenshot)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _run_locked(scenario: Scenario, net_path: Path | None, net: Network, run_dir: Path,
                progress: bool, stop: _StopRequest, gui: bool = False,
                screenshot: Path | None = None) -> RunResult:

    t_setup, c_setup = time.perf_counter(), cpu_s()
    header = {"status": RunStatus.RUNNING, "model_version": MODEL_VERSION,
              "scenario": scenario_to_dict(scenario), **input_record(scenario)}
    controller = None
    component = None
    try:
        _write_json(run_dir / "summary.json", header)
        net_path, net, component = routable_world_network(scenario, net_path, net, run_dir)
        rng = np.random.default_rng(scenario.seed)
        demand = world_demand(scenario, net, net_path, run_dir)
        controller = open_run(scenario, net_path, net, demand, run_dir, rng, gui=gui)
        stop.immediate = False
    except BaseException as exc:
        stop.immediate = False
        if controller is not None:
            controller.world.close()
        else:
            close_stray_simulation()
        interrupted = isinstance(exc, KeyboardInterrupt | RunInterrupted)
        status = RunStatus.INTERRUPTED if interrupted else RunStatus.FAILED
        error = "".join(traceback.format_exception(exc))
        summary = {**header, "status": status, "phase": "setup", "error": error}
        _write_final_summary(run_dir, summary)
        if interrupted:
            return RunResult(run_dir, status, summary)
        raise
    setup_s, setup_cpu = time.perf_counter() - t_setup, cpu_s() - c_setup
    status, error, failed = RunStatus.COMPLETE, "", {}
    t0, c0 = time.perf_counter(), cpu_s()
    bar = None
    try:
        controller.add_fleet()
        n_steps = int(round(scenario.duration_s / scenario.step_length_s))
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=n_steps, unit="step", desc=str(scenario.policy), mininterval=2.0)
        for i in range(n_steps):
            if stop.signal is not None:
                raise RunInterrupted()
            _step(controller, screenshot if i == n_steps - 1 else None)
            if bar is not None and i % 60 == 59:
                bar.update(60)
                bar.set_postfix_str(f"requests {controller.issued} "
                                    f"waiting {len(controller.pool)}")
        _wind_down(controller, scenario, stop)
        controller.finish()
        failed = run_checks(controller, scenario)
        if failed:
            status = RunStatus.CHECK_FAILED
            log.error("run %s failed its checks: %s", run_dir.name, failed)
    except (KeyboardInterrupt, RunInterrupted):
        status = RunStatus.INTERRUPTED
        _finish_quietly(controller)
    except Exception as exc:
        status, error = RunStatus.FAILED, "".join(traceback.format_exception(exc))
        log.error("run %s failed: %s", run_dir.name, exc)
        _finish_quietly(controller)
    finally:
        if bar is not None:
            bar.close()
    timing = {"wall_time_s": time.perf_counter() - t0, "setup_time_s": setup_s,
              # the part of the loop spent inside the world's steps (SUMO or the paper world)
              "world_step_time_s": getattr(controller.world, "step_wall_s", None),
              # CPU over the same spans (set-up: with its children, e.g. duarouter)
              "loop_cpu_s": cpu_s() - c0, "setup_cpu_s": setup_cpu,
              "world_step_cpu_s": getattr(controller.world, "step_cpu_s", None),
              "steps": getattr(controller.world, "steps", None),
              # the controller's step by phase ("world": the world's step with its adapter)
              "step_phase_cpu_s": dict(controller.counters.clock.cpu_s)}
    extra = {"failed_checks": failed, "error": error,
             "network": component.to_dict() if component is not None else None,
             **input_record(scenario)}
    if demand.replay is not None:
        extra["replay"] = _replay_counts(demand.replay, controller, status)
    try:
        summary = close_run(controller, run_dir, status, extra, timing)
    except Exception as exc:  # the outputs could not be written (disk full, ...)
        log.error("run %s: writing its outputs failed: %s", run_dir.name, exc)
        controller.world.close()
        summary = {**header, "status": RunStatus.FAILED, "phase": "writing",
                   "error": error + "".join(traceback.format_exception(exc))}
        _write_final_summary(run_dir, summary)
    return RunResult(run_dir, str(summary["status"]), summary)


def _wind_down(controller: Controller, scenario: Scenario, stop: _StopRequest) -> None:
    """``demand.wind_down_s``: after the demand window no request is issued; the run goes on
    until every accepted rider is delivered (and the pool is empty), at most that long."""
    if scenario.demand.wind_down_s <= 0:
        return
    controller.window_end_s = controller.world.time_s
    controller.issuing = False
    for _ in range(int(round(scenario.demand.wind_down_s / scenario.step_length_s))):
        if not controller.riders_open():
            break
        if stop.signal is not None:
            raise RunInterrupted()
        controller.step()


def cpu_s() -> float:
    """CPU time (user + system) of this process and of its finished children."""
    own, kids = (resource.getrusage(who) for who in (resource.RUSAGE_SELF,
                                                     resource.RUSAGE_CHILDREN))
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _replay_counts(replay: dict, controller: Controller, status: str) -> dict:
    """The replay's report with the requests due within the duration that no step reached (due
    after the last step began) counted as dropped, so its requests are the run's issued ones."""
    late = len(controller.trips) - controller.issued
    if not late or status not in (RunStatus.COMPLETE, RunStatus.CHECK_FAILED):
        return replay
    return {**replay, "requests": replay["requests"] - late,
            "dropped": {**replay["dropped"], "after_last_step": late}}


def _step(controller: Controller, screenshot: Path | None) -> None:
    """One control step; with ``screenshot``, sumo-gui saves its view during it."""
    if screenshot is not None:
        controller.world.screenshot(screenshot)
    controller.step()


def _finish_quietly(controller: Controller) -> None:
    """The controller's end-of-run bookkeeping, which may fail for the same reason the run did."""
    try:
        controller.finish()
    except Exception as exc:
        log.error("could not write the open requests' end states: %s", exc)


def _write_final_summary(run_dir: Path, summary: dict) -> None:
    """summary.json with its final status; in place over the ``running`` one if a new file cannot
    be written (disk full)."""
    path = run_dir / "summary.json"
    try:
        _write_json(path, summary)
        return
    except (OSError, ValueError) as exc:
        log.error("could not write %s: %s", path, exc)
    with contextlib.suppress(OSError):
        path.with_suffix(".json.tmp").unlink()
    lines = [ln for ln in str(summary.get("error", "")).splitlines() if ln.strip()]
    small = {"status": summary["status"], "model_version": MODEL_VERSION,
             "phase": summary.get("phase", ""), "error": (lines[-1] if lines else "")[:2000],
             "note": "summary written in place: the full summary could not be written"}
    blob = json.dumps(small, allow_nan=False).encode()
    try:
        size = path.stat().st_size
        if len(blob) > size:
            small["error"] = small["error"][:max(0, size - len(blob) + len(small["error"]))]
            blob = json.dumps(small).encode()
        fd = os.open(path, os.O_WRONLY)
        try:
            os.write(fd, blob + b" " * (size - len(blob)))
        finally:
            os.close(fd)
    except OSError as exc:
        log.error("could not mark %s %s in place either: %s", path, summary["status"], exc)


def _write_taxi_distance(run_dir: Path, controller: Controller) -> None:
    lg = CsvLog(run_dir / "taxi_distance.csv", records.TAXI_DISTANCE_COLUMNS)
    odo = controller.recorder.last_odometer
    lg.write_many([{"taxi": tx.id, "km_empty": tx.km_by_occupancy[0],
                    "km_one_aboard": tx.km_by_occupancy[1], "km_two_aboard": tx.km_by_occupancy[2],
                    "km_total": tx.km_by_occupancy.sum(),
                    "odometer_km": float(odo[k]) / 1000 if k < len(odo) else float("nan")}
                   for k, tx in enumerate(controller.taxis)])
    lg.close()


def _write_json(path: Path, obj: dict) -> None:
    text = json.dumps(_finite(obj), indent=2, default=_json_default, allow_nan=False)
    if obj.get("status") == RunStatus.RUNNING:  # room for an in-place "failed" should the disk fill up
        text += " " * max(0, SUMMARY_ROOM - len(text.encode()))
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def _finite(o):
    """NaN/inf → null, so summary.json is strict JSON."""
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_finite(v) for v in o]
    if isinstance(o, float | np.floating) and not np.isfinite(o):
        return None
    return o


def _json_default(o):
    if isinstance(o, np.integer | np.floating):
        return o.item()
    raise TypeError(type(o))
