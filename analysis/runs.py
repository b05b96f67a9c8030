"""Run directories: finding them, loading their summaries, checking their files.

A run directory holds ``summary.json`` (``status``: running, complete, interrupted, failed or
check_failed; the metrics; the resolved ``scenario``), ``timing.json`` and the CSV records.
Complete runs are used; interrupted ones only when asked for; running, failed and
check_failed runs never (their metrics are partial or suspect). Every problem is reported with
the path of the file it concerns.
"""

from __future__ import annotations

import json
import logging
import tomllib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from cosim.schema import (
    ADDED_FIELD_DEFAULTS,
    COLUMNS,
    INPUT_FILE_FIELDS,
    NUMERIC_COLUMNS,
    RESTORED_FILE,
    RunStatus,
    is_current,
)

log = logging.getLogger(__name__)

PROJECT_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_RUNS = PROJECT_ROOT / "runs"
#: what summary.json may say
STATUSES = (RunStatus.RUNNING, RunStatus.COMPLETE, RunStatus.INTERRUPTED, RunStatus.FAILED,
            RunStatus.CHECK_FAILED)

class RunError(ValueError):
    """A run directory is missing, incomplete or malformed."""


class RecordError(RunError):
    """A record file is empty, truncated, lacks a column or holds a non-numeric number."""


def read_record(path: Path, required: list[str] | tuple[str, ...] = (),
                numeric: list[str] | None = None, dtype: dict | None = None):
    """One record CSV as a DataFrame, refusing what cosim/records.py never writes: a last
    line cut short (no final newline), missing columns, text in a numeric column."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            fh.seek(0, 2)
            if fh.tell() == 0:
                raise RecordError(f"{path} is empty (not even a header line)")
            fh.seek(-1, 2)
            if fh.read(1) != b"\n":
                raise RecordError(f"{path} is truncated: its last line is cut short (no final "
                                  "newline); the run that wrote it did not finish writing it")
        df = pd.read_csv(path, dtype=dtype)
    except OSError as exc:
        raise RecordError(f"{path} cannot be read: {exc.strerror}") from None
    except (pd.errors.ParserError, UnicodeDecodeError) as exc:
        raise RecordError(f"{path} is not a valid CSV: {' '.join(str(exc).split())}") from None
    except pd.errors.EmptyDataError:
        raise RecordError(f"{path} is empty (not even a header line)") from None
    missing = [c for c in required if c not in df.columns]
    if missing:
        raise RecordError(f"{path} lacks the column(s) {', '.join(missing)}")
    cols = NUMERIC_COLUMNS.get(path.name, []) if numeric is None else numeric
    for col in cols:
        if col not in df.columns or pd.api.types.is_numeric_dtype(df[col]):
            continue
        values = pd.to_numeric(df[col], errors="coerce")
        bad = df[col].notna() & values.isna()
        if bad.any():
            row = int(bad.to_numpy().nonzero()[0][0])
            raise RecordError(f"{path}: column {col} row {row + 1} = {df[col].iloc[row]!r}: "
                              "expected a number (or nothing)")
        df[col] = values
    return df


class MissingInputError(RunError):
    """A file an analysis step needs is not there."""


@dataclass(frozen=True)
class Run:
    """One run directory with its summary, timings and resolved scenario."""

    path: Path
    summary: dict
    timing: dict
    scenario: dict

    @property
    def run_id(self) -> str:
        return self.path.name

    @property
    def status(self) -> str:
        return str(self.summary.get("status", ""))

    @property
    def model_version(self) -> int:
        """The simulator's model version (cosim.MODEL_VERSION) that made the run; 1 if unset."""
        return int(self.summary.get("model_version", 1))

    @property
    def world(self) -> str:
        """What moved the taxis (scenario ``world``; runs from before the field: sumo)."""
        return str(self.scenario.get("world", "sumo"))

    @property
    def policy(self) -> str:
        return policy_label(str(self.scenario.get("policy", self.summary.get("policy", ""))))

    @property
    def seed(self) -> int:
        return int(self.scenario.get("seed", self.summary.get("seed", 0)))

    @property
    def fleet(self) -> int:
        return int(self.scenario.get("fleet", {}).get("size", self.summary.get("fleet", 0)))

    @property
    def mode(self) -> str:
        return str(self.scenario.get("travel_time", {}).get("mode", "measured"))

    @property
    def duration_s(self) -> float:
        return float(self.scenario.get("duration_s", float("nan")))

    @property
    def requests_per_hour(self) -> tuple[float, ...]:
        return tuple(float(x) for x in self.scenario.get("demand", {}).get("requests_per_hour", ()))

    @property
    def start_hour(self) -> float:
        return float(self.scenario.get("demand", {}).get("start_hour", 0.0))

    @property
    def inputs(self) -> dict:
        """sha256 of each input file the run read (summary.json ``inputs``; dotted field →
        digest, a list for the list fields); empty for a run that names none, or one made
        before runs recorded them."""
        inputs = self.summary.get("inputs")
        return dict(inputs) if isinstance(inputs, dict) else {}

    @property
    def finished_at(self) -> float:
        """Modification time of summary.json (when the run ended), seconds since the epoch."""
        return (self.path / "summary.json").stat().st_mtime

    def file(self, name: str, purpose: str = "this step") -> Path:
        """Path of one of the run's files; :class:`MissingInputError` naming it if absent."""
        path = self.path / name
        if not path.is_file():
            restored = ""
            if (self.path / RESTORED_FILE).is_file():
                restored = (" (the run was restored from its published summary, which keeps no "
                            "records: run it again, e.g. with the study's sweep after removing "
                            "its folder, to have them)")
            raise MissingInputError(f"{path} not found: {purpose} needs {name} of run "
                                    f"{self.run_id}{restored}")
        return path

    def read_csv(self, name: str, purpose: str = "this step") -> pd.DataFrame:
        """One of the run's CSV records, after checking that its columns are there."""
        return read_record(self.file(name, purpose), COLUMNS.get(name, []),
                           dtype={"edges": str, "refusal": str})


