"""The paper's comparison (``make cosim``): four runs in parallel processes, then the table.

proposed, shortest, noshare (fleet as in the scenario) and noshare with a 20 % larger fleet,
same seed and demand. Each run is its own process (libsumo allows one simulation per process).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from analysis.table import ABOARD_AT_END, ABOARD_FLAG_SHARE, PAPER_DURATION_S, PAPER_TABLE
from cosim.scenario import Policy, Scenario, input_files
from cosim.schema import METRICS, RunStatus


def comparison_scenarios(base: Scenario) -> dict[str, Scenario]:
    """The four runs of the paper's Table I."""
    bigger = dataclasses.replace(base.fleet, size=int(math.ceil(base.fleet.size * 1.2)))
    return {
        "proposed": dataclasses.replace(base, policy=Policy.PROPOSED),
        "shortest": dataclasses.replace(base, policy=Policy.SHORTEST),
        "noshare": dataclasses.replace(base, policy=Policy.NOSHARE),
        "noshare +20%": dataclasses.replace(base, policy=Policy.NOSHARE, fleet=bigger),
    }


#: in a pool worker: the comparison is being stopped, start no further run
_STOPPING = False


def _worker_init() -> None:
    """A pool worker leaves Ctrl-C to the parent, which stops the runs itself (an idle worker
    killed by it would break the pool and take the other runs' results with it); the
    parent's SIGTERM stops the run in progress (run()'s own handler) and every later one."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _stop_worker)


def _stop_worker(signum, frame) -> None:
    global _STOPPING
    _STOPPING = True


def _run_one(scenario: Scenario, out: Path):
    import logging

    from cosim.run import RunInterrupted, run

    global _STOPPING
    if _STOPPING:  # a task the pool had handed this worker before the stop
        return None, NOT_STARTED, {}
    logging.basicConfig(level=logging.WARNING)
    try:
        result = run(scenario, out, progress=False)
    except RunInterrupted:  # stopped before its folder was made: nothing written
        _STOPPING = True
        return None, RunStatus.INTERRUPTED, {}
    if result.status == RunStatus.INTERRUPTED:  # only the parent's stop interrupts a run here
        _STOPPING = True
    return result.run_dir, result.status, result.summary


NOT_STARTED = "not started"


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM stops the comparison as Ctrl-C does (the default would kill this process at
    once and leave its workers running their runs to the end); yields what stopped it."""
    import signal

    stopped: dict[str, str] = {}

    def stop(signum, frame):
        stopped["name"] = signal.Signals(signum).name
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield stopped
    finally:
        signal.signal(signal.SIGTERM, previous)


def is_paper_scenario(s: Scenario) -> bool:
    """The Shenzhen network and demand model: no input file of the user's, no synthetic OD."""
    return not input_files(s) and not s.demand.synthetic_uniform


def flags(base: Scenario, rows: dict[str, dict]) -> list[str]:
    """What makes the comparison's numbers unlike the paper's: another scenario, a run shorter
    than 3 h, riders still aboard at the end (as ``analysis table`` flags them)."""
    out = []
    if not is_paper_scenario(base):
        out.append("note: another scenario than the paper's (own network, requests or SUMO "
                   "files): the paper's numbers are not shown")
    if base.duration_s < PAPER_DURATION_S:
        out.append(f"SHORT RUN: {base.duration_s / 3600:.3g} h simulated (the paper: 3 h): the "
                   "demand peak is not reached and rides under way are not answered, so the "
                   "answer rates are not comparable with the paper's")
    for name, summary in rows.items():
        n = int((summary.get("status_counts") or {}).get(ABOARD_AT_END, 0) or 0)
        requests = int(summary.get("requests") or 0)
        if requests and n / requests > ABOARD_FLAG_SHARE:
            out.append(f"RIDERS ABOARD AT THE END: {name}: {n} of {requests} requests "
                       f"({n / requests:.0%}) were still riding when the run ended (counted "
                       "as not answered)")
    return out


def format_table(rows: dict[str, dict], show_paper: bool = True) -> str:
    """Ours beside the paper's (``show_paper``: for the paper's scenario only), one line each."""
    head = (f"{'policy':<14}{'':>6}{'answer %':>10}{'wait s':>9}{'shared':>8}"
            f"{'shared km':>11}{'empty km':>10}{'served %':>10}{'aboard':>8}")
    lines = [head, "-" * len(head)]
    for name, summary in rows.items():
        # served_pct and the riders aboard at the end of the window beside the paper's metrics
        ours = [summary.get(m) for m in (*METRICS, "served_pct", "riding_at_end")]
        paper = PAPER_TABLE.get(name) if show_paper else None
        for label, vals in (("ours", ours), ("paper", paper and (*paper, None, None))):
            if vals is None:
                continue
            cells = []
            for v, w, fmt in zip(vals, (10, 9, 8, 11, 10, 10, 8),
                                 (".1f", ".1f", "d", ".1f", ".1f", ".1f", "d"), strict=True):
                cells.append(f"{'–':>{w}}" if v is None or v != v else f"{v:>{w}{fmt}}")
            lines.append(f"{name if label == 'ours' else '':<14}{label:>6}" + "".join(cells))
    return "\n".join(lines)


