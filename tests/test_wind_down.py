"""The uncensored answer rate (demand.wind_down_s) and the paper's literal matching reading as
settings, on real paper-world runs."""

from __future__ import annotations

import csv
import json

import pytest

from cosim.run import run
from cosim.scenario import ScenarioError, load_scenario


def rows(run_dir):
    with open(run_dir / "requests.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_a_wind_down_delivers_every_accepted_rider_and_issues_no_request(tmp_path):
    base = ["world=paper", "duration_s=1800", "demand.requests_per_hour=[800]"]
    cut = run(load_scenario(None, base), tmp_path)
    wind = run(load_scenario(None, [*base, "demand.wind_down_s=3600"]), tmp_path)
    assert cut.status == wind.status == "complete"
    assert cut.run_dir != wind.run_dir  # the setting is part of the run id
    a, b = json.loads((cut.run_dir / "summary.json").read_text()), \
        json.loads((wind.run_dir / "summary.json").read_text())
    # the same requests, none issued after the window; every accepted one delivered
    assert sorted(r["request_id"] for r in rows(cut.run_dir)) == \
        sorted(r["request_id"] for r in rows(wind.run_dir))
    assert a["requests"] == b["requests"] > 0
    assert max(float(r["request_time_s"]) for r in rows(wind.run_dir)) < 1800
    statuses = {r["status"] for r in rows(wind.run_dir)}
    assert statuses <= {"completed", "cancelled", "zero_length"}
    assert b["simulated_s"] > 1800
    # the paper's answer rate is the same run up to the window; served_pct counts the rest
    assert b["answer_rate_pct"] == pytest.approx(a["answer_rate_pct"])
    assert a["served_pct"] == pytest.approx(a["answer_rate_pct"])  # no wind-down: one figure
    assert a["riding_at_end"] == a["status_counts"]["riding_at_end"] > 0
    assert b["riding_at_end"] == a["riding_at_end"]  # aboard when the window closed
    assert b["served_pct"] == pytest.approx(100.0 * b["completed"] / b["requests"])
    assert b["served_pct"] > b["answer_rate_pct"]
    assert b["completed"] - b["completed_in_window"] >= b["riding_at_end"]


@pytest.mark.parametrize("field, value, message", [
    ("demand.wind_down_s", "-1", "demand.wind_down_s = -1.0: expected a time in [0, 86400] s"),
    ("demand.wind_down_s", "nan", "demand.wind_down_s = nan: expected a finite number"),
    ("matching.partial_search", "closest", "matching.partial_search = 'closest': expected one "
                                           "of nearest-feasible, nearest"),
    ("matching.partial_radius", "2km", "matching.partial_radius = '2km': expected one of none, "
                                       "d_m"),
])
def test_bad_readings_and_wind_downs_are_refused(field, value, message):
    with pytest.raises(ScenarioError, match=message.replace("[", r"\[").replace("]", r"\]")
                       .replace("(", r"\(").replace(")", r"\)")):
        load_scenario(None, [f"{field}={value}"])


def test_the_literal_reading_is_a_setting_that_names_its_runs():
    ours = load_scenario(None, ["world=paper"])
    literal = load_scenario(None, ["world=paper", "matching.partial_search=nearest",
                                   "matching.partial_radius=d_m"])
    assert ours.run_id() != literal.run_id()
    # noshare never reaches the partial stage: the reading does not name its runs
    assert load_scenario(None, ["policy=noshare", "matching.partial_search=nearest"]).run_id() \
        == load_scenario(None, ["policy=noshare"]).run_id()
