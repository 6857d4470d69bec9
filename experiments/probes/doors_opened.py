"""Which doors does a configuration open, counted over seeds and runs? From run folders' R matrices alone.

    python -m experiments.probes.doors_opened docs/runs/compact-fc-base-drawn-heldout-0-5-3s ... [--level 0.5]

A door is *opened* by a seed when its success right after its own training, R[t][t], reaches ``--level``.
Printed per run (seeds that opened each task) and summed over the listed runs by door kind (the task's
handle and opening direction: pull bar, lever pull, lever push), so that two families of runs can be
compared kind by kind: e.g. the compact network's held-out rows against the dense ones'. Why: A mixes
discovery with memory; this count reads discovery alone.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from experiments.report import load_run


def door_kind(task: int) -> str:
    """``pull bar``, ``lever pull`` or ``lever push``: what opening the task's door takes."""
    from door_mjx import tasks as tasks_lib

    t = tasks_lib.TASKS[task]
    if t.handle == tasks_lib.PULL:
        return "pull bar"
    return "lever pull" if t.opening > 0 else "lever push"


def opened(run: dict, level: float = 0.5) -> dict[int, int]:
    """Per task of the run: how many of its seeds opened it (R[t][t] >= ``level``)."""
    return {t: sum(int(m[i][i] >= level) for m in run["accuracy_matrix"]) for i, t in enumerate(run["tasks"])}


def by_kind(runs: list[dict], level: float = 0.5) -> dict[str, tuple[int, int]]:
    """Per door kind, over every listed run and seed: ``(opened, attempted)`` seed-task pairs."""
    out: dict[str, list[int]] = {}
    for r in runs:
        for t, n in opened(r, level).items():
            cell = out.setdefault(door_kind(t), [0, 0])
            cell[0] += n
            cell[1] += len(r["seeds"])
    return {k: (v[0], v[1]) for k, v in out.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path, help="run folders holding results.json")
    p.add_argument("--level", type=float, default=0.5, help="R[t][t] at or above which a door counts as opened")
    args = p.parse_args(argv)
    if not 0.0 < args.level <= 1.0:
        p.error(f"--level must be in (0, 1], got {args.level}")
    runs = [load_run(folder) for folder in args.runs]
    for r in runs:
        counts = opened(r, args.level)
        print(f"{r['folder']} ({r['label']}, seeds {','.join(map(str, r['seeds']))}): "
              + ", ".join(f"task {t} {n}/{len(r['seeds'])}" for t, n in counts.items()))
    print(f"over the {len(runs)} runs, seed-task pairs opened (R[t][t] >= {args.level:g}):")
    for kind, (n, total) in by_kind(runs, args.level).items():
        print(f"  {kind}: {n} of {total} ({n / total:.0%})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