def next_steps(out: Path) -> str:
    """What to do with the runs of a comparison: the report, the notebooks, where they are."""
    from cosim.run import DEFAULT_RUNS

    out = Path(out)
    folder = f" RUNS_DIR={out}" if out.resolve() != DEFAULT_RUNS.resolve() else ""
    report = out / "report"
    steps = [
        (f"make report{folder}", f"{report / 'index.html'}: Table I, every figure"),
        (f"make notebooks{folder}", f"{report / 'notebooks'}/*.html: the notebooks, run on "
                                    "these runs"),
        ("the runs", f"{out}/<run_id>/, one folder per run (README: Outputs)"),
    ]
    width = max(len(a) for a, _ in steps) + 2
    return "\n".join(["Next steps:", *(f"  {a:<{width}}{b}" for a, b in steps)])


def compare(base: Scenario, out: Path, workers: int = 2) -> int:
    """Run the four scenarios, print the table; non-zero exit if a run did not complete.

    A run already complete in ``out`` (same scenario, same model version) is not run again: its
    summary is reused and the line says so."""
    from cosim.experiments.sweep_child import read_status, read_summary

    scenarios = comparison_scenarios(base)
    results: dict[str, tuple] = {}
    t0 = time.perf_counter()
    todo = {}
    for name, s in scenarios.items():
        run_dir = Path(out) / s.run_id()
        if read_status(run_dir) == RunStatus.COMPLETE:
            results[name] = (run_dir, RunStatus.COMPLETE, read_summary(run_dir))
            print(f"[{0:7.0f} s] {name}: complete already, reused {run_dir}", flush=True)
        else:
            todo[name] = s
    ctx = multiprocessing.get_context("spawn")
    interrupted = ""
    with _sigterm_as_interrupt() as stopped, \
            ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                initializer=_worker_init) as pool:
        futures = {pool.submit(_run_one, s, out): name for name, s in todo.items()}
        try:
            for fut in as_completed(futures):
                name = futures[fut]
                try:
                    results[name] = fut.result()
                except Exception as exc:  # a crashed worker must not hide the other runs
                    from cosim.run import RunRefused

                    kind = "refused" if isinstance(exc, RunRefused) else "crashed"
                    results[name] = (None, f"{kind}: {exc}", {})
                run_dir, status, _ = results[name]
                print(f"[{time.perf_counter() - t0:7.0f} s] {name}: {status} {run_dir or ''}",
                      flush=True)
        except KeyboardInterrupt:
            interrupted = stopped.get("name", "Ctrl-C")
            _stop_workers(pool)
    if interrupted:  # what each run left, read from its folder
        for name, s in todo.items():
            if name not in results:
                run_dir = Path(out) / s.run_id()
                status = read_status(run_dir)
                results[name] = (run_dir if run_dir.exists() else None,
                                 status if status != RunStatus.MISSING else NOT_STARTED,
                                 read_summary(run_dir) if status == RunStatus.COMPLETE else {})
    ordered = {n: results[n][2] for n in scenarios if results[n][2]}
    print()
    print(format_table(ordered, show_paper=is_paper_scenario(base)))
    for line in flags(base, ordered):
        print(line)
    print()
    for name in scenarios:
        run_dir, status, _ = results[name]
        print(f"{name:<14} {status:<12} {run_dir or ''}")
    bad = [n for n in scenarios if results[n][1] != RunStatus.COMPLETE]
    if bad:
        print(f"not complete: {', '.join(bad)}", file=sys.stderr)
    if interrupted:
        print(f"interrupted ({interrupted}): the runs stopped keep what they wrote; the same "
              "command again reuses the complete ones and redoes the rest", file=sys.stderr)
        return 143 if interrupted == "SIGTERM" else 130
    print()
    print(next_steps(out))
    return 1 if bad else 0


def _stop_workers(pool: ProcessPoolExecutor) -> None:
    """SIGTERM every worker of the pool: a run stops at its next step boundary and writes what
    it has (``interrupted``) and a worker starts no further run (:func:`_run_one`); the
    pool's close then waits for them."""
    import os
    import signal

    for proc in multiprocessing.active_children():
        if proc.pid is not None:
            try:
                os.kill(proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
    pool.shutdown(wait=True, cancel_futures=True)
