"""Issue 33, second round: what Reach's own objective says of its plans, per run.

    python docs/studies/beyond/round2_plans.py runs/beyond2_tune > docs/studies/beyond/round2_plans.csv

For every complete run of a study whose policy plans (plans.csv with J and J_shortest): the
first plans at a pick-up (kind ``pickup``), the share that left the shortest route
(``detour_pct``: length > shortest + 0.1 m), the mean and p95 of planned / shortest length
over those detours, the mean J (the objective's chance of a second pickup, 1 − e^−V) of the
chosen and of the shortest route, their summed difference over the run (``extra_pickups``: the
second pickups the objective expects its detours to add in the whole run; in answer-rate points
of the run's requests: ``extra_pickups_points``), the share of those
first riders who did share the car in the run (``pooled_pct``, requests.csv ``shared``), and
the planner CPU per plan (plans.csv ``plan_cpu_ms``, p50 and p95, every plan).
"""

import json
import sys
from pathlib import Path

import pandas as pd

from analysis.runs import policy_label


def row(run: Path) -> dict | None:
    summary = json.loads((run / "summary.json").read_text())
    plans = pd.read_csv(run / "plans.csv")
    if summary.get("status") != "complete" or plans.J.isna().all():
        return None
    scen = (run / "scenario.toml").read_text()
    fleet = summary.get("fleet")
    ride = next((line.split("=")[1].strip() for line in scen.splitlines()
                 if line.startswith("min_ride_m")), "0")
    first = plans[plans.kind == "pickup"]
    detour = first[first.length_m > first.shortest_length_m + 0.1]
    ratio = detour.length_m / detour.shortest_length_m
    req = pd.read_csv(run / "requests.csv").set_index("request_id")
    pooled = req.loc[first.request_id, "shared"].astype(bool)
    return {"run": run.name, "policy": policy_label(summary.get("policy") or ""), "seed": summary.get("seed"),
            "fleet": fleet, "min_ride_m": ride, "pickup_plans": len(first),
            "detour_pct": round(100 * len(detour) / max(len(first), 1), 2),
            "detour_ratio_mean": round(float(ratio.mean()), 4) if len(detour) else 1.0,
            "detour_ratio_p95": round(float(ratio.quantile(0.95)), 4) if len(detour) else 1.0,
            "J_mean": round(float(first.J.mean()), 5),
            "J_shortest_mean": round(float(first.J_shortest.mean()), 5),
            "extra_pickups": round(float((first.J - first.J_shortest).sum()), 3),
            "pooled_pct": round(100 * float(pooled.mean()), 2),
            "plan_cpu_ms_p50": round(float(plans.plan_cpu_ms.quantile(0.5)), 2),
            "plan_cpu_ms_p95": round(float(plans.plan_cpu_ms.quantile(0.95)), 2),
            "requests": summary.get("requests"),
            "extra_pickups_points": round(100 * float((first.J - first.J_shortest).sum())
                                          / max(summary.get("requests") or 1, 1), 3),
            "answer_rate_pct": summary.get("answer_rate_pct"),
            "served_pct": summary.get("served_pct")}


def main(folders: list[str]) -> None:
    rows = [r for f in folders for run in sorted(Path(f).iterdir())
            if (run / "plans.csv").is_file() and (run / "summary.json").is_file()
            for r in [row(run)] if r is not None]
    pd.DataFrame(rows).to_csv(sys.stdout, index=False)


if __name__ == "__main__":
    main(sys.argv[1:])
