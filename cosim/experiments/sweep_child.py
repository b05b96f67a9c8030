"""One run of a sweep, as executed on a dask worker: a fresh ``python`` process per simulation.

:func:`execute_run` is the dask task. It takes the run's lock, skips the run if its
``summary.json`` already says ``complete``, otherwise writes the resolved ``scenario.toml`` into a
fresh work folder ``<study out>/.sweep/new/<run_id>/`` and starts
``python -m cosim.experiments.sweep_child WORK_DIR RUN_ID PARENT_PID``, which loads that scenario
and calls :func:`cosim.run.run`. When the run process has ended, the work folder replaces the run
folder (the old one is moved to
``.sweep/old/`` and then removed), except that a run that is complete under an older model version
(``outdated``) is replaced only by a finished run (``complete`` or ``check_failed``): a failed or
interrupted attempt is kept in ``.sweep/failed/<run_id>/`` and the outdated result stays. So a
complete summary never turns into ``running``. A folder at the run's place that is not a run folder
is never touched (the run fails, saying so), and neither is one that a live ``python -m cosim run``
holds (its ``run.lock``). Why a subprocess: libsumo keeps global state
per process (one simulation per process), and a SUMO crash (segfault, abort, out of memory) then
kills only that subprocess; the dask worker survives, records the crash in ``summary.json`` and
takes the next run in a clean process.

Files beside the run folders, in ``<study out>/.sweep/``: ``<run_id>.lock`` (``flock``-ed for as
long as a simulation of that run is alive; the subprocess inherits the locked descriptor, so a
run orphaned by a dying worker still holds it and a rescheduled copy waits for it to end instead of
writing into the same folder) and ``<run_id>.attempts`` (how many times this sweep launched the
run; the driver resets it when it first submits the run).

Fault injection, for the tests only: ``COSIM_SWEEP_TEST_FAULT=kill-run:<marker>`` makes the first
subprocess that creates ``<marker>`` mark its run ``running`` and SIGKILL itself (a SUMO crash
mid-run); ``kill-worker:<marker>`` makes it SIGKILL its dask worker instead (a lost worker).
Unset, it does nothing.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import traceback
from pathlib import Path

from cosim import is_current
from cosim.schema import RunStatus

FINAL = (RunStatus.COMPLETE, RunStatus.CHECK_FAILED, RunStatus.FAILED, RunStatus.INTERRUPTED)
FAULT_ENV = "COSIM_SWEEP_TEST_FAULT"
LOCK_WAIT_S = 600.0  # how long a task waits for an orphaned copy of its run to finish


def sweep_dir(run_dir: Path) -> Path:
    return run_dir.parent / ".sweep"


def read_status(run_dir: Path) -> str:
    """The ``status`` in the run's summary.json; ``missing`` if none, ``unreadable`` if broken,
    ``outdated`` if it is complete but simulated by a model version older than one that
    changed it (its world, or, for a version that changed only some runs, this run:
    :func:`cosim.is_current`)."""
    path = run_dir / "summary.json"
    if not path.is_file():
        return RunStatus.MISSING
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError):
        return "unreadable"
    status = str(summary.get("status", "unreadable"))
    world = (summary.get("scenario") or {}).get("world", "sumo")
    if status == RunStatus.COMPLETE and not is_current(summary.get("model_version", 1), world,
                                                  run_dir):
        return RunStatus.OUTDATED
    return status


def read_summary(run_dir: Path) -> dict:
    try:
        return json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return {}


def error_line(error: str) -> str:
    """One line for a table: the last line of a traceback (the exception and its message)."""
    lines = [ln.strip() for ln in (error or "").strip().splitlines() if ln.strip()]
    return lines[-1][:300] if lines else ""


def _write_json(path: Path, obj: dict) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(obj, indent=2, allow_nan=False, default=str))
    tmp.replace(path)


@contextlib.contextmanager
def _run_lock(path: Path, wait_s: float = LOCK_WAIT_S):
    """An exclusive ``flock`` on ``path``; yields the open descriptor (to hand to the child)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"run {path.stem} is still locked by another process "
                                       f"after {wait_s:.0f} s") from None
                time.sleep(0.5)
        yield fd
    finally:
        os.close(fd)


