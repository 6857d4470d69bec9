"""The study clock (hnppo_jax.timing): seconds per phase, compile seconds in the phase that compiled, and
the rest as ``other``."""

import time

import jax
import jax.numpy as jnp
import pytest

from hnppo_jax.timing import StudyClock, format_split


def test_the_clock_splits_wall_time_by_phase_and_counts_compiles_where_they_happen():
    clock = StudyClock()
    x = jnp.arange(7.0)
    with clock.listening():
        with clock.phase("compile here"):
            jax.jit(lambda v: jnp.sin(v) * 3.0 + 1.0)(x).block_until_ready()  # a new function: it compiles
        with clock.phase("outer"):
            time.sleep(0.05)
            with clock.phase("inner"):  # counted in the inner phase only
                time.sleep(0.1)
        time.sleep(0.02)  # in no phase: other
    jax.jit(lambda v: jnp.cos(v) - 2.0)(x).block_until_ready()  # after listening: not counted
    split = clock.split()
    phases = split["phases"]
    assert phases["compile here"]["compile_s"] > 0
    assert phases["inner"]["s"] == pytest.approx(0.1, abs=0.05) and phases["outer"]["s"] == pytest.approx(0.05, abs=0.04)
    assert phases["outer"]["compile_s"] == phases["inner"]["compile_s"] == 0.0
    assert phases["other"]["s"] >= 0.015
    assert sum(p["s"] for p in phases.values()) == pytest.approx(split["total_s"], abs=0.005)
    assert split["compile_s"] == pytest.approx(phases["compile here"]["compile_s"], abs=1e-3)
    before = split["compile_s"]
    assert clock.split()["compile_s"] == before  # the listener is gone
    line = format_split(split)
    assert line.startswith(f"{split['total_s']:.0f} s: ") and "inner" in line and "other" in line
