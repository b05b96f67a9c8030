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
from html import escape
from pathlib import Path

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


def _runs_table(runs: list[Run]) -> str:
    head = ["run", "policy", "fleet", "seed", "mode", "status", "requests", "completed",
            "simulated h", "wall s"]
    out = ["<table><thead><tr>" + "".join(f"<th>{h}</th>" for h in head) + "</tr></thead><tbody>"]
    for r in runs:
        wall = r.timing.get("wall_time_s")
        cells = [r.run_id, r.policy, r.fleet, r.seed, r.mode, r.status,
                 r.summary.get("requests", ""), r.summary.get("completed", ""),
                 f"{float(r.summary.get('simulated_s', r.duration_s)) / 3600:.2f}",
                 f"{wall:.0f}" if isinstance(wall, int | float) else "–"]
        out.append("<tr>" + "".join(f"<td>{escape(str(c))}</td>" for c in cells) + "</tr>")
    out.append("</tbody></table>")
    return "\n".join(out)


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
    versions = package_versions()
    varying = varying_fields(runs)
    html = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        "<title>Ride-pooling co-simulation: report</title>", f"<style>{CSS}</style></head><body>",
        "<h1>Ride-pooling co-simulation: latest comparison</h1>",
        f"<p>Generated {escape(dt.datetime.now().isoformat(timespec='seconds'))} from "
        f"<code>{escape(str(runs_dir))}</code>: {len(runs)} run(s) whose scenarios differ "
        f"only in {escape(', '.join(COMPARISON_FIELDS))} (of {len(everything)} usable run(s) "
        "in the folder).</p>",
        "<h2>Runs</h2>", _runs_table(runs),
    ]
    if run_set.skipped:
        html.append("<p>Left out:</p><ul>" + "".join(
            f"<li><code>{escape(p.name)}</code>: {escape(why)}</li>" for p, why in run_set.skipped)
            + "</ul>")
    html += ["<h2>Table I: ours beside the paper's</h2>", format_table(rows, "html", notes),
             '<p>Also as <a href="table.csv">table.csv</a> and <a href="table.md">table.md</a>.'
             "</p>", "<h2>Figures</h2>"]
    for key, result in figures.items():
        if isinstance(result, str):
            html.append(f'<p class="missing">Figure <b>{escape(key)}</b> not drawn: '
                        f"{escape(result)}</p>")
            continue
        png, svg = (p.relative_to(out).as_posix() for p in result)
        html.append(f'<figure><img src="{escape(png)}" alt="{escape(key)}">'
                    f"<figcaption>{escape(CAPTIONS.get(key, key))} "
                    f'(<a href="{escape(svg)}">SVG</a>)</figcaption></figure>')
    html += ["<h2>measured vs mfd travel times</h2>", f"<pre>{escape(cmp_text)}</pre>",
             "<h2>Scenario</h2>",
             "<p>Fields that differ between these runs: "
             f"{escape(', '.join(varying) or 'none')}. The resolved scenario of "
             f"<code>{escape(runs[0].run_id)}</code>:</p>"]
    toml = runs[0].path / "scenario.toml"
    html.append(f"<pre>{escape(toml.read_text(encoding='utf-8'))}</pre>" if toml.is_file()
                else f'<p class="missing">{escape(str(toml))} not found</p>')
    html += ["<h2>Software</h2><table><tbody>"]
    html += [f"<tr><td>{escape(k)}</td><td>{escape(v)}</td></tr>" for k, v in versions.items()]
    html += ["</tbody></table>", "</body></html>"]
    index = out / "index.html"
    index.write_text("\n".join(html) + "\n", encoding="utf-8")
    log.info("wrote %s", index)
    return index
