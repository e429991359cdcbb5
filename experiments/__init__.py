"""cfjax experiments: sweeps, seeds, paper tables and benchmarks.

Run them from the repository root as modules, e.g. ``python -m experiments.seeds --help``.
"""
