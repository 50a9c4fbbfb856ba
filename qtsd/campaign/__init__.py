"""Robustness campaigns: many dry runs over plant and tuning variations, on Dask (`qtsd campaign`).

spec.py     the spec file: base scenario and configuration, [grid], [random], what each key sets
runs.py     each run: its parameters and seed, its documents checked before anything runs, its TOML files
worker.py   what a Dask worker does with a task's runs: each dry run and its results row (reachability, gain sign)
engine.py   the Dask client: LocalCluster or a scheduler, tasks of up to 8 runs, bounded in flight, resume, progress
results.py  results.jsonl as runs finish, then results.parquet and results.csv
summary.py  summary.md and its figures: worst and typical cases, metric against parameters, heat map
"""
