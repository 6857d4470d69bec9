"""Branch a study from another study's checkpoint: the same first tasks, another schedule for the rest.

A study's tasks up to position K are a pure function of its config, its keys and the host-side schedule
decisions (the stall restarts and early ends of its task protocol, :mod:`hnppo_jax.protocol`) made on the
way. A new study whose config differs from a finished one only in the protocol's host-side fields (and the
per-task budgets) therefore reproduces the finished one's first K + 1 tasks number for number, *if* its
protocol makes the same decisions on them. This module
checks that on the recorded training curves (:func:`replay_schedule`) and, when it holds, seeds the new
study's folder with the old one's checkpoints up to K (:func:`branch_study`), so ``run_study(resume=True)``
goes on from task K + 1. Why: a study that changes only the later tasks' schedule need not train the
earlier tasks again (docs/DECISIONS.md, "Branches").

Host-only (json, shutil): nothing here imports jax.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path


class BranchError(ValueError):
    """The new study cannot reproduce the source's first tasks; the message says where they part."""


def replay_schedule(config, tasks, progress: dict, upto: int) -> tuple[list[dict], list[list[list[int]]]]:
    """``(task_chunks, restarts)`` that ``config``'s schedule gives positions ``0..upto`` of a study whose
    recorded progress is ``progress``, replayed on its per-chunk training success; :class:`BranchError` at
    the first decision (an early end, a restart, the budget) that differs from the recorded one."""
    protocol = config.protocol
    out_chunks, out_restarts = [], []
    for pos in range(upto + 1):
        curve, recorded = progress["curves"][pos], progress["task_chunks"][pos]
        success = curve["train_success"]
        recorded_restarts = progress["restarts"][pos]
        ran = recorded["run"]
        budget = config.chunks(tasks[pos]) + protocol.carried_chunks(config.chunks, tasks, out_chunks)
        restarts = [[] for _ in success]
        run = None  # the chunks this schedule runs; None: more than the source ran
        for c in range(budget):
            if c >= ran:
                break
            last = [s[c] for s in success]
            if protocol.ends_task(c + 1, budget, last):
                run = c + 1
                break
            for i, stalled in enumerate(protocol.stalled_seeds(c + 1, budget, [s[:c + 1] for s in success])):
                if stalled:
                    restarts[i].append(c + 1)
        else:
            run = budget
        if run != ran:
            raise BranchError(f"task position {pos} (task {tasks[pos]}): the source ran {ran} chunks (budget "
                              f"{recorded['budget']}); this schedule (budget {budget}) would run "
                              f"{'more' if run is None else run}")
        if restarts != recorded_restarts:
            raise BranchError(f"task position {pos} (task {tasks[pos]}): the source restarted after chunks "
                              f"{recorded_restarts} per seed; this schedule would after {restarts}")
        out_chunks.append({"budget": budget, "run": run, "ended_early": run < budget})
        out_restarts.append(restarts)
    return out_chunks, out_restarts


def _fired_restarts_start(config, tasks, progress: dict, upto: int) -> list:
    """For every restart recorded through position ``upto``: what ``config`` would begin it with (the
    attempt's number, which picks its keys, the start and the source slot). Two configs that agree on this
    list make the same restarted attempts."""
    protocol = config.protocol
    out = []
    for pos in range(upto + 1):
        for chunks in progress["restarts"][pos]:
            for c in chunks:
                attempt = protocol.restart_attempt(c) if protocol.restart_every else None
                # attempt 0: the restart start, no source
                start, slot = protocol.restart_plan(config.task_start, pos, attempt or 0, tasks[pos])
                out.append((pos, c, attempt, start, max(pos - 1, 0) if slot is None else slot))
    return out


def first_parting(old, new, tasks, progress: dict, upto: int) -> str | None:
    """Where a study under config ``new`` would part from the one that ran ``old`` (its recorded
    ``progress``: results.json or a checkpoint's progress) through position ``upto``: None where ``new``'s
    schedule makes the same decisions on the recorded training success and begins every restarted attempt
    alike (the same attempt number, start and source network), else the first difference, in one line.
    Only the schedule and the restarts' starts are compared; the caller checks that the rest is one config."""
    try:
        replay_schedule(new, tasks, progress, upto)
    except BranchError as exc:
        return str(exc)
    for a, b in zip(_fired_restarts_start(old, tasks, progress, upto), _fired_restarts_start(new, tasks, progress, upto)):
        if a != b:
            return (f"task position {a[0]} (task {tasks[a[0]]}): the restart after chunk {a[1]} began as attempt "
                    f"{a[2]} with start {a[3]} at task {tasks[a[4]]}'s network; this one would begin as attempt "
                    f"{b[2]} with start {b[3]} at task {tasks[b[4]]}'s")
    return None


