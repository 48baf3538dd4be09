"""Benchmarks: each module prints a table and writes JSON; `python -m bench` runs them all.

    python -m bench [--out FILE.json] [--only scoring planner ...]   # every benchmark, one JSON
    python -m bench.bench_planner --batches 1 64                      # one benchmark

Results, with machine, date and commit, are recorded in bench/RESULTS.md.
"""
