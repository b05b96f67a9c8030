"""Taxi positions (positions.csv) and the run viewer (python -m analysis view), the latter driven
in headless Chromium (Debian's chromium + chromium-driver, installed by .ci/run)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from analysis.__main__ import main
from analysis.fakeruns import write_fake_run, write_fake_world
from analysis.network import load_network as load_tables
from analysis.network import shortest_walk
from analysis.viewer import build_view

OCC_RGB = [(0x8C, 0x8C, 0x8C), (0x56, 0xB4, 0xE9), (0xCC, 0x79, 0xA7)]
PLANNED_RGB, SHORTEST_RGB = (0xE6, 0x9F, 0x00), (0x00, 0x72, 0xB2)


def page_data(html: Path) -> dict:
    text = html.read_text(encoding="utf-8")
    start = text.index('id="viewer-data"')
    return json.loads(text[text.index(">", start) + 1:text.index("</script>", start)])


# -- positions.csv from the co-simulation -------------------------------------------------------
@pytest.mark.parametrize("value", ["-1", "inf", "nan", "0.5"])
def test_record_positions_s_is_validated(value):
    from cosim.scenario import ScenarioError, load_scenario

    with pytest.raises(ScenarioError, match=r"record_positions_s = .*: expected (0 \(off\) or a "
                                            r"finite time of at least one step|a finite number)"):
        load_scenario(None, [f"record_positions_s={value}"])
    assert load_scenario(None, ["record_positions_s=0"]).record_positions_s == 0


@pytest.fixture(scope="module")
def grid_run(grid_net, tmp_path_factory):
    """A 600-s run of 4 taxis on the 5×5 grid with positions every 20 s, and the grid's tables."""
    from cosim.run import run
    from cosim.scenario import load_scenario
    from sumo_net.network import load_network

    root = tmp_path_factory.mktemp("grid_run")
    load_network(grid_net).write_tables(root / "tables")
    sc = load_scenario(None, [f"net={grid_net}", "demand.synthetic_uniform=true", "fleet.size=4",
                              "background.vehicles_per_hour=0", "record_interval_s=60",
                              "record_positions_s=20", "duration_s=600", "policy=proposed",
                              "demand.requests_per_hour=[150]"])
    result = run(sc, root, run_dir=root / "run")
    assert result.status == "complete", result.summary
    return root / "run", root / "tables"


@pytest.mark.sumo
def test_positions_lie_on_their_edges_and_add_up_to_network_csv(grid_run):
    run_dir, tables = grid_run
    pos = pd.read_csv(run_dir / "positions.csv")
    net = load_tables(tables)
    assert list(pos.columns) == ["time_s", "taxi", "x_m", "y_m", "edge", "aboard", "state"]
    assert sorted(pos.time_s.unique()) == list(np.arange(20.0, 601.0, 20.0))
    assert (pos.groupby("time_s").taxi.nunique() == 4).all()
    # a taxi on a normal edge is within a lane's offset of the straight line junction to junction
    on = pos[~pos.edge.str.startswith(":")]
    e = np.array([net.edge(x) for x in on.edge])
    a, b = net.junction_xy[net.edge_from[e]], net.junction_xy[net.edge_to[e]]
    p = on[["x_m", "y_m"]].to_numpy()
    t = np.clip(np.einsum("ij,ij->i", p - a, b - a) / np.einsum("ij,ij->i", b - a, b - a), 0, 1)
    off = np.linalg.norm(p - (a + t[:, None] * (b - a)), axis=1)
    assert len(on) > 0.8 * len(pos) and off.max() < 8.0, off.max()
    # riders aboard as network.csv counts them at its times; the state agrees with them
    counts = pos.groupby(["time_s", "aboard"]).size().unstack(fill_value=0).reindex(
        columns=[0, 1, 2], fill_value=0)
    netcsv = pd.read_csv(run_dir / "network.csv").set_index("time_s")
    both = netcsv.index.intersection(counts.index)
    assert len(both) == 10
    assert (counts.loc[both].to_numpy() == netcsv.loc[
        both, ["taxis_empty", "taxis_one_aboard", "taxis_two_aboard"]].to_numpy()).all()
    assert pos.aboard.max() >= 1
    assert ((pos.aboard > 0) == pos.state.isin(["occupied", "pickup_occupied"])).all()


