"""Build the Shenzhen SUMO network from the paper's ``NODES.mat`` and ``LINKS.mat``.

Every node used by a link becomes one junction ``n<node>`` (the node's 1-based row in
``NODES.mat``); every undirected link ``k`` (1-based row of ``LINKS.mat``) becomes the directed
edges ``l<k>f`` (from → to as listed) and ``l<k>r`` (to → from). No geometry simplification and
no junction joining: the network keeps the data's 1,858 junctions and 4,026 edges.

Coordinates are Gauss-Krüger 3-degree zone 38 (EPSG:4526, CGCS2000, easting with the zone
prefix); pyproj converts them to WGS84 lon/lat, and netconvert projects those with a transverse
Mercator centred on 114°E (the zone's own meridian, so lengths stay the data's to < 10 ppm) and
writes the projection into the network, which makes sumolib's xy↔lon/lat work.

Road classes (the data gives only a class code). The codes are read as a hierarchy
49001 > 49002 > 49003 (lanes 3/2/1 per direction; right of way by the same order). Each class's
speed limit is the smallest multiple of 5 km/h not below the fastest observed 05–08 h speed of
any of its links on any of the three days (18.0, 14.9, 16.7 m/s), so free flow is never slower
than what the data saw:

=======  =====  ================  ========  =========================================
code     lanes  limit             priority  observed 05–08 h link speed, mean / max
=======  =====  ================  ========  =========================================
49001    3      65 km/h (18.06)   3         11.4 / 18.0 m/s
49002    2      55 km/h (15.28)   2         9.8 / 14.9 m/s
49003    1      65 km/h (18.06)   1         9.9 / 16.7 m/s
=======  =====  ================  ========  =========================================

Junction control: traffic lights where netconvert's guess puts them (``--tls.guess``: junctions
whose incoming lanes' speeds sum above its threshold, i.e. crossings of larger roads; 286 of
1,858) with ``--tls.join`` (signals of nearby junctions, as at a divided road's split
intersection, share one controller and run one programme), priority junctions (class priority
decides right of way) everywhere else. We first built priority junctions only: with background
traffic the network stayed near free flow (mean edge speed 14.2 m/s at 8,000 veh/h, 12.8 m/s at
14,000 veh/h with 1.4 % of vehicles teleported) and could not reach the observed 10.3 m/s without
gridlock; signals supply the stop delays real Shenzhen traffic has, and the calibrated volume
runs without gridlock (see the co-simulation's calibration). Dead ends get turnarounds
(netconvert's default), which keeps the edge graph strongly connected.
"""

from __future__ import annotations

import dataclasses
import logging
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from sumo_net.binaries import die_with_parent, sumo_binary, sumo_env, tool_failure
from sumo_net.data import DataError, data_dir, load_mat_array, verified_file
from sumo_net.network import Network, load_network

log = logging.getLogger(__name__)

SOURCE_CRS = "EPSG:4526"  # CGCS2000 / 3-degree Gauss-Kruger zone 38
NET_PROJ = "+proj=tmerc +lat_0=0 +lon_0=114 +k=1 +x_0=500000 +y_0=0 +ellps=GRS80 +units=m +no_defs"
NET_FILE = "shenzhen.net.xml.gz"
DEFAULT_BUILD_DIR = Path(__file__).resolve().parent.parent / "build" / "shenzhen"


@dataclass(frozen=True)
class RoadClass:
    """Lanes, speed limit and right-of-way priority chosen for one class code."""

    code: int
    lanes: int
    speed_mps: float
    priority: int


ROAD_CLASSES = {
    49001: RoadClass(49001, 3, 65 / 3.6, 3),
    49002: RoadClass(49002, 2, 55 / 3.6, 2),
    49003: RoadClass(49003, 1, 65 / 3.6, 1),
}


@dataclass(frozen=True)
class RawNetwork:
    """Validated node/link data: node lon/lat by 1-based node id, and links."""

    node_ids: np.ndarray  # 1-based ids of the nodes used by links, sorted
    lon: np.ndarray
    lat: np.ndarray
    link_from: np.ndarray  # 1-based node ids
    link_to: np.ndarray
    link_length_m: np.ndarray
    link_class: np.ndarray


