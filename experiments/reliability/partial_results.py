"""Write the outputs of a study's finished tasks when the study itself did not finish (stopped or killed).

    python -m experiments.reliability.partial_results RUN_DIR [--out DIR]

Reads RUN_DIR's study.json and its last finished checkpoint's progress file and writes, into ``--out``
(default RUN_DIR), the results.json / curves.csv / plots that ``run_cl`` writes at the end, restricted to the
first K tasks of the sequence (K: the finished ones; R is K x K). ``results.json`` gets
``"partial": {"done_tasks": K, "of": N}`` so that no one mistakes it for the whole study; ``run_cl --resume``
still continues the study from the same checkpoint.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--out", type=Path, default=None, help="where to write (default: RUN_DIR)")
    args = p.parse_args(argv)
    from hnppo_jax import study as study_lib

    study_path = args.run_dir / "study.json"
    if not study_path.is_file():
        p.error(f"{study_path} not found")
    ck = study_lib.last_checkpoint(args.run_dir)
    if ck is None:
        p.error(f"{args.run_dir} has no finished task (no checkpoints/after_task_<i> with its progress file)")
    record = json.loads(study_path.read_text())
    progress = json.loads(study_lib.progress_path(ck).read_text())
    k, n = progress["done_tasks"], len(record["tasks"])
    config = study_lib.config_from_study(record)
    for key in ("rows", "door_rows", "dist_rows"):  # [K][seeds][N] -> [K][seeds][K]
        progress[key] = [[seed_row[:k] for seed_row in row] for row in progress[key]]
    part = dict(record, tasks=record["tasks"][:k], partial={"done_tasks": k, "of": n})
    out = args.out or args.run_dir
    out.mkdir(parents=True, exist_ok=True)
    if out.resolve() != args.run_dir.resolve():
        shutil.copyfile(study_path, out / "study.json")
    results = study_lib.write_outputs(out, part, config, record["method"], part["tasks"], record["seeds"], progress)
    print(json.dumps({"out": str(out), "done_tasks": k, "of": n,
                      "accuracy": results["metrics"]["mean"]["accuracy"],
                      "remembering": results["metrics"]["mean"]["remembering"]}))
    return results


if __name__ == "__main__":
    main()
