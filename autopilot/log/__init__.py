"""The run log: one closed-loop run as an MCAP file.

- `autopilot.log.writer`: the topics' schemas, and `RunLogWriter`, which writes a run a chunk
  at a time, crash-safe;
- `autopilot.log.scan`: the strict record scan that recovers what a damaged file still holds;
- `autopilot.log.reader`: `read_run_log`, a whole, cut-short or damaged log back as columns.

`autopilot.replay` (metrics, re-simulation, CSV, plots) sits on top of it.
"""