@pytest.mark.sumo
def test_no_positions_file_when_off(grid_net, tmp_path):
    from cosim.run import run
    from cosim.scenario import load_scenario

    sc = load_scenario(None, [f"net={grid_net}", "demand.synthetic_uniform=true", "fleet.size=1",
                              "background.vehicles_per_hour=0", "record_positions_s=0",
                              "duration_s=60"])
    assert run(sc, tmp_path, run_dir=tmp_path / "run").status == "complete"
    assert not (tmp_path / "run" / "positions.csv").exists()
    assert (tmp_path / "run" / "network.csv").exists()


# -- the page's data ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    root = tmp_path_factory.mktemp("viewer")
    world = write_fake_world(root)
    runs = [write_fake_run(root / "runs", world, "proposed", 1, fleet=40),
            write_fake_run(root / "runs", world, "shortest", 2, fleet=30)]
    return world, runs


def test_page_data_by_hand(fake, tmp_path):
    world, runs = fake
    out = build_view(runs, tmp_path / "view.html", world.network_dir)
    data = page_data(out)
    net = load_tables(world.network_dir)
    assert len(data["network"]["ef"]) == net.n_edges
    r = data["runs"][0]
    pos = pd.read_csv(runs[0] / "positions.csv")
    P = r["positions"]
    n = len(P["taxis"])
    assert n == 40 and len(P["t"]) == 240 and len(P["x"]) == 240 * n
    row = pos.iloc[1234]
    f, k = P["t"].index(row.time_s), P["taxis"].index(row.taxi)
    assert (P["x"][f * n + k], P["y"][f * n + k], P["occ"][f * n + k]) == \
        (round(row.x_m), round(row.y_m), row.aboard)
    req = pd.read_csv(runs[0] / "requests.csv").sort_values("request_time_s", kind="stable")
    plans = pd.read_csv(runs[0] / "plans.csv").set_index("request_id")
    R = r["requests"]
    assert R["id"] == req.request_id.tolist()
    with_plan = [i for i, p in enumerate(R["planned"]) if p]
    assert len(with_plan) == len(plans)
    for i in with_plan:
        planned = [net.edge(e) for e in plans.edges[R["id"][i]].split()]
        assert R["planned"][i] == planned
        walk, length = shortest_walk(net, planned[0], planned[-1])
        assert R["shortest"][i] == walk.tolist()
        assert R["shortest_m"][i] == pytest.approx(plans.shortest_length_m[R["id"][i]], abs=0.1)
        assert R["o"][i] == planned[0] and R["d"][i] == planned[-1]
    i = next(i for i, p in enumerate(R["planned"]) if not p)
    assert R["shortest"][i] == shortest_walk(net, R["o"][i], R["d"][i])[0].tolist()
    cancelled = [i for i, s in enumerate(R["status"]) if s == "cancelled"]
    assert cancelled and all(R["cancel"][i] == pytest.approx(R["t"][i] + 60.0, abs=0.1)
                             for i in cancelled)
    # nothing in the page points outside it
    text = out.read_text(encoding="utf-8")
    for needle in ("http://", "https://", " src=", " href=", "@import", "url("):
        assert needle not in text, needle


def test_page_ends_unserved_requests_at_their_recorded_end_time(fake, tmp_path):
    """A run with ``end_time_s`` (since 2026-12-25): a cancelled request ends then, not at
    request_time_s + T_m, and a lost one (its taxi taken out by SUMO) ends then too."""
    world, runs = fake
    run = tmp_path / runs[0].name
    shutil.copytree(runs[0], run)
    req = pd.read_csv(run / "requests.csv")
    cancelled = req.status == "cancelled"
    lost = req.index[req.status == "completed"][0]
    req["end_time_s"] = np.where(cancelled, req.request_time_s + 45.0, req.dropoff_time_s)
    req.loc[lost, ["status", "end_time_s", "dropoff_time_s"]] = ["lost", 777.0, np.nan]
    req.to_csv(run / "requests.csv", index=False)
    R = page_data(build_view([run], tmp_path / "view.html", world.network_dir))["runs"][0][
        "requests"]
    by_id = dict(zip(R["id"], range(len(R["id"])), strict=True))
    assert cancelled.any()
    for k in req.index[cancelled]:
        i = by_id[str(req.request_id[k])]
        assert R["cancel"][i] == pytest.approx(req.request_time_s[k] + 45.0, abs=0.1)
    i = by_id[str(req.request_id[lost])]
    assert R["status"][i] == "lost" and R["cancel"][i] == 777.0 and R["dropoff"][i] is None
    served = [by_id[str(r)] for r in req.request_id[req.status == "completed"]]
    assert served and all(R["cancel"][i] is None for i in served)


