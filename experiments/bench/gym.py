"""Random-action throughput of the Gymnasium vector env against DoorEnv's own batched step, at one batch
size on the MuJoCo C backend, measured in the same run.

    python -m experiments.bench.gym [--num-envs 128] [--steps 256] [--repeats 5]

Prints, per repeat, policy steps/s of ``door_mjx.gym.DoorVectorEnv.step`` (actions drawn on the host, as a
Gymnasium user's loop does) and of a jitted ``vmap(DoorEnv.auto_reset_step)`` called from the host on the
same actions, then the medians and ``vector_env_over_doorenv``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from experiments.cli_types import int_at_least


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--num-envs", type=int_at_least("--num-envs", 1), default=128, help="envs stepped together")
    p.add_argument("--steps", type=int_at_least("--steps", 1), default=256, help="vector steps per repeat")
    p.add_argument("--repeats", type=int_at_least("--repeats", 1), default=5, help="timed repeats (medians are quoted)")
    p.add_argument("--task", type=int, default=4, help="task id")
    args = p.parse_args(argv)
    import jax
    import numpy as np

    from door_mjx.gym import DoorVectorEnv

    envs = DoorVectorEnv(task=args.task, num_envs=args.num_envs)
    door = envs.door
    step = jax.jit(lambda s, a: jax.vmap(door.auto_reset_step, in_axes=(0, 0, None))(s, a, args.task))
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (args.steps, args.num_envs, 6)).astype(np.float32)

    def gym_loop():
        envs.reset(seed=0)
        t = time.perf_counter()
        for a in actions:
            envs.step(a)
        return args.steps * args.num_envs / (time.perf_counter() - t)

    def door_loop():
        state = envs._reset(jax.random.split(jax.random.PRNGKey(0), args.num_envs))
        t = time.perf_counter()
        for a in actions:
            state, final = step(state, a)
        jax.block_until_ready(state.obs)
        return args.steps * args.num_envs / (time.perf_counter() - t)

    gym_loop(), door_loop()  # compile
    rows = []
    for r in range(args.repeats):
        g, d = gym_loop(), door_loop()
        rows.append({"vector_env": g, "doorenv": d})
        print(f"repeat {r}: vector env {g:,.0f} policy steps/s, DoorEnv {d:,.0f}, ratio {g / d:.3f}", flush=True)
    out = {"num_envs": args.num_envs, "steps": args.steps,
           "vector_env_policy_steps_per_s": statistics.median(r["vector_env"] for r in rows),
           "doorenv_policy_steps_per_s": statistics.median(r["doorenv"] for r in rows),
           "vector_env_over_doorenv": statistics.median(r["vector_env"] / r["doorenv"] for r in rows)}
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
