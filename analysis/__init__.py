"""Tables, figures and the HTML report from co-simulation run outputs.

This package reads only the files a run writes (``runs/<run_id>/``) and the network's plain
tables (``build/shenzhen/*.csv``); it never imports SUMO, libsumo or sumolib, and of
:mod:`cosim` only the plain run-file schema :mod:`cosim.schema`. (One exception: the headroom
of a run that drove on a network of its own, its ``network.net.xml`` or a scenario ``net``
file, reads that file through :mod:`sumo_net.network`, which uses sumolib.)

- :mod:`analysis.runs` — loading and validating run directories.
- :mod:`analysis.table` — the paper's Table I with 95 % confidence intervals over seeds.
- :mod:`analysis.network` — network tables, shortest routes, the demand attraction λ_Att.
- :mod:`analysis.figures` — the figures (PNG and SVG).
- :mod:`analysis.mfdcompare` — ``measured`` vs ``mfd`` travel-time modes.
- :mod:`analysis.detours` — riders' detours, planned routes against the shortest.
- :mod:`analysis.headroom` — the clairvoyant bound of what partially occupied taxis could add.
- :mod:`analysis.mfd` — the MFD fit (``python -m cosim fit-mfd``).
- :mod:`analysis.edge_speeds` — SUMO vs observed speeds per simplified edge (also the calibration's).
- :mod:`analysis.sweep_report` — a sweep's groups, fleet curve and tuning grid with CIs.
- :mod:`analysis.report` — the offline HTML report (``make report``).
- :mod:`analysis.fakeruns` — small synthetic run directories for tests and notebooks.

Command line: ``python -m analysis --help``.
"""