def test_view_command_and_errors(fake, tmp_path, capsys):
    world, runs = fake
    out = tmp_path / "v.html"
    assert main(["view", str(runs[0].parent), "--out", str(out), "--network-dir",
                 str(world.network_dir)]) == 0
    assert "wrote" in capsys.readouterr().out and len(page_data(out)["runs"]) == 2
    assert main(["view", str(tmp_path / "nope"), "--out", str(out)]) == 2
    assert "error: run directory" in capsys.readouterr().err
    assert main(["view", str(runs[0]), "--out", str(out), "--network-dir",
                 str(tmp_path)]) == 2
    assert "junctions.csv not found: the viewer needs it" in capsys.readouterr().err
    small = write_fake_world(tmp_path / "small", nx=3, ny=3)
    assert main(["view", str(runs[0]), "--out", str(out), "--network-dir",
                 str(small.network_dir)]) == 2
    assert "was the run made on another network?" in capsys.readouterr().err


def test_viewer_never_imports_sumo_or_cosim(fake, tmp_path):
    world, runs = fake
    code = ("import sys\nfrom analysis.viewer import build_view\n"
            f"build_view([{str(runs[0])!r}], {str(tmp_path / 'v.html')!r}, "
            f"{str(world.network_dir)!r})\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
            "{'cosim', 'libsumo', 'sumolib', 'traci'} and m not in {'cosim', 'cosim.schema'})\n"
            "assert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parent.parent)


# -- in the browser -----------------------------------------------------------------------------
CHROMIUM, CHROMEDRIVER = shutil.which("chromium"), shutil.which("chromedriver")


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    """Headless Chromium driven by Selenium through Debian's chromedriver (never a download)."""
    if not (CHROMIUM and CHROMEDRIVER):
        why = os.environ.get("VIEWER_NO_BROWSER")
        if os.environ.get("CI") and not why:  # .ci/run installs them or says why it could not
            pytest.fail("chromium/chromedriver missing under CI although .ci/run installs them")
        pytest.skip(why or "Debian's chromium and chromium-driver are not installed (.ci/run "
                           "installs them: apt-get install chromium chromium-driver)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic",
                "--no-first-run", "--disable-background-networking", "--disable-component-update",
                "--disable-sync", "--window-size=1400,900", "--force-device-scale-factor=1",
                f"--user-data-dir={tmp_path_factory.mktemp('chromium-profile')}"):
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    yield driver
    driver.quit()


PIXEL_JS = """
const c = document.getElementById(arguments[2] || 'map'), d = window.devicePixelRatio || 1;
const p = c.getContext('2d').getImageData(Math.round(arguments[0] * d),
                                         Math.round(arguments[1] * d), 1, 1).data;
return [p[0], p[1], p[2]];"""


def pixel(driver, x, y):
    return tuple(driver.execute_script(PIXEL_JS, x, y))


def close(rgb, want, tol=12):
    return all(abs(a - b) <= tol for a, b in zip(rgb, want, strict=True))


def state(driver) -> dict:
    return driver.execute_script("return viewer.state")


def open_page(driver, html: Path):
    driver.get(html.resolve().as_uri())
    errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
    assert not errors, errors
    # inline script and data only: the page fetched nothing
    assert driver.execute_script("return performance.getEntriesByType('resource').length") == 0


def test_viewer_in_chromium(browser, fake, tmp_path):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support.ui import Select

    world, runs = fake
    html = build_view(runs, tmp_path / "view.html", world.network_dir)
    open_page(browser, html)
    data = page_data(html)
    times = data["runs"][0]["positions"]["t"]
    assert state(browser)["time_s"] == times[0]
    # the slider, moved with the keyboard as a user does
    slider = browser.find_element(By.ID, "slider")
    slider.send_keys(Keys.END)
    assert state(browser)["frame"] == len(times) - 1
    for _ in range(4):
        slider.send_keys(Keys.ARROW_LEFT)
    s = state(browser)
    assert s["frame"] == len(times) - 5 and s["time_s"] == times[-5] == 7080.0
    assert browser.find_element(By.TAG_NAME, "body").get_attribute("data-time") == "7080"
    # taxis drawn as positions.csv has them at that time, coloured by riders aboard
    pos = pd.read_csv(runs[0] / "positions.csv")
    at = pos[pos.time_s == 7080.0]
    assert s["taxis_drawn"] == len(at) == 40
    assert s["occupancy_drawn"] == [int((at.aboard == k).sum()) for k in (0, 1, 2)]
    netcsv = pd.read_csv(runs[0] / "network.csv").set_index("time_s")
    assert s["occupancy_drawn"] == netcsv.loc[7080.0, ["taxis_empty", "taxis_one_aboard",
                                                       "taxis_two_aboard"]].tolist()
    assert s["curve_values"]["taxis_two_aboard"] == netcsv.loc[7080.0, "taxis_two_aboard"]
    hits = 0
    for row in at.itertuples():
        x, y = browser.execute_script("return viewer.toScreen(arguments[0], arguments[1])",
                                      round(row.x_m), round(row.y_m))
        hits += close(pixel(browser, x, y), OCC_RGB[row.aboard])
    assert hits >= 0.8 * len(at), hits  # a few hide under others
    # the canvas is drawn: network grey, markers in several colours
    drawn = browser.execute_script("""
        const c = document.getElementById('map'), g = c.getContext('2d');
        const d = g.getImageData(0, 0, c.width, c.height).data, seen = new Set();
        let ink = 0;
        for (let i = 0; i < d.length; i += 4) {
          if (d[i] < 250 || d[i + 1] < 250 || d[i + 2] < 250) {
            ink++; seen.add(d[i] + ',' + d[i + 1] + ',' + d[i + 2]);
          }
        }
        return [ink, seen.size];""")
    assert drawn[0] > 5000 and drawn[1] > 10, drawn
    # the chart cursors follow the slider
    late = state(browser)["cursor_x"]["taxis"]
    slider.send_keys(Keys.HOME)
    assert state(browser)["cursor_x"]["taxis"] < late - 300
    # a request with a detour: its planned and shortest routes are drawn
    R = data["runs"][0]["requests"]
    i = next(i for i, p in enumerate(R["planned"]) if p and set(p) - set(R["shortest"][i])
             and set(R["shortest"][i]) - set(p))
    Select(browser.find_element(By.ID, "request")).select_by_value(str(i))
    s = state(browser)
    assert s["selected"] == i and s["planned_edges"] == R["planned"][i]
    assert s["shortest_edges"] == R["shortest"][i]
    only_planned = set(R["planned"][i]) - set(R["shortest"][i])
    only_shortest = set(R["shortest"][i]) - set(R["planned"][i])

    def colour_along(edges, rgb):
        n = 0
        for e in edges:
            for f in np.linspace(0.2, 0.8, 7):
                x, y = browser.execute_script(
                    "const N = viewer.data.network, a = N.ef[arguments[0]], b = N.et[arguments[0]],"
                    " f = arguments[1];"
                    "return viewer.toScreen(N.jx[a] * (1 - f) + N.jx[b] * f,"
                    " N.jy[a] * (1 - f) + N.jy[b] * f);", e, float(f))
                n += close(pixel(browser, x, y), rgb, 20)
        return n
    assert colour_along(only_planned, PLANNED_RGB) >= 3
    assert colour_along(only_shortest, SHORTEST_RGB) >= 2
    assert R["id"][i] in browser.find_element(By.ID, "reqinfo").text
    browser.save_screenshot(str(tmp_path / "viewer.png"))
    assert (tmp_path / "viewer.png").stat().st_size > 20_000
    # a click on a pick-up marker selects its request
    browser.execute_script("viewer.setFrame(20); viewer.select(null)")
    t = state(browser)["time_s"]
    j = next(j for j in range(len(R["id"])) if R["t"][j] <= t and (R["match"][j] or 1e9) > t
             and (R["cancel"][j] or 1e9) > t)
    x, y = browser.execute_script("return viewer.toScreen(...viewer.edgeMid(arguments[0]))",
                                  R["o"][j])
    canvas = browser.find_element(By.ID, "map")
    w, h = canvas.size["width"], canvas.size["height"]
    ActionChains(browser).move_to_element_with_offset(canvas, int(x - w / 2), int(y - h / 2)) \
        .click().perform()
    k = state(browser)["selected"]
    assert k is not None
    assert R["o"][k] == R["o"][j] or R["d"][k] == R["o"][j]  # that marker's request
    # the second run
    Select(browser.find_element(By.ID, "run")).select_by_index(1)
    s = state(browser)
    assert s["run"] == 1 and s["taxis_drawn"] == 30 and s["selected"] is None


@pytest.mark.sumo
def test_viewer_of_a_real_run_in_chromium(browser, grid_run, tmp_path):
    run_dir, tables = grid_run
    html = build_view([run_dir], tmp_path / "view.html", tables)
    open_page(browser, html)
    netcsv = pd.read_csv(run_dir / "network.csv").set_index("time_s")
    times = page_data(html)["runs"][0]["positions"]["t"]
    for f in range(len(times)):
        browser.execute_script("viewer.setFrame(arguments[0])", f)
        s = state(browser)
        assert s["taxis_drawn"] == 4
        if times[f] in netcsv.index:
            assert s["occupancy_drawn"] == netcsv.loc[times[f], [
                "taxis_empty", "taxis_one_aboard", "taxis_two_aboard"]].tolist()
    R = page_data(html)["runs"][0]["requests"]
    i = next(i for i, p in enumerate(R["planned"]) if p)
    browser.execute_script("viewer.select(arguments[0])", i)
    assert state(browser)["planned_edges"] == R["planned"][i]
    browser.save_screenshot(str(tmp_path / "viewer-grid.png"))


def test_view_of_a_run_on_its_own_network(grid_run, grid_net, tmp_path):
    """No --network-dir: the page reads the network the run drove on (its scenario's net),
    draws SUMO's edge shapes, puts riders halfway along them and keeps SUMO's own clock."""
    import sumolib

    run_dir, _ = grid_run
    html = build_view([run_dir], tmp_path / "view.html")
    data = page_data(html)
    net = data["network"]
    sumo_net = sumolib.net.readNet(str(grid_net))
    assert len(net["shape"]) == len(net["ids"]) == len(sumo_net.getEdges())
    for k in (0, len(net["ids"]) // 2):
        shape = sumo_net.getEdge(net["ids"][k]).getShape()
        assert net["shape"][k] == pytest.approx([v for xy in shape for v in xy], abs=0.06)
        xy = np.array(shape)
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        half = seg.sum() / 2
        j = int(np.searchsorted(np.cumsum(seg), half))
        f = (half - (np.cumsum(seg)[j - 1] if j else 0)) / seg[j]
        mid = xy[j] + f * (xy[j + 1] - xy[j])
        assert (net["mx"][k], net["my"][k]) == pytest.approx(tuple(mid), abs=0.06)
    assert data["runs"][0]["start_hour"] is None  # synthetic demand: SUMO's clock from 0
    # the network file changed since the run: refused, with the reason
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["inputs"]["net"]
    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    changed = tmp_path / "changed.net.xml"
    changed.write_text(Path(grid_net).read_text() + "<!-- edited -->\n")
    sc = json.loads((copy / "summary.json").read_text())
    sc["scenario"]["net"] = str(changed)
    (copy / "summary.json").write_text(json.dumps(sc))
    from analysis.runs import RunError

    with pytest.raises(RunError, match="has changed since run .* not the run's network"):
        build_view([copy], tmp_path / "v2.html")
    assert main(["view", str(copy), "--out", str(tmp_path / "v2.html")]) == 2


#: the page's script on a stub DOM (Node, no browser): a canvas context that records the points
#: drawn with moveTo/lineTo, and every element the script reads
NODE_HARNESS = r"""
const fs = require("fs");
const [page] = process.argv.slice(2);
const text = fs.readFileSync(page, "utf8");
const data = text.slice(text.indexOf(">", text.indexOf('id="viewer-data"')) + 1,
                        text.indexOf("</script>", text.indexOf('id="viewer-data"')));
const scriptStart = text.indexOf("<script>", text.indexOf('id="viewer-data"')) + 8;
const script = text.slice(scriptStart, text.indexOf("</script>", scriptStart));
const lines = [];
function ctx() {
  return new Proxy({}, {get: (t, k) => k === "moveTo" || k === "lineTo"
    ? (x, y) => lines.push([x, y]) : k === "measureText" ? () => ({width: 10})
    : k in t ? t[k] : () => {}, set: (t, k, v) => { t[k] = v; return true; }});
}
function element(id) {
  return {id, textContent: id === "viewer-data" ? data : "", innerHTML: "", value: "", max: "0",
          length: 1, dataset: {chart: "taxis", title: id}, clientWidth: 800, clientHeight: 600,
          width: 0, height: 0, add() {}, addEventListener() {}, getContext: () => ctx(),
          getBoundingClientRect: () => ({left: 0, top: 0})};
}
const els = {};
global.document = {getElementById: (id) => (els[id] = els[id] || element(id)),
                   querySelectorAll: () => [], body: {dataset: {}}};
global.window = {devicePixelRatio: 1, addEventListener() {}};
global.Option = function (a, b) { this.text = a; this.value = b; };
eval(script);
const v = window.viewer;
v.setFrame(1);
console.log(JSON.stringify({clock: els.clock.textContent, taxis: v.state.taxis_drawn,
                            points: lines.length, first: lines.slice(0, 4),
                            mid: v.edgeMid(0),
                            shape0: v.data.network.shape ? v.toScreen(v.data.network.shape[0][0],
                                                                    v.data.network.shape[0][1]) : null,
                            junction0: v.toScreen(v.data.network.jx[v.data.network.ef[0]],
                                                  v.data.network.jy[v.data.network.ef[0]])}));
"""


@pytest.mark.skipif(shutil.which("node") is None, reason="no node to run the page's script")
def test_page_script_draws_shapes_and_the_run_clock_without_a_browser(grid_run, tmp_path):
    """The page's own script, run by Node on a stub DOM: it draws every point of SUMO's edge
    shapes (not two per edge), puts edge 0's riders at the shape's middle and shows SUMO's
    clock for a run whose requests carry no time of day."""
    run_dir, tables = grid_run
    html = build_view([run_dir], tmp_path / "view.html")
    harness = tmp_path / "harness.js"
    harness.write_text(NODE_HARNESS)
    out = json.loads(subprocess.run(["node", str(harness), str(html)], check=True,
                                    capture_output=True, text=True).stdout)
    net = page_data(html)["network"]
    shape_points = sum(len(s) // 2 for s in net["shape"])
    assert out["points"] >= shape_points
    # the network's first stroke starts where SUMO's shape of edge 0 starts (lanes beside the
    # junction centres), not at its junction
    assert out["first"][0] == pytest.approx(out["shape0"]) and \
        out["first"][0] != pytest.approx(out["junction0"])
    assert out["mid"] == [net["mx"][0], net["my"][0]]
    assert out["clock"].startswith("t = ") and "SUMO time" in out["clock"]
    assert out["taxis"] == 4
    # the same run on its tables (no shapes): straight edges, two points each
    flat = build_view([run_dir], tmp_path / "flat.html", tables)
    out = json.loads(subprocess.run(["node", str(harness), str(flat)], check=True,
                                    capture_output=True, text=True).stdout)
    assert "shape" not in page_data(flat)["network"]
    assert out["first"][0] == pytest.approx(out["junction0"])


def test_viewer_of_a_run_on_its_own_network_in_chromium(browser, grid_run, tmp_path):
    """The page of a run on a non-Shenzhen net, with no network tables given: it opens without
    an error, draws the taxis and shows SUMO's clock."""
    from selenium.webdriver.common.by import By

    run_dir, _ = grid_run
    html = build_view([run_dir], tmp_path / "own.html")
    open_page(browser, html)
    times = page_data(html)["runs"][0]["positions"]["t"]
    browser.execute_script("viewer.setFrame(arguments[0])", len(times) - 1)
    assert state(browser)["taxis_drawn"] == 4
    assert "SUMO time" in browser.find_element(By.ID, "clock").text