def read_raw(nodes_path: Path, links_path: Path) -> RawNetwork:
    """Read and validate ``NODES.mat`` (northing, easting) and ``LINKS.mat`` (from, to, m, class)."""
    import pyproj

    nodes = load_mat_array(nodes_path, 2)
    links = load_mat_array(links_path, 4)
    if len(links) == 0:
        raise DataError(f"{links_path}: no links")
    for col, name in ((0, "from"), (1, "to")):
        ids = links[:, col]
        bad = np.flatnonzero((ids != np.round(ids)) | (ids < 1) | (ids > len(nodes)))
        if len(bad):
            r = bad[0]
            raise DataError(
                f"{links_path}: link {r + 1} refers to unknown node {ids[r]:g} in its '{name}' "
                f"column (NODES.mat has nodes 1..{len(nodes)})")
    bad = np.flatnonzero(links[:, 2] <= 0)
    if len(bad):
        r = bad[0]
        raise DataError(f"{links_path}: link {r + 1} has length {links[r, 2]:g} m; "
                        "lengths must be positive")
    f, t = links[:, 0].astype(int), links[:, 1].astype(int)
    bad = np.flatnonzero(f == t)
    if len(bad):
        raise DataError(f"{links_path}: link {bad[0] + 1} starts and ends at node {f[bad[0]]}")
    codes = links[:, 3].astype(int)
    unknown = sorted(set(codes.tolist()) - set(ROAD_CLASSES))
    if unknown:
        r = int(np.flatnonzero(codes == unknown[0])[0])
        raise DataError(f"{links_path}: link {r + 1} has class code {unknown[0]}; "
                        f"expected one of {sorted(ROAD_CLASSES)}")
    pairs = np.sort(np.column_stack([f, t]), axis=1)
    _, first, counts = np.unique(pairs, axis=0, return_index=True, return_counts=True)
    if (counts > 1).any():
        dup = pairs[first[np.argmax(counts > 1)]]
        raise DataError(f"{links_path}: nodes {dup[0]} and {dup[1]} are joined by more than one link")
    used = np.unique(np.concatenate([f, t]))
    to_wgs84 = pyproj.Transformer.from_crs(SOURCE_CRS, "EPSG:4326", always_xy=True)
    lon, lat = to_wgs84.transform(nodes[used - 1, 1], nodes[used - 1, 0])
    return RawNetwork(used, np.asarray(lon), np.asarray(lat), f, t, links[:, 2], codes)


def _write_plain_xml(raw: RawNetwork, directory: Path) -> tuple[Path, Path]:
    nod, edg = directory / "shenzhen.nod.xml", directory / "shenzhen.edg.xml"
    with nod.open("w", encoding="utf-8") as out:
        out.write("<nodes>\n")
        for nid, lon, lat in zip(raw.node_ids, raw.lon, raw.lat, strict=True):
            out.write(f'  <node id="n{nid}" x="{lon:.9f}" y="{lat:.9f}"/>\n')
        out.write("</nodes>\n")
    with edg.open("w", encoding="utf-8") as out:
        out.write("<edges>\n")
        for k, (a, b, code) in enumerate(zip(raw.link_from, raw.link_to, raw.link_class,
                                             strict=True), start=1):
            rc = ROAD_CLASSES[int(code)]
            attrs = (f'numLanes="{rc.lanes}" speed="{rc.speed_mps:.4f}" priority="{rc.priority}" '
                     f'type={quoteattr(str(rc.code))}')
            out.write(f'  <edge id="l{k}f" from="n{a}" to="n{b}" {attrs}/>\n')
            out.write(f'  <edge id="l{k}r" from="n{b}" to="n{a}" {attrs}/>\n')
        out.write("</edges>\n")
    return nod, edg


def netconvert_command(nod: Path, edg: Path, out: Path) -> list[str]:
    """The netconvert call, one token per list element."""
    return [
        sumo_binary("netconvert"),
        "--node-files", str(nod),
        "--edge-files", str(edg),
        "--proj", NET_PROJ,
        "--geometry.remove", "false",
        "--junctions.join", "false",
        "--tls.guess", "true",
        "--tls.join", "true",
        "--default.junctions.type", "priority",
        "--output-file", str(out),
        "--no-warnings", "true",
    ]


def with_data_attributes(net: Network, raw: RawNetwork) -> Network:
    """The network with each edge's data link length and class code attached."""
    link = np.array([int(e[1:-1]) for e in net.edge_ids]) - 1
    return dataclasses.replace(net, edge_data_length_m=raw.link_length_m[link],
                               edge_class=raw.link_class[link])


