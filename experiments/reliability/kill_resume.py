"""Kill a smoke study at many points with SIGKILL, resume it each time, and check the numbers.

    python -m experiments.reliability.kill_resume --kills 20 --out runs/kill-resume [--method hnppo] [--seed 0]

First one uninterrupted study (the reference, and its duration T). Then ``--kills`` trials, each in a fresh
folder: start ``experiments.run_cl``, SIGKILL it at one point, then ``--resume`` (unkilled) to the end, and
compare every number of its results.json (all but the wall time) with the reference. Kill points alternate
between two kinds:

- ``time``: a uniform random moment in [0.05 T, 0.8 T] of the run;
- ``write``: inside the n-th file-system write of the run (n drawn at random among the reference run's
  writes): a ``Path.write_text`` / ``write_bytes`` is cut to half its bytes and the process SIGKILLs itself;
  an ``os.rename`` / ``os.replace`` (ours, and orbax's commit of a checkpoint folder) kills it just before the
  rename. These are the points where a half-written file could be left behind. The counting and the kill
  live in this script's child entry (:func:`child`, which patches those calls and then runs run_cl); the
  library has no test hook.

Each trial also records where the kill landed, from what the folder held right after it: ``checkpoint``
(orbax's temporary folder, or a checkpoint folder without its progress file), ``output`` (a ``*.tmp`` beside
results.json / curves.csv / the plots), ``between`` (only finished files), or ``finished`` (the process had
already ended; not counted as a kill: a time trial that ends before its moment is drawn again at half the
moment, up to three times). A shared persistent compile cache keeps each restart cheap.
Writes ``OUT/report.json``; prints the table that docs/RELIABILITY.md quotes.
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from experiments.cli_types import int_at_least


def _numbers(results: dict) -> dict:
    return {k: v for k, v in results.items() if k != "wall_time_s"}


def _is_temporary(p: Path) -> bool:
    return ".tmp" in p.name or "orbax-checkpoint-tmp" in p.name


def _study_cmd(args, folder: Path, resume: bool) -> list[str]:
    cmd = [sys.executable, "-c", "from experiments.reliability.kill_resume import child; child()", "--method", args.method,
           "--tasks", args.tasks, "--seeds", args.seeds, "--preset", "smoke", "--quiet",
           "--compile-cache", str(args.out / "compile-cache"), "--out", str(folder)]
    return cmd + (["--resume"] if resume else [])


def child() -> None:
    """run_cl's main with its file-system writes counted; with ``KILL_RESUME_AT=n`` it dies inside the n-th
    (module docstring); with ``KILL_RESUME_COUNT=FILE`` the number of writes is written there at the end."""
    import os
    import pathlib

    kill_at = int(os.environ.get("KILL_RESUME_AT", "0"))
    count = [0]

    def event(cut=None):
        count[0] += 1
        if count[0] == kill_at:
            if cut is not None:
                cut()
            os.kill(os.getpid(), signal.SIGKILL)

    def counted_write(real):
        def write(self, data, *a, **k):
            event(lambda: real(self, data[: len(data) // 2], *a, **k))
            return real(self, data, *a, **k)
        return write

    def counted_rename(real):
        def rename(*a, **k):
            event()
            return real(*a, **k)
        return rename

    pathlib.Path.write_text = counted_write(pathlib.Path.write_text)
    pathlib.Path.write_bytes = counted_write(pathlib.Path.write_bytes)
    os.rename = counted_rename(os.rename)
    os.replace = counted_rename(os.replace)
    from experiments import run_cl

    run_cl.main(sys.argv[1:])
    if os.environ.get("KILL_RESUME_COUNT"):
        pathlib.Path(os.environ["KILL_RESUME_COUNT"]).write_text(str(count[0]))


def landed(folder: Path) -> str:
    """Where a kill left the study folder (module docstring)."""
    ck = folder / "checkpoints"
    items = list(folder.rglob("*")) if folder.exists() else []
    if any("orbax-checkpoint-tmp" in p.name for p in items) or (
            ck.is_dir() and any(p.is_dir() and not p.with_suffix(".progress.json").exists()
                                for p in ck.glob("after_task_*") if p.name.rsplit("_", 1)[1].isdigit())):
        return "checkpoint"
    if any(_is_temporary(p) for p in items):
        return "output"
    return "between"


def _env(**extra) -> dict:
    import os

    env = {k: v for k, v in os.environ.items() if not k.startswith("KILL_RESUME_")}
    return {**env, **{k: str(v) for k, v in extra.items()}}


def run_to_end(args, folder: Path, count_file: Path | None = None, resume: bool = False) -> float:
    t0 = time.time()
    extra = {"KILL_RESUME_COUNT": count_file} if count_file is not None else {}
    proc = subprocess.run(_study_cmd(args, folder, resume), capture_output=True, text=True, env=_env(**extra))
    if proc.returncode != 0:
        raise RuntimeError(f"run_cl failed ({proc.returncode}) in {folder}:\n{proc.stderr[-2000:]}")
    return time.time() - t0


def kill_once(args, folder: Path, mode: str, at: float, nth_write: int) -> dict:
    """Start the study and SIGKILL it at the chosen point (a moment, or inside its n-th write)."""
    env = _env(KILL_RESUME_AT=nth_write) if mode == "write" else _env()
    proc = subprocess.Popen(_study_cmd(args, folder, resume=False), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    t0 = time.time()
    killed_at = None
    while proc.poll() is None:
        if mode == "time" and time.time() - t0 >= at:
            killed_at = time.time() - t0
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.01)
    proc.communicate()
    if mode == "write" and proc.returncode == -signal.SIGKILL:
        killed_at = time.time() - t0
    if killed_at is None:
        return {"mode": mode, "killed": False, "landed": "finished"}
    out = {"mode": mode, "killed": True, "at_s": round(killed_at, 3), "landed": landed(folder)}
    return {**out, "write": nth_write} if mode == "write" else out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m experiments.reliability.kill_resume", description=__doc__.splitlines()[0])
    p.add_argument("--kills", type=int_at_least("--kills", 1), default=20)
    p.add_argument("--out", type=Path, required=True, help="a new or empty folder for the trials and report.json")
    p.add_argument("--method", default="hnppo", choices=("ppo", "ppo-finetune", "hnppo-fresh", "hnppo", "hnppo-fc"))
    p.add_argument("--tasks", default="0,1", help="the smoke study's tasks (run_cl's --tasks)")
    p.add_argument("--seeds", default="1,2", help="the smoke study's seeds (run_cl's --seeds)")
    p.add_argument("--seed", type=int, default=0, help="draws the kill points")
    args = p.parse_args(argv)
    if args.out.exists() and (not args.out.is_dir() or any(args.out.iterdir())):
        p.error(f"--out {args.out} exists and is not an empty folder; choose another --out")
    args.out.mkdir(parents=True, exist_ok=True)
    rng = random.Random(args.seed)

    ref_dir = args.out / "reference"
    run_to_end(args, ref_dir)  # fills the compile cache; its time is not the one used
    shutil.rmtree(ref_dir)
    duration = run_to_end(args, ref_dir, count_file=args.out / "writes.txt")
    reference = _numbers(json.loads((ref_dir / "results.json").read_text()))
    writes_per_run = int((args.out / "writes.txt").read_text())

    trials = []
    for k in range(args.kills):
        folder = args.out / f"trial_{k:02d}"
        mode = "write" if k % 2 else "time"
        at, nth = rng.uniform(0.05, 0.8) * duration, rng.randint(1, writes_per_run)
        trial = kill_once(args, folder, mode, at, nth)
        for _ in range(3):  # a run faster than the reference ended before its moment: draw an earlier one
            if trial["killed"] or mode != "time":
                break
            shutil.rmtree(folder)
            at *= 0.5
            trial = kill_once(args, folder, mode, at, nth)
        t0 = time.time()
        run_to_end(args, folder, resume=True)  # what the user does after a kill: the same command, --resume
        got = _numbers(json.loads((folder / "results.json").read_text()))
        trial.update(trial=k, resume_s=round(time.time() - t0, 1), recovered=got == reference,
                     leftovers=sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if _is_temporary(p)))
        trials.append(trial)
        print(f"trial {k:2d}: {mode:5s} kill at {trial.get('at_s', '-')!s:>7} s, landed {trial['landed']:10s} "
              f"-> {'recovered' if trial['recovered'] else 'DIFFERENT NUMBERS'}", flush=True)
        shutil.rmtree(folder / "checkpoints", ignore_errors=True)  # keep the folder's outputs, not its weight

    killed = [t for t in trials if t["killed"]]
    by_place = {}
    for t in killed:
        by_place.setdefault(t["landed"], [0, 0])
        by_place[t["landed"]][0] += 1
        by_place[t["landed"]][1] += int(t["recovered"])
    report = {"method": args.method, "tasks": args.tasks, "seeds": args.seeds, "seed": args.seed,
              "reference_s": round(duration, 1), "writes_per_run": writes_per_run, "trials": trials, "kills": len(killed),
              "recovered": sum(t["recovered"] for t in killed), "by_place": by_place,
              "all_recovered": all(t["recovered"] for t in trials)}
    (args.out / "report.json").write_text(json.dumps(report, indent=1))
    print(f"\nreference study {duration:.1f} s, {writes_per_run} file-system writes; {len(killed)} kills ({len(trials) - len(killed)} trials finished "
          f"before their kill point)")
    print("| kill landed | kills | recovered |\n|---|---|---|")
    for place, (n, ok) in sorted(by_place.items()):
        print(f"| {place} | {n} | {ok} |")
    print(f"| all | {len(killed)} | {report['recovered']} |")
    return report


if __name__ == "__main__":
    main(sys.argv[1:])
