"""Does a change keep the numbers? Run the same study with the code at another commit and with the working
tree, and compare their results.json (everything but the wall time).

    python -m experiments.reliability.same_numbers --before REV [--methods hnppo,ppo-finetune] [--tasks 0,1]
        [--seeds 1,2] [--preset smoke] [--protocol paper] [--rounds 1] [--out-root /tmp/same-numbers]

The commit's code is checked out with ``git worktree`` into ``--out-root/code-REV`` and run from there, so
each side imports its own packages. Prints one line per method (``identical``, or the keys that differ, and
each side's wall time: the studies run one after the other on one machine, so for a speed change the
ratio is its measured effect) and a JSON summary; exits 1 if any method's numbers differ. For a refactor's
"behaviour unchanged" check, and for a speed change's "the same numbers" (docs/BENCHMARKS.md).

``--rounds N`` runs N pairs in alternating order (before then after, after then before, ...), so that a
drift in the machine's speed over the session weighs on both sides; the ratio is the median of the rounds'
ratios, and every study is compared with the first. Config fields that only the working tree has (options
added since REV) are listed, not counted as a difference: a commit that predates a field ran without it.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

from experiments.cli_types import int_at_least
from hnppo_jax.timing import format_split

ROOT = Path(__file__).resolve().parents[2]


def _study(code: Path, method: str, args, out: Path) -> dict:
    import shutil

    shutil.rmtree(out, ignore_errors=True)  # a fresh study each time, never a resume
    cmd = [sys.executable, "-m", "experiments.run_cl", "--method", method, "--tasks", args.tasks, "--seeds",
           args.seeds, "--preset", args.preset, "--protocol", args.protocol, "--quiet", "--out", str(out)]
    if (code / "hnppo_jax" / "tensorboard.py").is_file():  # a commit from before the curves has no such flag
        cmd.append("--no-tensorboard")
    subprocess.run(cmd, cwd=code, check=True)
    return json.loads((out / "results.json").read_text())


def config_changes(before, after, path: str = "") -> tuple[list[str], list[str]]:
    """``(changed, added)``: the dotted config fields whose values differ or that only ``before`` has, and
    those that only ``after`` has (options added since the commit)."""
    if not (isinstance(before, dict) and isinstance(after, dict)):
        return ([path or "config"] if before != after else []), []
    changed, added = [], []
    for k in sorted(set(before) | set(after)):
        where = f"{path}.{k}" if path else k
        if k not in after:
            changed.append(where)
        elif k not in before:
            added.append(where)
        else:
            c, a = config_changes(before[k], after[k], where)
            changed += c
            added += a
    return changed, added


def compare(before: dict, after: dict) -> list[str]:
    """The top-level keys whose values differ (a key only one side has counts). ``config`` counts only where
    a field both sides have differs, or the working tree dropped one (:func:`config_changes`)."""
    keys = set(before) | set(after)
    differ = [k for k in keys - {"config"} if before.get(k) != after.get(k)]
    if "config" in keys and config_changes(before.get("config"), after.get("config"))[0]:
        differ.append("config")
    return sorted(differ)


def round_order(r: int) -> tuple[str, str]:
    """The sides of round ``r`` (0-based) in the order they run: before first in even rounds."""
    return ("before", "after") if r % 2 == 0 else ("after", "before")


def _seconds(walls) -> str:
    return ", ".join(f"{w:.1f}" for w in walls) + " s"


def after_over_before(before, after):
    """The wall-time ratio, or None when either study recorded none."""
    return after / before if before and after else None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.reliability.same_numbers",
                                description=__doc__.splitlines()[0])
    p.add_argument("--before", required=True, help="the commit (any git revision) to compare the working tree with")
    p.add_argument("--methods", default="hnppo,ppo-finetune", help="comma-separated methods (default hnppo,ppo-finetune)")
    p.add_argument("--tasks", default="0,1", help="the study's tasks (default 0,1)")
    p.add_argument("--seeds", default="1,2", help="the study's seeds (default 1,2)")
    p.add_argument("--preset", default="smoke", help="the study's preset (default smoke)")
    p.add_argument("--protocol", default="paper", help="the study's task protocol (default paper)")
    p.add_argument("--rounds", type=int_at_least("--rounds", 1), default=1,
                   help="pairs of studies, in alternating order (default 1: before, then after)")
    p.add_argument("--out-root", type=Path, default=Path("/tmp/same-numbers"),
                   help="where the commit's code and both studies go (default /tmp/same-numbers)")
    return p


def main(argv=None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    rev = subprocess.run(["git", "rev-parse", "--verify", args.before + "^{commit}"], cwd=ROOT,
                         capture_output=True, text=True)
    if rev.returncode != 0:
        p.error(f"--before {args.before}: not a commit of {ROOT}")
    sha = rev.stdout.strip()
    code = args.out_root / f"code-{sha[:10]}"
    if not code.is_dir():
        args.out_root.mkdir(parents=True, exist_ok=True)
        subprocess.run(["git", "worktree", "add", "--detach", "-f", str(code), sha], cwd=ROOT, check=True,
                       capture_output=True)
    summary = {"before": sha, "methods": {}}
    for method in args.methods.split(","):
        studies = args.out_root / "studies"
        results, walls, ratios = {}, {"before": [], "after": []}, []
        for r in range(args.rounds):
            for side in round_order(r):
                name = f"{side}-{method}" + (f"-{r + 1}" if r else "")
                results[side, r] = _study(code if side == "before" else ROOT, method, args, studies / name)
                walls[side].append(results[side, r].pop("wall_time_s", None))
            ratios.append(after_over_before(walls["before"][r], walls["after"][r]))
        first = results["before", 0]
        differ = sorted(set().union(*(compare(first, res) for res in results.values())))
        added = config_changes(first.get("config"), results["after", 0].get("config"))[1]
        summary["methods"][method] = differ
        ratio = statistics.median(ratios) if None not in ratios else None
        summary.setdefault("wall_s", {})[method] = {"before": walls["before"], "after": walls["after"],
                                                   "ratios": ratios, "after_over_before": ratio}
        if added:
            summary.setdefault("config_added", {})[method] = added
        print(f"{method}: " + ("identical" if not differ else "DIFFERENT in " + ", ".join(differ))
              + (f" (config fields added since: {', '.join(added)})" if added else "")
              + (f"; wall time {_seconds(walls['before'])} before, {_seconds(walls['after'])} after "
                 f"({ratio:.2f}x" + (f", the median of {', '.join(f'{x:.2f}' for x in ratios)}" if args.rounds > 1
                                      else "") + ")" if ratio else ""))
        for side in ("before", "after"):  # where each side's time went, where its code writes timing.json
            timing = studies / f"{side}-{method}" / "timing.json"
            if timing.is_file():
                split = json.loads(timing.read_text())
                summary.setdefault("timing", {}).setdefault(method, {})[side] = split
                print(f"  {side}: {format_split(split)}")
    print(json.dumps(summary))
    return 1 if any(summary["methods"].values()) else 0


if __name__ == "__main__":
    sys.exit(main())
