"""Env throughput: the vmapped MJX env against MuJoCo C on the same model, timestep and substeps.

    python -m experiments.bench.env [--batches 64,128,256,1024] [--train-batch 128] [--steps 16] [--repeats 3]

MJX: `jax.vmap(env.step)` inside a jitted `lax.scan` of `--steps` policy steps with random actions, each env
on its own world (its task cycling through the six). MuJoCo C: `mujoco.rollout` with 2 threads over per-env
MjModels written from the same worlds, the same actions held for the same substeps. The CPU backend: the
env itself with `backend="mujoco"` (MuJoCo C called through `jax.pure_callback` from inside the same jitted,
vmapped scan, observation and reward included). Policy steps/s are the
median of `--repeats` timed calls after one warm-up call; compile time is the first call's time minus a
timed call. The last line is a JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", default="64,128,256,1024")
    p.add_argument("--train-batch", type=int, default=128, help="the batch reported in the JSON line (the cpu preset trains 128 envs)")
    p.add_argument("--steps", type=int, default=16, help="policy steps per timed call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=os.cpu_count() or 2)
    args = p.parse_args(argv)
    batches = [int(b) for b in args.batches.split(",")]
    if any(b < 1 for b in batches) or args.steps < 1 or args.repeats < 1 or args.threads < 1:
        p.error("batches, --steps, --repeats and --threads must be positive")
    if args.train_batch not in batches:
        batches.append(args.train_batch)

    import jax
    import jax.numpy as jnp
    import mujoco
    import numpy as np
    from mujoco import rollout

    from door_mjx import scene
    from door_mjx.env import ACTION_DIM, DoorEnv, EnvConfig

    env = DoorEnv(EnvConfig(backend="mjx"))
    cpu_env = DoorEnv(EnvConfig(backend="mujoco", threads=args.threads))
    sub = env.config.physics.substeps
    slots = scene.contact_slots(env.base_model)
    print(f"device: {jax.devices()[0].device_kind}; contact slots: {slots}; policy step = {sub} x "
          f"{env.config.physics.timestep} s", flush=True)

    def time_calls(fn):
        t0 = time.perf_counter()
        fn()
        first = time.perf_counter() - t0
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        med = statistics.median(times)
        return med, max(first - med, 0.0)

    results = {}
    for b in batches:
        tasks = jnp.arange(b) % 6
        states = jax.jit(jax.vmap(env.reset, in_axes=(0, 0, 0)))(jax.random.split(jax.random.PRNGKey(0), b),
                                                                   tasks, jnp.arange(b))
        actions = jax.random.uniform(jax.random.PRNGKey(1), (args.steps, b, ACTION_DIM), minval=-1, maxval=1)

        @jax.jit
        def run(s, acts):
            return jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a), None), s, acts)[0]

        mjx_t, compile_s = time_calls(lambda: jax.block_until_ready(run(states, actions)))
        mjx_rate = b * args.steps / mjx_t

        c_states = jax.jit(jax.vmap(cpu_env.reset, in_axes=(0, 0, 0)))(
            jax.random.split(jax.random.PRNGKey(0), b), tasks, jnp.arange(b))

        @jax.jit
        def run_cpu(s, acts):
            return jax.lax.scan(lambda s, a: (jax.vmap(cpu_env.step)(s, a), None), s, acts)[0]

        cb_t, cb_compile = time_calls(lambda: jax.block_until_ready(run_cpu(c_states, actions)))
        cb_rate = b * args.steps / cb_t

        # MuJoCo C: the same worlds written into per-env models, the same held actions.
        worlds = jax.tree.map(np.asarray, states.world)
        models = []
        for i in range(b):
            m = env.mj_model.__copy__()
            scene.apply_world_mujoco(m, jax.tree.map(lambda x, i=i: x[i], worlds), env.ids, env.config.physics)
            models.append(m)
        datas = [mujoco.MjData(models[0]) for _ in range(args.threads)]
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        init = np.zeros((b, mujoco.mj_stateSize(models[0], spec)))
        d0 = mujoco.MjData(models[0])
        for i in range(b):
            d0.qpos[:] = np.asarray(states.data.qpos[i])
            d0.qvel[:] = 0.0
            mujoco.mj_getState(models[i], d0, init[i], spec)
        ctrl = np.repeat(np.asarray(actions).transpose(1, 0, 2), sub, axis=1).astype(np.float64)
        c_t, _ = time_calls(lambda: rollout.rollout(models, datas, init, ctrl, persistent_pool=True))
        c_rate = b * args.steps / c_t
        results[b] = dict(mjx=mjx_rate, c=c_rate, compile_s=compile_s, cb=cb_rate, cb_compile=cb_compile)
        print(f"batch {b:5d}: MJX {mjx_rate:8.0f} policy steps/s (compile {compile_s:5.1f} s) | raw MuJoCo C "
              f"({args.threads} threads) {c_rate:8.0f} ({c_rate / mjx_rate:5.1f}x) | CPU backend in the scan "
              f"{cb_rate:8.0f} ({cb_rate / mjx_rate:5.1f}x MJX, compile {cb_compile:4.1f} s)", flush=True)

    r = results[args.train_batch]
    print(json.dumps({
        "device": jax.devices()[0].device_kind,
        "batch": args.train_batch,
        "mjx_policy_steps_per_s": round(r["mjx"], 1),
        "mujoco_c_policy_steps_per_s": round(r["c"], 1),
        "mujoco_c_over_mjx": round(r["c"] / r["mjx"], 2),
        "contact_slots": slots,
        "compile_s": round(r["compile_s"], 2),
        "cpu_backend_policy_steps_per_s": round(r["cb"], 1),
        "cpu_backend_over_mjx": round(r["cb"] / r["mjx"], 2),
        "cpu_backend_compile_s": round(r["cb_compile"], 2),
        "substeps": sub,
        "timestep": env.config.physics.timestep,
        "threads": args.threads,
        "by_batch": {str(k): {"mjx": round(v["mjx"], 1), "mujoco_c": round(v["c"], 1), "cpu_backend": round(v["cb"], 1)}
                     for k, v in results.items()},
    }))


if __name__ == "__main__":
    main()
