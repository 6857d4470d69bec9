"""Soak: the same smoke-sized study, many seeds vmapped, repeated in one process; memory and numbers checked.

    python -m experiments.reliability.soak [--method hnppo] [--tasks 0-5] [--seeds 1,2,...,8] [--repeats 3] [--bound-mb 64]
                               [--out report.json]

Runs ``hnppo_jax.study.run_study`` (no folder) ``--repeats`` times and reads the process's resident memory
(Linux ``VmRSS``) after every task. The first repeat compiles every program, so the baseline is the memory
at the end of repeat 1; each later repeat must end within ``--bound-mb`` of it (a leak of device buffers,
cached programs or host copies grows it every repeat), and must give the same numbers as repeat 1. Exits 1
when either fails; prints one line per repeat and the verdict.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from experiments.cli_types import int_at_least


def rss_mb() -> float:
    """This process's resident memory in MiB (Linux /proc; the peak from getrusage elsewhere)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m experiments.reliability.soak", description=__doc__.splitlines()[0])
    p.add_argument("--method", default="hnppo", choices=("ppo", "ppo-finetune", "hnppo-fresh", "hnppo", "hnppo-fc"))
    p.add_argument("--tasks", default="0-5")
    p.add_argument("--seeds", default="1,2,3,4,5,6,7,8")
    p.add_argument("--repeats", type=int_at_least("--repeats", 2), default=3)
    p.add_argument("--bound-mb", type=float, default=64.0, help="allowed growth after repeat 1 (MiB)")
    p.add_argument("--out", type=Path, default=None, help="write the report here (JSON)")
    args = p.parse_args(argv)
    if args.bound_mb <= 0:
        p.error(f"--bound-mb must be positive, got {args.bound_mb}")
    if args.out is not None and args.out.is_dir():
        p.error(f"--out {args.out} is a directory")
    from experiments import run_cl

    parser = run_cl.build_parser()
    run_args = parser.parse_args(["--method", args.method, "--tasks", args.tasks, "--seeds", args.seeds,
                                  "--preset", "smoke", "--out", "unused"])
    config = run_cl.build_config(run_args, parser)
    import jax

    jax.config.update("jax_cpu_enable_async_dispatch", False)
    from hnppo_jax.study import run_study

    repeats, first = [], None
    for r in range(args.repeats):
        after_task: list[float] = []
        t0 = time.time()
        results = run_study(config, run_args.tasks, run_args.seeds,
                            on_progress=lambda e: after_task.append(round(rss_mb(), 1)) if e["kind"] == "task" else None)
        numbers = {k: v for k, v in results.items() if k != "wall_time_s"}
        first = numbers if first is None else first
        repeats.append({"repeat": r + 1, "rss_mb_after_task": after_task, "wall_s": round(time.time() - t0, 1),
                        "same_numbers": numbers == first})
        print(f"repeat {r + 1}: RSS after each task {after_task} MiB; {repeats[-1]['wall_s']} s; "
              f"numbers {'as repeat 1' if numbers == first else 'DIFFERENT from repeat 1'}", flush=True)
    base = repeats[0]["rss_mb_after_task"][-1]
    growth = max(r["rss_mb_after_task"][-1] for r in repeats[1:]) - base
    ok = growth <= args.bound_mb and all(r["same_numbers"] for r in repeats)
    report = {"method": args.method, "tasks": list(run_args.tasks), "seeds": list(run_args.seeds), "repeats": repeats,
              "baseline_mb": base, "growth_mb": round(growth, 1), "bound_mb": args.bound_mb, "ok": ok}
    print(f"{len(run_args.seeds)} seeds x {len(run_args.tasks)} tasks: RSS {base:.0f} MiB after repeat 1, "
          f"{growth:+.1f} MiB at most after later repeats (bound {args.bound_mb:g}): {'ok' if ok else 'FAILED'}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1))
    if not ok:
        sys.exit(1)
    return report


if __name__ == "__main__":
    main(sys.argv[1:])
