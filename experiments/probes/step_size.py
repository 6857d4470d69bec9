"""How far one method's updates move its policy on the first task: per chunk, the mean approx KL of the
minibatch steps, the policy entropy and each actor layer's change relative to its size.

    python -m experiments.probes.step_size --chunks 3 -- --method hnppo-fc --preset compact-adaptive \
        --seeds 1,27182,31415 [any run_cl flag]

The flags after ``--`` are run_cl's (``--out`` and ``--tasks`` are not needed: the probe trains the first task
of ``--tasks``, default task 0, from the method's init and writes nothing). A probe for one hypothesis at a
time (docs/DECISIONS.md, "A compact hypernetwork (chunked)", H8): whether a method's first-task updates are
smaller or larger than PPO's own, measured in the same quantities for every method.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def layer_changes(before: dict, after: dict) -> dict:
    """``{layer path: mean over seeds of ||after - before|| / ||before||}`` for an actor pytree with a
    leading seed axis (a layer at zero norm, e.g. PPO's zero biases, is divided by 1)."""
    import jax
    import jax.numpy as jnp

    out = {}
    for (path, b), a in zip(jax.tree_util.tree_leaves_with_path(before), jax.tree_util.tree_leaves(after)):
        axes = tuple(range(1, b.ndim))
        size = jnp.sqrt(jnp.sum(b * b, axis=axes))
        change = jnp.sqrt(jnp.sum((a - b) ** 2, axis=axes)) / jnp.where(size > 0, size, 1.0)
        out["/".join(str(getattr(k, "key", k)) for k in path)] = float(jnp.mean(change))
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--chunks", type=int, default=3, help="evaluation periods of the first task to train")
    p.add_argument("--out", type=Path, default=None, help="write the per-chunk figures as JSON")
    p.add_argument("run_cl", nargs=argparse.REMAINDER, help="-- then run_cl's flags")
    args = p.parse_args(argv)
    if args.chunks < 1:
        p.error(f"--chunks must be >= 1, got {args.chunks}")
    flags = args.run_cl[1:] if args.run_cl[:1] == ["--"] else args.run_cl
    from experiments import run_cl

    parser = run_cl.build_parser()
    rargs = parser.parse_args([*flags, "--out", "unused"] if "--out" not in flags else flags)
    config = run_cl.build_config(rargs, parser).without_schedule()

    import jax
    import jax.numpy as jnp
    import numpy as np

    from hnppo_jax import study as study_lib

    jax.config.update("jax_cpu_enable_async_dispatch", False)
    task = rargs.tasks[0]
    seeds_arr = jnp.asarray(rargs.seeds, jnp.uint32)
    progs = study_lib.agent_programs(config)
    chunk = study_lib.chunk_program(config.program_key())
    reset_envs = study_lib.reset_program(config.env, config.num_envs)
    agents = progs["init"](seeds_arr)
    carry, slot = study_lib.begin_task(config, progs, reset_envs, seeds_arr, agents, 0, task)
    rows = []
    for c in range(args.chunks):
        before = progs["actor"](carry.agent, slot)
        carry, m = chunk(carry, slot, task)
        after = progs["actor"](carry.agent, slot)
        m = jax.device_get(m)
        row = {"chunk": c + 1, "approx_kl": float(np.mean(m["approx_kl"])), "entropy": float(np.mean(m["entropy"])),
               "train_success": np.asarray(m["train_success"]).mean(1).tolist(),
               "relative_change": layer_changes(before, after)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.out is not None:
        args.out.write_text(json.dumps({"flags": flags, "chunks": rows}, indent=1))
    return rows


if __name__ == "__main__":
    main()
