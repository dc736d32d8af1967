"""Orchestration: one formation run from a scenario (processes, hosts, the run's report)."""
