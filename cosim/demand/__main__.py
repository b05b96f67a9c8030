"""Command line for the demand model.

  build       estimate λ for a scenario and write it to build/demand/ (default: 3 h from 05:00,
              400/800/400 requests per hour, 15-min slots)
  requests    sample a Poisson request stream from a written λ, or replay a trip-record CSV
  background  write a SUMO routes file of private-car trips (duarouter) for a scenario and seed
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from pathlib import Path

import numpy as np

from cosim.demand.background import write_background_routes
from cosim.demand.config import (
    SECONDS_PER_HOUR,
    DemandConfig,
    DemandError,
    Scenario,
    TripFilters,
    clock,
)
from cosim.demand.rates import (
    PROVENANCE_JSON,
    SHARE_CSV,
    SLOTS_CSV,
    RateTable,
    estimate_demand,
    trip_lengths,
)
from cosim.demand.records import TRIPS_FILE, drop_lines, reason_labels
from cosim.demand.requests import (
    HOW_FIELDS,
    LOCATIONS,
    TIME_UNITS,
    TripColumns,
    replay_requests,
    sample_requests,
)
from sumo_net.build import DEFAULT_BUILD_DIR, NET_FILE, build_network
from sumo_net.cli import ArgumentParser, number
from sumo_net.data import DATA_DIR_ENV, DataError, data_dir
from sumo_net.network import Network, NetworkError, load_network

DEFAULT_OUT = DEFAULT_BUILD_DIR.parent / "demand"


def _clock_time(text: str) -> float:
    try:
        hours, minutes = (int(p) for p in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a clock time HH:MM") from None
    if not (0 <= hours < 24 and 0 <= minutes < 60):
        raise argparse.ArgumentTypeError(f"{text!r} is not a clock time between 00:00 and 23:59")
    return hours * SECONDS_PER_HOUR + minutes * 60.0


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data-dir", help=f"Shenzhen data folder (default: ${DATA_DIR_ENV} or "
                   "../shared/data/shenzhen)")
    p.add_argument("--net", type=Path, default=DEFAULT_BUILD_DIR,
                   help="network: build folder or SUMO .net.xml[.gz] (default: build/shenzhen, "
                   "built first if missing)")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")


def _add_scenario(p, *, schedule: bool = True, slots: bool = True) -> None:
    """--start, and --requests-per-hour (or just --hours) and --slot-minutes where they matter."""
    d = Scenario()
    p.add_argument("--start", type=_clock_time, default=d.start_time_s, metavar="HH:MM",
                   help="time of day of simulation time 0 (default: 05:00, the 05–08 h window "
                   "of the observed speeds)")
    if schedule:
        p.add_argument("--requests-per-hour", type=number(float, 0, 1e6), nargs="+", metavar="N",
                       default=list(d.hourly_requests),
                       help="the schedule: total requests in each hour (default: 400 800 400)")
    else:
        p.add_argument("--hours", type=number(int, 1, 168), default=d.n_hours,
                       help=f"length of the scenario in hours (default: {d.n_hours})")
    if slots:
        p.add_argument("--slot-minutes", type=int, choices=(15, 60), default=15,
                       help="slot length of the rates (default: 15)")


def _add_filters(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("trip filters (a trip is dropped for the first one it fails)")
    for f in dataclasses.fields(TripFilters):
        g.add_argument("--" + f.name.replace("_", "-"), type=number(float, 0), default=f.default,
                       metavar=f.name.rsplit("_", 1)[1].upper(),
                       help=f"{f.metadata['help']} (default: {f.default:g})")


def parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="python -m cosim.demand", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    b = sub.add_parser("build", help="estimate λ for a scenario and write it",
                       description="Estimate λ^t(i, j) from taxi-price.csv (time profile) and "
                       "taxi_od_grid.csv (spatial pattern), scale it to the schedule and write "
                       f"{SHARE_CSV}, {SLOTS_CSV} and {PROVENANCE_JSON} into --out.")
    _add_common(b)
    _add_scenario(b)
    _add_filters(b)
    b.add_argument("--out", type=Path, default=DEFAULT_OUT,
                   help="output folder (default: build/demand)")

    r = sub.add_parser("requests", help="sample or replay a request stream into a CSV",
                       description="Write requests (time_s, origin, destination, shares) as CSV: "
                       "a Poisson sample from the λ written by `build`, or, with --replay, the "
                       "pickups of a trip-record CSV within the scenario's hours.")
    _add_common(r)
    r.add_argument("--seed", type=number(int, 0), required=True,
                   help="seed of the numpy Generator")
    r.add_argument("--share-probability", type=number(float, 0, 1), default=1.0,
                   help="probability that a passenger accepts sharing (default: 1)")
    r.add_argument("--rates", type=Path, default=DEFAULT_OUT,
                   help="folder written by `build` (default: build/demand)")
    r.add_argument("--out", type=Path, required=True, help="requests CSV to write")
    g = r.add_argument_group("replay (instead of sampling from --rates)")
    g.add_argument("--replay", type=Path, metavar="CSV", help="trip-record CSV to replay")
    g.add_argument("--location", choices=list(LOCATIONS), default="lonlat",
                   help="how the ends are given: lonlat, xy (network metres) or edge (SUMO "
                   "edge ids); picks the end columns read (default: lonlat)")
    g.add_argument("--time-unit", choices=list(TIME_UNITS), default="clock",
                   help="clock: date-times or clock times from --start; seconds: simulation "
                   "seconds (default: clock)")
    for f in _column_fields():
        g.add_argument(f"--{f.name.replace('_', '-')}-column", default=f.default,
                       help=f"column of the {f.name.replace('_', ' ')} "
                       f"(default: {f.default or 'none'})")
    g.add_argument("--max-snap-m", type=number(float, 0, 10000), default=TripFilters().max_snap_m,
                   help="farthest a pickup or drop-off may be from a junction (m; default: 300)")
    _add_scenario(g, schedule=False, slots=False)

    k = sub.add_parser("background", help="write background-traffic routes for SUMO",
                       description="Sample private-car trips from the OD pattern at a volume "
                       "(mean vehicles per hour over the scenario, shaped like the records' "
                       "pickups) and route them with duarouter.")
    _add_common(k)
    _add_scenario(k, schedule=False)
    k.add_argument("--vehicles-per-hour", type=number(float, 0, 1e6), required=True,
                   help="mean background volume over the scenario (vehicles per hour)")
    k.add_argument("--seed", type=number(int, 0), required=True,
                   help="seed of the numpy Generator")
    k.add_argument("--out", type=Path, default=DEFAULT_OUT / "background",
                   help="output folder (default: build/demand/background)")
    return p


def _network(args) -> Network:
    """The network of --net; the default build folder is built first when missing."""
    if args.net == DEFAULT_BUILD_DIR and not (DEFAULT_BUILD_DIR / NET_FILE).is_file():
        print(f"building the network into {DEFAULT_BUILD_DIR} first (`make net`)", file=sys.stderr)
        build_network(args.data_dir, DEFAULT_BUILD_DIR)
    return load_network(args.net)


def _net_file(path: Path) -> Path:
    if path.is_dir():
        nets = sorted(path.glob("*.net.xml*"))
        if len(nets) != 1:
            raise NetworkError(f"{path} does not hold exactly one *.net.xml file for SUMO")
        return nets[0]
    return path


def _scenario(args) -> Scenario:
    """The scenario of the options; without a schedule (replay, background) only its start,
    hours and slots matter, and the request numbers are left at 0."""
    hourly = getattr(args, "requests_per_hour", None) or (0.0,) * args.hours
    return Scenario(tuple(hourly), args.start, getattr(args, "slot_minutes", 60) * 60.0)


def build_figures(rates: RateTable, out: Path) -> dict:
    """The figures ``build`` prints, as a JSON-ready dict."""
    prov = rates.provenance
    trips, grid = prov["trip_records"], prov["od_grid"]
    return {
        "trips_file": str(Path(prov["data_dir"]) / TRIPS_FILE),
        "trips_read": trips["trips_read"],
        "trips_kept": trips["trips_kept"],
        "trips_dropped": trips["trips_dropped"],
        "profile_trips": trips["profile_trips"],
        "records_share_inside_network": trips["trips_kept"] / trips["profile_trips"],
        "grid_trips": grid["grid_trips"],
        "grid_cell_pairs": grid["grid_cell_pairs"],
        "grid_trips_dropped": grid["grid_trips_dropped"],
        "grid_trips_used": grid["grid_trips_used"],
        "grid_share_inside_network": grid["grid_share_inside_network"],
        "grid_cells_on_network": grid["grid_cells_on_network"],
        "od_pairs": grid["od_pairs"],
        "scenario": prov["scenario"],
        "slots": [{"slot": int(s.slot), "time_of_day": s.time_of_day,
                   "requests_per_hour": float(s.rate_per_s * SECONDS_PER_HOUR)}
                  for s in rates.slot_frame().itertuples()],
        "requests_per_hour": [float(v) for v in rates.requests_per_hour()],
        "out": str(out),
    }


def _print_build(fig: dict, filters: TripFilters) -> None:
    labels = reason_labels(filters)
    print(f"trip records       {fig['trips_file']}")
    print(f"trips read         {fig['trips_read']:,}")
    for i, (reason, n) in enumerate(fig["trips_dropped"].items()):
        print(f"{'dropped' if i == 0 else '':<18} {n:>6,}  {labels[reason]}")
    print(f"trips kept         {fig['trips_kept']:,} ({fig['trips_kept'] / fig['trips_read']:.1%}"
          " of those read): sane, both ends on the network")
    print(f"time profile       {fig['profile_trips']:,} trips that pass the distance, duration "
          "and speed filters (whole city)")
    g = fig["grid_trips_dropped"]
    print(f"OD grid            {fig['grid_trips']:,.0f} trips in {fig['grid_cell_pairs']:,} "
          "cell pairs")
    print(f"  off the network  {g['origin_cell_off_network']:,.0f} origin cell, "
          f"{g['destination_cell_off_network']:,.0f} destination cell, "
          f"{g['same_junction']:,.1f} same junction")
    print(f"inside network     {fig['grid_share_inside_network']:.1%} of the grid's trips "
          f"({fig['grid_trips_used']:,.0f}, {fig['grid_cells_on_network']} cells); "
          f"{fig['records_share_inside_network']:.1%} of the profile trips")
    print(f"snapped OD pairs   {fig['od_pairs']:,} junction pairs")
    t = fig["trip_lengths"]
    print(f"trip length        shortest network distance: λ-weighted mean "
          f"{t['model_mean_km']:.2f} km (median {t['model_median_km']:.2f}); the "
          f"{t['records']:,} kept records {t['records_mean_km']:.2f} km (median "
          f"{t['records_median_km']:.2f}), metered {t['records_metered_mean_km']:.2f} km")
    sc = fig["scenario"]
    schedule = "/".join(f"{r:g}" for r in sc["hourly_requests"])
    print(f"scenario           {len(sc['hourly_requests'])} h from {clock(sc['start_time_s'])}, "
          f"{sc['slot_length_s'] / 60:g}-min slots, {schedule} requests per hour")
    print("slot  time   total rate (requests/h)")
    for s in fig["slots"]:
        print(f"{s['slot']:>4}  {s['time_of_day']}  {s['requests_per_hour']:8.1f}")
    print("requests per hour  " + "  ".join(f"{v:.1f}" for v in fig["requests_per_hour"]))
    print(f"written            {fig['out']}/{{{SHARE_CSV}, {SLOTS_CSV}, {PROVENANCE_JSON}}}")


def _build(args) -> dict:
    filters = TripFilters(**{f.name: getattr(args, f.name)
                             for f in dataclasses.fields(TripFilters)})
    config = DemandConfig(filters=filters, scenario=_scenario(args))
    net = _network(args)
    rates = estimate_demand(net, args.data_dir, config).rates(config.scenario)
    rates.write(args.out)
    fig = build_figures(rates, args.out)
    fig["trip_lengths"] = trip_lengths(net, rates.share, args.data_dir, config)
    if not args.json:
        _print_build(fig, filters)
    return fig


def _column_fields() -> list[dataclasses.Field]:
    """The fields of TripColumns that name a column (one ``--X-column`` option each)."""
    return [f for f in dataclasses.fields(TripColumns) if f.name not in HOW_FIELDS]


def _requests(args) -> dict:
    net = _network(args)
    rng = np.random.default_rng(args.seed)
    report: dict = {}
    if args.replay:
        columns = TripColumns(location=args.location, time_unit=args.time_unit,
                              **{f.name: getattr(args, f.name + "_column")
                                 for f in _column_fields()})
        stream, report = replay_requests(args.replay, net, rng, scenario=_scenario(args),
                                         columns=columns, max_snap_m=args.max_snap_m,
                                         share_probability=args.share_probability)
    else:
        stream = sample_requests(RateTable.read(args.rates, net), rng, args.share_probability)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    stream.to_csv(args.out)
    fig = {"requests": len(stream), "shares": int(stream.shares.sum()), "out": str(args.out),
           **report}
    if not args.json:
        if args.replay:
            print(f"read {report['rows_read']:,} trip records from {args.replay}")
        print(f"wrote {len(stream):,} requests ({fig['shares']:,} accept sharing) to {args.out}")
        for line in drop_lines(report.get("dropped", {}), TripFilters(max_snap_m=args.max_snap_m)):
            print("  " + line)
    return fig


def _background(args) -> dict:
    net = _network(args)
    scenario = _scenario(args)
    model = estimate_demand(net, args.data_dir, DemandConfig(scenario=scenario))
    rates = model.background_rates(scenario, args.vehicles_per_hour)
    name = f"background_{args.vehicles_per_hour:g}vph_seed{args.seed}.rou.xml"
    files = write_background_routes(rates, net, _net_file(args.net), args.out / name,
                                    np.random.default_rng(args.seed))
    fig = {"vehicles": files.n_vehicles, "trips_file": str(files.trips_file),
           "routes_file": str(files.routes_file)}
    if not args.json:
        print(f"wrote {files.n_vehicles:,} background vehicles: {files.routes_file} "
              f"(trips: {files.trips_file.name})")
    return fig


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.data_dir is None:
        args.data_dir = data_dir()
    try:
        if args.command == "requests" and args.out.is_dir():
            raise DemandError(f"--out {args.out} is a folder: expected the requests CSV to write")
        if args.command != "requests" and args.out.exists() and not args.out.is_dir():
            raise DemandError(f"output folder {args.out} is a file: expected a folder (--out)")
        command = {"build": _build, "requests": _requests, "background": _background}
        fig = command[args.command](args)
    except (DemandError, DataError, NetworkError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(fig))
    return 0


if __name__ == "__main__":
    sys.exit(main())
