"""Reliability checks: kill and resume, long soaks, outputs of an unfinished study (docs/RELIABILITY.md)."""