def _bump_attempts(path: Path) -> int:
    try:
        n = int(path.read_text().strip() or 0)
    except (OSError, ValueError):
        n = 0
    path.write_text(f"{n + 1}\n")
    return n + 1


def read_attempts(run_dir: Path) -> int:
    try:
        return int((sweep_dir(run_dir) / f"{run_dir.name}.attempts").read_text().strip() or 0)
    except (OSError, ValueError):
        return 0


def reset_attempts(run_dir: Path) -> None:
    path = sweep_dir(run_dir) / f"{run_dir.name}.attempts"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("0\n")


def _describe_exit(rc: int) -> str:
    if rc < 0:
        try:
            return f"killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return f"exited with code {rc}"


def _log_tail(path: Path, n: int = 20) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


def _is_run_folder(path: Path) -> bool:
    return path.is_dir() and any((path / n).is_file() for n in ("summary.json", "scenario.toml"))


def _try_lock(path: Path) -> int | None:
    """An open descriptor holding an exclusive ``flock`` on ``path``, or None if it is held."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return fd


def _remove(path: Path) -> None:
    """Delete a folder, or only the link where ``path`` is a link to one (a run linked in from
    another study stays whole there)."""
    if path.is_symlink():
        path.unlink()
    elif path.exists():
        shutil.rmtree(path)


def _replace_dir(target: Path, new: Path, trash: Path) -> None:
    """Move ``new`` to ``target``; an existing ``target`` goes to ``trash`` first, then away."""
    _remove(trash)
    trash.parent.mkdir(parents=True, exist_ok=True)
    target.parent.mkdir(parents=True, exist_ok=True)
    if target.exists() or target.is_symlink():
        target.rename(trash)
    new.rename(target)
    _remove(trash)


def _install(run_dir: Path, work: Path, status: str,
             held: int | None) -> tuple[str, str, str]:
    """Put the finished attempt in ``work`` in place of ``run_dir`` (see the module docstring).

    Returns the status and notes for the error text: one to put before the run's own error (the
    attempt was kept aside, the outdated result stays) and one after it (the attempt could not be
    installed: the status becomes ``failed``)."""
    from cosim.run import LOCK_FILE

    meta = sweep_dir(run_dir)
    aside = meta / "failed" / run_dir.name
    lock = None
    try:
        reason = ""
        if run_dir.exists() and not _is_run_folder(run_dir):
            reason = f"{run_dir} appeared during the run and is not a run folder; left alone"
        elif run_dir.exists() and held is None:
            lock = _try_lock(run_dir / LOCK_FILE)
            if lock is None:
                reason = f"{run_dir} is in use by another run ({LOCK_FILE}); left alone"
        if reason:
            _replace_dir(aside, work, meta / "old" / f"{run_dir.name}.failed")
            return RunStatus.FAILED, "", f"{reason}; this attempt is in {aside}"
        if read_status(run_dir) == RunStatus.OUTDATED \
                and status not in (RunStatus.COMPLETE, RunStatus.CHECK_FAILED):
            _replace_dir(aside, work, meta / "old" / f"{run_dir.name}.failed")
            return status, (f"{run_dir} (complete under an older model version) was kept; this "
                            f"attempt is in {aside}"), ""
        _replace_dir(run_dir, work, meta / "old" / run_dir.name)
        return status, "", ""
    finally:
        if lock is not None:
            os.close(lock)


def execute_run(spec: dict) -> dict:
    """The dask task: run one grid point in a subprocess (or skip it if complete).

    ``spec``: ``run_id``, ``run_dir`` (absolute), ``scenario_toml`` (the resolved scenario's text)
    and ``timeout_s`` (0 = no limit). Returns ``run_id``, ``status``, ``error`` (full text),
    ``attempts``, ``wall_s``, ``skipped``, ``host`` and ``summary`` (the run's summary.json)."""
    run_dir = Path(spec["run_dir"])
    run_id = spec["run_id"]
    meta = sweep_dir(run_dir)
    if spec.get("sweep_token") in _STOPPED:
        return _not_started(spec)
    with _run_lock(meta / f"{run_id}.lock") as fd:
        host = os.uname().nodename
        if spec.get("sweep_token") in _STOPPED:  # stopped while it waited for the lock
            return _not_started(spec)
        if read_status(run_dir) == RunStatus.COMPLETE:
            return {"run_id": run_id, "status": RunStatus.COMPLETE, "error": "", "skipped": True,
                    "attempts": read_attempts(run_dir), "wall_s": 0.0, "host": host,
                    "summary": read_summary(run_dir)}
        from cosim.run import LOCK_FILE

        if run_dir.exists() and not _is_run_folder(run_dir):
            return {"run_id": run_id, "status": RunStatus.FAILED, "skipped": True, "host": host,
                    "error": f"{run_dir} exists and is not a run folder (no summary.json or "
                             "scenario.toml): left alone; move it away",
                    "attempts": read_attempts(run_dir), "wall_s": 0.0, "summary": {}}
        held = _try_lock(run_dir / LOCK_FILE) if run_dir.exists() else None
        if run_dir.exists() and held is None:
            return {"run_id": run_id, "status": RunStatus.FAILED, "skipped": True, "host": host,
                    "error": f"{run_dir} is in use by another run ({LOCK_FILE} is locked): "
                             "left alone", "attempts": read_attempts(run_dir), "wall_s": 0.0,
                    "summary": {}}
        try:
            return _execute_locked(spec, run_dir, run_id, fd, host, held)
        finally:
            if held is not None:
                os.close(held)


#: (sweep token, run folder) -> the process running it, on this worker (see stop_runs)
_RUNNING: dict[tuple[str, str], subprocess.Popen] = {}
#: the sweeps (tokens) stopped on this worker: their runs not started yet never start
_STOPPED: set[str] = set()


def stop_runs(token: str) -> list[str]:
    """Stop the runs of the sweep ``token`` on this worker: SIGTERM the processes running
    (each writes what it has and ends ``interrupted`` within a step) and let none of its
    tasks still to come start one. An interrupted sweep calls it on every worker through
    ``client.run``, which does not wait for the busy task thread; only that sweep's runs are
    touched, whatever other sweeps share the workers. Returns the run folders it stopped."""
    _STOPPED.add(token)
    stopped = []
    for (owner, run_dir), proc in list(_RUNNING.items()):
        if owner == token and proc.poll() is None:
            proc.terminate()
            stopped.append(run_dir)
    return stopped


def _not_started(spec: dict) -> dict:
    """The result of a task whose sweep was stopped before its run started."""
    run_dir = Path(spec["run_dir"])
    return {"run_id": spec["run_id"], "status": RunStatus.INTERRUPTED, "skipped": True,
            "error": "the sweep was stopped before this run started", "host": os.uname().nodename,
            "attempts": read_attempts(run_dir), "wall_s": 0.0, "summary": {}}


def _execute_locked(spec: dict, run_dir: Path, run_id: str, fd: int, host: str,
                    held: int | None) -> dict:
    meta = sweep_dir(run_dir)
    attempts = _bump_attempts(meta / f"{run_id}.attempts")
    work = meta / "new" / run_id  # this sweep's own folder: a leftover is its own too
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    (work / "scenario.toml").write_text(spec["scenario_toml"])
    cmd = [sys.executable, "-m", "cosim.experiments.sweep_child", str(work), run_id, str(os.getpid())]
    timeout = float(spec.get("timeout_s") or 0) or None
    t0 = time.perf_counter()
    started_at = time.time()
    cpu0 = _children_cpu_s()
    timed_out = False
    with open(work / "sweep.log", "wb") as log:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log,
                                stderr=subprocess.STDOUT, pass_fds=(fd,))
        key = (str(spec.get("sweep_token", "")), str(run_dir))
        _RUNNING[key] = proc
        if key[0] in _STOPPED:  # stopped between the check above and now
            proc.terminate()
        try:
            rc = proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            timed_out = True
            proc.terminate()  # the run writes what it has and ends as "interrupted"
            try:
                rc = proc.wait(timeout=120)
            except subprocess.TimeoutExpired:
                proc.kill()
                rc = proc.wait()
        except BaseException:
            proc.kill()
            proc.wait()
            raise
        finally:
            _RUNNING.pop(key, None)
    wall = time.perf_counter() - t0
    cpu = _children_cpu_s() - cpu0  # one task at a time per worker: this run's CPU time
    summary = read_summary(work)
    status = str(summary.get("status", RunStatus.MISSING))
    error = str(summary.get("error") or "")
    stopped = timed_out or key[0] in _STOPPED
    if status not in FINAL and stopped and rc == -signal.SIGTERM:
        # SIGTERM before the process had its handler (its first ~0.1 s): it was stopped, not
        # broken; nothing of the run was written
        error = "stopped during the run process's start-up (no output yet)"
        status = RunStatus.INTERRUPTED
        summary = {**summary, "status": status, "error": error}
        _write_json(work / "summary.json", summary)
    elif status not in FINAL:  # the process died without writing its end: record why
        tail = _log_tail(work / "sweep.log")
        error = f"run process {_describe_exit(rc)} (summary.json said {status!r})\n{tail}"
        status = RunStatus.FAILED
        summary = {**summary, "status": status, "error": error}
        _write_json(work / "summary.json", summary)
    if timed_out:
        error = f"{error}\ntimed out after {timeout:g} s (study timeout_s)".strip()
        status = RunStatus.TIMEOUT
    _write_json(work / "sweep.json", {"run_id": run_id, "status": status,
                                      "attempt": attempts, "wall_s": wall, "cpu_s": cpu,
                                         "host": host, "exit": _describe_exit(rc),
                                         "started_at": started_at, "ended_at": time.time(),
                                         "worker_pid": os.getpid()})
    status, note_first, note_last = _install(run_dir, work, status, held)
    error = "\n".join(x for x in (note_first, error, note_last) if x)
    return {"run_id": run_id, "status": status, "error": error, "skipped": False,
            "attempts": attempts, "wall_s": wall, "cpu_s": cpu, "host": host,
            "summary": summary}


def _children_cpu_s() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


class Terminated(Exception):
    """SIGTERM before the run installed its own handler (timeout, worker gone)."""


def _on_sigterm(signum, frame):
    raise Terminated("SIGTERM: the run's time limit passed or its worker stopped")


def _die_with_parent(parent_pid: int) -> None:
    """SIGTERM this process when its parent (the dask worker) dies (Linux); the run then ends as
    ``interrupted`` instead of living on as an orphan."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os.kill(os.getpid(), signal.SIGTERM)


def _test_fault(run_dir: Path, parent_pid: int) -> None:
    spec = os.environ.get(FAULT_ENV, "")
    if not spec:
        return
    kind, _, marker = spec.partition(":")
    try:
        os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return  # the fault has happened already, in another run
    if kind == "kill-run":
        _write_json(run_dir / "summary.json", {"status": RunStatus.RUNNING})
        os.kill(os.getpid(), signal.SIGKILL)
    elif kind == "kill-worker":
        os.kill(parent_pid, signal.SIGKILL)
        time.sleep(30)  # PR_SET_PDEATHSIG's SIGTERM ends this process


def main(argv: list[str]) -> int:
    run_dir, run_id, parent_pid = Path(argv[0]), argv[1], int(argv[2])
    _die_with_parent(parent_pid)
    import logging

    logging.basicConfig(level=logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    scenario = None
    try:
        _test_fault(run_dir, parent_pid)
        from cosim.run import run
        from cosim.scenario import load_scenario

        scenario = load_scenario(run_dir / "scenario.toml")
        if scenario.run_id() != run_id:
            raise RuntimeError(f"the resolved scenario reloads as run {scenario.run_id()}, "
                               f"not {run_id}")
        result = run(scenario, run_dir.parent, progress=False, run_dir=run_dir)
        return 0 if result.status == RunStatus.COMPLETE else 1
    except BaseException as exc:  # noqa: BLE001 - anything before run()'s own handler
        from cosim.scenario import scenario_to_dict

        interrupted = (isinstance(exc, KeyboardInterrupt | Terminated)
                       or type(exc).__name__ == "RunInterrupted")
        _write_json(run_dir / "summary.json", {
            "status": RunStatus.INTERRUPTED if interrupted else RunStatus.FAILED,
            "error": "".join(traceback.format_exception(exc)),
            "scenario": scenario_to_dict(scenario) if scenario is not None else None})
        return 1


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, _on_sigterm)  # until run() installs its own
    sys.exit(main(sys.argv[1:]))