def branch_study(source: Path, after: int, out: Path, config, record: dict) -> dict:
    """Seed ``out`` (empty or absent) with ``source``'s checkpoints through task position ``after``, made
    the checkpoints of the study ``record`` / ``config``; returns the record with ``branched_from`` added
    (write it as the new study's record). :class:`BranchError` (nothing written) when ``config`` differs
    from the source's in more than the schedule, the tasks up to ``after`` or the seeds differ, or the
    schedule would have decided otherwise on them."""
    from hnppo_jax.study import config_from_study, finished_checkpoints, progress_path, study_identity

    source, out = Path(source), Path(out)
    study_path = source / "study.json"
    if not study_path.is_file():
        raise BranchError(f"--branch-from {source}: study.json not found")
    src = json.loads(study_path.read_text())
    if isinstance(after, bool) or not isinstance(after, int) or after < 0:
        raise BranchError(f"--branch-after must be a task position >= 0, got {after!r}")
    if after + 1 >= len(record["tasks"]):
        raise BranchError(f"--branch-after {after}: the new study has no task after position {after}")
    for key in ("method", "seeds", "per_task_eval"):
        if src.get(key) != record.get(key):
            raise BranchError(f"--branch-from {source}: its {key} is {src.get(key)!r}, this study's {record.get(key)!r}")
    # The rows of R for the shared tasks score every task of the sequence: the branch's must be the source's
    # (or the first of them).
    if src["tasks"][:len(record["tasks"])] != record["tasks"]:
        raise BranchError(f"--branch-from {source}: its tasks are {src['tasks']}; a branch's must be the same "
                          f"or their first ones, not {record['tasks']}")
    old = config_from_study(src)
    # The budgets are schedule too: the replay checks those of the shared tasks, the rest are the branch's.
    skip = {"updates_per_task"} | (set() if config.is_hn else {"hnppo"})  # as study_identity
    a, b = ({k: v for k, v in json.loads(json.dumps(dataclasses.asdict(c.without_schedule()))).items()
             if k not in skip} for c in (old, config))
    if a != b:
        diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        raise BranchError(f"--branch-from {source}: the configs differ in {', '.join(diff)}, not only in the "
                          "schedule (a branch shares every number of its first tasks with its source)")
    ck = source / "checkpoints" / f"after_task_{after}"
    if ck not in finished_checkpoints(source):
        raise BranchError(f"--branch-from {source}: {ck} is not a finished checkpoint")
    progress = json.loads(progress_path(ck).read_text())
    if "study" in progress and study_identity(progress["study"]) != study_identity(src):
        raise BranchError(f"--branch-from {source}: {ck} was written by another study")
    # Records from before the early end and the restart were recorded: what run_study's resume assumes.
    from hnppo_jax.study import _task_chunks

    n_seeds = len(src["seeds"])
    progress.setdefault("restarts", [[[] for _ in range(n_seeds)] for _ in range(progress["done_tasks"])])
    progress.setdefault("task_chunks", [_task_chunks(old, src["tasks"][q], progress["curves"][q])
                                        for q in range(progress["done_tasks"])])
    parting = first_parting(old, config, record["tasks"], progress, after)
    if parting is not None:
        raise BranchError(f"--branch-from {source}, through position {after}: {parting}")
    task_chunks, restarts = replay_schedule(config, record["tasks"], progress, after)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise BranchError(f"--out {out} is not an empty folder; a branch starts a new study")
    from hnppo_jax.study import _atomic_text

    branched = {**record, "branched_from": {"run": str(source), "after_task": after}}
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    _atomic_text(out / "study.json", json.dumps(branched, indent=1))  # an interrupted branch still says so
    for q in range(after + 1):
        src_ck = source / "checkpoints" / f"after_task_{q}"
        if src_ck not in finished_checkpoints(source):
            continue  # the resume needs only the last; earlier ones are its fallback when present
        shutil.copytree(src_ck, out / "checkpoints" / src_ck.name)
        p = json.loads(progress_path(src_ck).read_text())
        p["study"] = branched
        n = len(record["tasks"])
        for key in ("rows", "door_rows", "dist_rows"):
            if key in p:
                p[key] = [[cells[:n] for cells in row] for row in p[key]]  # [position][seed][task]
        p["task_chunks"], p["restarts"] = task_chunks[:q + 1], restarts[:q + 1]
        progress_path(out / "checkpoints" / src_ck.name).write_text(json.dumps(p))
    return branched
