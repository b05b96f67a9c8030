"""The notebooks in analysis/notebooks execute (nbclient) on a hand-written set of runs.

The kernel is ``python3`` from this virtual environment: JUPYTER_DATA_DIR points at an empty
folder so no user-level kernelspec can shadow the venv's, whose ``python`` argv jupyter_client
replaces with ``sys.executable``; each notebook prints the interpreter it runs on and the test
checks it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

from analysis.fakeruns import write_fake_comparison, write_fake_world

NOTEBOOKS = Path(__file__).resolve().parent.parent / "analysis" / "notebooks"


@pytest.fixture(scope="module")
def fake_runs(tmp_path_factory):
    """The paper's four runs for two seeds (runs/) and for one seed (runs1/, figures)."""
    root = tmp_path_factory.mktemp("nb")
    world = write_fake_world(root / "world")
    write_fake_comparison(root / "runs", world, seeds=(1, 2))
    write_fake_comparison(root / "runs1", world, seeds=(1,))
    return root, world


def _execute(name: str, monkeypatch, env: dict[str, str], tmp_path: Path):
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    monkeypatch.setenv("JUPYTER_DATA_DIR", str(tmp_path / "jupyter-data"))
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    NotebookClient(nb, kernel_name="python3", timeout=120,
                   resources={"metadata": {"path": str(NOTEBOOKS)}}).execute()
    streams = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                      for o in c.outputs if o.output_type == "stream")
    assert f"python: {sys.executable}" in streams, streams[:500]
    return nb, streams


def test_table_notebook(fake_runs, monkeypatch, tmp_path):
    root, _ = fake_runs
    nb, streams = _execute("table.ipynb", monkeypatch, {"RUNS_DIR": str(root / "runs")}, tmp_path)
    assert "the notebook and analysis.table agree on 4 rows" in streams
    html = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
            if o.output_type == "execute_result" and "text/html" in o.get("data", {})]
    assert any("noshare +20%" in o["data"]["text/html"] for o in html)


def test_figures_notebook(fake_runs, monkeypatch, tmp_path):
    root, world = fake_runs
    out = tmp_path / "figures"
    nb, streams = _execute("figures.ipynb", monkeypatch, {
        "RUNS_DIR": str(root / "runs1"), "FIGURES_DIR": str(out),
        "NETWORK_DIR": str(world.network_dir), "DEMAND_DIR": str(world.demand_dir),
        "OBSERVED_CSV": str(world.observed_csv)}, tmp_path)
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
              if "image/png" in o.get("data", {})]
    assert len(images) >= 3 + 6  # three step-by-step plots, then every figure file
    for name in ("route_map", "occupancy", "mfd", "edge_speeds", "answer_rate_vs_fleet",
                 "plan_times"):
        assert (out / f"{name}.png").is_file() and (out / f"{name}.svg").is_file()
    assert "not drawn" not in streams and "Pearson r" in streams
