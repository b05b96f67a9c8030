"""A network reduced to its largest strongly connected component of edges.

On an edge graph (the edge-to-edge connections routing uses) that is not strongly connected,
some edge cannot be reached from another: a request or a background car there may have no
route, a junction may have no edge out or no edge in, and an idle taxi cruising into a one-way
dead end leaves the simulation. Runs therefore use only the largest strongly connected
component: :func:`largest_component` restricts the plain-data :class:`Network` to it, and
:func:`write_component_net` writes it as a SUMO network (netconvert keeps the chosen edges and
the connections between them) so SUMO drives on the same roads the controller and the demand
know.
"""

from __future__ import annotations

import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.sparse.csgraph import connected_components

from sumo_net.binaries import sumo_binary, sumo_env, tool_failure
from sumo_net.network import Network, NetworkError, load_network


@dataclass(frozen=True)
class ComponentReport:
    """How much of a network lies outside its largest strongly connected component."""

    junctions: int
    edges: int
    junctions_left_out: int
    edges_left_out: int

    def to_dict(self) -> dict:
        return {"junctions": self.junctions, "edges": self.edges,
                "junctions_left_out": self.junctions_left_out,
                "edges_left_out": self.edges_left_out}

    def describe(self) -> str:
        """One line for the user."""
        if not self.edges_left_out:
            return (f"network: strongly connected ({self.junctions:,} junctions, "
                    f"{self.edges:,} edges)")
        return (f"network: left out {self.junctions_left_out:,} junctions and "
                f"{self.edges_left_out:,} edges outside the largest strongly connected "
                f"component (using {self.junctions - self.junctions_left_out:,} junctions, "
                f"{self.edges - self.edges_left_out:,} edges)")


def component_edges(net: Network) -> np.ndarray:
    """Boolean mask of the edges in the largest strongly connected component of the edge graph
    (of equal sizes, the one holding the lowest edge index). An error if no component holds a
    cycle, i.e. no car can drive on for good anywhere."""
    if net.n_edges == 0:
        raise NetworkError(f"network {net.source} has no edges")
    _, labels = connected_components(net.successors, directed=True, connection="strong")
    sizes = np.bincount(labels)
    keep = labels == int(np.argmax(sizes))  # argmax: the first label, i.e. lowest edge index
    if sizes.max() == 1 and not net.successors[np.flatnonzero(keep)[0]].nnz:
        raise NetworkError(f"network {net.source} has no loop of connected edges: every edge "
                           "leads to a dead end")
    return keep


def largest_component(net: Network) -> tuple[Network, ComponentReport]:
    """``net`` restricted to the edges of its largest strongly connected component, their
    connections and junctions (indices renumbered, order kept), and what was left out."""
    keep = component_edges(net)
    junctions = np.zeros(net.n_junctions, dtype=bool)
    junctions[net.edge_from[keep]] = True
    junctions[net.edge_to[keep]] = True
    report = ComponentReport(net.n_junctions, net.n_edges,
                             int((~junctions).sum()), int((~keep).sum()))
    if keep.all():
        return net, report
    new_edge = np.cumsum(keep) - 1
    new_junction = np.cumsum(junctions) - 1
    conn = keep[net.conn_from] & keep[net.conn_to]

    def sub(arr, mask):
        return None if arr is None else arr[mask]

    reduced = Network(
        junction_ids=net.junction_ids[junctions],
        junction_xy=net.junction_xy[junctions],
        edge_ids=net.edge_ids[keep],
        edge_from=new_junction[net.edge_from[keep]],
        edge_to=new_junction[net.edge_to[keep]],
        edge_length_m=net.edge_length_m[keep],
        edge_speed_mps=net.edge_speed_mps[keep],
        edge_lanes=net.edge_lanes[keep],
        conn_from=new_edge[net.conn_from[conn]],
        conn_to=new_edge[net.conn_to[conn]],
        conn_length_m=net.conn_length_m[conn],
        proj_params=net.proj_params,
        offset_m=net.offset_m,
        edge_data_length_m=sub(net.edge_data_length_m, keep),
        edge_class=sub(net.edge_class, keep),
        junction_type=sub(net.junction_type, junctions),
        source=f"{net.source} (largest strongly connected component)",
    )
    return reduced, report


def write_component_net(net_path: Path, net: Network, out_path: Path) -> Network:
    """Write the SUMO network ``net_path`` (read as ``net``) reduced to the edges of
    ``net``'s largest strongly connected component into ``out_path`` and return it as read
    back (netconvert redraws the junctions that lost edges, so lengths may change a little)."""
    keep = component_edges(net)
    with tempfile.TemporaryDirectory() as tmp:
        keep_file = Path(tmp) / "keep_edges.txt"
        keep_file.write_text("\n".join(net.edge_ids[keep]) + "\n")
        cmd = [sumo_binary("netconvert"), "--sumo-net-file", str(net_path),
               "--keep-edges.input-file", str(keep_file), "--output-file", str(out_path),
               "--no-warnings", "true"]
        proc = subprocess.run(cmd, capture_output=True, text=True, env=sumo_env(), check=False)
    if proc.returncode != 0:
        failure = tool_failure("netconvert", proc.returncode, proc.stderr, out_path)
        if isinstance(failure, OSError):
            raise failure
        raise NetworkError(f"netconvert could not reduce {net_path} to its largest strongly "
                           f"connected component: {proc.stderr.strip()[-2000:]}")
    reduced = load_network(out_path)
    if set(reduced.edge_ids) != set(net.edge_ids[keep]) or not reduced.is_strongly_connected():
        raise NetworkError(f"the reduced network {out_path} differs from the largest strongly "
                           f"connected component of {net_path}")
    return reduced
