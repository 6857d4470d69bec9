"""Proof that the doors can be opened: the privileged scripted opener on held-out evaluation worlds.

    python -m experiments.probes.scripted_open --worlds 100

Prints the success rate per task; the last line is a JSON object {"success": {"0": rate, ...}, "worlds": N}.
"""

from __future__ import annotations

import argparse
import json
import time


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--worlds", type=int, default=100, help="evaluation worlds per task")
    p.add_argument("--tasks", default="0,1,2,3,4,5", help="comma-separated task ids")
    p.add_argument("--seed", type=int, default=0, help="episode key seed (reset noise)")
    p.add_argument("--no-press", action="store_true", help="never press the lever (latch check)")
    p.add_argument("--backend", choices=("auto", "mjx", "mujoco"), default="auto",
                   help="physics backend (auto: MuJoCo C on CPU, MJX elsewhere)")
    args = p.parse_args(argv)
    from door_mjx.tasks import check_task_id
    tasks = [check_task_id(int(t)) for t in args.tasks.split(",")]
    if args.worlds < 1:
        p.error("--worlds must be >= 1")

    import jax
    import jax.numpy as jnp
    import numpy as np

    from door_mjx import scripted, worlds
    from door_mjx.env import DoorEnv, EnvConfig

    env = DoorEnv(EnvConfig(backend=args.backend))
    print(f"backend: {env.backend}", flush=True)
    run = jax.jit(jax.vmap(lambda k, t, i: scripted.scripted_episode(env, k, t, i, not args.no_press)[0].success,
                           in_axes=(0, None, 0)))
    result = {}
    for task in tasks:
        t0 = time.time()
        keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(args.seed), task), args.worlds)
        succ = np.asarray(run(keys, task, worlds.eval_world_index(jnp.arange(args.worlds))))
        result[str(task)] = float(succ.mean())
        print(f"task {task}: success {succ.mean():.3f} on {args.worlds} eval worlds ({time.time() - t0:.1f} s)",
              flush=True)
    print(json.dumps({"success": result, "worlds": args.worlds}))


if __name__ == "__main__":
    main()
