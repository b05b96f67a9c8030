"""The network builder on tiny hand-made data, its error messages, and the real Shenzhen build."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import scipy.io
import sumolib

from sumo_net.__main__ import main as net_cli
from sumo_net.build import NET_FILE, build_network
from sumo_net.data import DataError, verified_file
from sumo_net.network import load_network
from tests.conftest import TINY_LINKS, TINY_NODES, write_dataset, write_provenance


def test_tiny_network_counts_ids_lengths_and_connectivity(tiny_data, tmp_path):
    net = build_network(tiny_data, tmp_path / "out")
    # five used nodes (node 6 is unused), five links in both directions
    assert sorted(net.junction_ids) == ["n1", "n2", "n3", "n4", "n5"]
    assert sorted(net.edge_ids) == sorted(f"l{k}{d}" for k in range(1, 6) for d in "fr")
    e = net.edge("l5f")
    assert net.junction_ids[net.edge_from[e]] == "n3"
    assert net.junction_ids[net.edge_to[e]] == "n5"
    # the data length is carried over; SUMO's length is the data length less junction shapes
    assert net.edge_data_length_m[e] == pytest.approx(150.0)
    assert 120.0 < net.edge_length_m[e] <= 150.0
    assert net.edge_class[net.edge("l1r")] == 49001
    # turnaround at the dead end n5 keeps l5f -> l5r, so every edge reaches every other
    assert net.edge("l5r") in net.successors_of(e)
    assert net.is_strongly_connected()
    # lanes and speeds per class
    assert net.edge_lanes[net.edge("l1f")] == 3
    assert net.edge_speed_mps[net.edge("l2f")] == pytest.approx(55 / 3.6, abs=0.01)


def test_tiny_network_georeference_round_trips_through_sumolib(tiny_data, tmp_path):
    import pyproj

    net = build_network(tiny_data, tmp_path / "out")
    lon, lat = pyproj.Transformer.from_crs("EPSG:4526", "EPSG:4326", always_xy=True).transform(
        TINY_NODES[0, 1], TINY_NODES[0, 0])
    sumo = sumolib.net.readNet(str(tmp_path / "out" / NET_FILE))
    x, y = sumo.getNode("n1").getCoord()[:2]
    assert sumo.convertXY2LonLat(x, y) == pytest.approx((lon, lat), abs=1e-7)
    j = net.junction_index["n1"]
    assert net.junction_lonlat[j] == pytest.approx([lon, lat], abs=1e-7)
    # the tables written beside the network read back to the same figures
    tables = load_network(tmp_path / "out")
    assert tables.n_edges == net.n_edges and tables.successors.nnz == net.successors.nnz
    assert tables.junction_lonlat[tables.junction_index["n1"]] == pytest.approx([lon, lat], abs=1e-6)


def test_missing_file_names_file_place_and_source(tiny_data):
    (tiny_data / "LINKS.mat").unlink()
    with pytest.raises(DataError, match=r"LINKS\.mat not found: looked for .*data/LINKS\.mat; "
                                        r"it can be had from: test fixture LINKS\.mat"):
        verified_file("LINKS.mat", tiny_data)


def test_checksum_mismatch(tiny_data, tmp_path):
    scipy.io.savemat(tiny_data / "LINKS.mat", {"Link_1": TINY_LINKS[:3]})
    with pytest.raises(DataError, match="checksum mismatch .*LINKS.mat"):
        build_network(tiny_data, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def _bad_links(tmp_path, links):
    return write_dataset(tmp_path / "bad", links=links)


def test_link_to_unknown_node(tmp_path):
    links = TINY_LINKS.copy()
    links[2, 1] = 99
    with pytest.raises(DataError, match="link 3 refers to unknown node 99 in its 'to' column"):
        build_network(_bad_links(tmp_path, links), tmp_path / "out")


@pytest.mark.parametrize("length", [0.0, -5.0])
def test_non_positive_link_length(tmp_path, length):
    links = TINY_LINKS.copy()
    links[1, 2] = length
    with pytest.raises(DataError, match=f"link 2 has length {length:g} m; lengths must be positive"):
        build_network(_bad_links(tmp_path, links), tmp_path / "out")


def test_non_numeric_cell(tmp_path):
    links = TINY_LINKS.copy()
    links[3, 0] = np.nan
    with pytest.raises(DataError, match="non-numeric cell at row 4, column 1"):
        build_network(_bad_links(tmp_path, links), tmp_path / "out")


def test_text_cell_is_rejected(tmp_path):
    directory = write_dataset(tmp_path / "d")
    cells = np.empty((1, 4), dtype=object)
    cells[0] = [1.0, 2.0, "long", 49001.0]
    scipy.io.savemat(directory / "LINKS.mat", {"Link_1": cells})
    write_provenance(directory, ["NODES.mat", "LINKS.mat"])
    with pytest.raises(DataError, match="must be numeric"):
        build_network(directory, tmp_path / "out")


def test_failed_rebuild_keeps_previous_output(tiny_data, tmp_path):
    out = tmp_path / "out"
    build_network(tiny_data, out)
    shutil.copy(tiny_data / "NODES.mat", tiny_data / "LINKS.mat")  # wrong content
    with pytest.raises(DataError):
        build_network(tiny_data, out)
    assert load_network(out / NET_FILE).n_edges == 10
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".build-")]


def test_real_shenzhen_network(shenzhen_build, capsys):
    net = load_network(shenzhen_build / NET_FILE)
    assert net.n_junctions == 1858
    assert net.n_edges == 4026
    assert net.is_strongly_connected()
    lon, lat = net.junction_lonlat.T
    assert 114.02 < lon.min() < 114.025 and 114.145 < lon.max() < 114.15
    assert 22.51 < lat.min() < 22.515 and 22.585 < lat.max() < 22.59
    # junction n1 is NODES.mat row 1 (northing 2496825.30, easting 38514166.79)
    j = net.junction_index["n1"]
    assert net.junction_lonlat[j] == pytest.approx([114.137749, 22.569095], abs=1e-5)
    assert net_cli(["check", "--net", str(shenzhen_build / NET_FILE), "--json"]) == 0
    fig = json.loads(capsys.readouterr().out)
    assert (fig["junctions"], fig["edges"], fig["strongly_connected"]) == (1858, 4026, True)
    assert fig["lon_min"] == pytest.approx(lon.min())
    assert 400 < fig["total_length_km"] < fig["total_data_length_km"] < 480
    # signals at the guessed major crossings, priority junctions elsewhere
    assert 200 < fig["junction_types"]["traffic_light"] < 400
    assert sum(fig["junction_types"].values()) == 1858


def test_free_flow_speed_not_below_observed(shenzhen_build, shenzhen_data):
    import pandas as pd

    net = load_network(shenzhen_build)
    obs = pd.read_csv(shenzhen_data / "sz_smoothed_edge_speeds_5to8h.csv")
    limit = {}
    for e in range(net.n_edges):
        limit[int(net.edge_ids[e][1:-1])] = net.edge_speed_mps[e]
    for ids, *speeds in obs[["orig_link_ids", "D7_mps", "D8_mps", "D9_mps"]].itertuples(index=False):
        for link in str(ids).split():
            assert limit[int(link)] >= max(speeds), link


def test_check_cli_reports_missing_network(tmp_path, capsys):
    assert net_cli(["check", "--net", str(tmp_path / "none.net.xml")]) == 2
    assert "not found" in capsys.readouterr().err
