"""Argument types shared by the experiments' parsers (a bad value is a parser error, before any work)."""

from __future__ import annotations

import argparse


def int_at_least(name: str, low: int):
    """An argparse ``type`` accepting integers >= ``low``; ``name`` is the flag, for the message."""
    def parse(s):
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {s!r}") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"{name} must be {'positive' if low == 1 else f'>= {low}'}, got {v}")
        return v
    return parse
