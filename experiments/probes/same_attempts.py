"""Would another task protocol have changed a finished study? A replay on its recorded curves, no training.

    python -m experiments.probes.same_attempts RUN ... --protocol NAME [--out FILE]

A study's numbers are a pure function of its config, its keys and the protocol's host-side decisions (early
ends, stall restarts, and the start and network each restart begins with). So a study under another protocol
with the same budgets repeats a finished one number for number, on the machine that ran it, wherever the
other protocol would have decided alike on the recorded training success and begun every restart alike
(:func:`hnppo_jax.branch.first_parting`). Where it would, the finished run already is the other protocol's
run on those seeds, and running it again tests nothing; where it would not, the probe names the first task
and chunk where the two part. Why: H18's store row ran 20 minutes to repeat its baseline exactly
(docs/DECISIONS.md, "H18: the restart start chosen by the kind of door").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path


def compare(folder: Path, protocol_name: str) -> dict:
    """``{"run", "protocol", "method", "same", "parts"}`` for one run folder under ``protocol_name``
    (``parts``: the first difference, None where the runs would be one)."""
    from hnppo_jax.branch import first_parting
    from hnppo_jax.protocol import named
    from hnppo_jax.study import config_from_study

    results, study = folder / "results.json", folder / "study.json"
    for path in (results, study):
        if not path.is_file():
            raise ValueError(f"{path} not found (a finished study's folder holds results.json and study.json)")
    progress, record = json.loads(results.read_text()), json.loads(study.read_text())
    old = config_from_study(record)
    protocol = named(protocol_name).for_method(old.method)
    if protocol.budget_scale != old.protocol.budget_scale:
        raise ValueError(f"{folder}: {protocol_name!r} scales the budgets otherwise than the run's protocol "
                         f"({old.protocol.name!r}); compare protocols with the same budgets")
    try:
        new = dataclasses.replace(old, protocol=protocol)  # TrainConfig's own checks: the method must take it
    except ValueError as exc:
        raise ValueError(f"{folder}: {exc}") from None
    tasks = progress["tasks"]
    parts = first_parting(old, new, tasks, progress, len(tasks) - 1)
    return {"run": str(folder), "protocol": protocol_name, "recorded_protocol": old.protocol.name,
            "method": old.method, "same": parts is None, "parts": parts}


def main(argv=None) -> list[dict]:
    from hnppo_jax.protocol import PROTOCOLS

    p = argparse.ArgumentParser(prog="python -m experiments.probes.same_attempts", description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="finished study folders")
    p.add_argument("--protocol", required=True, choices=sorted(PROTOCOLS), help="the protocol to replay")
    p.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = p.parse_args(argv)
    try:
        rows = [compare(folder, args.protocol) for folder in args.runs]
    except ValueError as exc:
        p.error(str(exc))
    for r in rows:
        verdict = ("the same attempts: under it this study repeats its numbers (on the machine that ran it)"
                   if r["same"] else f"parts at {r['parts']}")
        print(f"{r['run']} ({r['method']}, {r['recorded_protocol']}) under {r['protocol']}: {verdict}")
    text = json.dumps(rows)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
