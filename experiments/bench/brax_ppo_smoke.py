"""Check that brax's own PPO (brax.training.agents.ppo.train) trains the door env end to end.

    python -m experiments.bench.brax_ppo_smoke [--task 0] [--steps 2048] [--backend mjx]

A tiny budget: it proves the adapter (door_mjx.brax_env.BraxDoorEnv) and the jax>=0.10 shim
(door_mjx.brax_compat) work, not that brax learns in 2k steps. The last line is a JSON object.
The throughput comparison against brax belongs to the training benchmark.
"""

from __future__ import annotations

import argparse
import json
import time


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--steps", type=int, default=2048)
    p.add_argument("--backend", choices=("auto", "mjx", "mujoco"), default="mjx")
    args = p.parse_args(argv)
    from door_mjx.tasks import check_task_id

    check_task_id(args.task)
    if args.steps < 256:
        p.error("--steps must be >= 256")

    from brax.training.agents.ppo import train as brax_ppo

    from door_mjx.brax_compat import ensure_brax_compat
    from door_mjx.brax_env import BraxDoorEnv
    from door_mjx.env import EnvConfig

    shim = ensure_brax_compat()
    env = BraxDoorEnv(task=args.task, config=EnvConfig(backend=args.backend))
    t0 = time.time()
    _, _, metrics = brax_ppo.train(
        environment=env, num_timesteps=args.steps, episode_length=128, num_envs=16, batch_size=16,
        num_minibatches=4, unroll_length=8, num_updates_per_batch=2, num_evals=2, num_eval_envs=16,
        learning_rate=3e-4, seed=0, normalize_observations=False)
    out = {"brax_ppo_trained": True, "task": args.task, "backend": env.backend, "shim_installed": shim,
           "wall_s": round(time.time() - t0, 1),
           "eval_episode_reward": float(metrics["eval/episode_reward"])}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
