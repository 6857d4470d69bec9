"""How much a seed's numbers move when it shares its program with other seeds (one device, no sharding).

    python -m experiments.probes.rounding_by_seed_batch [--method ppo] [--tasks 0,1] [--out-root /tmp/rounding]

Runs the smoke study twice on one device, with seeds 1,2 and with seeds 1,2,3,4, and prints the largest
difference between seeds 1 and 2's evaluation distances and train rewards in the two runs. A different
number of vmapped seeds changes how XLA:CPU orders its float32 reductions; a sharded layout
(docs/SCALING.md) changes each device's seed count the same way.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m experiments.probes.rounding_by_seed_batch", description=__doc__.splitlines()[0])
    p.add_argument("--method", default="ppo", choices=("ppo", "ppo-finetune", "hnppo-fresh", "hnppo", "hnppo-fc"))
    p.add_argument("--tasks", default="0,1")
    p.add_argument("--out-root", type=Path, default=None, help="where the two studies go (default: a temporary folder)")
    args = p.parse_args(argv)
    import numpy as np

    from experiments import run_cl

    root = Path(tempfile.mkdtemp(prefix="rounding-")) if args.out_root is None else args.out_root
    runs = {}
    for seeds in ("1,2", "1,2,3,4"):
        runs[seeds] = run_cl.main(["--method", args.method, "--tasks", args.tasks, "--seeds", seeds,
                                   "--preset", "smoke", "--quiet", "--out", str(root / seeds.replace(",", "-"))])
    a, b = runs["1,2"], runs["1,2,3,4"]
    distance = float(np.abs(np.asarray(a["distance_matrix"]) - np.asarray(b["distance_matrix"])[:2]).max())
    reward = float(np.abs(np.asarray([c["reward"] for c in a["curves"]])
                          - np.asarray([c["reward"] for c in b["curves"]])[:, :2]).max())
    print(f"seeds 1,2 run alone vs with seeds 3,4 beside them: max |diff| eval distance {distance:.3g}, "
          f"train reward {reward:.3g}")
    return {"distance": distance, "reward": reward}


if __name__ == "__main__":
    main()
