"""The HTML report of the latest comparison under a runs folder (``make report``).

The *latest comparison* is the newest usable run (by the time its summary.json was written)
and every usable run whose scenario equals it except for policy, fleet size and seed; usable
means complete, or check_failed when asked for. The report (``index.html``, figures in
``figures/`` linked relatively, ``table.csv``/``table.md``) uses no remote asset and opens
offline.
"""

from __future__ import annotations

import datetime as dt
import importlib.metadata
import logging
import platform
from pathlib import Path

from markupsafe import Markup

from analysis.figures import all_figures
from analysis.mfdcompare import compare_modes, format_comparison
from analysis.runs import (
    COMPARISON_FIELDS,
    DEFAULT_RUNS,
    Run,
    RunError,
    find_runs,
    latest_comparison,
    require_runs,
    varying_fields,
)
from analysis.table import build_table, comparability_notes, format_table

log = logging.getLogger(__name__)

PACKAGES = ("numpy", "pandas", "scipy", "matplotlib", "eclipse-sumo", "libsumo", "sumolib",
            "gurobipy", "highspy")

CAPTIONS = {
    "route_map": "Planned (orange) and shortest (dashed) route of one trip in a low- and a "
                 "high-demand hour, over the network coloured by the demand attraction λ_Att "
                 "for that trip (p_edge also needs the other taxis' positions, not recorded).",
    "occupancy": "Taxis with 0, 1 and 2 passengers aboard, per minute, one panel per run.",
    "mfd": "Space-mean speed vs accumulation measured in SUMO, the least-squares line "
           "v = v_free·(1 − n/n_jam), and the MFD the scenario configures for mode mfd.",
    "edge_speeds": "SUMO speed vs observed 05–08 h speed per simplified edge (all runs pooled).",
    "answer_rate_vs_fleet": "Answer rate vs fleet size per policy (95 % CI over seeds) and the "
                            "paper's points.",
    "plan_times": "Time to plan a route after a first pick-up (log scale).",
}

CSS = """
body { font-family: sans-serif; max-width: 70em; margin: 1em auto; padding: 0 1em;
       color: #111; line-height: 1.4; }
table { border-collapse: collapse; margin: 0.5em 0 1em; font-size: 0.9em; }
th, td { border: 1px solid #bbb; padding: 0.2em 0.5em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
tr.paper td { color: #555; font-style: italic; background: #f4f4f4; }
pre { background: #f6f6f6; padding: 0.6em; overflow-x: auto; font-size: 0.85em; }
figure { margin: 1.5em 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.9em; color: #333; }
.missing { color: #a00; }
"""


def package_versions() -> dict[str, str]:
    """Installed versions (importlib.metadata; nothing is imported)."""
    out = {}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    out["python"] = platform.python_version()
    return out


RUN_HEAD = ["run", "policy", "fleet", "seed", "mode", "status", "requests", "completed",
            "simulated h", "wall s"]


def _run_rows(runs: list[Run]) -> list[list[str]]:
    """The cells of the report's table of runs (escaped by the template)."""
    rows = []
    for r in runs:
        wall = r.timing.get("wall_time_s")
        rows.append([str(c) for c in (
            r.run_id, r.policy, r.fleet, r.seed, r.mode, r.status,
            r.summary.get("requests", ""), r.summary.get("completed", ""),
            f"{float(r.summary.get('simulated_s', r.duration_s)) / 3600:.2f}",
            f"{wall:.0f}" if isinstance(wall, int | float) else "–")])
    return rows


def _template():
    """The report's page (``analysis/report_assets/index.html.j2``), every value escaped."""
    import jinja2

    env = jinja2.Environment(loader=jinja2.PackageLoader("analysis", "report_assets"),
                             autoescape=True, keep_trailing_newline=True)
    return env.get_template("index.html.j2")


def build_report(runs_dir: str | Path = DEFAULT_RUNS, out_dir: str | Path | None = None,
                 network_dir=None, demand_dir=None, observed_csv=None,
                 include_check_failed: bool = False) -> Path:
    """Write ``index.html`` (and figures, table.csv, table.md) for the latest comparison."""
    runs_dir = Path(runs_dir)
    if not runs_dir.is_dir():
        raise RunError(f"runs folder {runs_dir} does not exist (run `make cosim` first, or pass "
                       "--runs FOLDER)")
    out = Path(out_dir) if out_dir else runs_dir / "report"
    run_set = find_runs([runs_dir], include_check_failed=include_check_failed)
    everything = require_runs(run_set, f"a report of {runs_dir}")
    runs = latest_comparison(list(everything))
    rows = build_table(runs)
    notes = comparability_notes(runs)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.csv").write_text(format_table(rows, "csv"), encoding="utf-8")
    (out / "table.md").write_text(format_table(rows, "markdown", notes), encoding="utf-8")
    figures = all_figures(runs, out / "figures", network_dir, demand_dir, observed_csv)
    try:
        cmp_text = format_comparison(compare_modes(list(everything)), "text")
    except RunError as exc:
        cmp_text = str(exc)
    figs = []
    for key, result in figures.items():
        if isinstance(result, str):
            figs.append({"key": key, "missing": result})
            continue
        png, svg = (p.relative_to(out).as_posix() for p in result)
        figs.append({"key": key, "png": png, "svg": svg, "caption": CAPTIONS.get(key, key)})
    toml = runs[0].path / "scenario.toml"
    page = _template().render(
        css=Markup(CSS), generated=dt.datetime.now().isoformat(timespec="seconds"),
        runs_dir=str(runs_dir), runs=runs, usable=len(everything),
        comparison_fields=COMPARISON_FIELDS, run_head=RUN_HEAD, run_rows=_run_rows(runs),
        skipped=[(p.name, why) for p, why in run_set.skipped],
        # format_table escapes its own cells
        table_html=Markup(format_table(rows, "html", notes)), figures=figs,
        comparison_text=cmp_text, varying=varying_fields(runs), first_run=runs[0].run_id,
        scenario_toml=toml.read_text(encoding="utf-8") if toml.is_file() else None,
        scenario_path=str(toml), versions=package_versions())
    index = out / "index.html"
    index.write_text(page, encoding="utf-8")
    log.info("wrote %s", index)
    return index
