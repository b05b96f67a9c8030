"""Command line of the analysis (reads run output files only).

  python -m analysis table RUN_DIR...        the paper's Table I, mean ± 95 % CI over seeds
  python -m analysis figures RUN_DIR...      every figure as PNG and SVG
  python -m analysis mfd-compare RUN_DIR...  measured vs mfd travel times
  python -m analysis detours RUN_DIR...      riders' detours; simple vs drivable shortest routes
  python -m analysis headroom RUN_DIR... [--json]   what partial taxis could have added, clairvoyant
  python -m analysis edge-speeds RUN_DIR...  SUMO vs observed speed per edge: r, RMSE, mean ratio
  python -m analysis calibration RUN_DIR...  the plans' predicted J against pooled or not, binned
  python -m analysis calibration RUN_DIR... --fit --save FIT.json   fit the match model's correction
  python -m analysis calibration RUN_DIR... --model FIT.json        the paper's and the fitted J
  python -m analysis detour-model RUN_DIR... [--save FILE]   the learned detour rule, from Reach's runs
  python -m analysis report                  HTML report of the latest comparison in runs/
  python -m analysis ablation STUDY_DIR      the ablation ladder: proposed vs shortest rung by rung
  python -m analysis publish STUDY_DIR --name NAME   a study's tables into docs/studies/NAME/
  python -m analysis results                 docs/results.md from the published study tables
  python -m analysis restore docs/studies/NAME --into runs/NAME   a published study's runs back
  python -m analysis view RUN_DIR... --out F one self-contained HTML page to look at the runs
  python -m analysis notebooks               the notebooks executed on runs/, as HTML

A RUN_DIR is a run directory (runs/<run_id>/) or a folder of them (runs/). Complete runs are
used; interrupted runs only with --include-interrupted, check_failed runs only with
--include-check-failed; running and failed runs never. Exit status 2 on a missing or
unusable input, with a message naming it.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from analysis.runs import DEFAULT_RUNS, RunError, find_runs, require_runs
from sumo_net.cli import ArgumentParser

MFD_HELP = """Pairs runs whose scenarios differ only in travel_time.mode (same seed = one pair;
the travel_time.mfd_* parameters are ignored, a measured run does not use them)
and reports the paper's metrics under both modes with the paired difference (mfd − measured,
95 % CI over seeds), and what the outputs allow to say about prediction errors:
ride distance (requests.csv predicted_ride_m vs ride_distance_m), ride time (predicted_ride_m /
network.csv planner_speed_mps at pick-up vs dropoff − pickup time; exact for mfd, an
approximation for measured whose per-edge speeds are not recorded), the network travel time
(planner_speed_mps vs SUMO's space_mean_speed_mps per minute) and the realised match → pick-up
time against T_w (the predicted time is not recorded)."""


def _runs_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dirs", type=Path, nargs="+", metavar="RUN_DIR",
                   help="run directory or folder of run directories")
    p.add_argument("--include-interrupted", action="store_true",
                   help="also use runs whose status is interrupted (partial durations)")
    p.add_argument("--include-check-failed", action="store_true",
                   help="also use runs whose status is check_failed (finished, but an end-of-run "
                        "invariant failed; marked ! in the table)")


def _inputs_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--network-dir", type=Path, help="network tables (default build/shenzhen)")
    p.add_argument("--demand-dir", type=Path, help="demand build (default build/demand)")
    p.add_argument("--observed-csv", type=Path,
                   help="observed speeds (default $SHENZHEN_DATA_DIR/sz_smoothed_edge_speeds_5to8h.csv)")


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog="python -m analysis", description=__doc__,
                            formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("table", help="the paper's table per policy and fleet size")
    _runs_arg(t)
    t.add_argument("--format", choices=["text", "markdown", "csv"], default="text")
    t.add_argument("--reference", default="proposed", metavar="POLICY",
                   help="paired differences: each row minus this policy (default proposed)")
    f = sub.add_parser("figures", help="write every figure (PNG and SVG)")
    _runs_arg(f)
    f.add_argument("--out", type=Path, default=Path("figures"), help="output folder (./figures)")
    _inputs_args(f)
    m = sub.add_parser("mfd-compare", help="measured vs mfd travel-time modes",
                       description=MFD_HELP)
    _runs_arg(m)
    m.add_argument("--format", choices=["text", "markdown", "csv"], default="text")
    d = sub.add_parser("detours", help="riders' ride vs direct distance; simple vs drivable "
                                       "shortest routes of the plans")
    _runs_arg(d)
    d.add_argument("--network-dir", type=Path, help="network tables (default build/shenzhen)")
    hr = sub.add_parser("headroom", help="the clairvoyant headroom: answer-rate points partially "
                                         "occupied taxis could have added knowing the future "
                                         "requests (docs/design.md, Headroom)")
    _runs_arg(hr)
    hr.add_argument("--network-dir", type=Path,
                    help="network tables (default: the run's own network, else build/shenzhen)")
    hr.add_argument("--json", action="store_true",
                    help='print one JSON object: {"headroom_points": ..., "unanswered": ..., ...}')
    es = sub.add_parser("edge-speeds", help="SUMO vs observed speed per simplified edge: Pearson "
                                            "r, RMSE, mean ratio, number of edges (the report's "
                                            "figure)")
    _runs_arg(es)
    es.add_argument("--json", action="store_true",
                    help='print {"pearson_r", "rmse_mps", "mean_ratio", "edges"} as JSON')
    es.add_argument("--day", choices=["D7", "D8", "D9"], default=None,
                    help="observed day to compare with (default: the mean of D7, D8, D9)")
    es.add_argument("--edges", choices=["all", "heldout", "train"], default="all",
                    help="all edges (default), or the calibration's held-out or training edges "
                         "(sumo_net/shenzhen_calibration.csv)")
    es.add_argument("--figure", type=Path, metavar="DIR",
                    help="also draw the figure (edge_speeds.png, .svg) into DIR")
    _inputs_args(es)
    cb = sub.add_parser("calibration", help="predicted J of every plan against whether its taxi "
                                            "was pooled before the drop-off, binned")
    _runs_arg(cb)
    cb.add_argument("--fit", action="store_true",
                    help="fit P(pooled) = 1 − exp(−a)·(1 − J)^c to the runs' plans (maximum "
                         "likelihood; runs planned with the paper's model) and print c, a and "
                         "the --set overrides that plan with them")
    cb.add_argument("--kind", choices=["all", "pickup", "replan"], default="all",
                    help="with --fit: which plans to fit on (default all)")
    cb.add_argument("--save", type=Path, metavar="FILE",
                    help="with --fit: write the fit to FILE (JSON)")
    cb.add_argument("--model", type=Path, metavar="FILE",
                    help="a fit written by --fit --save: show each group's fitted J beside "
                         "the paper's (for held-out runs)")
    dm = sub.add_parser("detour-model", help="fit the learned detour rule (issue 33): P(pooled) "
                                             "of Reach's first plans against their route's "
                                             "poolable demand, the ride left and the clock")
    _runs_arg(dm)
    dm.add_argument("--save", type=Path, metavar="FILE", help="write the fit to FILE (JSON)")
    dm.add_argument("--json", action="store_true", help="print the fit as one JSON object")
    dm.add_argument("--model", type=Path, metavar="FILE",
                    help="a fit written by --save: how well it predicts these runs' first plans "
                         "(log-likelihood and Brier score per plan, against Reach's own "
                         "1 − exp(−V)), instead of fitting")
    r = sub.add_parser("report", help="HTML report of the latest comparison")
    r.add_argument("--runs", type=Path, default=DEFAULT_RUNS, help="runs folder (default runs/)")
    r.add_argument("--out", type=Path, help="output folder (default <runs>/report)")
    r.add_argument("--include-check-failed", action="store_true",
                   help="also use runs whose status is check_failed (marked ! in the table)")
    _inputs_args(r)
    a = sub.add_parser("ablation", help="the ablation ladder of a swept studies/ablation.toml")
    a.add_argument("study_dir", type=Path, help="the study's output folder (runs/ablation)")
    a.add_argument("--format", choices=["text", "markdown"], default="text")
    a.add_argument("--out", type=Path,
                   help="folder for ablation.csv and ablation_pairs.csv (default STUDY_DIR)")
    a.add_argument("--versus", metavar="RUNG",
                   help="also each rung minus this rung, per policy and for proposed − shortest, "
                        "paired by seed (prints it, writes ablation_versus.csv)")
    pb = sub.add_parser("publish", help="write a study's aggregated tables to docs/studies/NAME")
    pb.add_argument("study_dir", type=Path, help="the study's output folder (runs/<study>)")
    pb.add_argument("--name", required=True, help="folder name under docs/studies/")
    pb.add_argument("--docs", type=Path, default=Path("docs"), help="docs folder (./docs)")
    pb.add_argument("--command", dest="command_line", default="",
                    help="the command that made the runs (for the record)")
    pb.add_argument("--include-check-failed", action="store_true",
                    help="also use runs whose status is check_failed")
    rt = sub.add_parser("restore", help="write a published study's runs (docs/studies/NAME/"
                                        "runs.jsonl) back as summary-only run folders, so its "
                                        "sweep runs only what is missing")
    rt.add_argument("published", type=Path, help="docs/studies/NAME (or its runs.jsonl)")
    rt.add_argument("--into", type=Path, required=True,
                    help="the study's output folder (runs/NAME); folders there are kept")
    rs = sub.add_parser("results", help="render docs/results.md from docs/studies/*/")
    rs.add_argument("--docs", type=Path, default=Path("docs"), help="docs folder (./docs)")
    v = sub.add_parser("view", help="one self-contained HTML page (opens offline) to look at runs: "
                                    "taxis over time, requests, routes, network curves")
    v.add_argument("run_dirs", type=Path, nargs="+", metavar="RUN_DIR",
                   help="run directory or folder of run directories (any status)")
    v.add_argument("--out", type=Path, default=Path("view.html"), help="the page (./view.html)")
    v.add_argument("--network-dir", type=Path, help="network tables (default build/shenzhen)")
    n = sub.add_parser("notebooks", help="execute analysis/notebooks/*.ipynb on a runs folder "
                                         "and write them as HTML (needs the notebooks extra)")
    n.add_argument("--runs", type=Path, help="runs folder (default $RUNS_DIR, else runs/)")
    n.add_argument("--out", type=Path, help="output folder (default <runs>/report/notebooks)")
    _inputs_args(n)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.ERROR,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        out = getattr(args, "out", None)
        if out is not None and out.exists() and not out.is_dir() and args.command != "view":
            raise RunError(f"output folder {out} is a file: expected a folder (--out)")
        return _dispatch(args)
    except RunError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def _dispatch(args) -> int:
    if args.command == "report":
        return _report(args)
    if args.command in ("publish", "results", "ablation"):
        return _dispatch_study(args)
    if args.command == "restore":
        from analysis.results import restore

        restored, kept = restore(args.published, args.into)
        print(f"restored {restored} run(s) into {args.into}"
              + (f"; {kept} already there, kept" if kept else ""))
        return 0
    if args.command == "view":
        from analysis.runs import as_runs
        from analysis.viewer import build_view, section_sizes

        out = build_view(args.run_dirs, args.out, args.network_dir)
        _warn_records(as_runs(args.run_dirs), "the page shows only the rows it holds")
        sizes = section_sizes(out)
        print(f"wrote {out} ({sizes['page'] / 1e6:.2f} MB: " + ", ".join(
            f"{k} {v / 1e6:.2f}" for k, v in sizes.items() if k != "page") + ")")
        return 0
    if args.command == "notebooks":
        from analysis.notebook_html import export_notebooks

        for path in export_notebooks(args.runs, args.out, args.network_dir, args.demand_dir,
                                     args.observed_csv):
            print(f"wrote {path}")
        return 0
    run_set = find_runs(args.run_dirs, include_interrupted=args.include_interrupted,
                        include_check_failed=args.include_check_failed)
    for msg in run_set.messages():
        print(msg, file=sys.stderr)
    runs = require_runs(run_set, f"python -m analysis {args.command}")
    rc = _analyse(args, runs)  # then what its records lack (a refusal says it alone)
    _warn_records(runs, "the table reads summary.json, not this file" if args.command == "table"
                  else "what is drawn from it shows only the rows it holds")
    return rc


def _analyse(args, runs) -> int:
    if args.command == "table":
        from analysis.table import build_table, comparability_notes, format_table

        print(format_table(build_table(runs), args.format, comparability_notes(runs),
                           args.reference), end="")
        return 0
    if args.command == "detours":
        from analysis.detours import detour_table, format_detours

        print(format_detours(detour_table(runs, args.network_dir)), end="")
        return 0
    if args.command == "headroom":
        return _headroom(args, runs)
    if args.command == "calibration":
        return _calibration(args, runs)
    if args.command == "detour-model":
        return _detour_model(args, runs)
    if args.command == "edge-speeds":
        return _edge_speeds(args, runs)
    if args.command == "mfd-compare":
        from analysis.mfdcompare import compare_modes, format_comparison

        print(format_comparison(compare_modes(runs), args.format), end="")
        return 0
    from analysis.figures import all_figures

    bad = 0
    for key, result in all_figures(runs, args.out, args.network_dir, args.demand_dir,
                                   args.observed_csv).items():
        if isinstance(result, str):
            bad += 1
            print(f"{key}: not drawn: {result}", file=sys.stderr)
        else:
            print(f"{key}: {result[0]} {result[1]}")
    return 1 if bad else 0


def _headroom(args, runs) -> int:
    import json

    from analysis.headroom import format_headroom, headroom_json, headroom_table
    from cosim.schema import jsonable

    rows, per_run = headroom_table(runs, args.network_dir)
    if args.json:
        print(json.dumps(jsonable(headroom_json(rows, per_run)), indent=2))
    else:
        print(format_headroom(rows), end="")
    return 0


def _report(args) -> int:
    from analysis.report import build_report
    from analysis.runs import latest_comparison

    index = build_report(args.runs, args.out, args.network_dir, args.demand_dir,
                         args.observed_csv, include_check_failed=args.include_check_failed)
    found = find_runs([args.runs], include_check_failed=args.include_check_failed)
    _warn_records(latest_comparison(list(found.runs)),
                  "the report's table reads summary.json, its figures only the rows the file holds")
    print(f"wrote {index}")
    return 0


def _warn_records(runs, what: str) -> None:
    """A warning line for each counted record (requests.csv, plans.csv) that is empty, cut short
    or holds another number of rows than the run's summary.json says."""
    from analysis.runs import record_problems

    for run in runs:
        for problem in record_problems(run):
            print(f"warning: run {run.run_id}: {problem}; {what}", file=sys.stderr)


def _edge_speeds(args, runs) -> int:
    import json

    from analysis import edge_speeds
    from analysis.figures import plot_edge_speeds, simplified_edge_speeds
    from sumo_net.data import DataError

    try:
        chosen = edge_speeds.calibration_edges(args.edges)
    except DataError as exc:
        raise RunError(str(exc)) from None
    fit = edge_speeds.agreement(simplified_edge_speeds(runs, args.network_dir, args.observed_csv,
                                                       args.day), chosen)
    if args.json:
        print(json.dumps({k: None if isinstance(fit[k], float) and fit[k] != fit[k] else fit[k]
                          for k in ("pearson_r", "rmse_mps", "mean_ratio", "edges")}))
    else:
        which = {"all": "", "heldout": " held-out", "train": " training"}[args.edges]
        print(f"edges       {fit['edges']} of {fit['edges_asked']}{which} simplified edges with "
              f"traffic, {len(runs)} run(s) pooled, against "
              f"{args.day or 'the mean of D7, D8, D9'}")
        print(f"pearson r   {fit['pearson_r']:.3f}")
        print(f"RMSE        {fit['rmse_mps']:.2f} m/s")
        print(f"mean ratio  {fit['mean_ratio']:.3f} (SUMO {fit['sumo_mean_mps']:.2f} m/s, "
              f"observed {fit['observed_mean_mps']:.2f} m/s)")
    if args.figure is not None:
        png, svg = plot_edge_speeds(runs, args.figure, args.network_dir, args.observed_csv,
                                    day=args.day, edges=args.edges)
        print(f"wrote {png} {svg}", file=sys.stderr if args.json else sys.stdout)
    return 0


def _calibration(args, runs) -> int:
    from analysis.calibration import (
        MatchFit,
        calibration_table,
        fit_runs,
        format_calibration,
        format_fit,
    )

    if args.save is not None and not args.fit:
        raise RunError("--save needs --fit")
    if args.fit:
        fit = fit_runs(runs, args.kind)
        print(format_fit(fit), end="")
        if args.save is not None:
            fit.write(args.save)
            print(f"wrote {args.save}")
        return 0
    model = MatchFit.read(args.model) if args.model is not None else None
    print(format_calibration(calibration_table(runs, model)), end="")
    return 0


def _detour_model(args, runs) -> int:
    import dataclasses
    import json

    from analysis.detour_model import (
        DetourModel,
        fit_runs,
        format_held_out,
        format_model,
        held_out,
    )

    if args.model is not None:
        if args.save is not None:
            raise RunError("--save writes a fit; with --model nothing is fitted")
        result = held_out(DetourModel.read(args.model), runs)
        print(json.dumps(dataclasses.asdict(result)) if args.json
              else format_held_out(result), end="\n" if args.json else "")
        return 0
    model = fit_runs(runs)
    if args.json:
        print(json.dumps({**dataclasses.asdict(model), "overrides": model.overrides()}))
    else:
        print(format_model(model), end="")
    if args.save is not None:
        model.write(args.save)
        print(f"wrote {args.save}", file=sys.stderr if args.json else sys.stdout)
    return 0


def _dispatch_study(args) -> int:
    """The commands that read a study folder or the published study tables."""
    if args.command in ("publish", "results"):
        from analysis import results

        if args.command == "publish":
            if not args.name or "/" in args.name or args.name.startswith("."):
                raise RunError(f"--name {args.name!r}: expected one folder name")
            folder = results.publish(args.study_dir, args.name, args.docs, args.command_line,
                                     args.include_check_failed)
            print(f"wrote {folder}")
        print(f"wrote {results.write_results(args.docs)}")
        return 0
    from analysis import ablation

    rungs = ablation.load_ladder(args.study_dir)
    ladder = ablation.analyse(rungs)
    rows = ablation.versus(rungs, args.versus) if args.versus is not None else None
    fmt = ablation.format_markdown if args.format == "markdown" else ablation.format_text
    print(fmt(ladder))
    written = ablation.write_csvs(ladder, args.out or args.study_dir)
    if rows is not None:
        print()
        print(ablation.format_versus(rows, args.versus))
        written.append(ablation.write_versus(rows, args.versus, args.out or args.study_dir))
    for path in written:
        print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
