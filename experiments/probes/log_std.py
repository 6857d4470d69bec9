"""The exploration each kept network starts a task with: the mean log std of the actor every task generates
in an HN study's checkpoint, per seed (and a base vector's share of it).

    python -m experiments.probes.log_std runs/compact-fc-base-heldout-0-5-3s [--after 5]

A task's network is what a later task's start or restart begins at (previous-embedding, or an
earlier task's embedding), so its log std is the std that those attempts explore with. A probe for one
hypothesis (docs/DECISIONS.md, "A compact hypernetwork (chunked)", H11). It reads the study's
``checkpoints/after_task_<k>`` (the last one unless ``--after``); it writes nothing. Under ``--own-log-std``
the generated log std is not what acts (the task's own vector is), and the probe's figures are not the
exploration.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path


def log_std_slice(network) -> slice:
    """Where the actor's log std sits in a flat generated vector of ``network`` (a networks.NetworkSpec), in
    networks.target_shapes' order: the actor's layers, its log std last, then a generated critic."""
    from hnppo_jax.networks import actor_shapes

    end = sum(math.prod(s) for s in actor_shapes(network).values())
    return slice(end - network.action_dim, end)


def read(run: Path, after: int | None = None) -> dict:
    """``{"after": k, "seeds": [the study's seeds], "per_seed": [[mean log std of the actor task t generates after task k, t <= k], ...],
    "base": [per seed mean of the base vector's log-std entries] or None}``. After task k the networks of
    tasks < k are held at their records by the penalty; task k's is where task k + 1's first attempt begins."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    import orbax.checkpoint as ocp

    from hnppo_jax.hypernet import hypernet_apply
    from hnppo_jax.study import config_from_study, finished_checkpoints

    done = finished_checkpoints(run)
    if not done:
        raise SystemExit(f"{run}: no finished checkpoint (checkpoints/after_task_<k>)")
    names = {p.name: p for p in done}
    path = done[-1] if after is None else names.get(f"after_task_{after}")
    if path is None:
        raise SystemExit(f"{run}: no checkpoint after task {after}; there are {', '.join(sorted(names))}")
    study = json.loads((run / "study.json").read_text())
    config = config_from_study(study)
    if config.method not in ("hnppo", "hnppo-fc"):
        raise SystemExit(f"{run}: a {config.method} study; the probe reads an HN study's recorded networks")
    where = log_std_slice(config.hnppo.network)
    spec = config.hnppo.hypernet_spec
    agents = ocp.PyTreeCheckpointer().restore(path.absolute())["agents"]
    k = int(path.name.rsplit("_", 1)[1])
    per_seed = []
    for s, emb in enumerate(np.asarray(agents["embeddings"])):  # each seed's networks as theta generates them now
        theta = jax.tree_util.tree_map(lambda a: jnp.asarray(a[s]), agents["theta"])
        out = np.asarray(hypernet_apply(theta, jnp.asarray(emb[:k + 1]), spec))[:, where]
        per_seed.append(out.mean(-1).round(4).tolist())
    base = agents["theta"].get("base")
    return {"after": k, "seeds": study.get("seeds", []), "per_seed": per_seed,
            "base": None if base is None else np.asarray(base)[:, where].mean(-1).round(4).tolist()}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="an HN study folder with checkpoints (run_cl --out)")
    p.add_argument("--after", type=int, default=None, help="the checkpoint after this task (default: the last)")
    args = p.parse_args(argv)
    got = read(args.run, args.after)
    seeds = got["seeds"]
    print(f"{args.run}: mean log std of the actor each task generates, after task {got['after']}")
    for i, row in enumerate(got["per_seed"]):
        name = seeds[i] if i < len(seeds) else i
        base = "" if got["base"] is None else f"   (base vector's share {got['base'][i]:+.2f})"
        print(f"  seed {name}: " + " ".join(f"task {t} {v:+.2f}" for t, v in enumerate(row)) + base)
    return got


if __name__ == "__main__":
    main()