#: record files whose rows summary.json counts: file → its field
COUNTED_RECORDS = {"requests.csv": "requests", "plans.csv": "plans"}


def record_problems(run: Run) -> list[str]:
    """What is wrong with the run's counted records against its summary.json: a file that is
    empty, cut short in its last line, or holds another number of rows than summary.json
    counts (a file cut at a line's end, or replaced). Missing files are left to whoever needs
    them (a restored run keeps none)."""
    problems = []
    for name, field_name in COUNTED_RECORDS.items():
        path = run.path / name
        expected = run.summary.get(field_name)
        if not path.is_file():
            continue
        try:
            data = path.read_bytes()
        except OSError as exc:
            problems.append(f"{path} cannot be read: {exc.strerror}")
            continue
        if not data:
            problems.append(f"{path} is empty (not even a header line); summary.json counts "
                            f"{expected} {field_name}")
            continue
        if not data.endswith(b"\n"):
            problems.append(f"{path} is truncated: its last line is cut short (no final "
                            "newline)")
            continue
        rows = data.count(b"\n") - 1
        if isinstance(expected, int) and not isinstance(expected, bool) and rows != expected:
            problems.append(f"{path} holds {rows} rows but summary.json counts {expected} "
                            f"{field_name}: the file is truncated or damaged")
    return problems


def policy_label(name: str) -> str:
    """A policy's name in tables: a built-in's, or a policy file's name and class
    (``beyond2.py:Reach``: the folder it ran from is not part of the name)."""
    where, sep, cls = name.rpartition(":")
    return f"{Path(where).name}:{cls}" if sep and where.endswith(".py") else name


