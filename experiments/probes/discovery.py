"""When does a seed find a door? Discovery times and the per-window hazard, from run folders' curves.

    python -m experiments.probes.discovery docs/runs/hnppo-0-5-3s docs/runs/archive/hnppo-gated01-0-5-3s ... [--tasks 2-5]
        [--level 0.5] [--window 6] [--check-at F [--check-below P]] [--out FILE]

An *attempt* is one seed's training on one task from one start: the whole task, or, in a study with stall
restarts (``results.json["restarts"]``), the chunks between two restarts. An attempt is *found* at the first
chunk (counted from the attempt's own start) whose held-out success reaches ``--level``; one found at its
first chunk is counted as a *transfer* (the start already opened the door) and left out of the hazard. The
hazard of a window of ``--window`` chunks is the fraction of the attempts not found before it, and long
enough to reach it, that are found inside it. Why: the stall restart (the protocol's ``restart_every``) pays
only if an attempt that has not found the door by mid-task finds it less often afterwards than a new
attempt does in its first chunks.

``--check-at F`` asks what an earlier stall check would have done: a ``window-best`` check after chunk F of
each attempt (restart where every chunk 1..F of its training success is below ``--check-below``, default
0.01), counted over the attempts that outlast F and did not transfer: how many that went on to find the
door it would have cut off, and how many that never did it would have restarted (and the chunks that
saves). Why: the cpu preset's first check comes after chunk 6, and a push door whose first attempt stalls
spends those 6 chunks before the reset.

The second table splits the attempts by their index in the task (0: the task's own start; 1, 2: the first
and second restart; 3+: later ones), because the protocol begins each index at another start (adaptive:
restart 1 at the previous network with its output reset, later ones at earlier networks). Restarts run only
where the attempts before them failed, so a lower rate at a restart mixes its start with the harder
seed-task pairs that reach it. The third splits them by the start itself (the run's recorded protocol
says which start and network each restart began with), since the same index means another start under
another protocol.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from experiments.report import load_run
from experiments.run_cl import parse_tasks


def attempts(results: dict, tasks: tuple[int, ...], level: float = 0.5) -> list[dict]:
    """Every attempt of every seed on the listed tasks: ``{"seed", "task", "position", "attempt", "began_at",
    "chunks", "found"}``, ``attempt`` its index in the task, ``began_at`` the task's chunk it began after, and
    ``found`` the 1-based chunk of the attempt where success first reached ``level`` (None: never)."""
    out = []
    restarts = results.get("restarts") or [[[] for _ in results["seeds"]] for _ in results["curves"]]
    for pos, curve in enumerate(results["curves"]):
        if curve["task"] not in tasks:
            continue
        for s, seed in enumerate(results["seeds"]):
            success = curve["success"][s]
            train = curve["train_success"][s] if "train_success" in curve else [None] * len(success)
            cuts = [0] + list(restarts[pos][s]) + [len(success)]
            for a, (lo, hi) in enumerate(zip(cuts[:-1], cuts[1:])):
                hits = [i + 1 for i, v in enumerate(success[lo:hi]) if v >= level]
                out.append({"seed": seed, "task": curve["task"], "position": pos, "attempt": a, "began_at": lo,
                            "chunks": hi - lo, "found": hits[0] if hits else None,
                            "train_success": list(train[lo:hi])})
    return out


def hazard(items: list[dict], window: int) -> list[dict]:
    """Per window of chunks (after the transfers): attempts at risk, found in it, and their ratio."""
    trials = [a for a in items if a["found"] != 1]
    longest = max((a["chunks"] for a in trials), default=0)
    rows = []
    for lo in range(1, longest + 1, window):
        hi = lo + window - 1
        at_risk = [a for a in trials if a["chunks"] >= hi and (a["found"] is None or a["found"] >= lo)]
        found = [a for a in at_risk if a["found"] is not None and a["found"] <= hi]
        if not at_risk:
            continue
        rows.append({"chunks": f"{lo}-{hi}", "at_risk": len(at_risk), "found": len(found),
                     "hazard": len(found) / len(at_risk)})
    return rows


def _counts(group: list[dict]) -> dict:
    transfers = sum(a["found"] == 1 for a in group)
    later = sum(a["found"] not in (None, 1) for a in group)
    return {"attempts": len(group), "transfers": transfers, "found_later": later,
            "never": len(group) - transfers - later, "found_fraction": (transfers + later) / len(group)}


def by_attempt(items: list[dict]) -> list[dict]:
    """Per attempt index (0, 1, 2, then "3+" together): attempts, transfers, found later, never, and the
    fraction found (transfers included)."""
    rows = []
    for index in (0, 1, 2, "3+"):
        group = [a for a in items if (a["attempt"] >= 3 if index == "3+" else a["attempt"] == index)]
        if group:
            rows.append({"attempt": index, **_counts(group)})
    return rows


def start_label(config, tasks, position: int, began_at: int) -> str:
    """What an attempt began with under ``config`` (a TrainConfig): the task's own start (``began_at`` 0) or
    the stall restart's (the protocol's ``restart_plan`` for the restart after chunk ``began_at``), and the
    network it read where that is not the previous task's."""
    protocol = config.protocol.for_method(config.method)
    if began_at == 0:
        return f"task start: {config.task_start}"
    start, slot = protocol.restart_plan(config.task_start, position, protocol.restart_attempt(began_at),
                                         tasks[position])
    return f"restart: {start}" + ("" if slot is None else f" from task {tasks[slot]}'s network")


