"""Where a study's wall time goes: seconds per phase of the study loop, and the compile seconds inside each.

The study loop (:mod:`hnppo_jax.study`) wraps each stage in :meth:`StudyClock.phase`. Every phase ends at a
point where the host already waits for the device (a value read back, or ``block_until_ready`` on what the
phase dispatched), so the device work a phase starts is counted in that phase and not in the next. JAX
reports the time it spends tracing, lowering and compiling through ``jax.monitoring``; while a clock
:meth:`~StudyClock.listening`, those durations are added to the phase that was open, so a phase's time
splits into its compiles and the rest. Nothing here changes a number the study computes.
"""

from __future__ import annotations

import contextlib
import os
import platform
import time

# The jax.monitoring events whose durations make up a jit's compile (trace, lower to MLIR, XLA compile).
COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
                  "/jax/core/compile/backend_compile_duration")


def machine_info() -> dict:
    """What a study ran on: the CPU model and vector extensions, core count and the numerical libraries'
    versions. XLA's CPU code depends on the instruction set, so the same seed and config reproduce a run's
    numbers on a machine of the same kind, not on every machine (docs/DECISIONS.md, H16)."""
    import importlib.metadata as md

    cpu, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name":
                    cpu = value.strip()
                elif key.strip() == "flags":
                    flags = set(value.split())
                    break
    except OSError:
        pass
    versions = {}
    for name in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy"):
        try:
            versions[name] = md.version(name)
        except md.PackageNotFoundError:
            versions[name] = None
    return {"cpu": cpu, "vector_extensions": sorted(f for f in flags if f.startswith(("avx", "amx", "fma"))),
            "cores": os.cpu_count(), "versions": versions}


class StudyClock:
    """Wall seconds per named phase (``seconds``) and the compile seconds counted inside each
    (``compile_seconds``), from the clock's creation (``total()``)."""

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self.compile_seconds: dict[str, float] = {}
        self._open: list[str] = []
        self._starts: dict[str, float] = {}
        self._t0 = time.perf_counter()

    @contextlib.contextmanager
    def phase(self, name: str):
        """Time the block as phase ``name`` (a phase inside another is counted in the inner one only)."""
        if self._open:
            self._stop(self._open[-1])
        self._open.append(name)
        self._starts[name] = time.perf_counter()
        try:
            yield
        finally:
            self._stop(name)
            self._open.pop()
            if self._open:
                self._starts[self._open[-1]] = time.perf_counter()

    def _stop(self, name: str) -> None:
        self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - self._starts[name]

    def _on_event(self, event: str, duration: float, **_) -> None:
        if event in COMPILE_EVENTS:
            name = self._open[-1] if self._open else "other"
            self.compile_seconds[name] = self.compile_seconds.get(name, 0.0) + float(duration)

    @contextlib.contextmanager
    def listening(self):
        """Count JAX's compile durations while the block runs (the listener is removed after it)."""
        import jax.monitoring

        jax.monitoring.register_event_duration_secs_listener(self._on_event)
        try:
            yield self
        finally:
            jax.monitoring.unregister_event_duration_listener(self._on_event)

    def total(self) -> float:
        return time.perf_counter() - self._t0

    def split(self) -> dict:
        """The record: total seconds, per phase its seconds, compile seconds and share of the total, and
        ``other`` (the time in no phase: the loop's own host work between them)."""
        total = self.total()
        phases = {name: {"s": round(s, 3), "compile_s": round(self.compile_seconds.get(name, 0.0), 3),
                         "share": round(s / total, 4) if total > 0 else 0.0}
                  for name, s in sorted(self.seconds.items(), key=lambda kv: -kv[1])}
        rest = total - sum(self.seconds.values())
        phases["other"] = {"s": round(rest, 3), "compile_s": round(self.compile_seconds.get("other", 0.0), 3),
                           "share": round(rest / total, 4) if total > 0 else 0.0}
        return {"total_s": round(total, 3), "compile_s": round(sum(self.compile_seconds.values()), 3),
                "phases": phases}


def format_split(split: dict) -> str:
    """One line: each phase's seconds, its share, and its compile seconds where there were any."""
    parts = []
    for name, p in split["phases"].items():
        extra = f", compile {p['compile_s']:.0f} s" if p["compile_s"] >= 0.5 else ""
        parts.append(f"{name} {p['s']:.0f} s ({100 * p['share']:.0f}%{extra})")
    return f"{split['total_s']:.0f} s: " + "; ".join(parts)
