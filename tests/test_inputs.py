"""A SUMO user's inputs: run ids hash what the input files contain, the ``[sumo]`` section
(route and additional files, SUMO options), and the analysis refusing runs whose inputs differ.

No SUMO run here (``sumo --save-template`` is read once for the option names)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from analysis.fakeruns import write_fake_run, write_fake_world
from analysis.runs import RunError, find_runs, require_runs
from analysis.table import build_table, comparability_notes
from cosim.experiments.compare import comparison_scenarios, flags, format_table
from cosim.scenario import ScenarioError, input_digests, load_scenario
from cosim.world import sumo_command

PERSONS = """<routes>
    <person id="p0" depart="10.00"><ride from="A" to="B" lines="taxi"/></person>
</routes>
"""


def _scenario_file(tmp_path: Path, persons: Path, extra: str = "") -> Path:
    net = tmp_path / "my.net.xml"
    if not net.exists():
        net.write_text("<net/>\n")
    path = tmp_path / "s.toml"
    path.write_text(f'name = "mine"\nnet = "{net}"\n[demand]\npersons_file = "{persons}"\n'
                    f"[background]\nvehicles_per_hour = 0.0\n{extra}")
    return path


def test_editing_the_person_file_changes_the_run_id(tmp_path):
    persons = tmp_path / "persons.rou.xml"
    persons.write_text(PERSONS)
    toml = _scenario_file(tmp_path, persons)
    before = load_scenario(toml).run_id()
    assert load_scenario(toml).run_id() == before  # stable
    persons.write_text(PERSONS.replace('depart="10.00"', 'depart="20.00"'))
    after = load_scenario(toml).run_id()
    assert after != before
    # the same contents under another name: the same run
    moved = tmp_path / "elsewhere" / "copy.rou.xml"
    moved.parent.mkdir()
    shutil.copy(persons, moved)
    assert load_scenario(_scenario_file(tmp_path, moved)).run_id() == after
    # and the network counts by its contents too
    (tmp_path / "my.net.xml").write_text("<net version='2'/>\n")
    assert load_scenario(_scenario_file(tmp_path, moved)).run_id() != after


def test_default_ids_and_outputs_stay_as_they_were():
    """No input file named: the id depends on the scenario alone (model version 7's calibrated
    default, 1,500 veh/h of background), and no [sumo] section enters scenario.toml or
    summary.json; the uncalibrated world is a run of its own (background.calibrated=false in
    its id), apart from the version-6 runs the sweep redoes."""
    s = load_scenario(None)
    assert s.run_id() == "shenzhen-proposed-s1-3e9a2bbf35"
    assert load_scenario(None, ["policy=shortest"]).run_id() == "shenzhen-shortest-s1-1653445a2f"
    old = ["background.calibrated=false", "background.vehicles_per_hour=10000"]
    assert load_scenario(None, old).run_id() == "shenzhen-proposed-s1-ec6786103d"
    assert input_digests(s) == {}
    from cosim.scenario import scenario_to_dict, scenario_to_toml

    assert "sumo" not in scenario_to_dict(s) and "[sumo]" not in scenario_to_toml(s)


def test_route_and_additional_files_enter_the_id_and_the_command(tmp_path):
    persons = tmp_path / "persons.rou.xml"
    persons.write_text(PERSONS)
    routes = tmp_path / "bg.rou.xml"
    routes.write_text('<routes><flow id="f" from="A" to="B" begin="0" end="60" number="3"/>'
                      "</routes>\n")
    extra = f'[sumo]\nroute_files = ["{routes}"]\nextra_args = ["--time-to-teleport", "-1"]\n'
    s = load_scenario(_scenario_file(tmp_path, persons, extra))
    first = s.run_id()
    assert input_digests(s)["sumo.route_files"][0] == input_digests(s)["sumo.route_files"][0]
    routes.write_text(routes.read_text().replace('number="3"', 'number="4"'))
    assert load_scenario(_scenario_file(tmp_path, persons, extra)).run_id() != first
    cmd = sumo_command(Path("n.net.xml"), [Path("taxi.add.xml")], [Path("req.rou.xml")], 1, 1.0,
                       "stop", ["--route-files", str(routes), "--additional-files", "stands.xml",
                                *s.sumo.extra_args])
    assert cmd[cmd.index("--route-files") + 1] == f"req.rou.xml,{routes}"
    assert cmd[cmd.index("--additional-files") + 1] == "taxi.add.xml,stands.xml"
    assert cmd.count("--time-to-teleport") == 1  # SUMO refuses an option given twice
    assert cmd[cmd.index("--time-to-teleport") + 1] == "-1"


@pytest.mark.parametrize("args, words", [
    (["--seed", "3"], "--seed"),
    (["-a", "x.add.xml"], "--additional-files"),
    (["--device.taxi.dispatch-algorithm", "greedy"], "--device.taxi.dispatch-algorithm"),
    (["--no-such-option", "1"], "no option '--no-such-option'"),
    (["--lateral-resolution", "0.8", "--lateral-resolution", "0.4"], "given twice"),
])
def test_extra_args_refused_with_a_line_naming_them(tmp_path, args, words):
    persons = tmp_path / "persons.rou.xml"
    persons.write_text(PERSONS)
    extra = "[sumo]\nextra_args = " + json.dumps(args) + "\n"
    with pytest.raises(ScenarioError, match="sumo.extra_args") as exc:
        load_scenario(_scenario_file(tmp_path, persons, extra))
    assert words in str(exc.value)


def test_unreadable_route_file_is_one_error(tmp_path):
    persons = tmp_path / "persons.rou.xml"
    persons.write_text(PERSONS)
    bad = tmp_path / "bad.rou.xml"
    bad.write_text("<routes><vehicle id='v'></routes>\n")
    taken = tmp_path / "taken.rou.xml"
    taken.write_text('<routes><vType id="taxi"/></routes>\n')
    for path, why in ((bad, "not well-formed"), (tmp_path / "none.rou.xml", "not found"),
                      (taken, "defines a vType 'taxi'")):
        extra = f'[sumo]\nroute_files = ["{path}"]\n'
        with pytest.raises(ScenarioError, match=rf"sumo.route_files\[0\].*{why}"):
            load_scenario(_scenario_file(tmp_path, persons, extra))


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return write_fake_world(tmp_path_factory.mktemp("world"))


def _user_run(root: Path, world, policy: str, seed: int, digest: str | None) -> Path:
    run = write_fake_run(root, world, policy, seed, net="/data/my.net.xml",
                         demand__persons_file="/data/persons.rou.xml", duration_s=10800.0)
    summary = json.loads((run / "summary.json").read_text())
    if digest is not None:
        summary["inputs"] = {"net": "ab" * 32, "demand.persons_file": digest}
    (run / "summary.json").write_text(json.dumps(summary))
    return run


def test_table_refuses_runs_of_one_file_with_other_contents(tmp_path, world):
    a = _user_run(tmp_path, world, "proposed", 1, "11" * 32)
    _user_run(tmp_path, world, "proposed", 2, "11" * 32)
    rows = build_table(require_runs(find_runs([tmp_path])))
    assert len(rows) == 1 and rows[0].seeds == (1, 2)
    assert rows[0].paper is None  # not the paper's scenario: no paper numbers beside it
    b = _user_run(tmp_path, world, "shortest", 1, "22" * 32)
    with pytest.raises(RunError, match="demand.persons_file") as exc:
        build_table(require_runs(find_runs([tmp_path])))
    assert a.name in str(exc.value) and b.name in str(exc.value)
    assert "1111111111" in str(exc.value) and "2222222222" in str(exc.value)
    # a run made before the digests were recorded cannot be told apart: refused too
    shutil.rmtree(b)
    _user_run(tmp_path, world, "shortest", 2, None)
    with pytest.raises(RunError, match="predates input digests"):
        build_table(require_runs(find_runs([tmp_path])))
    from analysis.__main__ import main

    assert main(["table", str(tmp_path)]) == 2


def test_paper_numbers_and_flags(tmp_path, world):
    write_fake_run(tmp_path / "paper", world, "proposed", 1, duration_s=10800.0)
    short = write_fake_run(tmp_path / "short", world, "proposed", 1, duration_s=900.0)
    summary = json.loads((short / "summary.json").read_text())
    summary["status_counts"]["riding_at_end"] = summary["requests"] // 3
    (short / "summary.json").write_text(json.dumps(summary))
    paper = require_runs(find_runs([tmp_path / "paper"]))
    assert build_table(paper)[0].paper is not None
    assert not any("SHORT RUN" in n or "ABOARD" in n for n in comparability_notes(paper))
    runs = require_runs(find_runs([tmp_path / "short"]))
    notes = comparability_notes(runs)
    assert any(n.startswith("SHORT RUN: 1 of 1 run(s) simulate 0.25 h") for n in notes)
    assert any(n.startswith("RIDERS ABOARD AT THE END") and short.name in n for n in notes)


def test_compare_shows_the_paper_only_for_its_scenario(tmp_path):
    persons = tmp_path / "persons.rou.xml"
    persons.write_text(PERSONS)
    rows = {"proposed": {"answer_rate_pct": 30.0, "requests": 100,
                         "status_counts": {"riding_at_end": 20}}}
    assert "paper" in format_table(rows)
    assert "paper" not in format_table(rows, show_paper=False)
    mine = load_scenario(_scenario_file(tmp_path, persons), ["duration_s=900"])
    lines = flags(mine, rows)
    assert any("another scenario than the paper's" in ln for ln in lines)
    assert any(ln.startswith("SHORT RUN: 0.25 h") for ln in lines)
    assert any(ln.startswith("RIDERS ABOARD AT THE END: proposed: 20 of 100") for ln in lines)
    assert flags(load_scenario(None), {}) == []
    # the four runs of a user's comparison hash the same file contents
    ids = {s.run_id() for s in comparison_scenarios(mine).values()}
    assert len(ids) == 4


def test_runs_with_and_without_user_files_are_never_one_group(tmp_path, world):
    """A run with the user's route file and one without (whose summary has no [sumo] section
    at all) are two rows, told apart by the route file (named with its digest)."""
    plain = write_fake_run(tmp_path, world, "shortest", 1, duration_s=10800.0)
    withbg = write_fake_run(tmp_path, world, "shortest", 2, duration_s=10800.0,
                            sumo={"route_files": ["/data/bg.rou.xml"], "additional_files": [],
                                  "extra_args": [], "dispatch_params": "", "taxi_params": []})
    summary = json.loads((withbg / "summary.json").read_text())
    summary["inputs"] = {"sumo.route_files": ["ab" * 32]}
    (withbg / "summary.json").write_text(json.dumps(summary))
    assert "sumo" not in json.loads((plain / "summary.json").read_text())["scenario"]
    rows = build_table(require_runs(find_runs([tmp_path])))
    assert sorted((r.seeds, r.variant) for r in rows) == [
        ((1,), "sumo.route_files="), ((2,), "sumo.route_files=/data/bg.rou.xml #abababab")]
    assert all(r.paper is None for r in rows if r.seeds == (2,))