@dataclass(frozen=True)
class RunSet:
    """Runs found under some paths, and the directories left out with the reason."""

    runs: tuple[Run, ...]
    skipped: tuple[tuple[Path, str], ...] = field(default=())

    def messages(self) -> list[str]:
        return [f"left out {p}: {why}" for p, why in self.skipped]


def _read_json(path: Path) -> dict:
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise RunError(f"{path} is not valid JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise RunError(f"{path} does not hold a JSON object")
    return obj


def load_run(path: str | Path) -> Run:
    """Load one run directory (any status); :class:`RunError` if it is not one."""
    path = Path(path)
    if not path.exists():
        raise RunError(f"run directory {path} does not exist")
    if not path.is_dir():
        raise RunError(f"{path} is not a directory")
    summary_path = path / "summary.json"
    if not summary_path.is_file():
        hint = (" (scenario.toml is there: the run never started or was killed before writing "
                "its summary)") if (path / "scenario.toml").is_file() else ""
        raise RunError(f"{summary_path} not found: {path} is not a run directory{hint}")
    summary = _read_json(summary_path)
    status = summary.get("status")
    if status not in STATUSES:
        raise RunError(f"{summary_path}: field status = {status!r}, expected one of "
                       f"{', '.join(STATUSES)}")
    scenario = summary.get("scenario")
    if not isinstance(scenario, dict):
        toml_path = path / "scenario.toml"
        if not toml_path.is_file():
            raise RunError(f"{summary_path} has no field scenario and {toml_path} is missing")
        try:
            scenario = tomllib.loads(toml_path.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as exc:
            raise RunError(f"{toml_path} is not valid TOML ({exc})") from None
    for key in ("policy", "seed"):
        if key not in scenario:
            raise RunError(f"{summary_path}: scenario lacks the field {key}")
    for dotted, default in ADDED_FIELD_DEFAULTS.items():  # older runs ran at the default
        *sections, name = dotted.split(".")
        section = scenario
        for part in sections:
            section = section.setdefault(part, {})
        section.setdefault(name, default)
    timing_path = path / "timing.json"
    timing = _read_json(timing_path) if timing_path.is_file() else {}
    return Run(path, summary, timing, scenario)


def _candidates(path: Path) -> list[Path]:
    """``path`` itself if it is a run directory, else its sub-directories that look like runs."""
    if (path / "summary.json").is_file() or (path / "scenario.toml").is_file():
        return [path]
    subs = sorted(p for p in path.iterdir() if p.is_dir())
    runs = [p for p in subs if (p / "summary.json").is_file() or (p / "scenario.toml").is_file()]
    if not runs:
        raise RunError(f"{path} is neither a run directory (no summary.json) nor a folder of "
                       "run directories")
    return runs


def find_runs(paths: Iterable[str | Path], include_interrupted: bool = False,
              include_check_failed: bool = False) -> RunSet:
    """All runs under ``paths`` (run directories or folders of them), filtered by status.

    A path that does not exist or holds no run raises :class:`RunError`; a run directory
    that is incomplete is left out and listed in :attr:`RunSet.skipped`.
    """
    runs: list[Run] = []
    skipped: list[tuple[Path, str]] = []
    seen: set[Path] = set()
    for p in paths:
        p = Path(p)
        if not p.exists():
            raise RunError(f"run directory {p} does not exist")
        if not p.is_dir():
            raise RunError(f"{p} is not a directory")
        for cand in _candidates(p):
            key = cand.resolve()
            if key in seen:
                continue
            seen.add(key)
            try:
                run = load_run(cand)
            except RunError as exc:
                skipped.append((cand, str(exc)))
                continue
            if run.status == RunStatus.COMPLETE \
                    or (run.status == RunStatus.INTERRUPTED and include_interrupted) \
                    or (run.status == RunStatus.CHECK_FAILED and include_check_failed):
                runs.append(run)
            elif run.status == RunStatus.INTERRUPTED:
                skipped.append((cand, "status interrupted (use --include-interrupted to use it)"))
            elif run.status == RunStatus.CHECK_FAILED:
                checks = "; ".join(f"{k}: {v}" for k, v in
                                   (run.summary.get("failed_checks") or {}).items())
                skipped.append((cand, f"status check_failed ({checks or 'no detail'}; use "
                                "--include-check-failed to use it)"))
            else:
                skipped.append((cand, f"status {run.status}"
                                + (": " + _first_line(run.summary.get("error", ""))
                                   if run.summary.get("error") else "")))
    for p, why in skipped:
        log.warning("left out %s: %s", p, why)
    versions = sorted({r.model_version for r in runs})
    # only where versions mix: asking a version-5 SUMO run reads its requests.csv
    stale = [r for r in runs if not is_current(r.model_version, r.world, r.path)] \
        if len(versions) > 1 else []
    if stale:
        log.warning("these runs come from %d model versions (%s; summary.json model_version), "
                    "and %d of them (e.g. %s) from a version that simulated their world otherwise "
                    "than today's: compare runs of one version only", len(versions),
                    ", ".join(map(str, versions)), len(stale), stale[0].path.name)
    return RunSet(tuple(runs), tuple(skipped))


def _first_line(text: str) -> str:
    lines = [ln for ln in str(text).strip().splitlines() if ln.strip()]
    return lines[-1] if lines else ""


def require_runs(run_set: RunSet, what: str = "the table") -> tuple[Run, ...]:
    """The runs, or a :class:`RunError` that lists why each directory was left out."""
    if not run_set.runs:
        detail = "; ".join(run_set.messages()) or "no run directories"
        raise RunError(f"no complete run for {what}: {detail}")
    return run_set.runs


def as_runs(items: Run | str | Path | Sequence[Run | str | Path]) -> list[Run]:
    """Runs from Run objects or paths (run directories or folders of them, any status)."""
    if isinstance(items, Run | str | Path):
        items = [items]
    out: list[Run] = []
    for it in items:
        if isinstance(it, Run):
            out.append(it)
            continue
        p = Path(it)
        if not p.exists():
            raise RunError(f"run directory {p} does not exist")
        out.extend(load_run(c) for c in _candidates(p))
    if not out:
        raise RunError("no run directories given")
    return out


def run_clock_hour(run: Run) -> float | None:
    """The hour of day the run's time 0 stands for, or None when its requests carry no time of
    day (a SUMO person file, a trip CSV in seconds, synthetic demand: SUMO's own clock, from
    0). The Shenzhen demand model and a trip CSV of clock times start at demand.start_hour."""
    demand = run.scenario.get("demand", {})
    columns = run.scenario.get("trips_columns", {})
    if demand.get("persons_file") or demand.get("synthetic_uniform"):
        return None
    if demand.get("trips_csv") and columns.get("time_unit", "clock") != "clock":
        return None
    return run.start_hour


def flatten(d: dict, prefix: str = "") -> dict:
    """Nested dict → {"a.b": value}; lists become tuples so values are hashable."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = tuple(v) if isinstance(v, list) else v
    return out


#: fields that say what a run records, not what it simulates: never a reason to group apart
RECORDING_FIELDS = ("record_positions_s",)
RECORDING_PREFIXES = ("outputs.",)


def is_recording_field(name: str) -> bool:
    """Whether the dotted scenario field only says what a run records."""
    return name in RECORDING_FIELDS or name.startswith(RECORDING_PREFIXES)


def later_fields(runs: Sequence[Run]) -> set[str]:
    """Scenario fields some of ``runs`` have and others lack: fields added to the code after the
    older runs were made, which those ran at the field's default (the run id leaves such
    fields out at their defaults for the same reason)."""
    flats = [set(flatten(r.scenario)) for r in runs]
    return set().union(*flats) - set.intersection(*flats) if flats else set()


def flat_scenario(run: Run) -> dict:
    """The run's flattened scenario, each input file (:data:`INPUT_FILE_FIELDS`) named with
    the start of its contents' digest where the run recorded one (``a.rou.xml #1f2e3d4c``):
    runs of one path but other contents are then other scenarios."""
    flat = flatten(run.scenario)
    for name, digest in run.inputs.items():
        value = flat.get(name)
        if isinstance(value, str) and isinstance(digest, str):
            flat[name] = f"{value} #{digest[:8]}"
        elif isinstance(value, tuple) and isinstance(digest, list) and len(digest) == len(value):
            flat[name] = tuple(f"{v} #{d[:8]}" for v, d in zip(value, digest, strict=True))
    return flat


def input_conflicts(runs: Sequence[Run]) -> list[str]:
    """Runs that name one input file by the same path but read other contents (the file was
    edited between them, or one run is older than the digests): one line each."""
    out = []
    for name in INPUT_FILE_FIELDS:
        by_path: dict[str, dict[str, Run]] = {}
        for r in runs:
            value = flatten(r.scenario).get(name)
            if not value:
                continue
            digest = r.inputs.get(name)
            key = json.dumps(value, default=str)
            by_path.setdefault(key, {}).setdefault(json.dumps(digest), r)
        for key, seen in by_path.items():
            if len(seen) < 2:
                continue
            (da, a), (db, b) = list(seen.items())[:2]
            def show(d: str) -> str:
                v = json.loads(d)
                return "not recorded (the run predates input digests)" if v is None else \
                    "sha256 " + (v[:12] if isinstance(v, str) else "/".join(x[:12] for x in v))
            out.append(f"runs {a.run_id} and {b.run_id} both read {name} = {json.loads(key)} "
                       f"but not the same contents ({show(da)} against {show(db)}): the file "
                       "changed between them; keep such runs in separate folders (or run "
                       "the old ones again)")
    return out


def check_inputs(runs: Sequence[Run]) -> None:
    """:class:`RunError` (one line, the first conflict) if :func:`input_conflicts` finds any."""
    conflicts = input_conflicts(runs)
    if conflicts:
        more = f" (and {len(conflicts) - 1} more)" if len(conflicts) > 1 else ""
        raise RunError("refused to put side by side " + conflicts[0] + more)


def scenario_key(run: Run, ignore: Iterable[str] = ()) -> str:
    """Canonical text of the run's scenario without the ``ignore`` fields (dotted names) and
    the fields that only say what the run records; input files by their contents too
    (:func:`flat_scenario`)."""
    skip = set(ignore)
    flat = {k: v for k, v in flat_scenario(run).items()
            if k not in skip and not is_recording_field(k)}
    return json.dumps(flat, sort_keys=True, default=str)


COMPARISON_FIELDS = ("policy", "fleet.size", "seed")


def latest_comparison(runs: Sequence[Run]) -> list[Run]:
    """The newest set of runs: every run whose scenario equals the newest run's scenario except
    for policy, fleet size and seed (what a comparison, over its seeds, varies)."""
    if not runs:
        return []
    newest = max(runs, key=lambda r: r.finished_at)
    key = scenario_key(newest, COMPARISON_FIELDS)
    return sorted((r for r in runs if scenario_key(r, COMPARISON_FIELDS) == key),
                  key=lambda r: (r.policy, r.fleet, r.seed, r.run_id))


def varying_fields(runs: Sequence[Run], ignore: Iterable[str] = ()) -> list[str]:
    """Dotted scenario fields whose values differ between ``runs``."""
    flats = [flatten(r.scenario) for r in runs]
    names = sorted(set().union(*flats)) if flats else []
    ignore = set(ignore) | later_fields(runs)
    return [n for n in names if n not in ignore and not is_recording_field(n)
            and len({json.dumps(f.get(n), default=str) for f in flats}) > 1]
