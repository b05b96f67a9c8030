"""Command line: ``python -m sumo_net build``, ``calibrated`` and ``check``."""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from sumo_net.build import DEFAULT_BUILD_DIR, NET_FILE, build_network
from sumo_net.cli import ArgumentParser
from sumo_net.data import DATA_DIR_ENV, DataError
from sumo_net.network import EDGES_CSV, Network, NetworkError, load_network


def network_figures(net: Network) -> dict:
    """The figures ``check`` prints, as a JSON-ready dict."""
    lon: np.ndarray | list[float]
    lat: np.ndarray | list[float]
    lon, lat = (net.junction_lonlat[:, 0], net.junction_lonlat[:, 1]) if net.has_georef else ([], [])
    fig = {
        "source": net.source,
        "junctions": net.n_junctions,
        "edges": net.n_edges,
        "connections": int(net.successors.nnz),
        "strongly_connected": net.is_strongly_connected(),
        "georeferenced": net.has_georef,
        "lon_min": float(np.min(lon)) if len(lon) else None,
        "lon_max": float(np.max(lon)) if len(lon) else None,
        "lat_min": float(np.min(lat)) if len(lat) else None,
        "lat_max": float(np.max(lat)) if len(lat) else None,
        "total_length_km": float(net.edge_length_m.sum() / 1000),
    }
    if net.junction_type is not None:
        types, counts = np.unique(net.junction_type.astype(str), return_counts=True)
        fig["junction_types"] = {str(t): int(c) for t, c in zip(types, counts, strict=True)}
    if net.edge_data_length_m is not None and np.isfinite(net.edge_data_length_m).all():
        ratio = net.edge_length_m / net.edge_data_length_m
        fig["total_data_length_km"] = float(net.edge_data_length_m.sum() / 1000)
        fig["length_ratio_percentiles"] = {
            f"p{q}": float(v) for q, v in zip((0, 5, 25, 50, 75, 95, 100),
                                              np.percentile(ratio, (0, 5, 25, 50, 75, 95, 100)),
                                              strict=True)}
        fig["length_abs_diff_m_median"] = float(np.median(np.abs(
            net.edge_length_m - net.edge_data_length_m)))
    return fig


def _attach_data_lengths(net: Network, tables: Path) -> Network:
    import dataclasses

    et = pd.read_csv(tables, dtype={"id": str}).set_index("id")
    if not set(net.edge_ids) <= set(et.index):
        return net
    ids = list(net.edge_ids)
    return dataclasses.replace(net, edge_data_length_m=et.loc[ids, "data_length_m"].to_numpy(float),
                               edge_class=et.loc[ids, "class_code"].to_numpy(int))


def _print_figures(fig: dict) -> None:
    yes = {True: "yes", False: "no"}
    print(f"network            {fig['source']}")
    print(f"junctions          {fig['junctions']:,}")
    print(f"edges              {fig['edges']:,}  (internal ones aside)")
    print(f"connections        {fig['connections']:,}  (edge-to-edge, passenger cars)")
    print(f"strongly connected {yes[fig['strongly_connected']]}")
    if "junction_types" in fig:
        kinds = ", ".join(f"{c:,} {t}" for t, c in fig["junction_types"].items())
        print(f"junction control   {kinds}")
    if fig["georeferenced"]:
        print(f"lon                {fig['lon_min']:.5f} .. {fig['lon_max']:.5f}")
        print(f"lat                {fig['lat_min']:.5f} .. {fig['lat_max']:.5f}")
    else:
        print("geo-reference      none")
    print(f"total edge length  {fig['total_length_km']:.2f} km")
    if "length_ratio_percentiles" in fig:
        print(f"data link length   {fig['total_data_length_km']:.2f} km (both directions)")
        pct = "  ".join(f"{k}={v:.3f}" for k, v in fig["length_ratio_percentiles"].items())
        print(f"SUMO/data length   {pct}")
        print(f"|SUMO - data|      median {fig['length_abs_diff_m_median']:.2f} m "
              "(SUMO cuts each edge at its junctions' shapes; internal lanes carry the rest)")


def _calibrated(args) -> Network:
    import os

    from sumo_net import calibrated

    out = args.out or calibrated.CALIBRATED_DIR
    table = args.table or calibrated.CALIBRATION_CSV
    if not (args.base / NET_FILE).is_file():
        raise DataError(f"{args.base / NET_FILE} not found: build it first (python -m sumo_net "
                        "build)")
    path = calibrated.ensure_calibrated(args.base, out, table)
    os.utime(path)  # up to date for make, whether it was rebuilt or not
    return load_network(out)


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog="python -m sumo_net", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    b = sub.add_parser("build", help="build the Shenzhen SUMO network from NODES.mat/LINKS.mat")
    b.add_argument("--data-dir", help=f"Shenzhen data folder (default: ${DATA_DIR_ENV} or "
                   "../shared/data/shenzhen)")
    b.add_argument("--out", type=Path, default=DEFAULT_BUILD_DIR,
                   help="output folder (default: build/shenzhen)")
    b.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    k = sub.add_parser("calibrated", help="the calibrated network (the SUMO worlds' default): the "
                       "build with the committed per-edge speed factors applied")
    k.add_argument("--base", type=Path, default=DEFAULT_BUILD_DIR,
                   help="the base build (default: build/shenzhen)")
    k.add_argument("--out", type=Path, default=None,
                   help="output folder (default: build/shenzhen-calibrated)")
    k.add_argument("--table", type=Path, default=None,
                   help="calibration table (default: sumo_net/shenzhen_calibration.csv)")
    k.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    c = sub.add_parser("check", help="print a network's figures")
    c.add_argument("--net", type=Path, default=DEFAULT_BUILD_DIR / NET_FILE,
                   help="SUMO network file or build folder (default: build/shenzhen/"
                   f"{NET_FILE})")
    c.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        if args.command == "build":
            net = build_network(args.data_dir, args.out)
        elif args.command == "calibrated":
            net = _calibrated(args)
        else:
            net = load_network(args.net)
            tables = (args.net if args.net.is_dir() else args.net.parent) / EDGES_CSV
            if net.edge_data_length_m is None and tables.is_file():
                net = _attach_data_lengths(net, tables)
    except (DataError, NetworkError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a full or read-only disk, a file-size limit (here or in netconvert)
        import errno

        if exc.errno not in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EROFS):
            raise
        print(f"error: writing {exc.filename or args.out} failed: {exc.strerror} (errno "
              f"{errno.errorcode.get(exc.errno, exc.errno)})", file=sys.stderr)
        return 1
    fig = network_figures(net)
    if args.json:
        print(json.dumps(fig))
    else:
        _print_figures(fig)
    return 0


if __name__ == "__main__":
    sys.exit(main())