def by_start(items: list[dict]) -> list[dict]:
    """Per start label (:func:`start_label`, in the items' ``"start"``), first attempts first: the counts of
    :func:`by_attempt`."""
    labels = sorted({a["start"] for a in items}, key=lambda x: (not x.startswith("task start"), x))
    return [{"start": label, **_counts([a for a in items if a["start"] == label])} for label in labels]


def early_check(items: list[dict], at: int, below: float) -> dict:
    """What a ``window-best`` stall check after chunk ``at`` of every attempt would have decided, over the
    attempts longer than ``at`` chunks that did not transfer: ``found_after`` of them found the door after
    chunk ``at`` and ``cut`` of those the check would have restarted; ``never`` never found it and the check
    would have restarted ``restarted`` of them, ``saved_chunks`` earlier than they ran."""
    trials = [a for a in items if a["found"] != 1 and a["chunks"] > at and (a["found"] is None or a["found"] > at)]
    if any(None in a["train_success"][:at] for a in trials):
        raise ValueError("early_check needs the training success of every chunk (results.json curves' train_success)")
    stalled = lambda a: max(a["train_success"][:at]) < below
    found = [a for a in trials if a["found"] is not None]
    never = [a for a in trials if a["found"] is None]
    return {"at": at, "below": below, "found_after": len(found), "cut": sum(map(stalled, found)),
            "never": len(never), "restarted": sum(map(stalled, never)),
            "saved_chunks": sum(a["chunks"] - at for a in never if stalled(a))}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m experiments.probes.discovery", description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--tasks", type=parse_tasks, default=(2, 3, 4, 5), help="task ids, '2-5' or '2,3' (default 2-5)")
    p.add_argument("--level", type=float, default=0.5, help="the held-out success that counts as found")
    p.add_argument("--window", type=int, default=6, help="chunks per hazard window")
    p.add_argument("--check-at", type=int, default=None,
                   help="also count what a window-best stall check after chunk F of each attempt would decide")
    p.add_argument("--check-below", type=float, default=0.01, help="that check's training success threshold")
    p.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = p.parse_args(argv)
    if not 0.0 < args.level <= 1.0:
        p.error(f"--level must be in (0, 1], got {args.level}")
    if args.window < 1:
        p.error(f"--window must be >= 1, got {args.window}")
    if args.check_at is not None and args.check_at < 1:
        p.error(f"--check-at must be a chunk >= 1, got {args.check_at}")
    if not 0.0 <= args.check_below <= 1.0:
        p.error(f"--check-below must be in [0, 1], got {args.check_below}")
    from hnppo_jax.study import config_from_study

    items = []
    for folder in args.runs:
        r = load_run(folder)
        try:
            config = config_from_study({"config": r["config"]})
        except (KeyError, TypeError, ValueError):  # a record this version cannot rebuild
            config = None
        for a in attempts(r, args.tasks, args.level):
            start = "?" if config is None else start_label(config, r["tasks"], a["position"], a["began_at"])
            items.append({"run": folder.name, "method": r["label"], **a, "start": start})
    rows = hazard(items, args.window)
    transfers = sum(a["found"] == 1 for a in items)
    found = sum(a["found"] not in (None, 1) for a in items)
    print(f"{len(items)} attempts on tasks {list(args.tasks)} in {len(args.runs)} runs: {transfers} transfers "
          f"(found at chunk 1), {found} found later, {len(items) - transfers - found} never")
    print("| chunks | at risk | found | hazard |\n|---|---|---|---|")
    for row in rows:
        print(f"| {row['chunks']} | {row['at_risk']} | {row['found']} | {row['hazard']:.2f} |")
    split, starts = by_attempt(items), by_start(items)
    for key, table in (("attempt", split), ("start", starts)):
        print(f"| {key} | attempts | transfers | found later | never | found |\n|---|---|---|---|---|---|")
        for row in table:
            print(f"| {row[key]} | {row['attempts']} | {row['transfers']} | {row['found_later']} | {row['never']} | "
                  f"{row['found_fraction']:.2f} |")
    summary = {"tasks": list(args.tasks), "level": args.level, "window": args.window, "attempts": items,
               "transfers": transfers, "found_later": found, "hazard": rows, "by_attempt": split,
               "by_start": starts}
    if args.check_at is not None:
        try:
            check = early_check(items, args.check_at, args.check_below)
        except ValueError as exc:
            p.error(str(exc))
        print(f"a window-best check after chunk {check['at']} (below {check['below']}): of {check['found_after']} "
              f"attempts that found the door later it cuts {check['cut']}; of {check['never']} that never found it "
              f"it restarts {check['restarted']}, {check['saved_chunks']} chunks earlier in all")
        summary["early_check"] = check
    if args.out is not None:
        args.out.write_text(json.dumps(summary, indent=1))
    print(json.dumps({k: v for k, v in summary.items() if k != "attempts"}))
    return summary


if __name__ == "__main__":
    sys.exit(None if main() else 1)