def build_network(data: Path | None = None, out_dir: Path = DEFAULT_BUILD_DIR) -> Network:
    """Build ``shenzhen.net.xml.gz`` and its CSV tables into ``out_dir``; return the network.

    Everything is built in a temporary folder and moved into place only once complete, so a
    failed build leaves nothing half-written. ``out_dir`` must be new, empty or an earlier build
    (it holds ``shenzhen.net.xml.gz``): the build's own files are replaced one by one and
    nothing else in the folder is touched; any other folder is refused (:class:`DataError`).
    """
    out_dir = Path(out_dir)
    check_build_dir(out_dir)
    directory = data_dir(data)
    raw = read_raw(verified_file("NODES.mat", directory), verified_file("LINKS.mat", directory))
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out_dir.parent, prefix=".build-") as tmp:
        tmp_dir = Path(tmp) / "out"
        tmp_dir.mkdir()
        nod, edg = _write_plain_xml(raw, tmp_dir)
        net_path = tmp_dir / NET_FILE
        cmd = netconvert_command(nod, edg, net_path)
        log.info("running %s", " ".join(cmd))
        proc = subprocess.run(cmd, capture_output=True, text=True, env=sumo_env(), check=False,
                              preexec_fn=die_with_parent())
        if proc.returncode != 0:
            raise tool_failure("netconvert", proc.returncode, proc.stderr, out_dir / NET_FILE)
        net = with_data_attributes(load_network(net_path), raw)
        if net.n_junctions != len(raw.node_ids) or net.n_edges != 2 * len(raw.link_from):
            raise RuntimeError(
                f"netconvert changed the topology: {net.n_junctions} junctions / {net.n_edges} "
                f"edges, expected {len(raw.node_ids)} / {2 * len(raw.link_from)}")
        net.write_tables(tmp_dir)
        _install_build(tmp_dir, out_dir)
    return dataclasses.replace(net, source=str(out_dir / NET_FILE))


def check_build_dir(out_dir: Path) -> None:
    """Refuse an output folder the build must not write into (see :func:`build_network`)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise DataError(f"output folder {out_dir} is a file: expected a folder for the build")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not (out_dir / NET_FILE).is_file():
        raise DataError(f"output folder {out_dir} is not empty and holds no earlier build "
                        f"({NET_FILE}): nothing is written there; choose a new or empty folder")

def speed_patch_command(base_net: Path, patch: Path, out: Path) -> list[str]:
    """netconvert reading a built network and a plain-XML edge patch (speeds only)."""
    return [sumo_binary("netconvert"), "--sumo-net-file", str(base_net), "--edge-files", str(patch),
            "--output-file", str(out), "--no-warnings", "true"]


def build_speed_patched(speeds: dict[str, float], base_dir: Path, out_dir: Path) -> Network:
    """A copy of the build in ``base_dir`` with the speed limits of the edges in ``speeds``
    (edge id → m/s) replaced, into ``out_dir`` with its tables.

    netconvert patches the built network rather than rebuilding it, so junctions, lanes,
    priorities and the signals (placed by ``--tls.guess`` from the class speeds) stay as they are.
    """
    base_dir, out_dir = Path(base_dir), Path(out_dir)
    check_build_dir(out_dir)  # replaces an earlier build only, never a folder of other files
    base = load_network(base_dir)  # its tables carry the data lengths and class codes
    unknown = sorted(set(speeds) - set(base.edge_ids))
    if unknown:
        raise DataError(f"speed table: edge {unknown[0]!r} is not in the network {base_dir}")
    bad = [e for e, v in speeds.items() if not (np.isfinite(v) and v > 0)]
    if bad:
        raise DataError(f"speed table: edge {bad[0]!r} has speed {speeds[bad[0]]!r}; "
                        "expected a positive number of m/s")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out_dir.parent, prefix=".build-") as tmp:
        tmp_dir = Path(tmp) / "out"
        tmp_dir.mkdir()
        patch = tmp_dir / "speeds.edg.xml"
        with patch.open("w", encoding="utf-8") as out:
            out.write("<edges>\n")
            for eid in sorted(speeds):
                out.write(f'  <edge id={quoteattr(eid)} speed="{speeds[eid]:.4f}"/>\n')
            out.write("</edges>\n")
        net_path = tmp_dir / NET_FILE
        cmd = speed_patch_command(base_dir / NET_FILE, patch, net_path)
        log.info("running %s", " ".join(cmd))
        proc = subprocess.run(cmd, capture_output=True, text=True, env=sumo_env(), check=False,
                              preexec_fn=die_with_parent())
        if proc.returncode != 0:
            raise tool_failure("netconvert", proc.returncode, proc.stderr, out_dir / NET_FILE)
        net = load_network(net_path)
        if set(net.edge_ids) != set(base.edge_ids) or net.n_junctions != base.n_junctions:
            raise RuntimeError("netconvert changed the topology while patching speeds")
        order = [base.edge_index[e] for e in net.edge_ids]
        assert base.edge_data_length_m is not None  # the build's tables carry them
        net = dataclasses.replace(
            net, edge_data_length_m=base.edge_data_length_m[order],
            edge_class=None if base.edge_class is None else base.edge_class[order])
        net.write_tables(tmp_dir)
        _install_build(tmp_dir, out_dir)
    return dataclasses.replace(net, source=str(out_dir / NET_FILE))


def _install_build(tmp_dir: Path, out_dir: Path) -> None:
    """Move a finished build into ``out_dir``: new, or an earlier build whose files it replaces
    (the network last); nothing else in the folder is touched."""
    if not out_dir.exists():
        tmp_dir.rename(out_dir)
        return
    for path in sorted(tmp_dir.iterdir(), key=lambda p: p.name == NET_FILE):
        path.replace(out_dir / path.name)
