"""Campaigns: thousands of seeded runs from one spec, on this machine or a Ray cluster (docs/campaigns.md).

spec (the TOML) -> expand (the runs, each an effective config and its id) -> task (one run: a pure function
of its config, its row back) on an executor (Ray, or a local process pool) -> table (rows.jsonl,
results.parquet) -> report (report.md and figures). `runner` strings them together for `hil campaign`.
"""
