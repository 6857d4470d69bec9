"""The paper's comparison in one command: each method over the same tasks and seeds, one study per method
(its seeds vmapped in one program), then the report of them all.

    python -m experiments.compare --tasks 0-5 --seeds 100,200,300 --preset cpu --protocol adaptive --out runs/compare

writes ``runs/compare/<method>/`` (each an ``experiments.run_cl`` study: results.json, curves, checkpoints)
and ``runs/compare/RESULTS.md`` with ``curves.png`` / ``curves_R.png`` (``experiments.report``). Every
method's config and output folder are checked before the first study starts, so a bad flag or a folder
holding another study stops it before anything is compiled or written. Run it again to go on: a method
whose folder holds its study is resumed (``run_cl --resume``; a finished one only has its results
written again), the rest start.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from experiments.seeds import HELD_OUT_SEEDS, TUNING_SEEDS

# The paper's six (the two PPO baselines, HN-PPO without transfer, HN-PPO with its generated critic, with a
# fresh critic, and that one without the regularizer) and the stored-network reference (ppo-stored).
METHODS = ("ppo", "ppo-finetune", "ppo-stored", "hnppo-fresh", "hnppo", "hnppo-fc", "hnppo-fc-beta0")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--methods", default=",".join(METHODS),
                   help=f"comma-separated, run in this order (default: all six, {','.join(METHODS)})")
    p.add_argument("--tasks", default="0-5", help="as run_cl's --tasks (default 0-5)")
    p.add_argument("--seeds", default=",".join(map(str, HELD_OUT_SEEDS)),
                   help="as run_cl's --seeds (default: the held-out seeds, which no tuning run used; the paper's and "
                        f"the tuning runs' are {','.join(map(str, TUNING_SEEDS))})")
    p.add_argument("--preset", default="cpu", help="as run_cl's --preset (default cpu)")
    p.add_argument("--protocol", default="adaptive", help="as run_cl's --protocol, the same for every method "
                                                          "(default adaptive)")
    p.add_argument("--out", type=Path, required=True, help="the comparison's folder: one study per method in it")
    p.add_argument("--quiet", action="store_true", help="no per-chunk progress lines from the studies")
    return p


def method_argv(args, method: str) -> list[str]:
    """run_cl's arguments for ``method``'s study in the comparison (``--resume`` where its folder holds one)."""
    out = args.out / method
    argv = ["--method", method, "--tasks", args.tasks, "--seeds", args.seeds, "--preset", args.preset,
            "--protocol", args.protocol, "--out", str(out)]
    if (out / "study.json").is_file():
        argv.append("--resume")
    if args.quiet:
        argv.append("--quiet")
    return argv


def parse_methods(text: str, parser) -> tuple[str, ...]:
    methods = tuple(m.strip() for m in text.split(",") if m.strip())
    if not methods:
        parser.error("--methods names no method")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        parser.error(f"--methods: unknown {', '.join(unknown)}; choose from {', '.join(METHODS)}")
    if len(set(methods)) != len(methods):
        parser.error(f"--methods names a method twice: {text}")
    return methods


def check_all(args, methods) -> None:
    """Each method's run_cl config and output folder, as run_cl itself checks them: a problem exits with
    run_cl's message (and the method's name) before any study starts."""
    from experiments import run_cl

    if args.out.exists() and not args.out.is_dir():
        raise SystemExit(f"compare: error: --out {args.out} exists and is not a directory")
    for method in methods:
        parser = run_cl.build_parser()
        parser.prog = f"compare ({method})"
        run_args = parser.parse_args(method_argv(args, method))
        config = run_cl.build_config(run_args, parser)
        run_cl._check_out(run_args.out, run_cl.config_record(config, run_args), run_args.resume, parser)


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    methods = parse_methods(args.methods, parser)
    check_all(args, methods)

    from experiments import report, run_cl

    args.out.mkdir(parents=True, exist_ok=True)
    results, walls = {}, {}
    for method in methods:
        t0 = time.time()
        print(f"[compare] {method}: python -m experiments.run_cl {' '.join(method_argv(args, method))}", flush=True)
        results[method] = run_cl.main(method_argv(args, method))
        walls[method] = time.time() - t0
    folders = [str(args.out / m) for m in methods]
    report.main([*folders, "--out", str(args.out / "RESULTS.md"), "--plot", str(args.out / "curves.png"),
                 "--title", "Comparison with the paper"])
    summary = {m: {"accuracy": results[m]["metrics"]["mean"]["accuracy"],
                   "remembering": results[m]["metrics"]["mean"]["remembering"],
                   "study_wall_time_s": results[m]["wall_time_s"], "this_call_s": walls[m]} for m in methods}
    total = sum(r["wall_time_s"] for r in results.values())
    for m, s in summary.items():
        print(f"[compare] {m}: A {s['accuracy']:.3f} REM {s['remembering']:.3f}, "
              f"study wall time {s['study_wall_time_s'] / 60:.1f} min", flush=True)
    print(f"[compare] all {len(methods)} studies: {total / 60:.1f} min of study wall time; "
          f"{args.out / 'RESULTS.md'}", flush=True)
    (args.out / "compare.json").write_text(json.dumps({"methods": list(methods), "tasks": args.tasks,
                                                       "seeds": args.seeds, "preset": args.preset, "protocol": args.protocol,
                                                       "summary": summary, "total_wall_time_s": total}, indent=1))
    return {"results": results, "summary": summary, "total_wall_time_s": total}


if __name__ == "__main__":
    main(sys.argv[1:])
