"""Does a change keep the numbers? Run the same study with the code at another commit and with the working
tree, and compare their results.json (everything but the wall time).

    python -m experiments.reliability.same_numbers --before REV [--methods hnppo,ppo-finetune] [--tasks 0,1]
        [--seeds 1,2] [--preset smoke] [--protocol paper] [--out-root /tmp/same-numbers]

The commit's code is checked out with ``git worktree`` into ``--out-root/code-REV`` and run from there, so
each side imports its own packages. Prints one line per method (``identical``, or the keys that differ, and
each side's wall time: the two studies run one after the other on one machine, so for a speed change the
ratio is its measured effect) and a JSON summary; exits 1 if any method's numbers differ. For a refactor's
"behaviour unchanged" check, and for a speed change's "the same numbers" (docs/BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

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


def compare(before: dict, after: dict) -> list[str]:
    """The top-level keys whose values differ (a key only one side has counts)."""
    return sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k))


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
        before = _study(code, method, args, studies / f"before-{method}")
        after = _study(ROOT, method, args, studies / f"after-{method}")
        walls = before.pop("wall_time_s", None), after.pop("wall_time_s", None)
        differ = compare(before, after)
        summary["methods"][method] = differ
        summary.setdefault("wall_s", {})[method] = {"before": walls[0], "after": walls[1],
                                                   "after_over_before": after_over_before(*walls)}
        ratio = summary["wall_s"][method]["after_over_before"]
        print(f"{method}: " + ("identical" if not differ else "DIFFERENT in " + ", ".join(differ))
              + (f"; wall time {walls[0]:.1f} s before, {walls[1]:.1f} s after ({ratio:.2f}x)" if ratio else ""))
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
