"""Where the trainer's rollout step spends what the env's step does not (the CPU backend).

    python -m experiments.bench.rollout_step [--batch 128] [--steps 128] [--repeats 5] [--threads 2]

Three jitted ``--steps``-step scans over ``--batch`` envs (env i at task i % 6, world i, bench.env's inputs):

- ``env_step``: ``vmap(env.step)`` with held random actions (bench.env's ``cpu_backend``);
- ``auto_reset``: ``vmap(env.auto_reset_step)`` with the same actions: the step plus the trainer's reset of
  ended episodes, whose fresh state (a new world, its observation) is computed for every env at every step;
- ``rollout``: ``train.make_rollout`` with a fresh PPO actor and critic: the above plus the policy, its
  sample and log-prob, the value, the reward normalizer and the stored transitions.

``auto_reset`` and ``rollout`` carry their state from one call to the next, as the trainer does: with
``--steps`` equal to the episode length every episode ends at a call's last step, so the next call's first
step meets a new world in every slot and the CPU backend rewrites every env's model (a fixed input state
would meet only worlds the backend already holds). Each runs with the real physics and with bench.env's
pure-JAX stand-in physics (``jax_*``: the JAX side alone), all six timed alternately, one call each per
round, medians over ``--repeats`` rounds, so every ratio is taken under one load. Prints milliseconds per
policy step of the whole batch and, last, a JSON line with ``auto_reset_over_env_step``,
``rollout_over_env_step`` (inverse throughputs: > 1 is slower), ``worlds_written_per_call`` (the models the
CPU backend rewrote in one call of each piece) and ``world_sync_ms_per_step`` (the time inside the backend's
Python world sync, the cache check and the rewrites, per policy step of each real piece; the native step,
the default where it builds, checks the worlds in C and calls it only when one changed, so there the plain
step reads 0; ``native_step`` says which way the env steps).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

from experiments.cli_types import int_at_least
from hnppo_jax.timing import machine_info

PIECES = ("env_step", "auto_reset", "rollout")
CARRIED = ("auto_reset", "rollout")  # their output state is the next call's input


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int_at_least("--batch", 1), default=128, help="envs (the cpu preset trains 128)")
    p.add_argument("--steps", type=int_at_least("--steps", 1), default=128, help="policy steps per timed call (the cpu preset's rollout)")
    p.add_argument("--repeats", type=int_at_least("--repeats", 1), default=5, help="rounds; each times every program once")
    p.add_argument("--threads", type=int_at_least("--threads", 1), default=os.cpu_count() or 2)
    args = p.parse_args(argv)
    out = measure(args.batch, args.steps, args.repeats, args.threads)
    for key in PIECES:
        print(f"{key:>10}: {out['ms_per_step'][key]:.3f} ms per step "
              f"(JAX side alone {out['ms_per_step']['jax_' + key]:.3f} ms)")
    out["machine"] = machine_info()  # a figure names the machine that printed it
    print(json.dumps(out), flush=True)
    return out


def measure(batch: int, steps: int, repeats: int, threads: int) -> dict:
    import jax
    import jax.numpy as jnp

    from door_mjx.env import DoorEnv, EnvConfig
    from experiments.bench.env import bench_inputs, stand_in_physics, step_scan, time_calls
    from hnppo_jax import train
    from hnppo_jax.networks import NetworkSpec, init_actor, init_critic

    # Episodes as long as a call, as in the cpu preset (128 and 128): every call ends every episode. Each
    # piece has its own env, so its own CPU backend: a backend keeps the last worlds of its slots, and pieces
    # sharing one would rewrite each other's worlds.
    envs = {name: DoorEnv(EnvConfig(backend="mujoco", threads=threads, episode_length=steps)) for name in PIECES}
    states, actions = bench_inputs(envs["env_step"], batch, steps)
    config = train.TrainConfig(method="ppo", env=envs["rollout"].config, num_envs=batch, rollout_steps=steps,
                               updates_per_task=(1,) * 6, eval_every=1, minibatches=1)
    k_actor, k_critic, k_carry = jax.random.split(jax.random.PRNGKey(2), 3)
    actor, critic = init_actor(k_actor, NetworkSpec()), init_critic(k_critic, NetworkSpec())
    carry = train.TaskCarry(agent=None, env_state=states, reward_norm=train.reward_normalizer_init(batch),
                            key=k_carry, noise=train.noise_init(config))
    task = jnp.zeros((), jnp.int32)

    def programs():
        rollout, reset_env = train.make_rollout(config, envs["rollout"]), envs["auto_reset"]
        return {
            "env_step": (step_scan(envs["env_step"]), (states, actions)),
            "auto_reset": (jax.jit(lambda s, a: (jax.lax.scan(
                lambda s, a: (jax.vmap(reset_env.auto_reset_step, in_axes=(0, 0, None))(s, a, task)[0], None),
                s, a)[0], a)), (states, actions)),
            "rollout": (jax.jit(lambda c: (rollout(c, actor, critic, task)[0],)), (carry,)),
        }

    def run(progs, name):
        """One call; a carrying piece keeps its output as its next input (the trainer's order)."""
        fn, inputs = progs[name]
        out = jax.block_until_ready(fn(*inputs))
        if name in CARRIED:
            progs[name] = (fn, out)

    def compiled(progs):
        # Compile (and warm) now: the physics is read when a program is traced.
        for name in progs:
            run(progs, name)
        return progs

    real = compiled(programs())
    saved = {name: e._cpu.step for name, e in envs.items()}
    for e in envs.values():
        e._cpu.step = stand_in_physics(e)
    try:
        jax_side = compiled(programs())
    finally:
        for name, e in envs.items():
            e._cpu.step = saved[name]
    times = {k: [] for k in PIECES}
    times.update({f"jax_{k}": [] for k in PIECES})
    written = {k: [] for k in PIECES}
    synced = {k: [] for k in PIECES}
    in_sync = {k: 0.0 for k in PIECES}

    def add_to(name):
        return lambda seconds: in_sync.__setitem__(name, in_sync[name] + seconds)

    for name, e in envs.items():
        e._cpu._sync_worlds = time_calls(e._cpu._sync_worlds, add_to(name))
    try:
        for _ in range(repeats):
            for prefix, progs in (("", real), ("jax_", jax_side)):
                for name in PIECES:
                    before, sync_before = envs[name]._cpu.worlds_written, in_sync[name]
                    t0 = time.perf_counter()
                    run(progs, name)
                    times[prefix + name].append(time.perf_counter() - t0)
                    if not prefix:
                        written[name].append(envs[name]._cpu.worlds_written - before)
                        synced[name].append(in_sync[name] - sync_before)
    finally:
        for e in envs.values():
            del e._cpu._sync_worlds
    # Ratios are taken from the rounded figures the bench prints, so a reader recomputes them exactly.
    ms = {k: round(statistics.median(v) / steps * 1e3, 4) for k, v in times.items()}
    return {"batch": batch, "steps": steps, "repeats": repeats, "threads": threads,
            "ms_per_step": ms,
            "worlds_written_per_call": {k: statistics.median(v) for k, v in written.items()},
            "world_sync_ms_per_step": {k: round(statistics.median(v) / steps * 1e3, 4) for k, v in synced.items()},
            "native_step": all(e.native_step for e in envs.values()),
            "auto_reset_over_env_step": round(ms["auto_reset"] / ms["env_step"], 3),
            "rollout_over_env_step": round(ms["rollout"] / ms["env_step"], 3),
            "jax_rollout_over_jax_env_step": round(ms["jax_rollout"] / ms["jax_env_step"], 3)}


if __name__ == "__main__":
    main()
