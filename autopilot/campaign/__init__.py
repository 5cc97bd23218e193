"""Campaigns: sweeps and Monte Carlo draws of runs, flown in parallel.

- `autopilot.campaign.spec`: the campaign file, validated, and its expanded runs;
- `autopilot.campaign.worker`: what a worker process does with one run;
- `autopilot.campaign.summary`: the summary (per-point statistics) and its plots;
- `autopilot.campaign.executor`: the pool (local processes or a Dask cluster), results.csv
  as an append-only journal, resume and retry.

The command line of `autopilot campaign` is in `autopilot.cli`.
"""
