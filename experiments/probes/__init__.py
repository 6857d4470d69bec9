"""Research probes: one question each, answered from a study's checkpoints or curves (docs/LOG.md)."""
