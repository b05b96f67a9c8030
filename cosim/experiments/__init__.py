"""Experiments on top of the simulation core: sweeps (and the child process each run of a sweep
runs in), the four-run comparison, benchmarks, the speed calibration and the tuning screen."""
